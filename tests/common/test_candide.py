"""Candide-3 loader, parameter vector and Eq. (3) projection."""
import numpy as np
import pytest

from common.candide import MOUTH_TRIANGLES, ModelError, default_model, load_candide, unit_name
from common.params import GLOBAL_NAMES, PAPER_AUS, FaceParams
from common.projection import FaceShape, rotation_matrix, to_model_plane, to_pixels


def test_counts_and_names():
    m = default_model()
    assert (m.n_vertices, len(m.file_triangles), len(m.animation_units), len(m.shape_units)) == (113, 184, 65, 14)
    # the mesh the project draws: the file's faces, then the six that close the mouth opening
    assert len(m.triangles) == 190 and np.array_equal(m.triangles[184:], MOUTH_TRIANGLES)
    assert np.array_equal(m.triangles[:184], m.file_triangles)
    assert m.au_names[:3] == ["upper_lip_raiser", "jaw_drop", "lip_stretcher"]
    assert set(PAPER_AUS) <= set(m.au_names)
    assert {"eyes_closed", "lid_tightener", "nose_wrinkler", "lip_presser", "upper_lid_raiser"} <= set(m.au_names)
    assert m.su_names[0] == "head_height" and "eyes_width" in m.su_names and m.su_names[-1] == "chin_width"
    assert sum(u.auv_number is not None for u in m.animation_units) == 11
    faps = [u for u in m.animation_units if u.fap_number is not None]
    assert len(faps) == 54 and faps[0].name == "open_jaw" and faps[0].fapu == "MNS"
    assert m.au("stretch_l_cornerlip").fapu == "MW" and m.au("close_t_l_eyelid").fapu == "IRISD"
    assert m.au("yaw_l_eyeball").fapu is None
    assert len(m.checksum) == 64


def test_unused_vertices_and_accumulated_units():
    m = default_model()
    assert sorted(set(range(113)) - set(m.used_vertices().tolist())) == [4, 35, 36, 37, 38, 39, 41, 42, 43]
    # inner-lip pairs share coordinates in the neutral shape but jaw drop separates them
    jaw = m.shape(["jaw_drop"], [1.0])
    assert np.allclose(m.vertices[87], m.vertices[40]) and jaw[40, 1] < jaw[87, 1] - 0.1


def test_unit_name_convention():
    assert unit_name("# AUV11 Jaw drop (AU26/27)") == "jaw_drop"
    assert unit_name("# Eyes, width") == "eyes_width"
    assert unit_name("# FAP10 raise_b_lip_lm") == "raise_b_lip_lm"


def test_fapu_positive_and_plausible():
    f = default_model().fapu
    assert f["AU"] == 1e-5
    for k in ("ES", "ENS", "MNS", "MW", "IRISD"):
        assert 0 < f[k] * 1024 < 1.0
    assert f["ES"] > f["MW"] > f["MNS"]


def test_neutral_projection_convention():
    shape = FaceShape()
    v = shape.project(np.zeros(shape.n_params), 512, 512)
    m = default_model()
    assert np.allclose(v[:, 0], 256 + 128 * m.vertices[:, 0])
    assert np.allclose(v[:, 1], 256 - 128 * m.vertices[:, 1])
    # the face covers about half the image height, forehead (vertex 0) above the chin (vertex 10)
    assert 0.4 < (v[10, 1] - v[0, 1]) / 512 < 0.6
    # the face's left (model +x) is on the image right
    assert v[m.au("stretch_l_cornerlip").displacement.any(1)][0, 0] > 256


def test_rotation_order_and_pixels():
    rx, ry, rz = 0.3, -0.2, 0.5
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    assert np.allclose(rotation_matrix(rx, ry, rz), Rz @ Ry @ Rx)
    uv = np.array([[10.0, 20.0], [300.0, 5.0]])
    assert np.allclose(to_pixels(to_model_plane(uv, 640, 480), 640, 480), uv)


def test_scale_and_translation():
    shape = FaceShape()
    p = np.zeros(12)
    base = shape.project(p, 512, 512)
    p[3], p[4] = 0.5, 0.25
    moved = shape.project(p, 512, 512)
    assert np.allclose(moved - 256, 1.5 * (base - 256) + [0.25 * 128, 0])


def test_face_params_named_access():
    p = FaceParams(np.arange(12.0))
    assert p.names[:6] == GLOBAL_NAMES and p.rx == 0 and p.ty == 5 and p["jaw_drop"] == 6
    q = p.replace(rz=0.5, jaw_drop=-1)
    assert q.rz == 0.5 and q["jaw_drop"] == -1 and p.rz == 2
    r = q.with_aus(["jaw_drop", "eyes_closed"])
    assert list(r.vector()) == [0, 1, 0.5, 3, 4, 5, -1, 0]
    with pytest.raises(KeyError):
        p["nope"]


