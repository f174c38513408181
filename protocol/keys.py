"""Zenoh key expressions of a videophone session,
`mbvp/<session>/info|texture|scene|appearance|frames|stats|alive|feedback`.

The addressing of the wire protocol (protocol/README.md "Key expressions"); no paper section.
"""
from __future__ import annotations

import enum
import re
from dataclasses import dataclass

from common.errors import InputError

PREFIX = "mbvp"
_SESSION = re.compile(r"[A-Za-z0-9_.\-]{1,64}\Z")


class MessageKind(enum.Enum):
    """The session's message channels, one key each: `mbvp/<session>/<value>`."""

    INFO = "info"
    TEXTURE = "texture"
    SCENE = "scene"
    APPEARANCE = "appearance"
    FRAMES = "frames"
    STATS = "stats"


class SessionNameError(InputError):
    """A session name that cannot be one chunk of a Zenoh key expression."""


@dataclass(frozen=True)
class SessionKeys:
    """The key expressions of one session: `info`, `texture`, `scene`, `appearance`, `frames`, `stats` carry messages; `alive` is
    the encoder's liveliness token; `feedback` the decoders' back channel; `all` matches every key of the
    session (for a catch-all subscriber)."""

    name: str
    info: str
    texture: str
    scene: str
    appearance: str
    frames: str
    stats: str
    alive: str

    @classmethod
    def of(cls, name: str) -> "SessionKeys":
        if not isinstance(name, str) or not _SESSION.match(name) or name in (".", ".."):
            raise SessionNameError(f"bad session name {name!r}: 1-64 letters, digits, '-', '_' or '.' "
                                   "(no / * $ ? # or spaces)")
        base = f"{PREFIX}/{name}"
        return cls(name, f"{base}/info", f"{base}/texture", f"{base}/scene", f"{base}/appearance", f"{base}/frames",
                   f"{base}/stats", f"{base}/alive")

    @property
    def feedback(self) -> str:
        """The back channel, decoders -> encoder (protocol.feedback): no message channel of MessageKind."""
        return f"{PREFIX}/{self.name}/feedback"

    @property
    def all(self) -> str:
        return f"{PREFIX}/{self.name}/**"

    def key(self, kind: MessageKind) -> str:
        """The key expression of one message channel."""
        return getattr(self, kind.value)

    def kind_of(self, key: str) -> MessageKind | None:
        """The MessageKind of one of this session's message keys, else None."""
        for kind in MessageKind:
            if str(key) == getattr(self, kind.value):
                return kind
        return None


def session_keys(name: str) -> SessionKeys:
    """SessionKeys.of(name)."""
    return SessionKeys.of(name)
