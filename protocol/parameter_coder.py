"""Intra/predicted coding of quantised animation parameters, in the style of MPEG-4 FAP coding, one range-coded
stream per frames message (a frame, or a bundle of consecutive frames).

Paper Sec. II (the parameters p', Eq. 6, are what travels). Intra frames carry absolute values; predicted
frames carry the residual from the previous decoded frame through context-adaptive range coding whose
state resets at every intra frame, so a decoder can start at any intra frame. Each frame's kind and its capture
time (a deviation from the nominal frame time, in ms) travel in the same stream. protocol/README.md specifies it.
"""
from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from protocol.entropy import MAX_EG_PREFIX, CodingError, RangeDecoder, RangeEncoder, unzigzag, zigzag
from protocol.messages import (MAX_BUNDLE, SEQ_MOD, FramesMessage, InfoMessage, ProtocolError, StatsMessage,
                               stats_fields, stats_of_fields)

MASK32 = 0xFFFFFFFF
RECENT_ANCHORS = 4       # a message failing near the newest end is tried near the ends of this many last ones
N_BUCKETS = 6           # activity buckets (README "Context models")
UNARY_MAX = 16          # unary bins of the high part before the Exp-Golomb escape
ESCAPE_ORDER = 2        # Exp-Golomb order of the escape
MAG_CTX = 6             # unary bin j of bucket b uses context (b, min(j, 5))
ACTIVITY_INIT = 16      # A after an intra frame (16 = mean |residual| of one step)
PREDICTOR_ADAPTIVE = 5  # info predictor value: choose among the weights 0, 2, 4 backward-adaptively
ADAPTIVE_WEIGHTS = (0, 2, 4)

# Initial probabilities of a 0 bit, in 1/4096.
ZERO_INIT = (3300, 2700, 2000, 1400, 900, 500)   # bit 0 = "residual is zero", by bucket
SIGN_INIT = 2048                                  # bit 0 = "positive", by (parameter, last sign)
MAG_INIT = 2048                                   # bit 0 = "stop", by (bucket, bin)
# ... of the per-message contexts (fresh in every message): a frame's kind and its capture time
LOST_INIT = 4000                                  # bit 0 = "the frame has a face"
INTRA_INIT = 4000                                 # bit 0 = "predicted"
ON_TIME_INIT = 3900                               # bit 0 = "captured at the nominal time" (within the tolerance)
LATE_INIT = 2048                                  # bit 0 = "later than nominal"
STATED_INIT = 2048                                # bit 0 = "a face-lost first frame does not state its number"
RESTATE = 32                                      # ... it does when the number was last stated this long ago
REPORT_INIT = 4000                                # bit 0 = "no encoder report follows the message's frames"
# Exp-Golomb orders of a report's fields (README "The encoder's report in the stream"), each of the value its
# typical size is: seq back from the message's last frame, frames - 1, the four counts' complements, PSNR mean -
# min (0.01 dB), encoder time p50 and max - p50 (0.01 ms), AAM iterations (0.01)
REPORT_ORDERS = dict(back=0, frames=3, count=0, psnr_spread=6, time=8, iterations=6)
TIME_ORDER = 2                                    # Exp-Golomb order of |deviation| - 1 (ms)
TIME_TOLERANCE_MS = 2                             # the encoder sends no deviation within this: the decoder's
#                                                   capture times are within 2 ms (0.5 ms past it)
MAX_DEVIATION_MS = (1 << (MAX_EG_PREFIX + TIME_ORDER + 1)) - (1 << TIME_ORDER)   # the most a decoder accepts
MS = 1_000_000                                    # ns


def seq_at_or_after(seq: int, ref: int) -> bool:
    """Whether 32-bit sequence number `seq` is `ref` or comes after it (serial-number order, RFC 1982)."""
    return ((seq - ref) & MASK32) < 1 << 31


class FrameKind(enum.Enum):
    """What a frame of a frames message is."""

    INTRA = "intra"                  # absolute values; the decoder's model starts here
    PREDICTED = "predicted"          # residuals from the previous decoded frames
    LOST = "lost"                    # the tracker had no face: no parameters; the next face frame is intra


def bucket(activity: int) -> int:
    """Activity bucket: 0 for A < 8, then one per octave up to 5 (A >= 128, mean |r| >= 8 steps)."""
    return min(max(activity.bit_length() - 3, 0), N_BUCKETS - 1)


