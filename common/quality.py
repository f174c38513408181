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


def _pair(a, b, mask):
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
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
    a, b, mask = _pair(a, b, mask)
    d = (a - b)[mask]
    return float(np.mean(d * d))


def psnr(a, b, mask=None) -> float:
    """Peak signal-to-noise ratio in dB over the masked pixels, all channels, peak 255; inf when equal."""
    mse = residual_energy(a, b, mask)
    return math.inf if mse == 0.0 else 10.0 * math.log10(PEAK * PEAK / mse)


def _luma(x: np.ndarray) -> np.ndarray:
    return x @ LUMA if x.ndim == 3 and x.shape[2] == 3 else (x[:, :, 0] if x.ndim == 3 else x)


def ssim_map(a, b) -> np.ndarray:
    """The SSIM index at every pixel of the luma (BT.601 Y of RGB, or the grey image itself): Gaussian
    window sigma 1.5 (11 x 11), C1 = (0.01 * 255)^2, C2 = (0.03 * 255)^2, population (co)variances,
    reflected borders."""
    x = np.ascontiguousarray(_luma(np.asarray(a, np.float64)))
    y = np.ascontiguousarray(_luma(np.asarray(b, np.float64)))
    blur = lambda z: cv2.GaussianBlur(z, SSIM_WINDOW, SSIM_SIGMA, borderType=cv2.BORDER_REFLECT)
    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    return ((2 * mx * my + SSIM_C1) * (2 * sxy + SSIM_C2)) / ((mx * mx + my * my + SSIM_C1) * (sxx + syy + SSIM_C2))


def ssim(a, b, mask=None) -> float:
    """Structural similarity (Wang et al. 2004) on the luma, averaged over the masked pixels; 1.0 when
    equal. Windows centred on the mask's edge pixels also see the pixels just outside it."""
    a, b, mask = _pair(a, b, mask)
    return float(ssim_map(a, b)[mask].mean())
