"""Intra/predicted coding of quantised animation parameters, in the style of MPEG-4 FAP coding.

Paper Sec. II (the parameters p', Eq. 6, are what travels). Intra frames carry absolute values; predicted
frames carry the residual from the previous decoded frame through context-adaptive range coding whose
state resets at every intra frame, so a decoder can start at any intra frame. protocol/README.md specifies it.
"""
from __future__ import annotations

import time

import numpy as np

from protocol.entropy import CodingError, RangeDecoder, RangeEncoder, unzigzag, zigzag
from protocol.messages import (FLAG_FACE_LOST, FLAG_INTRA, FLAG_TEXTURE_REFRESH_PENDING, FrameMessage,
                               InfoMessage, ProtocolError)

MASK32 = 0xFFFFFFFF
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
    predictor weight and intra order."""

    def __init__(self, info: InfoMessage):
        self.info = info
        self.n = info.n_params
        self.quantiser = info.quantiser
        self.limits = [int(x) for x in info.quantiser.limits]
        self.weights = [e.predictor for e in info.quantiser.entries]
        self.orders = [e.intra_order for e in info.quantiser.entries]


class ParameterEncoder(_SessionCoding):
    """Quantised parameter vectors in, FrameMessages out. An intra frame is sent on the first frame, every
    `info.intra_period` frames, after a face-lost frame, and when asked (`force_intra`, `request_intra`)."""

    def __init__(self, info: InfoMessage):
        super().__init__(info)
        self.seq = 0
        self._pos = 0
        self._force = True
        self._model = None

    def request_intra(self) -> None:
        """The next coded frame will be intra (e.g. a new decoder asked for one)."""
        self._force = True

    def next_is_intra(self, force_intra: bool = False) -> bool:
        return force_intra or self._force or self._model is None or self._pos >= self.info.intra_period

    def encode(self, q, force_intra: bool = False, capture_ns: int | None = None, face_lost: bool = False,
               texture_refresh_pending: bool = False) -> FrameMessage:
        """Code one frame. `q`: integer vector (Quantiser.quantise) of info.n_params values, ignored when
        `face_lost` (the frame then carries no parameters and the next one is intra)."""
        capture_ns = time.time_ns() if capture_ns is None else int(capture_ns)
        extra = FLAG_TEXTURE_REFRESH_PENDING if texture_refresh_pending else 0
        seq = self.seq
        self.seq = (self.seq + 1) & MASK32
        if face_lost:
            self._force = True
            self._pos = 0
            return FrameMessage(seq, self.info.epoch, capture_ns, FLAG_FACE_LOST | extra, 0, b"")
        q = self._check(q)
        enc = RangeEncoder()
        if self.next_is_intra(force_intra):
            for i in range(self.n):
                enc.encode_exp_golomb(zigzag(q[i]), self.orders[i])
            self._model = _Model(q, self.weights)
            self._pos, self._force = 0, False
            flags = FLAG_INTRA
        else:
            m = self._model
            pred = m.prediction()
            for i in range(self.n):
                _encode_residual(enc, m, i, q[i] - pred[i])
            m.update(q)
            flags = 0
        msg = FrameMessage(seq, self.info.epoch, capture_ns, flags | extra, self._pos, enc.finish())
        self._pos += 1
        return msg

    def quantise(self, x, deadzone: float = 0.0, force_intra: bool = False) -> np.ndarray:
        """Quantise p' for the next frame. With `deadzone` = theta > 0 (encoder-side rate control, the
        decoder needs nothing), a predicted frame's residual e = x/step - prediction is coded as
        sign(e) max(0, floor(|e| + 0.5 - theta)): small jitter around the prediction costs nothing, the
        error stays <= 0.5 + theta steps."""
        if deadzone <= 0.0 or self.next_is_intra(force_intra):
            return self.quantiser.quantise(x)
        x = np.asarray(x, dtype=np.float64).reshape(self.n)
        if not np.all(np.isfinite(x)):
            raise ValueError(f"cannot quantise non-finite parameters {x}")
        pred = np.array(self._model.prediction(), dtype=np.float64)
        e = x / self.quantiser.steps - pred
        r = np.sign(e) * np.maximum(0.0, np.floor(np.abs(e) + 0.5 - deadzone))
        lim = self.quantiser.limits
        return np.clip(pred + r, -lim, lim).astype(np.int64)

    def encode_values(self, x, deadzone: float = 0.0, force_intra: bool = False, **kw):
        """Quantise (see `quantise`) and code p'; returns (FrameMessage, q)."""
        q = self.quantise(x, deadzone, force_intra)
        return self.encode(q, force_intra=force_intra, **kw), q

    def _check(self, q) -> list[int]:
        a = np.asarray(q)
        if a.shape != (self.n,) or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"expected {self.n} integers (Quantiser.quantise), got {a.dtype} {a.shape}")
        out = [int(x) for x in a]
        for i, (x, lim) in enumerate(zip(out, self.limits)):
            if abs(x) > lim:
                raise ValueError(f"quantised {self.info.names[i]} = {x} outside +-{lim}")
        return out


