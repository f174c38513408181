"""The scene's motion (paper Sec. VI.C, the rest of the head and the body; Sec. VII's block matching): where the
hair and the shoulders went that the face's pose does not say.

The decoder warps the one-time scene image with a mesh whose head ring follows the face's 2-D similarity and whose
outer ring stays where it was captured (common.scene). The head is not a plane and the body sways on its own, so
that prediction drifts by a few pixels; each frame therefore carries a shift of the head ring and one of the outer
ring (`SceneMotion.estimate`), quantised and coded with the parameters. The encoder finds them by block matching:
small blocks of the *decoded* scene image on and between the rings, cut once per scene, are searched for in the
new frame around where the mesh puts them; the warp is linear in the two shifts, so each block's SSD surface is
read where the candidate shifts would put it, summed over the blocks, and minimised for each ring in turn.
Blocks without texture (a plain wall) are left out: they cannot tell a shift.

Measured on franck.mp4 (first 720 frames), replaying a recorded run's sent parameters with its scene refreshes:
0.5-0.7 dB more PSNR outside the face with the shifts quantised and gated as sent. End to end (yardstick), the
scene refresh policy then refreshes at other times, and whole-frame PSNR and socket rate move together: 28.36 dB
at 7035 bit/s (an estimate every EVERY = 2 frames; 27.56 dB at 5589 bit/s estimating every frame) against 27.90 dB
at 6390 bit/s without: about even at equal bits on this clip, so it is off by default (`encoder send
--scene-motion`).
"""
from __future__ import annotations

import cv2
import numpy as np

from common.scene import SceneMesh

BLOCK_RADIUS = 8           # blocks of 17 x 17 pixels (at the frame's size)
SEARCH_RADIUS = 6          # searched +-6 pixels around the predicted place
MIN_TEXTURE = 4.0          # a block's mean squared gradient (grey levels per pixel, squared): less is a plain area
MIN_BLOCKS = 3             # a ring moving fewer textured blocks gets no shift
ROUNDS = 3                 # the rings are estimated in turn at most this many times
EVERY = 2                  # frames between two estimates (the motion is slow; the value sent stays meanwhile)
MIN_IMPROVEMENT = 0.05     # a shift must match this much better than none (relative SSD) to be taken


