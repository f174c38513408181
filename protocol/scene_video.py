"""The epoch's scenes as one low-delay AV1 video (the scene around the face, paper Sec. VI.C): the first scene is an
AV1 key frame, each refresh an inter frame predicted from the scenes before it, so a refresh pays only for what
changed around the face (a body that moved, someone who sat down) instead of a whole still picture.

On franck (five scenes of a minute, the same cuts) a refresh took 200-730 B as an inter frame against 990-1740 B
as an AVIF still at about the same PSNR over what the decoder shows (2026-12-24, /work/exp/chain_eval.py).

  * `SceneChainEncoder` (the encoder): SVT-AV1 in its low-delay prediction structure at one constant QP for the
    chain, chosen at the key frame by bisection to reach the key's target PSNR; the encoder decodes its own
    packets with dav1d, so its copy of each scene is bit for bit the decoder's.
  * `SceneDecoder` (the decoder): still pictures (protocol.texture) and AV1 chains; a scene predicted from scenes
    it has not decoded waits for them (they come again on a query or a re-publication), older ones and repeats
    are dropped. Malformed input raises ProtocolError only.
  * `av1_dimensions`: the frame size an AV1 key frame's sequence header declares, read before anything is
    decoded (no decompression bombs: a key must declare the message's size, and every decoded frame of its
    chain must have it).
"""
from __future__ import annotations

import fractions
import functools
import os

import numpy as np

from common.quality import psnr
from common.scheduling import no_realtime
from protocol.messages import CODEC_AV1, MAX_TEXTURE_BYTES, ProtocolError, SceneMessage, number_after
from protocol.texture import decode_texture

os.environ.setdefault("SVT_LOG", "1")    # SVT-AV1 prints its whole configuration at its default log level
SVT_PRESET = 8            # SVT-AV1's speed (0 slowest .. 13): a 360 x 288 key frame and its coding ~30 ms at 8
MIN_QP, MAX_QP = 1, 63    # SVT-AV1's QP range (its qindex / 4)
# The key frame's qindex below the chain's (SVT-AV1's key-frame-qindex-offset, -64 .. 63): the key, ~10 QP finer,
# holds what every refresh predicts from. Franck's five scenes of a minute at a 36 dB key: key 1600 B at 36.0 dB
# (AVIF 1793 B at 36.2), the four refreshes 2139 B at 33.7 dB mean (AVIF 4726 B at 33.5); -60: key 2065 B, the
# refreshes 2198 B at 33.8 dB
KEY_QINDEX_OFFSET = -40
MIN_KEY_QINDEX_OFFSET = -64
# The key's rim (start_chain's `rim`: where the face fades into the scene) may lie this far below the target: a
# key whose rim is far coarser - the hard edge where the covered part was flattened, against a plain room - is made
# finer there (the embedded default: rim 24.3 dB against 38.3 dB elsewhere; the key 490 -> 670 B, the face over
# its outline 28.66 -> 28.91 dB). Detail alone leaves the rim a few dB worse (franck's hair: 32.1 against 36.0
# dB), and making that finer bought nothing (1600 -> 1968 B at a 3 dB slack, the face within 0.02 dB)
RIM_SLACK_DB = 6.0
MAX_PENDING = 64          # scenes a decoder holds while it waits for the ones they are predicted from
_OBU_SEQUENCE_HEADER = 1


@functools.cache
def available() -> bool:
    """Whether this PyAV can code scene chains (SVT-AV1 to encode, dav1d to decode)."""
    try:
        import av
        av.CodecContext.create("libsvtav1", "w")
        av.CodecContext.create("libdav1d", "r")
        return True
    except Exception:
        return False


def _decoder():
    import av
    try:
        d = av.CodecContext.create("libdav1d", "r")
    except Exception as e:
        raise ProtocolError(f"this decoder cannot decode AV1 scenes ({e})") from None
    d.thread_count = 1
    d.options = {"max_frame_delay": "1"}     # a frame out for every temporal unit in: no frame held back
    return d


