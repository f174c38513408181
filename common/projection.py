"""Weak-perspective projection of the Candide model, Eq. (3), with the pixel conventions of ARCHITECTURE.md.

s = (1 + scale) R (s-bar + S sigma + A alpha) + t  (Eq. 3; Eq. 5 folds S sigma into a person's standard
shape), then u = W/2 + f X, v = H/2 - f Y with f = H/4; R = Rz(rz) Ry(ry) Rx(rx).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from common.candide import Candide, default_model
from common.params import PAPER_AUS, FaceParams


@njit(cache=True, nogil=True)
def _linear_part(rx, ry, rz, k, out) -> None:
    """Eq. (3)'s linear part, the one place R is written: out[0] = k R with R = Rz(rz) Ry(ry) Rx(rx)
    (ARCHITECTURE.md) and k = 1 + scale; when `out` has 4 planes, out[1:4] = k dR/drx, k dR/dry, k dR/drz."""
    cx, sx = math.cos(rx), math.sin(rx)
    cy, sy = math.cos(ry), math.sin(ry)
    cz, sz = math.cos(rz), math.sin(rz)
    out[0, 0, 0], out[0, 0, 1], out[0, 0, 2] = k * cy * cz, k * (sx * sy * cz - cx * sz), k * (cx * sy * cz + sx * sz)
    out[0, 1, 0], out[0, 1, 1], out[0, 1, 2] = k * cy * sz, k * (sx * sy * sz + cx * cz), k * (cx * sy * sz - sx * cz)
    out[0, 2, 0], out[0, 2, 1], out[0, 2, 2] = -k * sy, k * sx * cy, k * cx * cy
    if out.shape[0] < 4:
        return
    out[1, 0, 0], out[1, 0, 1], out[1, 0, 2] = 0.0, k * (cx * sy * cz + sx * sz), k * (cx * sz - sx * sy * cz)
    out[1, 1, 0], out[1, 1, 1], out[1, 1, 2] = 0.0, k * (cx * sy * sz - sx * cz), -k * (sx * sy * sz + cx * cz)
    out[1, 2, 0], out[1, 2, 1], out[1, 2, 2] = 0.0, k * cx * cy, -k * sx * cy
    out[2, 0, 0], out[2, 0, 1], out[2, 0, 2] = -k * sy * cz, k * sx * cy * cz, k * cx * cy * cz
    out[2, 1, 0], out[2, 1, 1], out[2, 1, 2] = -k * sy * sz, k * sx * cy * sz, k * cx * cy * sz
    out[2, 2, 0], out[2, 2, 1], out[2, 2, 2] = -k * cy, -k * sx * sy, -k * cx * sy
    out[3, 0, 0], out[3, 0, 1], out[3, 0, 2] = -k * cy * sz, -k * (sx * sy * sz + cx * cz), k * (sx * cz - cx * sy * sz)
    out[3, 1, 0], out[3, 1, 1], out[3, 1, 2] = k * cy * cz, k * (sx * sy * cz - cx * sz), k * (cx * sy * cz + sx * sz)
    out[3, 2, 0], out[3, 2, 1], out[3, 2, 2] = 0.0, 0.0, 0.0


def rotation_matrix(rx: float, ry: float, rz: float) -> np.ndarray:
    """R = Rz(rz) . Ry(ry) . Rx(rx) (ARCHITECTURE.md), (3, 3)."""
    out = np.empty((1, 3, 3))
    _linear_part(float(rx), float(ry), float(rz), 1.0, out)
    return out[0]


def rotation_derivatives(rx: float, ry: float, rz: float) -> tuple[np.ndarray, np.ndarray]:
    """R (3, 3) and its partial derivatives (3, 3, 3): dR/drx, dR/dry, dR/drz (the Jacobian of Eq. 3)."""
    out = np.empty((4, 3, 3))
    _linear_part(float(rx), float(ry), float(rz), 1.0, out)
    return out[0], out[1:]


def focal_length(height: int) -> float:
    """Pixels per model unit at scale 0: f = H/4, so the ~1.9-unit face spans about half the height."""
    return height / 4.0


def to_pixels(xy: np.ndarray, width: int, height: int) -> np.ndarray:
    """Model-plane (X, Y) after Eq. (3) to pixels: u = W/2 + f X, v = H/2 - f Y."""
    f = focal_length(height)
    out = np.empty_like(xy[..., :2])
    out[..., 0] = width / 2 + f * xy[..., 0]
    out[..., 1] = height / 2 - f * xy[..., 1]
    return out


def to_model_plane(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """Inverse of `to_pixels`."""
    f = focal_length(height)
    out = np.empty_like(uv, dtype=float)
    out[..., 0] = (uv[..., 0] - width / 2) / f
    out[..., 1] = (height / 2 - uv[..., 1]) / f
    return out


@njit(cache=True, nogil=True)
def _project(points, modes, p, f, cu, cv, factor, uv, depth) -> None:
    """Eq. (3) and the pixel mapping in one compiled pass, for one p' (6 + n AUs) and N points (N, 3) with
    n animation modes (n, 3N): uv[i] = ((cu + f X_i) / factor, (cv - f Y_i) / factor), depth[i] = Z_i
    (model units), where (X, Y, Z) = (1 + scale) R (points + A alpha) + (tx, ty, 0). (cu, cv) is the
    image centre less the origin of the pixel grid, so the same pass serves the frame (origin 0, factor
    1), the tracker's working image and, with f = 1 and cu = cv = 0, model units (u = X, v = -Y)."""
    m = np.empty((1, 3, 3))
    _linear_part(p[0], p[1], p[2], 1.0 + p[3], m)
    r00, r01, r02 = m[0, 0, 0], m[0, 0, 1], m[0, 0, 2]
    r10, r11, r12 = m[0, 1, 0], m[0, 1, 1], m[0, 1, 2]
    r20, r21, r22 = m[0, 2, 0], m[0, 2, 1], m[0, 2, 2]
    n_au = p.size - 6
    su, sv = f / factor, -f / factor
    ou, ov = (cu + f * p[4]) / factor, (cv - f * p[5]) / factor
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        for a in range(n_au):
            x += p[6 + a] * modes[a, 3 * i]
            y += p[6 + a] * modes[a, 3 * i + 1]
            z += p[6 + a] * modes[a, 3 * i + 2]
        uv[i, 0] = ou + su * (r00 * x + r01 * y + r02 * z)
        uv[i, 1] = ov + sv * (r10 * x + r11 * y + r12 * z)
        depth[i] = r20 * x + r21 * y + r22 * z


