"""AamTracker end to end on a synthetic sequence: tracking, a blank frame flagged lost, recovery, the final model
learnt beside the frame loop."""
import threading
import time

import numpy as np
import pytest

from common.params import FaceParams
from encoder.enrolment import Enrolment
from encoder.tracker import AamTracker, InitialFit, TrackerConfig
from synthetic_material import synthetic_sequence

SIZE = 320


def sequence():
    return synthetic_sequence(16, SIZE, 5)


def tracker_from_truth(truth, enrol_seconds=0.2, **kw):
    init = InitialFit(FaceParams.from_names(truth.names, truth.params[0]), tuple(truth.shape_names), truth.shape)
    return AamTracker(TrackerConfig(enrol_seconds=enrol_seconds, **kw), (SIZE, SIZE), truth.fps, init)


def test_tracks_a_synthetic_sequence_from_frame_0_of_the_truth():
    frames, truth = sequence()
    tracker = tracker_from_truth(truth)
    results = [tracker.track(f) for f in frames]
    assert tracker.enrolled and tracker.final and tracker.enrolment_indices == [0, 1, 2, 3, 4]
    assert not any(r.lost for r in results)
    est = np.array([r.params.vector() for r in results])
    err = np.abs(est - truth.params)[1:]
    f = SIZE / 4
    assert err[:, :3].mean() < 0.02 and err[:, 3].mean() < 0.01 and (err[:, 4:6] * f).mean() < 1.0
    assert all(r.iterations >= 1 for r in results[1:]) and all(r.ms > 0 for r in results)
    assert np.isfinite(tracker.threshold) and max(r.error for r in results) < tracker.threshold
    frame, vertices = tracker.texture_frame
    assert frame.shape == (SIZE, SIZE, 3) and vertices.shape == (113, 2)


def test_blank_frame_is_lost_and_the_tracker_recovers_on_the_next_face_frame():
    frames, truth = sequence()
    tracker = tracker_from_truth(truth)
    for f in frames[:8]:
        assert not tracker.track(f).lost
    held = tracker.track(frames[7]).params.vector()
    blank = tracker.track(np.zeros_like(frames[0]))
    assert blank.lost
    assert np.allclose(blank.params.vector(), held)                      # the last good fit is held
    back = tracker.track(frames[9])
    assert not back.lost and back.recovered
    err = np.abs(back.params.vector() - truth.params[9])
    assert np.all(err[:3] < 0.05) and np.all(err[4:6] * SIZE / 4 < 3)
    nxt = tracker.track(frames[10])
    assert not nxt.lost and not nxt.recovered


def test_automatic_initialisation_enrols_within_the_first_second():
    frames, truth = sequence()
    tracker = AamTracker(TrackerConfig(enrol_seconds=0.2), (SIZE, SIZE), truth.fps)
    results = [tracker.track(f) for f in frames[:8]]
    assert [r.enrolling for r in results] == [True] * 4 + [False] * 4
    assert tracker.final and len(tracker.enrolment_results) == 5
    assert tracker.su_names and len(tracker.sigma) == len(tracker.su_names)
    assert not any(r.lost for r in results[4:])
    err = np.abs(results[-1].params.vector() - truth.params[7])
    assert np.all(err[:3] < 0.1) and np.all(err[4:6] * SIZE / 4 < 5)


@pytest.mark.parametrize("config", [dict(colour=False, n_modes=5), dict(size=(80, 84), n_modes=20),
                                    dict(au_names=("jaw_drop", "lip_stretcher", "eyes_closed"))])
def test_other_design_choices_track_too(config):
    frames, truth = sequence()
    tracker = tracker_from_truth(truth, enrol_seconds=0.12, **config)
    results = [tracker.track(f) for f in frames[:8]]
    assert not any(r.lost for r in results)
    assert tracker.model.texture_model.n_modes <= config.get("n_modes", 10)
    assert tracker.model.update_matrix.U.shape == (6 + len(tracker.au_names), tracker.normaliser.vector_length)
    err = np.abs(results[-1].params.vector()[:6] - truth.params[7, :6])
    assert np.all(err[:3] < 0.03) and np.all(err[4:6] * SIZE / 4 < 1.5)


def test_requested_reinitialisation_keeps_the_better_fit():
    frames, truth = sequence()
    tracker = tracker_from_truth(truth)
    for f in frames[:8]:
        tracker.track(f)
    tracker.reinitialise()
    r = tracker.track(frames[8])
    assert not r.lost
    err = np.abs(r.params.vector()[:6] - truth.params[8, :6])
    assert np.all(err[:3] < 0.03) and np.all(err[4:6] * SIZE / 4 < 1.0)
    assert not tracker.track(frames[9]).recovered                          # one request, one try


def test_a_jump_the_search_cannot_follow_is_caught_by_the_detector():
    frames, truth = sequence()
    tracker = tracker_from_truth(truth, motion_estimation=False)
    for f in frames[:8]:
        tracker.track(f)
    shift = 70                                                            # pixels right, in one frame
    jumped = np.roll(frames[8], shift, axis=1)
    r = tracker.track(jumped)
    assert r.recovered and not r.lost
    expected = truth.params[8].copy()
    expected[4] += shift / (SIZE / 4)
    err = np.abs(r.params.vector()[:6] - expected[:6])
    assert np.all(err[:3] < 0.03) and np.all(err[4:6] * SIZE / 4 < 1.0)


def test_a_final_model_learnt_aside_takes_over_at_its_frame_however_long_the_learning_takes(monkeypatch):
    frames, truth = sequence()
    learn, threads, tracks = Enrolment.from_tracked, [], []
    later = round(0.2 * truth.fps)                     # frames from the window's end (frame 4) to the take-over
    for delay in (0.0, 0.5):
        def slow(self, *args, delay=delay):            # the real learning, in no hurry
            threads.append(threading.get_ident())
            time.sleep(delay)
            return learn(self, *args)
        monkeypatch.setattr(Enrolment, "from_tracked", slow)
        tracker = tracker_from_truth(truth, enrol_aside_seconds=0.2)
        results, final = [], []
        for f in frames:
            results.append(tracker.track(f))
            final.append(tracker.final)
        assert final == [False] * (4 + later) + [True] * (len(frames) - 4 - later)
        assert tracker.enrolment_indices == [0, 1, 2, 3, 4] and not any(r.lost for r in results)
        tracks.append(np.array([r.params.vector() for r in results]))
    assert len(threads) == 2 and threading.get_ident() not in threads
    assert np.array_equal(tracks[0], tracks[1])          # the results depend on the frames, not on the timing
    err = np.abs(tracks[0] - truth.params)[1:]
    assert err[:, :3].mean() < 0.02 and (err[:, 4:6] * SIZE / 4).mean() < 1.0


def test_the_end_of_input_hands_a_model_still_learnt_aside_over():
    frames, truth = sequence()
    tracker = tracker_from_truth(truth, enrol_aside_seconds=2.0)
    for f in frames[:7]:
        tracker.track(f)
    assert tracker.enrolled and not tracker.final
    tracker.finish()
    assert tracker.final and len(tracker.enrolment_results) == 5
    r = tracker.track(frames[7])
    err = np.abs(r.params.vector()[:6] - truth.params[7, :6])
    assert not r.lost and np.all(err[:3] < 0.03) and np.all(err[4:6] * SIZE / 4 < 1.0)
