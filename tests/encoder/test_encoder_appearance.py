"""The appearance model in the stream (issue 15 item 3): learnt by the encoder from the session's first seconds,
chosen by measured rate-distortion, sent once, its coefficients coded with every frame; the decoder draws exactly
what the encoder's analysis-by-synthesis measured, and the face it shows follows what the one-time texture cannot
(here a light that brightens and dims)."""
import cv2
import numpy as np
import pytest

from common.appearance import AppearanceModel
from common.params import PAPER_AUS
from common.projection import FaceShape
from decoder.codec import AppearanceArrived
from encoder import Encoder, EncoderConfig
from encoder.analysis_by_synthesis import face_residual
from encoder.appearance_capture import (LEARN_AT_S, MIN_MODE_TILE, MODE_SCALES, PICTURE_QUALITIES, RELEARN_EVERY_S,
                                       SIZES, AppearanceLearner, LearningOutcome, pca)
from encoder.tracker import TrackerConfig
from decoder import Decoder
from protocol.keys import MessageKind
from protocol.messages import CODEC_NAMES, AppearanceMessage, decode_message
from synthetic_material import synthetic_sequence
from codec_material import outline, run_pair, truth_start

SIZE, FRAMES = 256, 250


def flickering(frames):
    """The frames under a light whose gain swings by +-25 % with a period of 23 frames."""
    gain = 1.0 + 0.25 * np.sin(2.0 * np.pi * np.arange(len(frames)) / 23.0)
    return [np.clip(f * g, 0, 255).astype(np.uint8) for f, g in zip(frames, gain)]


def pair(frames, truth, modes):
    config = EncoderConfig(TrackerConfig(enrol_seconds=0.2), hysteresis=2.0, appearance_modes=modes,
                           appearance_in_background=False)     # deterministic: the model from the frame it is due
    with Encoder((SIZE, SIZE), truth.fps, config, init=truth_start(truth)) as enc, Decoder() as dec:
        reports, rendered, events, packets = run_pair(frames, enc, dec)
        worst = max(abs(face_residual(frames[reports[r.frame.seq].source_index], r.rgb, outline(enc, r)).psnr_db
                        - reports[r.frame.seq].psnr_db) for r in rendered)
        return enc, reports, rendered, events, packets, worst


@pytest.fixture(scope="module")
def flicker():
    frames, truth = synthetic_sequence(FRAMES, SIZE, 4)
    frames = flickering(frames)
    return frames, truth, pair(frames, truth, 4), pair(frames, truth, 0)


def test_the_model_is_sent_once_learnt_and_the_decoder_draws_what_the_encoder_measured(flicker):
    frames, truth, (enc, reports, rendered, events, packets, worst), _ = flicker
    learnt_at = int(round(LEARN_AT_S * truth.fps))
    sent = [decode_message(p.data) for p in packets if p.kind is MessageKind.APPEARANCE]
    assert len(sent) == 1 and isinstance(sent[0], AppearanceMessage) and sent[0].number == 0
    model = sent[0]
    assert enc.info.appearance_modes == 4 and 1 <= model.n_modes <= 4
    assert model.first_seq == enc.appearance_sent[0] and learnt_at <= model.first_seq <= learnt_at + 2
    arrived = [e for e in events if isinstance(e, AppearanceArrived)]
    assert len(arrived) == 1 and arrived[0].first_seq == model.first_seq
    assert np.array_equal(arrived[0].model.modes, enc.appearance.model.modes)     # the decoder's copy = the encoder's
    # before the model: zeros; from its first frame: coefficients, and the decoder's picture is the prediction
    coeffs = {r.frame.seq: r.frame.appearance for r in rendered}
    assert all(not np.any(coeffs[s]) for s in coeffs if s < model.first_seq)
    assert np.mean([np.any(coeffs[s][:model.n_modes]) for s in coeffs if s >= model.first_seq]) > 0.8
    assert all(np.array_equal(coeffs[s], reports[s].appearance) for s in coeffs)
    assert worst == 0.0
    # the learning that came due is on record, with the model it sent
    [learning] = enc.appearance_learnings
    assert learning.outcome == LearningOutcome.SENT and learning.message_bytes == len(
        next(p for p in packets if p.kind is MessageKind.APPEARANCE).data)
    assert learning.at_s == pytest.approx(learnt_at / truth.fps) and learning.choice == enc.appearance_choice
    assert learning.as_dict()["modes"] == model.n_modes and "sent, " in learning.describe()


