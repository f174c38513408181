"""Texture model (Eq. 8-11), update matrix (App. A) and the AAM search (Sec. IV.C) on a synthetic frame."""
import functools

import numpy as np
import pytest

from common.warp import normaliser
from encoder.aam import AamSearch, AnalysisSynthesis, ModelProjection, WorkingImage
from encoder.texture_model import TextureModel, mirror_permutation, photometric_normalise
from encoder.update_matrix import UpdateMatrix
from synthetic_material import synthetic_sequence

SIZE = 256


def sequence():
    return synthetic_sequence(12, SIZE, 3)


@functools.lru_cache(maxsize=1)
def enrolled():
    """Texture model and U from frames 0, 4, 8 at their true parameters."""
    frames, truth = sequence()
    from common.projection import FaceShape
    shape = FaceShape(None, truth.au_names, truth.shape_names, truth.shape)
    proj = ModelProjection(shape, (SIZE, SIZE))
    norm = normaliser((40, 42))
    idx = [0, 4, 8]
    works = [WorkingImage.from_frame(frames[i]) for i in idx]
    tex = np.stack([norm.vector(w.image, proj.vertices(truth.params[i], w)) for w, i in zip(works, idx)])
    tm = TextureModel.train(tex, 10, mirror_permutation(norm))
    um = UpdateMatrix.train(proj, norm, tm, works, [truth.params[i] for i in idx])
    return proj, norm, tm, um


def test_mirror_permutation_flips_the_standard_image():
    norm = normaliser((40, 42))
    m = mirror_permutation(norm)
    vec = np.random.default_rng(0).uniform(0, 255, norm.vector_length).astype(np.float32)
    img = norm.image_from_vector(vec)
    flipped = norm.image_from_vector(vec[m])
    mask = norm.mask & norm.mask[:, ::-1]
    assert np.allclose(flipped[mask], img[:, ::-1][mask])
    assert np.array_equal(np.sort(m), np.arange(norm.vector_length))   # a permutation
    assert np.array_equal(m[m], np.arange(norm.vector_length))         # an involution


def test_texture_model_training_set_is_mirrored_normalised_and_orthonormal():
    _, norm, tm, _ = enrolled()
    assert tm.n_training == 6 and tm.n_modes == 5                       # 3 frames + mirrors, rank 5
    assert np.allclose(tm.modes @ tm.modes.T, np.eye(tm.n_modes), atol=1e-9)
    assert abs(tm.mean.sum()) < 1e-9                                    # DC removed (Sec. V.A)
    j = np.random.default_rng(1).uniform(0, 255, norm.vector_length)
    jn = photometric_normalise(j)
    assert abs(jn.mean()) < 1e-12 and abs(np.linalg.norm(jn) - 1) < 1e-12
    # the same image with another brightness and contrast analyses identically (Sec. V.A)
    r1, e1 = tm.residual(j)
    r2, e2 = tm.residual(3 * j + 40)
    assert np.allclose(r1, r2) and e1 == pytest.approx(e2)


def test_fused_analysis_matches_eq_8_to_12():
    _, norm, tm, um = enrolled()
    fused = AnalysisSynthesis(tm, um.U)
    j = np.random.default_rng(2).uniform(0, 255, norm.vector_length).astype(np.float32)
    r, e = tm.residual(j)
    e_fused, dp = fused(j)
    assert e_fused == pytest.approx(e, rel=1e-6)
    assert np.allclose(dp, um.U @ r, rtol=1e-6, atol=1e-9)
    e_flat, dp_flat = fused(np.full(norm.vector_length, 7.0, np.float32))  # a flat image: no face
    assert e_flat > 0.5 and np.all(np.isfinite(dp_flat))


def test_update_matrix_shape_and_values():
    proj, norm, tm, um = enrolled()
    assert um.U.shape == (12, norm.vector_length) and um.G.shape == (norm.vector_length, 12)
    assert np.all(np.isfinite(um.U)) and np.all(np.isfinite(um.G))
    assert np.allclose(um.U @ um.G, -np.eye(12), atol=1e-6)             # U = -G^+ (Eq. 23)
    assert um.n_residuals == 20 * 12 * 3                                # Eq. (16)
    assert um.seconds > 0


def test_search_from_a_perturbed_start_lands_on_the_truth():
    frames, truth = sequence()
    proj, norm, tm, um = enrolled()
    search = AamSearch(proj, norm, tm, um.U)
    rng = np.random.default_rng(4)
    f = proj.f
    for i in (2, 6, 10):                                                # frames not in the model
        p_true = truth.params[i]
        delta = np.r_[rng.uniform(-0.06, 0.06, 3), rng.uniform(-0.03, 0.03), rng.uniform(-6, 6, 2) / f,
                      rng.uniform(-0.1, 0.1, 6)]
        work = WorkingImage.from_frame(frames[i])
        res = search.run(work, p_true + delta)
        assert res.error < 0.5 * res.initial_error
        assert all(b < a for a, b in zip(res.errors_per_iter, res.errors_per_iter[1:]))  # Eq. (14)
        # accepted steps, plus the last Delta p that none of k = 1, 2, 3 improved on (Eq. 13)
        assert res.iterations == len(res.errors_per_iter) - 1 + int(res.converged)
        err = np.abs(res.params - p_true)
        assert np.all(err[:3] < 0.02), err[:3]                           # rotations, rad
        assert err[3] < 0.01                                            # scale
        assert np.all(err[4:6] * f < 1.0), err[4:6] * f                  # translation, pixels
        assert res.error <= search.error(work, p_true + delta)


def test_working_image_downsampling_keeps_vertex_coordinates_consistent():
    frames, truth = sequence()
    proj = enrolled()[0]
    norm = normaliser((40, 42))
    full = WorkingImage.from_frame(frames[0])
    half = WorkingImage.from_frame(frames[0], 2, (40, 30, 221, 250))
    assert half.origin == (40, 30) and half.image.shape[:2] == (110, 90)
    a = norm.vector(full.image, proj.vertices(truth.params[0], full))
    b = norm.vector(half.image, proj.vertices(truth.params[0], half))
    # the same face seen at half resolution: the normalised images agree up to resampling blur
    assert np.corrcoef(a, b)[0, 1] > 0.97
