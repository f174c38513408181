"""The analysis-by-synthesis residual in one compiled pass (paper Sec. II.A, Fig. 1; the measures of Sec. VIII).

`box_figures` gives, for a face box, what `common.quality` gives in about forty numpy/OpenCV calls: the squared
error and pixel count over the face mask (`residual_energy`, hence PSNR) and the mask-averaged SSIM at a scale
(`ssim(..., scale=f)`: BT.601 luma, f x f block means, the 11 x 11 Gaussian window of sigma 1.5 with reflected
borders, population statistics, the blocks at least half covered by the mask). The encoder measures every
frame with it, after the frame is published; a frame is 40 ms apart from the last, and at that spacing the
cost of a computation grows with the number of separate library calls it makes far more than with its
arithmetic, so one loop over the pixels beats the vectorised calls. `common.quality` stays the reference
definition: tests/common/test_fused_quality.py checks that the two agree.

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
def _reflect(p: int, n: int) -> int:
    """OpenCV's BORDER_REFLECT index (fedcba|abcdefgh|hgfedcb), reflected as often as it takes."""
    if n == 1:
        return 0
    while p < 0 or p >= n:
        p = -p - 1 if p < 0 else 2 * n - p - 1
    return p


@njit(cache=True, nogil=True)
def _figures(source, r0, c0, rendered, mask, alpha, f, g):
    """(squared error summed over the masked pixels and channels, masked pixels, SSIM summed over the
    compared blocks, compared blocks) of source[r0:r0+h, c0:c0+w] against rendered (h, w, >=3); the face
    mask is `mask` (h, w), or with `alpha` rendered's fourth channel (`mask` is then not read)."""
    h, w = rendered.shape[0], rendered.shape[1]
    rad = len(g) // 2
    H, W = h // f, w // f
    Hp, Wp = H + 2 * rad, W + 2 * rad
    q = np.zeros((2, Hp, Wp), np.float32)     # x, y: the two lumas at 1/f, their borders reflected
    covered = np.zeros((H, W), np.int32)      # mask pixels per f x f block
    sums = np.zeros((7, W), np.int32)          # per block of the current block row: R, G, B of each image, mask
    sse = 0
    n = 0
    for i in range(h):
        srow = source[r0 + i, c0:c0 + w]
        rrow = rendered[i]
        for j in range(w):
            m = np.int32((rrow[j, 3] if alpha else mask[i, j]) != 0)
            d0 = np.int32(srow[j, 0]) - np.int32(rrow[j, 0])
            d1 = np.int32(srow[j, 1]) - np.int32(rrow[j, 1])
            d2 = np.int32(srow[j, 2]) - np.int32(rrow[j, 2])
            sse += (d0 * d0 + d1 * d1 + d2 * d2) * m
            n += m
        R = i // f
        if R >= H:
            continue
        for C in range(W):                        # the block sums (integers, exact)
            for j in range(C * f, C * f + f):
                sums[0, C] += srow[j, 0]
                sums[1, C] += srow[j, 1]
                sums[2, C] += srow[j, 2]
                sums[3, C] += rrow[j, 0]
                sums[4, C] += rrow[j, 1]
                sums[5, C] += rrow[j, 2]
                sums[6, C] += (rrow[j, 3] if alpha else mask[i, j]) != 0
        if i % f == f - 1:                        # the block row is complete: luma of the block means
            for C in range(W):
                q[0, R + rad, C + rad] = (np.float32(0.299) * sums[0, C] + np.float32(0.587) * sums[1, C]
                                          + np.float32(0.114) * sums[2, C])
                q[1, R + rad, C + rad] = (np.float32(0.299) * sums[3, C] + np.float32(0.587) * sums[4, C]
                                          + np.float32(0.114) * sums[5, C])
                covered[R, C] = sums[6, C]
            sums[:] = 0
    if H == 0 or W == 0:
        return sse, n, 0.0, 0
    inv = np.float32(1.0 / (f * f))
    mid = np.float32(_MID)
    for R in range(rad, rad + H):                 # block means, then the reflected columns
        for C in range(rad, rad + W):
            q[0, R, C] = q[0, R, C] * inv - mid
            q[1, R, C] = q[1, R, C] * inv - mid
        for t in range(rad):
            q[0, R, t] = q[0, R, rad + _reflect(t - rad, W)]
            q[1, R, t] = q[1, R, rad + _reflect(t - rad, W)]
            q[0, R, rad + W + t] = q[0, R, rad + _reflect(W + t, W)]
            q[1, R, rad + W + t] = q[1, R, rad + _reflect(W + t, W)]
    for t in range(rad):                          # the reflected rows
        q[0, t] = q[0, rad + _reflect(t - rad, H)]
        q[1, t] = q[1, rad + _reflect(t - rad, H)]
        q[0, rad + H + t] = q[0, rad + _reflect(H + t, H)]
        q[1, rad + H + t] = q[1, rad + _reflect(H + t, H)]
    # The separable window: along each padded row into a ring of the last K rows, then, once K rows are
    # in, down the columns for the output row they centre on (a small working set: the two luma planes
    # and K rows, instead of five full planes twice over).
    K = 2 * rad + 1
    prod = np.empty((3, Wp), np.float32)          # x^2, y^2, xy of the current padded row
    ring = np.empty((5, K, W), np.float32)        # the row-filtered x, y, x^2, y^2, xy of the last K rows
    win = np.empty((5, W), np.float32)
    total = 0.0
    count = 0
    need = f * f
    for R in range(Hp):
        xs, ys = q[0, R], q[1, R]
        for C in range(Wp):
            prod[0, C] = xs[C] * xs[C]
            prod[1, C] = ys[C] * ys[C]
            prod[2, C] = xs[C] * ys[C]
        slot = R % K
        for k in range(5):
            src = xs if k == 0 else (ys if k == 1 else prod[k - 2])
            out = ring[k, slot]
            out[:] = 0.0
            for t in range(K):
                gt = g[t]
                for C in range(W):
                    out[C] += gt * src[C + t]
        Ro = R - 2 * rad                          # the output row whose window has just been completed
        if Ro < 0:
            continue
        win[:] = 0.0
        for k in range(5):
            out = win[k]
            for t in range(K):
                gt = g[t]
                src = ring[k, (Ro + t) % K]
                for C in range(W):
                    out[C] += gt * src[C]
        for C in range(W):
            if 2 * covered[Ro, C] >= need:
                dx, dy = np.float64(win[0, C]), np.float64(win[1, C])     # local means less mid
                mx, my = dx + _MID, dy + _MID
                mxy = mx * my
                m2 = mx * mx + my * my
                num = (2 * mxy + SSIM_C1) * (2 * (win[4, C] - dx * dy) + SSIM_C2)
                den = (m2 + SSIM_C1) * (win[2, C] + win[3, C] - dx * dx - dy * dy + SSIM_C2)
                total += num / den
                count += 1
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
    sse, n, total, count = _figures(source, rows.start, cols.start, rendered, mask, alpha, f, _GAUSS)
    if count == 0 and f > 1 and n > 0:       # a sliver of a face: no block of the scale is half covered
        _, _, total, count = _figures(source, rows.start, cols.start, rendered, mask, alpha, 1, _GAUSS)
    return int(sse), int(n), (float(total) / count if count else float("nan"))


def prepare() -> None:
    """Compile the pass (or load it from the disk cache) before the first frame needs it: seconds on a
    fresh install, about 0.2 s from the cache. Every call has the same argument types (the mask or the alpha
    channel is chosen at run time), so this is the only compilation."""
    source = np.zeros((16, 16, 3), np.uint8)
    box_figures(source, (slice(0, 16), slice(0, 16)), source, np.ones((16, 16), bool), 2)
