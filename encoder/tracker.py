"""The automatic AAM face tracker the encoder drives frame by frame: search, motion, loss and recovery.

Paper Sec. IV-VII made automatic: the person model is learnt over the first second (encoder.enrolment,
Sec. V.A and App. A, the hand initialisation of Sec. V.B replaced by dlib landmarks), Sec. VII's block
matcher moves the model before each search (Sec. IV.C), and the residual threshold learnt at enrolment
declares the track lost; a lost or doubtful track is recovered from the detector - the enrolled person among
the faces in view, at a bounded cost while nobody is there (encoder.reacquisition) - and a lasting change of
the light on the face has the texture model learnt again (encoder.relighting).
"""
from __future__ import annotations

import math
import time
from concurrent.futures import Future

import numpy as np

from common.params import FaceParams
from common.projection import FaceShape, vertex_bounds
from common.warp import normaliser
from encoder.aam import SearchResult
from encoder.background import aside
from encoder.block_matcher import BlockMatcher
from encoder.enrolment import Enrolment, EnrolmentResult, PersonModel
from encoder.landmarks import LandmarkDetector
from encoder.reacquisition import DetectionSchedule, candidate_starts, reacquire_threshold
from encoder.relighting import LightingWatch
from encoder.residual_level import ResidualLevel
from encoder.texture_model import mirror_permutation
from encoder.tracker_config import InitialFit, TrackerConfig, load_initial_fit  # noqa: F401 (the tracker's API)
from encoder.tracker_result import BETWEEN_EYES, TRACKER_CONVENTIONS, FrameResult, TrackerState  # noqa: F401


