"""Geometric normalisation j(i, p), Eq. (7) of Sec. V.C / VI.A: the image mapped onto the model at p and
reshaped to the standard shape s-bar, by a piecewise-affine warp with precomputed barycentric coordinates.

Standard texture space (common.texture_space): a frontal orthographic view of the reference shape of a
texture-coordinate convention (by default 2: s-bar with the mouth open by a fixed amount, the mouth triangles
included), x to image right, y up -> rows down, filling [0, 1]^2 with a small margin, so a texture coordinate
(u, v) names the same face point at every destination size W x H (u = 0..1 left to right, v = 0..1 top to
bottom; a destination pixel (c, r) has its centre at ((c + 0.5) / W, (r + 0.5) / H), the OpenGL texel
convention the renderer uses).

Pixel convention for `vertices` (everyone's (113, 2) projections): continuous coordinates with pixel (c, r)
covering [c, c+1) x [r, r+1), its centre at (c + 0.5, r + 0.5) - the OpenGL window convention, so the
renderer and the Normaliser are exact inverses. Sampling is bilinear, sub-pixel exact, 0 outside the image.
"""
from __future__ import annotations

import functools
import math

import cv2
import numpy as np
import scipy.sparse
from numba import njit

from common.candide import Candide, default_model
from common.texture_space import CURRENT_CONVENTION, MARGIN, texture_space  # noqa: F401 (MARGIN: warp's API)

DEFAULT_SIZE = (40, 42)  # the paper's 40 x 42 normalised image (Sec. VIII.A); also 80x84, 160x168
_DENSE_LIMIT = 2500    # below this many pixels a dense (n, 113) weight matrix is faster than a sparse one
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)   # ITU-R BT.601 Y, as cv2.COLOR_RGB2GRAY


@njit(cache=True, nogil=True)
def _bilinear_samples(image, corners, bary, v, out) -> bool:
    """Eq. (7) per destination pixel i: source position sum_k bary[i, k] v[corners[i, k]] (pixels, centre of
    pixel (c, r) at (c + 0.5, r + 0.5)), then the bilinear sample of `image` (h, w, C) there into out[i],
    pixels outside the image counting as 0. False (out untouched) when a vertex is not finite."""
    for k in range(v.shape[0]):
        if not (abs(v[k, 0]) < 1e9 and abs(v[k, 1]) < 1e9):
            return False
    h, w, nc = image.shape
    flat = image.reshape(-1)
    row = w * nc
    for i in range(corners.shape[0]):
        a, b, c = corners[i, 0], corners[i, 1], corners[i, 2]
        x = bary[i, 0] * v[a, 0] + bary[i, 1] * v[b, 0] + bary[i, 2] * v[c, 0] - 0.5
        y = bary[i, 0] * v[a, 1] + bary[i, 1] * v[b, 1] + bary[i, 2] * v[c, 1] - 0.5
        fx, fy = math.floor(x), math.floor(y)
        c0, r0 = int(fx), int(fy)
        ax, ay = x - fx, y - fy
        w00, w01 = (1.0 - ay) * (1.0 - ax), (1.0 - ay) * ax
        w10, w11 = ay * (1.0 - ax), ay * ax
        if 0 <= c0 and c0 + 1 < w and 0 <= r0 and r0 + 1 < h:     # all four taps inside: the usual case
            p00 = r0 * row + c0 * nc
            p10 = p00 + row
            if nc == 3:                                            # RGB, unrolled
                out[i, 0] = w00 * flat[p00] + w01 * flat[p00 + 3] + w10 * flat[p10] + w11 * flat[p10 + 3]
                out[i, 1] = (w00 * flat[p00 + 1] + w01 * flat[p00 + 4] + w10 * flat[p10 + 1]
                             + w11 * flat[p10 + 4])
                out[i, 2] = (w00 * flat[p00 + 2] + w01 * flat[p00 + 5] + w10 * flat[p10 + 2]
                             + w11 * flat[p10 + 5])
                continue
            for ch in range(nc):
                out[i, ch] = (w00 * flat[p00 + ch] + w01 * flat[p00 + nc + ch]
                              + w10 * flat[p10 + ch] + w11 * flat[p10 + nc + ch])
            continue
        for ch in range(nc):
            out[i, ch] = 0.0
        for dr in range(2):
            r = r0 + dr
            if r < 0 or r >= h:
                continue
            for dc in range(2):
                cc = c0 + dc
                if cc < 0 or cc >= w:
                    continue
                wgt = (w10 if dr else w00) if dc == 0 else (w11 if dr else w01)
                for ch in range(nc):
                    out[i, ch] += wgt * flat[r * row + cc * nc + ch]
    return True


