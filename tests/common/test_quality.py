"""PSNR, SSIM and residual energy over the face mask: known values."""
import math

import numpy as np
import pytest
from skimage.metrics import structural_similarity

from common.quality import SSIM_C1, psnr, residual_energy, ssim, ssim_scale


def test_identical_images():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (64, 80, 3), dtype=np.uint8)
    assert psnr(a, a) == math.inf and ssim(a, a) == 1.0 and residual_energy(a, a) == 0.0


def test_psnr_of_a_known_noise_level():
    rng = np.random.default_rng(1)
    a = rng.uniform(60, 200, (256, 256, 3))
    for sigma in (2.0, 5.0, 20.0):
        b = a + rng.normal(0, sigma, a.shape)
        assert abs(psnr(a, b) - 20 * math.log10(255 / sigma)) < 0.1
    # uint8 images: rounding adds 1/12 to the noise variance
    a8 = np.rint(a).astype(np.uint8)
    b8 = np.clip(np.rint(a8 + rng.normal(0, 5.0, a.shape)), 0, 255).astype(np.uint8)
    assert abs(psnr(a8, b8) - 10 * math.log10(255 ** 2 / (25 + 1 / 12))) < 0.1


def test_mask_selects_the_pixels():
    a = np.zeros((40, 40, 3))
    b = a.copy()
    b[:, 20:] = 10.0                                   # the right half differs by 10
    mask = np.zeros((40, 40), bool)
    mask[:, :20] = True
    assert psnr(a, b, mask) == math.inf
    assert residual_energy(a, b, ~mask) == 100.0
    assert psnr(a, b, ~mask) == pytest.approx(20 * math.log10(25.5))
    assert residual_energy(a, b) == 50.0
    assert psnr(a, b) == pytest.approx(10 * math.log10(255 ** 2 / residual_energy(a, b)))
    with pytest.raises(ValueError):
        psnr(a, b, np.zeros((40, 40), bool))
    with pytest.raises(ValueError):
        psnr(a, b[:10])


def test_ssim_of_flat_images_is_the_luminance_term():
    a, b = np.full((32, 32, 3), 100.0), np.full((32, 32, 3), 110.0)
    expect = (2 * 100 * 110 + SSIM_C1) / (100 ** 2 + 110 ** 2 + SSIM_C1)
    assert ssim(a, b) == pytest.approx(expect, abs=1e-9)


def test_ssim_matches_the_reference_implementation():
    """Grey images: the standard SSIM (skimage, Gaussian weights sigma 1.5, population statistics) over
    the interior where both use full windows; RGB images use the BT.601 luma."""
    rng = np.random.default_rng(2)
    base = np.cumsum(np.cumsum(rng.normal(0, 1, (96, 96)), 0), 1)
    a = np.clip(128 + 90 * base / np.abs(base).max(), 0, 255)
    b = np.clip(a + rng.normal(0, 12, a.shape), 0, 255)
    _, ref = structural_similarity(a, b, data_range=255, gaussian_weights=True, sigma=1.5,
                                   use_sample_covariance=False, full=True)
    interior = np.zeros(a.shape, bool)
    interior[8:-8, 8:-8] = True
    assert ssim(a, b, interior) == pytest.approx(ref[interior].mean(), abs=1e-9)
    assert 0.2 < ssim(a, b) < 0.95
    rgb_a = np.stack([a, a, a], -1)
    rgb_b = np.stack([b, b, b], -1)
    assert ssim(rgb_a, rgb_b, interior) == pytest.approx(ssim(a, b, interior), abs=1e-9)
    # more noise, lower SSIM
    assert ssim(a, np.clip(a + rng.normal(0, 30, a.shape), 0, 255)) < ssim(a, b)


def test_ssim_scale_is_the_reference_codes_rule():
    """ssim.m: f = max(1, round(min(H, W) / 256)), halves rounded up as MATLAB does."""
    assert [ssim_scale(w, h) for w, h in ((512, 512), (360, 288), (640, 480), (384, 400), (200, 100),
                                          (1280, 720))] == [2, 1, 2, 2, 1, 3]
    assert ssim_scale(640, 640) == 3                      # 2.5 rounds up


