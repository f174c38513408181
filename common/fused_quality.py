"""The analysis-by-synthesis residual in three calls (paper Sec. II.A, Fig. 1; the measures of Sec. VIII).

`box_figures` gives, for a face box, what `common.quality` gives in about forty numpy/OpenCV calls: the squared
error and pixel count over the face mask (`residual_energy`, hence PSNR) and the mask-averaged SSIM at a scale
(`ssim(..., scale=f)`: BT.601 luma, f x f block means, the 11 x 11 Gaussian window of sigma 1.5 with reflected
borders, population statistics, the blocks at least half covered by the mask). The encoder measures every
frame with it, after the frame is published; a frame is 40 ms apart from the last, and at that spacing the
cost of a computation grows with the number of separate library calls it makes far more than with its
arithmetic. So one compiled pass over the pixels gives the error and the five planes SSIM filters (the two
lumas, their squares and product), OpenCV's separable filter applies the window to each (its vectorised
filter beats a compiled loop by about 2x there), and a second compiled pass sums the SSIM map over the mask:
360 x 288 franck's face box in ~0.85 ms, against ~1.15 ms for the whole in one compiled loop.
`common.quality` stays the reference definition: tests/common/test_fused_quality.py checks that the two agree.

Compiled with numba (cached on disk next to this module after the first run).
"""
from __future__ import annotations

import cv2
import numpy as np
from numba import njit

from common.quality import SSIM_C1, SSIM_C2, SSIM_SIGMA, SSIM_WINDOW

_GAUSS = cv2.getGaussianKernel(SSIM_WINDOW[0], SSIM_SIGMA, cv2.CV_32F).ravel()   # what GaussianBlur uses
_MID = 128.0     # the lumas are filtered less mid-grey, so the float32 (co)variances keep their precision


@njit(cache=True, nogil=True)
def _block(planes, covered, R, C, x, y, m) -> None:
    """Block (R, C)'s entries of the five planes SSIM filters - the lumas x, y (less _MID), x^2, y^2, xy - and its
    masked pixels."""
    planes[0, R, C] = x
    planes[1, R, C] = y
    planes[2, R, C] = x * x
    planes[3, R, C] = y * y
    planes[4, R, C] = x * y
    covered[R, C] = m


@njit(cache=True, nogil=True)
def _pixels(source, r0, c0, rendered, mask, alpha, f, planes, covered):
    """The pixel pass: (squared error summed over the masked pixels and channels, masked pixels) of
    source[r0:r0+h, c0:c0+w] against rendered (h, w, >=3), the face mask being `mask` (h, w) or, with `alpha`,
    rendered's fourth channel (`mask` is then not read); and, per f x f block, into `planes` (5, H, W) the two
    lumas of the block means less _MID (x, y) and x^2, y^2, xy, and into `covered` (H, W) its mask pixels.
    (Indexed element by element, not through row views: numba then compiles it to about half the time.)"""
    h, w = rendered.shape[0], rendered.shape[1]
    H, W = h // f, w // f
    sums = np.zeros((7, W), np.int32)          # per block of the current block row: R, G, B of each image, mask
    sse = 0
    n = 0
    inv = np.float32(1.0 / (f * f))
    mid = np.float32(_MID)
    for i in range(h):
        R = i // f
        blocks = R < H
        for j in range(w):
            if alpha:
                m = np.int32(rendered[i, j, 3] != 0)
            else:
                m = np.int32(mask[i, j] != 0)
            s0 = np.int32(source[r0 + i, c0 + j, 0])
            s1 = np.int32(source[r0 + i, c0 + j, 1])
            s2 = np.int32(source[r0 + i, c0 + j, 2])
            t0, t1, t2 = np.int32(rendered[i, j, 0]), np.int32(rendered[i, j, 1]), np.int32(rendered[i, j, 2])
            sse += ((s0 - t0) * (s0 - t0) + (s1 - t1) * (s1 - t1) + (s2 - t2) * (s2 - t2)) * m
            n += m
            if f == 1:                            # a block is a pixel
                if blocks:
                    x = np.float32(0.299) * s0 + np.float32(0.587) * s1 + np.float32(0.114) * s2 - mid
                    y = np.float32(0.299) * t0 + np.float32(0.587) * t1 + np.float32(0.114) * t2 - mid
                    _block(planes, covered, i, j, x, y, m)
                continue
            C = j // f
            if blocks and C < W:                  # the block sums (integers, exact)
                sums[0, C] += s0
                sums[1, C] += s1
                sums[2, C] += s2
                sums[3, C] += t0
                sums[4, C] += t1
                sums[5, C] += t2
                sums[6, C] += m
        if f > 1 and blocks and i % f == f - 1:   # the block row is complete: luma of the block means
            for C in range(W):
                x = (np.float32(0.299) * sums[0, C] + np.float32(0.587) * sums[1, C]
                     + np.float32(0.114) * sums[2, C]) * inv - mid
                y = (np.float32(0.299) * sums[3, C] + np.float32(0.587) * sums[4, C]
                     + np.float32(0.114) * sums[5, C]) * inv - mid
                _block(planes, covered, R, C, x, y, sums[6, C])
            sums[:] = 0
    return sse, n


