"""Zenoh key expressions of a videophone session, `mbvp/<session>/info|texture|frames|stats|alive`.

The addressing of the wire protocol (protocol/README.md "Key expressions"); no paper section.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

from common.cli import InputError

PREFIX = "mbvp"
KINDS = ("info", "texture", "frames", "stats")
_SESSION = re.compile(r"[A-Za-z0-9_.\-]{1,64}\Z")


class SessionNameError(InputError, ValueError):
    """A session name that cannot be one chunk of a Zenoh key expression."""


@dataclass(frozen=True)
class SessionKeys:
    """The key expressions of one session: `info`, `texture`, `frames`, `stats` carry messages; `alive` is
    the encoder's liveliness token; `all` matches every key of the session (for a catch-all subscriber)."""

    name: str
    info: str
    texture: str
    frames: str
    stats: str
    alive: str

    @classmethod
    def of(cls, name: str) -> "SessionKeys":
        if not isinstance(name, str) or not _SESSION.match(name) or name in (".", ".."):
            raise SessionNameError(f"bad session name {name!r}: 1-64 letters, digits, '-', '_' or '.' "
                                   "(no / * $ ? # or spaces)")
        base = f"{PREFIX}/{name}"
        return cls(name, f"{base}/info", f"{base}/texture", f"{base}/frames", f"{base}/stats", f"{base}/alive")

    @property
    def all(self) -> str:
        return f"{PREFIX}/{self.name}/**"

    def kind_of(self, key: str) -> str | None:
        """'info' | 'texture' | 'frames' | 'stats' for one of this session's message keys, else None."""
        for kind in KINDS:
            if str(key) == getattr(self, kind):
                return kind
        return None


def session_keys(name: str) -> SessionKeys:
    """SessionKeys.of(name)."""
    return SessionKeys.of(name)
