"""Quality measures over the face mask: PSNR, SSIM and the residual energy of the analysis-synthesis
(paper Sec. VIII evaluation; the residual is r = j - x of Eq. 10 when applied to normalised images).

Images are RGB (H, W, 3) or grey (H, W) arrays of any real dtype on the 0..255 scale; `mask` (H, W) bool.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

PEAK = 255.0
SSIM_SIGMA = 1.5                 # Wang et al. 2004: 11 x 11 Gaussian window, sigma 1.5
SSIM_WINDOW = (11, 11)
SSIM_C1 = (0.01 * PEAK) ** 2
SSIM_C2 = (0.03 * PEAK) ** 2
LUMA = np.array([0.299, 0.587, 0.114])   # ITU-R BT.601 Y from RGB
SSIM_RADIUS = SSIM_WINDOW[0] // 2
SSIM_REFERENCE_SIZE = 256        # Wang et al.'s ssim.m: downsample until the smaller side is about 256 pixels


OUTLINE_SHIFT = 4                # fillConvexPoly's fractional bits: the outline to 1/16 pixel


def outline_mask(vertices, which, shape, origin=(0, 0)) -> np.ndarray:
    """The face region a viewer sees: the filled convex outline of the vertices `which` (indices) of the
    projected model `vertices` (113, 2 pixels, ARCHITECTURE.md's convention: pixel (c, r) covers [c, c+1) x
    [r, r+1)) - the mouth opening and the eyes included - as a bool mask of `shape` (rows, cols) whose (0, 0)
    is frame pixel `origin` (col, row). A pixel is in when its centre is inside the outline (OpenCV's rule).
    Empty when a vertex is not finite."""
    out = np.zeros(shape, np.uint8)
    v = np.asarray(vertices, np.float64)[np.asarray(which)]
    if not np.isfinite(v).all():
        return out.view(bool)
    pts = np.round((v - (origin[0] + 0.5, origin[1] + 0.5)) * (1 << OUTLINE_SHIFT)).astype(np.int32)
    cv2.fillConvexPoly(out, cv2.convexHull(pts), 1, lineType=cv2.LINE_8, shift=OUTLINE_SHIFT)
    return out.view(bool)


def _pair(a, b, mask, dtype=np.float64):
    a = np.asarray(a, dtype)
    b = np.asarray(b, dtype)
    if a.shape != b.shape:
        raise ValueError(f"images differ in shape: {a.shape} vs {b.shape}")
    if mask is None:
        mask = np.ones(a.shape[:2], bool)
    else:
        mask = np.asarray(mask, bool)
        if mask.shape != a.shape[:2]:
            raise ValueError(f"mask must be {a.shape[:2]}, got {mask.shape}")
    if not mask.any():
        raise ValueError("the mask selects no pixels")
    return a, b, mask


def residual_energy(a, b, mask=None) -> float:
    """Mean squared error over the masked pixels and all their channels (the MSE behind `psnr`)."""
    if (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype == np.uint8
            and a.shape == b.shape and a.ndim in (2, 3) and (a.ndim == 2 or a.shape[2] <= 4)):
        # uint8 images: OpenCV sums the integer squares (~10x faster); the sum is an integer, so rounding
        # OpenCV's last-bit error away gives the float path's value exactly
        m = np.ones(a.shape[:2], np.uint8) if mask is None else np.asarray(mask, bool)
        if m.shape != a.shape[:2]:
            raise ValueError(f"mask must be {a.shape[:2]}, got {m.shape}")
        n = int(np.count_nonzero(m))
        if n == 0:
            raise ValueError("the mask selects no pixels")
        channels = 1 if a.ndim == 2 else a.shape[2]
        sq = cv2.norm(np.ascontiguousarray(a), np.ascontiguousarray(b), cv2.NORM_L2SQR,
                      np.ascontiguousarray(m, np.uint8))
        return float(round(sq)) / (n * channels)
    a, b, mask = _pair(a, b, mask)
    d = (a - b)[mask]
    return float(np.mean(d * d))


AROUND_FACE_FRACTION = 0.125    # the band around the face (frame_regions): this fraction of the face's width


def frame_regions(a, b, face: np.ndarray, width: int | None = None) -> np.ndarray:
    """Where a whole frame's error is (issue 16): the squared error of `b` against `a` (RGB, summed over the
    channels) and the pixel count of three regions, (3, 2) float64 rows face / around / rest: the face mask
    `face` (bool, the filled outline); a band `width` pixels wide around it (None: AROUND_FACE_FRACTION of the
    face's width, at least 1) - hair, ears, neck and the background at the head's edge, where the scene's warp
    misses as the head moves; the rest of the frame (the body, the room). No face: everything is the rest."""
    err = np.square(np.asarray(a, np.float64) - np.asarray(b, np.float64))
    err = err.sum(axis=2) if err.ndim == 3 else err
    face = np.asarray(face, bool)
    cols = np.flatnonzero(face.any(axis=0))
    if not len(cols):
        around = face
    else:
        r = max(1, int(round(AROUND_FACE_FRACTION * (cols[-1] - cols[0] + 1)))) if width is None else int(width)
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        around = cv2.dilate(face.view(np.uint8), kernel).view(bool) & ~face
    rest = ~(face | around)
    return np.array([[err[m].sum(), m.sum()] for m in (face, around, rest)], np.float64)


def psnr(a, b, mask=None) -> float:
    """Peak signal-to-noise ratio in dB over the masked pixels, all channels, peak 255; inf when equal."""
    return psnr_from_mse(residual_energy(a, b, mask))


def psnr_from_mse(mse: float) -> float:
    """PSNR in dB (peak 255) of a mean squared error; inf for 0."""
    return math.inf if mse == 0.0 else 10.0 * math.log10(PEAK * PEAK / mse)


def _luma(x: np.ndarray) -> np.ndarray:
    if x.ndim == 3 and x.shape[2] == 3:
        if x.dtype == np.float32:
            return cv2.cvtColor(x, cv2.COLOR_RGB2GRAY)      # the same BT.601 weights, in one pass
        return x @ LUMA.astype(x.dtype)
    return x[:, :, 0] if x.ndim == 3 else x


def ssim_map(a, b, dtype=np.float64) -> np.ndarray:
    """The SSIM index at every pixel of the luma (BT.601 Y of RGB, or the grey image itself): Gaussian
    window sigma 1.5 (11 x 11), C1 = (0.01 * 255)^2, C2 = (0.03 * 255)^2, population (co)variances,
    reflected borders. `dtype` float32 computes it about 2.5x faster (values within ~1e-5)."""
    x = np.ascontiguousarray(_luma(np.asarray(a, dtype)), dtype)
    y = np.ascontiguousarray(_luma(np.asarray(b, dtype)), dtype)
    blur = lambda z: cv2.GaussianBlur(z, SSIM_WINDOW, SSIM_SIGMA, borderType=cv2.BORDER_REFLECT)
    mx, my = blur(x), blur(y)
    # ((2 mx my + C1)(2 sxy + C2)) / ((mx^2 + my^2 + C1)(sxx + syy + C2)), built in place (few temporaries)
    mxy = mx * my
    m2 = mx * mx
    m2 += my * my                                   # mx^2 + my^2
    var = blur(x * x)
    var += blur(y * y)
    var -= m2
    var += SSIM_C2                                  # sxx + syy + C2
    cov = blur(x * y)
    cov -= mxy
    cov *= 2
    cov += SSIM_C2                                  # 2 sxy + C2
    mxy *= 2
    mxy += SSIM_C1
    mxy *= cov                                      # numerator
    m2 += SSIM_C1
    m2 *= var                                       # denominator
    mxy /= m2
    return mxy


def ssim_scale(width: int, height: int) -> int:
    """The automatic downsampling factor of Wang et al.'s reference SSIM code (ssim.m, the authors'
    recommended use): f = max(1, round(min(H, W) / 256)), the frame then being compared at 1/f of its size
    (f x f block means), as it is seen from a typical viewing distance. 512 x 512 -> 2, 360 x 288 -> 1."""
    return max(1, math.floor(min(int(width), int(height)) / SSIM_REFERENCE_SIZE + 0.5))


def _shrink(x: np.ndarray, f: int) -> np.ndarray:
    """f x f block means (ssim.m's box filter and subsampling), the rows and columns past the last whole
    block dropped; grey (H, W) float in, (H // f, W // f) out."""
    h, w = x.shape[0] // f, x.shape[1] // f
    if h < 1 or w < 1:
        raise ValueError(f"a {x.shape[1]}x{x.shape[0]} image has no whole {f}x{f} block")
    return cv2.resize(x[:h * f, :w * f], (w, h), interpolation=cv2.INTER_AREA)


def ssim(a, b, mask=None, dtype=np.float64, scale: int = 1) -> float:
    """Structural similarity (Wang et al. 2004) on the luma, averaged over the masked pixels; 1.0 when
    equal. Windows centred on the mask's edge pixels also see the pixels just outside it. `dtype`: the
    arithmetic (float64 by default; float32 for speed, see `ssim_map`). `scale` f > 1: compared at 1/f
    size (f x f block means of the luma from the top-left corner; `ssim_scale` gives the reference
    code's f for a frame), over the blocks at least half covered by the mask."""
    a, b, mask = _pair(a, b, mask, dtype)
    f = int(scale)
    if f > 1:
        a, b = (_shrink(np.ascontiguousarray(_luma(x), dtype), f) for x in (a, b))
        mask = _shrink(mask.astype(dtype), f) >= 0.5
        if not mask.any():
            raise ValueError(f"the mask covers no {f}x{f} block by half")
    return float(cv2.mean(ssim_map(a, b, dtype), mask.view(np.uint8))[0])     # accumulated in float64