class AamTracker:
    """Tracks one face: `track(frame_rgb) -> FrameResult`, one call per frame.

    Without `init`, the frames with a face are landmarked and fitted (flagged `enrolling`) until, after
    `shape_seconds`, one joint fit measures sigma (the person's shape, Eq. 5); until then results are `pending`.
    With `config.bootstrap` a first model learnt at the first fit then tracks those frames (handed over by
    `take_resolved`) and the rest of the `enrol_seconds` window, as with `init` below; else the window's frames
    are fitted with that sigma and encoder.enrolment learns the model there. The window's final results are
    `enrolment_results`. With `init` (frame 0's p' and sigma, e.g.
    `--init-from`), a first model is learnt on frame 0 alone, the rest of the window is tracked with it
    (bootstrapping), and the model is then learnt again on the window at the tracker's own fits: in the frame loop,
    or (`config.enrol_aside_seconds` > 0) in a thread beside it while the first model tracks on, the final one taking
    over that long after the window's end, at a frame fixed in advance (so the results do not depend on how long
    the learning took).
    """

    def __init__(self, config: TrackerConfig | None = None, frame_size=None, fps: float = 25.0,
                 init: InitialFit | None = None, detector=None):
        self.config = config or TrackerConfig()
        self.frame_size = None if frame_size is None else (int(frame_size[0]), int(frame_size[1]))
        self.fps = float(fps) if fps and fps > 0 else 25.0
        self.init = init
        self._detector = detector
        self.normaliser = normaliser(self.config.size, self.config.colour, TRACKER_CONVENTIONS[self.config.mouth_interior])
        self._mirror = mirror_permutation(self.normaliser)
        self.state = TrackerState.WAITING
        self.model: PersonModel | None = None
        self.enrolment_results: list[FrameResult] = []
        self.enrolment_indices: list[int] = []
        self.training_seconds = 0.0
        self.texture_frame: tuple[np.ndarray, np.ndarray] | None = None
        self._enrolment: Enrolment | None = None      # the open enrolment window (None once the model is final)
        self._frame_index = -1
        self._p: np.ndarray | None = None
        self._last_good: np.ndarray | None = None
        self._reinitialise_requested = False
        self._level = ResidualLevel(self.config.suspect_ratio, self.config.suspect_floor,
                                    int(round(self.config.hold_seconds * self.fps)) if self.config.hold_aus else 0)
        self._matcher: BlockMatcher | None = None
        self._used = None
        self._resolved: list[tuple[int, FrameResult]] = []
        self._window_start = 0                  # frame number of the enrolment window's first frame
        self._landmark_fits: dict = {}          # automatic bootstrap: frame number -> its landmark fit
        self._aside: tuple[Future, int] | None = None   # the final model learnt aside, the frame it takes over at
        self.schedule = DetectionSchedule(self.fps)  # detection while lost (encoder.reacquisition)
        self.lighting: LightingWatch | None = None   # the light on the face, once the model is final

    # ---- public -----------------------------------------------------------------------------------
    @property
    def n_enrol(self) -> int:
        return int(max(1, min(self.config.max_enrol_frames, round(self.fps * self.config.enrol_seconds))))

    @property
    def n_shape(self) -> int:
        """Frames of the automatic start's window that measure the shape (at most the window)."""
        return int(max(1, min(self.n_enrol, round(self.fps * self.config.shape_seconds))))

    @property
    def au_names(self) -> tuple:
        return self.config.au_names

    @property
    def names(self) -> tuple:
        return FaceParams(None, self.au_names).names

    @property
    def shape(self) -> FaceShape | None:
        """The person's shape (Eq. 5), once known: measured at the start, or given, or the model's."""
        if self.model is not None:
            return self.model.shape
        return self._enrolment.shape if self._enrolment is not None else None

    @property
    def su_names(self) -> tuple:
        return self.shape.su_names if self.shape is not None else ()

    @property
    def sigma(self) -> np.ndarray:
        return self.shape.sigma if self.shape is not None else np.zeros(0)

    def take_resolved(self) -> list[tuple[int, FrameResult]]:
        """(frame number, result) of the earlier `pending` frames that the shape measurement just gave fits
        under the person's shape, in order (empty when nothing new); each is handed over once."""
        out, self._resolved = self._resolved, []
        return out

    @property
    def threshold(self) -> float:
        """The lost threshold on e (Eq. 11) learnt at enrolment (inf before)."""
        return self.model.threshold if self.model is not None else np.inf

    @property
    def threshold_info(self) -> dict:
        return self.model.threshold_info if self.model is not None else {}

    @property
    def enrolled(self) -> bool:
        """A model exists: the tracker runs the AAM search."""
        return self.model is not None

    @property
    def final(self) -> bool:
        """The enrolment window is over: the model is final."""
        return self.model is not None and self._enrolment is None

    @property
    def collecting(self) -> bool:
        """A face was found and the enrolment window is filling (automatic start)."""
        return self.state is TrackerState.ENROLLING

    @property
    def detector(self):
        self._detector = self._detector or LandmarkDetector()
        return self._detector

    def reinitialise(self) -> None:
        """Ask for a re-initialisation from the detector on the next frame (e.g. the encoder's analysis-by-
        synthesis sees a poor match): its search and one from a fresh landmark fit compete, the better wins."""
        if self.final:
            self._reinitialise_requested = True

    def finish(self) -> None:
        """End of input: if the enrolment window never filled (a short video), enrol on what it holds; a final
        model being learnt aside takes over."""
        if self._aside is not None:
            self._take_over(None)
            return
        if self.final or self._enrolment is None or not self._enrolment.window:
            return
        if self.model is None:
            self._start_tracking(self._enrolment.from_landmarks())
        else:
            self._start_tracking(self._enrolment.from_tracked(self.model.shape, self.model.threshold_info))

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
        if self._frame_index == 0:
            self._enrolment = Enrolment(self.config, self.frame_size, self.n_enrol, self.normaliser, self._mirror,
                                        lambda: self.detector, self.n_shape)
        if self.model is None and self.init is None:
            result = self._collect(frame)
        elif self.model is None:
            result = self._bootstrap_window(frame, self._bootstrap(frame))
        else:
            result = self._step(frame)
            if self._aside is not None:
                if self._frame_index >= self._aside[1]:
                    self._take_over(frame)
            elif self._enrolment is not None:
                result = self._bootstrap_window(frame, result)
        result.ms = (time.perf_counter() - t0) * 1e3
        return result

    # ---- the tracking step (Sec. VII then Sec. IV.C) ----------------------------------------------
    def _step(self, frame: np.ndarray) -> FrameResult:
        if self.state is TrackerState.LOST:
            return self._recover(frame, None)
        model = self.model
        p = self._p.copy()
        motion = (0, 0)
        if self.config.motion_estimation and self._matcher is not None and self._matcher.has_reference:
            m = self._matcher.estimate(frame)                    # Sec. VII: translate the model by m
            if m.ok:
                f = model.projection.f
                p[4] += m.dx / f
                p[5] -= m.dy / f
                motion = (m.dx, m.dy)
        res = model.search.run(model.work(frame, p), p)
        verts = model.projection.frame_vertices(res.params)
        suspect = self._level.suspect(res.error, self.threshold, self.threshold_info.get("e_good_median", 0.0))
        if self._reinitialise_requested or suspect or not self._acceptable(res.params, res.error, verts):
            self._reinitialise_requested = False
            return self._recover(frame, res, motion, suspect)
        return self._accept(frame, res, motion, verts=verts)

    def _accept(self, frame, res: SearchResult, motion=(0, 0), recovered=False, verts=None,
                held=False) -> FrameResult:
        if not held:                             # a held fit's e stays out of the recent level
            self._level.add(res.error)
        self._p = res.params.copy()
        self._last_good = self._p.copy()
        self.state = TrackerState.TRACKING
        self.schedule.found()
        verts = self.model.projection.frame_vertices(self._p) if verts is None else verts
        if self.config.motion_estimation:
            self._matcher.set_reference(frame, BETWEEN_EYES @ verts)   # Sec. VII step 1 for the next frame
        texture, res.texture = res.texture, None          # the results kept by callers stay small
        return FrameResult(FaceParams(self._p, self.au_names), verts, res.error, res.iterations, False, 0.0,
                           recovered=recovered, motion=motion, search=res, held=held,
                           relit=self._watch_light(frame, texture))

    def _watch_light(self, frame, texture=None) -> bool:
        """The light on the face at the fit just accepted (`texture`: the search's j there, if any); True
        when the texture modes were learnt again under a changed light (encoder.relighting)."""
        if self.lighting is None or self._enrolment is not None:
            return False
        if not self.lighting.check(self.model, frame, self._p, texture, self.config.n_modes, self._mirror):
            return False
        self._level.restart()
        return True

    def _lost_result(self, res: SearchResult | None, motion=(0, 0)) -> FrameResult:
        self.state = TrackerState.LOST
        if self.lighting is not None:
            self.lighting.interrupt()
        if self._matcher is not None:
            self._matcher.reset()
        if res is not None:
            res.texture = None
        p = self._last_good if self._last_good is not None else np.zeros(len(self.names))
        return FrameResult(FaceParams(p, self.au_names), self.model.projection.frame_vertices(p),
                           float(res.error) if res is not None else float("nan"),
                           res.iterations if res is not None else 0, True, 0.0, motion=motion, search=res)

    def _acceptable(self, p: np.ndarray, e: float, verts=None) -> bool:
        """The track holds when e is below the threshold learnt at enrolment and the model is in the frame
        (`verts`: p's frame vertices, when already projected)."""
        if not (math.isfinite(e) and np.all(np.isfinite(p))) or e > self.threshold:
            return False
        return self._inside(p, verts)

    def _inside(self, p: np.ndarray, verts=None) -> bool:
        v = self.model.projection.frame_vertices(p) if verts is None else verts
        _, top, _, bottom, inside = vertex_bounds(v, self._used, self.frame_size)
        return bool(inside >= self.config.min_inside * len(self._used)
                    and 8 <= bottom - top <= 4 * self.frame_size[1])

    def _recover(self, frame, res: SearchResult | None, motion=(0, 0), suspect=False) -> FrameResult:
        """Re-initialise from the detector (pose and AUs, sigma fixed) and search from there, from every face
        found (encoder.reacquisition); the acceptable one of those and `res` (the tracked search, if any)
        with the lowest e is kept, a `suspect` tracked one with its AUs held (encoder.residual_level);
        lost when none is."""
        model = self.model
        tried = [res] if res is not None else []
        for p0 in self._candidate_starts(frame):
            tried.append(model.search.run(model.work(frame, p0), p0))
        lost = self.state is TrackerState.LOST   # then taken up again only by a fit that looks like the person
        bound = reacquire_threshold(self.threshold, self.threshold_info, self.config.reacquire_margin) if lost \
            else np.inf
        good = [r for r in tried if self._acceptable(r.params, r.error) and r.error <= bound]
        if good:
            best = min(good, key=lambda r: r.error)
            if lost:
                self._level.restart()            # a new stretch of track: the old level of e says nothing of it
            held = self._level.hold(res.params, self._last_good) if suspect and best is res else None
            if held is not None:
                best.params = held
                return self._accept(frame, best, motion, held=True)
            return self._accept(frame, best, motion, recovered=best is not res)
        return self._lost_result(min(tried, key=lambda r: r.error) if tried else None, motion)

    def _candidate_starts(self, frame) -> list[np.ndarray]:
        """p' of the faces in view, from a detection at the scale (and, when lost, the times) that the
        schedule says (encoder.reacquisition)."""
        height = self.model.face_height(self._last_good)
        if self.state is TrackerState.LOST:
            if not self.schedule.due(frame):
                return []
            faces = self.detector.detect_scaled(frame, self.schedule.scale(height))
        else:
            scale = self.schedule.tracking_scale(height, self.frame_size)
            faces = self.detector.detect(frame) if scale is None else self.detector.detect_scaled(frame, scale)
        return candidate_starts(faces, self.frame_size, self.model.shape, self.au_names)

    # ---- the start: enrolment (encoder.enrolment) -------------------------------------------------
    def _collect(self, frame) -> FrameResult:
        """Automatic initialisation: landmark the first second's frames, measure the shape on its first
        frames, then enrol (Sec. V.A)."""
        enrolment = self._enrolment
        fit = enrolment.add_landmarked(self._frame_index, frame)
        w, h = self.frame_size
        if fit is None:
            p = np.zeros(6 + len(self.au_names))
            return FrameResult(FaceParams(p, self.au_names), FaceShape(None, self.au_names).project(p, w, h),
                               float("nan"), 0, True, 0.0, enrolling=True)
        self.state = TrackerState.ENROLLING
        result = FrameResult(fit.params, fit.vertices(w, h), float("nan"), 0, False, 0.0, enrolling=True,
                             pending=enrolment.shape is None)
        if enrolment.shape_due:
            fits = enrolment.measure_shape()
            if self.config.bootstrap:
                return self._bootstrap_landmarked()
            resolved = [(wf.index, FrameResult(FaceParams(p, self.au_names), enrolment.shape.project(p, w, h),
                                               float("nan"), 0, False, 0.0, enrolling=True))
                        for wf, p in zip(enrolment.window, fits)]
            self._resolved = resolved[:-1]
            result = resolved[-1][1]
        if enrolment.full:
            self._start_tracking(enrolment.from_landmarks())
            result = self.enrolment_results[-1]
        return result

    def _bootstrap_landmarked(self) -> FrameResult:
        """Automatic start, shape just measured: as with a given start, a first model is learnt on the window's
        first frame at its landmark fit and tracks the frames so far (handed over by `take_resolved`) and the
        rest of the window, where the model is learnt again at the tracked fits: modes learnt from textures
        the AAM registered consistently, not from independent landmark fits whose jitter they would absorb."""
        enrolment = self._enrolment
        window, enrolment.window = enrolment.window, []
        self._window_start, first = window[0].index, window[0]
        self._landmark_fits = {wf.index: wf.params for wf in window} if self.config.anchor else {}
        self._set_model(enrolment.bootstrap(enrolment.shape, first.frame, first.params))
        self._matcher = BlockMatcher.for_face(self.model.face_height(first.params), base=self.model.factor)
        e, results = self.model.search.error(self.model.work(first.frame, first.params), first.params), []
        for wf in window:
            r = self._step(wf.frame) if results else self._accept(wf.frame, SearchResult(wf.params, e, 0, [], [], 1))
            if not r.lost:
                enrolment.add_tracked(wf.index, wf.frame, r.params.vector())
            results.append((wf.index, r))
        self._resolved = results[:-1]
        if len(enrolment.window) >= enrolment.n_frames:
            return self._bootstrap_window(window[-1].frame, results[-1][1], add=False)
        return results[-1][1]

    def _bootstrap(self, frame) -> FrameResult:
        """`init` given: a first model learnt on frame 0 at the given fit, which is accepted as it is."""
        init = self.init
        shape = FaceShape(None, self.au_names, init.su_names, init.sigma)
        p0 = init.params.with_aus(self.au_names).vector()
        self._set_model(self._enrolment.bootstrap(shape, frame, p0))
        self._matcher = BlockMatcher.for_face(self.model.face_height(p0), base=self.model.factor)
        res = SearchResult(p0, self.model.search.error(self.model.work(frame, p0), p0), 0, [], [], 1)
        return self._accept(frame, res)

    def _bootstrap_window(self, frame, result: FrameResult, add: bool = True) -> FrameResult:
        """A first model tracks the window (given start, or the automatic one's bootstrap): the fits are kept;
        at its end the model is learnt again on them, and this frame's result becomes its final fit."""
        if add and not result.lost:
            self._enrolment.add_tracked(self._frame_index, frame, result.params.vector())
        if self._frame_index + 1 - self._window_start < self._enrolment.n_frames:
            return result
        if not self._enrolment.window:           # nothing tracked in the window: the frame-0 model stays
            self._enrolment = None
            return result
        self._enrolment.anchor(self._landmark_fits)
        if self.config.enrol_aside_seconds > 0:
            # the first model goes on tracking; the window is the worker's from here (nothing else touches it)
            later = max(1, int(round(self.config.enrol_aside_seconds * self.fps)))
            self._aside = (aside("enrolment", self._enrolment.from_tracked, self.model.shape,
                                 dict(self.model.threshold_info)), self._frame_index + later)
            return result
        self._start_tracking(self._enrolment.from_tracked(self.model.shape, self.model.threshold_info))
        if self.enrolment_indices and self.enrolment_indices[-1] == self._frame_index:
            final = self.enrolment_results[-1]
            final.iterations, final.search = result.iterations, result.search
            result = final
        return result

    def _set_model(self, model: PersonModel) -> None:
        self.model = model
        self._used = model.shape.model.used_vertices()
        self.training_seconds += model.seconds

    def _take_over(self, frame: np.ndarray | None) -> None:
        """The final model learnt aside takes over (waiting for the rest of its learning, if any) from the
        state the first model reached at `frame` (None: the end of input)."""
        enrolled = self._aside[0].result()
        self._aside = None
        self._start_tracking(enrolled, reached=True, now=frame)

    def _start_tracking(self, enrolled: EnrolmentResult, reached: bool = False, now: np.ndarray | None = None) -> None:
        """End of the enrolment window: the final model, the window's final fits, the texture frame, and
        the state to track from: the last fit and the block matcher's reference at the window's last frame; or,
        for a model learnt aside (`reached`), the state the first model reached, at frame `now` (None: at the end
        of input)."""
        self._set_model(enrolled.model)
        self._enrolment = None
        model = enrolled.model
        self.enrolment_indices = list(enrolled.indices)
        self.enrolment_results = [FrameResult(FaceParams(p, self.au_names), model.projection.frame_vertices(p), e, 0,
                                              False, 0.0) for p, e in zip(enrolled.fits, enrolled.errors)]
        self.texture_frame = enrolled.texture_frame
        if self.config.relight:
            self.lighting = LightingWatch(self.normaliser, self.fps)
            self.lighting.reference(enrolled.textures)
        if not reached:                  # from the window's last fit, at its last frame
            self._p = enrolled.fits[-1].copy()
            self._last_good = self._p.copy()
            self.state = TrackerState.TRACKING
            now = enrolled.last_frame
        self._matcher = BlockMatcher.for_face(model.face_height(self._p), base=model.factor)
        if self.config.motion_estimation and now is not None and self.state is TrackerState.TRACKING:
            self._matcher.set_reference(now, BETWEEN_EYES @ model.projection.frame_vertices(self._p))
