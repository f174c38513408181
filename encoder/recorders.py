"""What `encoder send` keeps for measurements (ARCHITECTURE.md's hooks): `--record`, a parameter file of the
frames sent with their figures, and `--save-source`, the source image of each sent frame (no paper section).
"""
from __future__ import annotations

import json
import os

import numpy as np

from common.param_file import ParamFileError, ParamTrack
from common.projection import FaceShape
from encoder.codec import Encoder, FrameReport

# per-frame columns of the record beside the parameters, with their dtypes
COLUMNS = {"source_index": np.int64, "capture_ns": np.int64, "coded_bytes": np.int64, "wire_bytes": np.int64,
           "psnr_db": float, "ssim": float, "energy": float, "analysis_ms": float, "total_ms": float,
           "iterations": np.int64, "error": float, "flags": np.int64, "intra": bool, "verdict": str,
           "encode_ms": float, "stats_bytes": np.int64, "frame_psnr_db": float,
           "refreshes_after_bytes": np.int64}


class SendRecord:
    """`--record FILE`: the dequantised parameters of every frame sent (NaN rows where the face was lost),
    their vertices, `seq` (never wrapped) and `source_index`, the analysis-by-synthesis residual, timings and
    bytes of each, and the session's one-time bytes; written by `save` at the end."""

    def __init__(self):
        self.seq: list[int] = []
        self.params: list[np.ndarray | None] = []
        self.appearance: list[np.ndarray | None] = []
        self.scene_motion: list[np.ndarray | None] = []
        self.rows: dict[str, list] = {k: [] for k in COLUMNS}

    def add(self, report: FrameReport) -> None:
        """One analysed frame (its figures only: the record keeps no image)."""
        self.seq.append(report.seq)
        self.params.append(report.params)
        self.appearance.append(report.appearance)
        self.scene_motion.append(report.scene_motion)
        for k, v in (("source_index", report.source_index), ("capture_ns", report.capture_ns),
                     ("coded_bytes", report.coded_bytes), ("wire_bytes", report.wire_bytes),
                     ("psnr_db", report.psnr_db), ("ssim", report.ssim), ("energy", report.energy),
                     ("analysis_ms", report.analysis_ms), ("total_ms", report.total_ms),
                     ("iterations", report.iterations), ("error", report.error), ("flags", report.lost | report.reinitialised << 1 | report.refreshed << 2
                                                     | report.scene_refreshed << 3),
                     ("intra", report.intra), ("verdict", report.verdict.value), ("encode_ms", report.published_ms), ("stats_bytes", report.stats_bytes),
                     ("frame_psnr_db", report.frame_psnr_db), ("refreshes_after_bytes", report.refresh_bytes)):
            self.rows[k].append(v)

    def save(self, path, encoder: Encoder, totals: SentTotals | None = None) -> None:
        info = encoder.info
        shape = FaceShape(au_names=info.au_names, su_names=info.shape_names, sigma=info.shape)
        w, h = info.image_size
        nan = np.full(info.n_params, np.nan)
        params = np.array([nan if p is None else p for p in self.params], float).reshape(-1, info.n_params)
        verts = np.array([shape.project(p, w, h) if np.all(np.isfinite(p)) else np.full((113, 2), np.nan)
                          for p in params]).reshape(-1, 113, 2)
        extra = {"seq": np.array(self.seq, np.int64), "lost": ~np.all(np.isfinite(params), axis=1)}
        extra.update({k: np.array(v, COLUMNS[k]) for k, v in self.rows.items()})
        extra["refresh_seq"] = np.array(encoder.refreshes, np.int64)
        extra["info_bytes"] = np.int64(encoder.setup_bytes["info"])
        extra["texture_bytes"] = np.int64(encoder.setup_bytes["texture"])
        extra["refresh_bytes"] = np.int64(encoder.refresh_bytes)
        extra["scene_bytes"] = np.int64(encoder.setup_bytes["scene"])
        extra["scene_refresh_seq"] = np.array(encoder.scene_refreshes, np.int64)
        extra["scene_refresh_bytes"] = np.int64(encoder.scene_refresh_bytes)
        extra["epoch"] = np.int64(info.epoch)
        if info.appearance_modes:
            none = np.full(info.appearance_modes, np.nan)
            extra["appearance"] = np.array([none if a is None else a for a in self.appearance], float).reshape(
                -1, info.appearance_modes)           # each frame's appearance coefficients sent
        if info.scene_motion:
            none = np.full((2, 2), np.nan)
            extra["scene_motion"] = np.array([none if m is None else m for m in self.scene_motion],
                                             float).reshape(-1, 2, 2)   # each frame's (head ring, outer ring) shift
        extra["appearance_seq"] = np.array(encoder.appearance_sent, np.int64)
        extra["appearance_message_bytes"] = np.array(encoder.appearance_sizes, np.int64)
        extra["appearance_bytes"] = np.int64(encoder.appearance_bytes)
        if encoder.appearance_choice is not None:
            c = encoder.appearance_choice
            extra["appearance_choice"] = np.array(json.dumps({**c.as_dict(),
                                                              "candidates": [list(x) for x in c.candidates]}))
        extra["appearance_learnings"] = np.array(json.dumps([x.as_dict() for x in encoder.appearance_learnings]))
        extra["frame_loop_cpus"] = np.array(sorted(os.sched_getaffinity(0)), np.int64)   # the calling (loop's) thread
        if totals is not None:
            extra["schedule_behind_s"] = np.array(totals.behind_s, float)     # each restart of a file's schedule
        if encoder.quality_loop is not None:
            extra["quality_loop"] = np.array(json.dumps(encoder.quality_loop.as_dict()))
        if encoder.scene_watch is not None:
            extra["scene_watch"] = np.array(json.dumps(encoder.scene_watch.as_dict()))
        track = ParamTrack(list(info.names), params, list(info.shape_names), np.asarray(info.shape, float), verts,
                           (w, h), info.fps, extra)
        track.save(path)


