"""The 68-point correspondence and the least-squares Candide fit (common/landmark_fit.py)."""
import itertools

import numpy as np
import pytest

from common.candide import default_model
from common.landmark_fit import (AU_BOUNDS, DLIB68_TO_CANDIDE, FIT_SHAPE_UNITS, INNER_51, POINT_WEIGHTS,
                                 candide_points, fit_landmarks, fit_sequence, fold_free, folded_triangles,
                                 normalised_mean_error, project_points)
from common.params import PAPER_AUS, FaceParams
from common.projection import FaceShape

W = H = 512
# iBUG 68 left/right mirror permutation
MIRROR = (list(range(16, -1, -1)) + list(range(26, 16, -1)) + [27, 28, 29, 30] + [35, 34, 33, 32, 31]
          + [45, 44, 43, 42, 47, 46, 39, 38, 37, 36, 41, 40] + [54, 53, 52, 51, 50, 49, 48, 59, 58, 57, 56, 55]
          + [64, 63, 62, 61, 60, 67, 66, 65])


def test_table_covers_every_point_once_with_convex_mixes():
    assert [row[0] for row in DLIB68_TO_CANDIDE] == list(range(68))
    for _, mix, weight, comment in DLIB68_TO_CANDIDE:
        assert abs(sum(a for _, a in mix) - 1.0) < 1e-9 and all(0 <= v < 113 for v, _ in mix)
        assert 0.0 <= weight <= 1.0 and comment
    assert POINT_WEIGHTS[INNER_51[0]:].min() > 0          # every inner point is fitted
    assert POINT_WEIGHTS[:17].sum() <= 1.0 + 1e-9          # the jaw contour barely counts


def test_correspondence_is_left_right_symmetric_and_image_oriented():
    s = default_model().vertices
    pts = candide_points(s)
    mirrored = pts[MIRROR] * [-1, 1, 1]
    np.testing.assert_allclose(mirrored, pts, atol=1e-9)
    img = project_points(FaceParams(), W, H)
    assert img[36, 0] < img[39, 0] < img[42, 0] < img[45, 0]  # image-left eye first, outer to inner
    assert img[48, 0] < img[54, 0] and img[19, 1] < img[37, 1] < img[30, 1] < img[51, 1] < img[57, 1] < img[8, 1]


@pytest.mark.parametrize("pose", [(0, 0, 0, 0, 0, 0), (0.2, -0.25, 0.1, 0.2, 0.1, -0.05),
                                  (-0.3, 0.3, -0.2, -0.3, -0.2, 0.2), (0.1, 0.4, 0.0, 0.0, 0.0, 0.0)])
def test_fit_recovers_pose_from_exact_points(pose):
    rng = np.random.default_rng(1)
    sigma = rng.normal(0, 0.2, len(FIT_SHAPE_UNITS))
    p = FaceParams(np.r_[pose, 0.3, 0.2, 0.1, 0.2, 0.1, 0.2])
    pts = project_points(p, W, H, FIT_SHAPE_UNITS, sigma)
    fit = fit_landmarks(pts, W, H)
    assert fit.residual_px < 0.5
    np.testing.assert_allclose(fit.params.pose[:3], pose[:3], atol=0.03)
    assert abs(fit.params.scale - pose[3]) < 0.03
    # translation within 3 px at this image size (f = 128 px per unit)
    assert np.abs(fit.params.pose[4:] - pose[4:]).max() * 128 * (1 + pose[3]) < 3.0
    assert fit.residuals.shape == (68,) and np.isfinite(fit.residuals).all()


def test_fit_with_noise_stays_close_and_reports_the_noise_level():
    rng = np.random.default_rng(2)
    p = FaceParams([0.1, -0.15, 0.05, 0.1, 0.05, 0.02, 0.4, 0, 0, 0.1, 0, 0])
    pts = project_points(p, W, H) + rng.normal(0, 1.0, (68, 2))
    fit = fit_landmarks(pts, W, H)
    assert 0.5 < fit.residual_px < 1.6
    assert np.abs(fit.params.pose[:3] - p.pose[:3]).max() < 0.06
    assert abs(fit.params["jaw_drop"] - 0.4) < 0.1


def test_fixed_sigma_fits_pose_and_aus_exactly():
    rng = np.random.default_rng(3)
    sigma = rng.normal(0, 0.3, len(FIT_SHAPE_UNITS))
    p = FaceParams([0.15, 0.2, -0.1, 0.05, -0.1, 0.1, 0.5, 0.3, -0.2, 0.1, 0.2, 0.3])
    pts = project_points(p, W, H, FIT_SHAPE_UNITS, sigma)
    fit = fit_landmarks(pts, W, H, sigma=sigma, init=FaceParams())
    np.testing.assert_array_equal(fit.sigma, sigma)
    np.testing.assert_allclose(fit.params.vector(), p.vector(), atol=0.02)
    assert fit.residual_px < 0.05


