"""The moderngl renderer through real EGL: render and normalise (Eq. 7) are inverses, determinism, compositing."""
import threading

import cv2
import numpy as np
import pytest

from common.candide import INNER_LIP_LOWER, INNER_LIP_UPPER, default_model
from common.params import FaceParams
from common.projection import FaceShape
from common.renderer import EGL_PACKAGES, Renderer, RendererError, context, egl_error_message
from common.texture_space import TextureConvention
from common.warp import Normaliser
from face_textures import astronaut_face, smooth_pattern

SIZE = 512


def texture_at(warp: Normaliser, texture: np.ndarray) -> np.ndarray:
    """T resampled at the destination pixel centres (u, v) = ((c + .5) / W, (r + .5) / H), the point a
    bilinear texture lookup uses: cv2.resize INTER_LINEAR has exactly that half-pixel mapping."""
    return cv2.resize(texture, warp.size, interpolation=cv2.INTER_LINEAR).astype(np.float64)


def visible_pixels(warp: Normaliser, shape: FaceShape, p, frame_mask: np.ndarray) -> np.ndarray:
    """Destination pixels (in mask order) whose surface point the render shows, decided from geometry.

    A pixel's surface point is its triangle at its barycentric coordinates, moved by Eq. (3) to screen
    position q and depth z (less its triangle's depth offset: the interior layer lies behind the skin). It is
    visible unless another triangle covers q in screen space nearer to the camera (a numpy z-test over all
    triangles; this also drops self-occluded back-facing folds and the interior of a closed mouth). Pixels
    next to an occlusion boundary or the silhouette mix visible and hidden surface in the two bilinear lookups
    (the render's texture lookup and the normaliser's sample of the render), so the visible set is eroded
    by one destination pixel, and q must lie inside the render's face mask eroded by one pixel."""
    tris, offset = warp.triangles, warp.space.depth_offset
    pts = shape.transform(p)
    uv, _ = shape.project_with_depth(p, SIZE, SIZE)
    q = warp.source_coords(uv)
    z = (warp.barycentric * pts[tris[warp.triangle], 2]).sum(1) - offset[warp.triangle]
    a, b, c = (uv[tris[:, k]][None] for k in range(3))
    cross = lambda s, t: s[..., 0] * t[..., 1] - s[..., 1] * t[..., 0]
    det = cross(b - a, c - a)
    ok = np.abs(det) > 1e-9
    det = np.where(ok, det, 1.0)
    qq = q[:, None, :]
    l1, l2 = cross(qq - a, c - a) / det, cross(b - a, qq - a) / det
    l0 = 1 - l1 - l2
    inside = ok & (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
    tz = pts[tris, 2]
    zq = l0 * tz[:, 0] + l1 * tz[:, 1] + l2 * tz[:, 2] - offset
    occluded = (inside & (zq > z[:, None] + 1e-3)).any(1)
    image = np.zeros(warp.mask.shape, np.uint8)
    image[warp.rows, warp.cols] = ~occluded
    image = cv2.erode(image, np.ones((3, 3), np.uint8), borderValue=0)
    core = cv2.erode(frame_mask.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0)
    qi = np.clip(np.floor(q).astype(int), 0, SIZE - 1)
    return image[warp.rows, warp.cols].astype(bool) & core[qi[:, 1], qi[:, 0]].astype(bool)


POSES = {
    "frontal": [0, 0, 0, 0, 0, 0],
    "turn_right": [0, 0.3, 0, 0, 0, 0],
    "nod_down": [0.3, 0, 0, 0, 0, 0],
    "tilted_turned": [-0.25, -0.3, 0.2, 0.15, 0.1, -0.05],
    "small_far": [0.1, 0.25, -0.1, -0.4, -0.3, 0.2],
}


@pytest.fixture(scope="module")
def renderer():
    with Renderer(SIZE, SIZE) as r:
        yield r


@pytest.mark.parametrize("convention", list(TextureConvention))
@pytest.mark.parametrize("texture_name", ["pattern", "astronaut"])
@pytest.mark.parametrize("pose", list(POSES))
def test_normalising_a_render_gives_the_texture_back(renderer, pose, texture_name, convention):
    """THE KEY TEST: normalise(render(T, p), vertices(p)) == T inside the visible mask, in each texture
    convention (the Normaliser and the Renderer of the same convention)."""
    texture = smooth_pattern() if texture_name == "pattern" else astronaut_face()
    shape = FaceShape()
    jaw = {"tilted_turned": 0.4, "nod_down": 0.8}.get(pose, 0.0)                     # the mouth open too
    p = np.r_[POSES[pose], jaw, 0.2, 0, 0, 0, 0]
    renderer.set_texture(texture, convention)
    frame, mask = renderer.render_params(shape, p)
    warp = Normaliser((80, 84), convention=convention)
    vertices, _ = shape.project_with_depth(p, SIZE, SIZE)
    got = warp.vector(frame, vertices).reshape(-1, 3)
    expect = texture_at(warp, texture)[warp.rows, warp.cols]
    visible = visible_pixels(warp, shape, p, mask)
    # the comparison covers nearly the whole face: edges, and in convention 2 a closed mouth's interior
    # (hidden behind the lips), excepted (measured: 0.93-0.94 in convention 1, 0.90-0.94 in 2)
    assert visible.mean() > 0.88
    if jaw and convention == TextureConvention.OPEN_MOUTH_FRONTAL_BOX:
        inside_mouth = np.isin(warp.space.triangles[warp.triangle], INNER_LIP_UPPER + INNER_LIP_LOWER).all(1)
        assert visible[inside_mouth].mean() > 0.5        # the open mouth's interior is compared as well
    err = np.abs(got - expect)[visible]
    # T is resampled twice bilinearly (texture -> render -> normalised) and rounded once; the photo has
    # detail finer than the render's pixel grid at scale -0.4, the smooth pattern has not (measured
    # here, both conventions: pattern mean 0.31-0.35, p99 1.0-1.1; astronaut mean 1.1-2.6, p99 8.6-20)
    mean_tol, p99_tol = (0.6, 2.0) if texture_name == "pattern" else (3.5, 25.0)
    assert err.mean() < mean_tol and np.percentile(err, 99) < p99_tol, (err.mean(), np.percentile(err, 99))


@pytest.mark.parametrize("convention", list(TextureConvention))
def test_pixel_grid_matches_the_normaliser(renderer, convention):
    """Rendering the texture space's reference shape frontally at a Normaliser's destination coordinates, at
    its size, covers exactly its mask (up to pixel centres lying on the silhouette) and shows T at each pixel
    centre: the same triangles, texture coordinates and front-most surface."""
    warp = Normaliser((80, 84), convention=convention)
    texture = smooth_pattern()
    with Renderer(80, 84) as small:
        small.set_texture(texture, convention)
        frame, mask = small.render(warp.destination_coords(), warp.space.reference[:, 2])
    assert (mask != warp.mask).sum() <= 0.002 * warp.n_pixels          # measured: 0
    both = mask & warp.mask
    assert np.abs(frame[both] - texture_at(warp, texture)[both]).max() <= 1.0   # rounding only


def test_orientation_row_zero_is_the_top(renderer):
    """Texture top half red / bottom blue, left half bright: the frontal render has the forehead (top rows)
    red, the chin blue, and the face's image-left side bright."""
    texture = np.zeros((64, 64, 3), np.uint8)
    texture[:32, :, 0] = 255
    texture[32:, :, 2] = 255
    texture[:, :32, 1] = 200
    renderer.set_texture(texture)
    frame, mask = renderer.render_params(FaceShape(), np.zeros(12))
    rows = np.flatnonzero(mask.any(1))
    top, bottom = frame[rows[0] + 3][mask[rows[0] + 3]], frame[rows[-1] - 3][mask[rows[-1] - 3]]
    assert (top[:, 0] > 200).all() and (top[:, 2] < 50).all()
    assert (bottom[:, 2] > 200).all() and (bottom[:, 0] < 50).all()
    middle = rows[len(rows) // 2]
    cols = np.flatnonzero(mask[middle])
    assert frame[middle, cols[5], 1] > 150 and frame[middle, cols[-5], 1] < 50
    # the face sits where Eq. (3) puts it: centred, about half the image height tall at scale 0
    assert abs(0.5 * (rows[0] + rows[-1]) - SIZE / 2) < 0.05 * SIZE
    assert 0.45 < len(rows) / SIZE < 0.5 + 0.01


def test_deterministic_bytes(renderer):
    texture = astronaut_face()
    shape = FaceShape()
    p = np.array([0.1, -0.2, 0.05, 0.1, 0.02, -0.03, 0.3, 0.1, 0.0, 0.2, 0.0, 0.1])
    renderer.set_texture(texture)
    a = renderer.render_params(shape, p)
    b = renderer.render_params(shape, p)
    with Renderer(SIZE, SIZE) as fresh:
        fresh.set_texture(texture)
        c = fresh.render_params(shape, p)
    for x in (b, c):
        assert x[0].tobytes() == a[0].tobytes() and np.array_equal(x[1], a[1])
    assert a[0].flags.writeable and a[0] is not b[0]     # a fresh frame each call, not a shared buffer


def test_background_compositing(renderer):
    rng = np.random.default_rng(3)
    background = rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    renderer.set_texture(smooth_pattern())
    shape = FaceShape()
    p = np.array([0, 0.2, 0, 0, 0.1, 0, 0, 0, 0, 0, 0, 0])
    black, mask = renderer.render_params(shape, p)
    vertices, depth = shape.project_with_depth(p, SIZE, SIZE)
    over, mask2 = renderer.render(vertices, depth, background=background)
    assert np.array_equal(mask, mask2) and 0.05 < mask.mean() < 0.3
    assert np.array_equal(over[~mask], background[~mask])
    assert np.array_equal(over[mask], black[mask])
    assert not black[~mask].any()
    # and back to black when no background is given again
    assert np.array_equal(renderer.render(vertices, depth)[0], black)
    with pytest.raises(ValueError):
        renderer.render(vertices, depth, background=background[:10])


@pytest.mark.parametrize("p", [
    [0, 0.1, 0, 0, 0, 0, 0.3, 0, 0, 0, 0, 0],          # inside the frame
    [0.2, -0.4, 0.1, 0.3, 1.6, -1.5, 0, 0.5, 0, 0, 0, 0],   # cut by the right and bottom edges
    [0, 0, 0, 0, -1.7, 1.6, 0, 0, 0, 0, 0, 0],          # cut by the left and top edges
])
def test_render_region_is_the_full_render_cropped(renderer, p):
    """The analysis-by-synthesis path draws and reads back only the face's box: its pixels and mask are
    byte-identical to the same box of the full render, and the box holds the whole face."""
    shape = FaceShape()
    renderer.set_texture(astronaut_face())
    vertices, depth = shape.project_with_depth(np.array(p, float), SIZE, SIZE)
    full, mask = renderer.render(vertices, depth)
    renderer.render(vertices + 40.0, depth)             # leave something else drawn around the box
    crop, crop_mask, (rows, cols) = renderer.render_region(vertices, depth, margin=6)
    assert crop.shape == (rows.stop - rows.start, cols.stop - cols.start, 3) == crop_mask.shape + (3,)
    assert np.array_equal(crop, full[rows, cols]) and np.array_equal(crop_mask, mask[rows, cols])
    assert crop_mask.sum() == mask.sum() > 0
    assert crop.shape[0] < SIZE or crop.shape[1] < SIZE


def test_render_region_off_the_frame_is_none(renderer):
    vertices, depth = FaceShape().project_with_depth(np.r_[0, 0, 0, 0, 5.0, 0, np.zeros(6)], SIZE, SIZE)
    assert renderer.face_box(vertices) is None and renderer.render_region(vertices, depth) is None


def test_mask_area_is_the_projected_area(renderer):
    """At the frontal pose no triangles overlap: the mask area is the sum of the projected triangle areas."""
    renderer.set_texture(smooth_pattern())
    uv, _ = FaceShape().project_with_depth(np.zeros(12), SIZE, SIZE)
    _, mask = renderer.render_params(FaceShape(), np.zeros(12))
    t = default_model().triangles
    e1, e2 = uv[t[:, 1]] - uv[t[:, 0]], uv[t[:, 2]] - uv[t[:, 0]]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    assert abs(mask.sum() - area) < 0.01 * area


def test_renderers_share_the_context_and_keep_their_own_size(renderer):
    shape, p = FaceShape(), np.array([0, 0.1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0])
    texture = smooth_pattern(128)
    renderer.set_texture(texture)
    big = renderer.render_params(shape, p)[0]
    with Renderer(200, 150) as small:
        assert small.ctx is renderer.ctx is context()
        small.set_texture(texture)
        alone = small.render_params(shape, p)[0]
        assert renderer.render_params(shape, p)[0].tobytes() == big.tobytes()   # uniforms are per frame
        assert small.render_params(shape, p)[0].tobytes() == alone.tobytes()
        assert alone.shape == (150, 200, 3)
    # FaceParams work as p too, and a texture of another size replaces the old one
    renderer.set_texture(smooth_pattern(64))
    params = FaceParams(p)
    assert renderer.render_params(shape, params)[0].shape == (SIZE, SIZE, 3)


def test_one_context_per_rendering_thread(renderer):
    """A Renderer made in a worker thread renders there (the thread's own context) the same bytes; using a
    Renderer from a thread other than its own is refused with a clear error instead of a black frame."""
    shape, p = FaceShape(), np.array([0, 0.2, 0.1, 0, 0, 0, 0.3, 0, 0, 0, 0, 0])
    renderer.set_texture(smooth_pattern())
    here = renderer.render_params(shape, p)[0]
    out = {}

    def worker():
        with Renderer(SIZE, SIZE) as own:
            own.set_texture(smooth_pattern())
            out["frame"] = own.render_params(shape, p)[0]
            out["context"] = own.ctx is not renderer.ctx
        try:
            renderer.render_params(shape, p)
        except RendererError as exc:
            out["error"] = str(exc)

    thread = threading.Thread(target=worker)
    thread.start()
    thread.join()
    assert out["frame"].tobytes() == here.tobytes() and out["context"]
    assert "thread" in out["error"]


def test_bad_inputs(renderer):
    with pytest.raises(ValueError):
        renderer.set_texture(np.zeros((8, 8, 4), np.uint8))
    with pytest.raises(ValueError):
        renderer.render(np.zeros((50, 2)), np.zeros(50))
    r = Renderer(16, 16)
    r.release()
    r.release()
    with pytest.raises(RendererError):
        r.render(np.zeros((113, 2)), np.zeros(113))


def test_egl_error_message_names_the_packages():
    msg = egl_error_message("libEGL.so.1: cannot open shared object file\nNo such file")
    assert "\n" not in msg and "EGL" in msg and "libEGL.so.1" in msg
    for package in ("libegl1", "libgl1", "libegl-mesa0", "libgl1-mesa-dri"):
        assert package in msg.split() and package in EGL_PACKAGES
    assert issubclass(RendererError, RuntimeError)
    assert "install" in egl_error_message()

