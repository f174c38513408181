"""Enrolment: the person model the tracker searches with, learnt from the first second of a face.

Paper Sec. V.A (the person-specific texture model from the first frames; the paper's hand fitting made
automatic: dlib landmarks and one joint least-squares fit give sigma, Eq. 5, and each frame's p') and App. A
(the update matrix U from perturbed fits), plus the lost threshold learnt from good and deliberately wrong fits.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import numpy as np

from common.landmark_fit import FIT_SHAPE_UNITS, LandmarkFit, fit_landmarks, fit_sequence, parameter_bounds
from common.params import FaceParams
from common.projection import FaceShape, vertex_bounds
from common.warp import Normaliser
from encoder.aam import AamSearch, ModelProjection, WorkingImage
from encoder.landmarks import box_from_points
from encoder.texture_model import TextureModel
from encoder.tracker_config import TrackerConfig
from encoder.update_matrix import UpdateMatrix


class WindowFrame(NamedTuple):
    """One frame of the enrolment window."""

    index: int                     # the tracker's frame number (its index-th `track` call, from 0)
    frame: np.ndarray              # RGB uint8, kept until the model is learnt
    points: np.ndarray | None      # dlib's 68 landmarks (automatic start); None when tracked (bootstrapping)
    params: np.ndarray             # the frame's fit p' (Eq. 6)


@dataclass
class PersonModel:
    """Everything the search needs about one person: the shape (Eq. 5), Eq. (3) on the frame, the texture
    model (Eq. 1), U (App. A) and the search built from them, the working-image downsampling and the lost
    threshold on the residual e (Eq. 11) with the figures it was learnt from."""

    shape: FaceShape
    projection: ModelProjection
    texture_model: TextureModel
    update_matrix: UpdateMatrix
    search: AamSearch
    factor: int                    # working image = frame area-downsampled by this (anti-alias)
    colour: bool
    threshold: float = np.inf
    threshold_info: dict = field(default_factory=dict)   # e_good_max, e_good_median, e_bad_p10, threshold
    seconds: float = 0.0           # time spent learning it

    def work(self, frame, p) -> WorkingImage:
        """The working image for a search from p: a crop around the model, downsampled by `factor`."""
        return working_image(self.projection, frame, p, self.factor, self.colour)

    def face_height(self, p) -> float:
        return face_height(self.projection, p)


@dataclass
class EnrolmentResult:
    """What the end of the enrolment window gives: the model, each window frame's final fit and residual,
    and the frame (with its vertices) the one-time texture is cut from - the most frontal one."""

    model: PersonModel
    indices: list[int]             # WindowFrame.index of each fit
    fits: list[np.ndarray]         # final p' of each window frame
    errors: list[float]            # e (Eq. 11) of each final fit under the model
    texture_frame: tuple[np.ndarray, np.ndarray]
    last_frame: np.ndarray         # the window's last frame (the block matcher's first reference)
    textures: np.ndarray | None = None   # (N, L) j (Eq. 7) of each window frame at its final fit


def face_height(projection: ModelProjection, p) -> float:
    """Height in frame pixels of the model's used vertices at p'."""
    _, top, _, bottom, _ = vertex_bounds(projection.frame_vertices(p), projection.shape.model.used_vertices())
    return bottom - top


def working_image(projection: ModelProjection, frame, p, factor: int, colour: bool) -> WorkingImage:
    """The part of `frame` a search from p samples: the model's box grown by a quarter, downsampled by
    `factor` (encoder.aam.WorkingImage)."""
    x0, y0, x1, y1, _ = vertex_bounds(projection.frame_vertices(p), projection.shape.model.used_vertices())
    m = 0.25 * max(x1 - x0, y1 - y0)
    return WorkingImage.from_frame(frame, factor, (x0 - m, y0 - m, x1 + m, y1 + m), grey=not colour)


def learn(shape: FaceShape, frame_size, frames, params, config: TrackerConfig, normaliser: Normaliser,
          mirror: np.ndarray, refine: int = 0) -> tuple[PersonModel, list[np.ndarray]]:
    """Sec. V.A and App. A: the texture model and U from `frames` at their fits `params`; `refine` rounds of
    AAM search on the frames with the model so far, then the model again; then the lost threshold.
    Returns the model and the final fits."""
    t0 = time.perf_counter()
    projection = ModelProjection(shape, frame_size)
    factor = max(1, int(round(np.median([face_height(projection, p) for p in params])
                              / (config.work_ratio * config.size[1]))))
    params = [np.asarray(p, float) for p in params]
    for round_ in range(refine + 1):
        works = [working_image(projection, f, p, factor, config.colour) for f, p in zip(frames, params)]
        textures = np.stack([normaliser.vector(wk.image, projection.vertices(p, wk)) for wk, p in zip(works, params)])
        texture_model = TextureModel.train(textures, config.n_modes, mirror)
        update_matrix = UpdateMatrix.train(projection, normaliser, texture_model, works, params, config.h, config.K)
        search = AamSearch(projection, normaliser, texture_model, update_matrix.U, config.max_iterations,
                           config.tolerance, parameter_bounds(shape.au_names) if config.bounded else None)
        if round_ < refine:
            params = [search.run(wk, p).params for wk, p in zip(works, params)]
    model = PersonModel(shape, projection, texture_model, update_matrix, search, factor, config.colour)
    learn_threshold(model, frames, params, config, normaliser, mirror)
    model.seconds = time.perf_counter() - t0
    return model, params


def learn_threshold(model: PersonModel, frames, params, config: TrackerConfig, normaliser: Normaliser,
                    mirror: np.ndarray) -> None:
    """The lost threshold: between the residuals of good fits (e of each enrolment frame at its fit under a
    model trained without it, so out of sample) and those of clearly wrong fits (the model moved by a third
    of the face, or shrunk/grown by 30%): threshold = e_good + lost_margin (e_bad - e_good)."""
    good = []
    if len(frames) >= 3:
        works = [model.work(f, p) for f, p in zip(frames, params)]
        tex = np.stack([normaliser.vector(wk.image, model.projection.vertices(p, wk)) for wk, p in zip(works, params)])
        for i in range(len(frames)):
            tm = TextureModel.train(np.delete(tex, i, 0), config.n_modes, mirror)
            good.append(tm.residual(tex[i])[1])
    else:
        good = [model.search.error(model.work(f, p), p) for f, p in zip(frames, params)]
    bad = []
    for f, p in zip(frames, params):
        shift = 0.33 * model.face_height(p) / model.projection.f
        for d in ((shift, 0), (-shift, 0), (0, shift), (0, -shift)):
            q = p.copy()
            q[4] += d[0]
            q[5] += d[1]
            bad.append(model.search.error(model.work(f, q), q))
        for s in (-0.3, 0.3):
            q = p.copy()
            q[3] = (1 + p[3]) * (1 + s) - 1
            bad.append(model.search.error(model.work(f, q), q))
    e_good = float(np.max(good))
    e_bad = float(np.percentile(bad, 10))
    model.threshold = e_good + config.lost_margin * max(0.0, e_bad - e_good)
    model.threshold_info.update(e_good_max=e_good, e_good_median=float(np.median(good)), e_bad_p10=e_bad,
                                threshold=model.threshold)


class Enrolment:
    """The enrolment window of one tracker: the first `n_frames` frames with a face.

    Automatic start: `add_landmarked` finds the face in each frame (dlib, in a box around the previous
    frame's points once there are some) and fits it. The first `n_shape` of them are fitted alone until
    `measure_shape` fits them jointly (one sigma, Eq. 5: the person's shape, known from then on); later
    frames are fitted with that sigma; `from_landmarks` then learns the model at the window's fits. Given
    start (`--init-from`): `bootstrap` learns a first model on frame 0 alone, the tracker tracks the window
    with it and `add_tracked` keeps each fit; `from_tracked` learns the model again on the whole window.
    """

    def __init__(self, config: TrackerConfig, frame_size, n_frames: int, normaliser: Normaliser,
                 mirror: np.ndarray, detector: Callable[[], object], n_shape: int | None = None):
        self.config = config
        self.frame_size = (int(frame_size[0]), int(frame_size[1]))
        self.n_frames = int(n_frames)
        self.n_shape = self.n_frames if n_shape is None else max(1, min(int(n_shape), self.n_frames))
        self.normaliser, self.mirror = normaliser, mirror
        self._detector = detector            # () -> encoder.landmarks.LandmarkDetector, made when first needed
        self.window: list[WindowFrame] = []
        self.shape: FaceShape | None = None  # the person's shape, once measured (or given)
        self._previous_points: np.ndarray | None = None

    @property
    def su_names(self) -> tuple:
        return self.config.su_names if self.config.su_names is not None else tuple(FIT_SHAPE_UNITS)

    @property
    def full(self) -> bool:
        return len(self.window) >= self.n_frames

    @property
    def shape_due(self) -> bool:
        """Enough frames to measure the shape, and it is not measured yet."""
        return self.shape is None and len(self.window) >= self.n_shape

    def add_landmarked(self, index: int, frame: np.ndarray) -> LandmarkFit | None:
        """Landmark `frame` and fit it (alone, or with the measured sigma from the previous frame's fit); the
        frame joins the window. None when no face is found (the next search is a full detection)."""
        detector = self._detector()
        if self._previous_points is not None:
            points = detector.landmarks(frame, box_from_points(self._previous_points))
        else:
            faces = detector.detect(frame)
            points = faces[0].points if faces else None
        self._previous_points = points
        if points is None:
            return None
        w, h = self.frame_size
        if self.shape is None:
            fit = fit_landmarks(points, w, h, self.config.au_names, self.su_names)
        else:
            start = FaceParams(self.window[-1].params, self.config.au_names) if self.window else None
            fit = fit_landmarks(points, w, h, self.config.au_names, self.shape.su_names, sigma=self.shape.sigma,
                                init=start)
        self.window.append(WindowFrame(index, frame.copy(), points, fit.params.vector()))
        return fit

    def measure_shape(self) -> list[np.ndarray]:
        """The joint fit of the window's landmarks so far (one sigma, Eq. 5): the person's shape from now on.
        Returns the window frames' fits under it (they replace the single fits)."""
        w, h = self.frame_size
        fits = fit_sequence([wf.points for wf in self.window], w, h, self.config.au_names, self.su_names)
        self.shape = FaceShape(None, self.config.au_names, fits[0].su_names, fits[0].sigma)
        self.window = [wf._replace(params=fit.params.vector()) for wf, fit in zip(self.window, fits)]
        return [wf.params for wf in self.window]

    def add_tracked(self, index: int, frame: np.ndarray, params: np.ndarray) -> None:
        self.window.append(WindowFrame(index, frame.copy(), None, np.asarray(params, float)))

    def anchor(self, landmark_fits: dict) -> None:
        """Automatic start: the tracked fits follow the window's first fit, so they share its error; shift
        them all by the mean difference, over the frames that have one, between their landmark fits
        (`landmark_fits`: frame number -> p') and their tracked fits, in the rotations rx, ry and the AUs
        (what one frame's landmarks leave noisy; translation, scale and rz are well fixed by the AAM), kept
        in the fold-free box."""
        pairs = [(landmark_fits[wf.index], wf.params) for wf in self.window if wf.index in landmark_fits]
        if not pairs:
            return
        offset = np.mean([lm - tr for lm, tr in pairs], 0)
        offset[2:6] = 0.0
        lo, hi = parameter_bounds(self.config.au_names)
        self.window = [wf._replace(params=np.clip(wf.params + offset, lo, hi)) for wf in self.window]

    def bootstrap(self, shape: FaceShape, frame: np.ndarray, p0: np.ndarray) -> PersonModel:
        """A first model from one frame at a given fit (the paper's manual first-frame adaptation)."""
        model, _ = learn(shape, self.frame_size, [frame], [p0], self.config, self.normaliser, self.mirror, refine=0)
        model.threshold_info["bootstrap"] = True
        return model

    def from_landmarks(self) -> EnrolmentResult:
        """The model learnt at the window's landmark fits (the shape measured first if it is not yet)."""
        if self.shape is None:
            self.measure_shape()
        return self._learn(self.shape, [wf.params for wf in self.window])

    def from_tracked(self, shape: FaceShape, threshold_info: dict | None = None) -> EnrolmentResult:
        """The model learnt again at the window's tracked fits (`threshold_info`: figures to carry over)."""
        return self._learn(shape, [wf.params for wf in self.window], threshold_info)

    def _learn(self, shape: FaceShape, params, threshold_info: dict | None = None) -> EnrolmentResult:
        frames = [wf.frame for wf in self.window]
        model, params = learn(shape, self.frame_size, frames, params, self.config, self.normaliser, self.mirror,
                              refine=self.config.refine_rounds)
        if threshold_info:
            model.threshold_info = {**threshold_info, **model.threshold_info}
        works = [model.work(f, p) for f, p in zip(frames, params)]
        errors = [model.search.error(wk, p) for wk, p in zip(works, params)]
        textures = np.stack([self.normaliser.vector(wk.image, model.projection.vertices(p, wk))
                             for wk, p in zip(works, params)])
        best = int(np.argmin([abs(p[0]) + abs(p[1]) + abs(p[2]) for p in params]))
        result = EnrolmentResult(model, [wf.index for wf in self.window], params, errors,
                                 (frames[best], model.projection.frame_vertices(params[best])), frames[-1], textures)
        self.window = []
        return result
