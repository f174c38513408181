"""The closed mouth and the layered openings: the mouth triangles never fold over the legal AUs, convention 2
gives the mouth interior texture area, and in a render the lips and lids cover the interior layer as they close
(through real EGL), while the open mouth is drawn, not a black hole."""
import dataclasses
import itertools

import cv2
import numpy as np
import pytest

from common.candide import EYEBALL_VERTICES, INNER_LIP_LOWER, INNER_LIP_UPPER, MOUTH_TRIANGLES, default_model
from common.landmark_fit import AU_BOUNDS, DEFAULT_AU_BOUND, SU_BOUNDS, fold_free, folded_triangles
from common.projection import FaceShape
from common.renderer import Renderer
from common.texture_space import (INTERIOR_DEPTH, TEXTURE_JAW_DROP, TextureConvention, box_coords,
                                  texture_space)
from common.warp import Normaliser
from face_textures import astronaut_face

MOUTH_AUS = ("jaw_drop", "upper_lip_raiser", "lip_stretcher", "lip_corner_depressor", "lip_presser")
SIZE = 512
POSES = ([0, 0, 0, 0.3, 0, 0.1], [0.2, 0.35, 0, 0.3, 0, 0.1], [-0.2, -0.35, 0.15, 0.3, 0, 0.1])


def signed_areas(points, triangles):
    p = np.asarray(points, float)
    a, b, c = p[triangles[:, 0], :2], p[triangles[:, 1], :2], p[triangles[:, 2], :2]
    return 0.5 * ((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])


def test_the_two_conventions():
    m = default_model()
    one, two = texture_space(m, 1), texture_space(m, TextureConvention.OPEN_MOUTH_FRONTAL_BOX)
    assert texture_space() is two and one.convention == TextureConvention.NEUTRAL_FRONTAL_BOX
    # 1: the neutral s-bar and the file's 184 faces, one layer (the texture of earlier encoders)
    assert np.array_equal(one.reference, m.vertices) and np.array_equal(one.triangles, m.file_triangles)
    assert one.n_front == 184 and not one.depth_offset.any()
    # 2: s-bar with the jaw dropped, the file's faces and the mouth's; the interior (eyeballs, mouth) last
    assert np.array_equal(two.reference, m.shape(["jaw_drop"], [TEXTURE_JAW_DROP]))
    assert len(two.triangles) == 190 and two.n_front == 156
    interior = two.triangles[two.n_front:]
    eyes = np.isin(interior, EYEBALL_VERTICES).any(1)
    assert eyes.sum() == 28 and {tuple(t) for t in interior[~eyes]} == set(MOUTH_TRIANGLES)
    assert not np.isin(two.triangles[:two.n_front], EYEBALL_VERTICES).any()
    assert np.array_equal(two.depth_offset, np.r_[np.zeros(156), np.full(34, INTERIOR_DEPTH)])
    # the same box rule: the drawn vertices fill [M, 1 - M]^2
    assert np.array_equal(two.uv, box_coords(two.reference, m.used_vertices()))
    with pytest.raises(ValueError):
        texture_space(m, 3)


def test_mouth_triangles_never_fold_over_the_legal_au_box():
    """5 levels of each mouth AU over its legal range (AU_BOUNDS, else DEFAULT_AU_BOUND), every combination,
    at the mean shape and at the extremes of the mouth's shape units: no triangle folds; the mouth triangles
    keep the reference's orientation, with area exactly when the mouth is open."""
    m = default_model()
    mouth = np.array(MOUTH_TRIANGLES)
    ref = np.sign(signed_areas(texture_space(m).reference, mouth))
    assert (ref != 0).all()
    levels = [np.linspace(*AU_BOUNDS.get(n, DEFAULT_AU_BOUND), 5) for n in MOUTH_AUS]
    combos = np.array(list(itertools.product(*levels)))
    shapes = [((), ())] + [(("mouth_width", "mouth_vertical_position"), (w, y))
                            for w in SU_BOUNDS["mouth_width"] for y in SU_BOUNDS["mouth_vertical_position"]]
    for su_names, sigma in shapes:
        for alpha in combos:
            s = m.shape(MOUTH_AUS, alpha, su_names, sigma)
            folds = folded_triangles(s)
            assert not (folds >= 184).any(), (su_names, sigma, alpha)      # the mouth triangles never fold
            # (at the extremes of the mouth's shape units, lip_presser -0.5 folds the outer upper lip, file
            # faces 57, 60, 67, 69: the file's mesh, whatever the mouth)
            if not su_names:
                assert fold_free(s) and len(folds) == 0, alpha
            area = signed_areas(s, mouth)
            assert (np.sign(area) * ref >= 0).all(), alpha
            opening = s[list(INNER_LIP_UPPER[1:4]), 1] - s[list(INNER_LIP_LOWER[1:4]), 1]   # 82-84, 87-40, 81-83
            assert (np.abs(area) > 1e-6).all() == (opening > 1e-6).all(), alpha
    # lips pushed through each other turn the mouth triangles over: that is a fold
    for name in ("jaw_drop", "upper_lip_raiser"):
        crossed = folded_triangles(m.shape([name], [-0.3]))
        assert set(range(184, 190)) <= set(crossed.tolist()), (name, crossed)


