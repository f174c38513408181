"""Analysis-by-synthesis (paper Sec. II.A, Fig. 1): the encoder's copy of the decoder.

Renders exactly what the decoder will show - dequantised parameters, the texture after its compression,
the common Renderer - and compares it with the source frame over the face mask (PSNR, SSIM, residual energy).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.projection import FaceShape
from common.quality import psnr, residual_energy, ssim
from common.renderer import Renderer


@dataclass(frozen=True)
class SynthesisResidual:
    """How far the decoder's picture of one frame is from the source, over the rendered face mask."""

    psnr_db: float
    ssim: float
    energy: float          # mean squared error per masked pixel and channel
    face_pixels: int       # size of the mask compared (0 when the face is off the image)

    @property
    def valid(self) -> bool:
        return self.face_pixels > 0


NO_FACE = SynthesisResidual(0.0, 0.0, math.inf, 0)


class AnalysisBySynthesis:
    """Owns a Renderer at the source size with the decoder's texture; `compare(frame, p)` per frame.

    A Renderer belongs to the thread that made it, so make this object in the thread that calls compare().
    """

    def __init__(self, width: int, height: int, shape: FaceShape, decoded_texture: np.ndarray,
                 min_face_pixels: int = 64):
        self.width, self.height = int(width), int(height)
        self.shape = shape
        self.min_face_pixels = int(min_face_pixels)
        self.renderer = Renderer(self.width, self.height, shape.model)
        self.renderer.set_texture(decoded_texture)
        self.last_render: np.ndarray | None = None
        self.last_mask: np.ndarray | None = None

    def set_texture(self, decoded_texture: np.ndarray) -> None:
        """A texture refresh: the decoder will use this texture from now on."""
        self.renderer.set_texture(decoded_texture)

    def synthesise(self, params) -> tuple[np.ndarray, np.ndarray]:
        """The decoder's frame for dequantised `params` (vector or FaceParams): (RGB frame, face mask)."""
        vertices, depth = self.shape.project_with_depth(params, self.width, self.height)
        frame, mask = self.renderer.render(vertices, depth)
        self.last_render, self.last_mask = frame, mask
        return frame, mask

    def compare(self, source_rgb: np.ndarray, params) -> SynthesisResidual:
        """Render `params` and measure the residual against `source_rgb` over the rendered face mask."""
        rendered, mask = self.synthesise(params)
        n = int(mask.sum())
        if n < self.min_face_pixels:
            return NO_FACE
        return SynthesisResidual(psnr(source_rgb, rendered, mask), ssim(source_rgb, rendered, mask),
                                 residual_energy(source_rgb, rendered, mask), n)

    def close(self) -> None:
        self.renderer.release()
