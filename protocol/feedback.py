"""The back channel, decoder -> encoder, on `mbvp/<session>/feedback`: a decoder that misses frames asks for them
again (RESEND) or for an intra frame (INTRA); one that lacks the session's setup asks for it (SETUP). The encoder
answers from what it has just sent (transport over lossy links, issue 17; no paper section).

The message is 7 bytes (protocol/README.md, "Back channel"): a head byte with the kind, the sequence number
(u32), a frame count (u8) and a CRC-8 keyed by the encoder epoch. `FeedbackSender` is the decoder's end,
`FeedbackResponder` the encoder's: it checks each report against its epoch, resends frames messages from a
short `FrameHistory`, asks the encoder for an intra frame and re-publishes the setup, each at a bounded rate.
"""
from __future__ import annotations

import enum
import logging
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass

import zenoh

from protocol.keys import SessionKeys
from protocol.messages import FramesMessage, ProtocolError, crc8, decode_message
from protocol.redeclare import Redeclarable

log = logging.getLogger("protocol")

HEAD = 0xE0                    # bits 7..5 set (a compact stats head has exactly 0xC0), bits 1..0: the kind
_BODY = struct.Struct("<BIB")  # head, sequence number, count
SIZE = _BODY.size + 1          # ... and the CRC-8
MAX_COUNT = 255

HISTORY_FRAMES = 64            # frames the encoder can send again (2.5 s at 25 fps; the reorder window is 0.1 s)
RESEND_GAP_S = 0.05            # a frames message is sent again at most once per this (several decoders asking)
INTRA_GAP_S = 0.2              # the encoder honours at most one intra request per this
SETUP_GAP_S = 0.5              # ... and re-publishes its setup at most once per this

# Feedback is a one-shot hint (repeated by the decoder when it still applies): it never waits for room, and it
# goes ahead of the frames queued the other way on a shared link.
FEEDBACK_QOS = dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA_HIGH,
                    reliability=zenoh.Reliability.BEST_EFFORT)


class FeedbackKind(enum.Enum):
    """What a decoder asks of the encoder."""

    RESEND = 1          # frames seq .. seq + count - 1 never came: send their messages again
    INTRA = 2           # frames from seq on cannot be decoded (a gap given up, a damaged message): an intra frame
    SETUP = 3           # the setup (info, scene, texture) is missing: publish it again (keyed by epoch 0)


@dataclass(frozen=True)
class Feedback:
    """One report of a decoder. `seq`: RESEND the first missing frame, INTRA the first frame it could not
    decode, SETUP 0; `count`: RESEND the frames missing from `seq` (1..255), else 0."""

    kind: FeedbackKind
    seq: int = 0
    count: int = 0

    def __post_init__(self):
        if not isinstance(self.kind, FeedbackKind):
            raise ProtocolError(f"feedback kind {self.kind!r} is not a FeedbackKind")
        if not (isinstance(self.seq, int) and 0 <= self.seq <= 0xFFFFFFFF):
            raise ProtocolError(f"feedback sequence number {self.seq!r} outside 0..2^32-1")
        lo = 1 if self.kind is FeedbackKind.RESEND else 0
        hi = MAX_COUNT if self.kind is FeedbackKind.RESEND else 0
        if not (isinstance(self.count, int) and lo <= self.count <= hi):
            raise ProtocolError(f"{self.kind.name} feedback with a count of {self.count!r} (expected {lo}..{hi})")

    def encode(self, epoch: int) -> bytes:
        """The 7 bytes of this report to the encoder of `epoch` (SETUP: keyed by 0, whatever `epoch`)."""
        body = _BODY.pack(HEAD | self.kind.value, self.seq, self.count)
        return body + bytes([crc8(_key(self.kind, epoch) + body)])

    @classmethod
    def decode(cls, data: bytes, epoch: int) -> "Feedback":
        """A report addressed to the encoder of `epoch`; ProtocolError when it is malformed, damaged or meant
        for another epoch (its CRC-8 fails: a foreign one passes with probability 1/256)."""
        if not isinstance(data, (bytes, bytearray, memoryview)) or len(data) != SIZE:
            raise ProtocolError(f"feedback of {len(data) if hasattr(data, '__len__') else '?'} bytes "
                                f"(a feedback message has {SIZE})")
        head, seq, count = _BODY.unpack_from(bytes(data))
        if head & ~0x03 != HEAD or head & 0x03 == 0:
            raise ProtocolError(f"bad feedback head 0x{head:02x}")
        kind = FeedbackKind(head & 0x03)
        if crc8(_key(kind, epoch) + bytes(data[:_BODY.size])) != data[_BODY.size]:
            raise ProtocolError("a feedback message whose check fails (another encoder epoch's, or damaged)")
        return cls(kind, seq, count)