def _decode_unit(decoder, data: bytes, width: int, height: int) -> np.ndarray:
    """The one frame temporal unit `data` shows, RGB uint8 (height, width, 3); ProtocolError otherwise."""
    import av
    try:
        frames = [f for f in decoder.decode(av.Packet(data))]
    except (av.FFmpegError, ValueError) as e:
        raise ProtocolError(f"undecodable AV1 scene: {e}") from None
    if len(frames) != 1:
        raise ProtocolError(f"an AV1 scene that shows {len(frames)} frames (one expected)")
    if (frames[0].width, frames[0].height) != (width, height):
        raise ProtocolError(f"decoded AV1 scene is {frames[0].width}x{frames[0].height}, declared {width}x{height}")
    return frames[0].to_ndarray(format="rgb24")


# ---- the sequence header (AV1 spec 5.5.1) ---------------------------------------------------------
class _Bits:
    def __init__(self, data: bytes):
        self.data, self.pos = data, 0

    def f(self, n: int) -> int:
        if self.pos + n > 8 * len(self.data):
            raise ProtocolError("AV1 sequence header runs past its OBU")
        v = 0
        for _ in range(n):
            v = (v << 1) | ((self.data[self.pos >> 3] >> (7 - (self.pos & 7))) & 1)
            self.pos += 1
        return v

    def uvlc(self) -> int:
        zeros = 0
        while not self.f(1):
            zeros += 1
            if zeros >= 32:
                raise ProtocolError("AV1 sequence header: uvlc() of 32 leading zeros")
        return self.f(zeros) + (1 << zeros) - 1


def _leb128(data: bytes, i: int) -> tuple[int, int]:
    value = 0
    for k in range(8):
        if i >= len(data):
            raise ProtocolError("AV1 stream: an OBU size runs past the data")
        b = data[i]
        value |= (b & 0x7F) << (7 * k)
        i += 1
        if not b & 0x80:
            return value, i
    raise ProtocolError("AV1 stream: an OBU size of more than 8 bytes")


def _obus(data: bytes):
    """(obu_type, payload) of each OBU of a temporal unit in the low-overhead format (every OBU but the last
    carries its size)."""
    i = 0
    while i < len(data):
        head = data[i]
        if head & 0x80:
            raise ProtocolError("AV1 stream: OBU forbidden bit set")
        kind, extension, has_size = (head >> 3) & 0xF, (head >> 2) & 1, (head >> 1) & 1
        i += 1 + extension
        if has_size:
            size, i = _leb128(data, i)
        else:
            size = len(data) - i
        if i + size > len(data):
            raise ProtocolError(f"AV1 stream: an OBU of {size} bytes runs past the data")
        yield kind, data[i:i + size]
        i += size


def av1_dimensions(data: bytes) -> tuple[int, int] | None:
    """(max frame width, height) of the temporal unit's sequence header, or None when it has none (an inter
    frame). ProtocolError when the stream or the header is malformed."""
    for kind, payload in _obus(bytes(data)):
        if kind != _OBU_SEQUENCE_HEADER:
            continue
        b = _Bits(payload)
        b.f(3)                                      # seq_profile
        b.f(1)                                      # still_picture
        if b.f(1):                                  # reduced_still_picture_header
            b.f(5)
        else:
            decoder_model = False
            if b.f(1):                              # timing_info_present_flag
                b.f(32), b.f(32)                    # num_units_in_display_tick, time_scale
                if b.f(1):                          # equal_picture_interval
                    b.uvlc()
                decoder_model = bool(b.f(1))
                if decoder_model:
                    delay_bits = b.f(5) + 1         # buffer_delay_length_minus_1
                    b.f(32), b.f(5), b.f(5)
            display_delay = b.f(1)
            for _ in range(b.f(5) + 1):             # operating points
                b.f(12)
                if b.f(5) > 7:                      # seq_level_idx
                    b.f(1)
                if decoder_model and b.f(1):
                    b.f(delay_bits), b.f(delay_bits), b.f(1)
                if display_delay and b.f(1):
                    b.f(4)
        wb, hb = b.f(4) + 1, b.f(4) + 1
        return b.f(wb) + 1, b.f(hb) + 1
    return None