@njit(cache=True, nogil=True)
def _bilinear_samples_batch(image, corners, bary, vertex_sets, out) -> bool:
    """`_bilinear_samples` for each (113, 2) set of `vertex_sets` (B, 113, 2) into out (B, n, C)."""
    for b in range(vertex_sets.shape[0]):
        if not _bilinear_samples(image, corners, bary, vertex_sets[b], out[b]):
            return False
    return True


def texture_coords(model: Candide | None = None, convention=CURRENT_CONVENTION) -> np.ndarray:
    """Per-vertex texture coordinates (113, 2) in [0, 1]: (u right, v down) of the frontal reference shape of
    `convention` (common.texture_space; 1: the neutral s-bar, 2: s-bar with the mouth open).

    The bounds are those of the vertices that belong to a triangle; the unused vertices (4, 35-39, 41-43
    lie on the mid-line inside those bounds) get coordinates too, so every row is finite."""
    return texture_space(model, convention).uv.copy()


class Normaliser:
    """j(i, p) of Eq. (7) at a fixed destination size: `vector(image, vertices)` is the tracker's hot path.

    In __init__ each destination pixel centre is assigned once to the front-most triangle of the texture
    space's frontal reference shape that contains it (largest interpolated z less the triangle's depth
    offset, as a depth-tested render of the reference shape shows: the eyeball triangles lie behind the eye
    triangles) with its barycentric coordinates b. Per call only the 113 projected vertices V change: source
    position = sum_k b_k V[tri_k] and its bilinear sample, in one compiled loop over the pixels (numba;
    exact sub-pixel weights). `convention`: the texture space (common.texture_space), default the current.
    """

    def __init__(self, size=DEFAULT_SIZE, colour: bool = True, model: Candide | None = None,
                 convention=CURRENT_CONVENTION):
        self.size = (int(size[0]), int(size[1]))
        self.colour = bool(colour)
        self.channels = 3 if self.colour else 1
        self.model = model or default_model()
        width, height = self.size
        if width < 2 or height < 2:
            raise ValueError(f"normalised image size must be at least 2x2, got {size}")
        self.space = texture_space(self.model, convention)
        self.convention = self.space.convention
        self.triangles = self.space.triangles                  # (T, 3) the texture space's triangles
        self.uv = self.space.uv
        tri_id, bary = self._rasterise_standard_shape()
        self.mask = tri_id >= 0
        self.rows, self.cols = np.nonzero(self.mask)          # mask order: row-major
        self.n_pixels = int(len(self.rows))
        self.vector_length = self.n_pixels * self.channels
        self.triangle = tri_id[self.rows, self.cols]           # (n,) front-most row of `triangles` at each pixel
        self.barycentric = bary[self.rows, self.cols]          # (n, 3) its barycentric coordinates
        corners = self.triangles[self.triangle]                # (n, 3) vertex indices
        n = self.n_pixels
        weights = scipy.sparse.csr_matrix(
            (self.barycentric.ravel(), (np.repeat(np.arange(n), 3), corners.ravel())),
            shape=(n, len(self.model.vertices)), dtype=np.float32)   # duplicates are summed
        self._weights = weights.toarray() if n <= _DENSE_LIMIT else weights
        self._corners = np.ascontiguousarray(corners, np.int32)            # the compiled sampler's inputs
        self._bary = np.ascontiguousarray(self.barycentric, np.float64)
        self.mask.setflags(write=False)
        for a in (self.rows, self.cols, self.triangle, self.barycentric):
            a.setflags(write=False)

    # ---- precomputation ----------------------------------------------------------------------------
    def _rasterise_standard_shape(self) -> tuple[np.ndarray, np.ndarray]:
        """Z-buffered rasterisation of the reference shape in texture space at pixel centres: (H, W) triangle
        index (-1 = not covered) and (H, W, 3) barycentric coordinates. A loop over the triangles, each
        vectorised over its bounding box; zero-area triangles are skipped (they cover no pixel centre)."""
        width, height = self.size
        pts = self.uv * (width, height)             # vertex positions in destination pixel units
        depth = np.asarray(self.space.reference[:, 2], float)
        offset = self.space.depth_offset
        zbuf = np.full((height, width), -np.inf)
        tri_id = np.full((height, width), -1, np.int32)
        bary = np.zeros((height, width, 3))
        eps = 1e-9
        for t, (ia, ib, ic) in enumerate(self.triangles):
            a, b, c = pts[ia], pts[ib], pts[ic]
            det = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
            if abs(det) < 1e-12:
                continue
            tri = np.array([a, b, c])
            c0, c1 = np.clip(np.floor(tri[:, 0].min() - 0.5), 0, width), np.clip(np.ceil(tri[:, 0].max() - 0.5), -1, width - 1)
            r0, r1 = np.clip(np.floor(tri[:, 1].min() - 0.5), 0, height), np.clip(np.ceil(tri[:, 1].max() - 0.5), -1, height - 1)
            if c1 < c0 or r1 < r0:
                continue
            c0, c1, r0, r1 = int(c0), int(c1), int(r0), int(r1)
            x = np.arange(c0, c1 + 1)[None, :] + 0.5
            y = np.arange(r0, r1 + 1)[:, None] + 0.5
            l1 = ((x - a[0]) * (c[1] - a[1]) - (y - a[1]) * (c[0] - a[0])) / det
            l2 = ((b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0])) / det
            l0 = 1.0 - l1 - l2
            z = l0 * depth[ia] + l1 * depth[ib] + l2 * depth[ic] - offset[t]
            region = (slice(r0, r1 + 1), slice(c0, c1 + 1))
            take = (l0 >= -eps) & (l1 >= -eps) & (l2 >= -eps) & (z > zbuf[region])
            if not take.any():
                continue
            zbuf[region][take] = z[take]
            tri_id[region][take] = t
            bary[region][take] = np.stack([l0, l1, l2], -1)[take]
        return tri_id, np.clip(bary, 0.0, 1.0)

    # ---- per call ----------------------------------------------------------------------------------
    def _sample(self, image: np.ndarray, vertices, coords_only: bool = False):
        """Bilinear samples (n, C) float32 of `image` at the source positions of the masked pixels."""
        v = np.asarray(vertices, dtype=np.float64)
        if v.shape != (len(self.model.vertices), 2):
            raise ValueError(f"vertices must be ({len(self.model.vertices)}, 2), got {v.shape}")
        if coords_only:
            return self._weights @ v.astype(np.float32)
        image = np.asarray(image)
        if image.dtype not in (np.float32, np.uint8):
            image = image.astype(np.float32)
        planes = np.ascontiguousarray(image if image.ndim == 3 else image[:, :, None])
        out = np.empty((self.n_pixels, planes.shape[2]), np.float32)
        if not _bilinear_samples(planes, self._corners, self._bary, np.ascontiguousarray(v), out):
            raise ValueError("vertices must be finite")
        if self.colour and out.shape[1] == 1:
            out = np.repeat(out, 3, axis=1)
        elif not self.colour and out.shape[1] == 3:
            out = out @ _LUMA          # bilinear sampling is linear: the luma of the samples = samples of luma
        return out

    def vector(self, image: np.ndarray, vertices) -> np.ndarray:
        """j(i, p), Eq. (7): the masked pixels as a flat float32 vector (vector_length,), channel-interleaved
        (R, G, B of pixel 0, then pixel 1, ...) in mask order; values 0..255, 0 where the source is off-image.
        `image` RGB uint8 (h, w, 3) or grey (h, w) (any real dtype; a grey Normaliser takes the BT.601 luma
        of an RGB image, a colour one repeats a grey image's value); `vertices` (113, 2) pixels."""
        return self._sample(image, vertices).reshape(-1)

    def vectors(self, image: np.ndarray, vertex_sets) -> np.ndarray:
        """`vector` for each of a batch of vertex sets (B, 113, 2): (B, vector_length) float32, in one
        compiled pass (App. A's training samples hundreds of perturbed fits of one image)."""
        v = np.ascontiguousarray(vertex_sets, dtype=np.float64)
        if v.ndim != 3 or v.shape[1:] != (len(self.model.vertices), 2):
            raise ValueError(f"vertex sets must be (B, {len(self.model.vertices)}, 2), got {v.shape}")
        image = np.asarray(image)
        if image.dtype not in (np.float32, np.uint8):
            image = image.astype(np.float32)
        planes = np.ascontiguousarray(image if image.ndim == 3 else image[:, :, None])
        out = np.empty((len(v), self.n_pixels, planes.shape[2]), np.float32)
        if not _bilinear_samples_batch(planes, self._corners, self._bary, v, out):
            raise ValueError("vertices must be finite")
        if self.colour and out.shape[2] == 1:
            out = np.repeat(out, 3, axis=2)
        elif not self.colour and out.shape[2] == 3:
            out = out @ _LUMA
        return out.reshape(len(v), -1)

    def normalise(self, image: np.ndarray, vertices) -> np.ndarray:
        """The normalised image (H, W, 3) float32 (or (H, W) when grey), zero outside the mask."""
        return self.image_from_vector(self.vector(image, vertices))

    def image_from_vector(self, vec) -> np.ndarray:
        """Inverse layout of `vector`: (H, W, 3) float32 (or (H, W)), zero outside the mask."""
        vec = np.asarray(vec, np.float32)
        if vec.size != self.vector_length:
            raise ValueError(f"vector must have {self.vector_length} values, got {vec.size}")
        width, height = self.size
        shape = (height, width, 3) if self.colour else (height, width)
        out = np.zeros(shape, np.float32)
        out[self.rows, self.cols] = vec.reshape(self.n_pixels, -1) if self.colour else vec
        return out

    def source_coords(self, vertices) -> np.ndarray:
        """Where each masked destination pixel samples the source, (n_pixels, 2) in pixel coordinates."""
        return np.asarray(self._sample(None, vertices, coords_only=True), np.float64)

    def destination_coords(self) -> np.ndarray:
        """The reference shape's vertices in this destination's pixel coordinates, (113, 2): `texture_coords *
        (W, H)`. Normalising an image whose face lies at exactly these vertices is the identity inside the mask."""
        return self.uv * self.size

    def __repr__(self) -> str:
        return (f"Normaliser(size={self.size}, colour={self.colour}, convention={int(self.convention)}, "
                f"n_pixels={self.n_pixels})")


