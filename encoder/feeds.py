"""Where the encoder's parameters come from: the AAM tracker live (Sec. IV-VII), or a recorded parameter track.

A feed turns source frames into FeedFrames (p' of Eq. 6, or none when the face is lost), in order, says when
the session can start (the person's shape, Eq. 5, is known) and what to describe it with (AUs, sigma). Frames
that come before that are held and handed over, every one, once it is known.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import numpy as np

from common.param_file import ParamTrack
from encoder.tracker import AamTracker


@dataclass
class FeedFrame:
    """One frame's worth of encoder input: parameters p' (Eq. 6) and what the tracker says about them."""

    index: int                        # source frame number, from 0
    params: np.ndarray | None         # (P,) or None when the face is lost
    image: np.ndarray | None = None   # RGB source frame, when there is one
    lost: bool = False
    reinitialised: bool = False
    iterations: int = 0
    error: float = 0.0
    relit: bool = False               # the tracker's texture modes were learnt again under a new light


def finite(x) -> float:
    """np.nan_to_num for one float (NaN -> 0, +-inf -> +-max), without numpy's per-call overhead."""
    x = float(x)
    if math.isfinite(x):
        return x
    return 0.0 if math.isnan(x) else math.copysign(sys.float_info.max, x)


class TrackedFeed:
    """Live tracking with the AAM tracker. Until the person's shape is measured (the first fraction of a
    second with a face) frames are held; then they all come out, fitted under it, and one per frame after.
    `hold_before_face` False (a camera) drops the frames before the first face instead of holding them."""

    can_reinitialise = True

    def __init__(self, tracker: AamTracker, hold_before_face: bool = True, max_held: int = 250):
        self.tracker = tracker
        self.names = list(tracker.names)
        self.hold_before_face = bool(hold_before_face)
        self.max_held = int(max_held)
        self.dropped = 0                      # frames never handed over (before the face, or past max_held)
        # (max_held: frames kept at most while the shape is unknown; the oldest go first)
        self._held: list[FeedFrame] = []

    @property
    def ready(self) -> bool:
        return self.tracker.shape is not None

    @property
    def shape_names(self) -> list:
        return list(self.tracker.su_names)

    @property
    def shape(self) -> np.ndarray:
        return np.asarray(self.tracker.sigma, float)

    @property
    def threshold_info(self) -> dict:
        return dict(self.tracker.threshold_info)

    def analyse(self, i: int, image) -> list[FeedFrame]:
        """Track frame i; the frames that can be coded now, in order."""
        tracker = self.tracker
        r = tracker.track(image)
        frame = self._frame(i, image, r)
        if not self.ready:
            if r.lost and not self._held and not self.hold_before_face:
                self.dropped += 1            # a camera before the first face: nothing to hold
                return []
            self._held.append(frame)
            if len(self._held) > self.max_held:
                self._held.pop(0)
                self.dropped += 1
            return []
        if not self._held:
            return [frame]
        resolved = dict(tracker.take_resolved())
        held = [self._frame(f.index, f.image, resolved[f.index]) if f.index in resolved else f for f in self._held]
        self._held = []
        return held + [frame]

    def finish(self) -> list[FeedFrame]:
        """End of input before the shape was measured: the tracker enrols on what it has and the held frames
        come out with their final fits."""
        if self.ready or not self._held:
            return []
        self.tracker.finish()
        if not self.ready:
            return []
        final = dict(zip(self.tracker.enrolment_indices, self.tracker.enrolment_results))
        held = [self._frame(f.index, f.image, final[f.index]) if f.index in final else f for f in self._held]
        self._held = []
        return held

    def _frame(self, i: int, image, r) -> FeedFrame:
        tracker = self.tracker
        if r.lost or r.pending:
            return FeedFrame(i, None, image, True, bool(r.recovered), int(r.iterations), finite(r.error))
        p = r.params if tuple(r.params.au_names) == tuple(tracker.au_names) else r.params.with_aus(tracker.au_names)
        return FeedFrame(i, np.asarray(p.vector(), float), image, False, bool(r.recovered), int(r.iterations),
                         finite(r.error), bool(r.relit))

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

    def __len__(self) -> int:
        return len(self.track)

    def analyse(self, i: int, image) -> list[FeedFrame]:
        t = self.track
        lost = t.tracker.get("lost")
        is_lost = bool(lost[i]) if lost is not None else not np.all(np.isfinite(t.params[i]))
        get = lambda k, d: t.tracker[k][i] if k in t.tracker else d     # noqa: E731
        return [FeedFrame(i, None if is_lost else t.params[i], image, is_lost,
                          iterations=int(get("iterations", 0)), error=float(get("error", 0.0)))]

    def finish(self) -> list[FeedFrame]:
        """Nothing is ever held."""
        return []

    def reinitialise(self) -> None:
        """A recording cannot be re-tracked."""
