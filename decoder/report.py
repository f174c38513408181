"""The decoder's measurements and its `--report` JSON: frames received/lost, frame rate, bit rate, latency
capture -> rendered, transport time, decoder milliseconds per frame (ARCHITECTURE.md report keys).
"""
from __future__ import annotations

import json
import math
import os

import numpy as np

from common.errors import InputError


class ReportError(InputError):
    """A report that cannot be written."""


def percentiles(values, qs=(50, 95, 99)) -> dict:
    """{'p50':..,'p95':..,'p99':..,'max':..} of `values` (0.0 each when empty: the JSON stays finite)."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    out = {f"p{q}": (float(np.percentile(v, q)) if v.size else 0.0) for q in qs}
    out["max"] = float(v.max()) if v.size else 0.0
    return out


class DecoderReport:
    """Accumulates per-frame measurements of one decoder run (all epochs together)."""

    def __init__(self):
        self.frames_received = 0          # frames in valid frames messages of a known epoch
        self.messages_received = 0        # frames messages (one per frame, or per bundle)
        self.frames_rendered = 0
        self.frames_frozen = 0            # rendered with the last good face (gap before an intra, face lost)
        self.frames_face_lost = 0
        self.frames_waiting_intra = 0     # received before the first decodable frame of an epoch (late join)
        self.frames_drawn_before_texture = 0   # held TEXTURE_WAIT_S for the epoch's texture, then drawn without it
        self.scenes = 0                   # scene images received (the first of each epoch and its refreshes)
        self.scenes_waiting = 0           # scenes that came before a scene they are predicted from (asked again)
        self.setup_missing = 0            # scenes or appearance models the encoder announced that had not come (asked)
        self.coded_bytes = 0              # entropy-coded parameters only (`bitrate_bps`)
        self.wire_bytes = 0               # whole frame messages (`wire_bitrate_bps`), but for ...
        self.report_bytes = 0             # ... the encoder's reports they carry (`carried_report`)
        self.setup_bytes = 0              # info + texture messages accepted
        self.latency_ms: list[float] = []     # capture -> frame rendered, steady state (see `rendered`)
        self.startup_ms: float | None = None  # the first frame's capture -> rendered (its start-up delay)
        self.frames_startup = 0               # frames captured before the first one was rendered
        self.transport_ms: list[float] = []   # encoder put -> sample here (Zenoh timestamp)
        self.decode_ms: list[float] = []      # message in -> frame rendered, in this process
        self.first_capture: float | None = None
        self.last_capture: float | None = None
        self.epochs = 0
        self.stats_received = 0
        self.encoder_psnr: list[tuple[float, float, int]] = []   # the encoder's predicted PSNR of what we draw
        #                                                          (Fig. 1): (mean, min, frames) per report
        self.encoder_left = 0
        self.rejected: dict[str, int] = {}
        self.first_rendered_intra: bool | None = None   # whether the first frame drawn with a face was intra
        self._first_rendered: float | None = None

    def encoder_stats(self, msg) -> None:
        """A stats message of the followed encoder: its analysis-by-synthesis PSNR over the frames it covers."""
        self.stats_received += 1
        if msg.measured:
            self.encoder_psnr.append((float(msg.psnr_mean_db), float(msg.psnr_min_db), int(msg.measured)))

    def reject(self, reason: str) -> None:
        key = reason.split(":")[0][:60]
        self.rejected[key] = self.rejected.get(key, 0) + 1

    def carried_report(self, nbytes: int) -> None:
        """A frames message counted by `message` carried the encoder's report in `nbytes` of its stream: those
        count as the report's, not the parameters' or the message's (as the encoder counts them)."""
        self.coded_bytes -= nbytes
        self.wire_bytes -= nbytes
        self.report_bytes += nbytes

    def message(self, frames: int, coded: int, wire: int, transport_ms: float | None) -> None:
        """A frames message of the followed epoch arrived: `frames` frames, its coded and total bytes."""
        self.frames_received += frames
        self.messages_received += 1
        self.coded_bytes += coded
        self.wire_bytes += wire
        if transport_ms is not None:
            self.transport_ms.append(transport_ms)

    def captured(self, capture: float) -> None:
        """A decoded frame's capture time (Unix seconds): the span of the session's frames."""
        self.first_capture = capture if self.first_capture is None else min(self.first_capture, capture)
        self.last_capture = capture if self.last_capture is None else max(self.last_capture, capture)

    def rendered(self, latency_ms: float, decode_ms: float, frozen: bool, capture: float | None = None,
                 at: float | None = None) -> None:
        """A frame drawn `latency_ms` after its capture. The first one's latency is the start-up delay; the
        steady state is the frames captured after it was drawn (`capture`, `at`: Unix seconds), the others
        having waited at the encoder for the session to start."""
        self.frames_rendered += 1
        self.frames_frozen += int(frozen)
        self.decode_ms.append(decode_ms)
        if self.startup_ms is None:
            self.startup_ms, self._first_rendered = float(latency_ms), at
        if capture is None or self._first_rendered is None or capture >= self._first_rendered:
            self.latency_ms.append(latency_ms)
        else:
            self.frames_startup += 1

    def as_dict(self, frames_lost: int, frames_late: int = 0, fps_nominal: float | None = None) -> dict:
        n = self.frames_received
        # capture times are known only of frames placed and decoded: none when every one waited for an intra frame
        span = (self.last_capture - self.first_capture) if n > 1 and self.first_capture is not None else 0.0
        fps = (n - 1) / span if span > 0 else (fps_nominal or 0.0)
        duration = n / fps if fps > 0 else 0.0     # n frames cover n frame periods of capture time
        finite = lambda x: float(x) if math.isfinite(x) else 0.0
        return {
            "frames_received": n,
            "frames_lost": int(frames_lost),
            "frames_late": int(frames_late),
            "frames_rendered": self.frames_rendered,
            "frames_frozen": self.frames_frozen,
            "frames_face_lost": self.frames_face_lost,
            "frames_waiting_intra": self.frames_waiting_intra,
            "frames_drawn_before_texture": self.frames_drawn_before_texture,
            "scenes": self.scenes,
            "scenes_waiting": self.scenes_waiting,
            "setup_missing": self.setup_missing,
            "fps": finite(fps),
            "bitrate_bps": finite(8.0 * self.coded_bytes / duration) if duration > 0 else 0.0,
            "wire_bitrate_bps": finite(8.0 * self.wire_bytes / duration) if duration > 0 else 0.0,
            "setup_bytes": self.setup_bytes,
            "latency_ms": percentiles(self.latency_ms),
            "startup_ms": finite(self.startup_ms) if self.startup_ms is not None else 0.0,
            "frames_startup": self.frames_startup,
            "transport_ms": percentiles(self.transport_ms),
            "decoder_ms_per_frame": {k: v for k, v in percentiles(self.decode_ms).items() if k in ("p50", "p99")},
            "stats_received": self.stats_received,
            "report_bytes": self.report_bytes,     # the encoder's reports in the frames messages
            "encoder_residual_psnr_db": self._encoder_psnr(),
            "epochs": self.epochs,
            "encoder_left": self.encoder_left,
            "rejected": dict(self.rejected),
            "first_rendered_intra": self.first_rendered_intra,
            "messages_received": self.messages_received,
        }


    def _encoder_psnr(self) -> dict:
        if not self.encoder_psnr:
            return {"mean": 0.0, "min": 0.0}
        means, mins, n = (np.array(x, float) for x in zip(*self.encoder_psnr))
        return {"mean": float(np.sum(means * n) / np.sum(n)), "min": float(np.min(mins))}


def write_report(path: str, report: dict) -> None:
    tmp = f"{path}.tmp"
    try:
        with open(tmp, "w") as fh:
            json.dump(report, fh, indent=2, sort_keys=True)
            fh.write("\n")
        os.replace(tmp, path)
    except OSError as e:
        raise ReportError(f"cannot write report {path}: {e.strerror}") from None
