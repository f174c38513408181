"""The wire messages (`info`, `texture`, `scene`, `appearance`, `frames`, `stats`) of protocol version 2 and their
strict codec.

What a model-based coder transmits (paper Sec. II, Fig. 1): a one-time session description, texture, scene
image (the room around the face, Sec. VI.C) and appearance model (the PCA texture model of Eq. 1, whose
per-frame parameters ride with the animation parameters) in a robust envelope (magic, version, type, length, CRC-32), then per frame (or per bundle of frames) a compact
message of a few bytes around the entropy-coded parameters, and once a second the encoder's report, both
checked by a short CRC keyed by the session's epoch. Byte layouts: protocol/README.md.
"""
from __future__ import annotations

import math
import numbers
import re
import secrets
import struct
import zlib
import dataclasses
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from common.candide import default_model
from common.errors import InputError
from common.params import GLOBAL_NAMES
from common.texture_space import CURRENT_CONVENTION, TextureConvention
from protocol.keys import MessageKind
from protocol.quantiser import MAX_LIMIT, Quantiser, QuantiserEntry

MAGIC = b"MBVP"
VERSION = 2

TYPE_INFO = 1
TYPE_TEXTURE = 2
TYPE_SCENE = 3
TYPE_APPEARANCE = 4
TYPE_NAMES = {TYPE_INFO: "info", TYPE_TEXTURE: "texture", TYPE_SCENE: "scene", TYPE_APPEARANCE: "appearance"}

# compact messages (frames, stats): the first byte has bit 7 set (an envelope starts with "M", 0x4D)
COMPACT = 0x80
COMPACT_STATS = 0x40          # bit 6: a stats message (else frames)
STATS_SCENE = 0x20            # a stats head's bit 5: it announces the scene in force (u16 after the fixed part)
STATS_APPEARANCE = 0x10       # ... bit 4: the appearance message in force (u16, after the scene's)
STATS_RESERVED = 0x0F         # ... bits 3 ... 0: reserved, 0
FRAMES_BUNDLE = 0x20          # frames, bit 5: a bundle (a count byte follows)
SEQ_BITS = 5                  # frames, bits 4..0: the first frame's sequence number mod 32
SEQ_MOD = 1 << SEQ_BITS
MAX_BUNDLE = 8                # frames in one message

HEADER = struct.Struct("<4sBBI")     # magic, version, type, payload length
TRAILER = struct.Struct("<I")        # CRC-32 (zlib / IEEE 802.3) of header + payload
OVERHEAD = HEADER.size + TRAILER.size

# Caps: anything larger is rejected before it is parsed.
MAX_INFO_PAYLOAD = 64 * 1024
MAX_TEXTURE_BYTES = 4 * 1024 * 1024   # compressed image bytes
MAX_CODED_BYTES = 1024 * MAX_BUNDLE   # the entropy-coded stream of one frames message
MAX_TEXTURE_SIDE = 4096
MAX_TEXTURE_PIXELS = 2048 * 2048      # declared width * height, checked before any image decoding
MAX_IMAGE_SIDE = 16384
MAX_NAME = 64
MAX_SCENE_PARAM = 1e6                 # |p| of a scene's capture parameters (the quantiser's limits are far below)
MAX_AUS = 65
MAX_SHAPE_UNITS = 64
MAX_APPEARANCE_MODES = 16             # appearance coefficients a frame may carry
MAX_MODE_SCALE = 4                    # an appearance model's modes are sent at most 4 x smaller than its mean
SCENE_MOTION_NAMES = ("head_ring_dx", "head_ring_dy", "outer_ring_dx", "outer_ring_dy")   # pixels (common.scene)
MAX_GAIN = 1000.0                     # an appearance mode's gain (pixel value of one unit of its tile)
MAX_FPS = 1000.0
MAX_SHAPE_VALUE = 100.0
MAX_STEP = 1000.0
PSNR_MAX = 200.0                      # the PSNR of identical images is sent as 200 dB


# texture codecs and texture-coordinate conventions
CODEC_WEBP = 1
CODEC_JPEG = 2
CODEC_AVIF = 3        # AV1 still image in HEIF (AVIF), as libavif writes it through OpenCV
CODEC_NAMES = {CODEC_WEBP: "webp", CODEC_JPEG: "jpeg", CODEC_AVIF: "avif"}
CODEC_AV1 = 4         # scenes only: one temporal unit of an AV1 video whose frames are the epoch's scenes
#                       (protocol.scene_video): a key frame starts a chain, the scenes after it are predicted
SCENE_CODEC_NAMES = {**CODEC_NAMES, CODEC_AV1: "av1"}
MAX_SCENE_CHAIN = 256   # scenes an AV1 chain may hold after its key (number - key)
# (common.texture_space): 1 the frontal neutral s-bar, box + 2 % margin, the .wfm's faces (mouth a hole);
# 2 (what encoders send) the frontal s-bar with the mouth open, the mouth triangles, the interior layered behind
CONVENTION_NEUTRAL_FRONTAL_BOX = int(TextureConvention.NEUTRAL_FRONTAL_BOX)
CONVENTION_OPEN_MOUTH_FRONTAL_BOX = int(TextureConvention.OPEN_MOUTH_FRONTAL_BOX)
TEXTURE_CONVENTIONS = tuple(int(c) for c in TextureConvention)

_NAME = re.compile(r"[a-z0-9_]{1,64}\Z")
_MODEL_ID = re.compile(r"[ -~]{1,64}\Z")   # printable ASCII


class ProtocolError(InputError):
    """A message that is malformed, foreign or inconsistent; the text says precisely why."""


def new_epoch() -> int:
    """A random 32-bit encoder epoch, drawn once per encoder start (never 0)."""
    return secrets.randbelow(0xFFFFFFFF) + 1


# ---- field validation ---------------------------------------------------------------------------
def _need(cond: bool, reason: str) -> None:
    if not cond:
        raise ProtocolError(reason)


_INTS = (int, np.integer)                 # the concrete types first: an ABC check costs a Python-level call
_REALS = (int, float, np.integer, np.floating)


