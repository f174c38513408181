"""Geometric normalisation j(i, p) (Eq. 7): standard texture space, front-most triangles, bilinear exactness."""
import dataclasses

import cv2
import numpy as np
import pytest

from common.candide import INNER_LIP_LOWER, INNER_LIP_UPPER, MOUTH_TRIANGLES, default_model
from common.projection import FaceShape
from common.texture_space import TEXTURE_JAW_DROP, TextureConvention, texture_space
from common.warp import MARGIN, Normaliser, extract_texture, normaliser, texture_coords

SIZES = [(40, 42), (80, 84), (160, 168), (256, 256)]


def brute_force_front_most(space, size):
    """Every triangle of the texture space containing each destination pixel centre, and its depth there
    (interpolated z less the triangle's depth offset; independent of Normaliser's per-triangle
    rasterisation: all pixels x all triangles at once)."""
    w, h = size
    pts = space.uv * (w, h)
    y, x = np.mgrid[0:h, 0:w] + 0.5
    p = np.stack([x.ravel(), y.ravel()], 1)[:, None, :]           # (P, 1, 2)
    a, b, c = (pts[space.triangles[:, k]][None] for k in range(3))  # (1, T, 2)
    cross = lambda u, v: u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    det = cross(b - a, c - a)
    ok = np.abs(det) > 1e-12
    det = np.where(ok, det, 1.0)
    l1, l2 = cross(p - a, c - a) / det, cross(b - a, p - a) / det
    inside = ok & (l1 >= -1e-9) & (l2 >= -1e-9) & (1 - l1 - l2 >= -1e-9)
    z = space.reference[space.triangles, 2]                          # (T, 3)
    zp = (1 - l1 - l2) * z[:, 0] + l1 * z[:, 1] + l2 * z[:, 2] - space.depth_offset
    zp = np.where(inside, zp, -np.inf)
    return inside.reshape(h, w, -1), zp.reshape(h, w, -1)


@pytest.mark.parametrize("convention", list(TextureConvention))
def test_texture_coords_fill_unit_square(convention):
    m = default_model()
    space = texture_space(m, convention)
    uv = texture_coords(m, convention)
    assert uv.shape == (113, 2) and np.isfinite(uv).all() and np.array_equal(uv, space.uv)
    used = uv[m.used_vertices()]
    assert used.min() >= MARGIN - 1e-12 and used.max() <= 1 - MARGIN + 1e-12
    assert np.allclose(used.min(0), MARGIN) and np.allclose(used.max(0), 1 - MARGIN)
    # u follows model x (image right), v follows -y (rows down) of the convention's reference shape
    ref = space.reference
    top, chin = np.argmax(ref[:, 1]), np.argmin(ref[:, 1])
    assert uv[top, 1] < 0.05 and uv[chin, 1] > 0.95
    assert np.corrcoef(uv[:, 0], ref[:, 0])[0, 1] > 0.999999
    assert np.corrcoef(uv[:, 1], -ref[:, 1])[0, 1] > 0.999999
    # the reference: convention 1 the neutral s-bar; 2 s-bar with the jaw dropped (and nothing else)
    jaw = m.shape(["jaw_drop"], [TEXTURE_JAW_DROP])
    assert np.array_equal(ref, m.vertices if convention == 1 else jaw)


