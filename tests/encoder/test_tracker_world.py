"""The world in front of the camera (issue 17 item 3) on demo.synthetic_world's scenes, automatic start:
a stranger in view, the person away and back, a hand over the mouth, a lasting change of the light."""
import functools
import os

import numpy as np
import pytest

from common.candide import default_model
from encoder import Encoder
from encoder.codec import EncoderConfig
from encoder.landmarks import LandmarkDetector
from encoder.reacquisition import DetectionSchedule
from encoder.relighting import LightingWatch, light_groups
from encoder.tracker import AamTracker, TrackerConfig
from synthetic_material import synthetic_sequence


@functools.lru_cache(maxsize=4)
def world(scene):
    from demo.synthetic_world import make_world
    return make_world(scene)


@functools.lru_cache(maxsize=8)
def tracked(scene, relight=True):
    w = world(scene)
    tracker = AamTracker(TrackerConfig(relight=relight), w.truth.image_size, w.truth.fps)
    return tracker, [tracker.track(f) for f in w.frames]


def centre_error(w, results):
    return w.centre_error([r.vertices for r in results])


def test_two_faces_the_person_stays_tracked_and_is_picked_again_over_the_larger_stranger():
    w = world("two-faces")
    tracker, results = tracked("two-faces")
    back = w.returns()
    assert len(back) == 1
    # the stranger is the largest face when the person comes back: a largest-face re-acquisition takes her
    faces = LandmarkDetector().detect(w.frames[back[0]])
    stranger_centre = w.stranger_vertices[back[0]].mean(0)
    assert len(faces) == 2 and np.linalg.norm(faces[0].points.mean(0) - stranger_centre) < 30
    error, height = centre_error(w, results)
    to_stranger = np.linalg.norm(np.array([r.vertices.mean(0) for r in results]) - w.stranger_vertices.mean(1), axis=1)
    tracked_frames = np.array([not r.lost and not r.enrolling for r in results])
    assert np.all(to_stranger[tracked_frames] > 100)                       # never on the stranger
    on_person = tracked_frames & w.visible & (error < 0.05 * height)
    assert on_person.sum() >= 0.97 * (w.visible & ~np.array([r.enrolling for r in results])).sum()
    assert not any(r.lost for r in results[back[0] + 3:])                  # back within 3 frames, and stays
    assert tracker.final and tracker.enrolment_indices == list(range(25))  # one enrolment, at the start


def test_absent_detection_is_throttled_and_the_track_resumes_in_the_same_session():
    w = world("absent")
    tracker, results = tracked("absent")
    lost = np.array([r.lost for r in results])
    away = ~w.present
    assert lost[away].all() and 0.4 < away.mean() < 0.6
    schedule = tracker.schedule
    assert schedule.looks + schedule.skipped >= lost.sum() - 3                 # every lost frame was scheduled
    assert schedule.looks < 0.4 * lost.sum()                                   # most of them looked at nothing
    error, height = centre_error(w, results)
    for k in w.returns():
        assert not lost[k + 2:k + 30].any() and np.all(error[k + 2:k + 30] < 0.05 * height[k + 2:k + 30])
    assert tracker.enrolment_indices == list(range(25))


def test_absent_encoder_keeps_one_session_and_sends_every_frame():
    w = world("absent")
    setups, reports = 0, []
    with Encoder(w.truth.image_size, w.truth.fps, EncoderConfig(analysis=False, scene=False)) as encoder:
        for frame in w.frames:
            out = encoder.encode(frame)
            setups += out.session_started
            reports += out.frames
        reports += encoder.finish().frames
    assert setups == 1 and [r.source_index for r in reports] == list(range(len(w.frames)))
    sent = np.array([r.params is not None for r in reports])
    assert not sent[~w.present].any() and sent[w.visible].mean() > 0.95