def _u(value, bits: int, what: str) -> int:
    _need((isinstance(value, _INTS) or isinstance(value, numbers.Integral)) and not isinstance(value, bool),
          f"{what} must be an integer, got {value!r}")
    value = int(value)
    _need(0 <= value < (1 << bits), f"{what} {value} outside 0..{(1 << bits) - 1}")
    return value


def _set_u(obj, name: str, bits: int, what: str) -> None:
    object.__setattr__(obj, name, _u(getattr(obj, name), bits, what))


def _finite(value, what: str, lo: float, hi: float) -> float:
    _need((isinstance(value, _REALS) or isinstance(value, numbers.Real)) and not isinstance(value, bool),
          f"{what} must be a number")
    value = float(value)
    _need(math.isfinite(value), f"{what} is not finite ({value})")
    _need(lo <= value <= hi, f"{what} {value} outside [{lo}, {hi}]")
    return value


def _f32(value: float) -> float:
    return struct.unpack("<f", struct.pack("<f", value))[0]


def _names(names, what: str, cap: int) -> tuple[str, ...]:
    names = tuple(str(n) for n in names)
    _need(len(names) <= cap, f"{len(names)} {what} (at most {cap})")
    for n in names:
        _need(bool(_NAME.match(n)), f"bad {what[:-1]} name {n!r} (1-64 of a-z 0-9 _)")
    _need(len(set(names)) == len(names), f"repeated {what[:-1]} names in {names}")
    return names


def _picture_size(size, what: str, none_allowed: bool) -> tuple[int, int]:
    """A (w, h) picture size within MAX_TEXTURE_SIDE and MAX_TEXTURE_PIXELS; (0, 0) too when `none_allowed`."""
    _need(len(size) == 2, f"{what} {size} is not (w, h)")
    w, h = (_u(x, 16, what) for x in size)
    _need(((w, h) == (0, 0) and none_allowed) or (1 <= w <= MAX_TEXTURE_SIDE and 1 <= h <= MAX_TEXTURE_SIDE),
          f"{what} {w}x{h} outside 1..{MAX_TEXTURE_SIDE}")
    _need(w * h <= MAX_TEXTURE_PIXELS, f"{what} {w}x{h} passes the cap of {MAX_TEXTURE_PIXELS} pixels")
    return w, h


def _set_image_data(obj, what: str) -> None:
    """obj.data: the compressed image of a texture or scene, bytes within 1..MAX_TEXTURE_BYTES."""
    _need(isinstance(obj.data, (bytes, bytearray)), f"{what} data must be bytes")
    object.__setattr__(obj, "data", bytes(obj.data))
    _need(1 <= len(obj.data) <= MAX_TEXTURE_BYTES, f"{what} of {len(obj.data)} bytes outside 1..{MAX_TEXTURE_BYTES}")


