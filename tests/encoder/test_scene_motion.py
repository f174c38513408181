"""The scene's motion (encoder.scene_motion): block matching of the scene mesh's rings finds a shift the face's
pose does not explain, and the mesh applies it (common.scene.SceneMesh.vertices)."""
import cv2
import numpy as np
import pytest

from common.params import PAPER_AUS
from common.projection import FaceShape
from common.renderer import Renderer
from common.scene import SceneMesh
from encoder.scene_motion import SceneMotion

W, H = 320, 240


def textured(seed: int = 3) -> np.ndarray:
    """A scene with texture everywhere (smoothed noise): every block can tell a shift."""
    rng = np.random.default_rng(seed)
    noise = rng.integers(0, 255, (H // 4, W // 4, 3)).astype(np.uint8)
    return cv2.GaussianBlur(cv2.resize(noise, (W, H), interpolation=cv2.INTER_CUBIC), (0, 0), 1.0)


def face_at_centre():
    shape = FaceShape(au_names=PAPER_AUS)
    params = np.zeros(6 + len(PAPER_AUS))
    params[3] = -0.55                              # a face about a third of the frame high
    return shape, params, shape.project(params, W, H)


def shifted(image: np.ndarray, dx: float, dy: float) -> np.ndarray:
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(image, m, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def drawn(scene, mesh, shape, params, motion=None):
    """The frame as the decoder draws it: the scene through the mesh (with `motion`), the face in front."""
    with Renderer(W, H) as r:
        r.set_texture(np.zeros((8, 8, 3), np.uint8))
        r.set_scene(scene, mesh)
        r.scene_motion = motion
        return r.render_params(shape, params)[0]


@pytest.mark.parametrize("motion, tolerance", [([[2.5, -1.5], [2.5, -1.5]], 0.5), ([[-3.0, 2.0], [0.0, 0.0]], 0.6),
                                               ([[-4.0, 3.0], [1.0, 2.0]], 0.8), ([[0.0, 0.0], [0.0, 0.0]], 0.2)])
def test_the_rings_shifts_are_found(motion, tolerance):
    """The frame drawn through the scene's mesh with known shifts of its rings: the shifts come back (to a few
    tenths of a pixel; worse when the rings move apart, where blocks between them see a mix)."""
    shape, params, vertices = face_at_centre()
    scene = textured()
    mesh = SceneMesh.for_params(shape, params, (W, H))
    estimator = SceneMotion(scene, mesh)
    assert len(estimator.blocks[0]) >= 10 and len(estimator.blocks[1]) >= 3
    found = estimator.estimate(drawn(scene, mesh, shape, params, np.array(motion)), vertices)
    assert np.abs(found - motion).max() <= tolerance, found


def test_the_face_moving_alone_is_no_scene_motion():
    """The face moves and the picture around it moves with it as the mesh predicts: nothing left to send."""
    shape, params, _ = face_at_centre()
    scene = textured(4)
    mesh = SceneMesh.for_params(shape, params, (W, H))
    moved = params.copy()
    moved[4] += 0.05                                   # the head 3 px to the right
    v = shape.project(moved, W, H)
    found = SceneMotion(scene, mesh).estimate(drawn(scene, mesh, shape, moved), v)   # as the mesh predicts
    assert np.abs(found).max() <= 0.35, found


def test_a_plain_wall_tells_nothing():
    shape, params, vertices = face_at_centre()
    plain = np.full((H, W, 3), 90, np.uint8)
    motion = SceneMotion(plain, SceneMesh.for_params(shape, params, (W, H)))
    assert motion.blocks == ([], []) and len(motion.centres) == 0
    assert np.array_equal(motion.estimate(shifted(textured(), 3, 3), vertices), np.zeros((2, 2)))


def test_the_mesh_applies_the_motion_to_its_rings_only():
    shape, params, vertices = face_at_centre()
    mesh = SceneMesh.for_params(shape, params, (W, H))
    still, moved = mesh.vertices(vertices), mesh.vertices(vertices, [[1.5, -2.0], [0.5, 0.5]])
    d = moved - still
    assert np.allclose(d[:mesh.n_inner], 0) and np.allclose(d[mesh.head_ring], (1.5, -2.0))
    assert np.allclose(d[mesh.outer_ring], (0.5, 0.5)) and np.allclose(d[mesh.outer_ring.stop:], 0)