def test_hand_over_the_mouth_the_fit_holds_or_is_lost_never_drifts():
    w = world("occlusion")
    _, results = tracked("occlusion")
    error, height = centre_error(w, results)
    held = np.array([not r.lost for r in results]) & w.occluded
    truth = w.truth.params
    est = np.array([r.params.vector() for r in results])
    assert np.all(error[held] < 0.05 * height[held])
    assert np.all(np.abs(est[held, :3] - truth[held, :3]) < 0.15)
    after = np.flatnonzero(w.occluded)[-1] + 1
    assert not any(r.lost for r in results[after:]) and np.all(error[after + 3:] < 0.03 * height[after + 3:])
    held = np.array([r.held for r in results])
    assert held[w.occluded].mean() > 0.8 and not held[~w.occluded].any()    # the AUs held under the hand
    e = np.array([r.error for r in results])
    assert np.median(e[after + 5:]) < 2 * np.median(e[25:np.flatnonzero(w.occluded)[0]])   # and right after it


def test_residual_level_suspects_a_jump_and_holds_the_aus_for_a_while():
    from encoder.residual_level import ResidualLevel

    level = ResidualLevel(ratio=4.0, floor=0.05, hold_frames=3)
    for e in (0.010, 0.012, 0.011, 0.009, 0.010):
        assert not level.suspect(e, threshold=0.5)
        level.add(e)
    assert level.suspect(0.2, threshold=0.5) and not level.suspect(0.03, threshold=0.5)
    assert not level.suspect(0.02, threshold=0.1)                             # under the floor: 0.05 x 0.1 < 0.02
    p, good = np.arange(12.0), -np.arange(12.0)
    held = [level.hold(p, good) for _ in range(4)]
    assert all(np.array_equal(h, np.r_[p[:6], good[6:]]) for h in held[:3]) and held[3] is None
    level.add(0.01)
    assert level.held == 0 and level.holds == 3 and level.hold(p, None) is None


def test_lasting_light_change_relearns_the_texture_model_and_the_residual_recovers():
    w = world("lighting")
    tracker, results = tracked("lighting")
    _, fixed = tracked("lighting", relight=False)
    e = np.array([r.error for r in results])
    e_fixed = np.array([r.error for r in fixed])
    t = np.arange(len(e)) / w.truth.fps
    before, late = (t >= 1.0) & (t < 2.0), t >= 4.5
    assert [i for i, r in enumerate(results) if r.relit] and sum(r.relit for r in results) == 1
    assert np.median(e[late]) < 3 * np.median(e[before])
    assert np.median(e_fixed[late]) > 10 * np.median(e[before])           # without it, it stays high
    assert not any(r.lost for r in results[25:])
    error, height = centre_error(w, results)
    assert np.all(error[late] < 0.03 * height[late])


def test_lasting_light_change_the_encoder_refreshes_the_texture_and_the_picture_recovers():
    w = world("lighting")
    figures = {}
    for relight in (True, False):
        # (no appearance model: it would learn the new light too, which is not what this test is about)
        config = EncoderConfig(tracker=TrackerConfig(relight=relight), relight_refresh=relight, scene=False,
                               appearance_modes=0)
        reports = []
        with Encoder(w.truth.image_size, w.truth.fps, config) as encoder:
            for frame in w.frames:
                reports += encoder.process(frame).frames
            reports += encoder.flush().frames
            figures[relight] = (encoder.refreshes, np.array([r.psnr_db for r in reports]))
    t = np.arange(len(w.frames)) / w.truth.fps
    before, late = (t >= 1.0) & (t < 2.0), t >= 4.5
    refreshes, psnr = figures[True]
    assert len(refreshes) == 1
    assert np.median(psnr[late]) > np.median(psnr[before]) - 2.0
    assert np.median(figures[False][1][late]) < np.median(psnr[before]) - 10.0
    assert figures[False][0] == []