def test_bad_model_file(tmp_path):
    with pytest.raises(ModelError):
        load_candide(tmp_path / "missing.wfm")
    bad = tmp_path / "bad.wfm"
    bad.write_text("# VERTEX LIST:\n3\n0 0\n")
    with pytest.raises(ModelError):
        load_candide(bad)


def _eq3_reference(shape, p):
    """Eq. (3) written out independently: elementary rotations multiplied in numpy, model units (113, 3)."""
    rx, ry, rz = p[:3]
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    r = (np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
         @ np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]))
    pts = shape.model.shape(au_names=shape.au_names, alpha=p[6:], su_names=shape.su_names, sigma=shape.sigma)
    return (1 + p[3]) * pts @ r.T + [p[4], p[5], 0.0]


def test_compiled_projection_equals_eq_3_in_model_units():
    """FaceShape's one compiled pass (single vector, batch, model units, cropped and downsampled pixel grid)
    against Eq. (3) written out independently; a parameter vector of the wrong length is refused."""
    from common.params import PAPER_AUS
    from common.projection import FaceShape, to_pixels, vertex_bounds
    shape = FaceShape(au_names=PAPER_AUS, su_names=("mouth_width", "eyes_height"), sigma=(0.3, -0.2))
    rng = np.random.default_rng(3)
    P = []
    for _ in range(5):
        p = np.r_[rng.uniform(-0.4, 0.4, 3), rng.uniform(-0.2, 0.2), rng.uniform(-0.3, 0.3, 2),
                  rng.uniform(-1, 1, len(PAPER_AUS))]
        P.append(p)
        s = _eq3_reference(shape, p)
        assert np.allclose(shape.transform(p), s, atol=1e-12)
        uv, depth = shape.project_with_depth(p, 640, 480)
        assert np.allclose(uv, to_pixels(s, 640, 480), atol=1e-9) and np.allclose(depth, s[:, 2], atol=1e-12)
        work, _ = shape.project_into(p, 640, 480, origin=(37, 21), factor=3)
        assert np.allclose(work, (uv - (37, 21)) / 3, atol=1e-9)
    batch, batch_depth = shape.project_batch(np.array(P), 640, 480, origin=(37, 21), factor=3)
    for p, b, d in zip(P, batch, batch_depth):
        single, single_depth = shape.project_into(p, 640, 480, origin=(37, 21), factor=3)
        assert np.array_equal(b, single) and np.array_equal(d, single_depth)
    with pytest.raises(ValueError):
        shape.project(np.zeros(5), 640, 480)
    with pytest.raises(ValueError):
        shape.project_batch(np.zeros((2, 5)), 640, 480)
    used = shape.model.used_vertices()
    u0, v0, u1, v1, inside = vertex_bounds(uv, used, (640, 480))
    assert (u0, v0, u1, v1) == (uv[used, 0].min(), uv[used, 1].min(), uv[used, 0].max(), uv[used, 1].max())
    assert inside == int(((uv[used] >= 0) & (uv[used] < (640, 480))).all(1).sum())
    uv[used[3], 1] = np.nan
    assert np.isnan(vertex_bounds(uv, used, (640, 480))[0])


def test_eq_3_jacobian_matches_finite_differences():
    """weak_perspective_jacobian (the landmark fit's Jacobian of Eq. 3) against central differences of
    weak_perspective, for the pose and for a displacement of the points (the mode map M)."""
    from common.projection import rotation_derivatives, weak_perspective, weak_perspective_jacobian
    rng = np.random.default_rng(7)
    points = rng.normal(size=(9, 3))
    pose = np.array([0.3, -0.4, 0.7, 0.15, 0.2, -0.1])
    xy, jac, m = weak_perspective_jacobian(points, pose)
    assert np.allclose(xy, weak_perspective(points, pose)[:, :2])
    h = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        numeric = (weak_perspective(points, pose + d) - weak_perspective(points, pose - d))[:, :2] / (2 * h)
        assert np.allclose(jac[:, :, k], numeric, atol=1e-7), k
    move = rng.normal(size=(9, 3))
    numeric = (weak_perspective(points + h * move, pose) - weak_perspective(points - h * move, pose))[:, :2] / (2 * h)
    assert np.allclose(move @ m.T, numeric, atol=1e-7)
    r, dr = rotation_derivatives(*pose[:3])
    assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)
    assert dr.shape == (3, 3, 3)