class SceneMotion:
    """Block matching for one scene (`decoded` RGB uint8 image, `mesh`). Blocks sit on the head and outer rings'
    vertices and half-way along the rays between the rings (and from the face's outline to the head ring). The warp
    is linear in the rings' shifts: a point moves by w_h s_h + w_o s_o, w its mesh triangle's barycentric weights
    on the head ring's and the outer ring's vertices, averaged over the block (`response`, found once per scene).
    So each block's SSD surface over its own displacement is read at w_h s_h + w_o s_o (bilinearly), summed over
    the blocks and minimised over each ring's shift in turn (one block alone may see only an edge and not tell a
    shift along it; together they do)."""

    def __init__(self, decoded: np.ndarray, mesh: SceneMesh):
        self.mesh = mesh
        grey = cv2.cvtColor(np.asarray(decoded, np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)
        h, w = grey.shape
        r = BLOCK_RADIUS
        gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        energy = gx * gx + gy * gy
        c = mesh.capture
        head, outer = mesh.head_ring, mesh.outer_ring
        points = [c[head], 0.5 * (c[mesh.head_of] + c[head])]
        if mesh.n_outer == mesh.n_head:                   # the same rays (no ring point left the frame)
            points.append(0.5 * (c[head] + c[outer]))
        points.append(c[outer])
        centres = np.unique(np.rint(np.concatenate(points)).astype(int), axis=0)
        keep = [(x, y) for x, y in centres if r <= x < w - r and r <= y < h - r
                and float(energy[y - r:y + r + 1, x - r:x + r + 1].mean()) >= MIN_TEXTURE]
        self.centres = np.array(keep, np.float64).reshape(-1, 2)      # in the scene image (= at capture)
        self.pixels = [np.ascontiguousarray(grey[y - r:y + r + 1, x - r:x + r + 1]) for x, y in keep]
        self.response = _response(mesh, self.centres)                  # (B, 2): w_h, w_o per block
        # a block's place now: the mesh's warp of its centre (barycentric in its triangle, at no motion)
        self._bary = _barycentric(mesh, self.centres)

    @property
    def blocks(self) -> tuple[list, list]:
        """The blocks each ring's shift moves (response over 0.1), as indices."""
        return tuple([int(b) for b in np.nonzero(self.response[:, k] > 0.1)[0]] for k in range(2))

    def estimate(self, frame_rgb: np.ndarray, face_vertices: np.ndarray) -> np.ndarray:
        """The (2, 2) shifts in pixels (head ring, outer ring) that place the scene's blocks where `frame_rgb`
        shows them, for a frame whose face is at `face_vertices` (113, 2); 0 for a ring without enough blocks
        or whose best shift matches hardly better than none."""
        out = np.zeros((2, 2))
        if not len(self.centres):
            return out
        grey = cv2.cvtColor(np.asarray(frame_rgb, np.uint8), cv2.COLOR_RGB2GRAY).astype(np.float32)
        h, w = grey.shape
        tri, bary = self._bary
        placed = np.einsum("bk,bkd->bd", bary, self.mesh.vertices(face_vertices)[self.mesh.triangles[tri]])
        r, s = BLOCK_RADIUS, SEARCH_RADIUS
        maps, found, offsets = [], [], []
        for b, p in enumerate(placed):
            x, y = np.rint(p).astype(int)
            if r + s <= x < w - r - s and r + s <= y < h - r - s:
                maps.append(cv2.matchTemplate(grey[y - r - s:y + r + s + 1, x - r - s:x + r + s + 1],
                                              self.pixels[b], cv2.TM_SQDIFF))
                found.append(b)
                offsets.append(p - (x, y))                 # the blocks are matched from rounded places
        if not maps:
            return out
        maps = np.stack(maps).astype(np.float64)           # (B, 2s+1, 2s+1): SSD by the block's displacement
        response, offsets = self.response[found], np.array(offsets) + s
        grid = np.arange(-s, s + 1, dtype=np.float64)
        for _ in range(ROUNDS):                            # each ring in turn, the other's shift held
            before = out.copy()
            for ring in (0, 1):
                used = response[:, ring] > 0.1
                if np.count_nonzero(used) < MIN_BLOCKS:
                    continue
                wr, wo = response[used, ring], response[used, 1 - ring]
                base = wo[:, None] * out[1 - ring] + offsets[used]       # (U, 2): read here at no shift
                total = _sample(maps[used], wr[:, None] * grid + base[:, :1],   # x: (U, G)
                                wr[:, None] * grid + base[:, 1:])              # y: (U, G)
                iy, ix = np.unravel_index(int(np.argmin(total)), total.shape)
                if total[iy, ix] > (1.0 - MIN_IMPROVEMENT) * total[s, s]:
                    out[ring] = 0.0
                    continue
                out[ring] = [ix - s + _vertex_offset(total[iy, max(ix - 1, 0):ix + 2]),
                             iy - s + _vertex_offset(total[max(iy - 1, 0):iy + 2, ix])]
            if np.array_equal(out, before):
                break
        return out


def _sample(maps: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Sum over blocks u of maps[u] read bilinearly (edges replicated) at (xs[u, i], ys[u, j]): (G, G) [j, i]."""
    n = maps.shape[1] - 1
    xs, ys = np.clip(xs, 0.0, n), np.clip(ys, 0.0, n)
    x0, y0 = np.minimum(xs.astype(int), n - 1), np.minimum(ys.astype(int), n - 1)
    fx, fy = xs - x0, ys - y0
    u = np.arange(len(maps))[:, None, None]
    yy, xx = y0[:, :, None], x0[:, None, :]             # (U, G, 1), (U, 1, G)
    top = maps[u, yy, xx] * (1 - fx[:, None, :]) + maps[u, yy, xx + 1] * fx[:, None, :]
    bottom = maps[u, yy + 1, xx] * (1 - fx[:, None, :]) + maps[u, yy + 1, xx + 1] * fx[:, None, :]
    return (top * (1 - fy[:, :, None]) + bottom * fy[:, :, None]).sum(0)


def _barycentric(mesh: SceneMesh, points: np.ndarray):
    """(triangle index (P,), barycentric weights (P, 3)) of `points` (P, 2) in the mesh at capture: the triangle
    each point is most inside of (all points against all triangles at once)."""
    tris = mesh.triangles
    a, b, c = (mesh.capture[tris[:, k]] for k in range(3))          # (T, 2)
    v0, v1 = b - a, c - a
    v2 = np.asarray(points, np.float64).reshape(-1, 1, 2) - a        # (P, T, 2)
    d = v0[:, 0] * v1[:, 1] - v0[:, 1] * v1[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        l1 = (v2[..., 0] * v1[:, 1] - v2[..., 1] * v1[:, 0]) / d
        l2 = (v0[:, 0] * v2[..., 1] - v0[:, 1] * v2[..., 0]) / d
    l0 = 1.0 - l1 - l2
    tri = np.argmax(np.nan_to_num(np.minimum(np.minimum(l0, l1), l2), nan=-np.inf), axis=1)
    at = np.arange(len(tri))
    return tri, np.stack([l0[at, tri], l1[at, tri], l2[at, tri]], 1)


def _response(mesh: SceneMesh, centres: np.ndarray) -> np.ndarray:
    """(B, 2): how far a unit shift of the head ring (column 0) and of the outer ring (column 1) moves each
    block, on average over a 5 x 5 grid of its pixels (the mesh's barycentric weights on the ring's vertices)."""
    if not len(centres):
        return np.zeros((0, 2))
    r = BLOCK_RADIUS
    offsets = np.stack(np.meshgrid(np.linspace(-r, r, 5), np.linspace(-r, r, 5)), -1).reshape(-1, 2)
    ring = np.full(mesh.n_vertices, -1)
    ring[mesh.head_ring], ring[mesh.outer_ring] = 0, 1
    tri, bary = _barycentric(mesh, (centres[:, None, :] + offsets).reshape(-1, 2))
    corners = ring[mesh.triangles[tri]]                           # (B * 25, 3)
    return np.stack([np.sum(bary * (corners == k), axis=1).reshape(len(centres), -1).mean(1) for k in range(2)], 1)


def _vertex_offset(values: np.ndarray) -> float:
    """Sub-pixel offset of a minimum (the middle of `values`) from the parabola through it and its two
    neighbours; 0 at the search's edge (fewer than three values)."""
    if len(values) != 3:
        return 0.0
    left, mid, right = (float(v) for v in values)
    den = left - 2.0 * mid + right
    return 0.0 if den <= 0.0 else float(np.clip(0.5 * (left - right) / den, -0.5, 0.5))
