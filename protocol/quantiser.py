"""Uniform quantiser of the animation parameters p' (Eq. 6): one step per parameter, sent in `info`.

Sec. II / IX of the paper (the parameters are what a model-based coder transmits). Dequantisation is an
integer times a float64 step stored exactly in the message, so encoder and decoder agree bit for bit.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.params import GLOBAL_NAMES

# Default steps, chosen well under tracking error (protocol/README.md, "Quantisation").
ROTATION_STEP = 0.002        # rad (~0.11 degree)
SCALE_STEP = 0.001           # relative size
TRANSLATION_STEP_PX = 0.1    # pixels in the session's image: step = 0.1 / f model units, f = H/4 (Eq. 3)
AU_STEP = 0.01               # per animation unit (Candide AU displacements are ~0.1-0.3 model units at 1.0)
# ... except where a unit's steps would be far finer than the others' in the image, or than what it shows: eye
# closure moves the lids 0.063 model units at 1.0 (the paper's six: 0.09-0.28) over a 0-1 range a blink spans,
# and at 0.01 its tracking jitter alone cost ~135 bit/s on the (blinkless) synthetic default; at 0.05 a step is
# ~0.4 px of lid on a face 250 px tall
AU_STEPS = {"eyes_closed": 0.05}

# Default magnitude limits (|q| <= limit), for robustness: a decoder rejects values beyond them.
ROTATION_LIMIT = np.pi       # rad
SCALE_LIMIT = 4.0            # 1 + scale in (-3, 5): covers any face size that fits an image
TRANSLATION_LIMIT_PX = 2.0   # times max(W, H) pixels from the image centre
AU_LIMIT = 4.0               # animation units beyond +-4 are meaningless for Candide

MAX_LIMIT = 2 ** 24          # no quantised value needs more than 25 bits with its sign
# Appearance coefficients (common.appearance) travel as integers: the encoder scales each mode so that one step
# is the precision it wants (APPEARANCE_STEPS_PER_SIGMA steps per standard deviation of the coefficient).
APPEARANCE_STEPS_PER_SIGMA = 8
APPEARANCE_LIMIT = 8 * APPEARANCE_STEPS_PER_SIGMA    # +-8 standard deviations
# The scene's motion (encoder.scene_motion): shifts of the scene mesh's head and outer rings, in frame pixels.
SCENE_MOTION_STEP_PX = 0.5
SCENE_MOTION_LIMIT = 48                               # +-24 pixels


def translation_step(height: int, px: float = TRANSLATION_STEP_PX) -> float:
    """Translation step in model units for `px` pixels in an image `height` high (f = H/4)."""
    return 4.0 * px / float(height)


@dataclass(frozen=True)
class QuantiserEntry:
    """One parameter's row of the quantiser table: step (float64), magnitude limit in steps, predictor
    (0-4: fixed weight w, P frames predict q1 + floor(w (q1 - q0) / 4); 5: backward-adaptive choice of
    w among 0, 2, 4) and the intra Exp-Golomb order."""

    step: float
    limit: int
    predictor: int = 5
    intra_order: int = 4


class Quantiser:
    """q = round(x / step) clipped to +-limit; x' = q * step (float64, exact on both sides)."""

    def __init__(self, entries):
        self.entries = tuple(entries)
        self.steps = np.array([e.step for e in self.entries], dtype=np.float64)
        self.limits = np.array([e.limit for e in self.entries], dtype=np.int64)
        self.steps.setflags(write=False)
        self.limits.setflags(write=False)

    @classmethod
    def default(cls, au_names, image_size, predictor: int = 5, step_scale: float = 1.0,
                appearance_modes: int = 0, scene_motion: int = 0) -> "Quantiser":
        """The default table for `au_names` in an image of `image_size` = (W, H), then `appearance_modes` rows
        of step 1 (the coefficients' scale is in the modes), then `scene_motion` rows of half a pixel;
        `step_scale` multiplies every parameter's step (0.5: finer, ~4 dB more rendered PSNR for ~10-20 % more
        bits)."""
        w, h = int(image_size[0]), int(image_size[1])
        k = float(step_scale)
        if not (np.isfinite(k) and 1e-3 <= k <= 1e3):
            raise ValueError(f"step scale {step_scale} outside [0.001, 1000]")
        t_px = TRANSLATION_STEP_PX * k
        rows = []
        for name in GLOBAL_NAMES:
            if name in ("rx", "ry", "rz"):
                step, limit, order = ROTATION_STEP * k, ROTATION_LIMIT, 5
            elif name == "scale":
                step, limit, order = SCALE_STEP * k, SCALE_LIMIT, 5
            else:
                step, limit, order = translation_step(h, t_px), TRANSLATION_LIMIT_PX * max(w, h) * 4.0 / h, 7
            rows.append(QuantiserEntry(step, min(MAX_LIMIT, int(np.ceil(limit / step))), predictor, order))
        for name in au_names:
            step = AU_STEPS.get(name, AU_STEP) * k
            rows.append(QuantiserEntry(step, min(MAX_LIMIT, int(np.ceil(AU_LIMIT / step))), predictor, 3))
        rows += [QuantiserEntry(1.0, APPEARANCE_LIMIT, predictor, 3)] * int(appearance_modes)
        rows += [QuantiserEntry(SCENE_MOTION_STEP_PX, SCENE_MOTION_LIMIT, predictor, 3)] * int(scene_motion)
        return cls(rows)

    def __len__(self):
        return len(self.entries)

    def __eq__(self, other):
        return isinstance(other, Quantiser) and self.entries == other.entries

    def quantise(self, x) -> np.ndarray:
        """Nearest integer multiple of the step (ties away from zero), clipped to the limits; int64."""
        x = np.asarray(x, dtype=np.float64).reshape(len(self.entries))
        if not np.all(np.isfinite(x)):
            raise ValueError(f"cannot quantise non-finite parameters {x}")
        r = x / self.steps
        q = np.sign(r) * np.floor(np.abs(r) + 0.5)
        return np.clip(q, -self.limits, self.limits).astype(np.int64)

    def quantise_hysteresis(self, x, previous, width: float = 1.0) -> np.ndarray:
        """Encoder-side noise gate: keep the previous value where |x/step - previous| <= width steps,
        else the nearest step. Removes tracking jitter below `width` steps (error <= width steps);
        the decoder needs nothing (it only sees integers)."""
        q = self.quantise(x)
        if previous is None:
            return q
        previous = np.asarray(previous, dtype=np.int64)
        r = np.asarray(x, dtype=np.float64) / self.steps
        keep = np.abs(r - previous) <= width
        return np.where(keep, previous, q)

    def dequantise(self, q) -> np.ndarray:
        """x' = q * step in float64: the same bits on every machine (IEEE 754 multiply)."""
        return np.asarray(q, dtype=np.int64).astype(np.float64) * self.steps