def test_eye_closure_folds_nothing_and_the_lids_cover_the_eyeballs():
    """Closing the eyes (eyes_closed 0..1, the other bounded AUs at the corners of their box) folds no triangle
    and crosses no lids; fully closed, every point of the eye interior (eyeball and ring triangles) lies under
    the lids' skin triangles, open not."""
    m = default_model()
    space = texture_space(m)
    others = tuple(n for n in AU_BOUNDS if n != "eyes_closed")
    assert AU_BOUNDS.get("eyes_closed", (0.0, 1.0))[1] == 1.0            # 1: the lids meet
    for closed in np.linspace(0.0, 1.0, 11):
        for corner in itertools.product(*[AU_BOUNDS[n] for n in others]):
            s = m.shape(("eyes_closed",) + others, (closed,) + corner)
            assert fold_free(s) and len(folded_triangles(s)) == 0, (closed, corner)
    skin, interior = space.triangles[:space.n_front], space.triangles[space.n_front:]
    eyes = interior[np.isin(interior, EYEBALL_VERTICES).any(1)]
    rng = np.random.default_rng(0)
    weights = rng.dirichlet(np.ones(3), size=(len(eyes), 100))

    def uncovered(s):
        q = np.einsum("tnk,tkd->tnd", weights, s[eyes][:, :, :2]).reshape(-1, 1, 2)
        a, b, c = (s[skin[:, k], :2][None] for k in range(3))
        cross = lambda u, v: u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
        det = cross(b - a, c - a)
        l1, l2 = cross(q - a, c - a) / det, cross(b - a, q - a) / det
        inside = (l1 >= -1e-9) & (l2 >= -1e-9) & (1 - l1 - l2 >= -1e-9)
        return 1.0 - inside.any(1).mean()

    assert uncovered(m.shape(["eyes_closed"], [1.0])) == 0.0
    assert uncovered(m.shape(["eyes_closed"], [0.5])) > 0.05 and uncovered(m.vertices) > 0.3


# ---- in the renderer --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def renderer():
    with Renderer(SIZE, SIZE) as r:
        yield r


def deep_mouth_texels(size=256):
    """Convention 2's mouth-interior texels at least 2 texels from any other: no bilinear lookup on another
    triangle reads them, so a render changes with them only where the mouth interior itself is seen."""
    n = Normaliser((size, size), convention=2)
    mouth = np.isin(n.triangles[n.triangle], INNER_LIP_UPPER + INNER_LIP_LOWER).all(1)
    image = np.zeros((size, size), np.uint8)
    rest = np.zeros((size, size), np.uint8)
    image[n.rows[mouth], n.cols[mouth]] = 1
    rest[n.rows[~mouth], n.cols[~mouth]] = 1
    return image.astype(bool) & ~cv2.dilate(rest, np.ones((5, 5), np.uint8)).astype(bool)


def textures_differing_in(deep, size=256):
    """A smooth texture nowhere black, and the same with the `deep` texels red."""
    y, x = np.mgrid[0:size, 0:size] / size
    base = np.stack([120 + 60 * np.sin(9 * x), 110 + 50 * np.cos(7 * y), 100 + 40 * np.sin(5 * (x + y))], -1)
    base = base.round().astype(np.uint8)
    other = base.copy()
    other[deep] = (250, 20, 20)
    return base, other


def changed_pixels(renderer, shape, p, textures, convention):
    """Where renders at p of the two textures differ, and the first render's face mask."""
    frames = []
    for t in textures:
        renderer.set_texture(t, convention)
        frames.append(renderer.render_params(shape, p))
    (a, mask), (b, _) = frames
    return (np.abs(a.astype(int) - b.astype(int)).max(-1) > 0), mask


