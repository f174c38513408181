"""Synthetic test sequences with exact ground truth (Sec. VIII, after Strom 2002): a photo's face texture on
the Candide model, animated with a seeded semi-random motion and rendered on black like the paper's.

The photo is fitted automatically (dlib landmarks + `common.landmark_fit`, where the paper fitted by
hand); the truth is the parameter track (Eq. 6) and the vertices (Eq. 3) that were rendered.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.candide import default_model
from common.landmark_fit import AU_BOUNDS, FIT_SHAPE_UNITS, LandmarkFit, fit_landmarks, fold_free
from common.param_file import ParamTrack
from common.params import GLOBAL_NAMES, PAPER_AUS
from common.projection import FaceShape, focal_length

MOTIONS = ("gentle", "fast")

# Peak |value| of each global parameter for the two motions (radians; scale; translation in model units,
# where f = H/4 pixels is one unit: 0.12 units is 15 px at 512x512).
AMPLITUDE = {
    "gentle": {"rx": 0.15, "ry": 0.25, "rz": 0.12, "scale": 0.06, "tx": 0.12, "ty": 0.08},
    "fast": {"rx": 0.25, "ry": 0.40, "rz": 0.20, "scale": 0.10, "tx": 0.45, "ty": 0.30},
}
FREQUENCY_HZ = {"gentle": (0.04, 0.35), "fast": (0.2, 0.8)}   # range of the sinusoids' frequencies
FAST_STEP_PX_AT_512 = 10.0     # fast motion: the face jumps about this far every frame (scaled with size)

# Speech-like AU activity (values inside AU_BOUNDS, where the mesh does not fold)
SYLLABLE_HZ = (3.0, 5.0)       # syllable rate during an utterance
UTTERANCE_S = (1.0, 3.0)
PAUSE_S = (0.2, 0.8)
JAW_PEAK = (0.2, 0.6)          # jaw_drop at a syllable's peak
# Blinks (eyes_closed): about 18 a minute (people blink more while they talk), each a raised-cosine closure of 0.15-0.35 s to 0.8-1.0 (1: the
# lids meet). Drawn from their own random stream, so the other AUs of a seed do not change with them.
BLINK_HZ = 0.3
BLINK_S = (0.15, 0.35)
BLINK_PEAK = (0.8, 1.0)
BLINK_STREAM = 1


class FaceNotFound(ValueError):
    """No face was detected in the photo."""


@dataclass
class FaceModelFit:
    """A photo fitted for synthesis: the landmark fit (pose, sigma, AUs), its vertices in the photo and the
    texture extracted there (standard texture space, `common.warp`)."""

    fit: LandmarkFit
    vertices: np.ndarray
    texture: np.ndarray
    texture_mask: np.ndarray
    box: tuple


def default_face() -> np.ndarray:
    """The embedded default face: scikit-image's astronaut photo (Eileen Collins, NASA, public domain)."""
    from skimage import data
    return np.ascontiguousarray(data.astronaut()[:, :, :3])


def fit_face(face_rgb, detector=None, texture_size=None) -> FaceModelFit:
    """Detect and landmark the largest face of the photo, fit the model (pose, FIT_SHAPE_UNITS, the
    paper's AUs) and extract its texture. Texture side: 256 for faces under 256 px tall in the photo,
    else 512. Raises FaceNotFound when there is no face."""
    from common.warp import extract_texture
    from encoder.landmarks import LandmarkDetector

    image = np.asarray(face_rgb)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    image = np.ascontiguousarray(image[:, :, :3], dtype=np.uint8)
    h, w = image.shape[:2]
    faces = (detector or LandmarkDetector()).detect(image)
    if not faces:
        raise FaceNotFound("no face found in the image")
    face = faces[0]
    fit = fit_landmarks(face.points, w, h, PAPER_AUS, FIT_SHAPE_UNITS)
    model = default_model()
    # keep the person's standard shape (Eq. 5) fold-free: shrink sigma towards the mean face if needed,
    # then refit pose and AUs with that sigma so texture and truth use the same shape
    if not fold_free(model.shape(su_names=fit.su_names, sigma=fit.sigma)):
        sigma = fit.sigma.copy()
        while not fold_free(model.shape(su_names=fit.su_names, sigma=sigma)):
            sigma *= 0.8
        fit = fit_landmarks(face.points, w, h, PAPER_AUS, FIT_SHAPE_UNITS, sigma=sigma, init=fit.params)
    vertices = fit.vertices(w, h)
    if texture_size is None:
        face_height = vertices[:, 1].max() - vertices[:, 1].min()
        texture_size = 256 if face_height < 256 else 512
    texture, mask = extract_texture(image, vertices, size=(texture_size, texture_size))
    return FaceModelFit(fit, vertices, texture, mask, face.box)