def test_the_open_mouth_has_texture_area():
    """Convention 2 gives each mouth triangle area in texture space (convention 1: none, a closed line), the
    interior between the lips covers texels at every size, and the rest of the face keeps its layout."""
    m = default_model()
    closed, open_ = texture_space(m, 1), texture_space(m, 2)
    mouth = np.array(MOUTH_TRIANGLES)

    def area(uv, tri):
        a, b, c = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]
        return 0.5 * np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])

    assert np.allclose(area(closed.uv, mouth), 0.0)
    assert (area(open_.uv, mouth) > 1e-4).all()
    assert 0.008 < area(open_.uv, mouth).sum() < 0.02          # about 1 % of the texture square
    for size in SIZES:
        n = Normaliser(size, convention=2)
        in_mouth = np.isin(n.triangles[n.triangle], INNER_LIP_UPPER + INNER_LIP_LOWER).all(1)
        assert in_mouth.sum() >= 0.005 * n.n_pixels, size
        assert not np.isin(Normaliser(size, convention=1).triangle, np.arange(184, 190)).any()
    # the face outside the mouth: same orientation of every triangle, u unchanged, v squeezed by < 4 %
    file_tris = m.file_triangles
    assert np.allclose(open_.uv[:, 0], closed.uv[:, 0])
    assert (area(open_.uv, file_tris) > 0).all()
    assert 0.96 < np.ptp(open_.uv[[0, 7], 1]) / np.ptp(closed.uv[[0, 7], 1]) < 1.0


@pytest.mark.parametrize("size", SIZES)
def test_mask_covers_the_face_without_holes(size):
    n = Normaliser(size)
    w, h = size
    assert n.mask.shape == (h, w) and n.n_pixels == n.mask.sum() and n.vector_length == 3 * n.n_pixels
    assert 0.7 < n.mask.mean() < 0.8
    # every interior used vertex lies on a masked pixel, the mask is one blob without holes (eyes, mouth)
    filled = n.mask.astype(np.uint8).copy()
    cv2.floodFill(filled, None, (0, 0), 2)
    assert not (filled == 0).any()
    count, _ = cv2.connectedComponents(n.mask.astype(np.uint8))
    assert count == 2
    assert np.isfinite(n.barycentric).all() and np.allclose(n.barycentric.sum(1), 1)


def test_same_layout_at_every_size():
    small, large = Normaliser((40, 42)).mask, Normaliser((160, 168)).mask
    down = cv2.resize(large.astype(np.float32), (40, 42), interpolation=cv2.INTER_AREA) > 0.5
    assert (down != small).mean() < 0.03


@pytest.mark.parametrize("convention", list(TextureConvention))
@pytest.mark.parametrize("size", [(80, 84), (160, 168)])
def test_pixels_take_the_front_most_triangle(size, convention):
    m = default_model()
    n = Normaliser(size, convention=convention)
    inside, zp = brute_force_front_most(n.space, size)
    assert np.array_equal(inside.any(-1), n.mask)
    chosen = zp[n.rows, n.cols, n.triangle]
    assert np.array_equal(chosen, zp[n.rows, n.cols].max(-1))
    # the eye region really overlaps: the thin eye-socket triangles lie behind the eyelids along the lid
    # line, so some pixel centres there are covered by several triangles at different depths (measured:
    # convention 1 12 and 38 pixels at 80x84 and 160x168, convention 2 0 and 14)
    overlap = inside.sum(-1)[n.rows, n.cols] > 1
    assert overlap.sum() >= {(1, 80): 10, (1, 160): 30, (2, 80): 0, (2, 160): 10}[(int(convention), size[0])]
    depths = np.sort(zp[n.rows, n.cols][overlap], -1)
    assert (depths[:, -1] > depths[:, -2]).all()
    if convention == 2:                        # where the interior layer overlaps the skin, the skin is shown
        assert (n.triangle[overlap] < n.space.n_front).all()
    # inside the eye openings the eyeball (pupil) triangles are the visible surface, as in a render
    eyeball = np.flatnonzero(np.abs(m.au("yaw_l_eyeball").displacement).sum(1) > 0)
    eyeball_tris = np.flatnonzero(np.isin(n.triangles, eyeball).all(1))
    assert len(eyeball_tris) == 2 and np.isin(n.triangle, eyeball_tris).sum() > 0.001 * n.n_pixels


def test_identity_at_the_standard_shape():
    rng = np.random.default_rng(0)
    n = Normaliser((80, 84))
    image = rng.integers(0, 256, (84, 80, 3), dtype=np.uint8)
    out = n.normalise(image, n.destination_coords())
    assert np.abs(out[n.mask] - image[n.mask]).max() < 0.02   # float32 positions: ~1e-5 px
    assert not out[~n.mask].any()