def test_the_model_follows_a_changing_light_that_the_one_time_texture_cannot(flicker):
    frames, truth, (enc, reports, *_), (plain, plain_reports, *_) = flicker
    first = enc.appearance_sent[0]
    with_model = np.mean([reports[s].psnr_db for s in reports if s >= first])
    without = np.mean([plain_reports[s].psnr_db for s in plain_reports if s >= first])
    assert with_model > without + 3.0, (with_model, without)
    c = enc.appearance_choice
    assert c.gain_db > 3.0 and c.rate_bps <= enc.config.appearance_budget_bps
    assert plain.info.appearance_modes == 0 and plain.appearance_choice is None


def test_every_candidate_is_measured_coded_at_each_picture_quality(flicker):
    frames, truth, (enc, reports, rendered, events, packets, worst), _ = flicker
    model = next(decode_message(p.data) for p in packets if p.kind is MessageKind.APPEARANCE)
    codec = CODEC_NAMES[model.codec]
    c = enc.appearance_choice
    assert codec == enc._learner.codec and c.quality in PICTURE_QUALITIES[codec]
    assert (c.size, c.n_modes, c.mode_scale) == (model.width, model.n_modes, model.mode_scale)
    qualities = PICTURE_QUALITIES[codec]
    tried = {}
    for size, k, scale, quality, gain, rate in c.candidates:
        tried.setdefault((size, k, scale), []).append((quality, rate))
    # every size, number of modes and mode scale (tiles of at least MIN_MODE_TILE) at the middle quality
    assert {key[0] for key in tried} == set(SIZES)
    assert {key for key in tried if key[1]} == {(size, k, scale) for size in SIZES for k in (2, 4)
                                                for scale in MODE_SCALES
                                                if size % scale == 0 and size // scale >= MIN_MODE_TILE}
    assert all([q for q, _ in v] == [qualities[len(qualities) // 2]] for key, v in tried.items()
               if key != (c.size, c.n_modes, c.mode_scale))
    # ... and every quality for the best of them, each picture coded: the finer costs more
    finest = sorted(tried[c.size, c.n_modes, c.mode_scale])
    assert [q for q, _ in finest] == sorted(qualities) and finest[-1][1] > finest[0][1]


def test_modes_sent_smaller_come_back_at_the_mean_size_as_the_decoder_upsamples_them():
    rng = np.random.default_rng(2)
    mean = rng.uniform(60, 200, (24, 24, 3)).astype(np.float32)
    modes = np.stack([cv2.resize(rng.normal(0, 3.0, (4, 4, 3)).astype(np.float32), (24, 24),
                                 interpolation=cv2.INTER_LINEAR) for _ in range(5)])      # smooth modes
    model = AppearanceModel(mean, modes)
    picture = model.picture(scale=2)                  # the mean, then 2 blocks of 2 x 2 tiles of 12 x 12
    assert picture.shape == (24, 72, 3) and np.all(picture[12:, 48:60] == 128) and np.all(picture[:, 60:] == 128)
    back = AppearanceModel.from_picture(picture, model.gains(2), scale=2)
    assert back.modes.shape == modes.shape and np.array_equal(back.mean, np.rint(mean))
    err = np.abs(back.modes - modes)[:, 2:-2, 2:-2].max()       # smooth modes survive the round trip
    assert err < 0.15 * np.abs(modes).max(), err
    with pytest.raises(ValueError):
        AppearanceModel.from_picture(picture[:, :70], model.gains(2), scale=2)     # not 3 tiles wide


def test_a_model_learnt_in_the_background_is_drawn_exactly_as_measured(flicker):
    frames, truth, (sync, sync_reports, *_), _ = flicker
    config = EncoderConfig(TrackerConfig(enrol_seconds=0.2), hysteresis=2.0, appearance_modes=4)
    due = int(round(LEARN_AT_S * truth.fps))
    with Encoder((SIZE, SIZE), truth.fps, config, init=truth_start(truth)) as enc, Decoder() as dec:
        def learnt_meanwhile(frames):    # as if the learning had finished a few frames after it started
            for i, frame in enumerate(frames):
                if i == due + 5:
                    assert enc.wait_for_learning(120.0)
                yield frame
        reports, rendered, events, packets = run_pair(learnt_meanwhile(frames), enc, dec)
        worst = max(abs(face_residual(frames[reports[r.frame.seq].source_index], r.rgb, outline(enc, r)).psnr_db
                        - reports[r.frame.seq].psnr_db) for r in rendered)
    # the same choice as in the encoding thread; in force a few frames later, whenever the worker is done
    assert enc.appearance_choice == sync.appearance_choice and len(enc.appearance_sent) == 1
    assert enc.appearance_sent[0] >= sync.appearance_sent[0] and worst == 0.0
    assert [e.first_seq for e in events if isinstance(e, AppearanceArrived)] == enc.appearance_sent


def test_a_steady_face_the_texture_already_shows_gets_no_model():
    frames, truth = synthetic_sequence(230, SIZE, 4)          # rendered from one texture: nothing to add
    enc, reports, rendered, events, packets, worst = pair(frames, truth, 4)
    assert enc.appearance_choice is not None and enc.appearance_choice.size == 0    # measured, not worth it
    [learning] = enc.appearance_learnings
    assert learning.outcome == LearningOutcome.NONE_WORTH_IT and learning.message_bytes == 0
    assert "the best candidate" in learning.describe()
    assert not [p for p in packets if p.kind is MessageKind.APPEARANCE] and enc.appearance is None
    assert all(not np.any(r.frame.appearance) for r in rendered) and worst == 0.0


def test_pca_through_the_gram_matrix_matches_the_svd():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(30, 500)) @ np.diag(np.linspace(3, 0.1, 500))
    mean, directions, sigma = pca(X, 5)
    _, sv, vt = np.linalg.svd(X - X.mean(0), full_matrices=False)
    assert np.allclose(np.abs(np.sum(directions * vt[:5], axis=1)), 1.0, atol=1e-9)
    assert np.allclose(sigma, sv[:5] / np.sqrt(30)) and np.allclose(mean, X.mean(0))


def test_learnings_are_due_at_their_times_and_the_sample_spans_the_call():
    learner = AppearanceLearner(25.0, 4)
    frame, vertices = np.zeros((64, 64, 3), np.uint8), np.tile([32.0, 32.0], (113, 1))
    due = []
    for i in range(1, 2000):
        learner.add(frame, vertices, np.zeros(12))
        if learner.due:
            due.append(i)
            learner.skip()
    first = int(round(LEARN_AT_S * 25.0))
    assert due[:3] == [first, first + int(RELEARN_EVERY_S * 25), first + 2 * int(RELEARN_EVERY_S * 25)]
    taken = [n for n, _ in learner._samples]
    assert len(taken) <= 240 and taken[0] <= learner.stride and taken[-1] >= 1999 - learner.stride   # first to last


def test_the_model_survives_its_picture_and_fits_what_it_made():
    rng = np.random.default_rng(1)
    mean = rng.uniform(60, 200, (16, 16, 3)).astype(np.float32)
    modes = rng.normal(0, 2.0, (3, 16, 16, 3)).astype(np.float32)
    model = AppearanceModel(mean, modes)
    back = AppearanceModel.from_picture(model.picture(), model.gains())
    assert np.abs(back.modes - modes).max() <= 0.5 * model.gains().max() + 1e-6
    assert np.abs(back.mean - np.rint(mean)).max() == 0
    c = np.array([3.0, -2.0, 5.0])
    fitted = back.coefficients(back.texture(c))
    assert np.allclose(fitted, c, atol=0.3)


def test_a_learning_the_budget_or_the_sample_refuses_says_why():
    shape = FaceShape(au_names=PAPER_AUS)
    p = np.zeros(6 + len(PAPER_AUS))
    p[3] = 0.8
    vertices = shape.project(p, 96, 96)
    learner = AppearanceLearner(25.0, 4, budget_bps=600.0, codec="webp")
    for i in range(220):
        learner.add(np.full((96, 96, 3), i % 200, np.uint8), vertices, p)
    assert learner.due and learner.start() is not None and learner.refused is None
    learner.models_bytes, learner.models_sent = 6000, 1          # 1200 bit/s over 60 s: no room
    assert learner.start() is None and learner.refused == LearningOutcome.NO_ROOM
    small = AppearanceLearner(25.0, 4, codec="webp")
    for i in range(8):
        small.add(np.full((96, 96, 3), 100, np.uint8), vertices, p)
    assert small.start() is None and small.refused == LearningOutcome.TOO_FEW_FRAMES
