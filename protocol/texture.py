"""The texture and scene messages' images: AVIF/WebP/JPEG compression with an automatic quality choice, and a
bomb-proof decoder (declared size checked before decoding, decoded size verified).

The one-time texture of a model-based coder (paper Sec. II, Fig. 1; texture space of Sec. VI.A) and the scene
image around the face (Sec. VI.C).
"""
from __future__ import annotations

import functools
import struct
from dataclasses import dataclass

import cv2
import numpy as np

from common.quality import psnr
from common.texture_space import CURRENT_CONVENTION
from common.warp import normaliser
from protocol.messages import (CODEC_AVIF, CODEC_JPEG, CODEC_NAMES, CODEC_WEBP, MAX_TEXTURE_BYTES,
                               MAX_TEXTURE_PIXELS, AppearanceMessage, ProtocolError, SceneMessage, TextureMessage,
                               appearance_tiles)

TARGET_PSNR_DB = 38.0      # the texture's own PSNR (decoded vs original, over the mask)
MAX_BYTES = 20_000         # size budget of the compressed texture
_CODEC_IDS = {"webp": CODEC_WEBP, "jpeg": CODEC_JPEG, "jpg": CODEC_JPEG, "avif": CODEC_AVIF}
PICTURE_CODECS = ("avif", "webp", "jpeg")
# libavif's speed (0 slowest .. 10): at 6 an AVIF of the scene or the texture is 6-26 % smaller than a WebP of
# the same PSNR over what the decoder shows (franck, 2026-12-23); at 8 and above it is no smaller than WebP
AVIF_SPEED = 6
AVIF_SCOUT_SPEED = 9          # choose_quality's first, rough search
AVIF_SCOUT_RANGE = 16         # qualities below the scout's answer the real search looks at


@functools.cache
def avif_available() -> bool:
    """Whether this OpenCV writes and reads AVIF (opencv-python-headless 5.x wheels do, through libavif)."""
    try:
        ok, buf = cv2.imencode(".avif", np.full((16, 16, 3), 128, np.uint8), [cv2.IMWRITE_AVIF_QUALITY, 50])
        return bool(ok) and cv2.imdecode(buf, cv2.IMREAD_COLOR) is not None
    except (cv2.error, AttributeError):
        return False


def picture_codec() -> str:
    """The codec the encoder's pictures (texture, scene) use: AVIF where this OpenCV has it, else WebP."""
    return "avif" if avif_available() else "webp"


@dataclass(frozen=True)
class TextureChoice:
    """The quality picked for a texture and what it gives."""

    codec: str
    quality: int
    size_bytes: int
    psnr_db: float
    data: bytes
    meets_target: bool      # psnr >= target and size <= budget


def texture_mask(width: int, height: int, convention=CURRENT_CONVENTION) -> np.ndarray:
    """The pixels of standard texture space covered by the face (common.warp's Normaliser mask)."""
    return normaliser((width, height), colour=True, convention=convention).mask


def _compress(rgb: np.ndarray, codec: str, quality: int, speed: int | None = None) -> bytes:
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if codec == "webp":
        ok, buf = cv2.imencode(".webp", bgr, [cv2.IMWRITE_WEBP_QUALITY, int(quality)])
    elif codec == "avif":
        ok, buf = cv2.imencode(".avif", bgr, [cv2.IMWRITE_AVIF_QUALITY, int(quality), cv2.IMWRITE_AVIF_SPEED,
                                              AVIF_SPEED if speed is None else int(speed)])
    else:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - OpenCV always encodes a valid uint8 image
        raise ValueError(f"OpenCV could not encode a {codec} image")
    return buf.tobytes()


def _decompress(data: bytes) -> np.ndarray | None:
    try:
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error:
        return None
    return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _smallest(passes, lo: int, hi: int) -> int:
    """The smallest q in [lo, hi] with passes(q) (bisection; passes is monotone in q), or hi when none does."""
    if not passes(hi):
        return hi                     # even the best quality misses: take it (if it fits)
    while lo < hi:
        mid = (lo + hi) // 2
        if passes(mid):
            hi = mid
        else:
            lo = mid + 1
    return lo


