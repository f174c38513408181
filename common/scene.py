"""The scene around the face: a mesh that warps a one-time scene image with the face's motion, so the decoder shows
the caller in their room, not a face on black (paper Sec. VI.C: a complete model-based coder also needs the
background and the rest of the head).

The mesh has four kinds of vertices, all placed at the scene's capture by the face's projected vertices there:
  * the inner ring, on the Candide outline (FACE_RING): it moves with the face's vertices;
  * the head ring, the inner ring scaled about the face's centre by HEAD_SCALE: hair, ears and the top of the
    neck. It moves rigidly with the head - the 2-D similarity (rotation, scale, shift) that best maps the upper
    half of the inner ring at capture (RIGID_RING: forehead, temples, cheekbones; the jaw moves with the mouth)
    onto where it is now (least squares) - fully above the face's centre, fading to
    NECK_FOLLOW below the chin, where the neck joins the body that does not turn with the head;
  * the outer ring, the inner ring scaled by OUTER_SCALE, pinned: between it and the head ring the picture
    stretches, mostly over the background;
  * points on the frame border, pinned.
The face drawn in front fades into the scene at its outer edge (`feather_map`). Triangulated once (Delaunay, at the
capture positions); texture coordinates are the capture positions in the
scene image, so at the capture pose the mesh draws the scene image exactly. Points of the head and outer rings
outside the frame are left out.
"""
from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import Delaunay


# The outline of the frontal neutral Candide-3 shape (the convex hull of its drawn vertices), in order around the
# face: forehead top, temples, cheeks, jaw, chin.
FACE_RING = (14, 12, 11, 0, 44, 45, 47, 62, 61, 63, 65, 10, 32, 30, 28, 29)
RIGID_RING = (14, 12, 11, 0, 44, 45, 47, 62, 29)   # the ring's vertices above the mouth: they move with the skull
HEAD_SCALE = 1.35          # the head ring: the inner ring at capture, scaled about the face's centre
OUTER_SCALE = 2.0          # the outer ring (pinned)
NECK_FOLLOW = 0.6          # how much of the head's motion the head ring follows straight below the chin
BORDER_STEPS = 4           # points per frame edge (corners included)
FEATHER_SIZE = 256         # texels of the feather map, square in texture space
FEATHER_WIDTH = 0.04       # the face's edge fades over this fraction of texture space (~4 % of the face's width)


