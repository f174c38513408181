"""Face animation at the decoder: the person's Candide shape (Eq. 5) at the received parameters p' (Eq. 6),
projected (Eq. 3) and drawn textured with the common Renderer - the synthesis half of Fig. 1 - in front of the
scene around the face, which follows the face (common.scene, Sec. VI.C). While an appearance model is in force
the texture is the model's at the frame's coefficients (Eq. 1, common.appearance), else the one-time texture.
"""
from __future__ import annotations

import numpy as np

from common.appearance import DrawnTexture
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
        self.texture = DrawnTexture(self.renderer)     # the one-time texture, or the appearance model's
        self.appearance_number: int | None = None
        self._blank = np.zeros((self.height, self.width, 3), np.uint8)

    def set_texture(self, texture: np.ndarray, convention: int) -> None:
        """The session's texture, laid out in texture-coordinate `convention` (the texture message's)."""
        self.texture.set_texture(texture, convention)
        self.textured = True

    def set_appearance(self, model, number: int) -> None:
        """The appearance model drawn with from now on (an AppearanceArrived's; None: the one-time texture)."""
        self.texture.set_appearance(model)
        self.appearance_number = int(number)

    def set_scene(self, image: np.ndarray, params, number: int = 0) -> None:
        """The scene image and the parameters the face had in it (a SceneArrived)."""
        self.renderer.set_scene(image, SceneMesh.for_params(self.shape, params, (self.width, self.height)))
        self.scene_number = int(number)

    @property
    def has_scene(self) -> bool:
        return self.scene_number is not None

    def draw(self, params, appearance=None, scene_motion=None) -> tuple[np.ndarray, np.ndarray]:
        """The frame at `params` p' (and its appearance coefficients, when a model is in force; its scene
        motion, (2, 2) pixels, when the session carries it)."""
        if params is None:                              # nothing decodable yet in this epoch
            return self._blank.copy(), np.zeros((self.height, self.width), bool)
        self.texture.use(appearance)
        self.renderer.scene_motion = scene_motion
        vertices, depth = self.shape.project_with_depth(params, self.width, self.height)
        return self.renderer.render(vertices, depth)

    def close(self) -> None:
        self.renderer.release()