@njit(cache=True, nogil=True)
def _project_batch(points, modes, P, f, cu, cv, factor, uv, depth) -> None:
    """`_project` for each row of P (B, 6 + n) into uv (B, N, 2) and depth (B, N)."""
    for b in range(P.shape[0]):
        _project(points, modes, P[b], f, cu, cv, factor, uv[b], depth[b])


def weak_perspective(points, p, modes=None) -> np.ndarray:
    """Eq. (3) in model units for any points (N, 3): (1 + scale) R (points + A alpha) + (tx, ty, 0), where
    p = (rx, ry, rz, scale, tx, ty, alpha...) and `modes` A (n, 3N) belongs to the n alphas; (N, 3)."""
    points = np.ascontiguousarray(points, np.float64)
    p = np.ascontiguousarray(p, np.float64)
    modes = np.zeros((0, points.size)) if modes is None else np.ascontiguousarray(modes, np.float64)
    if len(p) != 6 + len(modes):
        raise ValueError(f"p has {len(p)} values for 6 + {len(modes)} modes")
    uv, z = np.empty((len(points), 2)), np.empty(len(points))
    _project(points, modes, p, 1.0, 0.0, 0.0, 1.0, uv, z)
    return np.column_stack([uv[:, 0], -uv[:, 1], z])