def choose_quality(rgb: np.ndarray, mask: np.ndarray | None = None, codec: str = "webp",
                   target_psnr: float = TARGET_PSNR_DB, max_bytes: int = MAX_BYTES) -> TextureChoice:
    """The smallest quality whose PSNR over `mask` reaches `target_psnr` (binary search; PSNR grows with
    quality), or, when that passes `max_bytes`, the best quality within `max_bytes`."""
    codec = codec.lower()
    if codec not in _CODEC_IDS:
        raise ValueError(f"unknown texture codec {codec!r} (avif, webp or jpeg)")
    codec = "jpeg" if codec == "jpg" else codec
    cache = {}

    def trial(q):
        if q not in cache:
            data = _compress(rgb, codec, q)
            cache[q] = (data, psnr(rgb, _decompress(data), mask))
        return cache[q]

    def passes(q):
        return trial(q)[1] >= target_psnr

    if codec == "avif":
        # libavif's fastest speed (~6 ms a coding, against ~40 ms at AVIF_SPEED) scouts the answer: at the same
        # quality the slower speed codes at least as well (franck: +0.3 to +1 dB), so its answer lies at or below
        # the scout's, and the real search looks only there (~0.1 s instead of ~0.3 s in all)
        scout = {}

        def scout_passes(q):
            if q not in scout:
                scout[q] = psnr(rgb, _decompress(_compress(rgb, codec, q, AVIF_SCOUT_SPEED)), mask) >= target_psnr
            return scout[q]

        bound = _smallest(scout_passes, 1, 100)
        floor = max(1, bound - AVIF_SCOUT_RANGE)
        q = _smallest(passes, floor, bound)
        if not passes(q):                                   # the slow speed did worse there after all
            q = _smallest(passes, bound, 100)
        elif q == floor > 1:
            q = _smallest(passes, 1, floor)                 # the answer may lie further down
    else:
        q = _smallest(passes, 1, 100)
    if len(trial(q)[0]) > max_bytes:  # best quality within the budget
        lo, hi = 1, q
        while lo < hi:
            mid = (lo + hi + 1) // 2
            if len(trial(mid)[0]) <= max_bytes:
                lo = mid
            else:
                hi = mid - 1
        q = lo
    data, quality_db = trial(q)
    return TextureChoice(codec, q, len(data), quality_db, data, quality_db >= target_psnr and len(data) <= max_bytes)


def compress_picture(rgb: np.ndarray, codec: str | None = None, quality: int | None = None,
                     mask: np.ndarray | None = None, target_psnr: float = TARGET_PSNR_DB, max_bytes: int = MAX_BYTES,
                     what: str = "texture"):
    """(codec id, bytes) of an RGB uint8 image in `codec` (None: `picture_codec()`): at `quality`, or (None) the
    quality `choose_quality` picks over `mask` (None: the whole image)."""
    rgb = np.ascontiguousarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"{what} must be RGB uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    codec = picture_codec() if codec is None else codec.lower()
    if codec not in _CODEC_IDS:
        raise ValueError(f"unknown {what} codec {codec!r} (avif, webp or jpeg)")
    if codec == "avif" and not avif_available():
        raise ValueError(f"this OpenCV cannot write AVIF {what}s (use webp)")
    if quality is None:
        return _CODEC_IDS[codec], choose_quality(rgb, mask, codec, target_psnr, max_bytes).data
    return _CODEC_IDS[codec], _compress(rgb, "jpeg" if codec == "jpg" else codec, quality)


def encode_texture(rgb: np.ndarray, epoch: int, codec: str | None = None, quality: int | None = None,
                   mask: np.ndarray | None = None, target_psnr: float = TARGET_PSNR_DB,
                   max_bytes: int = MAX_BYTES, convention=CURRENT_CONVENTION) -> TextureMessage:
    """A TextureMessage of an RGB uint8 texture in the standard texture space of `convention`
    (common.warp.extract_texture). With `quality` None the quality is chosen by `choose_quality` over `mask`
    (default: the texture mask)."""
    h, w = np.shape(rgb)[:2]
    if quality is None and mask is None:
        mask = texture_mask(w, h, convention)
    codec_id, data = compress_picture(rgb, codec, quality, mask, target_psnr, max_bytes)
    return TextureMessage(int(epoch), codec_id, w, h, data, int(convention))