def _key(kind: FeedbackKind, epoch: int) -> bytes:
    """What keys a report's check: the encoder epoch (u32 LE), 0 for SETUP (the decoder may know none yet)."""
    return struct.pack("<I", 0 if kind is FeedbackKind.SETUP else epoch & 0xFFFFFFFF)


# ------------------------------------------------------------------------------------------- encoder side

class FrameHistory:
    """The frames messages of the current epoch sent last (at most `frames` frames), by their first sequence
    number, so the ones a decoder missed can be sent again. Thread-safe (the encoder adds, Zenoh's threads
    look up)."""

    def __init__(self, frames: int = HISTORY_FRAMES):
        self.frames = int(frames)
        self._lock = threading.Lock()
        self.reset()

    def reset(self) -> None:
        """A new epoch: its frames count from 0."""
        with self._lock:
            self._entries: deque = deque()   # [first seq, count, bytes, last resent (monotonic)]
            self._next = 0
            self._held = 0

    def add(self, data: bytes) -> None:
        """A frames message just sent (in order: its first frame is the one after the previous message's)."""
        msg = decode_message(data)
        if not isinstance(msg, FramesMessage):
            raise ProtocolError(f"a {msg.kind.value} message is not a frames message")
        with self._lock:
            self._entries.append([self._next, msg.count, bytes(data), -RESEND_GAP_S])
            self._next = (self._next + msg.count) & 0xFFFFFFFF
            self._held += msg.count
            while self._held > self.frames and len(self._entries) > 1:
                self._held -= self._entries.popleft()[1]

    def take(self, seq: int, count: int, now: float) -> list[bytes]:
        """The messages holding any of frames seq .. seq + count - 1 that were not sent again in the last
        RESEND_GAP_S (each is then marked as sent again at `now`)."""
        out = []
        with self._lock:
            for entry in self._entries:
                first, n = entry[0], entry[1]
                start = (seq - first) & 0xFFFFFFFF       # message [first, first + n) meets [seq, seq + count)
                if (start < n or ((first - seq) & 0xFFFFFFFF) < count) and now - entry[3] >= RESEND_GAP_S:
                    entry[3] = now
                    out.append(entry[2])
        return out


