"""The automatic AAM face tracker the encoder drives frame by frame: enrolment, search, motion, recovery.

Paper Sec. IV-VII and App. A made automatic: the hand initialisation of Sec. V.B is replaced by dlib
landmarks and a least-squares fit (sigma over the first second, Eq. 5), the person-specific texture model
(Sec. V.A) and U (App. A) are learnt from the first second, Sec. VII's block matcher moves the model before
each search (Sec. IV.C), and a residual threshold learnt at enrolment declares the track lost.
"""
from __future__ import annotations

import collections
import math
import time
from dataclasses import dataclass

import numpy as np

from common.params import PAPER_AUS, FaceParams
from common.projection import FaceShape, vertex_bounds
from encoder.aam import DEFAULT_MAX_ITERATIONS, AamSearch, ModelProjection, SearchResult, WorkingImage
from encoder.block_matcher import BlockMatcher
from encoder.texture_model import DEFAULT_MODES, TextureModel, mirror_permutation
from encoder.update_matrix import DEFAULT_STEP, DEFAULT_STEPS, UpdateMatrix

NORMALISED_SIZES = ((40, 42), (80, 84), (160, 168))


def _fit_shape_units() -> tuple[str, ...]:
    from common.landmark_fit import FIT_SHAPE_UNITS
    return tuple(FIT_SHAPE_UNITS)


@dataclass
class TrackerConfig:
    """The tracker's design choices (Sec. IV.D); the defaults are the paper's."""

    au_names: tuple = PAPER_AUS              # the six AUs of Sec. V.A: Np = 12
    su_names: tuple | None = None            # shape units estimated at initialisation (None: the fit's set)
    size: tuple = (40, 42)                   # normalised image (Sec. IV.D: 40x42, 80x84, 160x168)
    colour: bool = True                      # RGB texture modes (False: grey)
    n_modes: int = DEFAULT_MODES             # texture modes (5, 10, 20)
    h: float = DEFAULT_STEP                  # App. A step size
    K: int = DEFAULT_STEPS                   # App. A number of steps
    max_iterations: int = DEFAULT_MAX_ITERATIONS
    tolerance: float = 0.05                  # relative e gain below which a step ends the search (0: paper)
    motion_estimation: bool = True           # Sec. VII
    enrol_seconds: float = 1.0               # enrolment window: the first second of video
    max_enrol_frames: int = 30
    refine_rounds: int = 1                   # AAM refinements of the enrolment fits before the final model
    work_ratio: float = 3.0                  # face height in working pixels / normalised height (anti-alias)
    lost_margin: float = 0.5                 # threshold = e_good + lost_margin * (e_bad - e_good)
    suspect_ratio: float = 4.0               # e above this many times its recent median: re-detect too,
    suspect_floor: float = 0.05              # ... when e is also above this fraction of the lost threshold
    min_inside: float = 0.75                 # fraction of the model's vertices that must lie in the frame

    def __post_init__(self):
        self.au_names = tuple(self.au_names)
        self.size = (int(self.size[0]), int(self.size[1]))
        if self.su_names is not None:
            self.su_names = tuple(self.su_names)


@dataclass
class InitialFit:
    """A given first-frame adaptation (the paper's manual one; `--init-from`): p' and the shape sigma."""

    params: FaceParams
    su_names: tuple
    sigma: np.ndarray


@dataclass
class FrameResult:
    """The tracker's answer for one frame."""

    params: FaceParams
    vertices: np.ndarray              # (113, 2) projected vertices, frame pixels
    error: float                      # residual e of Eq. (11) at the final p' (nan when none)
    iterations: int                   # Delta p computations of the search (Eq. 12), 0 when none ran
    lost: bool                        # no trustworthy fit in this frame (params hold the last good fit)
    ms: float                         # time spent on the frame in `track` (decoding excluded)
    enrolling: bool = False           # a provisional landmark fit of the enrolment window
    recovered: bool = False           # re-initialised from the detector in this frame
    motion: tuple = (0, 0)            # Sec. VII block displacement applied before the search (pixels)
    search: SearchResult | None = None


def _between_eyes_weights() -> np.ndarray:
    """Weights over the 113 vertices of the point between the eyes (mean of the four eye corners),
    the centre of Sec. VII's reference block."""
    from common.landmark_fit import CORRESPONDENCE
    return CORRESPONDENCE[[36, 39, 42, 45]].mean(0)