# ---- motion -----------------------------------------------------------------------------------------
def _sinusoids(rng, t, amplitude, freq_range, n=3):
    """A smooth signal within +-amplitude: sum of n sinusoids with random frequencies and phases and
    amplitudes that add up to at most `amplitude`."""
    weights = rng.dirichlet(np.ones(n)) * amplitude * rng.uniform(0.75, 1.0)
    freqs = rng.uniform(*freq_range, size=n)
    phases = rng.uniform(0, 2 * np.pi, size=n)
    return (weights[:, None] * np.sin(2 * np.pi * freqs[:, None] * t[None, :] + phases[:, None])).sum(0)


def _jumps(rng, n, step, bound):
    """Fast translation: a path that moves about `step` every frame, its direction wandering, reflected
    inside [-bound_x, bound_x] x [-bound_y, bound_y] (model units)."""
    bound = np.asarray(bound, float)
    pos = np.zeros((n, 2))
    angle = rng.uniform(0, 2 * np.pi)
    p = rng.uniform(-0.3, 0.3, 2) * bound
    for i in range(n):
        pos[i] = p
        angle += rng.normal(0, 0.6)
        p = p + step * rng.uniform(0.8, 1.2) * np.array([np.cos(angle), np.sin(angle)])
        for k in range(2):
            if abs(p[k]) > bound[k]:
                p[k] = np.sign(p[k]) * 2 * bound[k] - p[k]
                angle = np.pi - angle if k == 0 else -angle
    return pos


def _bumps(rng, t, rate_hz, duration_s, amplitude):
    """Occasional raised-cosine bumps (brow movements): Poisson onsets at `rate_hz`."""
    out = np.zeros_like(t)
    total = t[-1] + 1e-9 if len(t) else 0.0
    onset = rng.exponential(1.0 / rate_hz)
    while onset < total:
        d = rng.uniform(*duration_s)
        a = rng.uniform(*amplitude)
        tau = (t - onset) / d
        inside = (tau >= 0) & (tau <= 1)
        out[inside] += a * np.sin(np.pi * tau[inside]) ** 2
        onset += d + rng.exponential(1.0 / rate_hz)
    return out


def speech_aus(rng, t) -> dict[str, np.ndarray]:
    """Speech-like activity of the paper's six AUs over times t (seconds): the jaw opens and closes at a
    syllable rate of 3-5 Hz in utterances of 1-3 s separated by pauses; lip stretcher, lip corner
    depressor and upper lip raiser move a little with the syllables; the brows move now and then."""
    n = len(t)
    envelope = np.zeros(n)
    stretch = np.zeros(n)
    depress = np.zeros(n)
    raise_ = np.zeros(n)
    total = t[-1] + 1e-9 if n else 0.0
    start = rng.uniform(0.0, 0.3)
    while start < total:
        end = start + rng.uniform(*UTTERANCE_S)
        s = start
        while s < min(end, total):
            d = 1.0 / rng.uniform(*SYLLABLE_HZ)
            tau = (t - s) / d
            inside = (tau >= 0) & (tau < 1)
            shape = np.sin(np.pi * tau[inside]) ** 2
            envelope[inside] = rng.uniform(*JAW_PEAK) * shape
            stretch[inside] = rng.uniform(-0.15, 0.2) * shape
            depress[inside] = rng.uniform(-0.1, 0.1) * shape
            raise_[inside] = rng.uniform(0.0, 0.15) * shape
            s += d
        start = end + rng.uniform(*PAUSE_S)
    aus = {
        "jaw_drop": envelope,
        "lip_stretcher": stretch + _sinusoids(rng, t, 0.05, (0.05, 0.3), 2),
        "lip_corner_depressor": depress + _sinusoids(rng, t, 0.08, (0.05, 0.3), 2),
        "upper_lip_raiser": raise_,
        "brow_lowerer": _bumps(rng, t, 0.15, (0.5, 1.2), (0.1, 0.25)),
        "outer_brow_raiser": _bumps(rng, t, 0.3, (0.4, 1.0), (0.2, 0.4)),
    }
    return {k: np.clip(v, *AU_BOUNDS[k]) for k, v in aus.items()}


def blinks(rng, t) -> np.ndarray:
    """eyes_closed over times t (seconds): Poisson blinks at BLINK_HZ, each closing the lids (nearly) fully."""
    return np.clip(_bumps(rng, t, BLINK_HZ, BLINK_S, BLINK_PEAK), *AU_BOUNDS["eyes_closed"])


