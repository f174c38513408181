"""Block motion estimator that moves the model before the AAM search: one grey block between the eyes.

Paper Sec. VII: reference block from the old frame, three-level pyramid (two halvings), full search at the
coarsest level, 3x3 refinement on the medium and finest levels; the model is then translated by the result.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit


def grey_pyramid(image: np.ndarray, levels: int = 3) -> list[np.ndarray]:
    """[full, /2, /4 ...] grey images (Sec. VII step 2: subsampled by two, twice): uint8 for uint8 frames
    (the search reads them as they are, a quarter of float32's memory traffic), else float32."""
    g = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    pyr = [np.ascontiguousarray(g) if g.dtype == np.uint8 else np.asarray(g, np.float32)]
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

    The difference measure is the sum of squared differences rather than the paper's SAD (both are
    minimised by the true displacement of a rigidly moved block), computed by a compiled exhaustive search
    (`_ssd_search`): the coarsest level has a few hundred positions and the finer ones nine, too few for
    cv2.matchTemplate's set-up to pay."""

    def __init__(self, block: int = 64, search_range: int = 32, levels: int = 3, base: int = 1):
        step = 2 ** (levels - 1)
        self.base = max(1, int(base))            # the finest level is the frame area-downsampled by this
        self.block = max(step * 2, int(round(block / step)) * step)
        self.search_range = int(max(step, search_range))
        self.levels = int(levels)
        self._ref: list[np.ndarray] | None = None
        self._tl: tuple[int, int] | None = None   # top-left of the block at level 0, a multiple of `step`
        self._cache = None                        # (frame, pyramid, origin) of the last estimate

    @classmethod
    def for_face(cls, face_height_px: float, levels: int = 3, base: int = 1) -> "BlockMatcher":
        """Block and search range sized from the face: the paper's 64-pixel block and 128-pixel search
        area (+-32) fit a face of about 160 pixels; scale both with the face. `base` > 1 runs the
        estimator on the frame downsampled by that factor (a large face needs no full-resolution block)."""
        block = float(np.clip(0.4 * face_height_px / max(1, base), 16, 160))
        return cls(int(block), int(round(block / 2)), levels, base)

    @property
    def has_reference(self) -> bool:
        return self._ref is not None

    @property
    def centre(self) -> tuple[float, float] | None:
        """b: the centre of the reference block in the old frame (frame pixel coordinates)."""
        if self._tl is None:
            return None
        return (self._tl[0] + self.block / 2) * self.base, (self._tl[1] + self.block / 2) * self.base

    def reset(self) -> None:
        self._ref = None
        self._tl = None
        self._cache = None

    def _size(self, frame) -> tuple[int, int]:
        return frame.shape[1] // self.base, frame.shape[0] // self.base

    def _crop_pyramid(self, frame: np.ndarray, x0: int, y0: int, x1: int, y1: int):
        """Grey pyramid of the region x0..x1, y0..y1 (finest-level pixels) clipped to the frame, its origin
        aligned to the coarsest level's pixel so every level indexes the same grid; (pyramid, origin)."""
        step = 2 ** (self.levels - 1)
        w, h = self._size(frame)
        x0, y0 = max(0, x0) // step * step, max(0, y0) // step * step
        x1, y1 = min(w, x1), min(h, y1)
        if x1 - x0 < self.block or y1 - y0 < self.block:
            return None, (x0, y0)
        b = self.base
        crop = frame[y0 * b:y1 * b, x0 * b:x1 * b]
        if b > 1:
            if crop.ndim == 3:
                crop = cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY)
            crop = cv2.resize(crop, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        return grey_pyramid(crop, self.levels), (x0, y0)

    def set_reference(self, frame: np.ndarray, centre) -> bool:
        """Sec. VII step 1: store the grey block centred (as nearly as the pyramid's alignment allows) on
        `centre` (x, y) of the old frame (RGB or grey). False (and no reference) if it does not fit."""
        step = 2 ** (self.levels - 1)
        w, h = self._size(frame)
        if not np.all(np.isfinite(centre)):
            self.reset()
            return False
        x = int(round((centre[0] / self.base - self.block / 2) / step)) * step
        y = int(round((centre[1] / self.base - self.block / 2) / step)) * step
        if x < 0 or y < 0 or x + self.block > w or y + self.block > h:
            self.reset()
            return False
        pad = _PAD * step   # context so pyrDown's borders do not touch the block
        cached = self._cache
        if (cached is not None and cached[0] is frame and cached[2][0] + pad <= x and cached[2][1] + pad <= y
                and x + self.block + pad <= cached[2][0] + cached[1][0].shape[1]
                and y + self.block + pad <= cached[2][1] + cached[1][0].shape[0]):
            pyr, (ox, oy) = cached[1], cached[2]        # the new frame's search pyramid covers the block
        else:
            pyr, (ox, oy) = self._crop_pyramid(frame, x - pad, y - pad, x + self.block + pad,
                                               y + self.block + pad)
        self._cache = None
        bx, by = x - ox, y - oy
        self._ref = [pyr[l][(by >> l):(by >> l) + (self.block >> l), (bx >> l):(bx >> l) + (self.block >> l)].copy()
                     for l in range(self.levels)]
        self._tl = (x, y)
        return True

    def estimate(self, frame: np.ndarray) -> MotionEstimate:
        """Sec. VII steps 2-4 on the new frame: full search at the coarsest level within +-search_range
        of b, then 3x3 refinements on the finer levels. The displacement m is in frame pixels (a
        multiple of `base`)."""
        if self._ref is None:
            return MotionEstimate(0, 0, float("inf"), False)
        step = 2 ** (self.levels - 1)
        r = -(-self.search_range // step) * step                  # search range, whole coarse pixels
        pad = _PAD * step
        tx, ty = self._tl
        pyr, (ox, oy) = self._crop_pyramid(frame, tx - r - pad, ty - r - pad,
                                           tx + self.block + r + pad, ty + self.block + r + pad)
        if pyr is None:
            return MotionEstimate(0, 0, float("inf"), False)
        self._cache = (frame, pyr, (ox, oy))            # set_reference on this frame can reuse it
        tx, ty = tx - ox, ty - oy                                  # block position in the crop
        top = self.levels - 1
        x0, y0, rc = tx >> top, ty >> top, r >> top
        best = _search(pyr[top], self._ref[top], x0 - rc, y0 - rc, x0 + rc, y0 + rc)
        if best is None:
            return MotionEstimate(0, 0, float("inf"), False)
        mx, my = best[0] - x0, best[1] - y0                         # m at the coarsest level (step 3)
        for level in range(top - 1, -1, -1):                       # step 4: 3x3 refinement per level
            bx, by = (tx >> level) + 2 * mx, (ty >> level) + 2 * my
            found = _search(pyr[level], self._ref[level], bx - 1, by - 1, bx + 1, by + 1)
            if found is None:
                return MotionEstimate(0, 0, float("inf"), False)
            mx, my = found[0] - (tx >> level), found[1] - (ty >> level)
            best = found
        return MotionEstimate(int(mx) * self.base, int(my) * self.base, float(best[2]) / self._ref[0].size, True)


_PAD = 4   # coarse pixels of context around crops


def _search(image: np.ndarray, block: np.ndarray, x0: int, y0: int, x1: int, y1: int):
    """Best top-left (x, y, ssd) of `block` in `image` over x0..x1, y0..y1 (inclusive, clipped to where
    the block fits; the first in row order among equals); None when no position fits."""
    h, w = image.shape[:2]
    bh, bw = block.shape[:2]
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, w - bw), min(y1, h - bh)
    if x1 < x0 or y1 < y0:
        return None
    return _ssd_search(image, block, x0, y0, x1, y1)


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})   # the row sums vectorise
def _ssd_search(image, block, x0, y0, x1, y1):
    """The exhaustive search of `_search` (positions already clipped): sums of squared differences, exact
    for 8-bit images (integers, whatever the order of the sums)."""
    bh, bw = block.shape
    best, bx, by = np.inf, x0, y0
    for y in range(y0, y1 + 1):
        for x in range(x0, x1 + 1):
            ssd = 0.0
            for r in range(bh):
                irow = image[y + r]
                brow = block[r]
                acc = 0.0
                for c in range(bw):
                    d = np.float64(irow[x + c]) - np.float64(brow[c])
                    acc += d * d
                ssd += acc
            if ssd < best:
                best, bx, by = ssd, x, y
    return bx, by, best
