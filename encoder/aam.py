"""The AAM search: greedy adaptation of p' to a frame by Delta p = U r with halved fall-back steps.

Paper Sec. IV.C, Eq. (7)-(15) (and App. A, Eq. 27-28); the analysis-synthesis of Eq. (8)-(11) and the
update of Eq. (12) are fused into one precomputed matrix product per evaluation (Sec. VI.A).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from numba import njit

from common.projection import FaceShape, focal_length

DEFAULT_MAX_ITERATIONS = 20
STEP_FRACTIONS = (1.0, 0.5, 0.25)       # Eq. (13): 1 / 2^(k-1), k = 1, 2, 3


@dataclass
class WorkingImage:
    """The part of a frame the search samples: a crop around the face, area-downsampled by an integer
    `factor` (so the 40x42 normalised image does not alias on a large face, and the resampling stays on
    OpenCV's fast integer path). Coordinates are continuous pixels as in common.warp (pixel (c, r) covers
    [c, c+1) x [r, r+1)), so frame -> working coordinates is (uv - origin) / factor."""

    image: np.ndarray
    origin: tuple[int, int]
    factor: int
    frame_size: tuple[int, int]

    @classmethod
    def from_frame(cls, frame: np.ndarray, factor: int = 1, box=None, grey: bool = False) -> "WorkingImage":
        """Crop `box` (x0, y0, x1, y1 frame pixels; None = the whole frame) out of `frame`, aligned to
        `factor`, and downsample it by `factor` (cv2.INTER_AREA)."""
        h, w = frame.shape[:2]
        f = max(1, int(factor))
        if box is None:
            x0, y0, x1, y1 = 0, 0, w, h
        else:
            x0, y0 = min(max(math.floor(box[0]), 0), w - 1), min(max(math.floor(box[1]), 0), h - 1)
            x1, y1 = min(max(math.ceil(box[2]), x0 + 1), w), min(max(math.ceil(box[3]), y0 + 1), h)
        if min(x1 - x0, y1 - y0) < f:
            f = 1
        x1, y1 = x0 + (x1 - x0) // f * f, y0 + (y1 - y0) // f * f     # whole blocks of f x f pixels
        crop = frame[y0:y1, x0:x1]
        if f > 1 and crop.shape[0] >= f and crop.shape[1] >= f:
            crop = cv2.resize(crop, (crop.shape[1] // f, crop.shape[0] // f), interpolation=cv2.INTER_AREA)
        if grey and crop.ndim == 3:
            crop = cv2.cvtColor(crop, cv2.COLOR_RGB2GRAY)
        # 8-bit frames stay 8-bit (the normaliser's compiled sampler reads them as they are: a quarter of the
        # memory float32 would touch every frame); other dtypes become float32 once per frame
        image = np.ascontiguousarray(crop if crop.dtype == np.uint8 else crop.astype(np.float32, copy=False))
        return cls(image, (x0, y0), f, (w, h))


class ModelProjection:
    """Eq. (3) for a person's FaceShape on the frame and on working images, for one parameter vector p' or
    a batch (common.projection: the one implementation)."""

    def __init__(self, shape: FaceShape, frame_size: tuple[int, int]):
        self.shape = shape
        self.frame_size = (int(frame_size[0]), int(frame_size[1]))
        self.f = focal_length(self.frame_size[1])
        self.frame = WorkingImage(np.zeros((1, 1), np.uint8), (0, 0), 1, self.frame_size)  # frame pixels

    @property
    def n_params(self) -> int:
        return self.shape.n_params

    def frame_vertices(self, p) -> np.ndarray:
        """(113, 2) or (B, 113, 2) vertices in frame pixels for p' (Eq. 3 + ARCHITECTURE.md pixels)."""
        return self.vertices(p, self.frame)

    def vertices(self, p, work: WorkingImage) -> np.ndarray:
        """Working-image vertices (113, 2) for one p' (what the normaliser samples, Eq. 7); for a batch
        (B, P) of vectors, (B, 113, 2). Eq. (3), the pixel mapping and the working image's crop and
        downsampling in one compiled pass (FaceShape.project_into, the tracker's hot path)."""
        p = np.asarray(p, float)
        w, h = self.frame_size
        if p.ndim != 1:
            return self.shape.project_batch(p, w, h, work.origin, work.factor)[0]
        return self.shape.project_into(p, w, h, work.origin, work.factor)[0]


