"""The compiled residual pass (common.fused_quality) gives common.quality's figures: the squared error exactly,
SSIM at every scale to 2e-6, on boxes inside the frame, at its edges and smaller than the window."""
import numpy as np
import pytest

from common.fused_quality import box_figures
from common.quality import residual_energy, ssim


def smooth_pair(rng, h, w):
    base = np.cumsum(np.cumsum(rng.normal(0, 1, (h, w, 3)), 0), 1)
    a = np.clip(128 + 90 * base / np.abs(base).max(), 0, 255).astype(np.uint8)
    b = np.clip(a + rng.normal(0, 12, a.shape), 0, 255).astype(np.uint8)
    return a, b


@pytest.mark.parametrize("scale", [1, 2, 3])
@pytest.mark.parametrize("box", [(slice(20, 95), slice(31, 120)),      # inside the frame
                                 (slice(0, 64), slice(90, 160)),       # on the top and right edges
                                 (slice(40, 47), slice(10, 19))])      # smaller than the 11 x 11 window
def test_figures_equal_the_reference_measures(scale, box):
    rng = np.random.default_rng(scale * 7 + box[0].start)
    source, other = smooth_pair(rng, 120, 160)
    rendered = other[box]
    mask = rng.random(rendered.shape[:2]) > 0.3
    crop = source[box]
    sse, n, s = box_figures(source, box, rendered, mask, scale)
    assert n == int(mask.sum())
    assert sse / (3 * n) == residual_energy(crop, rendered, mask)
    try:
        expect = ssim(crop, rendered, mask, np.float64, scale)
    except ValueError:                                  # no block of the scale half covered: full size
        expect = ssim(crop, rendered, mask, np.float64)
    assert s == pytest.approx(expect, abs=2e-6)
    assert s != pytest.approx(1.0, abs=1e-3)            # the images differ: a real comparison


def test_rgba_rendering_and_its_alpha_mask():
    """The encoder passes the renderer's RGBA read-back with its alpha as the mask."""
    rng = np.random.default_rng(3)
    source, other = smooth_pair(rng, 80, 90)
    box = (slice(10, 70), slice(6, 88))
    rgba = np.dstack([other[box], np.where(rng.random((60, 82)) > 0.5, 255, 0).astype(np.uint8)])
    sse, n, s = box_figures(source, box, rgba, rgba[:, :, 3], 2)
    mask = rgba[:, :, 3] > 0
    assert (sse, n) == (int(round(residual_energy(source[box], other[box], mask) * 3 * mask.sum())), int(mask.sum()))
    assert s == pytest.approx(ssim(source[box], other[box], mask, np.float64, 2), abs=2e-6)


def test_identical_images_and_an_empty_mask():
    rng = np.random.default_rng(4)
    source, _ = smooth_pair(rng, 50, 50)
    box = (slice(5, 45), slice(5, 45))
    mask = np.ones((40, 40), bool)
    assert box_figures(source, box, source[box], mask, 2) == (0, 1600, pytest.approx(1.0, abs=1e-6))
    sse, n, s = box_figures(source, box, source[box], np.zeros((40, 40), bool), 2)
    assert (sse, n) == (0, 0) and np.isnan(s)


def test_a_sliver_falls_back_to_full_size_ssim():
    """One masked pixel covers no 2 x 2 block by half: SSIM is then measured at full size."""
    rng = np.random.default_rng(5)
    source, other = smooth_pair(rng, 40, 40)
    box = (slice(0, 40), slice(0, 40))
    mask = np.zeros((40, 40), bool)
    mask[20, 21] = True
    _, n, s = box_figures(source, box, other, mask, 2)
    assert n == 1 and s == pytest.approx(ssim(source, other, mask, np.float64), abs=2e-6)


def test_bad_input_is_refused():
    source = np.zeros((20, 20, 3), np.uint8)
    box = (slice(0, 10), slice(0, 10))
    with pytest.raises(ValueError):
        box_figures(source, box, np.zeros((9, 10, 3), np.uint8), np.ones((10, 10), bool))
    with pytest.raises(ValueError):
        box_figures(source, box, np.zeros((10, 10, 3)), np.ones((10, 10), bool))            # float rendering
    with pytest.raises(ValueError):
        box_figures(source, (slice(0, 12), slice(0, 10)), np.zeros((10, 10, 3), np.uint8), np.ones((10, 10), bool))


def test_the_alpha_channel_as_the_mask():
    """mask=None: the face mask is the RGBA rendering's alpha (the renderer's read-back, as the encoder
    measures it), with the same figures as that alpha passed as the mask."""
    rng = np.random.default_rng(6)
    source, other = smooth_pair(rng, 70, 80)
    box = (slice(4, 66), slice(10, 78))
    rgba = np.dstack([other[box], np.where(rng.random((62, 68)) > 0.4, 255, 0).astype(np.uint8)])
    assert box_figures(source, box, rgba, None, 2) == box_figures(source, box, rgba, rgba[:, :, 3] > 0, 2)
    with pytest.raises(ValueError):
        box_figures(source, box, rgba[:, :, :3], None, 2)                 # no alpha channel
