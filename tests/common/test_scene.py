"""The scene around the face (common.scene) and its drawing (common.renderer): the mesh reproduces the scene image
at its capture pose, follows the head rigidly, notices folds; the face fades into it only at its outer edge."""
import numpy as np
import pytest
import skimage.data
import cv2

from common.projection import FaceShape
from common.quality import outline_mask, psnr
from common.renderer import Renderer
from common.scene import FACE_RING, NECK_FOLLOW, SceneMesh, feather_map, similarity

W, H = 320, 240


def scene_image():
    return cv2.resize(skimage.data.chelsea(), (W, H), interpolation=cv2.INTER_AREA)


def face_at(shape, **moves):
    p = np.zeros(shape.n_params)
    p[3] = -0.2                                         # the face a little smaller than the frame's default
    for i, name in enumerate(("rx", "ry", "rz", "scale", "tx", "ty")):
        p[i] += moves.get(name, 0.0)
    return p


def test_similarity_recovers_a_rotation_scale_and_shift():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(9, 2)) * 30
    theta, k, t = 0.3, 1.2, np.array([5.0, -7.0])
    a = k * np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    got_a, got_t = similarity(src, src @ a.T + t)
    assert np.allclose(got_a, a) and np.allclose(got_t, t)


def test_the_mesh_draws_the_scene_image_exactly_at_its_capture_pose():
    shape = FaceShape()
    p = face_at(shape)
    v, d = shape.project_with_depth(p, W, H)
    mesh = SceneMesh((W, H), v)
    assert np.array_equal(mesh.vertices(v), mesh.capture) and mesh.folded(v) == 0
    assert mesh.texcoords.min() >= 0 and mesh.texcoords.max() <= 1
    image = scene_image()
    with Renderer(W, H) as r:
        r.set_texture(np.full((8, 8, 3), 200, np.uint8))
        bare, bare_mask = r.render(v, d)
        r.set_scene(image, mesh)
        frame, mask = r.render(v, d)
        assert np.array_equal(mask, bare_mask)                        # the face covers what it covered before
        assert psnr(image, frame, ~mask) > 50                        # the scene, pixel for pixel, around the face
        core = cv2.erode(mask.astype(np.uint8), np.ones((25, 25), np.uint8)) > 0
        assert np.array_equal(frame[core], bare[core])               # inside, the face alone
        edge = mask & ~core
        assert np.abs(frame[edge].astype(int) - bare[edge]).max() > 20   # at the edge it fades into the scene
        r.set_scene(None)
        again, _ = r.render(v, d)
        assert np.array_equal(again, bare)


def test_the_head_ring_moves_rigidly_with_the_head_and_less_below_the_chin():
    shape = FaceShape()
    v0 = shape.project(face_at(shape), W, H)
    mesh = SceneMesh((W, H), v0)
    v1 = v0 + (12.0, -5.0)                                  # the whole face shifted
    moved = mesh.vertices(v1) - mesh.capture
    assert np.allclose(moved[:mesh.n_inner], (12.0, -5.0))
    head = moved[mesh.n_inner:mesh.n_inner + mesh.n_head]
    follow = np.linalg.norm(head, axis=1) / np.hypot(12.0, 5.0)
    top = mesh.capture[mesh.n_inner:mesh.n_inner + mesh.n_head, 1] < v0[list(FACE_RING), 1].mean()
    assert np.allclose(follow[top], 1.0) and follow.min() >= NECK_FOLLOW - 1e-9 and follow.min() < 0.9
    assert np.allclose(moved[mesh.n_inner + mesh.n_head:], 0.0)      # the outer ring and the border stay
    assert mesh.folded(v1) == 0
    assert mesh.folded(v0 + (W * 0.6, 0.0)) > 0                      # the face far away: the warp turns over


def test_the_feather_fades_only_the_outer_edge():
    from scipy.ndimage import binary_fill_holes
    from common.texture_space import texture_space
    space = texture_space()
    f = feather_map(space.uv, space.triangles[:space.n_front], size=128, width=0.05)
    assert f.max() == 1.0 and f.min() == 0.0
    face = f > 0
    assert np.array_equal(binary_fill_holes(face), face)       # no hole in it: the mouth opening is no edge
    band = (f > 0) & (f < 1)
    inner = cv2.erode(face.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0     # 7 texels in from the edge
    assert band.any() and not (band & inner).any() and (f[inner] == 1).all()


def test_a_scene_of_the_wrong_size_is_refused():
    shape = FaceShape()
    mesh = SceneMesh((W, H), shape.project(face_at(shape), W, H))
    with Renderer(W // 2, H) as r, pytest.raises(ValueError, match="scene mesh for"):
        r.set_scene(scene_image(), mesh)
    with pytest.raises(ValueError, match="finite"):
        SceneMesh((W, H), np.full((113, 2), np.nan))


def test_outline_of_the_face_stays_inside_the_head_ring():
    shape = FaceShape()
    v = shape.project(face_at(shape), W, H)
    mesh = SceneMesh((W, H), v)
    face = outline_mask(v, shape.model.used_vertices(), (H, W))
    ring = np.zeros((H, W), np.uint8)
    cv2.fillPoly(ring, [np.round(mesh.capture[mesh.n_inner:mesh.n_inner + mesh.n_head]).astype(np.int32)], 1)
    assert (face & (ring == 0)).sum() == 0
