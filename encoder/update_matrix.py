"""The update matrix U = -G^+ learnt from perturbed fits of the enrolment frames.

Paper App. A, Eq. (23)-(26), with Sec. V.A's design values h = 0.01, K = 40 and translation steps
h (1 + scale); Eq. (16) counts the residual images: K/2 * Np * Ni.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numba import njit

DEFAULT_STEP = 0.01      # h (Sec. IV.D)
DEFAULT_STEPS = 40       # K


def parameter_steps(p: np.ndarray, h: float = DEFAULT_STEP) -> np.ndarray:
    """h for every parameter of p' at a fit: h for rotations, scale and AUs, h (1 + scale) for tx, ty
    (Sec. V.A: translation relative to the size of the model)."""
    steps = np.full(len(p), float(h))
    steps[4:6] = h * (1.0 + p[3])
    return steps


@njit(cache=True, nogil=True)
def _add_differences(J, delta, G) -> None:
    """Eq. (25) for one frame, accumulated into G (L, Np): for parameter j and step k, rows 2 (j K/2 + k) and
    the next of J (the normalised images at p + k h_j q_j and p - k h_j q_j) are photometrically normalised
    (Sec. V.A: DC removed, unit norm; a flat image is all zeros), and their difference over 2 k h_j, averaged
    over k, is added to column j. In float64, one pass per row pair, no temporaries."""
    n_p, half = delta.shape
    length = J.shape[1]
    for j in range(n_p):
        for k in range(half):
            a, b = J[2 * (j * half + k)], J[2 * (j * half + k) + 1]
            sa = sb = qa = qb = 0.0
            for c in range(length):
                xa, xb = np.float64(a[c]), np.float64(b[c])
                sa += xa
                sb += xb
                qa += xa * xa
                qb += xb * xb
            ma, mb = sa / length, sb / length
            na, nb = math.sqrt(max(qa - sa * ma, 0.0)), math.sqrt(max(qb - sb * mb, 0.0))
            ia = 1.0 / na if na > 1e-12 else 0.0
            ib = 1.0 / nb if nb > 1e-12 else 0.0
            w = 1.0 / (2.0 * delta[j, k] * half)
            for c in range(length):
                G[c, j] += ((np.float64(a[c]) - ma) * ia - (np.float64(b[c]) - mb) * ib) * w


def project_out_modes(texture, vectors: np.ndarray) -> np.ndarray:
    """(I - X X^T) applied to each row: the linear part of Eq. (9)-(10), r = (I - X X^T)(j' - x-bar)."""
    return vectors - (vectors @ texture.modes.T) @ texture.modes


@dataclass
class UpdateMatrix:
    """G (L, Np), the averaged residual gradient of Eq. (26), and U = -G^+ (Np, L) of Eq. (23)."""

    G: np.ndarray
    U: np.ndarray
    h: float
    K: int
    n_frames: int
    seconds: float            # training time

    @property
    def n_params(self) -> int:
        return self.U.shape[0]

    @property
    def n_residuals(self) -> int:
        """Eq. (16): K/2 * Np * Ni perturbations (each a +/- pair here)."""
        return self.K // 2 * self.n_params * self.n_frames

    @classmethod
    def train(cls, projection, normaliser, texture, works, params, h: float = DEFAULT_STEP,
              K: int = DEFAULT_STEPS) -> "UpdateMatrix":
        """App. A: for each enrolment frame n (working image `works[n]`, fit `params[n]`) and parameter
        j, perturb p_n by +-k h_j q_j, k = 1..K/2, take the residuals (Eq. 10) and average the central
        differences. Eq. (26) as printed divides every difference by 2h; each term here is divided by its
        own 2 k h_j, so each is a derivative estimate like Eq. (25) and G is their mean. All perturbed
        vertex sets of a frame are projected in one batch; the normaliser is reused. Since
        r = (I - X X^T)(j' - x-bar) is linear in the normalised image j', the differences of the j' are
        averaged first and (I - X X^T) is applied once to the mean, which gives the same G."""
        t0 = time.perf_counter()
        params = [np.asarray(p, float) for p in params]
        n_p = len(params[0])
        half = max(1, int(K) // 2)
        ks = np.arange(1, half + 1, dtype=float)
        G = np.zeros((texture.vector_length, n_p))
        for work, p in zip(works, params):
            steps = parameter_steps(p, h)
            # (Np, K/2, 2) perturbed parameter vectors: + then - for every j and k
            delta = np.einsum("j,k,s->jks", steps, ks, np.array([1.0, -1.0]))
            P = np.repeat(p[None], n_p * half * 2, 0).reshape(n_p, half, 2, n_p)
            P[np.arange(n_p), :, :, np.arange(n_p)] += delta
            verts = projection.vertices(P.reshape(-1, n_p), work)
            J = normaliser.vectors(work.image, verts)
            _add_differences(J, np.ascontiguousarray(delta[:, :, 0]), G)       # Eq. (25), j' of Sec. V.A
        G = project_out_modes(texture, (G / len(params)).T).T                     # Eq. (26)
        U = -np.linalg.pinv(G)                                                   # Eq. (23)
        return cls(G, U, float(h), int(K), len(params), time.perf_counter() - t0)
