"""The parameter vector of the model, Eq. (4) and (6): global pose plus animation parameters alpha.

`p' = [rx, ry, rz, scale, tx, ty, alpha...]`: radians, `(1 + scale)` multiplies, translation in model
units (ARCHITECTURE.md conventions). Shape parameters sigma are fixed per person (Eq. 5) and travel apart.
"""
from __future__ import annotations

import numpy as np

GLOBAL_NAMES = ("rx", "ry", "rz", "scale", "tx", "ty")
# The six animation units of the paper (Sec. V.A): the tracker's default set, Np = 12.
PAPER_AUS = ("jaw_drop", "lip_stretcher", "lip_corner_depressor", "upper_lip_raiser", "brow_lowerer",
             "outer_brow_raiser")
# What `encoder send` tracks and transmits by default: the paper's six and eye closure (issue 15 item 2), Np = 13.
# On franck's first 720 frames through the yardstick: face 28.04 -> 28.11 dB, p5 24.16 -> 24.44, whole frame
# 27.85 -> 28.01, for 33 bit/s more of coded parameters (protocol.quantiser's coarser step for it).
SENT_AUS = PAPER_AUS + ("eyes_closed",)


class FaceParams:
    """One frame's p' (Eq. 6) with named access: `p.rx`, `p["jaw_drop"]`, `p.alpha`, `p.vector()`."""

    __slots__ = ("au_names", "_v")

    def __init__(self, vector=None, au_names=PAPER_AUS):
        self.au_names = tuple(au_names)
        n = len(GLOBAL_NAMES) + len(self.au_names)
        self._v = np.zeros(n) if vector is None else np.array(vector, dtype=float).reshape(n)

    @classmethod
    def from_names(cls, names, vector) -> "FaceParams":
        """From a parameter-file row: `names` must start with the six global names."""
        names = [str(x) for x in names]
        if tuple(names[:6]) != GLOBAL_NAMES:
            raise ValueError(f"parameter names must start with {GLOBAL_NAMES}, got {names[:6]}")
        return cls(vector, names[6:])

    @property
    def names(self) -> tuple[str, ...]:
        return GLOBAL_NAMES + self.au_names

    def vector(self) -> np.ndarray:
        """Eq. (6) as a fresh float array."""
        return self._v.copy()

    @property
    def pose(self) -> np.ndarray:
        return self._v[:6].copy()

    @property
    def alpha(self) -> np.ndarray:
        return self._v[6:].copy()

    def __getitem__(self, name: str) -> float:
        return float(self._v[self._index(name)])

    def _index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no parameter {name!r} in {self.names}") from None

    def replace(self, **values) -> "FaceParams":
        v = self._v.copy()
        for k, x in values.items():
            v[self._index(k)] = x
        return FaceParams(v, self.au_names)

    def with_aus(self, au_names) -> "FaceParams":
        """The same face expressed over another AU list (missing AUs are zero, extra ones dropped)."""
        out = FaceParams(None, au_names)
        out._v[:6] = self._v[:6]
        for i, n in enumerate(out.au_names):
            if n in self.au_names:
                out._v[6 + i] = self._v[6 + self.au_names.index(n)]
        return out

    def __eq__(self, other):
        return (isinstance(other, FaceParams) and self.au_names == other.au_names
                and np.array_equal(self._v, other._v))

    def __repr__(self):
        body = ", ".join(f"{n}={x:.4g}" for n, x in zip(self.names, self._v))
        return f"FaceParams({body})"


def _angle(name):
    i = GLOBAL_NAMES.index(name)
    return property(lambda self: float(self._v[i]), doc=f"{name} (Eq. 4)")


for _n in GLOBAL_NAMES:
    setattr(FaceParams, _n, _angle(_n))
del _n
