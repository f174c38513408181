"""How a tracker is set up: its design choices (Sec. IV.D, V.A) and the given start that replaces the automatic
one (the paper's manual first-frame adaptation, Sec. V.B; `--init-from`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.candide import default_model
from common.errors import InputError
from common.param_file import ParamFileError, load_track
from common.params import PAPER_AUS, FaceParams
from encoder.aam import DEFAULT_MAX_ITERATIONS
from encoder.texture_model import DEFAULT_MODES
from encoder.update_matrix import DEFAULT_STEP, DEFAULT_STEPS

NORMALISED_SIZES = ((40, 42), (80, 84), (160, 168))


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
    # the normalised image j(i, p) of Eq. (7) on the paper's s-bar (texture convention 1), which "disregards the
    # pixel data between the lips" (Sec. IX); True: on texture convention 2, the mouth interior included. With
    # it the search trades jaw drop for upper lip raiser (the loopback's synthetic default from the truth's
    # frame 0: mean |error| 0.038 and 0.18 against 0.007 and 0.009), so it stays off by default.
    mouth_interior: bool = False
    enrol_seconds: float = 1.0               # enrolment window: the first second of video
    shape_seconds: float = 0.4               # automatic start: sigma from this much of it (then fixed)
    max_enrol_frames: int = 30
    refine_rounds: int = 1                   # AAM refinements of the enrolment fits before the final model
    # > 0: the final model (learnt at the window's end: ~0.9 s of work on franck.mp4 here) is learnt beside the
    # frame loop, in a thread at the lowest priority, and takes over this many seconds after the window's end, the
    # first model tracking until then (a live encoder: no freeze a second into the call). 0: learnt in the frame
    # loop, at once (offline tracking). Either way the results depend only on the frames, not on the timing.
    enrol_aside_seconds: float = 0.0
    work_ratio: float = 3.0                  # face height in working pixels / normalised height (anti-alias)
    lost_margin: float = 0.5                 # threshold = e_good + lost_margin * (e_bad - e_good)
    reacquire_margin: float = 0.25           # a lost track is taken up again at e <= e_good + this * (e_bad - e_good)
    suspect_ratio: float = 4.0               # e above this many times its recent median: re-detect too,
    suspect_floor: float = 0.05              # ... when e is also above this fraction of the lost threshold
    hold_aus: bool = True                    # ... and when the detector does no better (a hand over the mouth),
    hold_seconds: float = 2.0                # the AUs are held at the last good fit's, for up to this long
    min_inside: float = 0.75                 # fraction of the model's vertices that must lie in the frame
    bootstrap: bool = True                   # automatic start: the model of the window's first fit tracks the
                                             # window, then is learnt again there (False: at the landmark fits)
    anchor: bool = True                      # ... and its tracked fits are shifted to the landmark fits' mean
    bounded: bool = True                     # the search stays in the fold-free AU box (False: the paper's)
    relight: bool = True                     # a lasting change of the light on the face: the texture modes are
                                             # learnt again (encoder.relighting; False: the enrolled ones stay)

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


def load_initial_fit(path: str, size=None) -> InitialFit:
    """Frame 0 of a parameter file (its pose, AUs and sigma) - and nothing later, so evaluations stay honest.
    ParamFileError when the file is bad or made for another frame `size` (W, H)."""
    truth = load_track(path)
    if size is not None and tuple(truth.image_size) != tuple(size):
        raise ParamFileError(f"{path} is for {truth.image_size[0]}x{truth.image_size[1]} frames, the input is "
                             f"{size[0]}x{size[1]}")
    return InitialFit(FaceParams.from_names(truth.names, truth.params[0]), tuple(truth.shape_names),
                      np.asarray(truth.shape, float))


def parse_aus(text: str) -> tuple:
    """The AUs of a command line's `--aus a,b,c` (Candide-3's names, common.candide.default_model().au_names)."""
    aus = tuple(a.strip() for a in text.split(",") if a.strip())
    if not aus:
        raise InputError("--aus names no AU")
    known = default_model().au_names
    unknown = [a for a in aus if a not in known]
    if unknown:
        raise InputError(f"unknown AU {unknown[0]!r} (see common.candide.default_model().au_names)")
    if len(set(aus)) != len(aus):
        raise InputError(f"--aus names an AU twice: {text!r}")
    return aus