class ParameterDecoder(_SessionCoding):
    """FrameMessages in (in sequence order), quantised vectors out. After a gap in the sequence numbers,
    a face-lost frame or a corrupt frame it returns None until the next intra frame: the face freezes,
    the state is never corrupted. Duplicates and frames older than the last one are ignored (None)."""

    def __init__(self, info: InfoMessage):
        super().__init__(info)
        self.waiting_for_intra = True
        self.last_seq = None
        self.frames_decoded = 0
        self.frames_missing = 0      # sequence numbers never seen
        self.frames_skipped = 0      # received but not decodable (waiting for an intra frame)
        self.frames_stale = 0        # duplicates and late arrivals
        self.last_q = None
        self._pos = 0
        self._model = None

    def decode(self, msg: FrameMessage) -> np.ndarray | None:
        """Dequantised p' (float64, bit-identical to the encoder's Quantiser.dequantise) or None."""
        q = self.decode_q(msg)
        return None if q is None else self.quantiser.dequantise(q)

    def decode_q(self, msg: FrameMessage) -> np.ndarray | None:
        """The quantised vector (int64) of `msg`, or None (waiting for an intra frame, face lost, stale)."""
        if msg.epoch != self.info.epoch:
            raise ProtocolError(f"frame of encoder epoch {msg.epoch:08x}, info is epoch {self.info.epoch:08x}")
        if self.last_seq is not None:
            d = (msg.seq - self.last_seq) & MASK32
            if d == 0 or d >= 1 << 31:
                self.frames_stale += 1
                return None
            if d > 1:
                self.frames_missing += d - 1
                self.waiting_for_intra = True
        self.last_seq = msg.seq
        if msg.face_lost:
            self.waiting_for_intra = True
            return None
        if not msg.intra:
            if self.waiting_for_intra:
                self.frames_skipped += 1
                return None
            if msg.intra_pos != self._pos + 1:
                self.waiting_for_intra = True
                raise ProtocolError(f"frame {msg.seq}: intra position {msg.intra_pos}, expected {self._pos + 1}")
        if msg.intra_pos >= self.info.intra_period:
            self.waiting_for_intra = True
            raise ProtocolError(f"frame {msg.seq}: intra position {msg.intra_pos} past the intra period "
                                f"{self.info.intra_period}")
        try:
            q = self._decode_intra(msg.coded) if msg.intra else self._decode_predicted(msg.coded)
        except (CodingError, ProtocolError) as e:
            self.waiting_for_intra = True
            raise ProtocolError(f"frame {msg.seq}: {e}") from None
        self._pos = msg.intra_pos
        self.waiting_for_intra = False
        self.frames_decoded += 1
        out = np.array(q, dtype=np.int64)
        self.last_q = out
        return out.copy()

    def _decode_intra(self, coded: bytes) -> list[int]:
        dec = RangeDecoder(coded)
        q = [unzigzag(dec.decode_exp_golomb(self.orders[i])) for i in range(self.n)]
        dec.check_consumed()
        self._check_range(q)
        self._model = _Model(q, self.weights)
        return q

    def _decode_predicted(self, coded: bytes) -> list[int]:
        dec = RangeDecoder(coded)
        m = self._model
        pred = m.prediction()
        q = [pred[i] + _decode_residual(dec, m, i) for i in range(self.n)]
        dec.check_consumed()
        self._check_range(q)
        m.update(q)
        return q

    def _check_range(self, q) -> None:
        for i, (x, lim) in enumerate(zip(q, self.limits)):
            if abs(x) > lim:
                raise ProtocolError(f"decoded {self.info.names[i]} = {x} outside +-{lim}")
