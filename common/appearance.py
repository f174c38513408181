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

import cv2
import numpy as np

from common.texture_space import CURRENT_CONVENTION
from common.warp import normaliser

MODE_OFFSET = 128.0           # a mode's tile stores 128 + mode / gain (uint8)


# the picture's layout (protocol README, "appearance"; protocol.messages.appearance_tiles holds a message to the
# same count): the w x h mean, then blocks of w x h side by side, each of scale x scale mode tiles, row by row
def _picture_tiles(k: int, scale: int) -> int:
    """Tiles of w x h in the picture of k modes `scale` times smaller: the mean and ceil(k / scale^2) blocks."""
    return 1 + -(-k // (scale * scale))


def _mode_slots(k: int, w: int, h: int, scale: int) -> list[tuple[int, int, int, int]]:
    """Each mode's tile in that picture, (x, y, width, height): block m // scale^2, row by row within it."""
    per_block, tw, th = scale * scale, w // scale, h // scale
    return [(w * (1 + m // per_block) + tw * (m % scale), th * (m % per_block // scale), tw, th) for m in range(k)]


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
    def _sent_modes(self, scale: int) -> np.ndarray:
        """The modes at the size they are sent: `scale` times smaller (area-averaged), or as they are."""
        if scale == 1:
            return self.modes
        w, h = self.size
        return np.stack([cv2.resize(m, (w // scale, h // scale), interpolation=cv2.INTER_AREA) for m in self.modes])

    def gains(self, scale: int = 1) -> np.ndarray:
        """Per mode, the pixel value of one unit of its tile (sent `scale` times smaller): the largest |mode|
        maps to 127."""
        if not self.n_modes:
            return np.zeros(0, np.float32)
        peak = np.abs(self._sent_modes(scale).reshape(self.n_modes, -1)).max(axis=1)
        return np.where(peak > 0, peak / 127.0, 1.0).astype(np.float32)

    def picture(self, gains=None, scale: int = 1) -> np.ndarray:
        """What the message compresses, RGB uint8: the mean, then blocks of its size side by side, each of scale x
        scale mode tiles `scale` times smaller (row by row; the slots no mode fills are 128)."""
        gains = self.gains(scale) if gains is None else np.asarray(gains, np.float32)
        w, h = self.size
        if w % scale or h % scale:
            raise ValueError(f"a {w}x{h} appearance model does not split into tiles {scale} times smaller")
        out = np.full((h, w * _picture_tiles(self.n_modes, scale), 3), MODE_OFFSET, np.float32)
        out[:, :w] = np.rint(self.mean)
        for (x, y, tw, th), mode, g in zip(_mode_slots(self.n_modes, w, h, scale), self._sent_modes(scale), gains):
            out[y:y + th, x:x + tw] = np.rint(MODE_OFFSET + mode / g)
        return np.clip(out, 0, 255).astype(np.uint8)

    @classmethod
    def from_picture(cls, picture: np.ndarray, gains, convention=CURRENT_CONVENTION,
                     scale: int = 1) -> "AppearanceModel":
        """The model a decoded `picture` (`picture`'s layout) and the K `gains` describe: each mode (tile - 128)
        x gain, upsampled bilinearly (float32, OpenCV INTER_LINEAR: pixel centres aligned) to the mean's size."""
        gains = np.asarray(gains, np.float32).reshape(-1)
        h, total = picture.shape[:2]
        k = len(gains)
        tiles = _picture_tiles(k, scale)
        if total % tiles or (total // tiles) % scale or h % scale:
            raise ValueError(f"appearance picture {total}x{h} does not hold {tiles} tiles of {scale}x{scale} modes")
        w = total // tiles
        pic = np.asarray(picture, np.float32)
        modes = np.empty((k, h, w, 3), np.float32)
        for m, (x, y, tw, th) in enumerate(_mode_slots(k, w, h, scale)):
            small = (pic[y:y + th, x:x + tw] - MODE_OFFSET) * gains[m]
            modes[m] = small if scale == 1 else cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
        return cls(pic[:, :w].copy(), modes, convention)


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
