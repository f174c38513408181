"""Synthetic sequences of the world in front of the camera (issue 17 item 3), with exact ground truth: the
talking heads of Sec. VIII (demo.synthetic) in a room, with what a real call brings - a second person in
view, the person leaving and coming back, a hand over the mouth, a lasting change of the lighting.

Scenes (`SCENES`), each `make_world(scene, ...)`:
  * ``two-faces``: the person (skimage's astronaut) on the left, enrolled alone; a stranger (matplotlib's
    Grace Hopper portrait) walks in on the right at 1.6 s with a larger face and stays; the person walks out
    of the frame (gone 3.4-4.6 s) and comes back, so a re-acquisition has two faces to choose from.
  * ``absent``: the person walks out (0.8 s) and back in, out of the frame about half of the time.
  * ``occlusion``: a hand (a skin-coloured patch with finger shading) over the mouth for one second (2-3 s).
  * ``lighting``: a gain ramp: from 2 s, over 0.8 s, the light turns warmer, darker and comes from one side
    (a horizontal gain gradient per channel), and stays so.
Every frame gets sensor noise. `without_person` and `relit` do the same to real video (franck.mp4).
The person's truth is a ParamTrack (Eq. 6 rows and Eq. 3 vertices, ARCHITECTURE.md's layout) with, per frame,
`visible` (the face is fully in the frame), `present` (some of it is), `occluded` (the hand is on it) and `gain`
(the mean light gain).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.candide import default_model
from common.landmark_fit import CORRESPONDENCE
from common.param_file import ParamTrack
from common.params import GLOBAL_NAMES, PAPER_AUS
from common.projection import FaceShape, focal_length, vertex_bounds
from demo.synthetic import FaceModelFit, default_face, fit_face, make_motion

SCENES = ("two-faces", "absent", "occlusion", "lighting")
DEFAULT_FRAMES = {"two-faces": 200, "absent": 300, "occlusion": 150, "lighting": 175}
MOUTH = CORRESPONDENCE[48:68].mean(0)         # weights over the 113 vertices of the mouth's centre
HAND_RGB = (196, 142, 112)                    # the hand's skin tone (another person's skin than the faces')
FINAL_LIGHT = {"level": 0.72, "slope": 0.5, "colour": (1.0, 0.88, 0.72)}   # the lighting scene's end state
RAMP_S = 0.8                                  # ... reached over this long
SLIDE_S = 0.8                                 # walking out of the frame, or into it, takes this long
NOISE_GREY = 1.5                              # sensor noise (grey levels, standard deviation)


def stranger_face() -> np.ndarray:
    """The second person: matplotlib's sample portrait of Grace Hopper (US Navy photo, public domain)."""
    import cv2
    import matplotlib.cbook

    with matplotlib.cbook.get_sample_data("grace_hopper.jpg") as fh:
        data = np.frombuffer(fh.read(), np.uint8)
    return np.ascontiguousarray(cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB))