@pytest.fixture(scope="module")
def skin_renderer():
    """A renderer of the skin alone: the model without its interior triangles (eyeballs, mouth)."""
    m = default_model()
    skin = dataclasses.replace(m, triangles=m.triangles[~m.interior])
    assert not skin.interior.any() and np.array_equal(texture_space(skin).uv, texture_space(m).uv)
    with Renderer(SIZE, SIZE, skin) as r:
        yield r


@pytest.mark.parametrize("pose", range(len(POSES)))
@pytest.mark.parametrize("opening", ["eyes", "mouth"])
def test_the_interior_shows_only_through_the_openings(renderer, skin_renderer, pose, opening):
    """Convention 2: the render differs from the skin alone only where the skin leaves an opening (the lids
    and the lips cover the interior layer wherever they are), the face mask has no hole there, and with the
    eyes and the mouth closed the two renders are byte-identical. Convention 1 (one layer): with the eyes
    closed the eyeball triangles still show over the lids."""
    texture = np.maximum(astronaut_face(), 16)          # nowhere black, so every drawn pixel tells
    aus = ("eyes_closed", "jaw_drop")
    full_shape, skin_shape = FaceShape(None, aus), FaceShape(skin_renderer.model, aus)
    renderer.set_texture(texture, 2)
    skin_renderer.set_texture(texture, 2)
    # (eyes_closed, jaw_drop): the other opening closed, this one from open to closed
    steps = [(0.0, 0.0), (0.5, 0.0), (0.9, 0.0), (1.0, 0.0)] if opening == "eyes" else [(1.0, 1.0), (1.0, 0.3),
                                                                                       (1.0, 0.05), (1.0, 0.0)]
    for alpha in steps:
        p = np.r_[POSES[pose], alpha]
        (a, mask), (b, skin_mask) = renderer.render_params(full_shape, p), skin_renderer.render_params(skin_shape, p)
        differ = (a != b).any(-1)
        # the skin is drawn as alone; the interior fills exactly the openings the skin leaves (no black in them)
        assert (mask >= skin_mask).all() and np.array_equal(differ, mask & ~skin_mask), alpha
        closed = alpha == (1.0, 0.0)
        assert (not differ.any()) if closed else differ.sum() > 20, (alpha, differ.sum())
    if opening == "eyes":
        renderer.set_texture(texture, 1)
        skin_renderer.set_texture(texture, 1)
        p = np.r_[POSES[pose], 1.0, 0.0]
        (a, _), (b, skin_mask) = renderer.render_params(full_shape, p), skin_renderer.render_params(skin_shape, p)
        assert ((a != b).any(-1) & skin_mask).sum() > 20


@pytest.mark.parametrize("pose", range(len(POSES)))
def test_the_open_mouth_is_drawn_and_the_closed_lips_hide_it(renderer, pose):
    """Convention 2: the open mouth's interior is drawn from the texture (the face mask has no hole between the
    lips, and the deep mouth texels show there), a closed mouth shows none of it; convention 1 leaves the
    hole black."""
    shape = FaceShape(None, ("jaw_drop",))
    textures = textures_differing_in(deep_mouth_texels())
    p_open = np.r_[POSES[pose], 0.8]
    seen, mask = changed_pixels(renderer, shape, p_open, textures, 2)
    uv, _ = shape.project_with_depth(p_open, SIZE, SIZE)
    hole = np.zeros((SIZE, SIZE), np.uint8)
    contour = [*INNER_LIP_UPPER, *INNER_LIP_LOWER[-2:0:-1]]          # 89 82 87 81 88 83 40 84
    cv2.fillPoly(hole, [np.round(uv[contour] - 0.5).astype(np.int32)], 1)
    hole = cv2.erode(hole, np.ones((3, 3), np.uint8)).astype(bool)       # pixels well inside the opening
    assert hole.sum() > 150
    assert mask[hole].all() and seen[hole].mean() > 0.5
    renderer.set_texture(textures[0], 2)
    frame, _ = renderer.render_params(shape, p_open)
    assert frame[hole].max(-1).min() > 50                                  # no black left in the opening
    closed, _ = changed_pixels(renderer, shape, np.r_[POSES[pose], 0.0], textures, 2)
    assert closed.sum() == 0
    renderer.set_texture(textures[0], 1)
    frame1, mask1 = renderer.render_params(shape, p_open)
    assert not mask1[hole].any() and not frame1[hole].any()                # convention 1: the hole, black