def test_ssim_at_a_scale_is_ssim_of_the_block_means():
    """scale f: the luma's f x f block means (from the top-left corner, the ragged edge dropped) and the
    blocks the mask covers at least by half, then the ordinary SSIM."""
    rng = np.random.default_rng(4)
    base = np.cumsum(np.cumsum(rng.normal(0, 1, (64, 70, 3)), 0), 1)
    a = np.clip(128 + 90 * base / np.abs(base).max(), 0, 255)
    b = np.clip(a + rng.normal(0, 10, a.shape), 0, 255)
    mask = np.zeros((64, 70), bool)
    mask[10:50, 7:61] = True
    luma = lambda x: x @ np.array([0.299, 0.587, 0.114])
    blocks = lambda x: x[:64, :70].reshape(32, 2, 35, 2).mean((1, 3))
    small_mask = blocks(mask.astype(float)) >= 0.5
    expect = ssim(blocks(luma(a)), blocks(luma(b)), small_mask)
    assert ssim(a, b, mask, scale=2) == pytest.approx(expect, abs=1e-9)
    assert ssim(a, b, mask, np.float32, scale=2) == pytest.approx(expect, abs=1e-5)
    assert ssim(a, b, mask, scale=2) != pytest.approx(ssim(a, b, mask), abs=1e-4)   # it is a different measure
    lone = np.zeros((64, 70), bool)
    lone[1, 1] = True
    with pytest.raises(ValueError):
        ssim(a, b, lone, scale=2)                         # one pixel covers no 2 x 2 block by half


def test_outline_mask_is_the_filled_convex_hull_of_the_vertices_at_pixel_centres():
    from common.quality import outline_mask
    square = np.array([[2.0, 3.0], [10.0, 3.0], [10.0, 9.0], [2.0, 9.0], [6.0, 6.0]])   # an inner point too
    m = outline_mask(square, [0, 1, 2, 3, 4], (12, 14))
    rows, cols = np.nonzero(m)
    # pixel (c, r) covers [c, c+1): centres 2.5 .. 9.5 lie inside [2, 10] x [3, 9] (edges to OpenCV's rule)
    assert cols.min() == 2 and cols.max() in (9, 10) and rows.min() == 3 and rows.max() in (8, 9)
    assert m[6, 6] and not m[0, 0] and m.sum() >= 8 * 6
    shifted = outline_mask(square, [0, 1, 2, 3, 4], (12, 14), origin=(2, 3))
    assert shifted[0, 0] and shifted.sum() <= m.sum()
    square[1, 0] = np.nan
    assert not outline_mask(square, [0, 1, 2, 3], (12, 14)).any()


def test_frame_regions_put_each_pixels_error_in_the_face_the_band_around_it_or_the_rest():
    from common.quality import AROUND_FACE_FRACTION, frame_regions
    a = np.zeros((100, 120, 3))
    face = np.zeros((100, 120), bool)
    face[30:70, 40:80] = True                               # 40 px wide: the band is 0.125 x 40 = 5 px
    width = int(round(AROUND_FACE_FRACTION * 40))
    b = a.copy()
    b[face] = 2.0                                           # 3 channels x 4 = 12 per face pixel
    b[30:70, 80:80 + width] = 10.0                          # right beside the face: in the band
    b[0:5, 0:5] = 20.0                                      # a corner: the rest
    r = frame_regions(a, b, face)
    assert r.shape == (3, 2) and r[:, 1].sum() == 100 * 120
    assert r[0].tolist() == [12.0 * 1600, 1600]
    assert r[1, 0] == 300.0 * 40 * width and r[2, 0] == 1200.0 * 25
    assert 40 * width < r[1, 1] < (40 + 2 * width) ** 2 - 1600      # a rounded band all round, no more
    wide = frame_regions(a, b, face, width=60)              # a band 60 px wide reaches the corner (~43 px away)
    assert wide[1, 0] == r[1, 0] + r[2, 0] and wide[2].tolist() == [0.0, 0.0]
    none = frame_regions(a, b, np.zeros_like(face))         # no face: everything is the rest
    assert none[0, 1] == none[1, 1] == 0 and none[2, 0] == pytest.approx(((a - b) ** 2).sum())
