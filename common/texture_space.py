"""Standard texture space: the frontal reference shape that the one-time texture and the normalised image
j(i, p) of Eq. (7) are laid out in, the triangles that carry texture, and how overlapping ones are ordered.

Paper Sec. IV.C (the model reshaped to the standard shape) and VI.A (texture mapping with fixed texture
coordinates). A texture message names its convention (protocol/README.md, "Texture coordinates"):

- 1, NEUTRAL_FRONTAL_BOX: the frontal neutral s-bar, the `.wfm` faces only. The mouth has no area there and
  is a hole in the drawn face (black on black, the background otherwise); one depth layer. Still drawn.
- 2, OPEN_MOUTH_FRONTAL_BOX (current): the frontal s-bar with the jaw dropped by TEXTURE_JAW_DROP, so the
  mouth opening has area, and the mesh with `common.candide.MOUTH_TRIANGLES`; the interior triangles (eyeballs
  and mouth, `Candide.interior`) lie INTERIOR_DEPTH behind the skin, so lids and lips cover them as they close.

Both: u = M + (1 - 2M)(X - X_min)/(X_max - X_min), v = M + (1 - 2M)(Y_max - Y)/(Y_max - Y_min) with M = MARGIN
and the bounds over the vertices of the drawn triangles; u left to right, v top to bottom, texel (c, r) of a
W x H texture centred at ((c + 0.5) / W, (r + 0.5) / H).
"""
from __future__ import annotations

import enum
import functools
from dataclasses import dataclass

import numpy as np

from common.candide import Candide, default_model

MARGIN = 0.02             # empty border of the standard texture space on each side, in texture units
TEXTURE_JAW_DROP = 0.5    # convention 2: jaw_drop of the reference shape (lower inner lip 0.13, corners 0.01 down)
INTERIOR_DEPTH = 0.25     # convention 2: model units the interior triangles lie behind the skin (depth test)


class TextureConvention(enum.IntEnum):
    """How texture coordinates are made (the texture message's convention byte)."""

    NEUTRAL_FRONTAL_BOX = 1
    OPEN_MOUTH_FRONTAL_BOX = 2


CURRENT_CONVENTION = TextureConvention.OPEN_MOUTH_FRONTAL_BOX


@dataclass(frozen=True, eq=False)
class TextureSpace:
    """One convention's texture space for a model: the frontal `reference` shape (113, 3) whose (x, y) give
    the texture coordinates `uv` (113, 2) and whose z orders overlapping triangles; the drawn `triangles`
    (T, 3), the skin first, then from row `n_front` on the interior ones, which lie `interior_depth` model
    units further from the camera (in the renderer's depth test and in the Normaliser's choice of the
    front-most triangle)."""

    convention: TextureConvention
    reference: np.ndarray
    uv: np.ndarray
    triangles: np.ndarray
    n_front: int
    interior_depth: float

    @property
    def depth_offset(self) -> np.ndarray:
        """(T,) model units each triangle is moved away from the camera: 0 for the skin, `interior_depth`
        for the interior."""
        out = np.zeros(len(self.triangles))
        out[self.n_front:] = self.interior_depth
        return out


def box_coords(points: np.ndarray, drawn: np.ndarray) -> np.ndarray:
    """Texture coordinates (N, 2) of frontal `points` (N, 2|3): their (x, y) scaled into [M, 1 - M]^2 by the
    bounds of the `drawn` vertices (indices), v downwards. Every row is finite, drawn or not."""
    p = np.asarray(points, float)
    lo, hi = p[drawn, :2].min(0), p[drawn, :2].max(0)
    span = 1.0 - 2.0 * MARGIN
    uv = np.empty((len(p), 2))
    uv[:, 0] = MARGIN + span * (p[:, 0] - lo[0]) / (hi[0] - lo[0])
    uv[:, 1] = MARGIN + span * (hi[1] - p[:, 1]) / (hi[1] - lo[1])
    return uv


@functools.lru_cache(maxsize=16)
def _space(model: Candide, convention: TextureConvention) -> TextureSpace:
    if convention == TextureConvention.NEUTRAL_FRONTAL_BOX:
        reference = np.array(model.vertices, float)
        triangles = np.array(model.file_triangles, np.int32)
        n_front = len(triangles)
    else:
        reference = model.shape(["jaw_drop"], [TEXTURE_JAW_DROP])
        order = np.argsort(model.interior, kind="stable")          # the skin first, then the interior
        triangles = np.array(model.triangles[order], np.int32)
        n_front = int((~model.interior).sum())
    uv = box_coords(reference, np.unique(triangles))
    for a in (reference, uv, triangles):
        a.setflags(write=False)
    return TextureSpace(convention, reference, uv, triangles, n_front, INTERIOR_DEPTH if n_front < len(triangles) else 0.0)


def texture_space(model: Candide | None = None, convention=CURRENT_CONVENTION) -> TextureSpace:
    """The texture space of `convention` (1 or 2, default the current one) for `model` (default the shipped
    Candide-3), built once per process. ValueError for an unknown convention."""
    return _space(model or default_model(), TextureConvention(int(convention)))