# ---- messages -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class InfoMessage:
    """Session description (`mbvp/<session>/info`): everything a decoder needs besides the texture."""

    kind: ClassVar[MessageKind] = MessageKind.INFO
    epoch: int
    model_id: str
    model_checksum: str               # sha256 hex of the model file (64 lower-case hex digits)
    au_names: tuple
    shape_names: tuple
    shape: tuple                      # sigma, float64 per shape unit (Eq. 5)
    quantiser: Quantiser
    image_size: tuple                 # (W, H) of the encoder's source images
    fps: float
    intra_period: int                 # an intra frame at least every `intra_period` frames
    texture_size: tuple = (0, 0)      # (w, h) of the texture that will be sent; (0, 0) = none
    first_capture_ns: int = 0         # capture time of frame 0 (Unix ns): the reference of the frames' times
    protocol_version: int = VERSION
    scene_size: tuple = (0, 0)        # (w, h) of the scene image that will be sent; (0, 0) = none
    appearance_modes: int = 0         # appearance coefficients each frame carries after the parameters (0: none)
    scene_motion: int = 0             # scene motion values each frame carries after them (0 or 4)

    def __post_init__(self):
        _set_u(self, "epoch", 32, "epoch")
        _need(self.protocol_version == VERSION, f"info protocol version {self.protocol_version} != {VERSION}")
        _need(isinstance(self.model_id, str) and bool(_MODEL_ID.match(self.model_id)),
              f"bad model id {self.model_id!r} (1-64 printable ASCII)")
        _need(isinstance(self.model_checksum, str) and bool(re.fullmatch(r"[0-9a-f]{64}", self.model_checksum)),
              f"bad model checksum {self.model_checksum!r} (64 lower-case hex digits)")
        object.__setattr__(self, "au_names", _names(self.au_names, "AUs", MAX_AUS))
        object.__setattr__(self, "shape_names", _names(self.shape_names, "shape units", MAX_SHAPE_UNITS))
        shape = tuple(_finite(v, "shape value", -MAX_SHAPE_VALUE, MAX_SHAPE_VALUE) for v in self.shape)
        _need(len(shape) == len(self.shape_names), f"{len(shape)} shape values for {len(self.shape_names)} names")
        object.__setattr__(self, "shape", shape)
        _need(isinstance(self.quantiser, Quantiser), "quantiser must be a Quantiser")
        _set_u(self, "appearance_modes", 8, "appearance modes")
        _need(self.appearance_modes <= MAX_APPEARANCE_MODES,
              f"{self.appearance_modes} appearance modes (at most {MAX_APPEARANCE_MODES})")
        _set_u(self, "scene_motion", 8, "scene motion values")
        _need(self.scene_motion in (0, len(SCENE_MOTION_NAMES)),
              f"{self.scene_motion} scene motion values (0 or {len(SCENE_MOTION_NAMES)})")
        _need(len(self.quantiser) == self.n_coded,
              f"quantiser has {len(self.quantiser)} rows for {self.n_coded} coded values")
        for i, e in enumerate(self.quantiser.entries):
            _finite(e.step, f"quantiser step {i}", 0.0, MAX_STEP)
            _need(e.step > 0.0, f"quantiser step {i} is not positive ({e.step})")
            _need(isinstance(e.limit, int) and 1 <= e.limit <= MAX_LIMIT, f"quantiser limit {i} {e.limit} outside 1..{MAX_LIMIT}")
            _need(isinstance(e.predictor, int) and 0 <= e.predictor <= 5, f"predictor {i} {e.predictor} outside 0..5")
            _need(isinstance(e.intra_order, int) and 0 <= e.intra_order <= 24, f"intra order {i} {e.intra_order} outside 0..24")
        _need(len(self.image_size) == 2, f"image size {self.image_size} is not (W, H)")
        w, h = (_u(x, 16, "image side") for x in self.image_size)
        _need(1 <= w <= MAX_IMAGE_SIDE and 1 <= h <= MAX_IMAGE_SIDE, f"image size {w}x{h} outside 1..{MAX_IMAGE_SIDE}")
        object.__setattr__(self, "image_size", (w, h))
        object.__setattr__(self, "fps", _finite(self.fps, "fps", 0.0, MAX_FPS))
        _need(self.fps > 0, "fps is not positive")
        _set_u(self, "intra_period", 16, "intra period")
        _need(self.intra_period >= 1, "intra period is 0")
        object.__setattr__(self, "texture_size", _picture_size(self.texture_size, "texture size", True))
        _set_u(self, "first_capture_ns", 64, "first capture time")
        object.__setattr__(self, "scene_size", _picture_size(self.scene_size, "scene size", True))

    @property
    def frame_ns(self) -> float:
        """The nominal frame period in ns."""
        return 1e9 / self.fps

    @property
    def names(self) -> tuple[str, ...]:
        return GLOBAL_NAMES + self.au_names

    @property
    def n_params(self) -> int:
        """The animation parameters p' of a frame (pose and AUs: what the face's geometry needs)."""
        return 6 + len(self.au_names)

    @property
    def n_coded(self) -> int:
        """The values coded per frame: the parameters, the appearance coefficients, the scene motion."""
        return self.n_params + self.appearance_modes + self.scene_motion

    @property
    def coded_names(self) -> tuple[str, ...]:
        return (self.names + tuple(f"appearance_{k + 1}" for k in range(self.appearance_modes))
                + SCENE_MOTION_NAMES[:self.scene_motion])

    def split(self, values) -> tuple:
        """A frame's coded values (n_coded) as (parameters p', appearance coefficients or None, scene motion
        (2, 2) pixels or None), each None where the session carries none."""
        values = np.asarray(values)
        n, k = self.n_params, self.appearance_modes
        appearance = values[n:n + k] if k else None
        motion = values[n + k:n + k + self.scene_motion].reshape(2, 2) if self.scene_motion else None
        return values[:n], appearance, motion

    @classmethod
    def create(cls, au_names, image_size, fps, shape_names=(), shape=(), intra_period=None,
               texture_size=(256, 256), epoch=None, model=None, quantiser=None, predictor=5,
               step_scale=1.0, first_capture_ns=0, scene_size=(0, 0), appearance_modes=0,
               scene_motion=0) -> "InfoMessage":
        """An info for the shipped model (or `model`) with the default quantiser (steps times
        `step_scale`; `appearance_modes` coefficients after the parameters, then `scene_motion` values) unless
        `quantiser` is given; an intra frame every 2 s unless `intra_period`."""
        model = model or default_model()
        au_names = tuple(au_names)
        if intra_period is None:
            intra_period = max(1, int(round(2.0 * float(fps))))
        quantiser = quantiser or Quantiser.default(au_names, image_size, predictor, step_scale, appearance_modes,
                                                   scene_motion)
        return cls(new_epoch() if epoch is None else epoch, model.version, model.checksum, au_names,
                   tuple(shape_names), tuple(float(x) for x in shape), quantiser, tuple(image_size), float(fps),
                   int(intra_period), tuple(texture_size), int(first_capture_ns), scene_size=tuple(scene_size),
                   appearance_modes=int(appearance_modes), scene_motion=int(scene_motion))


@dataclass(frozen=True)
class TextureMessage:
    """The one-time face texture (`mbvp/<session>/texture`): a compressed RGB image of the face in standard
    texture space; `convention` says which (common.texture_space, README "Texture coordinates"): 2, what
    encoders send, or 1, the closed-mouth space of earlier encoders, which decoders still draw."""

    kind: ClassVar[MessageKind] = MessageKind.TEXTURE
    epoch: int
    codec: int
    width: int
    height: int
    data: bytes
    convention: int = int(CURRENT_CONVENTION)

    def __post_init__(self):
        _set_u(self, "epoch", 32, "epoch")
        _set_u(self, "convention", 8, "texture convention")
        _need(self.convention in TEXTURE_CONVENTIONS, f"unknown texture convention {self.convention} (this "
              f"decoder draws {' and '.join(map(str, TEXTURE_CONVENTIONS))})")
        _need(self.codec in CODEC_NAMES, f"unknown texture codec {self.codec}")
        w, h = _picture_size((self.width, self.height), "texture size", False)
        object.__setattr__(self, "width", w)
        object.__setattr__(self, "height", h)
        _set_image_data(self, "texture")

    @property
    def codec_name(self) -> str:
        return CODEC_NAMES[self.codec]

    @property
    def picture_size(self) -> tuple[int, int]:
        """(w, h) of the compressed image."""
        return self.width, self.height