def weak_perspective_jacobian(points, pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. (3)'s model-plane (X, Y) of `points` (N, 3) at pose (rx, ry, rz, scale, tx, ty) with its
    Jacobian: (xy (N, 2), d xy / d pose (N, 2, 6), M (2, 3)), where M = (1 + scale) [R]_xy maps a
    displacement of the points (an animation or shape mode) to its displacement in the model plane."""
    points = np.asarray(points, np.float64)
    xy = weak_perspective(points, pose[:6])[:, :2]
    r, dr = rotation_derivatives(*pose[:3])
    g = 1.0 + float(pose[3])
    jac = np.empty((len(points), 2, 6))
    for a in range(3):
        jac[:, :, a] = g * (points @ dr[a][:2].T)
    jac[:, :, 3] = points @ r[:2].T
    jac[:, 0, 4], jac[:, 1, 4] = 1.0, 0.0
    jac[:, 0, 5], jac[:, 1, 5] = 0.0, 1.0
    return xy, jac, g * r[:2]


@njit(cache=True, nogil=True)
def _bounds(v, which, width, height):
    u0 = v0 = math.inf
    u1 = v1 = -math.inf
    inside = 0
    for k in which:
        x, y = v[k, 0], v[k, 1]
        if not (math.isfinite(x) and math.isfinite(y)):
            return math.nan, math.nan, math.nan, math.nan, 0
        u0, u1, v0, v1 = min(u0, x), max(u1, x), min(v0, y), max(v1, y)
        inside += 0.0 <= x < width and 0.0 <= y < height
    return u0, v0, u1, v1, inside


def vertex_bounds(vertices: np.ndarray, which: np.ndarray, size=(0, 0)) -> tuple[float, float, float, float, int]:
    """(u0, v0, u1, v1, inside): the bounding box of the vertices `which` (indices) of (N, 2) pixel
    `vertices`, and how many of them lie in a frame of `size` (W, H); NaN bounds when one is not finite."""
    u0, v0, u1, v1, inside = _bounds(np.ascontiguousarray(vertices, np.float64), which, float(size[0]),
                                     float(size[1]))
    return u0, v0, u1, v1, int(inside)


class FaceShape:
    """A person's model: s-bar' = s-bar + S sigma (Eq. 5) and the animation modes A of the tracked AUs.

    `project(p, W, H)` gives the 113 vertices in pixels for a parameter vector p' (Eq. 6); it is the one
    projection used by the warp, the renderer, the landmark fit and the tracker.
    """

    def __init__(self, model: Candide | None = None, au_names=PAPER_AUS, su_names=(), sigma=()):
        self.model = model or default_model()
        self.au_names = tuple(au_names)
        self.su_names = tuple(su_names)
        self.sigma = np.asarray(sigma, float).reshape(len(self.su_names))
        self.standard = self.model.shape(su_names=self.su_names, sigma=self.sigma)   # Eq. (5)
        self.modes = self.model.au_modes(self.au_names).reshape(len(self.au_names), -1)  # A, (n, 339)
        self._standard_c = np.ascontiguousarray(self.standard, np.float64)      # the compiled pass's inputs
        self._modes_c = np.ascontiguousarray(self.modes, np.float64)

    @property
    def n_params(self) -> int:
        return 6 + len(self.au_names)

    def model_points(self, alpha) -> np.ndarray:
        """s-bar' + A alpha, (113, 3) in model units."""
        alpha = np.asarray(alpha, float)
        if not len(alpha):
            return self.standard.copy()
        return self.standard + (alpha @ self.modes).reshape(-1, 3)

    def transform(self, p) -> np.ndarray:
        """Eq. (3) in model units: (1 + scale) R (s-bar' + A alpha) + (tx, ty, 0), (113, 3)."""
        return weak_perspective(self._standard_c, self._vector(p), self._modes_c)

    def project(self, p, width: int, height: int) -> np.ndarray:
        """The 113 projected vertices in pixels, (113, 2): `to_pixels(transform(p))`, in one compiled pass."""
        return self.project_with_depth(p, width, height)[0]

    def project_with_depth(self, p, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (113, 2) and depth along +z towards the camera in model units (113,)."""
        return self.project_into(p, width, height)

    def project_into(self, p, width: int, height: int, origin=(0, 0), factor: int = 1):
        """(uv (113, 2), depth (113,)): `project_with_depth` on the pixel grid whose (0, 0) is the frame's
        `origin` and whose pixels are `factor` frame pixels wide (the tracker's working image)."""
        p = self._vector(p)
        n = len(self.standard)
        uv, depth = np.empty((n, 2)), np.empty(n)
        _project(self._standard_c, self._modes_c, p, focal_length(height), width / 2 - origin[0],
                 height / 2 - origin[1], float(factor), uv, depth)
        return uv, depth

    def project_batch(self, P, width: int, height: int, origin=(0, 0), factor: int = 1):
        """`project_into` for each row of P (B, n_params): (uv (B, 113, 2), depth (B, 113))."""
        P = np.ascontiguousarray(P, np.float64)
        if P.ndim != 2 or P.shape[1] != self.n_params:
            raise ValueError(f"P must be (B, {self.n_params}), got shape {P.shape}")
        n = len(self.standard)
        uv, depth = np.empty((len(P), n, 2)), np.empty((len(P), n))
        _project_batch(self._standard_c, self._modes_c, P, focal_length(height), width / 2 - origin[0],
                       height / 2 - origin[1], float(factor), uv, depth)
        return uv, depth

    def _vector(self, p) -> np.ndarray:
        p = p.vector() if isinstance(p, FaceParams) else np.ascontiguousarray(p, np.float64)
        if p.shape != (self.n_params,):
            raise ValueError(f"p must have {self.n_params} values, got shape {p.shape}")
        return p