@njit(cache=True, nogil=True)
def _ssim_sum(windowed, covered, need):
    """(SSIM summed over the blocks with at least half their `need` pixels masked, those blocks) from the
    window-filtered planes (5, H, W) of `_pixels` (local means less _MID, then the second moments)."""
    H, W = covered.shape
    total = 0.0
    count = 0
    for R in range(H):
        for C in range(W):
            if 2 * covered[R, C] >= need:
                dx, dy = np.float64(windowed[0, R, C]), np.float64(windowed[1, R, C])     # local means less mid
                mx, my = dx + _MID, dy + _MID
                num = (2 * mx * my + SSIM_C1) * (2 * (windowed[4, R, C] - dx * dy) + SSIM_C2)
                den = ((mx * mx + my * my + SSIM_C1)
                       * (windowed[2, R, C] + windowed[3, R, C] - dx * dx - dy * dy + SSIM_C2))
                total += num / den
                count += 1
    return total, count


def _figures(source, r0, c0, rendered, mask, alpha, f):
    """(squared error over the masked pixels and channels, masked pixels, SSIM summed over the compared blocks,
    compared blocks): the pixel pass, the 11 x 11 window over the five planes (OpenCV's separable filter, its
    borders reflected), the SSIM map."""
    h, w = rendered.shape[:2]
    H, W = h // f, w // f
    planes = np.empty((5, max(H, 1), max(W, 1)), np.float32)
    covered = np.zeros((max(H, 1), max(W, 1)), np.int32)
    sse, n = _pixels(source, r0, c0, rendered, mask, alpha, f, planes, covered)
    if H == 0 or W == 0:
        return sse, n, 0.0, 0
    for k in range(5):
        planes[k] = cv2.sepFilter2D(planes[k], cv2.CV_32F, _GAUSS, _GAUSS, borderType=cv2.BORDER_REFLECT)
    total, count = _ssim_sum(planes, covered, f * f)
    return sse, n, total, count


_NO_MASK = np.zeros((1, 1), np.uint8)      # the mask argument when the rendering's alpha is the mask


def box_figures(source: np.ndarray, box: tuple[slice, slice], rendered: np.ndarray, mask: np.ndarray | None = None,
                scale: int = 1) -> tuple[int, int, float]:
    """(squared error summed over the masked pixels and the 3 channels, masked pixels, SSIM over the mask)
    of the box `box` = (rows, cols) of `source` (RGB uint8 (H, W, 3)) against `rendered` (uint8, the box's
    size, RGB or RGBA: the first 3 channels count) with `mask` (the box's size, nonzero = face; None: the
    alpha channel of an RGBA `rendered`, the renderer's read-back). SSIM at `scale` f
    (`common.quality.ssim`), at f = 1 where no f x f block is half covered; NaN when the mask is empty."""
    rows, cols = box
    if rendered.ndim != 3 or rendered.shape[2] < (3 if mask is not None else 4):
        raise ValueError(f"rendered must be (h, w, {'3 or 4' if mask is not None else 4}), got {rendered.shape}")
    h, w = rendered.shape[:2]
    if mask is not None and mask.shape != (h, w):
        raise ValueError(f"mask must be ({h}, {w}), got {mask.shape}")
    if (rows.stop - rows.start, cols.stop - cols.start) != (h, w) or source.ndim != 3 or source.shape[2] != 3:
        raise ValueError(f"box {box} of a {source.shape} source does not match the {h}x{w} rendering")
    if source.dtype != np.uint8 or rendered.dtype != np.uint8:
        raise ValueError(f"source and rendered must be uint8, got {source.dtype} and {rendered.dtype}")
    source = np.ascontiguousarray(source)
    rendered = np.ascontiguousarray(rendered)
    if mask is None:
        mask, alpha = _NO_MASK, True
    else:
        mask, alpha = np.ascontiguousarray(mask.view(np.uint8) if mask.dtype == np.bool_ else mask, np.uint8), False
    f = max(1, int(scale))
    sse, n, total, count = _figures(source, rows.start, cols.start, rendered, mask, alpha, f)
    if count == 0 and f > 1 and n > 0:       # a sliver of a face: no block of the scale is half covered
        _, _, total, count = _figures(source, rows.start, cols.start, rendered, mask, alpha, 1)
    return int(sse), int(n), (float(total) / count if count else float("nan"))


def prepare() -> None:
    """Compile the pass (or load it from the disk cache) before the first frame needs it: seconds on a
    fresh install, about 0.2 s from the cache. Every call has the same argument types (the mask or the alpha
    channel is chosen at run time), so this is the only compilation."""
    source = np.zeros((16, 16, 3), np.uint8)
    box_figures(source, (slice(0, 16), slice(0, 16)), source, np.ones((16, 16), bool), 2)