@dataclass(frozen=True)
class SceneMessage:
    """The scene around the face (`mbvp/<session>/scene`, paper Sec. VI.C): a compressed RGB image of a whole
    source frame (any size; drawn over the frame) and the parameters p the face had in it, from which both
    sides place the scene's mesh (common.scene). `number` counts the epoch's scenes (0 first, then each
    refresh): a decoder keeps the newest. `first_seq`: the sequence number of the first frame drawn in front of
    it (the frames before it keep the previous scene, as the encoder predicted them, whatever order the keys'
    messages arrive in). `key` (None: `number`): the scene whose AV1 key frame starts the chain this one is
    predicted in (codec CODEC_AV1): it decodes only after scenes key .. number - 1, in order; a still picture
    (WebP, JPEG, AVIF) stands alone and has key == number."""

    kind: ClassVar[MessageKind] = MessageKind.SCENE
    epoch: int
    number: int
    codec: int
    width: int
    height: int
    params: tuple                     # float32 values, one per parameter of the session (GLOBAL_NAMES + AUs)
    data: bytes
    first_seq: int = 0
    key: int | None = None

    def __post_init__(self):
        _set_u(self, "epoch", 32, "epoch")
        _set_u(self, "number", 16, "scene number")
        _set_u(self, "first_seq", 32, "scene's first frame")
        if self.key is None:
            object.__setattr__(self, "key", self.number)
        _set_u(self, "key", 16, "scene's chain key")
        _need(self.codec in SCENE_CODEC_NAMES, f"unknown scene codec {self.codec}")
        _need(self.codec == CODEC_AV1 or self.key == self.number,
              f"a {SCENE_CODEC_NAMES[self.codec]} scene stands alone (key {self.key}, number {self.number})")
        _need((self.number - self.key) & 0xFFFF <= MAX_SCENE_CHAIN,
              f"scene {self.number} predicted from key {self.key}: more than {MAX_SCENE_CHAIN} after it")
        w, h = _picture_size((self.width, self.height), "scene size", False)
        object.__setattr__(self, "width", w)
        object.__setattr__(self, "height", h)
        values = tuple(_finite(v, "scene parameter", -MAX_SCENE_PARAM, MAX_SCENE_PARAM) for v in self.params)
        _need(1 <= len(values) <= 6 + MAX_AUS, f"{len(values)} scene parameters outside 1..{6 + MAX_AUS}")
        object.__setattr__(self, "params", tuple(float(np.float32(v)) for v in values))
        _set_image_data(self, "scene")

    @property
    def codec_name(self) -> str:
        return SCENE_CODEC_NAMES[self.codec]

    @property
    def picture_size(self) -> tuple[int, int]:
        return self.width, self.height

    @property
    def is_key(self) -> bool:
        """Whether it decodes on its own (a still picture, or the key frame of an AV1 chain)."""
        return self.key == self.number


@dataclass(frozen=True)
class AppearanceMessage:
    """The person's appearance model (`mbvp/<session>/appearance`; common.appearance, the PCA texture model of
    Eq. 1): one compressed picture, in standard texture space of `convention`: the mean texture (width x height),
    then blocks of that size side by side, each of mode_scale x mode_scale mode tiles (width / mode_scale x
    height / mode_scale, row by row; unused ones 128), each mode stored as 128 + mode / gain_k at that size and
    drawn upsampled (common.appearance). From frame `first_seq` on, each
    frame's first K appearance coefficients (info `appearance_modes`, after the parameters) weigh the modes and
    the texture they make is drawn instead of the one-time texture; the others are 0. `number` counts the
    epoch's models (0 first): a decoder keeps the newest. A model of size (0, 0) (no picture, K = 0) withdraws
    the previous one: the one-time texture is drawn again from `first_seq` on."""

    kind: ClassVar[MessageKind] = MessageKind.APPEARANCE
    epoch: int
    number: int
    first_seq: int
    codec: int                        # CODEC_WEBP, CODEC_JPEG or CODEC_AVIF; 0 with no picture
    width: int                        # one tile's size (the model's textures)
    height: int
    gains: tuple                      # K float32 values, positive
    data: bytes = b""
    convention: int = int(CURRENT_CONVENTION)
    mode_scale: int = 1               # the modes' tiles are this many times smaller than the mean (1 ... 4)

    def __post_init__(self):
        _set_u(self, "epoch", 32, "epoch")
        _set_u(self, "number", 16, "appearance number")
        _set_u(self, "mode_scale", 8, "appearance mode scale")
        _need(1 <= self.mode_scale <= MAX_MODE_SCALE,
              f"appearance mode scale {self.mode_scale} (1 ... {MAX_MODE_SCALE})")
        _set_u(self, "first_seq", 32, "appearance's first frame")
        _set_u(self, "convention", 8, "texture convention")
        _need(self.convention in TEXTURE_CONVENTIONS, f"unknown texture convention {self.convention}")
        gains = tuple(float(np.float32(_finite(g, "appearance gain", 0.0, MAX_GAIN))) for g in self.gains)
        _need(all(g > 0 for g in gains), "appearance gains must be positive")
        _need(len(gains) <= MAX_APPEARANCE_MODES, f"{len(gains)} appearance modes (at most {MAX_APPEARANCE_MODES})")
        object.__setattr__(self, "gains", gains)
        w, h = _picture_size((self.width, self.height), "appearance size", True)
        object.__setattr__(self, "width", w)
        object.__setattr__(self, "height", h)
        if self.withdrawn:
            _need(self.codec == 0 and not gains and self.data == b"" and self.mode_scale == 1,
                  "an appearance of size 0x0 (a withdrawal) carries no codec, modes, mode scale or picture")
            return
        _need(self.codec in CODEC_NAMES, f"unknown appearance codec {self.codec}")
        _need(w % self.mode_scale == 0 and h % self.mode_scale == 0,
              f"an appearance of {w}x{h} does not split into mode tiles {self.mode_scale} times smaller")
        _picture_size(self.picture_size, "appearance picture", False)
        _set_image_data(self, "appearance")

    @property
    def withdrawn(self) -> bool:
        """Whether this message withdraws the model (the one-time texture is drawn again)."""
        return (self.width, self.height) == (0, 0)

    @property
    def n_modes(self) -> int:
        return len(self.gains)

    @property
    def picture_size(self) -> tuple[int, int]:
        """(w, h) of the compressed picture: the mean and ceil(K / mode_scale^2) blocks of modes side by side."""
        return self.width * appearance_tiles(self.n_modes, self.mode_scale), self.height