class FeedbackResponder:
    """The encoder's end: subscribes to the session's feedback and answers each report meant for its epoch
    (`epoch()`: None before the session started) - RESEND through `resend(data)` for each message the
    `history` still holds, INTRA through `intra()`, SETUP through `setup()` and `redeclare()` (on a thread of
    its own), the last two at most once per INTRA_GAP_S / SETUP_GAP_S. Counts what it heard and did."""

    def __init__(self, zsession: zenoh.Session, name: str, epoch, history: FrameHistory, resend, intra, setup,
                 redeclare=None):
        self.keys = SessionKeys.of(name)
        self._epoch, self._history = epoch, history
        self._resend, self._intra, self._setup = resend, intra, setup
        self._redeclare = redeclare
        self._worker = None                # the thread of the last redeclare()
        self._closed = False
        self._lock = threading.Lock()
        self._last = {FeedbackKind.INTRA: -INTRA_GAP_S, FeedbackKind.SETUP: -SETUP_GAP_S}
        self.received = {kind: 0 for kind in FeedbackKind}
        self.rejected = 0
        self.resent_messages = self.resent_bytes = 0
        self.intra_sent = self.setup_sent = 0
        self.subscriber = Redeclarable(self.keys.feedback, zsession.declare_subscriber, self._on_sample)

    @property
    def heard(self) -> bool:
        """Whether any report came (a decoder asked for something)."""
        with self._lock:
            return any(self.received.values()) or bool(self.rejected)

    def describe(self) -> str:
        """One line on what the back channel brought and what was done ("" when no report came)."""
        if not self.heard:
            return ""
        s = self.summary()
        return (f"back channel: {s['resent_messages']} frames messages sent again ({s['resent_bytes']} bytes), "
                f"{s['intra_requests_honoured']} intra requests honoured, setup re-published {s['setup_republished']} "
                f"times ({sum(s['received'].values())} reports, {s['rejected']} rejected)")

    def _on_sample(self, sample) -> None:
        data = sample.payload.to_bytes()
        epoch = self._epoch()
        if epoch is None:
            return                                     # nothing sent yet: nothing to answer with
        try:
            fb = Feedback.decode(data, epoch)
        except ProtocolError as e:
            with self._lock:
                self.rejected += 1
            log.debug("feedback rejected: %s", e)
            return
        now = time.monotonic()
        with self._lock:
            self.received[fb.kind] += 1
            due = fb.kind is FeedbackKind.RESEND or now - self._last[fb.kind] >= (
                INTRA_GAP_S if fb.kind is FeedbackKind.INTRA else SETUP_GAP_S)
            if due and fb.kind is not FeedbackKind.RESEND:
                self._last[fb.kind] = now
        if not due:
            return
        if fb.kind is FeedbackKind.RESEND:
            for data in self._history.take(fb.seq, fb.count, now):
                self._resend(data)
                with self._lock:
                    self.resent_messages += 1
                    self.resent_bytes += len(data)
        elif fb.kind is FeedbackKind.INTRA:
            self._intra()
            self.intra_sent += 1
        else:
            self._setup()
            self.setup_sent += 1
            if self._redeclare is not None:      # its queries do not get through: the queryables' route may be lost
                with self._lock:
                    if self._closed or (self._worker is not None and self._worker.is_alive()):
                        return
                    self._worker = threading.Thread(target=self._redeclare, name="redeclare", daemon=True)
                    self._worker.start()

    def summary(self) -> dict:
        with self._lock:
            return {"received": {k.name.lower(): n for k, n in self.received.items()}, "rejected": self.rejected,
                    "resent_messages": self.resent_messages, "resent_bytes": self.resent_bytes,
                    "intra_requests_honoured": self.intra_sent, "setup_republished": self.setup_sent}

    def close(self) -> None:
        """Stop answering (after a redeclare() still running: a Zenoh call must not outlive the session)."""
        with self._lock:
            self._closed = True
            worker = self._worker
        if worker is not None:
            worker.join(2.0)
        self.subscriber.undeclare()


# ------------------------------------------------------------------------------------------- decoder side

class FeedbackSender:
    """The decoder's end: publishes its reports on the session's feedback key."""

    def __init__(self, zsession: zenoh.Session, name: str):
        self.keys = SessionKeys.of(name)
        self._pub = zsession.declare_publisher(self.keys.feedback, **FEEDBACK_QOS)

    def send(self, feedback: Feedback, epoch: int) -> int:
        """Publish one report to the encoder of `epoch`; returns its size in bytes."""
        data = feedback.encode(epoch)
        self._pub.put(data)
        return len(data)

    def close(self) -> None:
        self._pub.undeclare()
