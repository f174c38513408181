"""A small reorder buffer for the `frames` stream: releases frames in sequence order, waits a bounded time
for a missing one, then gives it up and counts the gap (aiortc's JitterBuffer idea; transport, no paper section).

The decoder hands released messages to the parameter decoder in order; one released with `missing > 0`
follows a gap, so a predicted frame after it cannot be decoded (the face freezes until the next intra frame).
A message may hold several consecutive frames (a bundle): it is pushed with its `span`.

A message that lands ahead of everything with a gap before it and follows nothing the buffer has is *held*
unconfirmed rather than let into the window: the frames check of a `frames` message is 8 bits (protocol/README.md,
*Damaged and foreign messages*), so now and then a foreign or damaged message passes at a number up to 15 frames
ahead of the stream (more after a silence). Let into the window, it would make the buffer give up the real frames
before it (at once when it lies `capacity` or more ahead, else after `max_wait`) and drop them as late when they
come. A real message after a loss is followed by its successor within a message period; a foreign one by nothing,
until the real stream reaches it. So a held message joins the window when a message arrives that starts where it
ends (its successor), or when the stream reaches its first frame within `max_wait` of its arrival (reordering); it is
dropped, counted in `unconfirmed` (frames) and listed in `dropped`, when the stream passes it or reaches it
later than that, and at the end (`flush`). The gap before a held message is reported by `missing` as any other, so
a resend is asked for at once.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Released:
    """A message leaving the buffer (or dropped unconfirmed, in `ReorderBuffer.dropped`): its first sequence
    number, the payload pushed with it, how many frames were given up just before it (0 when it follows its
    predecessor) and how many frames it holds."""

    seq: int
    item: Any
    missing: int = 0
    span: int = 1


class ReorderBuffer:
    """Sequence numbers are integers modulo `modulus` (wrap-around handled). A message waits in the buffer
    only while an earlier frame is missing, at most `max_wait` seconds and at most `capacity` frames deep;
    then the missing frames are counted in `lost` and the buffer moves on. Messages older than the next
    expected frame (duplicates, or too late) are dropped and counted in `late` (in frames). A message ahead of
    everything, with a gap before it, is held until confirmed (module docstring); `dropped` lists those dropped
    unconfirmed (as `Released`), for the caller to take (and clear)."""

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
        self._held: dict[int, tuple[Any, float, int]] = {}      # seq -> (item, arrival, span): unconfirmed
        if not hasattr(self, "lost"):
            self.lost = 0
            self.late = 0
            self.released = 0
            self.unconfirmed = 0
            self.dropped: list[Released] = []

    def __len__(self) -> int:
        return len(self._pending) + len(self._held)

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
        if off < 0 or off in self._pending or seq in self._held:
            self.late += span
            return []
        ends = {0} | {o + sp for o, (_, _, sp) in self._pending.items()}
        held_ends = {self._offset(s) + sp: s for s, (_, _, sp) in self._held.items()}
        if off not in ends and off not in held_ends:
            self._held[seq] = (item, now, int(span))           # ahead of everything, following nothing: held
            while len(self._held) > self.capacity:
                self._drop(min(self._held, key=lambda s: self._held[s][1]))
            return []
        at = off
        while at in held_ends:                                  # it confirms the held messages it follows
            s = held_ends.pop(at)
            held, arrival, sp = self._held.pop(s)
            at = self._offset(s)
            self._pending[at] = (held, arrival, sp)
        return self._admit(off, (item, now, int(span)), now)

    def _admit(self, off: int, entry: tuple[Any, float, int], now: float) -> list[Released]:
        self._pending[off] = entry
        out = self._release_ready()
        while self._pending and max(self._pending) >= self.capacity:
            out += self._skip_gap()
        return out + self._reached(now)

    def _reached(self, now: float) -> list[Released]:
        """Held messages the stream has reached (let in: reordering) or passed (dropped)."""
        out = []
        for s in sorted(self._held, key=self._offset):
            if s not in self._held:
                continue
            off = self._offset(s)
            if off > 0:
                break
            if off == 0 and now - self._held[s][1] <= self.max_wait:
                out += self._admit(0, self._held.pop(s), now)
            else:
                self._drop(s)
        return out

    def _drop(self, seq: int) -> None:
        item, _, span = self._held.pop(seq)
        self.unconfirmed += span
        self.dropped.append(Released(seq, item, 0, span))

    def missing(self) -> list[tuple[int, int]]:
        """The gaps the buffer waits on, (first sequence number, frames) each, in order: before pending messages,
        and before held ones less than `capacity` ahead."""
        spans = dict(self._pending)
        spans.update({o: v for o, v in ((self._offset(s), v) for s, v in self._held.items()) if o < self.capacity})
        out, at = [], 0
        for off in sorted(spans):
            if off > at:
                out.append(((self.expected + at) % self.modulus, off - at))
            at = max(at, off + spans[off][2])
        return out

    def poll(self, now: float) -> list[Released]:
        """Frames whose wait for a missing predecessor has run out (call this regularly)."""
        out = []
        while self._pending and now - min(t for _, t, _ in self._pending.values()) >= self.max_wait:
            out += self._skip_gap()
        return out + self._reached(now)

    def flush(self) -> list[Released]:
        """Everything still waiting, in order, gaps counted (end of session); held messages nothing confirmed
        are dropped."""
        out = []
        while self._pending:
            out += self._skip_gap()
        for s in list(self._held):
            self._drop(s)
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
        """Give up the missing frames before the first pending message and release what follows. Held messages
        before it are let in first: a later message came, so the stream did reach them."""
        for s in [s for s in self._held if 0 < self._offset(s) < min(self._pending)]:
            self._pending[self._offset(s)] = self._held.pop(s)
        first = min(self._pending)
        self.lost += first
        self.expected = (self.expected + first) % self.modulus
        self._pending = {k - first: v for k, v in self._pending.items()}
        return self._release_ready(missing=first)
