"""Issue 15: expressions from the automatic start (bootstrapped enrolment), the search's fold-free bounds, and
eye closure (synthetic blinks, the eyelid check, eyes_closed as a tracked and sent AU)."""
import functools

import numpy as np

from common.landmark_fit import AU_BOUNDS, fold_free, parameter_bounds
from common.params import PAPER_AUS, FaceParams
from common.projection import FaceShape
from demo.benchmarks.tracker import au_errors, track_sequence
from demo.synthetic import make_motion, make_sequence
from encoder.tracker import InitialFit, TrackerConfig

SIZE, FRAMES, SEED = 320, 100, 2
WITH_EYES = PAPER_AUS + ("eyes_closed",)


@functools.lru_cache(maxsize=1)
def talking_head():
    """4 s of the default face talking and blinking (seed 2 moves every AU in its first seconds)."""
    seq = make_sequence(frames=FRAMES, size=SIZE, seed=SEED, au_names=WITH_EYES)
    frames = list(seq.frames)
    seq.close()
    return frames, seq.truth


@functools.lru_cache(maxsize=2)
def automatic(bootstrap: bool):
    frames, truth = talking_head()
    est, results, tracker = track_sequence(frames, (SIZE, SIZE), truth.fps, None, bootstrap=bootstrap,
                                           bounded=bootstrap)
    return au_errors(est, tracker.names, truth.params, truth.names, False), results


def test_automatic_start_follows_the_expressions_better_than_the_landmark_fit_enrolment():
    new, results = automatic(True)
    old, _ = automatic(False)
    assert not any(r.lost for r in results)
    moving = [a for a, e in new["aus"].items() if e["corr"] is not None]
    assert len(moving) >= 5 and "eyes_closed" not in new["aus"]           # the default set: the paper's six
    assert new["aus"]["jaw_drop"]["corr"] > 0.95
    assert new["corr_mean"] > 0.8 and new["corr_min"] > 0.4
    assert new["corr_mean"] > old["corr_mean"] + 0.05                      # the bootstrap is what buys it
    assert new["rx"] < 0.05 and new["ry"] < 0.06


def test_search_stays_in_the_fold_free_box_from_a_start_with_crossed_lips():
    frames, truth = talking_head()
    names = list(truth.names)
    init = InitialFit(FaceParams.from_names(names, truth.params[0]).with_aus(PAPER_AUS), tuple(truth.shape_names),
                      truth.shape)
    _, _, tracker = track_sequence(frames[:30], (SIZE, SIZE), truth.fps, init, enrol_seconds=0.4)
    model = tracker.model
    lo, hi = parameter_bounds(PAPER_AUS)
    p0 = FaceParams.from_names(names, truth.params[30]).with_aus(PAPER_AUS).vector()
    p0[6 + PAPER_AUS.index("upper_lip_raiser")] = -0.4                     # upper lip pushed through the lower
    p0[6 + PAPER_AUS.index("jaw_drop")] = -0.3
    res = model.search.run(model.work(frames[30], p0), p0)
    assert res.iterations >= 1
    for p in res.params_per_iter[1:]:
        assert np.all(p >= lo - 1e-12) and np.all(p <= hi + 1e-12)
        assert fold_free(model.shape.model_points(p[6:]))
    unbounded = TrackerConfig(bounded=False)
    assert not unbounded.bounded and TrackerConfig().bounded


def test_blinks_close_the_eyes_without_changing_the_other_aus():
    plain = FaceShape(au_names=PAPER_AUS)
    eyes = FaceShape(au_names=WITH_EYES)
    a = make_motion(500, 512, 25.0, SEED, "gentle", plain)
    b = make_motion(500, 512, 25.0, SEED, "gentle", eyes)
    np.testing.assert_array_equal(a, b[:, :12])                            # blinks have their own stream
    blink = b[:, 12]
    lo, hi = AU_BOUNDS["eyes_closed"]
    assert lo <= blink.min() and blink.max() <= hi and blink.max() > 0.75
    closings = int(np.sum((blink[1:] > 0.5) & (blink[:-1] <= 0.5)))
    assert 2 <= closings <= 15                                             # 20 s at about 18 a minute
    assert (blink < 0.01).mean() > 0.7                                     # open most of the time
    assert fold_free(eyes.model.shape(["eyes_closed"], [1.0]))
    assert not fold_free(eyes.model.shape(["eyes_closed"], [1.2]))         # lids through each other


def test_eyes_closed_is_tracked_and_travels_in_info_when_chosen():
    from encoder import Encoder, EncoderConfig
    frames, truth = talking_head()
    init = InitialFit(FaceParams.from_names(truth.names, truth.params[0]), tuple(truth.shape_names), truth.shape)
    config = EncoderConfig(TrackerConfig(au_names=WITH_EYES, enrol_seconds=0.2), analysis=False)
    with Encoder((SIZE, SIZE), truth.fps, config, init=init) as enc:
        reports = []
        for frame in frames[:12]:
            reports += enc.encode(frame).frames
    assert enc.info.au_names == WITH_EYES and enc.info.n_params == 13
    assert len(enc.info.quantiser) == enc.info.n_coded == 13 + enc.config.appearance_modes
    sent = [r.params for r in reports if r.params is not None]
    assert len(sent) >= 10 and all(len(p) == 13 for p in sent)