@dataclass(frozen=True)
class FramesMessage:
    """One video frame, or a bundle of up to MAX_BUNDLE consecutive ones (`mbvp/<session>/frames`): the first
    frame's sequence number mod 32, how many frames, a CRC-8 keyed by the epoch and the full sequence number,
    and one entropy-coded stream with each frame's kind, capture time and parameters (parameter_coder).
    Built by `FramesMessage.make(epoch, seq, count, coded)`; `matches(epoch, seq)` checks a received one."""

    kind: ClassVar[MessageKind] = MessageKind.FRAMES
    seq_low: int                      # the first frame's sequence number mod 32
    count: int                        # frames in the message, 1..MAX_BUNDLE
    check: int                        # CRC-8 (README "frames")
    coded: bytes = b""

    def __post_init__(self):
        _need(isinstance(self.seq_low, _INTS) and 0 <= int(self.seq_low) < SEQ_MOD,
              f"sequence number low bits {self.seq_low!r} outside 0..{SEQ_MOD - 1}")
        object.__setattr__(self, "seq_low", int(self.seq_low))
        _need(isinstance(self.count, _INTS) and 1 <= int(self.count) <= MAX_BUNDLE,
              f"{self.count!r} frames in a message (1..{MAX_BUNDLE})")
        object.__setattr__(self, "count", int(self.count))
        _set_u(self, "check", 8, "frames check")
        _need(isinstance(self.coded, (bytes, bytearray)), "coded parameters must be bytes")
        object.__setattr__(self, "coded", bytes(self.coded))
        _need(len(self.coded) <= MAX_CODED_BYTES, f"{len(self.coded)} coded bytes (at most {MAX_CODED_BYTES})")

    @classmethod
    def make(cls, epoch: int, seq: int, count: int, coded: bytes) -> "FramesMessage":
        """The message of `count` frames from sequence number `seq` (full, u32) of encoder `epoch`."""
        seq = _u(seq, 32, "sequence number")
        head = _frames_head(seq % SEQ_MOD, count)
        return cls(seq % SEQ_MOD, count, crc8(_check_prefix(epoch, seq) + head + bytes(coded)), coded)

    def matches(self, epoch: int, seq: int) -> bool:
        """Whether this message is frame `seq` (full) onwards of `epoch`: its CRC-8 holds (a foreign or
        damaged message passes with probability 1/256)."""
        if seq % SEQ_MOD != self.seq_low:
            return False
        return crc8(_check_prefix(epoch, seq) + _frames_head(self.seq_low, self.count) + self.coded) == self.check

    @property
    def overhead_bytes(self) -> int:
        """Our header bytes (head, count, check) around the coded stream."""
        return 2 + (self.count > 1)