def rice_k(b: int) -> int:
    """Low bits of the magnitude sent as direct bits in bucket b."""
    return max(0, b - 2)


class _Model:
    """State shared by encoder and decoder for predicted frames, reset at every intra frame: adaptive
    probabilities, per-parameter activity A and last sign, the predictors' running errors E, q1 and q0."""

    __slots__ = ("n", "weights", "zero", "sign", "mag", "activity", "last_sign", "errors", "q1", "q0")

    def __init__(self, q, weights):
        n = self.n = len(q)
        self.weights = weights
        self.zero = list(ZERO_INIT)
        self.sign = [SIGN_INIT] * (3 * n)
        self.mag = [MAG_INIT] * (N_BUCKETS * MAG_CTX)
        self.activity = [ACTIVITY_INIT] * n
        self.last_sign = [0] * n
        self.errors = [[0, 0, 0] for _ in range(n)]
        self.q1, self.q0 = list(q), None

    def prediction(self) -> list[int]:
        """q1 + floor(w (q1 - q0) / 4); w fixed from info or the adaptive choice; q1 right after intra."""
        q1, q0 = self.q1, self.q0
        if q0 is None:
            return list(q1)
        out = []
        for i in range(self.n):
            w = self.weights[i]
            if w == PREDICTOR_ADAPTIVE:        # the weight with the least running error, the first on ties
                e0, e1, e2 = self.errors[i]
                w = ADAPTIVE_WEIGHTS[0 if e0 <= e1 and e0 <= e2 else (1 if e1 <= e2 else 2)]
            out.append(q1[i] + ((w * (q1[i] - q0[i])) >> 2))
        return out

    def update(self, q) -> None:
        """After a predicted frame: activity, the predictors' errors, history."""
        q1, q0 = self.q1, self.q0
        for i in range(self.n):
            if q0 is not None:
                e = self.errors[i]
                for j, w in enumerate(ADAPTIVE_WEIGHTS):
                    err = abs(q[i] - (q1[i] + ((w * (q1[i] - q0[i])) >> 2)))
                    e[j] += (16 * err - e[j]) >> 2
        self.q0, self.q1 = q1, list(q)


def _encode_residual(enc: RangeEncoder, m: _Model, i: int, r: int) -> None:
    a = m.activity[i]
    b = bucket(a)
    enc.encode_bit(m.zero, b, 0 if r == 0 else 1)
    if r:
        enc.encode_bit(m.sign, 3 * i + m.last_sign[i], 0 if r > 0 else 1)
        mag = abs(r) - 1
        k = rice_k(b)
        hi = mag >> k
        for j in range(UNARY_MAX):
            bit = 1 if hi > j else 0
            enc.encode_bit(m.mag, MAG_CTX * b + min(j, MAG_CTX - 1), bit)
            if not bit:
                break
        else:
            enc.encode_exp_golomb(hi - UNARY_MAX, ESCAPE_ORDER)
        enc.encode_direct(mag & ((1 << k) - 1), k)
        m.last_sign[i] = 1 if r > 0 else 2
    m.activity[i] = a + ((16 * abs(r) - a) >> 2)


def _decode_residual(dec: RangeDecoder, m: _Model, i: int) -> int:
    a = m.activity[i]
    b = bucket(a)
    r = 0
    if dec.decode_bit(m.zero, b):
        negative = dec.decode_bit(m.sign, 3 * i + m.last_sign[i])
        k = rice_k(b)
        hi = 0
        for j in range(UNARY_MAX):
            if not dec.decode_bit(m.mag, MAG_CTX * b + min(j, MAG_CTX - 1)):
                break
            hi += 1
        else:
            hi = UNARY_MAX + dec.decode_exp_golomb(ESCAPE_ORDER)
        mag = (hi << k) | dec.decode_direct(k)
        r = -(mag + 1) if negative else mag + 1
        m.last_sign[i] = 2 if negative else 1
    m.activity[i] = a + ((16 * abs(r) - a) >> 2)
    return r


class _SessionCoding:
    """What encoder and decoder both take from `info`: the quantiser, its limits, each parameter's
    predictor weight and intra order, the frame period and the capture-time reference."""

    def __init__(self, info: InfoMessage):
        self.info = info
        self.n = info.n_coded
        self.quantiser = info.quantiser
        self.limits = [int(x) for x in info.quantiser.limits]
        self.weights = [e.predictor for e in info.quantiser.entries]
        self.orders = [e.intra_order for e in info.quantiser.entries]
        self.period_ns = int(round(info.frame_ns))

    def nominal_ns(self, seq: int) -> int:
        """Frame `seq`'s nominal capture time: info's first capture time plus `seq` frame periods."""
        return self.info.first_capture_ns + int(round(seq * self.info.frame_ns))


