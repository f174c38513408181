"""The person's appearance in the stream: the PCA texture model of Eq. (1), x = x-bar + X xi, at a low
resolution of standard texture space, whose per-frame parameters xi (Eq. 8, xi = X^T (j(i, p) - x-bar), the
normalised image j of Eq. 7) travel beside the animation parameters.

The encoder learns the model from the session's own normalised textures (encoder.appearance_capture), sends it
once (protocol AppearanceMessage) as one picture: the mean and the K modes side by side, each mode stored as
128 + mode / gain_k, and each frame's coefficients as integers. Both sides rebuild the frame's texture from the
*decoded* model with the same arithmetic (`texture`), so the analysis-by-synthesis of Fig. 1 draws exactly
what the decoder draws. The rebuilt texture replaces the one-time texture while the model is in force.
"""
from __future__ import annotations

import numpy as np

from common.texture_space import CURRENT_CONVENTION
from common.warp import normaliser

MODE_OFFSET = 128.0           # a mode's tile stores 128 + mode / gain (uint8)


class AppearanceModel:
    """Mean texture (S_h, S_w, 3) and K modes (K, S_h, S_w, 3), float32, in standard texture space of
    `convention`. `texture(c)` = clip(round(mean + sum_k c_k mode_k)) as RGB uint8 (Eq. 1); `coefficients`
    is the least-squares fit of a normalised texture over the face's pixels (Eq. 8 for orthonormal modes)."""

    def __init__(self, mean: np.ndarray, modes: np.ndarray, convention=CURRENT_CONVENTION):
        mean = np.asarray(mean, np.float32)
        modes = np.asarray(modes, np.float32)
        if mean.ndim != 3 or mean.shape[2] != 3 or modes.shape[1:] != mean.shape:
            raise ValueError(f"appearance mean {mean.shape} and modes {modes.shape} do not match")
        self.mean = mean
        self.modes = modes
        self.convention = int(convention)
        self._flat = modes.reshape(len(modes), mean.size)    # (K, S_h S_w 3)
        self._fit = None                                     # the least-squares projector, made on first use

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the model's textures."""
        return self.mean.shape[1], self.mean.shape[0]

    @property
    def n_modes(self) -> int:
        return len(self.modes)

    def texture(self, coefficients) -> np.ndarray:
        """The texture of `coefficients` (K values, mode units), RGB uint8 (S_h, S_w, 3)."""
        c = np.asarray(coefficients, np.float32).reshape(self.n_modes)
        x = self.mean.reshape(-1) + c @ self._flat if self.n_modes else self.mean.reshape(-1)
        return np.clip(np.rint(x), 0, 255).astype(np.uint8).reshape(self.mean.shape)

    def coefficients(self, texture: np.ndarray) -> np.ndarray:
        """The coefficients whose texture is nearest `texture` (S_h, S_w, 3) over the face's pixels (least
        squares against the modes as decoded, which quantisation leaves not quite orthogonal)."""
        mask, _ = self._projector()
        return self.coefficients_of_face(np.asarray(texture, np.float32).reshape(-1)[mask])

    def coefficients_of_face(self, values: np.ndarray) -> np.ndarray:
        """`coefficients` of a texture given by its face pixels only (n, 3), in the mask's raster order (as
        common.warp.Normaliser.vector gives them)."""
        if not self.n_modes:
            return np.zeros(0)
        mask, fit = self._projector()
        return fit @ (np.asarray(values, np.float32).reshape(-1) - self.mean.reshape(-1)[mask])

    def _projector(self):
        """(the face's values in a flattened texture, the least-squares projector (K, n) onto the modes), made
        on first use."""
        if self._fit is None:
            w, h = self.size
            mask = np.repeat(normaliser((w, h), convention=self.convention).mask.reshape(-1), 3)
            self._fit = (mask, np.linalg.pinv(self._flat[:, mask].astype(np.float64).T))
        return self._fit

    # ---- as one picture --------------------------------------------------------------------------
    def gains(self) -> np.ndarray:
        """Per mode, the pixel value of one unit of its tile: the largest |mode| maps to 127."""
        peak = np.abs(self._flat).max(axis=1) if self.n_modes else np.zeros(0)
        return np.where(peak > 0, peak / 127.0, 1.0).astype(np.float32)

    def picture(self, gains=None) -> np.ndarray:
        """The mean and the modes side by side, RGB uint8 (S_h, S_w (K + 1), 3): what the message compresses."""
        gains = self.gains() if gains is None else np.asarray(gains, np.float32)
        tiles = [np.clip(np.rint(self.mean), 0, 255)]
        tiles += [np.clip(np.rint(MODE_OFFSET + m / g), 0, 255) for m, g in zip(self.modes, gains)]
        return np.concatenate(tiles, axis=1).astype(np.uint8)

    @classmethod
    def from_picture(cls, picture: np.ndarray, gains, convention=CURRENT_CONVENTION) -> "AppearanceModel":
        """The model a decoded `picture` (S_h, S_w (K + 1), 3) and the K `gains` describe."""
        gains = np.asarray(gains, np.float32).reshape(-1)
        h, total = picture.shape[:2]
        k = len(gains)
        if total % (k + 1):
            raise ValueError(f"appearance picture {total} wide does not hold {k + 1} tiles")
        w = total // (k + 1)
        tiles = np.asarray(picture, np.float32).reshape(h, k + 1, w, 3).transpose(1, 0, 2, 3)
        modes = (tiles[1:] - MODE_OFFSET) * gains[:, None, None, None]
        return cls(tiles[0], modes, convention)


class DrawnTexture:
    """What a renderer textures the face with, the same way on both sides of Fig. 1: the one-time texture, or,
    while an appearance model is in force, the model's texture at each frame's coefficients (uploaded only when
    they change). The decoder's animator and the encoder's analysis-by-synthesis each hold one."""

    def __init__(self, renderer):
        self.renderer = renderer
        self.model: AppearanceModel | None = None
        self._texture = None              # (one-time texture, convention)
        self._drawn = None                # "texture", or the coefficients of the texture the renderer holds

    def set_texture(self, texture: np.ndarray, convention=CURRENT_CONVENTION) -> None:
        """The one-time texture (or a refresh): drawn at once unless a model is in force."""
        self._texture = (texture, convention)
        if self.model is None:
            self.renderer.set_texture(texture, convention)
            self._drawn = "texture"

    def set_appearance(self, model: AppearanceModel | None) -> None:
        """The model drawn with from now on; None: the one-time texture again."""
        self.model = model
        if model is None and self._texture is not None:
            self.renderer.set_texture(*self._texture)
            self._drawn = "texture"
        elif model is not None:
            self._drawn = None

    def restore(self) -> None:
        """Upload again what this object says the renderer holds (after someone drew with another texture)."""
        if self.model is None and self._texture is not None:
            self.renderer.set_texture(*self._texture)
        self._drawn = "texture" if self.model is None else None

    def use(self, coefficients) -> None:
        """Before drawing a frame: the model's texture at its `coefficients` (the first K; None: the mean)."""
        if self.model is None:
            return
        k = self.model.n_modes
        c = np.zeros(k) if coefficients is None else np.asarray(coefficients, np.float64)[:k]
        key = tuple(c.tolist())
        if key != self._drawn:
            self.renderer.set_texture(self.model.texture(c), self.model.convention)
            self._drawn = key
