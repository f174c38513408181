"""What the encoder gives back per call and per frame (encoder.codec): the packets to publish in order and each
coded frame's figures - what was sent, the tracker's view, the analysis-by-synthesis residual (paper Sec. II.A),
timings and bytes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from encoder.analysis_by_synthesis import SynthesisResidual, Verdict
from protocol.messages import Packet


@dataclass
class FrameReport:
    """One coded frame: what was sent, what the tracker said, the analysis-by-synthesis residual, timings."""

    seq: int
    source_index: int
    capture_ns: int
    params: np.ndarray | None            # dequantised p' sent (what the decoder draws); None: face lost
    intra: bool
    coded_bytes: int                     # entropy-coded stream of the frames message this frame closed (else 0)
    wire_bytes: int                      # ... the whole frames message
    lost: bool
    reinitialised: bool                  # the tracker re-initialised from the detector on this frame
    iterations: int
    error: float                         # the tracker's residual e (Eq. 11)
    coded_ms: float                      # encode() called -> the frame message ready (tracking and coding)
    published_ms: float = 0.0            # encode() called -> analyse() called (the caller published in between)
    residual: SynthesisResidual | None = None   # the analysis-by-synthesis (None: not measured)
    analysis_ms: float = 0.0
    total_ms: float = 0.0                # encode() called -> analyse() done
    verdict: Verdict = Verdict.OK
    refreshed: bool = False              # a texture refresh went out after this frame
    frame_psnr_db: float = math.nan      # the whole frame's analysis-by-synthesis PSNR (NaN: not checked)
    scene_refreshed: bool = False        # a new scene went out after this frame
    refresh_bytes: int = 0               # bytes of the texture, scene and appearance messages that went out after it
    stats_bytes: int = 0                 # the encoder's report: the bytes it added to the frames message this
    #                                      frame closed, or those of a stats message of its own after it
    relit: bool = False                  # the tracker learnt its texture modes again under a new light here
    appearance: np.ndarray | None = None     # the appearance coefficients sent (dequantised; None: none declared)
    scene_motion: np.ndarray | None = None   # the scene motion sent, (2, 2) pixels (None: none declared)
    image: np.ndarray | None = field(default=None, repr=False)   # the source frame (a reference, not a copy)
    _t0: float = field(default=0.0, repr=False)

    @property
    def psnr_db(self) -> float:
        return self.residual.psnr_db if self.residual is not None else 0.0

    @property
    def ssim(self) -> float:
        return self.residual.ssim if self.residual is not None else 0.0

    @property
    def energy(self) -> float:
        """The residual energy of the analysis, or the tracker's e standing in for it when not measured."""
        if self.residual is not None:
            return self.residual.energy
        return max(0.0, self.error) if math.isfinite(self.error) else 0.0


@dataclass
class EncoderOutput:
    """What one call gives, to publish in this order: the session's setup (info, scene, texture) when this call
    started the session, then the other packets (frames, stats, texture and scene refreshes); and the reports
    of the frames coded."""

    setup: list[Packet] = field(default_factory=list)
    packets: list[Packet] = field(default_factory=list)
    frames: list[FrameReport] = field(default_factory=list)

    @property
    def session_started(self) -> bool:
        return bool(self.setup)

    @property
    def all_packets(self) -> list[Packet]:
        return self.setup + self.packets
