"""A small reorder buffer for the `frames` stream: releases frames in sequence order, waits a bounded time
for a missing one, then gives it up and counts the gap (aiortc's JitterBuffer idea; transport, no paper section).

The decoder hands released messages to the parameter decoder in order; one released with `missing > 0`
follows a gap, so a predicted frame after it cannot be decoded (the face freezes until the next intra frame).
A message may hold several consecutive frames (a bundle): it is pushed with its `span`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Released:
    """A message leaving the buffer: its first sequence number, the payload pushed with it, how many frames
    were given up just before it (0 when it follows its predecessor) and how many frames it holds."""

    seq: int
    item: Any
    missing: int = 0
    span: int = 1


class ReorderBuffer:
    """Sequence numbers are integers modulo `modulus` (wrap-around handled). A message waits in the buffer
    only while an earlier frame is missing, at most `max_wait` seconds and at most `capacity` frames deep;
    then the missing frames are counted in `lost` and the buffer moves on. Messages older than the next
    expected frame (duplicates, or too late) are dropped and counted in `late` (in frames)."""

    def __init__(self, capacity: int = 8, max_wait: float = 0.1, modulus: int = 2 ** 32):
        if capacity < 1 or max_wait < 0 or modulus < 2 * capacity:
            raise ValueError(f"bad reorder buffer: capacity {capacity}, max_wait {max_wait}, modulus {modulus}")
        self.capacity = capacity
        self.max_wait = max_wait
        self.modulus = modulus
        self.reset()

    def reset(self) -> None:
        """Forget everything (a new encoder epoch: its numbering starts afresh). Counters are kept."""
        self.expected: int | None = None
        self._pending: dict[int, tuple[Any, float, int]] = {}   # offset from expected -> (item, arrival, span)
        if not hasattr(self, "lost"):
            self.lost = 0
            self.late = 0
            self.released = 0

    def __len__(self) -> int:
        return len(self._pending)

    def _offset(self, seq: int) -> int:
        """seq - expected in (-modulus/2, modulus/2]."""
        d = (seq - self.expected) % self.modulus
        return d - self.modulus if d > self.modulus // 2 else d

    def push(self, seq: int, item: Any, now: float, span: int = 1) -> list[Released]:
        """Add a message of `span` frames from `seq` that arrived at `now`; returns the messages that can
        leave, in order."""
        seq %= self.modulus
        if self.expected is None:
            self.expected = seq           # joined mid-stream: earlier frames were never ours to lose
        off = self._offset(seq)
        if off < 0 or (off in self._pending):
            self.late += span
            return []
        self._pending[off] = (item, now, int(span))
        out = self._release_ready()
        while self._pending and max(self._pending) >= self.capacity:
            out += self._skip_gap()
        return out

    def missing(self) -> list[tuple[int, int]]:
        """The gaps the buffer waits on, (first sequence number, frames) each, in order."""
        out, at = [], 0
        for off in sorted(self._pending):
            if off > at:
                out.append(((self.expected + at) % self.modulus, off - at))
            at = max(at, off + self._pending[off][2])
        return out

    def poll(self, now: float) -> list[Released]:
        """Frames whose wait for a missing predecessor has run out (call this regularly)."""
        out = []
        while self._pending and now - min(t for _, t, _ in self._pending.values()) >= self.max_wait:
            out += self._skip_gap()
        return out

    def flush(self) -> list[Released]:
        """Everything still waiting, in order, gaps counted (end of session)."""
        out = []
        while self._pending:
            out += self._skip_gap()
        return out

    def _release_ready(self, missing: int = 0) -> list[Released]:
        out = []
        while 0 in self._pending:
            item, _, span = self._pending.pop(0)
            out.append(Released(self.expected, item, missing, span))
            missing = 0
            self.released += 1
            self.expected = (self.expected + span) % self.modulus
            self._pending = {k - span: v for k, v in self._pending.items() if k - span >= 0}
        return out

    def _skip_gap(self) -> list[Released]:
        """Give up the missing frames before the first pending message and release what follows."""
        first = min(self._pending)
        self.lost += first
        self.expected = (self.expected + first) % self.modulus
        self._pending = {k - first: v for k, v in self._pending.items()}
        return self._release_ready(missing=first)