@functools.lru_cache(maxsize=None)
def _cached(size: tuple[int, int], colour: bool, convention: int) -> Normaliser:
    return Normaliser(size, colour, convention=convention)


def normaliser(size=DEFAULT_SIZE, colour: bool = True, convention=CURRENT_CONVENTION) -> Normaliser:
    """The shared Normaliser of the default model for (size, colour, texture convention), built once per process."""
    return _cached((int(size[0]), int(size[1])), bool(colour), int(convention))


def extract_texture(image: np.ndarray, vertices, size=(256, 256),
                    convention=CURRENT_CONVENTION) -> tuple[np.ndarray, np.ndarray]:
    """The one-time face texture in standard texture space (Sec. VI.A machinery at high resolution) of
    `convention`: (texture RGB uint8 (H, W, 3), mask (H, W) bool). Pixels outside the mask take the colour of
    the nearest masked pixel, so bilinear texture sampling at the triangle borders never pulls in black."""
    image = np.asarray(image)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    warp = normaliser(size, colour=True, convention=convention)
    values = np.clip(np.rint(warp.vector(image, vertices)), 0, 255).astype(np.uint8).reshape(-1, 3)
    mask = warp.mask.copy()
    return fill_around(values, mask), mask


def fill_around(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """An (H, W, C) image whose pixels in `mask` are `values` (n, C), in the mask's raster order, and whose
    other pixels take the value of the nearest masked pixel (so bilinear sampling at the face's border never
    pulls in anything else); zeros when the mask is empty."""
    out = np.zeros(mask.shape + values.shape[1:], values.dtype)
    if not mask.any():
        return out
    # label of the nearest masked pixel for every pixel (labels number the masked pixels in raster order,
    # which is exactly the mask order of `values`)
    _, labels = cv2.distanceTransformWithLabels((~mask).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    out[:] = values[labels - 1]
    out[mask] = values
    return out