# ---- encoder side -------------------------------------------------------------------------------
def _svt(width: int, height: int, qp: int, key_offset: int = KEY_QINDEX_OFFSET):
    import av
    c = av.CodecContext.create("libsvtav1", "w")
    c.width, c.height, c.pix_fmt = int(width), int(height), "yuv420p"
    c.time_base, c.framerate = fractions.Fraction(1, 25), 25     # nominal: no rate control reads them
    # low delay (one frame in, its packet out), one QP for every inter frame and the key's fixed offset from it,
    # no temporal filtering or look-ahead, a single layer (no per-layer QP offsets), no key frame but the first
    c.options = {"preset": str(SVT_PRESET), "g": "100000",
                 "svtav1-params": f"pred-struct=1:rc=0:qp={int(qp)}:enable-tf=0:lookahead=0:hierarchical-levels=0"
                                  f":use-fixed-qindex-offsets=1:key-frame-qindex-offset={int(key_offset)}"}
    with no_realtime():                  # SVT-AV1 as root makes its threads and the caller real-time
        c.open()
    return c


class SceneChainEncoder:
    """One chain of scenes of (width, height) at `qp`: `encode(rgb)` -> (temporal unit bytes, the decoded RGB
    image, as every decoder will have it; also kept as `last`). The first frame is the key (`key_bytes`)."""

    def __init__(self, width: int, height: int, qp: int, key_offset: int = KEY_QINDEX_OFFSET):
        self.width, self.height, self.qp, self.key_offset = int(width), int(height), int(qp), int(key_offset)
        self._svt = _svt(width, height, qp, key_offset)
        self._dav1d = _decoder()
        self.frames = 0
        self.bytes = 0
        self.key_bytes = 0
        self.last: np.ndarray | None = None

    def encode(self, rgb: np.ndarray) -> tuple[bytes, np.ndarray]:
        import av
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24").reformat(format="yuv420p")
        frame.pts = self.frames
        data = b"".join(bytes(p) for p in self._svt.encode(frame))
        if not data:                                 # pragma: no cover - the low-delay structure holds none back
            raise RuntimeError("SVT-AV1 held a scene back")
        self.frames += 1
        self.bytes += len(data)
        self.key_bytes = self.key_bytes or len(data)
        self.last = _decode_unit(self._dav1d, data, self.width, self.height)
        return data, self.last

    def close(self) -> None:
        if self._svt is not None:
            try:
                for _ in self._svt.encode(None):     # the end of the stream (SVT-AV1 complains without it)
                    pass
            except Exception:                        # pragma: no cover - nothing is left to lose
                pass
            self._svt = None

    def __del__(self):
        self.close()


def start_chain(rgb: np.ndarray, mask: np.ndarray | None, target_psnr: float,
                max_bytes: int = MAX_TEXTURE_BYTES, rim: np.ndarray | None = None
                ) -> tuple[SceneChainEncoder, bytes, np.ndarray]:
    """A new chain whose key frame is `rgb` at the largest QP (fewest bytes) whose PSNR over `mask` reaches
    `target_psnr` within `max_bytes` (bisection; each trial is a chain of its own, closed at once, and the one
    chosen is coded again as the chain that goes on):
    (the chain, the key's bytes, its decoded image). The refreshes that follow are coded at that QP, the key
    KEY_QINDEX_OFFSET finer; where the PSNR over `rim` (None: no such part) stays more than RIM_SLACK_DB below
    the target, the key alone is made finer still, in steps of 8 qindex down to the offset's limit (-64)."""
    h, w = rgb.shape[:2]
    trials = {}
    rim = rim if rim is not None and rim.any() else None

    def trial(qp, offset=KEY_QINDEX_OFFSET):
        if (qp, offset) not in trials:         # a chain of its own, closed at once: one encoder alive at a time
            chain = SceneChainEncoder(w, h, qp, offset)
            data, decoded = chain.encode(rgb)
            chain.close()
            trials[qp, offset] = (len(data), decoded, psnr(rgb, decoded, mask))
        return trials[qp, offset]

    def good(qp, offset=KEY_QINDEX_OFFSET):
        size, _, quality = trial(qp, offset)
        return quality >= target_psnr and size <= max_bytes

    lo, hi = MIN_QP, MAX_QP                  # the answer: the largest good QP (PSNR falls as the QP grows)
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if good(mid):
            lo = mid
        else:
            hi = mid - 1
    qp, offset = lo, KEY_QINDEX_OFFSET
    while qp < MAX_QP and not good(qp) and trial(qp)[0] > max_bytes:   # out of reach: the best that fits
        qp = min(MAX_QP, qp + 4)
    rim_target = target_psnr - RIM_SLACK_DB
    while rim is not None and offset > MIN_KEY_QINDEX_OFFSET and psnr(rgb, trial(qp, offset)[1], rim) < rim_target:
        finer = max(MIN_KEY_QINDEX_OFFSET, offset - 8)
        if trial(qp, finer)[0] > max_bytes:
            break
        offset = finer
    chain = SceneChainEncoder(w, h, qp, offset)      # the choice, coded again as the chain that goes on
    data, decoded = chain.encode(rgb)
    return chain, data, decoded


