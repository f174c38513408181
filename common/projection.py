"""Weak-perspective projection of the Candide model, Eq. (3), with the pixel conventions of ARCHITECTURE.md.

s = (1 + scale) R (s-bar + S sigma + A alpha) + t  (Eq. 3; Eq. 5 folds S sigma into a person's standard
shape), then u = W/2 + f X, v = H/2 - f Y with f = H/4; R = Rz(rz) Ry(ry) Rx(rx).
"""
from __future__ import annotations

import math

import numpy as np

from common.candide import Candide, default_model
from common.params import PAPER_AUS, FaceParams


def rotation_matrix(rx: float, ry: float, rz: float) -> np.ndarray:
    """R = Rz(rz) . Ry(ry) . Rx(rx) (ARCHITECTURE.md)."""
    rx, ry, rz = float(rx), float(ry), float(rz)
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    return np.array([[cy * cz, sx * sy * cz - cx * sz, cx * sy * cz + sx * sz],
                     [cy * sz, sx * sy * sz + cx * cz, cx * sy * sz - sx * cz],
                     [-sy, sx * cy, cx * cy]])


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
        p = p.vector() if isinstance(p, FaceParams) else np.asarray(p, float)
        pts = self.model_points(p[6:])
        out = pts @ ((1.0 + float(p[3])) * rotation_matrix(p[0], p[1], p[2]).T)
        out[:, 0] += p[4]
        out[:, 1] += p[5]
        return out

    def project(self, p, width: int, height: int) -> np.ndarray:
        """The 113 projected vertices in pixels, (113, 2)."""
        return to_pixels(self.transform(p), width, height)

    def project_with_depth(self, p, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (113, 2) and depth along +z towards the camera in model units (113,)."""
        s = self.transform(p)
        return to_pixels(s, width, height), s[:, 2]
