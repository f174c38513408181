"""The parameters the decoder is sent, aligned to the texture it draws with: a Gauss-Newton refinement of the
tracker's p' (Eq. 6) that minimises the analysis-by-synthesis residual itself (Sec. II.A), at a finer scale than
the tracker's search can see.

The tracker of Sec. IV-VII finds p' on the paper's 40 x 42 normalised image with a fixed update matrix (Eq. 10-12)
and step halving; its answer is right to a fraction of a texture pixel there, i.e. up to a pixel or so of the
frame. The decoder, though, draws the one-time texture at full resolution, and on a textured face a fraction of a
pixel of misregistration costs dBs: drawn bare (no scene, no quantiser) at the truth, the embedded default's face
shows 32.7 dB; at the tracker's answers (0.16 px mean vertex error), 28.7.

So after the search the parameters are refined by direct image alignment against what the decoder draws (forwards
additive Lucas-Kanade in texture space): with g(p) = j(i, p) the frame's luma normalised at p (Eq. 7) at a finer
texture size, and T the decoder's texture's luma at the same points, minimise over p (and a luma gain and offset,
so a change of light does not move the geometry)

    sum_i w_i (g_i(p) - a T_i - b)^2 + lambda s^2 sum_k ((p_k - p0_k) / sigma_k)^2,

where p0 is the tracker's answer, sigma_k how far it may be trusted, s the residual's robust scale and w_i Huber
weights (the mouth opening and the eyeballs, whose look the texture does not know, are left out). The Jacobian is
the chain rule through the piecewise-affine warp: the frame's gradient at each sample times the barycentric blend
of the vertices' derivatives d v / d p (forward differences of the projection, Eq. 3, once per frame).

Measured through the encoder (the quantiser and its noise gate after it): the embedded default (truth start, no
scene) 28.23 -> 28.82 dB over the face, mean vertex error 0.179 -> 0.107 px, coded 1036 -> 983 bit/s; franck.mp4
(yardstick, 720 frames) 27.56 -> 27.84 dB, SSIM 0.832 -> 0.841, coded 648 -> 702 bit/s. About 0.6 ms a frame.
On the default, what is left is the quantiser's: the truth itself, sent, shows 30.1 dB there.
"""
from __future__ import annotations

import cv2
import numpy as np
from numba import njit

from common.projection import FaceShape
from common.texture_space import CURRENT_CONVENTION
from common.warp import normaliser

ALIGN_SIZE = 40                  # texture pixels on a side the alignment samples (48, 64, 96: no better)
ITERATIONS = 2                   # Gauss-Newton steps (a third: +0.3 dB on the embedded default, none on franck)
HUBER = 1.345                    # Huber's constant, in robust standard deviations of the residual
PRIOR_WEIGHT = 1.0               # lambda: how strongly the tracker's answer is kept, in residual variances
PRIOR_SD_POSE = (0.01, 0.01, 0.01, 0.01, 0.005, 0.005)   # rx, ry, rz (rad), scale, tx, ty (model units)
PRIOR_SD_AU = 0.03               # each action unit
MAX_MOVE_PX = 3.0                # a refinement moving a vertex further than this is not believed (the tracker's stays)
MARGIN_PX = 2                    # frame pixels the face must keep from the border (the gradients read 1 beyond)
DIFFERENCE = 1e-3                # the forward differences' step in each parameter