class _MessageContexts:
    """The per-message adaptive probabilities: fresh at the start of every frames message."""

    __slots__ = ("lost", "intra", "on_time", "late", "stated", "report")

    def __init__(self):
        self.lost, self.intra, self.on_time, self.late = [LOST_INIT], [INTRA_INIT], [ON_TIME_INIT], [LATE_INIT]
        self.stated, self.report = [STATED_INIT], [REPORT_INIT]


def _encode_time(enc: RangeEncoder, ctx: _MessageContexts, deviation_ms: int) -> None:
    enc.encode_bit(ctx.on_time, 0, 0 if deviation_ms == 0 else 1)
    if deviation_ms:
        enc.encode_bit(ctx.late, 0, 0 if deviation_ms > 0 else 1)
        enc.encode_exp_golomb(abs(deviation_ms) - 1, TIME_ORDER)


def _decode_time(dec: RangeDecoder, ctx: _MessageContexts) -> int:
    if not dec.decode_bit(ctx.on_time, 0):
        return 0
    early = dec.decode_bit(ctx.late, 0)
    m = dec.decode_exp_golomb(TIME_ORDER) + 1
    return -m if early else m


def _encode_report(enc: RangeEncoder, ctx: _MessageContexts, report: StatsMessage | None, last_seq: int) -> None:
    """After a message's last frame (`last_seq`): whether the encoder's report follows, and its fields (README
    "The encoder's report in the stream"); the message's CRC-8 covers it, so it has no check of its own."""
    enc.encode_bit(ctx.report, 0, report is not None)
    if report is None:
        return
    o = REPORT_ORDERS
    seq, frames, measured, lost, reinit, refreshed, p_mean, p_min, ssim, t50, tmax, iters = stats_fields(report)
    back = (last_seq - seq) & MASK32
    if back >= 1 << 31:
        raise ValueError(f"a report of frames up to {seq} cannot ride in a message ending at frame {last_seq}")
    enc.encode_exp_golomb(back, o["back"])
    enc.encode_exp_golomb(frames - 1, o["frames"])
    for n in (frames - measured, lost, reinit, refreshed):
        enc.encode_exp_golomb(n, o["count"])
    enc.encode_direct(p_mean, 15)
    enc.encode_exp_golomb(p_mean - p_min, o["psnr_spread"])
    enc.encode_direct(ssim + 32767, 16)
    enc.encode_exp_golomb(t50, o["time"])
    enc.encode_exp_golomb(tmax - t50, o["time"])
    enc.encode_exp_golomb(iters, o["iterations"])
    for number in (report.scene, report.appearance):
        enc.encode_direct(number is not None, 1)
        if number is not None:
            enc.encode_direct(number, 16)


def _decode_report(dec: RangeDecoder, ctx: _MessageContexts, last_seq: int) -> StatsMessage | None:
    """`_encode_report`'s report, or None; a value no encoder sends raises ProtocolError."""
    if not dec.decode_bit(ctx.report, 0):
        return None
    o = REPORT_ORDERS
    back = dec.decode_exp_golomb(o["back"])
    if back >= 1 << 31:
        raise ProtocolError(f"a report {back} frames back")
    frames = dec.decode_exp_golomb(o["frames"]) + 1
    unmeasured, lost, reinit, refreshed = (dec.decode_exp_golomb(o["count"]) for _ in range(4))
    if frames > 255 or max(unmeasured, lost, reinit, refreshed) > frames:
        raise ProtocolError(f"a report of {frames} frames counting {unmeasured}, {lost}, {reinit}, {refreshed}")
    p_mean = dec.decode_direct(15)
    p_min = p_mean - dec.decode_exp_golomb(o["psnr_spread"])
    ssim = dec.decode_direct(16) - 32767
    t50 = dec.decode_exp_golomb(o["time"])
    tmax = t50 + dec.decode_exp_golomb(o["time"])
    iters = dec.decode_exp_golomb(o["iterations"])
    if p_min < 0 or max(t50, tmax, iters) > 0xFFFF:
        raise ProtocolError(f"a report's PSNR min {p_min}, times {t50}, {tmax} or iterations {iters} out of range")
    scene, appearance = (dec.decode_direct(16) if dec.decode_direct(1) else None for _ in range(2))
    fields = ((last_seq - back) & MASK32, frames, frames - unmeasured, lost, reinit, refreshed,
              p_mean, p_min, ssim, t50, tmax, iters)
    return stats_of_fields(fields, 0, scene, appearance)