def test_fit_sequence_shares_one_sigma_and_tracks_each_frame():
    rng = np.random.default_rng(4)
    sigma = rng.normal(0, 0.3, len(FIT_SHAPE_UNITS))
    poses = [FaceParams(np.r_[rng.uniform(-0.3, 0.3, 3), rng.uniform(-0.1, 0.1, 3), rng.uniform(0, 0.4, 6)])
             for _ in range(5)]
    pts = [project_points(p, W, H, FIT_SHAPE_UNITS, sigma) + rng.normal(0, 0.5, (68, 2)) for p in poses]
    fits = fit_sequence(pts, W, H)
    assert len(fits) == 5
    for f, p in zip(fits, poses):
        np.testing.assert_array_equal(f.sigma, fits[0].sigma)
        assert np.abs(f.params.pose[:3] - p.pose[:3]).max() < 0.05
        assert f.residual_px < 1.0
    single = [fit_landmarks(x, W, H) for x in pts]
    assert np.mean([f.residual_px for f in fits]) < np.mean([f.residual_px for f in single]) + 0.3


def test_vertices_and_face_shape_of_a_fit_agree_with_eq3():
    p = FaceParams([0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.2, 0, 0, 0, 0, 0])
    fit = fit_landmarks(project_points(p, W, H), W, H)
    v = fit.vertices(W, H)
    shape = FaceShape(None, PAPER_AUS, fit.su_names, fit.sigma)
    np.testing.assert_allclose(v, shape.project(fit.params.vector(), W, H))
    np.testing.assert_allclose(candide_points(v), project_points(fit.params, W, H, fit.su_names, fit.sigma))


def test_normalised_mean_error():
    b = project_points(FaceParams(), W, H)
    assert normalised_mean_error(b, b) == 0.0
    iod = np.linalg.norm(b[36] - b[45])
    shifted = b + [3.0, 4.0]
    assert normalised_mean_error(shifted, b) == pytest.approx(5.0 / iod)
    jaw_only = b.copy()
    jaw_only[:17] += 50.0
    assert normalised_mean_error(jaw_only, b) == 0.0          # the jaw contour is not averaged


def test_au_bounds_do_not_fold_the_mesh_but_beyond_them_it_folds():
    model = default_model()
    assert len(folded_triangles(model.vertices)) == 0
    corners = itertools.product(*[AU_BOUNDS[n] for n in PAPER_AUS])
    for c in corners:
        assert fold_free(model.shape(PAPER_AUS, c)), c
    assert not fold_free(model.shape(["jaw_drop"], [-0.3]))                        # lips through each other
    assert not fold_free(model.shape(["upper_lip_raiser"], [-0.3]))
    assert len(folded_triangles(model.shape(["brow_lowerer"], [1.0]))) > 0       # brows into the eyes
    assert len(folded_triangles(model.shape(su_names=["eyes_height"], sigma=[-0.4]))) > 0       # the lower lid band


def test_fit_stays_inside_the_bounds():
    p = FaceParams([0, 0, 0, 0, 0, 0, 0.9, 0, 0, 0, 0, 0])
    pts = project_points(p, W, H)
    pts[62:67] += [0, -30.0]      # inner lips pushed through each other: a fold the fit must not follow
    fit = fit_landmarks(pts, W, H)
    for n in PAPER_AUS:
        lo, hi = AU_BOUNDS[n]
        assert lo - 1e-12 <= fit.params[n] <= hi + 1e-12
    assert fold_free(fit.face_shape().model_points(fit.params.alpha))


def test_bad_points_are_rejected():
    with pytest.raises(ValueError):
        fit_landmarks(np.zeros((5, 2)), W, H)
    bad = project_points(FaceParams(), W, H)
    bad[3, 0] = np.nan
    with pytest.raises(ValueError):
        fit_landmarks(bad, W, H)


def test_analytic_jacobian_matches_finite_differences():
    from common.landmark_fit import _LandmarkModel
    rng = np.random.default_rng(5)
    lm = _LandmarkModel(default_model(), PAPER_AUS, FIT_SHAPE_UNITS, POINT_WEIGHTS)
    pose, alpha, sigma = np.array([0.2, -0.3, 0.1, 0.15, 0.05, -0.1]), rng.uniform(0, 0.3, 6), rng.normal(0, 0.3, 11)
    obs = rng.normal(0, 0.5, (len(lm.keep), 2))
    theta = np.concatenate([pose, alpha, sigma])

    def res(th):
        return lm.evaluate(th[:6], th[6:12], th[12:], obs, 1.2)[0]

    _, jp, ja, js = lm.evaluate(pose, alpha, sigma, obs, 1.2)
    analytic = np.hstack([jp, ja, js])
    h = 1e-6
    numeric = np.stack([(res(theta + h * e) - res(theta - h * e)) / (2 * h) for e in np.eye(len(theta))], 1)
    np.testing.assert_allclose(analytic, numeric, atol=1e-6)
