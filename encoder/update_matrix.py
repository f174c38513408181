"""The update matrix U = -G^+ learnt from perturbed fits of the enrolment frames.

Paper App. A, Eq. (23)-(26), with Sec. V.A's design values h = 0.01, K = 40 and translation steps
h (1 + scale); Eq. (16) counts the residual images: K/2 * Np * Ni.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from encoder.texture_model import photometric_normalise

DEFAULT_STEP = 0.01      # h (Sec. IV.D)
DEFAULT_STEPS = 40       # K


def parameter_steps(p: np.ndarray, h: float = DEFAULT_STEP) -> np.ndarray:
    """h for every parameter of p' at a fit: h for rotations, scale and AUs, h (1 + scale) for tx, ty
    (Sec. V.A: translation relative to the size of the model)."""
    steps = np.full(len(p), float(h))
    steps[4:6] = h * (1.0 + p[3])
    return steps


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
            J = np.stack([normaliser.vector(work.image, v) for v in verts])
            Jn = photometric_normalise(J).reshape(n_p, half, 2, -1)               # j' (Sec. V.A)
            diff = (Jn[:, :, 0] - Jn[:, :, 1]) / (2.0 * delta[:, :, 0, None])   # Eq. (25) per k
            G += diff.mean(1).T
        G = project_out_modes(texture, (G / len(params)).T).T                     # Eq. (26)
        U = -np.linalg.pinv(G)                                                   # Eq. (23)
        return cls(G, U, float(h), int(K), len(params), time.perf_counter() - t0)