def test_source_coords_are_piecewise_affine_and_exact():
    n = Normaliser((40, 42))
    angle, scale, shift = 0.3, 3.7, np.array([101.37, 57.81])
    a = scale * np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    vertices = n.destination_coords() @ a.T + shift
    centres = np.stack([n.cols + 0.5, n.rows + 0.5], 1)
    assert np.allclose(n.source_coords(vertices), centres @ a.T + shift, atol=2e-3)


@pytest.mark.parametrize("colour", [True, False])
def test_bilinear_sampling_of_a_ramp_is_exact(colour):
    """A linear ramp is reproduced exactly by bilinear sampling at any sub-pixel position."""
    h, w = 300, 400
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    ramp = np.stack([0.3 * x + 0.2 * y + 5, 0.1 * x + 0.5 * y, 0.4 * x + 7], -1)
    shape = FaceShape()
    n = Normaliser((80, 84), colour=colour)
    for p in ([0, 0, 0, 0, 0.013, -0.021, 0, 0, 0, 0, 0, 0], [0.2, -0.25, 0.1, -0.05, 0.1, 0.05, 0.5, 0, 0, 0, 0, 0]):
        vertices = shape.project(np.array(p, float), w, h)
        src = n.source_coords(vertices) - 0.5                       # pixel index coordinates
        expect = np.stack([0.3 * src[:, 0] + 0.2 * src[:, 1] + 5, 0.1 * src[:, 0] + 0.5 * src[:, 1],
                           0.4 * src[:, 0] + 7], -1)
        if not colour:
            expect = expect @ np.array([0.299, 0.587, 0.114])
            got = n.vector(ramp.astype(np.float32), vertices)
        else:
            got = n.vector(ramp.astype(np.float32), vertices).reshape(-1, 3)
        assert np.abs(got - expect.reshape(got.shape)).max() < 2e-3
    # and a uint8 ramp (value = column index) gives fractional values, not rounded ones
    col = np.tile(np.arange(256, dtype=np.uint8), (64, 1))
    vertices = Normaliser((40, 42)).destination_coords() * 1.5 + (60.3, 1.25)
    n40 = Normaliser((40, 42), colour=False)
    assert np.allclose(n40.vector(col, vertices), n40.source_coords(vertices)[:, 0] - 0.5, atol=1e-3)


def test_vector_layout_and_channels():
    rng = np.random.default_rng(1)
    image = rng.integers(0, 256, (200, 220, 3), dtype=np.uint8)
    vertices = FaceShape().project(np.zeros(12), 220, 200)
    colour, grey = Normaliser((40, 42)), Normaliser((40, 42), colour=False)
    vec = colour.vector(image, vertices)
    assert vec.dtype == np.float32 and vec.shape == (colour.vector_length,)
    img = colour.normalise(image, vertices)
    assert img.shape == (42, 40, 3) and np.array_equal(img[colour.rows, colour.cols].ravel(), vec)
    assert np.array_equal(colour.image_from_vector(vec), img)
    # channel-interleaved: the red samples are the normalisation of the red plane alone
    red = grey.vector(np.ascontiguousarray(image[:, :, 0]), vertices)
    assert np.allclose(vec[0::3], red, atol=1e-4)
    luma = grey.vector(image, vertices)
    assert luma.shape == (grey.n_pixels,)
    assert np.allclose(luma, vec.reshape(-1, 3) @ np.array([0.299, 0.587, 0.114]), atol=1e-2)
    assert np.allclose(colour.vector(image[:, :, 1], vertices).reshape(-1, 3),
                       grey.vector(image[:, :, 1], vertices)[:, None], atol=1e-4)
    with pytest.raises(ValueError):
        colour.image_from_vector(vec[:-1])
    with pytest.raises(ValueError):
        colour.vector(image, vertices[:50])


