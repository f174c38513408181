"""The person-specific statistical texture model x = x-bar + X xi and its analysis-synthesis.

Paper Sec. IV.A (Eq. 1) and V.A (training: mirrored textures, DC removed, unit norm, PCA), Sec. IV.C
(Eq. 8-11: xi = X^T (j - x-bar), x = x-bar + X X^T (j - x-bar), r = j - x, e = |r|^2).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_MODES = 10
MODE_CHOICES = (5, 10, 20)


def photometric_normalise(j: np.ndarray) -> np.ndarray:
    """Sec. V.A: remove the DC level (the mean over all elements) and set the norm to one, row-wise for a
    (N, L) stack. A flat vector (nothing left after the DC) becomes all zeros."""
    j = np.asarray(j, np.float64)
    d = j - j.mean(axis=-1, keepdims=True)
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    return np.divide(d, n, out=np.zeros_like(d), where=n > 1e-12)


def mirror_permutation(normaliser) -> np.ndarray:
    """Index array m with `vec[m]` = the vector of the left-right flipped standard-space image (Sec. V.A's
    mirroring). Works on the normaliser's own vector layout via `image_from_vector`; the flip axis is the
    one that best maps the mask onto itself (the standard shape is symmetric). Pixels whose mirror falls
    outside the mask keep their own value."""
    mask = np.asarray(normaliser.mask, bool)
    h, w = mask.shape
    n = int(normaliser.vector_length)
    idx = np.asarray(normaliser.image_from_vector(np.arange(n, dtype=np.float32)), np.float64)
    if idx.ndim == 2:
        idx = idx[:, :, None]
    # flip axis x -> c - x with the best overlap of the mask and its mirror
    best_c, best = w - 1, -1
    for c in range(w - 3, w + 2):
        xs = c - np.arange(w)
        ok = (xs >= 0) & (xs < w)
        flipped = np.zeros_like(mask)
        flipped[:, ok] = mask[:, xs[ok]]
        overlap = int((flipped & mask).sum())
        if overlap > best:
            best_c, best = c, overlap
    perm = np.arange(n)
    ys, xs = np.nonzero(mask)
    mx = best_c - xs
    inside = (mx >= 0) & (mx < w)
    inside[inside] &= mask[ys[inside], mx[inside]]
    for c in range(idx.shape[2]):
        own = np.rint(idx[ys, xs, c]).astype(np.int64)
        mirrored = own.copy()
        mirrored[inside] = np.rint(idx[ys[inside], mx[inside], c]).astype(np.int64)
        valid = (own >= 0) & (own < n)
        perm[own[valid]] = mirrored[valid]
    return perm


@dataclass
class TextureModel:
    """x-bar (L,) and the orthonormal texture modes X, stored as rows (n_modes, L) (Eq. 1)."""

    mean: np.ndarray
    modes: np.ndarray
    variances: np.ndarray          # PCA eigenvalues of the kept modes
    n_training: int                # textures used (mirrors included)

    @property
    def n_modes(self) -> int:
        return len(self.modes)

    @property
    def vector_length(self) -> int:
        return len(self.mean)

    @classmethod
    def train(cls, textures: np.ndarray, n_modes: int = DEFAULT_MODES, mirror: np.ndarray | None = None
              ) -> "TextureModel":
        """Sec. V.A: `textures` (N, L) normalised images j of the enrolment frames at their fits. Each is
        mirrored (when `mirror` is given, see mirror_permutation), DC-removed and set to unit norm; a PCA
        gives x-bar and up to `n_modes` modes (fewer when the set has lower rank)."""
        t = np.atleast_2d(np.asarray(textures, np.float64))
        if mirror is not None:
            t = np.concatenate([t, t[:, mirror]])
        t = photometric_normalise(t)
        mean = t.mean(0)
        centred = t - mean
        # PCA through the small (N, N) Gram matrix: N textures << L values
        evals, evecs = np.linalg.eigh(centred @ centred.T)
        order = np.argsort(evals)[::-1]
        evals, evecs = np.clip(evals[order], 0.0, None), evecs[:, order]
        s_ = np.sqrt(evals)
        keep = int(min(n_modes, np.sum(s_ > 1e-6 * max(1.0, s_[0] if len(s_) else 1.0))))
        modes = (evecs[:, :keep].T @ centred) / s_[:keep, None]
        modes /= np.linalg.norm(modes, axis=1, keepdims=True)
        var = evals[:keep] / max(1, len(t) - 1)
        return cls(mean, modes, var, len(t))

    # ---- Eq. (8)-(11), the plain way (the search uses the fused form in encoder.aam) ----------------
    def analyse(self, j: np.ndarray) -> np.ndarray:
        """Eq. (8): xi = X^T (j - x-bar), with j normalised like the training set."""
        return self.modes @ (photometric_normalise(j) - self.mean)

    def synthesise(self, xi: np.ndarray) -> np.ndarray:
        """Eq. (1): x = x-bar + X xi."""
        return self.mean + np.asarray(xi) @ self.modes

    def residual(self, j: np.ndarray) -> tuple[np.ndarray, float]:
        """Eq. (9)-(11): r = j - (x-bar + X X^T (j - x-bar)) and e = |r|^2, for normalised j."""
        jn = photometric_normalise(j)
        x = self.synthesise(self.modes @ (jn - self.mean))
        r = jn - x
        return r, float(r @ r)
