"""The project's programs run as real child processes in tests: output to a log file, bounded waits, and
always ended in `close` (terminate, then kill)."""
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable


class ChildProcess:
    """`python ARGS` (behind `prefix`, e.g. `ip netns exec NS`) in the repository root, logging to `log`."""

    def __init__(self, args, log: Path, prefix=()):
        self.log = log
        self._fh = open(log, "w")
        self.p = subprocess.Popen([*prefix, PY, *args], cwd=REPO, stdout=self._fh, stderr=subprocess.STDOUT)

    def text(self) -> str:
        return self.log.read_text()

    def wait_for(self, needle: str, timeout: float, count: int = 1) -> None:
        """Until `needle` has appeared `count` times in the log; AssertionError with the log if the process
        ends or `timeout` passes first."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.text().count(needle) >= count:
                return
            if self.p.poll() is not None:
                break
            time.sleep(0.05)
        if self.text().count(needle) < count:
            raise AssertionError(f"{needle!r} x{count} not seen in {timeout} s; log:\n{self.text()}")

    def wait(self, timeout: float) -> int:
        try:
            return self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"still running after {timeout} s; log:\n{self.text()}") from None

    def close(self):
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(5)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._fh.close()