def test_samples_off_the_image_are_zero():
    image = np.full((100, 100, 3), 200, np.uint8)
    n = Normaliser((40, 42))
    base = n.destination_coords()            # the face exactly on a 40 x 42 patch at the origin
    assert np.allclose(n.vector(image, base), 200)
    assert not n.vector(image, base + 500).any()                     # entirely off the image
    half = n.source_coords(base - (20, 0))[:, 0]
    part = n.vector(image, base - (20, 0)).reshape(-1, 3)[:, 0]
    # bilinear with zeros beyond the edge: pixel centre 0.5 is the first full sample, -0.5 the last zero one
    assert np.allclose(part, 200 * np.clip(half + 0.5, 0, 1), atol=0.05)
    assert (half < -0.5).any() and (half > 0.5).any()
    assert np.isfinite(part).all()


def test_degenerate_triangles_are_harmless():
    m = default_model()
    # vertices 4, 35 and 36 lie on the mid-line: a zero-area triangle in the frontal view
    tris = np.vstack([m.triangles, [[4, 35, 36], [10, 10, 11]]])
    degenerate = dataclasses.replace(m, triangles=tris)
    a, b = Normaliser((40, 42), model=m), Normaliser((40, 42), model=degenerate)
    assert np.array_equal(a.mask, b.mask) and np.isfinite(b.barycentric).all()
    added = np.flatnonzero((b.triangles[:, None] == tris[-2:][None]).all(-1).any(1))
    assert len(added) == 2 and not np.isin(b.triangle, added).any()


def test_extract_texture_fills_outside_the_mask():
    h, w = 300, 300
    y, x = np.mgrid[0:h, 0:w]
    image = np.stack([x % 256, y % 256, np.full_like(x, 90)], -1).astype(np.uint8)
    vertices = FaceShape().project(np.array([0, 0.1, 0.05, 0.1, 0, 0, 0, 0, 0, 0, 0, 0]), w, h)
    texture, mask = extract_texture(image, vertices)
    warp = normaliser((256, 256))
    assert texture.shape == (256, 256, 3) and texture.dtype == np.uint8 and np.array_equal(mask, warp.mask)
    inside = np.clip(np.rint(warp.normalise(image, vertices)), 0, 255).astype(np.uint8)
    assert np.array_equal(texture[mask], inside[mask])
    assert (texture[:, :, 2] == 90).all()           # the fill copies face colours: no black anywhere
    # each filled pixel copies its nearest masked neighbour: the fill is continuous with the edge
    edge = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & ~mask
    jump = np.abs(texture.astype(int) - cv2.blur(texture, (3, 3)).astype(int))[edge].max()
    assert jump < 40


def test_normaliser_cache():
    assert normaliser() is normaliser((40, 42), True)
    assert normaliser((80, 84), False) is not normaliser((80, 84), True)
    assert normaliser((80, 84), False).colour is False


def test_sampling_equals_an_independent_bilinear_interpolation():
    """The compiled sampler against scipy's order-1 spline (bilinear, zero outside the image) at the
    positions `source_coords` gives, on a random RGB image and a grey one."""
    from scipy.ndimage import map_coordinates
    warp = normaliser((40, 42), colour=True)
    rng = np.random.default_rng(11)
    image = rng.uniform(0, 255, (90, 80, 3)).astype(np.float32)
    v = warp.destination_coords() * (1.3, 1.1) + (44.3, 17.8)        # the face partly off the right edge
    v[:, 0] += v[:, 1] * 0.2
    pos = warp.source_coords(v) - 0.5                                 # pixel centres -> array indices
    got = warp.vector(image, v).reshape(-1, 3)
    for c in range(3):
        ref = map_coordinates(image[:, :, c], [pos[:, 1], pos[:, 0]], order=1, mode="grid-constant", cval=0.0)
        assert np.allclose(got[:, c], ref, atol=2e-2)
    assert (pos[:, 0] > 79).any()                                     # some samples do leave the image
    grey = normaliser((40, 42), colour=False)
    g = image[:, :, 1].copy()
    ref = map_coordinates(g, [pos[:, 1], pos[:, 0]], order=1, mode="grid-constant", cval=0.0)
    assert np.allclose(grey.vector(g, v), ref, atol=2e-2)
