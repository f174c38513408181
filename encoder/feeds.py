"""Where the encoder's parameters come from: the AAM tracker live (Sec. IV-VII), or a recorded parameter track.

A feed turns source frame i into a FeedFrame (p' of Eq. 6, or none when the face is lost), says when the
session can start (the person model is ready) and what to describe it with (AUs, shape sigma of Eq. 5), and
where the one-time texture is cut from.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import numpy as np

from common.param_file import ParamTrack
from common.projection import FaceShape
from encoder.tracker import AamTracker


@dataclass
class FeedFrame:
    """One frame's worth of encoder input: parameters p' (Eq. 6) and what the tracker says about them."""

    params: np.ndarray | None         # (P,) or None when the face is lost
    image: np.ndarray | None = None   # RGB source frame, when there is one
    lost: bool = False
    reinitialised: bool = False
    iterations: int = 0
    error: float = 0.0


def finite(x) -> float:
    """np.nan_to_num for one float (NaN -> 0, +-inf -> +-max), without numpy's per-call overhead."""
    x = float(x)
    if math.isfinite(x):
        return x
    return 0.0 if math.isnan(x) else math.copysign(sys.float_info.max, x)


class TrackedFeed:
    """Live tracking with the AAM tracker. Frames of the enrolment window (the first second with a face:
    sigma and the texture model are learnt there) give no parameters; `ready` once the model is final."""

    can_reinitialise = True

    def __init__(self, tracker: AamTracker):
        self.tracker = tracker
        self.names = list(tracker.names)
        self._enrol_images: dict[int, np.ndarray] = {}    # source index -> frame, while enrolling

    @property
    def ready(self) -> bool:
        return bool(self.tracker.final)

    @property
    def shape_names(self) -> list:
        return list(self.tracker.su_names)

    @property
    def shape(self) -> np.ndarray:
        return np.asarray(self.tracker.sigma, float)

    @property
    def threshold_info(self) -> dict:
        return dict(self.tracker.threshold_info)

    def analyse(self, i: int, image) -> FeedFrame:
        tracker = self.tracker
        if not tracker.final:
            self._enrol_images[i] = image
        r = tracker.track(image)
        if not tracker.final and not tracker.collecting and tracker.init is None:
            self._enrol_images.clear()                   # no face yet: nothing of the window to keep
        while len(self._enrol_images) > 4 * tracker.n_enrol + 8:
            self._enrol_images.pop(next(iter(self._enrol_images)))
        if r.lost or r.enrolling:
            return FeedFrame(None, image, True, bool(r.recovered), int(r.iterations), finite(r.error))
        p = r.params if tuple(r.params.au_names) == tuple(tracker.au_names) else r.params.with_aus(tracker.au_names)
        return FeedFrame(np.asarray(p.vector(), float), image, False, bool(r.recovered), int(r.iterations),
                         finite(r.error))

    def enrolment(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """[(source frame, final fit p')] of the enrolment window (the analysis learns its threshold there)."""
        tracker = self.tracker
        out = [(self._enrol_images[i], r.params.vector())
               for i, r in zip(tracker.enrolment_indices, tracker.enrolment_results) if i in self._enrol_images]
        self._enrol_images = {}
        return out

    def texture_source(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(frame, vertices) the one-time texture is cut from: the most frontal enrolment frame."""
        return self.tracker.texture_frame

    def reinitialise(self) -> None:
        """Re-initialise the tracker on the next frame: a search from a fresh landmark fit (sigma kept)
        competes with the tracked one and the better acceptable fit is kept (AamTracker.reinitialise)."""
        self.tracker.reinitialise()


class ReplayFeed:
    """A recorded parameter file (`demo synth` truth or `encoder track` output), frame by frame; the source's
    images, when given alongside, give the texture and the analysis-by-synthesis."""

    can_reinitialise = False
    ready = True
    threshold_info: dict = {}

    def __init__(self, track: ParamTrack):
        self.track = track
        self.names = list(track.names)
        self.shape_names = list(track.shape_names)
        self.shape = np.asarray(track.shape, float)
        self._first = None

    def __len__(self) -> int:
        return len(self.track)

    def analyse(self, i: int, image) -> FeedFrame:
        t = self.track
        lost = t.tracker.get("lost")
        is_lost = bool(lost[i]) if lost is not None else not np.all(np.isfinite(t.params[i]))
        if self._first is None and image is not None and not is_lost:
            self._first = (image, t.params[i])
        get = lambda k, d: t.tracker[k][i] if k in t.tracker else d     # noqa: E731
        return FeedFrame(None if is_lost else t.params[i], image, is_lost,
                         iterations=int(get("iterations", 0)), error=float(get("error", 0.0)))

    def enrolment(self) -> None:
        """No enrolment: the analysis learns its threshold from the first second of frames instead."""
        return None

    def texture_source(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(frame, vertices) of the first frame with a face and an image."""
        if self._first is None:
            return None
        image, p = self._first
        shape = FaceShape(au_names=self.names[6:], su_names=self.shape_names, sigma=self.shape)
        return image, shape.project(p, *self.track.image_size)

    def reinitialise(self) -> None:
        """A recording cannot be re-tracked."""
