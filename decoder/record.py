"""`decoder --record FILE`: a parameter file of what was rendered (ARCHITECTURE.md's measurement hook), with
`seq` (never wrapped), `frozen`, latency and decoder time per row (no paper section).
"""
from __future__ import annotations

import numpy as np

from common.param_file import ParamTrack
from common.projection import FaceShape
from decoder.codec import RenderedFrame
from protocol.messages import InfoMessage


class DecodeRecord:
    """The rendered frames' parameters and timings, kept for the epoch followed last."""

    def __init__(self):
        self.rows: list[tuple] = []       # (seq, epoch, params, frozen, latency ms, decoder ms)

    def add(self, shown: RenderedFrame) -> None:
        f = shown.frame
        params = None if f.params is None else f.params.copy()     # None: no face seen yet (a NaN row)
        self.rows.append((f.seq, f.epoch, params, f.frozen, shown.latency_ms, shown.decoder_ms))

    def save(self, path, info: InfoMessage) -> None:
        shape = FaceShape(au_names=info.au_names, su_names=info.shape_names, sigma=info.shape)
        w, h = info.image_size
        rows = [r for r in self.rows if r[1] == info.epoch]     # the last epoch (its parameter names)
        nan = np.full(info.n_params, np.nan)
        params = np.array([nan if r[2] is None else r[2] for r in rows], float).reshape(-1, info.n_params)
        verts = np.array([shape.project(p, w, h) if np.all(np.isfinite(p)) else np.full((113, 2), np.nan)
                          for p in params]).reshape(-1, 113, 2)
        ParamTrack(list(info.names), params, list(info.shape_names), np.asarray(info.shape, float), verts, (w, h),
                   info.fps, {"seq": np.array([r[0] for r in rows], np.int64),
                              "frozen": np.array([r[3] for r in rows], bool),
                              "latency_ms": np.array([r[4] for r in rows], float),
                              "decoder_ms": np.array([r[5] for r in rows], float)}).save(path)