def test_the_light_watch_stays_quiet_on_a_normal_sequence():
    frames, truth = synthetic_sequence(60, 320, 3)
    tracker = AamTracker(TrackerConfig(), (320, 320), truth.fps)
    results = [tracker.track(f) for f in frames]
    assert tracker.lighting is not None and tracker.lighting.changes == 0 and not any(r.relit for r in results)


def test_light_groups_average_each_channel_over_each_half():
    tracker = AamTracker(TrackerConfig(), (320, 320), 25.0)
    groups = light_groups(tracker.normaliser)
    assert groups.shape == (6, tracker.normaliser.vector_length)
    assert np.allclose(groups.sum(1), 1.0) and np.all((groups > 0).sum(0) == 1)
    j = np.tile(np.array([10.0, 20.0, 40.0], np.float32), tracker.normaliser.n_pixels)
    assert np.allclose(groups @ j, [10, 20, 40, 10, 20, 40])
    watch = LightingWatch(tracker.normaliser, 25.0, settle_s=0.2)
    watch.reference([j] * 3)
    assert not any(watch.observe(j * 1.2) for _ in range(10))                  # 20 %: under the 40 % limit
    fired = [watch.observe(j * 0.5) for _ in range(5)]
    assert fired == [False, False, False, False, True]                         # moved, then settled for 0.2 s
    assert np.allclose(watch.light(watch.settled_textures()[0]), watch._reference)


def test_detection_schedule_looks_on_a_change_or_a_heartbeat():
    schedule = DetectionSchedule(fps=25.0, idle_after_s=0.2, heartbeat_s=0.4)
    empty = np.full((64, 64, 3), 90, np.uint8)
    looks = [schedule.due(empty) for _ in range(30)]
    # the first 0.2 s every frame (the 6th is the first idle one: its thumbnail is new), then every 10th (0.4 s)
    assert looks == [True] * 6 + ([False] * 9 + [True]) * 2 + [False] * 4
    changed = empty.copy()
    changed[16:48, 16:48] = 200
    assert schedule.due(changed) is True and schedule.due(changed) is False  # a change: at once, then quiet
    schedule.found()
    assert schedule.lost_frames == 0 and schedule.scale(240.0) == 0.5 and schedule.scale(60.0) == 1.0
    assert schedule.tracking_scale(200.0, (360, 288)) == 1.0                  # franck.mp4's size: as it was
    assert schedule.tracking_scale(100.0, (360, 288)) is None                 # a small face: upsampled too
    assert schedule.tracking_scale(250.0, (512, 512)) == pytest.approx((360 * 288) ** 0.5 / 512)  # the budget
    assert schedule.tracking_scale(600.0, (2048, 2048)) == 0.2                # the face stays 120 px tall


def test_scaled_detection_finds_the_face_and_its_landmarks_at_full_size():
    frames, _ = synthetic_sequence(16, 320, 5)
    detector = LandmarkDetector()
    full, small = detector.detect(frames[0]), detector.detect_scaled(frames[0], 0.7)
    assert len(full) == len(small) == 1
    assert np.abs(np.array(full[0].box) - np.array(small[0].box)).max() < 12
    assert np.median(np.linalg.norm(full[0].points - small[0].points, axis=1)) < 3
    assert detector.detect_scaled(np.zeros((320, 320, 3), np.uint8), 0.5) == []


@pytest.mark.parametrize("scene", ["two-faces", "absent", "occlusion", "lighting"])
def test_world_scenes_have_their_events(scene):
    w = world(scene)
    assert len(w.frames) == len(w.truth.params) == len(w.visible) and w.frames[0].shape == (512, 512, 3)
    if scene in ("two-faces", "absent"):
        assert 0 < w.present.sum() < len(w.present) and np.all(w.present[w.visible])
    if scene == "occlusion":
        assert w.occluded.sum() == 25
    if scene == "lighting":
        assert w.gain[0] == 1.0 and w.gain[-1] < 0.7
    if scene == "two-faces":
        assert w.stranger is not None and w.stranger_vertices.shape == w.truth.vertices.shape


