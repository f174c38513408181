"""A lasting change of the lighting, and the texture model learnt again under it (issue 17 item 3).

Paper Sec. V.A normalises each texture j to zero mean and unit norm, which makes the residual e (Eq. 11) blind
to one gain and one offset over the whole face - not to a colour cast or to light from one side, which the
person-specific texture model (Eq. 1) never saw: e then stays high for as long as the light stays (the paper's
Sec. V.B second sequence, "the illumination ... differed somewhat"). The LightingWatch measures the light on
the face in every accepted fit - the mean of j (Eq. 7) per colour channel over the left and the right half of
the normalised face, against their means over the enrolment frames - and says when it has moved by more than
`change` and then stayed put for `settle_s`: the tracker then learns the texture modes x-bar and X again on the
textures of those settled frames at their fits (Sec. V.A's training, mirrored, DC removed, unit norm), keeping
the shape (Eq. 5), the update matrix U (App. A) and the lost threshold, and the encoder sends a new texture.
"""
from __future__ import annotations

import collections

import numpy as np

from common.warp import Normaliser
from encoder.aam import AamSearch
from encoder.enrolment import PersonModel
from encoder.texture_model import TextureModel

DEFAULT_CHANGE = 0.4           # relative change of any group's light that counts (40 %: franck.mp4's head turns move
                               # a half face's light by up to 28 %)
DEFAULT_SETTLE_S = 0.5         # ... once it has stayed within SETTLED of itself this long
SETTLED = 0.03                 # spread (max - min of the log light) of a settled stretch
FLOOR = 1.0                    # grey levels: a group darker than this is measured as this


def light_groups(normaliser: Normaliser) -> np.ndarray:
    """(G, L) averaging weights over j's elements: per colour channel (R, G, B, or grey) and half of the
    normalised face (left, right of the standard shape's middle column) - G = 6 in colour, 2 in grey."""
    channels = normaliser.channels
    width = normaliser.size[0]
    side = (np.asarray(normaliser.cols) + 0.5 >= width / 2).astype(int)        # per pixel: 0 left, 1 right
    element_side = np.repeat(side, channels)
    element_channel = np.tile(np.arange(channels), normaliser.n_pixels)
    group = element_side * channels + element_channel
    weights = np.zeros((2 * channels, normaliser.vector_length), np.float32)
    weights[group, np.arange(normaliser.vector_length)] = 1.0
    return weights / np.maximum(weights.sum(1, keepdims=True), 1.0)


class LightingWatch:
    """`observe(j)` per accepted fit -> True once the light on the face has changed by more than `change` from
    the reference and stayed settled for `settle_s` (then `settled_textures` are the frames to learn from and
    the reference moves there). `reference(textures)` sets the light of the enrolment frames."""

    def __init__(self, normaliser: Normaliser, fps: float, change: float = DEFAULT_CHANGE,
                 settle_s: float = DEFAULT_SETTLE_S):
        self.groups = light_groups(normaliser)
        self.limit = float(np.log1p(change))
        self.settle = max(2, int(round(settle_s * fps)))
        self._reference: np.ndarray | None = None
        self._recent: collections.deque = collections.deque(maxlen=self.settle)    # (log light, j)
        self.changes = 0

    def light(self, j: np.ndarray) -> np.ndarray:
        """log of the mean of j per group (G,)."""
        return np.log(np.maximum(self.groups @ np.asarray(j, np.float32), FLOOR))

    def reference(self, textures) -> None:
        self._reference = np.mean([self.light(j) for j in textures], 0)
        self._recent.clear()

    def interrupt(self) -> None:
        """A frame without an accepted fit: a settled stretch starts again."""
        self._recent.clear()

    def observe(self, j: np.ndarray) -> bool:
        if self._reference is None:
            return False
        light = self.light(j)
        self._recent.append((light, np.asarray(j, np.float32)))     # (a search's j is its own array)
        if len(self._recent) < self.settle or not np.abs(light - self._reference).max() > self.limit:
            return False                                # (this frame has not moved: no stretch ends in it)
        lights = np.array([x for x, _ in self._recent])
        moved = np.abs(lights - self._reference).max(1) > self.limit      # every frame of the stretch moved
        settled = (lights.max(0) - lights.min(0)).max() < SETTLED
        return bool(moved.all() and settled)

    def check(self, model: PersonModel, frame, p, texture=None, n_modes: int = 10, mirror=None) -> bool:
        """`observe` the texture j (Eq. 7) of `frame` at the accepted fit p (`texture`: the search's own, or
        None: sampled here); when the light has changed and settled, the model's texture modes are learnt
        again on the settled frames (`relearn_texture`) and True is returned."""
        if texture is None:
            work = model.work(frame, p)
            texture = model.search.normaliser.vector(work.image, model.projection.vertices(p, work))
        if not self.observe(texture):
            return False
        relearn_texture(model, self.settled_textures(), n_modes, mirror)
        return True

    def settled_textures(self) -> np.ndarray:
        """The textures of the settled stretch (settle, L); the reference moves to their light."""
        textures = np.stack([j for _, j in self._recent])
        self.reference(textures)
        self.changes += 1
        return textures


def relearn_texture(model: PersonModel, textures: np.ndarray, n_modes: int, mirror: np.ndarray) -> None:
    """The person model's texture modes (Eq. 1) learnt again on `textures` (Sec. V.A); the search keeps its
    projection, normaliser, U (App. A), bounds and stopping rule, and the model its lost threshold."""
    old = model.search
    texture_model = TextureModel.train(textures, n_modes, mirror)
    model.texture_model = texture_model
    model.search = AamSearch(old.projection, old.normaliser, texture_model, old.update, old.max_iterations,
                             old.tolerance, old.bounds)