# ---- decoder side -------------------------------------------------------------------------------
class SceneDecoder:
    """An epoch's scenes, decoded in the order they are predicted in. `offer(message)` -> the scenes it makes
    decodable, [(message, RGB image)] in number order: none for a repeat of one decoded already or one that waits
    for scenes of its chain not yet decoded (`waiting` then says so), the message itself for a still picture or a
    key frame newer than the current scene, and after a missing scene has come, it and the ones that waited for
    it. ProtocolError for a malformed scene or one older than the current."""

    def __init__(self):
        self.current: int | None = None     # the number of the scene decoded last
        self._key: int | None = None        # the key of the AV1 chain decoded, while one is
        self._size = None
        self._dav1d = None
        self._pending: dict[int, SceneMessage] = {}

    @property
    def waiting(self) -> bool:
        return bool(self._pending)

    def offer(self, msg: SceneMessage) -> list[tuple[SceneMessage, np.ndarray]]:
        width, height = msg.picture_size       # SceneMessage holds them (and its bytes) to the caps
        if self.current is not None and not number_after(msg.number, self.current):
            if msg.number == self.current or (msg.codec == CODEC_AV1 and msg.key == self._key):
                return []                       # a repeat, or an earlier part of the chain decoded
            raise ProtocolError(f"scene {msg.number} is older than scene {self.current}")
        if msg.codec != CODEC_AV1:
            image = decode_texture(msg)
            self._reset(msg.number)
            self._drop_pending()
            return [(msg, image)]
        if msg.is_key:
            size = av1_dimensions(msg.data)
            if size != (width, height):
                raise ProtocolError(f"AV1 key scene declares {size}, the message {width}x{height}"
                                    if size else "an AV1 key scene without its sequence header")
        self._pending[msg.number] = msg
        if len(self._pending) > MAX_PENDING:
            self._pending.pop(min(self._pending, key=lambda n: (n - msg.number) & 0xFFFF))
        return self._advance()

    def _advance(self) -> list:
        out = []
        keys = [m for m in self._pending.values() if m.is_key]
        if keys:                                   # the newest key: what came before it is not needed
            newest = keys[0]
            for m in keys[1:]:
                if number_after(m.number, newest.number):
                    newest = m
            del self._pending[newest.number]
            self._reset(None)
            self._dav1d, self._key, self._size = _decoder(), newest.key, newest.picture_size
            out.append((newest, self._decode(newest)))
        while self._key is not None:
            nxt = self._pending.pop((self.current + 1) & 0xFFFF, None)
            if nxt is None:
                break
            if nxt.key != self._key or nxt.picture_size != self._size:
                self._reset(self.current)          # another chain's scene under this number: it cannot decode
                raise ProtocolError(f"scene {nxt.number} (key {nxt.key}, {nxt.picture_size}) does not continue the "
                                    f"chain of key {self._key}")
            out.append((nxt, self._decode(nxt)))
        self._drop_pending()
        return out

    def _decode(self, msg: SceneMessage) -> np.ndarray:
        try:
            image = _decode_unit(self._dav1d, msg.data, *msg.picture_size)
        except ProtocolError:
            self._reset(self.current)              # the chain's state is lost with it
            raise
        self.current = msg.number
        return image

    def _reset(self, current) -> None:
        self.current, self._key, self._size, self._dav1d = current, None, None, None

    def _drop_pending(self) -> None:
        if self.current is not None:
            for n in [n for n in self._pending if not number_after(n, self.current)]:
                del self._pending[n]