class TextureAlignment:
    """Refines a frame's parameters against `texture` (RGB uint8, the decoder's copy, in the texture space of
    `convention`) for the person `shape` in frames of `frame_size` (W, H)."""

    def __init__(self, shape: FaceShape, frame_size, texture: np.ndarray, size: int | None = None,
                 convention=CURRENT_CONVENTION):
        size = ALIGN_SIZE if size is None else int(size)
        self.shape = shape
        self.width, self.height = int(frame_size[0]), int(frame_size[1])
        self.warp = warp = normaliser((size, size), colour=False, convention=convention)
        keep = np.flatnonzero(warp.triangle < warp.space.n_front)   # the skin: not the mouth's or eyes' interior
        self._keep = keep
        self._corners = np.ascontiguousarray(warp.triangles[warp.triangle[keep]], np.int64)   # (n, 3)
        self._bary = np.ascontiguousarray(warp.barycentric[keep], np.float64)
        k = shape.n_params
        self._steps = np.vstack([np.zeros(k), np.eye(k) * DIFFERENCE])          # forward differences
        self._prior = PRIOR_WEIGHT / np.concatenate([PRIOR_SD_POSE, np.full(k - 6, PRIOR_SD_AU)]) ** 2
        self._samples = np.empty((len(keep), 3))
        self._jacobian = np.empty((len(keep), k + 2))
        self._diagonal = np.arange(k)
        self.set_texture(texture)

    def set_texture(self, texture: np.ndarray) -> None:
        """A new texture to align to (a refresh); its luma at the alignment's texture points."""
        texture = np.asarray(texture)
        grey = cv2.cvtColor(np.ascontiguousarray(texture[:, :, :3]), cv2.COLOR_RGB2GRAY).astype(np.float32)
        small = cv2.resize(grey, self.warp.size, interpolation=cv2.INTER_LINEAR)   # point samples at texel centres
        self._reference = np.ascontiguousarray(small[self.warp.rows, self.warp.cols][self._keep], np.float64)

    def refine(self, frame: np.ndarray, p0) -> np.ndarray:
        """p' aligned to the texture in `frame` (RGB uint8 (H, W, 3)), from the tracker's `p0`; `p0` itself when
        the face is not wholly inside the frame, the normal equations are degenerate or the answer moves a
        vertex more than MAX_MOVE_PX (an occlusion, a face the texture is not of)."""
        p0 = np.asarray(p0, np.float64)
        frame = np.asarray(frame)
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] < 3:
            return p0
        v, _ = self.shape.project_batch(p0 + self._steps, self.width, self.height)
        if not np.isfinite(v).all():
            return p0
        lo, hi = v[0].min(0) - MARGIN_PX, v[0].max(0) + MARGIN_PX
        if lo[0] < 0 or lo[1] < 0 or hi[0] > self.width or hi[1] > self.height:
            return p0
        k = len(p0)
        # d vertices / d p at p0, (113, 2, k): the steps are small, so it serves every iteration
        dv = np.ascontiguousarray(((v[1:] - v[0]) * (1.0 / DIFFERENCE)).transpose(1, 2, 0))
        c0, r0 = int(lo[0]), int(lo[1])                               # the face's box, its luma
        crop = np.ascontiguousarray(frame[r0:int(np.ceil(hi[1])), c0:int(np.ceil(hi[0])), :3])
        grey = cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY)
        T, samples, jacobian = self._reference, self._samples, self._jacobian
        p, vertices = p0.copy(), np.ascontiguousarray(v[0] - (c0, r0))
        a = b = None
        for _ in range(ITERATIONS):
            _luma_and_gradient(grey, self._corners, self._bary, vertices, samples)
            g = samples[:, 0]
            if a is None:                                             # the light: least squares at first,
                a, b = _gain_offset(T, g)                             # then Gauss-Newton's with the geometry
            r = g - (a * T + b)
            magnitude = np.abs(r)
            scale = 1.4826 * float(np.partition(magnitude, len(T) // 2)[len(T) // 2]) + 1e-6
            w = np.minimum(1.0, (HUBER * scale) / np.maximum(magnitude, 1e-9))   # Huber's weights
            _jacobian(samples, T, self._corners, self._bary, dv, jacobian)
            weighted = jacobian * w[:, None]
            hessian = weighted.T @ jacobian
            gradient = weighted.T @ r
            prior = self._prior * scale ** 2
            hessian[self._diagonal, self._diagonal] += prior
            gradient[:k] += prior * (p - p0)
            try:
                step = np.linalg.solve(hessian, -gradient)
            except np.linalg.LinAlgError:
                return p0
            if not np.isfinite(step).all():
                return p0
            p = p + step[:k]
            a, b = a + step[k], b + step[k + 1]
            vertices = np.ascontiguousarray(self.shape.project(p, self.width, self.height) - (c0, r0))
        moved = vertices + (c0, r0) - v[0]
        return p if float(np.abs(moved).max()) <= MAX_MOVE_PX else p0


def _gain_offset(t: np.ndarray, g: np.ndarray) -> tuple[float, float]:
    """Least-squares a, b of g ~ a t + b."""
    tm, gm = float(t.mean()), float(g.mean())
    dt = t - tm
    var = float(dt @ dt)
    a = float(dt @ (g - gm)) / var if var > 0 else 1.0
    return a, gm - a * tm


# Compiled when this module is imported (explicit signatures; numba caches them beside it), not at the session's
# first frame: a fresh checkout's first call would otherwise hold that frame up by a second or two.
@njit("float64(uint8[:, ::1], float64, float64)", cache=True, nogil=True)
def _bilinear(image, x, y) -> float:
    """`image` (h, w) bilinearly at continuous (x, y) (pixel centres at integers + 0.5), clamped into it."""
    h, w = image.shape
    x = min(max(x - 0.5, 0.0), w - 1.000001)
    y = min(max(y - 0.5, 0.0), h - 1.000001)
    c0, r0 = int(x), int(y)
    ax, ay = x - c0, y - r0
    c1, r1 = min(c0 + 1, w - 1), min(r0 + 1, h - 1)
    top = (1.0 - ax) * image[r0, c0] + ax * image[r0, c1]
    bottom = (1.0 - ax) * image[r1, c0] + ax * image[r1, c1]
    return (1.0 - ay) * top + ay * bottom


@njit("void(uint8[:, ::1], int64[:, ::1], float64[:, ::1], float64[:, ::1], float64[:, ::1])", cache=True, nogil=True)
def _luma_and_gradient(grey, corners, bary, v, out) -> None:
    """Eq. (7) at each alignment point i: its source position sum_k bary[i, k] v[corners[i, k]], and there the
    luma `grey` and its x and y derivatives (central differences one pixel apart) into out[i]."""
    for i in range(corners.shape[0]):
        x = y = 0.0
        for c in range(3):
            x += bary[i, c] * v[corners[i, c], 0]
            y += bary[i, c] * v[corners[i, c], 1]
        out[i, 0] = _bilinear(grey, x, y)
        out[i, 1] = 0.5 * (_bilinear(grey, x + 1.0, y) - _bilinear(grey, x - 1.0, y))
        out[i, 2] = 0.5 * (_bilinear(grey, x, y + 1.0) - _bilinear(grey, x, y - 1.0))


@njit("void(float64[:, ::1], float64[::1], int64[:, ::1], float64[:, ::1], float64[:, :, ::1], float64[:, ::1])",
      cache=True, nogil=True)
def _jacobian(samples, reference, corners, bary, dv, out) -> None:
    """Each point's row of the residual's Jacobian in (dp, da, db): the luma gradient times sum_c bary_ic
    dv[corner_ic] (the chain rule through the piecewise-affine warp; `dv` (113, 2, k) d vertices / d p),
    then -T_i and -1 (the residual is g_i - (a T_i + b))."""
    k = dv.shape[2]
    for i in range(samples.shape[0]):
        gx, gy = samples[i, 1], samples[i, 2]
        for j in range(k):
            out[i, j] = 0.0
        for c in range(3):
            q = corners[i, c]
            wx, wy = bary[i, c] * gx, bary[i, c] * gy
            for j in range(k):
                out[i, j] += wx * dv[q, 0, j] + wy * dv[q, 1, j]
        out[i, k] = -reference[i]
        out[i, k + 1] = -1.0
