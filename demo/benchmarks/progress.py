"""A benchmark section's progress for `demo bench`'s bar and its ETA (no paper section): a section's
`run(quick, progress=None)` counts its steps with Steps, which calls `progress(done, total)` after each.
"""
from __future__ import annotations


class Steps:
    """`total` steps of roughly equal cost; `step(n)` after each (n: how many it was worth). `progress`
    (or None: nothing is reported) gets (done, total), at the start and after every step; a section that
    learns of more work on the way says so with `add(n)`."""

    def __init__(self, progress, total: int):
        self.progress, self.total, self.done = progress, max(0, int(total)), 0
        self._report()

    def add(self, n: int) -> None:
        self.total += int(n)
        self._report()

    def step(self, n: int = 1) -> None:
        self.done += int(n)
        self.total = max(self.total, self.done)
        self._report()

    def _report(self) -> None:
        if self.progress is not None:
            self.progress(self.done, self.total)
