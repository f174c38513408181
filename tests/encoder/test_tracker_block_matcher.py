"""Sec. VII's block motion estimator: a known integer displacement is recovered exactly."""
import cv2
import numpy as np
import pytest
import skimage.data

from encoder.block_matcher import BlockMatcher


def shifted(image, dx, dy):
    return cv2.warpAffine(image, np.float32([[1, 0, dx], [0, 1, dy]]), (image.shape[1], image.shape[0]),
                          borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("dx,dy", [(0, 0), (1, 0), (0, -1), (7, -3), (-13, 5), (22, 17), (-31, -30), (30, 29)])
def test_recovers_a_known_integer_shift_exactly(dx, dy):
    image = skimage.data.astronaut()
    bm = BlockMatcher(block=64, search_range=32)
    assert bm.set_reference(image, (210, 130))                           # between the astronaut's eyes
    m = bm.estimate(shifted(image, dx, dy))
    assert m.ok and (m.dx, m.dy) == (dx, dy)
    assert m.ssd < 1e-6


def test_grey_frames_and_sizing_from_the_face():
    image = cv2.cvtColor(skimage.data.astronaut(), cv2.COLOR_RGB2GRAY)
    bm = BlockMatcher.for_face(160)
    assert bm.block == 64 and bm.search_range == 32                     # the paper's 64 block, 128 area
    assert bm.set_reference(image, (210, 130))
    m = bm.estimate(shifted(image, -9, 14))
    assert (m.dx, m.dy) == (-9, 14)


def test_block_outside_the_frame_gives_no_reference_and_no_estimate():
    image = skimage.data.astronaut()
    bm = BlockMatcher(64, 32)
    assert not bm.set_reference(image, (10, 10))
    assert not bm.has_reference
    m = bm.estimate(image)
    assert not m.ok and (m.dx, m.dy) == (0, 0)


@pytest.mark.parametrize("dx,dy", [(4, -6), (-18, 10), (0, 2)])
def test_on_a_downsampled_base_level_shifts_come_in_its_units(dx, dy):
    image = skimage.data.astronaut()
    bm = BlockMatcher.for_face(240, base=2)
    assert bm.base == 2 and bm.block == 48
    assert bm.set_reference(image, (210, 130))
    assert abs(bm.centre[0] - 210) <= 4 and abs(bm.centre[1] - 130) <= 4
    m = bm.estimate(shifted(image, dx, dy))
    assert m.ok and (m.dx, m.dy) == (dx, dy)                             # even shifts: exact at base 2


def test_exhaustive_search_equals_a_brute_force_ssd():
    """The compiled search: the least sum of squared differences over the clipped range, the first in row
    order among equals, for 8-bit and float images."""
    from encoder.block_matcher import _search
    rng = np.random.default_rng(7)
    image = rng.integers(0, 4, (40, 50), dtype=np.uint8)              # few levels: ties happen
    block = image[12:20, 15:25].copy()
    for img in (image, image.astype(np.float32)):
        x, y, ssd = _search(img, block.astype(img.dtype), -3, 5, 60, 60)     # clipped to where it fits
        scores = {(xx, yy): float(((img[yy:yy + 8, xx:xx + 10].astype(float) - block) ** 2).sum())
                  for yy in range(5, 40 - 8 + 1) for xx in range(0, 50 - 10 + 1)}
        best = min(scores.values())
        first = min((yy, xx) for (xx, yy), v in scores.items() if v == best)
        assert (x, y) == (first[1], first[0]) and ssd == best
    assert _search(image, block, 45, 0, 60, 10) is None                 # no position fits