class AamTracker:
    """Tracks one face: `track(frame_rgb) -> FrameResult`, one call per frame.

    Without `init`, the first `enrol_seconds` of frames with a face are landmarked; at the end of that
    window sigma is estimated over them (one shared shape), their fits are refined with a first AAM, and
    the final texture model and U are learnt; those frames get provisional results (`enrolling`) and their
    final ones appear in `enrolment_results`. With `init` (frame 0's p' and sigma, e.g. `--init-from`),
    a first model is enrolled on frame 0 alone, the rest of the window is tracked with it (bootstrapping),
    and the model is then re-enrolled on the window at the tracker's own fits.
    """

    def __init__(self, config: TrackerConfig | None = None, frame_size=None, fps: float = 25.0,
                 init: InitialFit | None = None, detector=None):
        self.config = config or TrackerConfig()
        self.frame_size = None if frame_size is None else (int(frame_size[0]), int(frame_size[1]))
        self.fps = float(fps) if fps and fps > 0 else 25.0
        self.init = init
        self._detector = detector
        from common.warp import normaliser
        self.normaliser = normaliser(self.config.size, self.config.colour)
        self._mirror = mirror_permutation(self.normaliser)
        self._eyes = _between_eyes_weights()
        self.shape: FaceShape | None = None
        self.projection: ModelProjection | None = None
        self.search: AamSearch | None = None
        self.texture_model: TextureModel | None = None
        self.update_matrix: UpdateMatrix | None = None
        self.factor = 1
        self.threshold = np.inf
        self.threshold_info: dict = {}
        self.enrolled = False          # a model exists: the tracker runs the AAM search
        self.final = False             # the enrolment window is over: the model is final
        self.enrolment_results: list[FrameResult] = []
        self.enrolment_indices: list[int] = []
        self.training_seconds = 0.0
        self.texture_frame: tuple[np.ndarray, np.ndarray] | None = None
        self._window: list[tuple[int, np.ndarray, np.ndarray | None, np.ndarray | None]] = []
        self._frame_index = -1
        self._p: np.ndarray | None = None
        self._last_good: np.ndarray | None = None
        self._lost = False
        self._reinitialise = False
        self._recent_errors: collections.deque = collections.deque(maxlen=10)
        self._matcher: BlockMatcher | None = None
        self._prev_points = None

    # ---- public -----------------------------------------------------------------------------------
    @property
    def n_enrol(self) -> int:
        return int(max(1, min(self.config.max_enrol_frames, round(self.fps * self.config.enrol_seconds))))

    @property
    def au_names(self) -> tuple:
        return self.config.au_names

    @property
    def names(self) -> tuple:
        return FaceParams(None, self.au_names).names

    @property
    def su_names(self) -> tuple:
        return self.shape.su_names if self.shape is not None else ()

    @property
    def sigma(self) -> np.ndarray:
        return self.shape.sigma if self.shape is not None else np.zeros(0)

    @property
    def detector(self):
        if self._detector is None:
            from encoder.landmarks import LandmarkDetector
            self._detector = LandmarkDetector()
        return self._detector

    def reinitialise(self) -> None:
        """Ask for a re-initialisation from the detector on the next frame (e.g. when the encoder's
        analysis-by-synthesis sees a poor match): that frame's search from the previous fit and a search
        from a fresh landmark fit compete, the better acceptable one is kept."""
        if self.final:
            self._reinitialise = True

    @property
    def collecting(self) -> bool:
        """A face was found and the enrolment window is filling."""
        return bool(self._window) and not self.final

    def finish(self) -> None:
        """End of input: if the enrolment window never filled (a short video), enrol on what it holds."""
        if self.final or not self._window:
            return
        if self.init is None:
            self._enrol_from_landmarks()
        else:
            frames = [f for _, f, _, _ in self._window]
            params = self._enrol(frames, [p for _, _, _, p in self._window], refine=self.config.refine_rounds)
            self._finish_window(frames, params)

    def track(self, frame: np.ndarray) -> FrameResult:
        """Adapt the model to the next frame (RGB uint8 (H, W, 3))."""
        t0 = time.perf_counter()
        frame = np.asarray(frame)
        if self.frame_size is None:
            self.frame_size = (frame.shape[1], frame.shape[0])
        elif (frame.shape[1], frame.shape[0]) != self.frame_size:
            raise ValueError(f"frame is {frame.shape[1]}x{frame.shape[0]}, the tracker's "
                             f"{self.frame_size[0]}x{self.frame_size[1]}")
        self._frame_index += 1
        if self.init is not None:
            result = self._track_bootstrapped(frame)
        elif not self.final:
            result = self._collect(frame)
        else:
            result = self._step(frame)
        result.ms = (time.perf_counter() - t0) * 1e3
        return result

    # ---- the tracking step (Sec. VII then Sec. IV.C) ----------------------------------------------
    def _step(self, frame: np.ndarray) -> FrameResult:
        if self._lost:
            return self._recover(frame, None)
        p = self._p.copy()
        motion = (0, 0)
        if self.config.motion_estimation and self._matcher is not None and self._matcher.has_reference:
            m = self._matcher.estimate(frame)                    # Sec. VII: translate the model by m
            if m.ok:
                f = self.projection.f
                p[4] += m.dx / f
                p[5] -= m.dy / f
                motion = (m.dx, m.dy)
        res = self.search.run(self._work(frame, p), p)
        verts = self.projection.frame_vertices(res.params)
        if (self._reinitialise or self._suspect(res.error)
                or not self._acceptable(res.params, res.error, verts)):
            self._reinitialise = False
            return self._recover(frame, res, motion)
        return self._accept(frame, res, motion, verts=verts)

    def _suspect(self, e: float) -> bool:
        """A jump of e far above its recent level (a fit that slid off while staying under the lost
        threshold): worth a look by the detector, whose fit then competes with the tracked one."""
        recent = self._recent_errors
        if self.config.suspect_ratio <= 0 or len(recent) < 5:
            return False
        if e <= self.config.suspect_floor * self.threshold:
            return False
        level = float(np.median(recent))
        return e > self.config.suspect_ratio * max(level, self.threshold_info.get("e_good_median", 0.0))

    def _accept(self, frame, res: SearchResult, motion=(0, 0), recovered=False, verts=None) -> FrameResult:
        self._recent_errors.append(float(res.error))
        self._p = res.params.copy()
        self._last_good = self._p.copy()
        self._lost = False
        verts = self.projection.frame_vertices(self._p) if verts is None else verts
        if self.config.motion_estimation:
            self._matcher.set_reference(frame, self._eyes @ verts)   # Sec. VII step 1 for the next frame
        return FrameResult(FaceParams(self._p, self.au_names), verts, res.error, res.iterations, False, 0.0,
                           recovered=recovered, motion=motion, search=res)

    def _lost_result(self, res: SearchResult | None, motion=(0, 0)) -> FrameResult:
        self._lost = True
        if self._matcher is not None:
            self._matcher.reset()
        p = self._last_good if self._last_good is not None else np.zeros(len(self.names))
        return FrameResult(FaceParams(p, self.au_names), self.projection.frame_vertices(p),
                           float(res.error) if res is not None else float("nan"),
                           res.iterations if res is not None else 0, True, 0.0, motion=motion, search=res)

    def _acceptable(self, p: np.ndarray, e: float, verts=None) -> bool:
        """The track holds when e is below the threshold learnt at enrolment and the model is in the frame
        (`verts`: p's frame vertices, when already projected)."""
        if not (math.isfinite(e) and np.all(np.isfinite(p))) or e > self.threshold:
            return False
        return self._inside(p, verts)

    def _inside(self, p: np.ndarray, verts=None) -> bool:
        v = self.projection.frame_vertices(p) if verts is None else verts
        _, top, _, bottom, inside = vertex_bounds(v, self._used, self.frame_size)
        return bool(inside >= self.config.min_inside * len(self._used)
                    and 8 <= bottom - top <= 4 * self.frame_size[1])

    def _recover(self, frame, res: SearchResult | None, motion=(0, 0)) -> FrameResult:
        """Re-initialise from the detector (pose and AUs, sigma fixed) and search from there; the better
        acceptable one of that and `res` (the tracked search, if any) is kept; lost when neither is."""
        p0 = self._detect_params(frame, sigma=self.sigma)
        again = self.search.run(self._work(frame, p0), p0) if p0 is not None else None
        good = [r for r in (res, again) if r is not None and self._acceptable(r.params, r.error)]
        if good:
            best = min(good, key=lambda r: r.error)
            return self._accept(frame, best, motion, recovered=best is again)
        tried = [r for r in (res, again) if r is not None]
        return self._lost_result(min(tried, key=lambda r: r.error) if tried else None, motion)

    # ---- detection and landmark fits (the automatic replacement of the paper's hand fitting) -------
    def _landmarks(self, frame) -> np.ndarray | None:
        from encoder.landmarks import box_from_points
        if self._prev_points is not None:
            return self.detector.landmarks(frame, box_from_points(self._prev_points))
        faces = self.detector.detect(frame)
        return faces[0].points if faces else None

    def _detect_params(self, frame, sigma) -> np.ndarray | None:
        from common.landmark_fit import fit_landmarks
        faces = self.detector.detect(frame)
        if not faces:
            return None
        w, h = self.frame_size
        fit = fit_landmarks(faces[0].points, w, h, self.au_names, self.shape.su_names, sigma=sigma)
        return fit.params.vector()

    # ---- enrolment --------------------------------------------------------------------------------
    def _collect(self, frame) -> FrameResult:
        """Automatic initialisation: landmark the first second's frames, then enrol (Sec. V.A)."""
        from common.landmark_fit import fit_landmarks
        points = self._landmarks(frame)
        w, h = self.frame_size
        su = self.config.su_names if self.config.su_names is not None else _fit_shape_units()
        if points is None:
            self._prev_points = None
            p = np.zeros(6 + len(self.au_names))
            return FrameResult(FaceParams(p, self.au_names), FaceShape(None, self.au_names).project(p, w, h),
                               float("nan"), 0, True, 0.0, enrolling=True)
        self._prev_points = points
        fit = fit_landmarks(points, w, h, self.au_names, su)
        self._window.append((self._frame_index, frame.copy(), points, fit.params.vector()))
        result = FrameResult(fit.params, fit.vertices(w, h), float("nan"), 0, False, 0.0, enrolling=True)
        if len(self._window) >= self.n_enrol:
            self._enrol_from_landmarks()
            result = self.enrolment_results[-1]
        return result

    def _enrol_from_landmarks(self):
        from common.landmark_fit import fit_sequence
        w, h = self.frame_size
        su = self.config.su_names if self.config.su_names is not None else _fit_shape_units()
        fits = fit_sequence([pts for _, _, pts, _ in self._window], w, h, self.au_names, su)
        self._set_shape(FaceShape(None, self.au_names, fits[0].su_names, fits[0].sigma))
        frames = [f for _, f, _, _ in self._window]
        params = [fit.params.vector() for fit in fits]
        params = self._enrol(frames, params, refine=self.config.refine_rounds)
        self._finish_window(frames, params)

    def _track_bootstrapped(self, frame) -> FrameResult:
        """`init` given: enrol on frame 0, track the window with that model, re-enrol at its end."""
        if self.final:
            return self._step(frame)
        if not self.enrolled:
            init = self.init
            self._set_shape(FaceShape(None, self.au_names, init.su_names, init.sigma))
            p0 = init.params.with_aus(self.au_names).vector()
            self._enrol([frame], [p0], refine=0)
            self._matcher = BlockMatcher.for_face(self._face_height(p0), base=self.factor)
            res = SearchResult(p0, self.search.error(self._work(frame, p0), p0), 0, [], [], 1)
            result = self._accept(frame, res)
            self.threshold_info["bootstrap"] = True
        else:
            result = self._step(frame)
        if not result.lost:
            self._window.append((self._frame_index, frame.copy(), None, result.params.vector()))
        if self._frame_index + 1 >= self.n_enrol:
            frames = [f for _, f, _, _ in self._window]
            params = [p for _, _, _, p in self._window]
            params = self._enrol(frames, params, refine=self.config.refine_rounds)
            self._finish_window(frames, params)
            if self.enrolment_indices and self.enrolment_indices[-1] == self._frame_index:
                final = self.enrolment_results[-1]
                final.iterations, final.search = result.iterations, result.search
                result = final
        return result

    def _set_shape(self, shape: FaceShape):
        self.shape = shape
        self.projection = ModelProjection(shape, self.frame_size)
        self._used = shape.model.used_vertices()

    def _face_height(self, p) -> float:
        _, top, _, bottom, _ = vertex_bounds(self.projection.frame_vertices(p), self._used)
        return bottom - top

    def _work(self, frame, p) -> WorkingImage:
        """The working image for a search from p: a crop around the model, downsampled by `factor`."""
        x0, y0, x1, y1, _ = vertex_bounds(self.projection.frame_vertices(p), self._used)
        m = 0.25 * max(x1 - x0, y1 - y0)
        return WorkingImage.from_frame(frame, self.factor, (x0 - m, y0 - m, x1 + m, y1 + m),
                                       grey=not self.config.colour)

    def _enrol(self, frames, params, refine: int = 0) -> list[np.ndarray]:
        """Sec. V.A and App. A: texture model and U from frames at their fits; `refine` rounds of AAM
        search on the frames with the model so far, then the model again. Returns the final fits."""
        t0 = time.perf_counter()
        cfg = self.config
        self.factor = max(1, int(round(np.median([self._face_height(p) for p in params])
                                       / (cfg.work_ratio * cfg.size[1]))))
        params = [np.asarray(p, float) for p in params]
        for round_ in range(refine + 1):
            works = [self._work(f, p) for f, p in zip(frames, params)]
            textures = np.stack([self.normaliser.vector(wk.image, self.projection.vertices(p, wk))
                                 for wk, p in zip(works, params)])
            self.texture_model = TextureModel.train(textures, cfg.n_modes, self._mirror)
            self.update_matrix = UpdateMatrix.train(self.projection, self.normaliser, self.texture_model,
                                                    works, params, cfg.h, cfg.K)
            self.search = AamSearch(self.projection, self.normaliser, self.texture_model, self.update_matrix.U,
                                    cfg.max_iterations, cfg.tolerance)
            if round_ < refine:
                params = [self.search.run(wk, p).params for wk, p in zip(works, params)]
        self._learn_threshold(frames, params)
        self.enrolled = True
        self.training_seconds += time.perf_counter() - t0
        return params

    def _learn_threshold(self, frames, params):
        """The lost threshold: between the residuals of good fits (e of each enrolment frame at its fit
        under a model trained without it, so out of sample) and those of clearly wrong fits (the model
        moved by a third of the face, or shrunk/grown by 30%)."""
        cfg = self.config
        good = []
        if len(frames) >= 3:
            works = [self._work(f, p) for f, p in zip(frames, params)]
            tex = np.stack([self.normaliser.vector(wk.image, self.projection.vertices(p, wk))
                            for wk, p in zip(works, params)])
            for i in range(len(frames)):
                rest = np.delete(tex, i, 0)
                tm = TextureModel.train(rest, cfg.n_modes, self._mirror)
                good.append(tm.residual(tex[i])[1])
        else:
            good = [self.search.error(self._work(f, p), p) for f, p in zip(frames, params)]
        bad = []
        for f, p in zip(frames, params):
            shift = 0.33 * self._face_height(p) / self.projection.f
            for d in ((shift, 0), (-shift, 0), (0, shift), (0, -shift)):
                q = p.copy()
                q[4] += d[0]
                q[5] += d[1]
                bad.append(self.search.error(self._work(f, q), q))
            for s in (-0.3, 0.3):
                q = p.copy()
                q[3] = (1 + p[3]) * (1 + s) - 1
                bad.append(self.search.error(self._work(f, q), q))
        e_good = float(np.max(good))
        e_bad = float(np.percentile(bad, 10))
        self.threshold = e_good + cfg.lost_margin * max(0.0, e_bad - e_good)
        self.threshold_info.update(e_good_max=e_good, e_good_median=float(np.median(good)),
                                   e_bad_p10=e_bad, threshold=self.threshold)

    def _finish_window(self, frames, params):
        """End of the enrolment window: final fits of its frames, the texture frame, the state to track."""
        self.final = True
        self.enrolment_results = []
        self.enrolment_indices = [i for i, _, _, _ in self._window]
        for f, p in zip(frames, params):
            e = self.search.error(self._work(f, p), p)
            verts = self.projection.frame_vertices(p)
            self.enrolment_results.append(FrameResult(FaceParams(p, self.au_names), verts, e, 0,
                                                      False, 0.0))
        best = int(np.argmin([abs(p[0]) + abs(p[1]) + abs(p[2]) for p in params]))
        self.texture_frame = (frames[best], self.projection.frame_vertices(params[best]))
        self._matcher = BlockMatcher.for_face(self._face_height(params[-1]), base=self.factor)
        self._p = params[-1].copy()
        self._last_good = self._p.copy()
        self._lost = False
        if self.config.motion_estimation:
            self._matcher.set_reference(frames[-1], self._eyes @ self.projection.frame_vertices(self._p))
        self._window = []