def make_motion(frames: int, size: int, fps: float, seed: int, motion: str, shape: FaceShape) -> np.ndarray:
    """The truth parameter rows (frames, 6 + n) over GLOBAL_NAMES + shape.au_names (PAPER_AUS for `demo
    synth`; "eyes_closed" blinks): seeded semi-random pose around the centre of the image (face about half the image height),
    speech-like AUs and blinks (an AU with no generator stays 0). Every row is fold-free for `shape` (AUs
    are shrunk towards 0 on a frame that would fold)."""
    if motion not in MOTIONS:
        raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / float(fps)
    amp, freq = AMPLITUDE[motion], FREQUENCY_HZ[motion]
    used = shape.standard[shape.model.used_vertices()]
    centre = 0.5 * (used[:, :2].min(0) + used[:, :2].max(0))   # the face's bounding-box centre
    p = np.zeros((frames, 6 + len(shape.au_names)))
    for k, name in enumerate(GLOBAL_NAMES[:4]):
        p[:, k] = _sinusoids(rng, t, amp[name], freq)
    if motion == "gentle":
        p[:, 4] = _sinusoids(rng, t, amp["tx"], (0.03, 0.2), 2)
        p[:, 5] = _sinusoids(rng, t, amp["ty"], (0.03, 0.2), 2)
    else:
        step = FAST_STEP_PX_AT_512 * (size / 512.0) / focal_length(size)
        p[:, 4:6] = _jumps(rng, frames, step, (amp["tx"], amp["ty"]))
    p[:, 4:6] -= centre * (1.0 + p[:, 3:4])                  # centred in the image
    aus = speech_aus(rng, t)
    aus["eyes_closed"] = blinks(np.random.default_rng((seed, BLINK_STREAM)), t)
    for k, name in enumerate(shape.au_names):
        p[:, 6 + k] = aus.get(name, 0.0)
    for i in range(frames):
        while not fold_free(shape.model_points(p[i, 6:])):
            p[i, 6:] *= 0.8
    return p


# ---- the sequence -----------------------------------------------------------------------------------
class RenderedFrames:
    """The frames of a synthetic sequence, rendered on demand (RGB uint8 size x size on black):
    `len()`, indexing and iteration; the same index always gives the same bytes."""

    def __init__(self, shape: FaceShape, params: np.ndarray, texture: np.ndarray, size: int):
        self.shape, self.params, self.texture, self.size = shape, params, texture, size
        self._renderer = None

    def __len__(self):
        return len(self.params)

    def _render(self, i):
        if self._renderer is None:
            from common.renderer import Renderer
            self._renderer = Renderer(self.size, self.size)
            self._renderer.set_texture(self.texture)
        frame, _ = self._renderer.render_params(self.shape, self.params[i])
        return frame

    def __getitem__(self, i):
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame {i} of {n}")
        return self._render(i % n)

    def __iter__(self):
        for i in range(len(self)):
            yield self._render(i)

    def close(self):
        if self._renderer is not None:
            self._renderer.release()
            self._renderer = None


@dataclass
class SyntheticSequence:
    """A synthetic talking head: `frames` (RenderedFrames), the exact `truth` (ParamTrack in the contract
    layout), the face `texture` and the photo's fit (`source.fit.residual_px` is the landmark residual)."""

    frames: RenderedFrames
    truth: ParamTrack
    texture: np.ndarray
    source: FaceModelFit
    motion: str
    seed: int

    @property
    def residual_px(self) -> float:
        return self.source.fit.residual_px

    def close(self):
        self.frames.close()


def make_sequence(face_rgb=None, frames: int = 120, size: int = 512, fps: float = 25.0, seed: int = 0,
                  motion: str = "gentle", detector=None, au_names=PAPER_AUS) -> SyntheticSequence:
    """Fit the photo (default: `default_face()`), extract its texture and animate `au_names` (Sec. VIII; add
    "eyes_closed" for blinks). Raises FaceNotFound when the photo has no face, ValueError for bad arguments."""
    if frames < 1 or size < 16 or fps <= 0:
        raise ValueError(f"need frames >= 1, size >= 16 and fps > 0, got {frames}, {size}, {fps}")
    source = fit_face(default_face() if face_rgb is None else face_rgb, detector)
    fit = source.fit
    shape = FaceShape(None, au_names, fit.su_names, fit.sigma)
    params = make_motion(frames, size, fps, seed, motion, shape)
    vertices = np.stack([shape.project(row, size, size) for row in params])
    truth = ParamTrack(list(GLOBAL_NAMES + shape.au_names), params, list(fit.su_names), fit.sigma.copy(), vertices,
                       (size, size), float(fps))
    return SyntheticSequence(RenderedFrames(shape, params, source.texture, size), truth, source.texture,
                             source, motion, seed)
