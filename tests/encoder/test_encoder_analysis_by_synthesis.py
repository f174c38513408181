"""The encoder's analysis-by-synthesis (Sec. II.A, Fig. 1): the face residual over the mask's bounding box equals
the full-frame measures, the learnt threshold, and the QualityLoop's re-initialise / texture-refresh decisions."""
import math

import cv2
import numpy as np
import pytest
import skimage.data

from common.params import PAPER_AUS
from common.projection import FaceShape
from common.quality import psnr, residual_energy, ssim
from encoder.analysis_by_synthesis import (AnalysisBySynthesis, QualityLoop, ResidualThreshold, Verdict,
                                           face_residual, good_fit_error, mask_box)

W = H = 256


def face_texture():
    return cv2.resize(skimage.data.astronaut()[30:230, 150:320], (128, 128), interpolation=cv2.INTER_AREA)


def pose(ry=0.1, jaw=0.3):
    p = np.zeros(6 + len(PAPER_AUS))
    p[1], p[6] = ry, jaw
    return p


@pytest.fixture(scope="module")
def analysis():
    a = AnalysisBySynthesis(W, H, FaceShape(au_names=PAPER_AUS), face_texture())
    yield a
    a.close()


def test_residual_on_the_mask_box_equals_the_full_frame_measures(analysis):
    rng = np.random.default_rng(0)
    rendered, mask = analysis.synthesise(pose())
    source = np.clip(rendered.astype(int) + rng.integers(-20, 21, rendered.shape), 0, 255).astype(np.uint8)
    source[:40] = 255                       # outside the face: must not count
    r = face_residual(source, rendered, mask)
    assert r.valid and r.face_pixels == int(mask.sum())
    assert r.psnr_db == pytest.approx(psnr(source, rendered, mask), abs=1e-9)
    assert r.energy == pytest.approx(residual_energy(source.astype(float), rendered.astype(float), mask), rel=1e-12)
    assert r.ssim == pytest.approx(ssim(source, rendered, mask), abs=1e-5)      # float32 SSIM
    rows, cols = mask_box(mask)
    assert mask[rows, cols].sum() == mask.sum()


def test_uint8_residual_energy_is_the_float_one_exactly():
    rng = np.random.default_rng(1)
    a, b = (rng.integers(0, 256, (37, 53, 3), dtype=np.uint8) for _ in range(2))
    mask = rng.random((37, 53)) > 0.4
    assert residual_energy(a, b, mask) == residual_energy(a.astype(float), b.astype(float), mask)
    assert residual_energy(a[5:30, 7:40], b[5:30, 7:40], mask[5:30, 7:40]) == \
        residual_energy(a[5:30, 7:40].astype(float), b[5:30, 7:40].astype(float), mask[5:30, 7:40])
    with pytest.raises(ValueError):
        residual_energy(a, b, np.zeros((37, 53), bool))


def test_compare_renders_what_the_decoder_draws(analysis):
    rendered, mask = analysis.synthesise(pose(0.2, 0.5))
    same = analysis.compare(rendered, pose(0.2, 0.5))
    assert same.valid and math.isinf(same.psnr_db) and same.ssim == pytest.approx(1.0)
    moved = analysis.compare(rendered, pose(0.25, 0.5))
    assert moved.valid and 10 < moved.psnr_db < 60
    off = analysis.compare(rendered, np.r_[0, 0, 0, 0, 50.0, 0, np.zeros(6)])   # far outside the image
    assert not off.valid


def test_compare_at_512_measures_ssim_at_half_size_like_the_decoder_side():
    """A 512 x 512 frame: SSIM at the reference code's scale 2. The encoder's box (from the vertices,
    aligned to the 2 x 2 grid) and the decoder side's (from the mask) give the same figures as the
    whole frame."""
    a = AnalysisBySynthesis(512, 512, FaceShape(au_names=PAPER_AUS), face_texture())
    try:
        assert a.ssim_scale == 2
        rng = np.random.default_rng(5)
        full, mask = a.synthesise(pose(0.15, 0.2))
        source = np.clip(full.astype(int) + rng.integers(-25, 26, full.shape), 0, 255).astype(np.uint8)
        predicted = a.compare(source, pose(0.15, 0.2))
        measured = face_residual(source, full, mask)
        assert predicted.face_pixels == measured.face_pixels == int(mask.sum())
        assert predicted.psnr_db == measured.psnr_db and predicted.energy == measured.energy
        assert predicted.ssim == pytest.approx(measured.ssim, abs=1e-6)
        assert measured.ssim == pytest.approx(ssim(source, full, mask, scale=2), abs=1e-5)
    finally:
        a.close()


@pytest.mark.parametrize("size", [256, 512])
def test_the_whole_frames_check_measures_the_face_as_compare_does(size):
    """A frame whose whole picture is checked (the scene's watch) is drawn once: the face's figures from that
    render are compare's, with the scene behind the face's feathered edge, at SSIM scale 1 and 2."""
    from common.scene import SceneMesh
    shape = FaceShape(au_names=PAPER_AUS)
    a = AnalysisBySynthesis(size, size, shape, face_texture())
    try:
        rng = np.random.default_rng(size)
        scene = cv2.GaussianBlur(rng.integers(0, 256, (size, size, 3), dtype=np.uint8), (0, 0), 2.0)
        a.set_scene(scene, SceneMesh.for_params(shape, pose(0.1, 0.2), (size, size)))
        full, _ = a.synthesise(pose(0.15, 0.3))
        source = np.clip(full.astype(int) + rng.integers(-25, 26, full.shape), 0, 255).astype(np.uint8)
        for p in (pose(0.15, 0.3), pose(0.05, 0.1)):
            region, frame = a.compare(source, p), a.compare_frame(source, p)
            assert region.valid and frame.face_residual.valid
            assert frame.face_residual.face_pixels == region.face_pixels == int(frame.face.sum())
            assert frame.face_residual.energy == region.energy and frame.face_residual.psnr_db == region.psnr_db
            assert frame.face_residual.ssim == pytest.approx(region.ssim, abs=1e-6)
        moved = a.compare_frame(source, pose(0.05, 0.1))
        assert moved.face_residual.psnr_db < a.compare_frame(source, pose(0.15, 0.3)).face_residual.psnr_db
    finally:
        a.close()