FRANCK = os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "data", "franck.mp4")


needs_franck = pytest.mark.skipif(not os.path.exists(FRANCK),
                                  reason="../shared/data/franck.mp4 (the real test video) is not here")


@functools.lru_cache(maxsize=1)
def franck(n=300):
    """franck.mp4's first n frames, its size and rate, and the tracker's results on them as they are."""
    from encoder.sources import open_source

    with open_source(FRANCK) as source:
        frames = [f for _, f in zip(range(n), source)]
        size, fps = source.size, source.fps
    tracker = AamTracker(TrackerConfig(), size, fps)
    return frames, size, fps, [tracker.track(f) for f in frames]


@pytest.mark.slow
@needs_franck
def test_franck_hand_over_the_mouth_holds_the_fit_on_the_face():
    from demo.synthetic_world import hand

    frames, size, fps, clean = franck()
    used = default_model().used_vertices()
    covered = np.zeros(len(frames), bool)
    covered[100:125] = True                                                   # one second
    material = [hand(f.copy(), clean[i].vertices, used) if covered[i] else f for i, f in enumerate(frames)]
    tracker = AamTracker(TrackerConfig(), size, fps)
    results = [tracker.track(f) for f in material]
    centre = np.array([r.vertices.mean(0) for r in results])
    reference = np.array([r.vertices.mean(0) for r in clean])
    height = np.array([np.ptp(r.vertices[used, 1]) for r in clean])
    off = np.linalg.norm(centre - reference, axis=1) / height
    held = covered & ~np.array([r.lost for r in results])
    assert np.all(off[held] < 0.05) and not any(r.lost for r in results[125:])
    assert np.all(off[130:] < 0.02)                                           # and back on the clean track


@pytest.mark.slow
@needs_franck
def test_franck_lasting_light_change_relearns_once_and_the_residual_recovers():
    from demo.synthetic_world import relit

    frames, size, fps, clean = franck()
    material = relit(frames, 4.0, fps)
    errors = {}
    for relight in (True, False):
        tracker = AamTracker(TrackerConfig(relight=relight), size, fps)
        results = [tracker.track(f) for f in material]
        assert not any(r.lost for r in results)
        errors[relight] = np.array([r.error for r in results])
        assert sum(r.relit for r in results) == (1 if relight else 0)
    e_clean = np.array([r.error for r in clean])
    assert np.median(errors[True][180:]) < 1.5 * np.median(e_clean[180:])
    assert np.median(errors[False][180:]) > 2.5 * np.median(e_clean[180:])


@pytest.mark.slow
@needs_franck
def test_franck_leaves_and_comes_back_the_track_resumes_with_the_same_model():
    from demo.synthetic_world import without_person

    frames, size, fps, _ = franck()
    away = np.zeros(len(frames), bool)
    away[100:200] = True
    tracker = AamTracker(TrackerConfig(), size, fps)
    material = without_person(frames, away)
    results = [tracker.track(f) for f in material[:100]]
    model, enrolled = tracker.model, list(tracker.enrolment_indices)
    results += [tracker.track(f) for f in material[100:]]
    lost = np.array([r.lost for r in results])
    assert lost[away].all() and not lost[30:100].any()
    assert not lost[202:].any()                                               # back within 2 frames
    assert tracker.model is model and tracker.enrolment_indices == enrolled        # no new enrolment
    assert tracker.schedule.looks < 0.4 * away.sum()


def test_reacquire_threshold_lies_between_good_and_wrong_fits():
    from encoder.reacquisition import reacquire_threshold
    info = {"e_good_max": 0.01, "e_bad_p10": 1.01}
    assert reacquire_threshold(0.5, info, 0.25) == pytest.approx(0.26)
    assert reacquire_threshold(0.2, info, 0.25) == 0.2                     # never above the lost threshold
    assert reacquire_threshold(0.5, {}, 0.25) == 0.5                       # no enrolment figures: the threshold