def encode_scene(rgb: np.ndarray, epoch: int, number: int, params, codec: str | None = None, quality: int | None = None,
                 mask: np.ndarray | None = None, target_psnr: float = TARGET_PSNR_DB,
                 max_bytes: int = MAX_BYTES, first_seq: int = 0) -> SceneMessage:
    """A SceneMessage of a whole frame `rgb` in which the face had parameters `params`, drawn from frame
    `first_seq` on; the quality is chosen over `mask` (the part of the frame the decoder shows from it) unless
    `quality` is given."""
    h, w = np.shape(rgb)[:2]
    codec_id, data = compress_picture(rgb, codec, quality, mask, target_psnr, max_bytes, "scene")
    return SceneMessage(int(epoch), int(number), codec_id, w, h, tuple(float(x) for x in params), data,
                        int(first_seq))


def encode_appearance(picture: np.ndarray, epoch: int, number: int, first_seq: int, gains, codec: str = "webp",
                      quality: int | None = None, mask: np.ndarray | None = None, target_psnr: float = TARGET_PSNR_DB,
                      max_bytes: int = MAX_BYTES, convention=CURRENT_CONVENTION,
                      mode_scale: int = 1) -> AppearanceMessage:
    """An AppearanceMessage of `picture` (common.appearance.AppearanceModel.picture: the mean, then len(gains)
    modes in blocks of mode_scale x mode_scale tiles) in force from frame `first_seq` on; the quality is chosen
    over `mask` (the picture's face pixels) unless `quality` is given."""
    h, w = np.shape(picture)[:2]
    tiles = appearance_tiles(len(gains), mode_scale)
    if w % tiles:
        raise ValueError(f"an appearance picture {w} wide does not hold {tiles} tiles")
    codec_id, data = compress_picture(picture, codec, quality, mask, target_psnr, max_bytes, "appearance")
    return AppearanceMessage(int(epoch), int(number), int(first_seq), codec_id, w // tiles, h,
                             tuple(float(g) for g in gains), data, int(convention), int(mode_scale))


# ---- bomb-proof decoding ------------------------------------------------------------------------
def image_dimensions(codec: int, data: bytes) -> tuple[int, int]:
    """(width, height) from the compressed stream's own header, without decoding it. ProtocolError when
    the header is missing or malformed."""
    if codec == CODEC_WEBP:
        return _webp_dimensions(data)
    if codec == CODEC_JPEG:
        return _jpeg_dimensions(data)
    if codec == CODEC_AVIF:
        return _avif_dimensions(data)
    raise ProtocolError(f"unknown texture codec {codec}")


def _boxes(d: bytes, start: int, end: int):
    """The ISO-BMFF boxes (type, payload start, payload end) that exactly fill d[start:end]."""
    i = start
    while i < end:
        if i + 8 > end:
            raise ProtocolError("AVIF stream: a box header runs past its container (truncated)")
        size, kind = struct.unpack_from(">I4s", d, i)
        head = 8
        if size == 1:
            if i + 16 > end:
                raise ProtocolError("AVIF stream: a large box header runs past its container")
            (size,) = struct.unpack_from(">Q", d, i + 8)
            head = 16
        elif size == 0:
            size = end - i
        if size < head or i + size > end:
            raise ProtocolError(f"AVIF stream: box {kind!r} of {size} bytes does not fit its container")
        yield kind, i + head, i + size
        i += size


def _child(d: bytes, start: int, end: int, kind: bytes, full: bool = False):
    """(payload start, end) of the first `kind` box in d[start:end] (a FullBox's 4 bytes of version and flags
    skipped when `full`); ProtocolError when there is none."""
    for k, a, b in _boxes(d, start, end):
        if k == kind:
            return (a + 4 if full else a), b
    raise ProtocolError(f"AVIF stream without its {kind.decode()} box")


def _avif_dimensions(d: bytes) -> tuple[int, int]:
    """The primary image's size from its `ispe` property (ftyp, meta / iprp / ipco / ispe); the top-level boxes
    must fill the stream exactly."""
    if len(d) < 16 or d[4:8] != b"ftyp":
        raise ProtocolError("texture is not an AVIF stream (no ftyp box first)")
    boxes = list(_boxes(d, 0, len(d)))
    if boxes[0][2] - boxes[0][1] < 8:
        raise ProtocolError("texture is not an AVIF stream (no ftyp box first)")
    a, b = boxes[0][1], boxes[0][2]
    brands = {d[a:a + 4]} | {d[j:j + 4] for j in range(a + 8, b - 3, 4)}
    if not brands & {b"avif", b"avis"}:
        raise ProtocolError("texture is not an AVIF stream (no avif brand)")
    iprp = _child(d, *_child(d, 0, len(d), b"meta", full=True), b"iprp")
    ipco = _child(d, *iprp, b"ipco")
    a, b = _child(d, *ipco, b"ispe", full=True)
    if b - a < 8:
        raise ProtocolError("AVIF stream: ispe box too short")
    return struct.unpack_from(">II", d, a)


