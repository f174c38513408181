"""Face animation at the decoder: the person's Candide shape (Eq. 5) at the received parameters p' (Eq. 6),
projected (Eq. 3) and drawn textured with the common Renderer - the synthesis half of Fig. 1 - in front of the
scene around the face, which follows the face (common.scene, Sec. VI.C).
"""
from __future__ import annotations

import numpy as np

from common.projection import FaceShape
from common.renderer import Renderer
from common.scene import SceneMesh


class FaceAnimator:
    """Renders one session's face: built from its info (AUs, shape sigma, image size), textured once the
    texture arrives, in front of the scene once that arrives. `draw(params)` -> (frame RGB uint8 (H, W, 3),
    mask (H, W) bool)."""

    def __init__(self, info, model=None):
        self.info = info
        self.width, self.height = info.image_size
        self.shape = FaceShape(model, au_names=info.au_names, su_names=info.shape_names, sigma=info.shape)
        self.renderer = Renderer(self.width, self.height, self.shape.model)
        self.textured = False
        self.scene_number: int | None = None
        self._blank = np.zeros((self.height, self.width, 3), np.uint8)

    def set_texture(self, texture: np.ndarray, convention: int) -> None:
        """The session's texture, laid out in texture-coordinate `convention` (the texture message's)."""
        self.renderer.set_texture(texture, convention)
        self.textured = True

    def set_scene(self, image: np.ndarray, params, number: int = 0) -> None:
        """The scene image and the parameters the face had in it (a SceneArrived)."""
        self.renderer.set_scene(image, SceneMesh.for_params(self.shape, params, (self.width, self.height)))
        self.scene_number = int(number)

    @property
    def has_scene(self) -> bool:
        return self.scene_number is not None

    def draw(self, params) -> tuple[np.ndarray, np.ndarray]:
        if params is None:                              # nothing decodable yet in this epoch
            return self._blank.copy(), np.zeros((self.height, self.width), bool)
        vertices, depth = self.shape.project_with_depth(params, self.width, self.height)
        return self.renderer.render(vertices, depth)

    def close(self) -> None:
        self.renderer.release()

