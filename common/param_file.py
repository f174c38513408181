"""Parameter files (`.npz`) in the contract layout of ARCHITECTURE.md: truth from `demo synth`, estimates
from `encoder track`. One reader and one writer for every program.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from common.errors import InputError
from common.params import GLOBAL_NAMES

TRACKER_KEYS = ("iterations", "error", "lost", "ms")


class ParamFileError(InputError):
    """A parameter file is missing, unreadable or not in the contract layout."""


@dataclass
class ParamTrack:
    """N frames of parameters: `params[i]` is p' (Eq. 6) over `names`; `shape` is sigma over `shape_names`."""

    names: list[str]
    params: np.ndarray            # (N, P)
    shape_names: list[str]
    shape: np.ndarray             # (S,)
    vertices: np.ndarray          # (N, 113, 2) pixels
    image_size: tuple[int, int]   # W, H
    fps: float
    tracker: dict = field(default_factory=dict)  # iterations, error, lost, ms: (N,) each, tracker files only

    @property
    def au_names(self) -> list[str]:
        return self.names[6:]

    def __len__(self):
        return len(self.params)

    def save(self, path: str | os.PathLike) -> None:
        n = len(self.params)
        if self.params.shape != (n, len(self.names)) or self.vertices.shape != (n, 113, 2):
            raise ParamFileError(f"inconsistent track: params {self.params.shape}, vertices {self.vertices.shape}")
        extra = {k: np.asarray(v) for k, v in self.tracker.items()}
        try:
            with open(path, "wb") as fh:
                np.savez(fh, names=np.array(self.names, dtype=str), params=np.asarray(self.params, float),
                         shape_names=np.array(self.shape_names, dtype=str), shape=np.asarray(self.shape, float),
                         vertices=np.asarray(self.vertices, float),
                         image_size=np.array(self.image_size, dtype=np.int64), fps=np.float64(self.fps), **extra)
        except OSError as e:
            raise ParamFileError(f"cannot write {path}: {e.strerror}") from None


def load_track(path: str | os.PathLike) -> ParamTrack:
    """Read a parameter file; raises ParamFileError with the reason."""
    try:
        z = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise ParamFileError(f"no such parameter file: {path}") from None
    except (OSError, ValueError) as e:
        raise ParamFileError(f"cannot read parameter file {path}: {e}") from None
    with z:
        need = ("names", "params", "shape_names", "shape", "vertices", "image_size", "fps")
        missing = [k for k in need if k not in z.files]
        if missing:
            raise ParamFileError(f"{path} is not a parameter file: lacks {', '.join(missing)}")
        names = [str(x) for x in z["names"]]
        if tuple(names[:6]) != GLOBAL_NAMES:
            raise ParamFileError(f"{path}: names start {names[:6]}, expected {list(GLOBAL_NAMES)}")
        params = np.asarray(z["params"], float)
        if params.ndim != 2 or params.shape[1] != len(names) or len(params) == 0:
            raise ParamFileError(f"{path}: params of shape {params.shape} for {len(names)} names")
        return ParamTrack(names, params, [str(x) for x in z["shape_names"]], np.asarray(z["shape"], float),
                          np.asarray(z["vertices"], float), tuple(int(x) for x in z["image_size"]),
                          float(z["fps"]), {k: np.asarray(z[k]) for k in TRACKER_KEYS if k in z.files})
