"""The scene around the face (paper Sec. VI.C: a complete model-based coder also needs the background and the rest
of the head): a whole source frame cut into the scene message with the face's parameters in it, decoded again -
what the decoder will draw behind the face - and SceneWatch, which asks for a new one when the picture outside the
face stays wrong (someone walked in, the camera moved, the head went where the scene's mesh cannot follow).

SceneCoder cuts an encoder's scenes: by default as one AV1 chain per epoch (protocol.scene_video: the first scene
a key frame, each refresh an inter frame predicted from the scenes before it), else as still pictures.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from common.projection import FaceShape
from common.quality import outline_mask
from common.scene import SceneMesh
from protocol import scene_video
from protocol.messages import CODEC_AV1, MAX_SCENE_CHAIN, Packet, SceneMessage, encode_packet
from protocol.texture import PICTURE_CODECS, decode_scene, encode_scene

SCENE_TARGET_PSNR_DB = 36.0   # the scene image's own PSNR over what the decoder shows of it (the first one)
SCENE_REFRESH_MARGIN_DB = 3.0 # a refresh aims this far above what the last scene gave fresh (warp error included)
SCENE_REFRESH_MIN_DB = 30.0   # ... but not below this
SCENE_MAX_BYTES = 16_000      # its size budget (a 360 x 288 frame takes ~4 KB at the target, 512 x 512 ~6-10 KB)
SCENE_BUDGET_BPS = 1500.0     # refreshes' long-run rate: of issue 16's 6 kbit/s, frames ~3.6, setup ~0.9
SCENE_CUT_DELAY_S = 0.25      # a refresh is cut in a thread and goes out this long after the frame it shows, or
SCENE_CUT_PATIENCE = 4        # as soon after as the cut is done; past this many delays the frame loop waits for it
SCENE_HIDDEN_MARGIN = 6       # pixels inside the face's outline that the face always covers (past the feather)
SCENE_RIM = 12                # pixels past the hidden part where the face's edge fades into the scene (a key's rim)
SCENE_CODECS = ("av1",) + PICTURE_CODECS     # av1: a chain of inter-coded refreshes; the rest: still pictures
CHAIN_RESTART = 2.0           # a new key once a chain's refreshes took this many times its key's bytes: a decoder
#                               that joins or lost a refresh fetches the chain, key and refreshes, at most ~3 keys


@dataclass(frozen=True)
class CapturedScene:
    """A scene ready to send: the message, its packet, the decoded image (the decoder's copy), the mesh both
    ends place it with."""

    message: SceneMessage
    packet: Packet
    decoded: np.ndarray
    mesh: SceneMesh

    @property
    def params(self) -> np.ndarray:
        return np.asarray(self.message.params, np.float64)

    def drawn_from(self, first_seq: int) -> "CapturedScene":
        """This scene, to be drawn from frame `first_seq` on (a scene cut in the background learns it when it
        goes out)."""
        message = replace(self.message, first_seq=int(first_seq) & 0xFFFFFFFF)
        return CapturedScene(message, encode_packet(message), self.decoded, self.mesh)


def hidden_part(frame_size: tuple[int, int], params, shape: FaceShape) -> np.ndarray:
    """(H, W) bool: the part of a frame of `frame_size` (W, H) that the face at `params` always covers (the
    inside of its outline, SCENE_HIDDEN_MARGIN pixels in): the decoder never shows the scene there."""
    w, h = frame_size
    vertices = shape.project(np.asarray(params, np.float64), w, h)
    inside = outline_mask(vertices, shape.model.used_vertices(), (h, w)).astype(np.uint8)
    k = 2 * SCENE_HIDDEN_MARGIN + 1
    return cv2.erode(inside, np.ones((k, k), np.uint8)) > 0


def _captured(message: SceneMessage, decoded: np.ndarray, shape: FaceShape) -> CapturedScene:
    # both ends place the mesh from the message's own (float32) parameters
    return CapturedScene(message, encode_packet(message), decoded,
                         SceneMesh.for_params(shape, message.params, (message.width, message.height)))


def capture_scene(frame: np.ndarray, params, shape: FaceShape, epoch: int, number: int,
                  first_seq: int = 0, target_psnr: float = SCENE_TARGET_PSNR_DB, codec: str | None = None) -> CapturedScene:
    """Frame `frame` (RGB uint8) with the face at parameters `params` (the values sent: dequantised) as scene
    `number` of encoder `epoch`, a still picture drawn from frame `first_seq` on, in picture `codec` (None: AVIF
    where OpenCV has it, protocol.texture.picture_codec). Its quality is chosen over the part of the frame the
    decoder shows from it (everything but the inside of the face's outline) to reach `target_psnr`."""
    hidden = hidden_part(frame.shape[1::-1], params, shape)
    message = encode_scene(flatten_hidden(frame, hidden), epoch, number, params, codec, mask=~hidden,
                           target_psnr=target_psnr,
                           max_bytes=SCENE_MAX_BYTES, first_seq=first_seq)
    return _captured(message, decode_scene(message), shape)


class SceneCoder:
    """An encoder's scenes in `codec` (None: "av1" where PyAV codes AV1 scenes, protocol.scene_video, else the
    still picture codec `picture_codec`, None: protocol.texture.picture_codec). With "av1" each epoch's scenes
    are one chain: the first a key frame at the quality `cut`'s `target_psnr` asks for, and at least
    SCENE_TARGET_PSNR_DB (chosen by bisection, as for a still; finer where its rim, the SCENE_RIM pixels where
    the face fades into it, falls short), each refresh an inter frame at the chain's QP whose hidden part repeats
    the scene before it (nothing to code there); a new key after CHAIN_RESTART keys' worth of refreshes,
    MAX_SCENE_CHAIN refreshes, or a new epoch. Every scene cut must go out: the next is predicted from it. One
    thread at a time."""

    def __init__(self, codec: str | None = None, picture_codec: str | None = None):
        if codec is not None and codec not in SCENE_CODECS:
            raise ValueError(f"unknown scene codec {codec!r} ({', '.join(SCENE_CODECS)})")
        if codec == "av1" and not scene_video.available():
            raise ValueError("this PyAV cannot code AV1 scenes (SVT-AV1 and dav1d)")
        self.codec = codec or ("av1" if scene_video.available() else picture_codec)
        self._chain = None        # the current chain's SceneChainEncoder (its last scene, its key's bytes)
        self._chain_of = None     # (epoch, key number) of that chain

    def cut(self, frame: np.ndarray, params, shape: FaceShape, epoch: int, number: int, first_seq: int = 0,
            target_psnr: float = SCENE_TARGET_PSNR_DB) -> CapturedScene:
        """Scene `number` of `epoch` from `frame` (RGB uint8) with the face at `params` (capture_scene)."""
        if self.codec != "av1":
            return capture_scene(frame, params, shape, epoch, number, first_seq, target_psnr, self.codec)
        hidden = hidden_part(frame.shape[1::-1], params, shape)
        h, w = frame.shape[:2]
        chain = self._chain
        if (chain is None or self._chain_of[0] != epoch or (chain.width, chain.height) != (w, h)
                or chain.bytes - chain.key_bytes > CHAIN_RESTART * chain.key_bytes
                or (number - self._chain_of[1]) & 0xFFFF > MAX_SCENE_CHAIN):
            self.close()
            k = 2 * SCENE_RIM + 1           # where the face fades into the scene: its edge needs the key's care
            rim = (cv2.dilate(hidden.astype(np.uint8), np.ones((k, k), np.uint8)) > 0) & ~hidden
            # a key sets the QP of every refresh in its chain (they are coded ~10 QP coarser than the key, whatever
            # their own target asks): so it aims at least at the first scene's target, not at the lower one a
            # refresh asks for after a stale stretch - a chain keyed low stays low until its next key (franck.mp4
            # over its 200 s: keyed at 30 dB, every refresh after 76 s at 24-26 dB, the whole frame at 22-24)
            key_target = max(float(target_psnr), SCENE_TARGET_PSNR_DB)
            self._chain, data, decoded = scene_video.start_chain(flatten_hidden(frame, hidden), ~hidden, key_target,
                                                                 SCENE_MAX_BYTES, rim)
            self._chain_of = (epoch, number)
        else:
            data, decoded = chain.encode(np.where(hidden[..., None], chain.last, frame))
        message = SceneMessage(int(epoch), int(number), CODEC_AV1, w, h, tuple(float(x) for x in params), data,
                               int(first_seq), self._chain_of[1])
        return _captured(message, decoded, shape)

    def close(self) -> None:
        if self._chain is not None:
            self._chain.close()
            self._chain = self._chain_of = None


def flatten_hidden(frame: np.ndarray, hidden: np.ndarray) -> np.ndarray:
    """`frame` with the part the face always covers (`hidden`) filled with the mean colour of the pixels just
    around it: the decoder never shows it, and its detail would cost the image coder a fifth of the scene's
    bytes (franck: 2846 -> 2176 B at the same 36 dB over the shown part)."""
    if not hidden.any():
        return frame
    ring = (cv2.dilate(hidden.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0) & ~hidden
    out = frame.copy()
    out[hidden] = np.round(frame[ring].mean(0)) if ring.any() else frame[hidden].mean(0)
    return out


@dataclass
class SceneWatch:
    """Whether the scene needs a new capture, from the analysis-by-synthesis of the whole frame every `every`-th
    analysed frame. The reference is the PSNR outside the face over the first `learn` checks after a capture
    (what a fresh scene gives: camera noise, the warp's own error). A new scene goes out when the change is
    lasting and has settled: for `lasting` checks in a row the picture outside the face is `drop_db` below the
    reference (or the face's motion has folded the scene's mesh), and the source itself has been still there
    over the last `lasting` checks (its picture outside the face as close to the one `lasting` checks before as
    a fresh scene is to the source) - a passing hand or a gesture does not freeze into the scene; someone who sat
    down, a moved camera, a switched light do. At most once per `min_interval` frames, and within a budget: the
    refreshes' bytes are paid from a credit that grows by `budget_bps` (None: no budget) over the frames checked,
    held to at most two scenes' worth; a refresh waits until the credit covers the last scene's size (what the
    next one is likely to cost). A folded mesh is not made to wait: the picture would tear."""

    every: int
    lasting: int
    min_interval: int
    drop_db: float = 3.0
    learn: int = 3
    budget_bps: float | None = None
    fps: float = 25.0
    credit_bytes: float = 0.0
    scene_bytes: int = 0              # the last scene's size (the estimate of the next)
    waited: int = 0                   # checks that wanted a new scene but found the budget spent
    checks: int = 0
    refreshes: int = 0
    unsettled: int = 0                # checks that found a lasting mismatch while the source still moved
    reference_db: float | None = None
    last_reference_db: float | None = None    # the reference of the scene before the current learning
    _learning: list = field(default_factory=list)
    _run: int = 0
    _past: list = field(default_factory=list)     # (small grey source, small face mask) of the last checks

    @classmethod
    def for_session(cls, fps: float, budget_bps: float | None = None) -> "SceneWatch":
        """Five checks a second (every 5th frame at 25 fps), a lasting change 1 s long, 4 s between scenes."""
        every = max(1, int(round(fps / 5.0)))
        return cls(every, max(2, int(round(fps / every))), max(1, int(round(4.0 * fps))), budget_bps=budget_bps,
                   fps=float(fps))

    def sent(self, nbytes: int) -> None:
        """A scene of `nbytes` went out (the first one too: it sets the size estimate and fills the credit)."""
        if self.scene_bytes == 0:
            self.credit_bytes = float(nbytes)        # the session starts able to pay for one refresh
        else:
            self.credit_bytes -= nbytes
        self.scene_bytes = int(nbytes)

    def due(self, seq: int) -> bool:
        """Whether frame `seq` is one to check."""
        return seq % self.every == 0

    def observe(self, residual, source_rgb: np.ndarray, frames_since_scene: int) -> bool:
        """One check (`residual`: AnalysisBySynthesis.compare_frame of `source_rgb`): True when a new scene should
        go out now."""
        self.checks += 1
        if self.budget_bps is not None:
            self.credit_bytes = min(self.credit_bytes + self.budget_bps / 8.0 * self.every / self.fps,
                                    2.0 * max(self.scene_bytes, 1))
        background = residual.background_psnr_db if math.isfinite(residual.background_psnr_db) else 200.0
        small = _small(source_rgb), _small(residual.face.astype(np.uint8) * 255) > 0
        self._past = (self._past + [small])[-(self.lasting + 1):]
        if self.reference_db is None:
            self._learning.append(background)
            if len(self._learning) >= self.learn:
                self.reference_db = float(np.median(self._learning))
            return False
        wrong = background < self.reference_db - self.drop_db or residual.folded > 0
        self._run = self._run + 1 if wrong else 0
        if self._run < self.lasting or frames_since_scene < self.min_interval:
            return False
        if not self._settled():
            self.unsettled += 1
            return False
        if (self.budget_bps is not None and residual.folded == 0 and self.credit_bytes < self.scene_bytes):
            self.waited += 1
            return False
        self.refreshes += 1
        self.restart()
        return True

    def _settled(self) -> bool:
        if len(self._past) <= self.lasting:
            return False
        (old, old_face), (new, new_face) = self._past[0], self._past[-1]
        keep = ~(old_face | new_face)
        if not keep.any():
            return False
        mse = float(np.mean((old[keep] - new[keep]) ** 2))
        still_db = 200.0 if mse == 0 else 10.0 * math.log10(255.0 ** 2 / mse)
        return still_db >= self.reference_db

    def restart(self) -> None:
        """A new scene went out: learn its reference afresh."""
        if self.reference_db is not None:
            self.last_reference_db = self.reference_db
        self.reference_db, self._learning, self._run = None, [], 0

    def refresh_target_db(self) -> float:
        """The quality a refresh aims at: a little above what the last scene gave while fresh (camera noise and
        the warp's own error, which no scene quality removes), at most the first scene's target - bytes spent
        past what the warp can show are wasted (a still room gives a high reference, a moving body a low one)."""
        if self.last_reference_db is None:
            return SCENE_TARGET_PSNR_DB
        return float(np.clip(self.last_reference_db + SCENE_REFRESH_MARGIN_DB, SCENE_REFRESH_MIN_DB,
                             SCENE_TARGET_PSNR_DB))

    def as_dict(self) -> dict:
        return {"every": self.every, "lasting": self.lasting, "min_interval": self.min_interval,
                "drop_db": self.drop_db, "checks": self.checks, "refreshes": self.refreshes,
                "unsettled": self.unsettled, "reference_db": self.reference_db, "budget_bps": self.budget_bps,
                "waited": self.waited, "credit_bytes": self.credit_bytes,
                "last_reference_db": self.last_reference_db}


def _small(image: np.ndarray) -> np.ndarray:
    """A quarter-size float32 copy (grey for colour): enough to tell a still picture from a moving one."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    return cv2.resize(image, (max(1, image.shape[1] // 4), max(1, image.shape[0] // 4)),
                      interpolation=cv2.INTER_AREA).astype(np.float32)