def room(size: int, seed: int = 0) -> np.ndarray:
    """A static background (a wall with smooth shading and a little texture): RGB uint8 (size, size, 3)."""
    rng = np.random.default_rng((seed, 17))
    y, x = np.mgrid[0:size, 0:size] / size
    base = np.stack([70 + 30 * x, 80 + 20 * y, 95 - 25 * x * y], -1)
    grain = rng.normal(0, 3, (size // 8 + 1, size // 8 + 1, 3)).repeat(8, 0).repeat(8, 1)[:size, :size]
    return np.clip(base + grain, 0, 255).astype(np.uint8)


@dataclass
class Head:
    """One animated person: shape (Eq. 5), face texture and per-frame p' rows; `shown` frames are drawn."""

    shape: FaceShape
    texture: np.ndarray
    params: np.ndarray
    shown: np.ndarray
    source: FaceModelFit | None = None


def placed(params: np.ndarray, k: float, offset_px, size: int) -> np.ndarray:
    """The motion rows scaled by `k` about the image centre ((1 + z) and t both times k, Eq. 3) and moved by
    `offset_px` (u, v) pixels."""
    p = params.copy()
    f = focal_length(size)
    p[:, 3] = (1.0 + params[:, 3]) * k - 1.0
    p[:, 4:6] = params[:, 4:6] * k
    p[:, 4] += offset_px[0] / f
    p[:, 5] -= offset_px[1] / f
    return p


def smooth_step(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def away_path(n: int, fps: float, spans, slide_s: float, distance_px: float) -> np.ndarray:
    """Horizontal displacement (pixels) per frame: 0 while present; for each (gone_s, back_s) in `spans` it
    slides out over the `slide_s` before gone_s to `distance_px`, stays there until back_s and slides back
    in over the `slide_s` after it."""
    t = np.arange(n) / fps
    out = np.zeros(n)
    for gone, back in spans:
        out += distance_px * np.minimum(smooth_step((t - (gone - slide_s)) / slide_s),
                                        1.0 - smooth_step((t - back) / slide_s))
    return out


def light_gain(size, amount: float) -> np.ndarray:
    """The lighting scene's gain map (H, W, 3) for `size` (W, H; or one side) at `amount` (0: none, 1:
    FINAL_LIGHT): a level, a left-to-right slope (light from the right) and a colour cast, blended from 1."""
    w, h = (size, size) if np.isscalar(size) else size
    x = (np.arange(w) + 0.5) / w - 0.5
    final = (FINAL_LIGHT["level"] + FINAL_LIGHT["slope"] * x)[None, :, None] * np.asarray(FINAL_LIGHT["colour"])
    return (1.0 + amount * (final - 1.0)) * np.ones((h, 1, 1))


def relit(frames, start_s: float, fps: float) -> list:
    """Real video under the lighting scene's change: from `start_s` the light ramps over RAMP_S to FINAL_LIGHT."""
    out = []
    for i, frame in enumerate(frames):
        amount = float(smooth_step((i / fps - start_s) / RAMP_S))
        gain = light_gain((frame.shape[1], frame.shape[0]), amount) if amount > 0 else 1.0
        out.append(np.clip(frame * gain, 0, 255).astype(np.uint8) if amount > 0 else frame)
    return out


def hand(frame: np.ndarray, vertices: np.ndarray, used) -> np.ndarray:
    """A hand over the mouth: a skin-coloured ellipse 0.7 face widths by 0.35 heights at the mouth's centre,
    with darker lines between the fingers; drawn into `frame` (returns it)."""
    import cv2

    x0, y0, x1, y1, _ = vertex_bounds(vertices, used)
    cx, cy = MOUTH @ vertices
    ax, ay = 0.35 * (x1 - x0), 0.19 * (y1 - y0)
    mask = np.zeros(frame.shape[:2], np.uint8)
    cv2.ellipse(mask, (int(round(cx)), int(round(cy))), (int(round(ax)), int(round(ay))), 0, 0, 360, 255, -1)
    rows, cols = np.nonzero(mask)
    shade = 0.85 + 0.15 * np.cos(2 * np.pi * (rows - cy) / max(4.0, ay / 2))     # fingers run sideways
    frame[rows, cols] = np.clip(np.asarray(HAND_RGB)[None] * shade[:, None], 0, 255).astype(np.uint8)
    return frame


@dataclass
class WorldSequence:
    """A scene's frames (RGB uint8, all rendered), the person's truth, and the stranger's rows (or None)."""

    scene: str
    frames: list
    truth: ParamTrack
    visible: np.ndarray            # the person's face fully in the frame
    present: np.ndarray            # ... some of it
    occluded: np.ndarray
    gain: np.ndarray
    stranger: np.ndarray | None = None
    stranger_vertices: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    def centre_error(self, vertices) -> tuple[np.ndarray, np.ndarray]:
        """Per frame: how far the centre of tracked `vertices` (N, 113, 2) is from the person's true one
        (pixels), and the person's true face height (pixels, used vertices)."""
        used = default_model().used_vertices()
        error = np.linalg.norm(np.asarray(vertices).mean(1) - self.truth.vertices.mean(1), axis=1)
        top, bottom = self.truth.vertices[:, used, 1].min(1), self.truth.vertices[:, used, 1].max(1)
        return error, bottom - top

    def save_scene(self, path: str) -> None:
        """The scene's per-frame flags beside the truth: `visible`, `present`, `occluded`, `gain`, and the
        stranger's rows and vertices (two-faces) - DIR/scene.npz of `demo synth --scene`."""
        extra = {} if self.stranger is None else {"stranger_params": self.stranger,
                                                  "stranger_vertices": self.stranger_vertices}
        np.savez_compressed(path, scene=np.array(self.scene), visible=self.visible, present=self.present,
                            occluded=self.occluded, gain=self.gain, **extra)

    def returns(self) -> list[int]:
        """The frames where the person is fully in view again after being away."""
        return [int(i) + 1 for i in np.flatnonzero(np.diff(self.visible.astype(int)) == 1)]


def _head(face_rgb, frames: int, size: int, fps: float, seed: int, k: float, offset_px) -> Head:
    source = fit_face(face_rgb)
    shape = FaceShape(None, PAPER_AUS, source.fit.su_names, source.fit.sigma)
    motion = make_motion(frames, size, fps, seed, "gentle", shape)
    return Head(shape, source.texture, placed(motion, k, offset_px, size), np.ones(frames, bool), source)


def make_world(scene: str, frames: int | None = None, size: int = 512, fps: float = 25.0,
               seed: int = 0, face_rgb=None) -> WorldSequence:
    """One scene of SCENES (see the module docstring); `frames` defaults to the scene's natural length, the
    person's face photo to the astronaut (`face_rgb`). Raises demo.synthetic.FaceNotFound, ValueError."""
    if scene not in SCENES:
        raise ValueError(f"scene must be one of {SCENES}, got {scene!r}")
    n = int(frames or DEFAULT_FRAMES[scene])
    face = default_face() if face_rgb is None else face_rgb
    info: dict = {}
    stranger = None
    gain_amount = np.zeros(n)
    occluded = np.zeros(n, bool)
    if scene == "two-faces":             # the stranger walks in at 1.6 s and stays; the person is gone 3.4-4.6 s
        person = _head(face, n, size, fps, seed, 0.62, (-0.22 * size, 0.02 * size))
        stranger = _head(stranger_face(), n, size, fps, seed + 1, 0.8, (0.24 * size, -0.02 * size))
        arrive = 1.6
        stranger.params[:, 4] += away_path(n, fps, [(-1.0, arrive)], 0.4, 0.6 * size) / focal_length(size)
        info["stranger_from_s"] = arrive
        info["away_s"] = (3.4, 4.6)
        dx = away_path(n, fps, [info["away_s"]], SLIDE_S, -0.6 * size)
    else:
        person = _head(face, n, size, fps, seed, 1.0, (0.0, 0.0))
        dx = np.zeros(n)
        if scene == "absent":             # out of the frame half of the time: gone 2.8-5.0 s, 8.4-10.6 s, ...
            spans = [(s + 2.8, s + 5.0) for s in np.arange(0.0, n / fps - 2.8, 5.6)]
            info["away_s"] = spans
            dx = away_path(n, fps, spans, SLIDE_S, 0.9 * size)
        elif scene == "occlusion":        # the hand from 2 s to 3 s
            t = np.arange(n) / fps
            occluded = (t >= 2.0) & (t < 3.0)
        elif scene == "lighting":         # the ramp from 2 s on
            t = np.arange(n) / fps
            gain_amount = smooth_step((t - 2.0) / RAMP_S)
    f = focal_length(size)
    person.params[:, 4] += dx / f
    used = person.shape.model.used_vertices()
    vertices = np.stack([person.shape.project(row, size, size) for row in person.params])
    bounds = [vertex_bounds(v, used, (size, size)) for v in vertices]
    visible = np.array([b[4] == len(used) for b in bounds])
    person.shown = np.array([b[4] > 0 for b in bounds])
    present = person.shown.copy()
    if stranger is not None:
        s_used = stranger.shape.model.used_vertices()
        stranger.shown = np.array([vertex_bounds(stranger.shape.project(row, size, size), s_used, (size, size))[4] > 0
                                   for row in stranger.params])
    rendered = _render(person, stranger, size, occluded, vertices, used, gain_amount, seed)
    truth = ParamTrack(list(GLOBAL_NAMES + PAPER_AUS), person.params, list(person.source.fit.su_names),
                       person.source.fit.sigma.copy(), vertices, (size, size), float(fps))
    gain = np.array([light_gain(size, a).mean() for a in gain_amount])
    world = WorldSequence(scene, rendered, truth, visible, present, occluded, gain, info=info)
    if stranger is not None:
        world.stranger = stranger.params
        world.stranger_vertices = np.stack([stranger.shape.project(row, size, size) for row in stranger.params])
    return world


def _render(person: Head, stranger: Head | None, size: int, occluded, vertices, used, gain_amount,
            seed: int) -> list:
    """Every frame: the room, the stranger, the person, the hand, then the light."""
    from common.renderer import Renderer

    background = room(size, seed)
    rng = np.random.default_rng((seed, 23))
    heads = [h for h in (stranger, person) if h is not None]
    renderers = []
    try:
        for h in heads:
            r = Renderer(size, size)
            r.set_texture(h.texture)
            renderers.append(r)
        out = []
        for i in range(len(person.params)):
            frame = background
            for h, r in zip(heads, renderers):
                if h.shown[i]:
                    v, depth = h.shape.project_with_depth(h.params[i], size, size)
                    frame, _ = r.render(v, depth, background=frame)
            frame = np.array(frame, copy=True)
            if occluded[i]:
                frame = hand(frame, vertices[i], used)
            light = light_gain(size, gain_amount[i]) if gain_amount[i] > 0 else 1.0
            noise = rng.normal(0.0, NOISE_GREY, frame.shape[:2])[:, :, None]      # the sensor's, frame by frame
            out.append(np.clip(frame * light + noise, 0, 255).astype(np.uint8))
        return out
    finally:
        for r in renderers:
            r.release()


def without_person(frames, away, seed: int = 0) -> list:
    """Real video with the person gone: the frames flagged in `away` (bool per frame) replaced by the room of
    the first frame (its face's box, grown to the head, inpainted) with sensor noise; the others kept."""
    import cv2

    from encoder.landmarks import LandmarkDetector

    first = np.ascontiguousarray(frames[0])
    left, top, right, bottom = LandmarkDetector().detect(first)[0].box
    h = bottom - top
    mask = np.zeros(first.shape[:2], np.uint8)
    mask[max(0, top - h // 2):bottom + h // 3, max(0, left - h // 3):right + h // 3] = 255
    room_rgb = cv2.inpaint(first, mask, 5, cv2.INPAINT_TELEA).astype(np.float32)
    rng = np.random.default_rng((seed, 29))
    return [np.clip(room_rgb + rng.normal(0.0, NOISE_GREY, first.shape[:2])[:, :, None], 0, 255).astype(np.uint8)
            if gone else frame for frame, gone in zip(frames, away)]