class SentTotals:
    """The running totals of a send: frames, bytes, capture span, time per frame (the summary line)."""

    def __init__(self):
        self.frames = self.coded_bytes = self.wire_bytes = 0
        self.first_capture = self.last_capture = None
        self.ms_sum = 0.0
        self.behind_s: list[float] = []   # a paced file's schedule restarts: how far behind it the loop was each time

    def add(self, report: FrameReport) -> None:
        self.frames += 1
        self.coded_bytes += report.coded_bytes
        self.wire_bytes += report.wire_bytes
        self.ms_sum += report.published_ms
        t = report.capture_ns * 1e-9
        self.first_capture = t if self.first_capture is None else self.first_capture
        self.last_capture = t

    def summary(self, encoder: Encoder) -> str:
        n = self.frames
        duration = (self.last_capture - self.first_capture) * n / (n - 1) if n > 1 else 0.0
        rate = (lambda b: 8.0 * b / duration) if duration > 0 else (lambda b: 0.0)
        text = (f"sent {n} frames in {duration:.1f} s: {rate(self.coded_bytes):.0f} bit/s coded parameters "
                f"({rate(self.wire_bytes):.0f} bit/s on the wire), {self.ms_sum / max(1, n):.2f} ms per frame (mean)")
        if encoder.refreshes:
            text += (f", {len(encoder.refreshes)} texture refreshes ({encoder.refresh_bytes} bytes, "
                     f"{rate(encoder.refresh_bytes):.0f} bit/s)")
        if encoder.appearance is not None:
            m = encoder.appearance.model
            text += (f", an appearance model of {m.n_modes} modes at {m.size[0]}x{m.size[1]} ({encoder.appearance_bytes}"
                     f" bytes)")
        if self.behind_s:
            n = len(self.behind_s)
            text += (f", the file's schedule restarted {n} time{'s' * (n != 1)} ({sum(self.behind_s):.2f} s behind "
                     f"it in all: no frame's latency counts that time)")
        if encoder.scene_refreshes:
            text += (f", {len(encoder.scene_refreshes)} new scenes ({encoder.scene_refresh_bytes} bytes, "
                     f"{rate(encoder.scene_refresh_bytes):.0f} bit/s)")
        loop = encoder.quality_loop
        if loop is not None and loop.reinitialisations:
            text += f", {loop.reinitialisations} re-initialisations asked by the analysis"
        return text


class SourceRecorder:
    """`--save-source FILE`: each sent frame's source image appended as RGB bytes (H x W x 3 uint8, the
    record's row order; black where a frame had no image), e.g. a camera's frames to compare later."""

    def __init__(self, path: str, frame_size):
        try:
            self._fh = open(path, "wb")
        except OSError as e:
            raise ParamFileError(f"cannot write {path}: {e.strerror}") from None
        self._blank = np.zeros((int(frame_size[1]), int(frame_size[0]), 3), np.uint8)

    def write(self, image) -> None:
        image = self._blank if image is None else image
        self._fh.write(np.ascontiguousarray(image, np.uint8).data)

    def close(self) -> None:
        self._fh.close()