def _decode_kind(dec: RangeDecoder, ctx: _MessageContexts) -> FrameKind:
    if dec.decode_bit(ctx.lost, 0):
        return FrameKind.LOST
    return FrameKind.INTRA if dec.decode_bit(ctx.intra, 0) else FrameKind.PREDICTED


def _states_seq(dec: RangeDecoder, ctx: _MessageContexts, first_kind: FrameKind) -> bool:
    """Whether a message's first frame, of `first_kind`, states its sequence number (what follows)."""
    if first_kind is FrameKind.INTRA:
        return True
    return first_kind is FrameKind.LOST and bool(dec.decode_bit(ctx.stated, 0))


@dataclass(frozen=True)
class CodedFrame:
    """One frame as the encoder coded it: its number, kind, and capture time as the decoder will have it."""

    seq: int
    kind: FrameKind
    capture_ns: int


class ParameterEncoder(_SessionCoding):
    """Quantised parameter vectors in, FramesMessages out: `add(q, capture_ns)` codes one frame into the open
    message (`q` None: the face is lost), `flush()` closes it. With `bundle` K the caller flushes every K
    frames (`full`). A frame is intra when it is the session's first, the first after a face-lost frame, or,
    at the start of a message, when a decoder asked (`request_intra`) or when waiting for the next message
    would pass `info.intra_period` frames without one; so every intra frame that follows a predicted one
    opens its message, where a decoder that lost frames can start again. A message whose first frame is intra
    states that frame's full sequence number, and so does one that starts with a face-lost frame after a face
    frame, or RESTATE frames after the number was last stated: where a decoder finds its place."""

    def __init__(self, info: InfoMessage, bundle: int = 1):
        super().__init__(info)
        if not 1 <= int(bundle) <= MAX_BUNDLE:
            raise ValueError(f"bundle of {bundle} frames outside 1..{MAX_BUNDLE}")
        self.bundle = int(bundle)
        self.seq = 0                 # the next frame's sequence number
        self._pos = 0                # frames since the last intra frame
        self._requested = False
        self._model = None           # None: the next face frame is intra
        self._enc: RangeEncoder | None = None
        self._ctx: _MessageContexts | None = None
        self._first = 0              # the open message's first sequence number
        self._count = 0
        self._last_ns = None         # the previous frame's capture time as the decoder reconstructs it
        self._stated = None          # the sequence number last stated in a message
        self._last_lost = False
        self.report_bytes = 0        # the report's bytes in the message flushed last: those a decoder reads while
        #                              it decodes the report (RangeEncoder.position before and after)

    def request_intra(self) -> None:
        """The next message starts with an intra frame (e.g. a new decoder asked for one)."""
        self._requested = True

    @property
    def full(self) -> bool:
        return self._count >= self.bundle

    def next_is_intra(self) -> bool:
        if self._model is None or self._pos >= self.info.intra_period:   # (the latter: a bundle > the period)
            return True
        return self._count == 0 and (self._requested or self._pos + self.bundle > self.info.intra_period)

    def add(self, q, capture_ns: int) -> CodedFrame:
        """Code one frame (`q`: integer vector of info.n_coded values from Quantiser.quantise, the parameters then
        the appearance coefficients, or None when the face is lost) captured at `capture_ns` (Unix ns) into the
        open message."""
        if self._count >= MAX_BUNDLE:
            raise ValueError(f"a frames message holds at most {MAX_BUNDLE} frames: flush first")
        seq = self.seq
        if q is None:
            kind = FrameKind.LOST
        else:
            q = self._check(q)
            kind = FrameKind.INTRA if self.next_is_intra() else FrameKind.PREDICTED
        absolute = kind is FrameKind.INTRA or seq == 0      # else: relative to the previous frame's time
        nominal = self.nominal_ns(seq) if absolute else self._last_ns + self.period_ns
        deviation = int(round((int(capture_ns) - nominal) / MS))
        if abs(int(capture_ns) - nominal) <= TIME_TOLERANCE_MS * MS:
            deviation = 0                                   # on time, as far as a decoder needs to know
        if abs(deviation) > MAX_DEVIATION_MS:
            raise ValueError(f"capture time {capture_ns} ns is {deviation} ms from frame {seq}'s nominal time "
                             f"(at most {MAX_DEVIATION_MS}; is info.first_capture_ns set?)")
        if self._enc is None:
            self._enc, self._ctx, self._first = RangeEncoder(), _MessageContexts(), seq
        enc, ctx = self._enc, self._ctx
        enc.encode_bit(ctx.lost, 0, kind is FrameKind.LOST)
        if kind is not FrameKind.LOST:
            enc.encode_bit(ctx.intra, 0, kind is FrameKind.INTRA)
        if self._count == 0 and kind is not FrameKind.PREDICTED:
            state = kind is FrameKind.INTRA or not self._last_lost or self._stated is None \
                or ((seq - self._stated) & MASK32) >= RESTATE
            if kind is FrameKind.LOST:
                enc.encode_bit(ctx.stated, 0, state)
            if state:
                enc.encode_direct(seq, 32)                  # a decoder can find its place here
                self._stated = seq
        self._last_lost = kind is FrameKind.LOST
        _encode_time(enc, ctx, deviation)
        self._last_ns = nominal + deviation * MS
        if kind is FrameKind.INTRA:
            for i in range(self.n):
                enc.encode_exp_golomb(zigzag(q[i]), self.orders[i])
            self._model = _Model(q, self.weights)
            self._pos, self._requested = 0, False
        elif kind is FrameKind.PREDICTED:
            m = self._model
            pred = m.prediction()
            for i in range(self.n):
                _encode_residual(enc, m, i, q[i] - pred[i])
            m.update(q)
        else:
            self._model = None
            self._pos = 0
        self._pos += kind is not FrameKind.LOST
        self._count += 1
        self.seq = (seq + 1) & MASK32
        return CodedFrame(seq, kind, self._last_ns)

    def flush(self, report: StatsMessage | None = None) -> FramesMessage | None:
        """The message of the frames added since the last flush (None when there are none), carrying the
        encoder's `report` after them when one is given (its frames up to the message's last one at most)."""
        if self._enc is None:
            return None
        start = self._enc.position
        _encode_report(self._enc, self._ctx, report, (self.seq - 1) & MASK32)
        self.report_bytes = self._enc.position - start if report is not None else 0
        msg = FramesMessage.make(self.info.epoch, self._first, self._count, self._enc.finish())
        self._enc, self._ctx, self._count = None, None, 0
        return msg

    def quantise(self, x, deadzone: float = 0.0) -> np.ndarray:
        """Quantise p' for the next frame. With `deadzone` = theta > 0 (encoder-side rate control, the
        decoder needs nothing), a predicted frame's residual e = x/step - prediction is coded as
        sign(e) max(0, floor(|e| + 0.5 - theta)): small jitter around the prediction costs nothing, the
        error stays <= 0.5 + theta steps."""
        if deadzone <= 0.0 or self.next_is_intra():
            return self.quantiser.quantise(x)
        x = np.asarray(x, dtype=np.float64).reshape(self.n)
        if not np.all(np.isfinite(x)):
            raise ValueError(f"cannot quantise non-finite parameters {x}")
        pred = np.array(self._model.prediction(), dtype=np.float64)
        e = x / self.quantiser.steps - pred
        r = np.sign(e) * np.maximum(0.0, np.floor(np.abs(e) + 0.5 - deadzone))
        lim = self.quantiser.limits
        return np.clip(pred + r, -lim, lim).astype(np.int64)

    def _check(self, q) -> list[int]:
        a = np.asarray(q)
        if a.shape != (self.n,) or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"expected {self.n} integers (Quantiser.quantise), got {a.dtype} {a.shape}")
        out = [int(x) for x in a]
        for i, (x, lim) in enumerate(zip(out, self.limits)):
            if abs(x) > lim:
                raise ValueError(f"quantised {self.info.coded_names[i]} = {x} outside +-{lim}")
        return out


