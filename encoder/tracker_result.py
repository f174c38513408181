"""What the AAM tracker (encoder.tracker, paper Sec. IV-VII) says about each frame, and where it stands.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from common.landmark_fit import CORRESPONDENCE
from common.params import FaceParams
from common.texture_space import TextureConvention
from encoder.aam import SearchResult


@dataclass
class FrameResult:
    """The tracker's answer for one frame."""

    params: FaceParams
    vertices: np.ndarray              # (113, 2) projected vertices, frame pixels
    error: float                      # residual e of Eq. (11) at the final p' (nan when none)
    iterations: int                   # Delta p computations of the search (Eq. 12), 0 when none ran
    lost: bool                        # no trustworthy fit in this frame (params hold the last good fit)
    ms: float                         # time spent on the frame in `track` (decoding excluded)
    enrolling: bool = False           # a landmark fit of the enrolment window (before the AAM model exists)
    pending: bool = False             # ... fitted alone, before the person's shape is known: not final yet
    recovered: bool = False           # re-initialised from the detector in this frame
    motion: tuple = (0, 0)            # Sec. VII block displacement applied before the search (pixels)
    search: SearchResult | None = None
    held: bool = False                # a suspect fit the detector could not better: pose searched, AUs held
    relit: bool = False               # the texture model was learnt again under a new light in this frame


class TrackerState(enum.Enum):
    """Where the tracker is. Automatic start: WAITING (no face yet) -> ENROLLING (the window fills; the
    person's shape is measured on its first frames) -> TRACKING. Given start (`init`): WAITING -> TRACKING
    with a model of frame 0 while the window is tracked, then with the final one. LOST: the last frame had no
    acceptable fit; the next one is recovered."""

    WAITING = "waiting"
    ENROLLING = "enrolling"
    TRACKING = "tracking"
    LOST = "lost"


# The texture space of the normalised image (TrackerConfig.mouth_interior False / True): the paper's s-bar, or
# the decoder's texture space with the mouth interior
TRACKER_CONVENTIONS = {False: TextureConvention.NEUTRAL_FRONTAL_BOX, True: TextureConvention.OPEN_MOUTH_FRONTAL_BOX}

# Weights over the 113 vertices of the point between the eyes (mean of the four eye corners, dlib 36, 39,
# 42, 45), the centre of Sec. VII's reference block.
BETWEEN_EYES = CORRESPONDENCE[[36, 39, 42, 45]].mean(0)
