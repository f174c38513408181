"""demo.appearance_ceiling: the oracle textures' bookkeeping on a sequence whose answer is known (a synthetic
talking head's frame and the same frame in dimmer light, in turn, at the truth geometry), drawn with the real
renderer."""
import numpy as np
import pytest

from common.projection import FaceShape
from demo import appearance_ceiling as ac
from tests.synthetic_material import synthetic_sequence


@pytest.fixture(scope="module")
def alternating():
    """Frames A, B, A, B, A, B: frame 0 of a synthetic sequence and the same at 70 % of its light, at frame 0's
    truth parameters."""
    frames, truth = synthetic_sequence(2, 256, 3)
    shape = FaceShape(au_names=truth.au_names, su_names=truth.shape_names, sigma=truth.shape)
    a = frames[0]
    b = np.clip(np.rint(a * 0.7), 0, 255).astype(np.uint8)
    return ac.replay_of([a, b] * 3, [truth.params[0]] * 6, shape, fps=1.0, size=64)


def test_rows_on_two_frames_in_turn(alternating):
    rows = dict(ac.ceilings(alternating, every=(1, 2), modes=(1,), train_s=2.0, lowpass=(64,)))
    held, own = rows["held: the first frame's texture"], rows["the frame's own texture every 1 frames"]
    assert own > held + 3.0                 # B's own texture draws B better than A's does
    # every 2 frames: each B is drawn with the A before it, each A with its own: the held texture exactly
    assert rows["the frame's own texture every 2 frames"] == pytest.approx(held, abs=1e-9)
    # one mode learnt from A and B spans both: the later frames drawn as with their own textures
    assert rows["PCA of the first 2 frames, 1 modes, on the frames after them"] == pytest.approx(own, abs=0.02)
    assert rows["held, on the frames after the first 2"] == pytest.approx(held, abs=1e-9)   # 2 A + 2 B, as all
    assert not any("low-passed" in what for what in rows)    # a correction as fine as the texture is no row


def test_a_change_of_light_is_mostly_caught_by_a_coarse_correction(alternating):
    rows = dict(ac.ceilings(alternating, every=(1,), modes=(), train_s=2.0, lowpass=(8,)))
    held, own = rows["held: the first frame's texture"], rows["the frame's own texture every 1 frames"]
    corrected = rows["held + the frame's difference low-passed to 8x8 texels"]
    assert held + 3.0 < corrected <= own + 0.01


def test_pca_is_orthonormal_and_centred():
    x = np.random.default_rng(0).normal(size=(12, 4, 4, 3)).reshape(12, -1)
    mean, basis, _ = ac.pca(x, 3)                  # the encoder's own (encoder.appearance_capture)
    assert basis.shape == (3, 48) and np.allclose(basis @ basis.T, np.eye(3), atol=1e-9)
    assert np.allclose(mean, x.mean(0))


def test_the_texture_through_av1_costs_bits_and_some_quality(alternating):
    from protocol import scene_video
    if not scene_video.available():
        pytest.skip("this PyAV has no SVT-AV1 encoder or no dav1d decoder")
    rows = ac.ceilings(alternating, every=(1,), modes=(), train_s=2.0, lowpass=(), av1=((1, 20), (2, 20)))
    held, own = rows[0][1], rows[1][1]
    (every1, coded1), (every2, coded2) = [r for r in rows if "through AV1" in r[0]]
    assert "every 1 frames through AV1 at QP 20" in every1 and "every 2 frames" in every2
    assert held + 3.0 < coded1 <= own + 0.01          # B's texture sent: most of its own gain, never more
    assert coded2 < held + 0.5                         # every 2nd frame: B is drawn with A's texture again
    rate = float(every1.split(": ")[1].split(" bit/s")[0])
    assert rate > 0