class AnalysisSynthesis:
    """Eq. (8)-(12) for one normalised image j, fused: with j' = (j - mean j) / |j - mean j| (Sec. V.A)
    and d = j' - x-bar, one product M j with M = [x-bar; X; U] gives x-bar.d, xi = X d (Eq. 8) and U d;
    then e = |d|^2 - |xi|^2 (Eq. 9-11, X orthonormal) and Delta p = U r = U d - (U X^T) xi (Eq. 12)."""

    def __init__(self, texture, update: np.ndarray):
        mean = np.asarray(texture.mean, np.float64)
        modes = np.asarray(texture.modes, np.float64)
        update = np.asarray(update, np.float64)
        self.n_modes = len(modes)
        # float32 for the per-evaluation product (half the memory traffic of the largest matrix touched
        # per frame); its row sums and everything after the product stay float64
        self.M = np.ascontiguousarray(np.vstack([mean[None], modes, update]), np.float32)
        self.M_ones = self.M.sum(1, dtype=np.float64)
        self.M_mean = self.M @ mean
        self.mean_sq = float(mean @ mean)
        self.UXt = np.ascontiguousarray(update @ modes.T)
        self.n_params = len(update)

    def __call__(self, j: np.ndarray) -> tuple[float, np.ndarray]:
        """(e, Delta p) for the raw normalised image vector j."""
        dp = np.empty(self.n_params)
        e = _analyse(self.M, self.M_ones, self.M_mean, self.mean_sq, self.UXt, self.n_modes,
                     np.ascontiguousarray(j, np.float32), dp)
        return e, dp


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})   # the sums vectorise
def _analyse(M, M_ones, M_mean, mean_sq, UXt, n_modes, j, dp) -> float:
    """AnalysisSynthesis.__call__ in one compiled pass: the sums of j, the product M j (in float64),
    e (Eq. 9-11) and Delta p (Eq. 12) into dp; returns e."""
    n = j.size
    s1 = 0.0
    s2 = 0.0
    for c in range(n):
        x = np.float64(j[c])
        s1 += x
        s2 += x * x
    var = s2 - s1 * s1 / n
    rows = M.shape[0]
    md = np.empty(rows)
    if var <= 1e-12:                          # flat image: j' = 0, so d = -x-bar
        for r in range(rows):
            md[r] = -M_mean[r]
        dd = mean_sq
    else:
        scale = 1.0 / math.sqrt(var)
        shift = s1 / n
        for r in range(rows):
            acc = 0.0
            row = M[r]
            for c in range(n):
                acc += np.float64(row[c]) * np.float64(j[c])
            md[r] = (acc - shift * M_ones[r]) * scale - M_mean[r]
        dd = 1.0 - 2.0 * (md[0] + M_mean[0]) + mean_sq
    e = dd
    for m in range(n_modes):
        e -= md[1 + m] * md[1 + m]
    for k in range(dp.size):
        acc = md[1 + n_modes + k]
        for m in range(n_modes):
            acc -= UXt[k, m] * md[1 + m]
        dp[k] = acc
    return max(0.0, e)


@dataclass
class SearchResult:
    """One AAM search (menpofit style): final p', its error e, the iteration count and the history."""

    params: np.ndarray
    error: float
    iterations: int                                  # Delta p computations (Eq. 12), the last one included
    errors_per_iter: list = field(default_factory=list)   # e before the search, then after each accepted step
    params_per_iter: list = field(default_factory=list)
    evaluations: int = 0                             # normalised images computed (Eq. 7)
    converged: bool = True                           # False when the iteration cap stopped it
    seconds: float = 0.0
    texture: np.ndarray | None = field(default=None, repr=False)   # j (Eq. 7) at the final p'

    @property
    def initial_error(self) -> float:
        return self.errors_per_iter[0]


class AamSearch:
    """Sec. IV.C's greedy search. Everything expensive is precomputed (the normaliser's barycentric
    coordinates, the fused analysis-synthesis matrix); `run(image, p0)` is the loop of Eq. (12)-(15).

    Convergence is the paper's (no k = 1, 2, 3 lowers e) or, with `tolerance` > 0, an accepted step that
    lowered e by less than that fraction (Sec. VI.B's "stop when the update is small enough"): the tail
    of ever smaller gains then costs neither its iterations nor the three failing evaluations."""

    def __init__(self, projection: ModelProjection, normaliser, texture, update: np.ndarray,
                 max_iterations: int = DEFAULT_MAX_ITERATIONS, tolerance: float = 0.0, bounds=None):
        self.tolerance = float(tolerance)
        # (lo, hi) over p': each step of Eq. (13) is projected into the box (common.landmark_fit's fold-free
        # AU ranges: lips and lids never cross, no triangle folds - Sec. IX's eyebrow complaint); None: none
        self.bounds = None if bounds is None else (np.asarray(bounds[0], float), np.asarray(bounds[1], float))
        self.projection = projection
        self.normaliser = normaliser
        self.texture = texture
        self.update = np.asarray(update)
        self.max_iterations = int(max_iterations)
        self._analyse = AnalysisSynthesis(texture, self.update)

    def evaluate(self, work: WorkingImage, p: np.ndarray) -> tuple[float, np.ndarray]:
        """(e, Delta p) at p' on the working image: Eq. (7) then the fused Eq. (8)-(12)."""
        return self._evaluate(work, p)[:2]

    def _evaluate(self, work: WorkingImage, p: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """`evaluate`, and the normalised image j it analysed."""
        j = self.normaliser.vector(work.image, self.projection.vertices(p, work))
        return (*self._analyse(j), j)

    def error(self, work: WorkingImage, p: np.ndarray) -> float:
        return self.evaluate(work, p)[0]

    def run(self, work: WorkingImage, p0, max_iterations: int | None = None) -> SearchResult:
        """Sec. IV.C from p0 on `work`."""
        t0 = time.perf_counter()
        cap = self.max_iterations if max_iterations is None else int(max_iterations)
        p = np.asarray(p0, float).copy()
        e, dp, j = self._evaluate(work, p)
        res = SearchResult(p, e, 0, [e], [p.copy()], 1)
        converged = False
        while res.iterations < cap:
            res.iterations += 1
            for frac in STEP_FRACTIONS:                      # Eq. (13), k = 1, 2, 3
                pk = p + frac * dp
                if self.bounds is not None:
                    pk = np.clip(pk, *self.bounds)
                ek, dpk, jk = self._evaluate(work, pk)
                res.evaluations += 1
                if ek < e:                                   # Eq. (14)-(15)
                    gain = e - ek
                    p, e, dp, j = pk, ek, dpk, jk
                    res.errors_per_iter.append(e)
                    res.params_per_iter.append(p.copy())
                    break
            else:
                converged = True                             # e_k >= e for k = 1, 2, 3
                break
            if gain <= self.tolerance * (e + gain):          # the step bought (relatively) nothing
                converged = True
                break
        res.params, res.error, res.converged, res.texture = p, e, converged, j
        res.seconds = time.perf_counter() - t0
        return res