@dataclass(frozen=True)
class StatsMessage:
    """The encoder's report (`mbvp/<session>/stats`), aggregated over the `frames` frames up to `seq`
    (one second of them by default; one with `--stats frame`): the analysis-by-synthesis residual (Fig. 1)
    and the encoder's figures. Values travel as u16 in fixed units and are rounded to them on construction."""

    kind: ClassVar[MessageKind] = MessageKind.STATS
    seq: int                          # the last frame it covers (full sequence number)
    frames: int                       # frames covered, 1..255
    measured: int                     # ... of which had a residual measured
    lost: int                         # ... the tracker had no face
    reinitialised: int                # ... the tracker re-initialised from the detector
    refreshed: int                    # texture refreshes sent after them
    psnr_mean_db: float               # over the measured frames (0 when none): 0.01 dB units
    psnr_min_db: float
    ssim_mean: float                  # -1..1, in 1/32767 units
    encoder_ms_p50: float             # capture -> published: 0.01 ms units, at most 655.35
    encoder_ms_max: float
    iterations_mean: float            # AAM iterations per tracked frame: 0.01 units
    check: int = 0                    # CRC-16 keyed by the epoch (`signed`, `matches`)
    scene: int | None = None          # the number of the latest scene sent, when announced (on datagram links)
    appearance: int | None = None     # ... of the latest appearance message sent (a model or a withdrawal)

    def __post_init__(self):
        _set_u(self, "seq", 32, "sequence number")
        _need(isinstance(self.frames, _INTS) and 1 <= int(self.frames) <= 255, f"stats of {self.frames!r} frames")
        for name in ("frames", "measured", "lost", "reinitialised", "refreshed"):
            _set_u(self, name, 8, f"stats {name}")
            _need(getattr(self, name) <= self.frames, f"stats: {name} {getattr(self, name)} > frames {self.frames}")
        for name, unit, lo, hi in _STATS_FIXED:
            v = _finite(getattr(self, name), f"stats {name}", -math.inf, math.inf)
            object.__setattr__(self, name, round(min(max(v, lo), hi) / unit) * unit)
        _set_u(self, "check", 16, "stats check")
        for name in ("scene", "appearance"):
            if getattr(self, name) is not None:
                _set_u(self, name, 16, f"stats {name} number")

    def signed(self, epoch: int) -> "StatsMessage":
        """This report with its check for encoder `epoch`."""
        return dataclasses.replace(self, check=crc16(_check_prefix(epoch, self.seq) + _stats_body(self)))

    def matches(self, epoch: int) -> bool:
        """Whether this report is of `epoch`: its CRC-16 holds (a foreign one passes with probability 2^-16)."""
        return crc16(_check_prefix(epoch, self.seq) + _stats_body(self)) == self.check

    @classmethod
    def of(cls, reports, refreshed: int = 0, scene: int | None = None,
           appearance: int | None = None) -> "StatsMessage":
        """Aggregate per-frame figures: `reports` is a non-empty sequence of (seq, psnr_db or None, ssim,
        encoder_ms, iterations, lost, reinitialised); PSNR is clipped to [0, 200] (identical images: inf);
        `scene`, `appearance`: the numbers announced, or None."""
        rows = list(reports)
        measured = [(p, s) for _, p, s, _, _, lost, _ in rows if p is not None and not math.isnan(p) and p > 0]
        ms = sorted(r[3] for r in rows)
        tracked = [r[4] for r in rows if not r[5]]
        psnr = [min(p, PSNR_MAX) for p, _ in measured]
        return cls(rows[-1][0], len(rows), len(measured), sum(bool(r[5]) for r in rows),
                   sum(bool(r[6]) for r in rows), refreshed,
                   float(np.mean(psnr)) if psnr else 0.0, float(min(psnr)) if psnr else 0.0,
                   float(np.mean([s for _, s in measured])) if measured else 0.0,
                   ms[(len(ms) - 1) // 2], ms[-1], float(np.mean(tracked)) if tracked else 0.0,
                   scene=scene, appearance=appearance)


# (field, unit, lowest, highest) of the stats' fixed-point values: u16 on the wire (SSIM: i16)
_STATS_FIXED = (("psnr_mean_db", 0.01, 0.0, PSNR_MAX), ("psnr_min_db", 0.01, 0.0, PSNR_MAX),
                ("ssim_mean", 1 / 32767, -1.0, 1.0), ("encoder_ms_p50", 0.01, 0.0, 655.35),
                ("encoder_ms_max", 0.01, 0.0, 655.35), ("iterations_mean", 0.01, 0.0, 655.35))


Message = InfoMessage | TextureMessage | SceneMessage | AppearanceMessage | FramesMessage | StatsMessage


@dataclass(frozen=True)
class Packet:
    """One encoded message and the channel it travels on."""

    kind: MessageKind
    data: bytes


# ---- payload codecs -----------------------------------------------------------------------------
class _Reader:
    """Sequential little-endian reads from a payload; running past its end is a ProtocolError."""

    def __init__(self, data: bytes, kind: str):
        self.data, self.pos, self.kind = data, 0, kind

    def take(self, n: int) -> bytes:
        if self.pos + n > len(self.data):
            raise ProtocolError(f"truncated {self.kind} payload: needs {n} bytes at offset {self.pos}, "
                                f"has {len(self.data) - self.pos}")
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def unpack(self, fmt: str):
        s = struct.Struct("<" + fmt)
        return s.unpack(self.take(s.size))

    def string(self, what: str) -> str:
        (n,) = self.unpack("B")
        raw = self.take(n)
        try:
            return raw.decode("ascii")
        except UnicodeDecodeError:
            raise ProtocolError(f"{what} is not ASCII: {raw!r}") from None

    def rest(self) -> bytes:
        out = self.data[self.pos:]
        self.pos = len(self.data)
        return out

    def done(self) -> None:
        if self.pos != len(self.data):
            raise ProtocolError(f"{len(self.data) - self.pos} trailing bytes in the {self.kind} payload")


def _str8(s: str) -> bytes:
    raw = s.encode("ascii")
    return struct.pack("<B", len(raw)) + raw


def _encode_info(m: InfoMessage) -> bytes:
    out = [struct.pack("<BIHHdHHHQHHBB", m.protocol_version, m.epoch, m.image_size[0], m.image_size[1], m.fps,
                       m.intra_period, m.texture_size[0], m.texture_size[1], m.first_capture_ns, m.scene_size[0],
                       m.scene_size[1], m.appearance_modes, m.scene_motion),
           _str8(m.model_id), bytes.fromhex(m.model_checksum), struct.pack("<B", len(m.au_names))]
    out += [_str8(n) for n in m.au_names]
    out.append(struct.pack("<B", len(m.shape_names)))
    for n, v in zip(m.shape_names, m.shape):
        out += [_str8(n), struct.pack("<d", v)]
    for e in m.quantiser.entries:
        out.append(struct.pack("<dIBB", e.step, e.limit, e.predictor, e.intra_order))
    return b"".join(out)


def _decode_info(payload: bytes) -> InfoMessage:
    r = _Reader(payload, "info")
    version, epoch, w, h, fps, period, tw, th, first, sw, sh, n_app, n_motion = r.unpack("BIHHdHHHQHHBB")
    _need(version == VERSION, f"info declares protocol version {version}, header says {VERSION}")
    model_id = r.string("model id")
    checksum = r.take(32).hex()
    (n_aus,) = r.unpack("B")
    _need(n_aus <= MAX_AUS, f"info declares {n_aus} AUs (at most {MAX_AUS})")
    au_names = [r.string("AU name") for _ in range(n_aus)]
    (n_su,) = r.unpack("B")
    _need(n_su <= MAX_SHAPE_UNITS, f"info declares {n_su} shape units (at most {MAX_SHAPE_UNITS})")
    shape_names, shape = [], []
    for _ in range(n_su):
        shape_names.append(r.string("shape unit name"))
        shape.append(r.unpack("d")[0])
    _need(n_app <= MAX_APPEARANCE_MODES, f"info declares {n_app} appearance modes (at most {MAX_APPEARANCE_MODES})")
    _need(n_motion in (0, len(SCENE_MOTION_NAMES)),
          f"info declares {n_motion} scene motion values (0 or {len(SCENE_MOTION_NAMES)})")
    entries = [QuantiserEntry(*r.unpack("dIBB")) for _ in range(6 + n_aus + n_app + n_motion)]
    r.done()
    return InfoMessage(epoch, model_id, checksum, tuple(au_names), tuple(shape_names), tuple(shape),
                       Quantiser(entries), (w, h), fps, period, (tw, th), first, version, (sw, sh), n_app,
                       n_motion)


_TEXTURE_HEAD = struct.Struct("<IBBHH")


def _encode_texture(m: TextureMessage) -> bytes:
    return _TEXTURE_HEAD.pack(m.epoch, m.convention, m.codec, m.width, m.height) + m.data


def _decode_texture(payload: bytes) -> TextureMessage:
    r = _Reader(payload, "texture")
    epoch, convention, codec, w, h = r.unpack("IBBHH")
    return TextureMessage(epoch, codec, w, h, r.rest(), convention)


_SCENE_HEAD = struct.Struct("<IHHIBHHB")   # epoch, number, key, first frame, codec, width, height, parameter count


def _encode_scene(m: SceneMessage) -> bytes:
    return (_SCENE_HEAD.pack(m.epoch, m.number, m.key, m.first_seq, m.codec, m.width, m.height, len(m.params))
            + np.asarray(m.params, "<f4").tobytes() + m.data)


def _decode_scene(payload: bytes) -> SceneMessage:
    r = _Reader(payload, "scene")
    epoch, number, key, first_seq, codec, w, h, n = r.unpack("IHHIBHHB")
    with np.errstate(invalid="ignore"):      # a signalling NaN casts with a warning; SceneMessage refuses it
        params = np.frombuffer(r.take(4 * n), "<f4").astype(np.float64)
    return SceneMessage(epoch, number, codec, w, h, tuple(params.tolist()), r.rest(), first_seq, key)


_APPEARANCE_HEAD = struct.Struct("<IHIBBHHBB")  # epoch, number, first frame, convention, codec, width, height, K,
#                                                 mode scale


def _encode_appearance(m: AppearanceMessage) -> bytes:
    return (_APPEARANCE_HEAD.pack(m.epoch, m.number, m.first_seq, m.convention, m.codec, m.width, m.height,
                                  m.n_modes, m.mode_scale) + np.asarray(m.gains, "<f4").tobytes() + m.data)


def _decode_appearance(payload: bytes) -> AppearanceMessage:
    r = _Reader(payload, "appearance")
    epoch, number, first_seq, convention, codec, w, h, k, scale = r.unpack("IHIBBHHBB")
    _need(k <= MAX_APPEARANCE_MODES, f"appearance of {k} modes (at most {MAX_APPEARANCE_MODES})")
    gains = np.frombuffer(r.take(4 * k), "<f4").astype(np.float64)
    return AppearanceMessage(epoch, number, first_seq, codec, w, h, tuple(gains.tolist()), r.rest(), convention,
                             scale)


_CODECS = {
    TYPE_INFO: (InfoMessage, _encode_info, _decode_info, MAX_INFO_PAYLOAD),
    TYPE_TEXTURE: (TextureMessage, _encode_texture, _decode_texture, _TEXTURE_HEAD.size + MAX_TEXTURE_BYTES),
    TYPE_SCENE: (SceneMessage, _encode_scene, _decode_scene, _SCENE_HEAD.size + 4 * (6 + MAX_AUS) + MAX_TEXTURE_BYTES),
    TYPE_APPEARANCE: (AppearanceMessage, _encode_appearance, _decode_appearance,
                      _APPEARANCE_HEAD.size + 4 * MAX_APPEARANCE_MODES + MAX_TEXTURE_BYTES),
}
_TYPE_OF = {cls: t for t, (cls, _, _, _) in _CODECS.items()}


# ---- compact messages: frames and stats ----------------------------------------------------------
def _crc(data: bytes, poly: int, bits: int) -> int:
    top, mask, reg = 1 << (bits - 1), (1 << bits) - 1, 0
    for byte in data:
        reg ^= byte << (bits - 8)
        for _ in range(8):
            reg = ((reg << 1) ^ poly) & mask if reg & top else (reg << 1) & mask
    return reg


def crc8(data: bytes) -> int:
    """CRC-8, polynomial x^8 + x^2 + x + 1 (0x07), register 0, no reflection, no final XOR."""
    return _crc(data, 0x07, 8)


def crc16(data: bytes) -> int:
    """CRC-16/XMODEM: polynomial 0x1021, register 0, no reflection, no final XOR."""
    return _crc(data, 0x1021, 16)


def number_after(number: int, than: int) -> bool:
    """Whether u16 message number `number` (a scene's, an appearance model's) comes after `than` (serial order)."""
    return 0 < ((number - than) & 0xFFFF) < 0x8000


def number_before(number: int, than: int) -> bool:
    """Whether u16 message number `number` comes before `than` (serial order; half the circle away counts as
    before)."""
    return ((number - than) & 0xFFFF) >= 0x8000


def appearance_tiles(modes: int, mode_scale: int) -> int:
    """Tiles of an appearance picture, side by side: the mean, then ceil(modes / mode_scale^2) blocks of modes."""
    return 1 + -(-int(modes) // int(mode_scale) ** 2)


def _check_prefix(epoch: int, seq: int) -> bytes:
    """What keys a compact message's check: the epoch and the full sequence number (u32 LE each)."""
    return struct.pack("<II", epoch & 0xFFFFFFFF, seq & 0xFFFFFFFF)


def _frames_head(seq_low: int, count: int) -> bytes:
    if count == 1:
        return bytes([COMPACT | seq_low])
    return bytes([COMPACT | FRAMES_BUNDLE | seq_low, count - 2])


_STATS = struct.Struct("<BIBBBBBHHhHHH")
_STATS_CHECK = struct.Struct("<H")


def stats_fields(m: StatsMessage) -> tuple[int, ...]:
    """A report's values as they travel: seq, frames, measured, lost, re-initialised, refreshed, then PSNR mean
    and min (0.01 dB), SSIM mean (1/32767), encoder time p50 and max (0.01 ms) and AAM iterations (0.01), as
    integers - the `stats` message's fields, and those of a report in a frames message's stream."""
    return (m.seq, m.frames, m.measured, m.lost, m.reinitialised, m.refreshed,
            round(m.psnr_mean_db * 100), round(m.psnr_min_db * 100), round(m.ssim_mean * 32767),
            round(m.encoder_ms_p50 * 100), round(m.encoder_ms_max * 100), round(m.iterations_mean * 100))


def stats_of_fields(f, check: int = 0, scene: int | None = None, appearance: int | None = None) -> StatsMessage:
    """The report whose `stats_fields` are `f`; values the fields would clamp are refused (ProtocolError), so a
    decoded report encodes to the fields it came from."""
    _need(max(f[6], f[7]) <= PSNR_MAX * 100, f"stats PSNR {f[6]}, {f[7]} (0.01 dB) past {PSNR_MAX} dB")
    _need(-32767 <= f[8] <= 32767, f"stats SSIM {f[8]} (1/32767) outside -1 ... 1")
    return StatsMessage(f[0], f[1], f[2], f[3], f[4], f[5], f[6] * 0.01, f[7] * 0.01, f[8] / 32767,
                        f[9] * 0.01, f[10] * 0.01, f[11] * 0.01, check, scene, appearance)


def _stats_body(m: StatsMessage) -> bytes:
    head = COMPACT | COMPACT_STATS | (STATS_SCENE if m.scene is not None else 0) | \
        (STATS_APPEARANCE if m.appearance is not None else 0)
    announced = b"".join(struct.pack("<H", v) for v in (m.scene, m.appearance) if v is not None)
    return _STATS.pack(head, *stats_fields(m)) + announced


def _encode_compact(msg) -> bytes:
    if isinstance(msg, FramesMessage):
        head = _frames_head(msg.seq_low, msg.count)
        return head + bytes([msg.check]) + msg.coded
    return _stats_body(msg) + _STATS_CHECK.pack(msg.check)


def _decode_compact(data: bytes):
    head = data[0]
    if head & COMPACT_STATS:
        _need(not head & STATS_RESERVED, f"reserved bits set in the stats head 0x{head:02x}")
        announced = [bool(head & STATS_SCENE), bool(head & STATS_APPEARANCE)]
        size = _STATS.size + 2 * sum(announced) + _STATS_CHECK.size
        _need(len(data) == size, f"stats message of {len(data)} bytes (this head's has {size})")
        f = _STATS.unpack_from(data)
        values = iter(struct.unpack_from(f"<{sum(announced)}H", data, _STATS.size))
        scene, appearance = (next(values) if a else None for a in announced)
        (check,) = _STATS_CHECK.unpack_from(data, size - _STATS_CHECK.size)
        return stats_of_fields(f[1:], check, scene, appearance)
    seq_low = head & (SEQ_MOD - 1)
    if head & FRAMES_BUNDLE:
        _need(len(data) >= 3, f"truncated frames bundle: {len(data)} bytes")
        _need(data[1] <= MAX_BUNDLE - 2, f"frames bundle count byte {data[1]} (the count less 2: 0..{MAX_BUNDLE - 2})")
        return FramesMessage(seq_low, data[1] + 2, data[2], data[3:])
    _need(len(data) >= 2, f"truncated frames message: {len(data)} bytes")
    return FramesMessage(seq_low, 1, data[1], data[2:])


def encode_message(msg) -> bytes:
    """The bytes of a message object: an envelope (header + payload + CRC-32, README "Envelope") for info,
    texture, scene and appearance, the compact form for frames and stats."""
    if isinstance(msg, (FramesMessage, StatsMessage)):
        return _encode_compact(msg)
    t = _TYPE_OF.get(type(msg))
    if t is None:
        raise ProtocolError(f"not a protocol message: {type(msg).__name__}")
    payload = _CODECS[t][1](msg)
    if len(payload) > _CODECS[t][3]:
        raise ProtocolError(f"{TYPE_NAMES[t]} payload of {len(payload)} bytes passes the cap {_CODECS[t][3]}")
    head = HEADER.pack(MAGIC, VERSION, t, len(payload)) + payload
    return head + TRAILER.pack(zlib.crc32(head))


def encode_packet(msg) -> Packet:
    """`encode_message(msg)` with the message's channel."""
    return Packet(msg.kind, encode_message(msg))


def message_type(data: bytes) -> int:
    """The type byte of an envelope after checking magic and version (cheap routing without parsing)."""
    _check_envelope_head(data)
    return data[5]


def _check_envelope_head(data) -> None:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"message must be bytes, got {type(data).__name__}")
    if len(data) < OVERHEAD:
        raise ProtocolError(f"truncated message: {len(data)} bytes, an envelope has at least {OVERHEAD}")
    if bytes(data[:4]) != MAGIC:
        raise ProtocolError(f"bad magic {bytes(data[:4])!r} (expected {MAGIC!r})")
    if data[4] != VERSION:
        raise ProtocolError(f"unknown protocol version {data[4]} (this decoder speaks {VERSION})")
    if data[5] not in _CODECS:
        raise ProtocolError(f"unknown message type {data[5]}")


def decode_message(data: bytes) -> Message:
    """Parse one message strictly (an envelope, or a compact frames or stats message). Raises only
    ProtocolError, with the precise reason. A compact message's check needs the epoch: `matches`."""
    if isinstance(data, (bytes, bytearray, memoryview)) and len(data) and data[0] & COMPACT:
        try:
            return _decode_compact(bytes(data))
        except ProtocolError:
            raise
        except (struct.error, ValueError, OverflowError) as e:   # defensive
            raise ProtocolError(f"malformed compact message: {e}") from None
    _check_envelope_head(data)
    data = bytes(data)
    _, _, t, length = HEADER.unpack_from(data)
    cap = _CODECS[t][3]
    if length > cap:
        raise ProtocolError(f"{TYPE_NAMES[t]} declares a payload of {length} bytes, past the cap of {cap}")
    end = HEADER.size + length
    if len(data) < end + TRAILER.size:
        raise ProtocolError(f"truncated {TYPE_NAMES[t]}: declares {length} payload bytes, "
                            f"message has {len(data) - OVERHEAD}")
    if len(data) > end + TRAILER.size:
        raise ProtocolError(f"{len(data) - end - TRAILER.size} trailing bytes after the {TYPE_NAMES[t]} message")
    (crc,) = TRAILER.unpack_from(data, end)
    if crc != zlib.crc32(data[:end]):
        raise ProtocolError(f"CRC mismatch in {TYPE_NAMES[t]} message (corrupted)")
    try:
        return _CODECS[t][2](data[HEADER.size:end])
    except ProtocolError:
        raise
    except (struct.error, ValueError, OverflowError) as e:  # defensive: the parsers above should not leak these
        raise ProtocolError(f"malformed {TYPE_NAMES[t]} payload: {e}") from None


def check_info(info: InfoMessage, model=None) -> None:
    """Raise ProtocolError unless `info` was made for this decoder's model (checksum and unit names)."""
    model = model or default_model()
    if info.model_checksum != model.checksum:
        raise ProtocolError(f"model checksum {info.model_checksum[:12]}... ({info.model_id}) does not match "
                            f"this decoder's {model.checksum[:12]}... ({model.version})")
    unknown = [n for n in info.au_names if n not in model.au_names]
    if unknown:
        raise ProtocolError(f"info names AUs {unknown} that {model.version} lacks")
    unknown = [n for n in info.shape_names if n not in model.su_names]
    if unknown:
        raise ProtocolError(f"info names shape units {unknown} that {model.version} lacks")
