"""Block motion estimator that moves the model before the AAM search: one grey block between the eyes.

Paper Sec. VII: reference block from the old frame, three-level pyramid (two halvings), full search at the
coarsest level, 3x3 refinement on the medium and finest levels; the model is then translated by the result.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


def grey_pyramid(image: np.ndarray, levels: int = 3) -> list[np.ndarray]:
    """[full, /2, /4 ...] float32 grey images (Sec. VII step 2: subsampled by two, twice)."""
    g = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    pyr = [np.asarray(g, np.float32)]
    for _ in range(levels - 1):
        pyr.append(cv2.pyrDown(pyr[-1]))
    return pyr


@dataclass
class MotionEstimate:
    """The block's displacement from the old frame to the new one, in full-resolution pixels."""

    dx: int
    dy: int
    ssd: float          # mean squared difference per pixel at the finest level (inf when no match)
    ok: bool            # False when the block or the search region lies outside the image


class BlockMatcher:
    """Sec. VII's estimator. `set_reference(pyramid, centre)` cuts the block b from the old frame;
    `estimate(pyramid)` finds it in the new frame. Block `block` pixels square (a multiple of 4 so
    every level stays aligned), searched within +-`search_range` pixels of b.

    The difference measure is the sum of squared differences (cv2.matchTemplate TM_SQDIFF) rather than
    the paper's SAD: OpenCV computes it in one vectorised call, and both are minimised by the true
    displacement of a rigidly moved block."""

    def __init__(self, block: int = 64, search_range: int = 32, levels: int = 3):
        step = 2 ** (levels - 1)
        self.block = max(step * 2, int(round(block / step)) * step)
        self.search_range = int(max(step, search_range))
        self.levels = int(levels)
        self._ref: list[np.ndarray] | None = None
        self._tl: tuple[int, int] | None = None   # top-left of the block at level 0, a multiple of `step`

    @classmethod
    def for_face(cls, face_height_px: float, levels: int = 3) -> "BlockMatcher":
        """Block and search range sized from the face: the paper's 64-pixel block and 128-pixel search
        area (+-32) fit a face of about 160 pixels; scale both with the face."""
        block = float(np.clip(0.4 * face_height_px, 16, 160))
        return cls(int(block), int(round(block / 2)), levels)

    @property
    def has_reference(self) -> bool:
        return self._ref is not None

    def reset(self) -> None:
        self._ref = None
        self._tl = None

    def set_reference(self, pyramid: list[np.ndarray], centre) -> bool:
        """Sec. VII step 1: store the block centred (as nearly as alignment allows) on `centre` (x, y)
        from the old frame's pyramid. Returns False (and forgets any reference) if it does not fit."""
        step = 2 ** (self.levels - 1)
        h, w = pyramid[0].shape[:2]
        x = int(round((centre[0] - self.block / 2) / step)) * step
        y = int(round((centre[1] - self.block / 2) / step)) * step
        if not np.all(np.isfinite(centre)) or x < 0 or y < 0 or x + self.block > w or y + self.block > h:
            self.reset()
            return False
        self._ref = [pyramid[l][(y >> l):(y >> l) + (self.block >> l), (x >> l):(x >> l) + (self.block >> l)].copy()
                     for l in range(self.levels)]
        self._tl = (x, y)
        return True

    def estimate(self, pyramid: list[np.ndarray]) -> MotionEstimate:
        """Sec. VII steps 2-4: full search at the coarsest level, then 3x3 refinements up to full size."""
        if self._ref is None:
            return MotionEstimate(0, 0, float("inf"), False)
        top = self.levels - 1
        x0, y0 = self._tl[0] >> top, self._tl[1] >> top
        r = -(-self.search_range // (2 ** top))                   # ceil: search range at the coarsest level
        best = _search(pyramid[top], self._ref[top], x0 - r, y0 - r, x0 + r, y0 + r)
        if best is None:
            return MotionEstimate(0, 0, float("inf"), False)
        mx, my = best[0] - x0, best[1] - y0                         # m at the coarsest level
        for level in range(top - 1, -1, -1):                       # step 4: 3x3 refinement per level
            bx, by = (self._tl[0] >> level) + 2 * mx, (self._tl[1] >> level) + 2 * my
            found = _search(pyramid[level], self._ref[level], bx - 1, by - 1, bx + 1, by + 1)
            if found is None:
                return MotionEstimate(0, 0, float("inf"), False)
            mx, my = found[0] - (self._tl[0] >> level), found[1] - (self._tl[1] >> level)
            best = found
        return MotionEstimate(int(mx), int(my), float(best[2]) / self._ref[0].size, True)


def _search(image: np.ndarray, block: np.ndarray, x0: int, y0: int, x1: int, y1: int):
    """Best top-left (x, y, ssd) of `block` in `image` over x0..x1, y0..y1 (inclusive, clipped to where
    the block fits); None when no position fits."""
    h, w = image.shape[:2]
    bh, bw = block.shape[:2]
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, w - bw), min(y1, h - bh)
    if x1 < x0 or y1 < y0:
        return None
    region = image[y0:y1 + bh, x0:x1 + bw]
    scores = cv2.matchTemplate(region, block, cv2.TM_SQDIFF)
    _, _, loc, _ = cv2.minMaxLoc(scores)
    return x0 + loc[0], y0 + loc[1], scores[loc[1], loc[0]]