def feather_map(uv: np.ndarray, triangles: np.ndarray, size: int = FEATHER_SIZE,
                width: float | None = None) -> np.ndarray:
    """The face's opacity in texture space when it is drawn in front of a scene (common.renderer), (size, size)
    float32 in [0, 1]: 1 inside, falling linearly to 0 over `width` (a fraction of texture space; None:
    FEATHER_WIDTH) towards the outline of the skin `triangles` (T, 3) at texture coordinates `uv` (N, 2). Holes
    (the mouth opening, the eyes) are filled first: only the outer edge fades."""
    width = FEATHER_WIDTH if width is None else float(width)
    cover = np.zeros((size, size), np.uint8)
    tri = np.round(np.asarray(uv)[np.asarray(triangles)] * size * 16).astype(np.int32)    # 4 fractional bits
    cv2.fillPoly(cover, list(tri), 255, lineType=cv2.LINE_8, shift=4)
    contours, _ = cv2.findContours(cover, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros_like(cover)
    cv2.drawContours(filled, contours, -1, 255, thickness=cv2.FILLED)
    inside = cv2.distanceTransform(np.pad(filled, 1), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
    return np.clip(inside / max(width * size, 1e-6), 0.0, 1.0).astype(np.float32)


def _border(width: int, height: int) -> np.ndarray:
    t = np.linspace(0.0, 1.0, BORDER_STEPS + 1)[:-1]
    w, h = float(width), float(height)
    edges = [np.stack([t * w, np.zeros_like(t)], 1), np.stack([np.full_like(t, w), t * h], 1),
             np.stack([w - t * w, np.full_like(t, h)], 1), np.stack([np.zeros_like(t), h - t * h], 1)]
    return np.concatenate(edges)


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A (2, 2), t (2,)): the 2-D similarity x -> A x + t that maps points `src` onto `dst` best in the least
    squares sense (Umeyama, without reflection)."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    var = float((a * a).sum())
    if var <= 0.0:
        return np.eye(2), md - ms
    c = float((a * b).sum()) / var                                   # s cos(theta)
    s = float((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum()) / var   # s sin(theta)
    rot = np.array([[c, -s], [s, c]])
    return rot, md - rot @ ms


class SceneMesh:
    """The scene's mesh for a frame of `frame_size` (W, H), made from the face's projected vertices (113, 2,
    pixels) at the scene's capture. `vertices(face_vertices)` places it for a frame; `texcoords` (N, 2) in [0, 1]
    address the scene image (u right, v down); `triangles` (T, 3)."""

    def __init__(self, frame_size, capture_vertices: np.ndarray):
        w, h = int(frame_size[0]), int(frame_size[1])
        self.frame_size = (w, h)
        inner = np.asarray(capture_vertices, np.float64)[list(FACE_RING)]
        if not np.isfinite(inner).all():
            raise ValueError("the face's vertices at the scene's capture must be finite")
        centre = inner.mean(0)
        radius = float(np.linalg.norm(inner - centre, axis=1).max())

        def in_frame(p):
            return (p[:, 0] > 0) & (p[:, 0] < w) & (p[:, 1] > 0) & (p[:, 1] < h)

        head = centre + HEAD_SCALE * (inner - centre)
        keep = in_frame(head)
        head = head[keep]
        self.head_of = np.nonzero(keep)[0]        # each head ring vertex's inner ring vertex (the same ray)
        # below the face's centre (v down) the head ring follows less and less: NECK_FOLLOW straight below
        down = np.clip((head[:, 1] - centre[1]) / (HEAD_SCALE * radius), 0.0, 1.0)
        self._follow = 1.0 - (1.0 - NECK_FOLLOW) * down
        outer = centre + OUTER_SCALE * (inner - centre)
        outer = outer[in_frame(outer)]
        self.n_inner, self.n_head, self.n_outer = len(inner), len(head), len(outer)
        self._rigid = [FACE_RING.index(i) for i in RIGID_RING]
        self._rigid_capture = inner[self._rigid]
        capture = np.concatenate([inner, head, outer, _border(w, h)])
        self.triangles = np.ascontiguousarray(Delaunay(capture).simplices, np.int32)
        self.texcoords = capture / (w, h)
        self.capture = capture

    @classmethod
    def for_params(cls, shape, params, frame_size) -> "SceneMesh":
        """The mesh of a scene whose face had parameters `params` (common.projection.FaceShape `shape`): how both
        ends build it from a scene message."""
        w, h = int(frame_size[0]), int(frame_size[1])
        return cls((w, h), shape.project(np.asarray(params, np.float64), w, h))

    @property
    def n_vertices(self) -> int:
        return len(self.capture)

    @property
    def head_ring(self) -> slice:
        return slice(self.n_inner, self.n_inner + self.n_head)

    @property
    def outer_ring(self) -> slice:
        return slice(self.n_inner + self.n_head, self.n_inner + self.n_head + self.n_outer)

    def vertices(self, face_vertices: np.ndarray, motion=None) -> np.ndarray:
        """The mesh's vertex positions (N, 2 pixels) for a frame whose face is at `face_vertices` (113, 2);
        `motion` (2, 2 pixels; None: none): the frame's scene motion, a shift of the head ring (row 0) and
        of the outer ring (row 1) on top of where the face puts them (encoder.scene_motion)."""
        out = self.capture.copy()
        inner = np.asarray(face_vertices, np.float64)[list(FACE_RING)]
        out[:self.n_inner] = inner
        a, t = similarity(self._rigid_capture, inner[self._rigid])
        head = out[self.head_ring]
        moved = head @ a.T + t
        head += self._follow[:, None] * (moved - head)
        if motion is not None:
            m = np.asarray(motion, np.float64).reshape(2, 2)
            out[self.head_ring] += m[0]
            out[self.outer_ring] += m[1]
        return out

    def folded(self, face_vertices: np.ndarray) -> int:
        """How many triangles the face's motion has turned over (the warp is no longer one-to-one there: the
        scene needs a new capture)."""
        v = self.vertices(face_vertices)

        def area(p):
            a, b, c = p[self.triangles[:, 0]], p[self.triangles[:, 1]], p[self.triangles[:, 2]]
            return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])

        return int(np.count_nonzero(np.sign(area(v)) != np.sign(area(self.capture))))