def test_threshold_is_mean_minus_k_std_with_a_floor():
    t = ResidualThreshold.learn([30, 32, 34, 0, float("nan")])     # 0 = not measured, NaN ignored
    assert t.frames == 3 and t.mean_db == pytest.approx(32)
    assert t.psnr_db == pytest.approx(32 - max(3 * t.std_db, 3.0))
    wide = ResidualThreshold.learn([20, 30, 40], k=3, min_margin_db=1.0)
    assert wide.psnr_db == pytest.approx(30 - 3 * np.std([20, 30, 40]))
    with pytest.raises(ValueError):
        ResidualThreshold.learn([0, float("nan")])


def test_good_fit_bound_from_the_tracker_figures():
    assert good_fit_error({"e_good_max": 0.01, "e_bad_p10": 0.51}) == pytest.approx(0.06)
    assert math.isinf(good_fit_error({})) and math.isinf(good_fit_error(None))


def test_bad_fit_below_threshold_reinitialises_once_per_cooldown():
    loop = QualityLoop.for_session(25, [30.0] * 25, {"e_good_max": 0.01, "e_bad_p10": 0.51})
    assert loop.threshold.psnr_db == pytest.approx(27.0)
    assert loop.observe(29.0, 0.5) == Verdict.OK                       # above T: fine whatever the fit
    assert loop.observe(20.0, 0.5) == Verdict.REINITIALISE             # below T, fit bad
    assert loop.observe(20.0, 0.3) == Verdict.BELOW                    # the re-initialised fit: better, it helped
    assert [loop.observe(20.0, 0.3) for _ in range(23)] == [Verdict.BELOW] * 23    # one second of cooldown
    assert loop.observe(20.0, 0.3) == Verdict.REINITIALISE
    assert loop.observe(20.0, 0.3, lost=True) == Verdict.OK            # the tracker's own lost path handles it
    assert loop.observe(0.0, 0.3) == Verdict.OK                        # not measured
    assert loop.reinitialisations == 2 and loop.futile_reinitialisations == 0


def test_a_reinitialisation_that_does_not_help_waits_twice_as_long_for_the_next():
    """A face that stays far from its enrolled look: each re-initialisation finds the same fit, so the wait
    before the next doubles (2, 4, 8 s, then 8 s); a picture back at the threshold brings it back to 1 s."""
    loop = QualityLoop.for_session(25, [30.0] * 25, {"e_good_max": 0.01, "e_bad_p10": 0.51})
    verdicts = [loop.observe(20.0, 0.5) for _ in range(25 * 30)]
    starts = [i for i, v in enumerate(verdicts) if v == Verdict.REINITIALISE]
    assert np.diff(starts).tolist() == [50, 100, 200, 200]             # 2, 4, 8 s, then 8 s again
    assert loop.futile_reinitialisations == len(starts) == loop.as_dict()["futile_reinitialisations"]
    assert loop.observe(29.0, 0.5) == Verdict.OK                       # the picture is back
    assert [loop.observe(20.0, 0.5) for _ in range(25)].count(Verdict.REINITIALISE) == 1   # at the 1-s pace again


def test_lasting_mismatch_with_a_good_fit_refreshes_the_texture_only_when_enabled():
    for enabled in (False, True):
        loop = QualityLoop.for_session(25, [30.0] * 25, {"e_good_max": 0.01, "e_bad_p10": 0.51},
                                       texture_refresh=enabled)
        verdicts = [loop.observe(20.0, 0.02) for _ in range(9)]
        assert verdicts == [Verdict.BELOW] * 9 and loop.reinitialisations == 0
        assert loop.observe(20.0, 0.02) == (Verdict.REFRESH if enabled else Verdict.BELOW)      # the 10th in a row
        assert loop.mismatch_frames == 10
        later = [loop.observe(20.0, 0.02) for _ in range(60)]
        assert later.count(Verdict.REFRESH) == (1 if enabled else 0)                   # two seconds of cooldown


def test_a_dip_shorter_than_the_run_does_not_refresh():
    loop = QualityLoop.for_session(25, [30.0] * 25, None, texture_refresh=True)
    for _ in range(5):
        assert [loop.observe(20.0) for _ in range(9)] == [Verdict.BELOW] * 9
        assert loop.observe(29.0) == Verdict.OK                        # the run is broken
    assert loop.refreshes == 0


def test_a_replay_learns_its_threshold_from_its_first_second():
    loop = QualityLoop.for_session(10, None, None, texture_refresh=True, can_reinitialise=False)
    assert loop.threshold is None
    assert [loop.observe(30.0 + (i % 2)) for i in range(10)] == [Verdict.OK] * 10
    assert loop.threshold is not None and loop.threshold.frames == 10
    assert loop.observe(10.0, 1e9) == Verdict.BELOW                   # cannot re-initialise a replay