def _webp_dimensions(d: bytes) -> tuple[int, int]:
    if len(d) < 32 or d[:4] != b"RIFF" or d[8:12] != b"WEBP":
        raise ProtocolError("texture is not a WebP stream (no RIFF/WEBP header)")
    (riff,) = struct.unpack_from("<I", d, 4)
    if riff + 8 != len(d):
        raise ProtocolError(f"WebP stream of {len(d)} bytes declares {riff + 8} (truncated or padded)")
    chunk = d[12:16]
    if chunk == b"VP8 ":
        if d[23:26] != b"\x9d\x01\x2a":
            raise ProtocolError("WebP VP8 chunk without its start code")
        w, h = struct.unpack_from("<HH", d, 26)
        return w & 0x3FFF, h & 0x3FFF
    if chunk == b"VP8L":
        if d[20] != 0x2F:
            raise ProtocolError("WebP VP8L chunk without its signature")
        (bits,) = struct.unpack_from("<I", d, 21)
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X":
        w = int.from_bytes(d[24:27], "little") + 1
        h = int.from_bytes(d[27:30], "little") + 1
        return w, h
    raise ProtocolError(f"WebP stream with an unknown first chunk {chunk!r}")


_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_dimensions(d: bytes) -> tuple[int, int]:
    if d[:2] != b"\xff\xd8":
        raise ProtocolError("texture is not a JPEG stream (no SOI marker)")
    if d[-2:] != b"\xff\xd9":
        raise ProtocolError("JPEG stream without its EOI marker (truncated)")
    i = 2
    while i + 4 <= len(d):
        if d[i] != 0xFF:
            raise ProtocolError(f"JPEG stream: expected a marker at byte {i}")
        marker = d[i + 1]
        if marker == 0xFF:            # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        if marker in (0xD9, 0xDA):
            break
        (length,) = struct.unpack_from(">H", d, i + 2)
        if length < 2:
            raise ProtocolError("JPEG stream: segment length below 2")
        if marker in _SOF:
            if i + 9 > len(d):
                break
            h, w = struct.unpack_from(">HH", d, i + 5)
            return w, h
        i += 2 + length
    raise ProtocolError("JPEG stream without a frame header (SOF) before its scan")


def decode_texture(msg: TextureMessage | SceneMessage | AppearanceMessage) -> np.ndarray:
    """The texture's (scene's, appearance model's) picture as RGB uint8 (height, width, 3). The declared size is
    capped (the message checks it), the stream's own header must declare the same size before anything is
    decoded, and the decoded image must have it: no decompression bombs. Raises only ProtocolError."""
    what = {SceneMessage: "scene", AppearanceMessage: "appearance"}.get(type(msg), "texture")
    width, height = msg.picture_size
    if width * height > MAX_TEXTURE_PIXELS or len(msg.data) > MAX_TEXTURE_BYTES:
        raise ProtocolError(f"{what} {width}x{height} passes the caps")
    if msg.codec not in CODEC_NAMES:
        raise ProtocolError(f"{what} has no picture (codec {msg.codec})")
    w, h = image_dimensions(msg.codec, msg.data)
    if (w, h) != (width, height):
        raise ProtocolError(f"{CODEC_NAMES[msg.codec]} stream is {w}x{h}, the message declares {width}x{height}")
    rgb = _decompress(msg.data)
    if rgb is None:
        raise ProtocolError(f"undecodable {CODEC_NAMES[msg.codec]} {what}")
    if rgb.shape != (height, width, 3):
        raise ProtocolError(f"decoded {what} is {rgb.shape[1]}x{rgb.shape[0]}, declared {width}x{height}")
    return rgb


decode_scene = decode_texture     # the same bomb-proof path