@dataclass(frozen=True)
class DecodedEntry:
    """One frame of a decoded message: its number, kind (None: not decodable - a predicted frame while
    waiting for an intra one, or after a corrupt part), quantised values (INTRA/PREDICTED) and capture time
    (None when it cannot be reconstructed)."""

    seq: int
    kind: FrameKind | None
    q: np.ndarray | None
    capture_ns: int | None


class ParameterDecoder(_SessionCoding):
    """FramesMessages in, in sequence order; per frame its kind, quantised values and capture time out.

    `resolve(msg, now)` finds a message's full first sequence number (its low 5 bits, the decoder's
    expectation and the time since the last message bound the candidates; the CRC-8 keyed by the epoch picks
    one), or None for a message of another epoch or a damaged one. `decode(msg, seq)` then decodes it. After a
    gap, a face-lost frame or a corrupt message, predicted frames are not decodable until the next intra
    frame: the face freezes, the state is never corrupted. Duplicates and late messages are ignored."""

    def __init__(self, info: InfoMessage):
        super().__init__(info)
        self.waiting_for_intra = True
        self.expected: int | None = None    # the next sequence number in order (None before the first message)
        self._newest: int | None = None     # the end of the newest message resolved so far
        self._newest_at: float | None = None
        self._recent: deque[int] = deque(maxlen=RECENT_ANCHORS)   # the ends of the last messages resolved
        self.frames_decoded = 0
        self.frames_missing = 0             # sequence numbers never seen
        self.frames_skipped = 0             # received but not decodable (waiting for an intra frame)
        self.frames_stale = 0               # duplicates and late arrivals
        self.last_q = None
        self._pos = 0
        self._model = None
        self._last_ns: int | None = None    # the previous frame's capture time, when it was decoded
        self.report: StatsMessage | None = None   # the encoder's report in the message decoded last
        self.report_bytes = 0               # ... its bytes in that message, as the encoder counted them

    # ---- where a message belongs ------------------------------------------------------------------
    @property
    def placed(self) -> bool:
        """Whether a message was placed yet (before that, only one that states its number can be)."""
        return self._newest is not None

    def states_seq(self, msg: FramesMessage) -> bool:
        """Whether `msg`'s first frame states its full sequence number."""
        return self._stated_seq(msg) is not None

    def resolve(self, msg: FramesMessage, now: float | None = None) -> int | None:
        """The full sequence number of `msg`'s first frame, or None when no candidate's check holds."""
        if self._newest is not None:
            elapsed = 0.0 if now is None or self._newest_at is None else max(0.0, now - self._newest_at)
            ahead = SEQ_MOD + int(math.ceil(2.0 * elapsed * self.info.fps))      # frames that may have gone
            d = (msg.seq_low - self._newest + SEQ_MOD // 2) % SEQ_MOD - SEQ_MOD // 2  # nearest: -16 .. 15
            while d <= ahead:
                seq = (self._newest + d) & MASK32
                if msg.matches(self.info.epoch, seq):
                    return self._note(seq, msg, now)
                d += SEQ_MOD
        seq = self._stated_seq(msg)              # an intra frame first: its number is in the stream
        if seq is not None and msg.matches(self.info.epoch, seq):
            return self._note(seq, msg, now)
        # A foreign or damaged message that passed its check at a candidate ahead (1/256 per candidate) moved
        # the newest end forward; the real stream's next messages are then more than 16 behind it and would
        # fail at every candidate. So they are also tried near the ends of the last messages resolved.
        for anchor in reversed(self._recent):
            if anchor == self._newest:
                continue
            seq = (anchor + (msg.seq_low - anchor + SEQ_MOD // 2) % SEQ_MOD - SEQ_MOD // 2) & MASK32
            if msg.matches(self.info.epoch, seq):
                return self._note(seq, msg, now)
        return None

    def _note(self, seq: int, msg: FramesMessage, now) -> int:
        end = (seq + msg.count) & MASK32
        if end not in self._recent:
            self._recent.append(end)
        if self._newest is None or seq_at_or_after(end, self._newest):
            self._newest, self._newest_at = end, now
        return seq

    @staticmethod
    def _stated_seq(msg: FramesMessage) -> int | None:
        """The sequence number the first frame states (32 direct bits after its kind), else None."""
        try:
            dec, ctx = RangeDecoder(msg.coded), _MessageContexts()
            kind = _decode_kind(dec, ctx)
            return dec.decode_direct(32) if _states_seq(dec, ctx, kind) else None
        except CodingError:
            return None

    def distrust(self) -> None:
        """The state may hold a foreign or damaged message's values (a corrupt message, or two different
        messages for one frame): predicted frames are not decoded until the next intra frame."""
        self.waiting_for_intra = True
        self._model, self._last_ns = None, None

    # ---- decoding ---------------------------------------------------------------------------------
    def decode(self, msg: FramesMessage, seq: int) -> list[DecodedEntry]:
        """The frames of `msg` (whose first frame is `seq`, from `resolve`), in order; [] for a duplicate or a
        late message. Raises ProtocolError for a corrupt one (its frames are then lost; wait for intra).
        `report` is then the encoder's report the message carried, or None (none, or not decodable: it follows
        the frames), and `report_bytes` its bytes in the message."""
        self.report, self.report_bytes = None, 0
        if self.expected is not None:
            d = (seq - self.expected) & MASK32
            if d >= 1 << 31:
                self.frames_stale += msg.count
                return []
            if d > 0:
                self.frames_missing += d
                self.waiting_for_intra = True
                self._last_ns = None
        self.expected = (seq + msg.count) & MASK32
        try:
            return self._decode_stream(msg, seq)
        except (CodingError, ProtocolError) as e:
            self.distrust()                          # the model may hold what it decoded before the fault
            self.report, self.report_bytes = None, 0
            raise ProtocolError(f"frames {seq}..{seq + msg.count - 1}: {e}") from None

    def _decode_stream(self, msg: FramesMessage, seq: int) -> list[DecodedEntry]:
        dec, ctx = RangeDecoder(msg.coded), _MessageContexts()
        out = []
        for j in range(msg.count):
            s = (seq + j) & MASK32
            kind = _decode_kind(dec, ctx)
            if kind is FrameKind.PREDICTED and (self.waiting_for_intra or self._model is None):
                self.frames_skipped += msg.count - j     # the rest needs this frame's model: not decodable
                out += [DecodedEntry((seq + k) & MASK32, None, None, None) for k in range(j, msg.count)]
                self._last_ns = None
                return out
            if j == 0 and _states_seq(dec, ctx, kind) and dec.decode_direct(32) != seq:
                raise ProtocolError("the first frame states another sequence number")
            deviation = _decode_time(dec, ctx)
            if kind is FrameKind.INTRA or s == 0:
                capture = self.nominal_ns(s) + deviation * MS
            elif self._last_ns is not None:
                capture = self._last_ns + self.period_ns + deviation * MS
            else:
                capture = None                           # relative to a frame this decoder does not have
            self._last_ns = capture
            q = None
            if kind is FrameKind.INTRA:
                q = self._decode_intra(dec)
                self._pos = 0
                self.waiting_for_intra = False
            elif kind is FrameKind.PREDICTED:
                if self._pos + 1 >= self.info.intra_period:
                    raise ProtocolError(f"frame {s}: {self._pos + 1} frames after an intra frame, past the intra "
                                        f"period {self.info.intra_period}")
                q = self._decode_predicted(dec)
                self._pos += 1
            else:
                self.waiting_for_intra = True
                self._model = None
            if q is not None:
                self.frames_decoded += 1
                self.last_q = np.array(q, dtype=np.int64)
            out.append(DecodedEntry(s, kind, None if q is None else np.array(q, dtype=np.int64), capture))
        start = dec.position
        self.report = _decode_report(dec, ctx, (seq + msg.count - 1) & MASK32)
        self.report_bytes = dec.position - start if self.report is not None else 0
        dec.check_consumed()
        return out

    def dequantise(self, entry: DecodedEntry) -> np.ndarray | None:
        """p' of a decoded frame, then its appearance coefficients (float64, bit-identical to the encoder's
        Quantiser.dequantise), or None."""
        return None if entry.q is None else self.quantiser.dequantise(entry.q)

    def _decode_intra(self, dec: RangeDecoder) -> list[int]:
        q = [unzigzag(dec.decode_exp_golomb(self.orders[i])) for i in range(self.n)]
        self._check_range(q)
        self._model = _Model(q, self.weights)
        return q

    def _decode_predicted(self, dec: RangeDecoder) -> list[int]:
        m = self._model
        pred = m.prediction()
        q = [pred[i] + _decode_residual(dec, m, i) for i in range(self.n)]
        self._check_range(q)
        m.update(q)
        return q

    def _check_range(self, q) -> None:
        for i, (x, lim) in enumerate(zip(q, self.limits)):
            if abs(x) > lim:
                raise ProtocolError(f"decoded {self.info.coded_names[i]} = {x} outside +-{lim}")
