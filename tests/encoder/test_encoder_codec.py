"""encoder.Encoder and decoder.Decoder in one process, no Zenoh (the embedding API, Fig. 1): a synthetic sequence
through both draws exactly the encoder's prediction; replays, face-lost frames, intra requests, the texture
refresh after a lighting change, bad bytes at the decoder."""
import time

import cv2
import numpy as np
import pytest

from common.quality import psnr
from decoder import Decoder, RenderedFrame
from decoder.codec import EncoderLeft, EpochStarted, SceneArrived, SetupNeeded, TextureArrived
from encoder import Encoder, EncoderConfig
from encoder.codec import StatsEvery
from encoder.analysis_by_synthesis import Verdict, face_residual
from encoder.tracker import TrackerConfig
from protocol.keys import MessageKind
from protocol.messages import FramesMessage, StatsMessage, decode_message
from protocol.parameter_coder import ParameterDecoder
from protocol.session import Presence
from codec_material import outline, run_pair, truth_start
from synthetic_material import synthetic_sequence

SIZE, FRAMES = 256, 40


@pytest.fixture(scope="module")
def tracked():
    frames, truth = synthetic_sequence(FRAMES, SIZE, 4)
    config = EncoderConfig(TrackerConfig(enrol_seconds=0.2), hysteresis=2.0)
    with Encoder((SIZE, SIZE), truth.fps, config, init=truth_start(truth)) as enc, Decoder() as dec:
        result = run_pair(frames, enc, dec)
        yield frames, truth, enc, dec, result


def test_the_decoder_draws_exactly_what_the_encoder_predicted(tracked):
    frames, truth, enc, dec, (reports, rendered, events, packets) = tracked
    assert [p.kind for p in packets[:3]] == [MessageKind.INFO, MessageKind.SCENE, MessageKind.TEXTURE]
    session = [e for e in events if not isinstance(e, SetupNeeded)]   # (the decoder asks for what is missing)
    assert [type(e) for e in session[:3]] == [EpochStarted, SceneArrived, TextureArrived]
    assert session[0].info == enc.info and np.array_equal(session[2].texture, enc.texture.decoded)
    assert np.array_equal(session[1].image, enc.scene.decoded) and session[1].number == 0
    assert np.array_equal(session[1].params, enc.scene.params) and enc.info.scene_size == (SIZE, SIZE)
    # every frame is sent, from the first, in order, none frozen
    assert [reports[r.frame.seq].source_index for r in rendered] == list(range(FRAMES))
    assert [r.frame.seq for r in rendered] == list(range(FRAMES)) and not any(r.frame.frozen for r in rendered)
    for shown in rendered:
        sent = reports[shown.frame.seq]
        assert np.array_equal(shown.frame.params, sent.params)          # bit-identical dequantised parameters
        r = face_residual(frames[sent.source_index], shown.rgb, outline(enc, shown))
        assert sent.residual is not None and r.psnr_db == pytest.approx(sent.psnr_db, abs=1e-9)
        # float32 SSIM, its window filtered by OpenCV's vectorised filter, whose last bits follow the crop's place
        assert r.ssim == pytest.approx(sent.ssim, abs=1e-6)
        assert sent.verdict is Verdict.OK and sent.published_ms >= sent.coded_ms > 0
    # over the outline, mouth opening included (drawn on black, the synthetic source's opening is black; the
    # scene fills the decoder's with the scene frame's face)
    assert np.mean([r.psnr_db for r in reports.values()]) > 22.0
    # the reports carry the same residual, one per second of frames, in the next frames message's stream (frame
    # 25's, its bytes counted there); the last frames' report, with no message after it, goes as a stats message
    assert not [p for p in packets if p.kind is MessageKind.STATS]
    stats = dec.receiver.stats
    assert [s.frames for s in stats] == [25] and stats[0].seq == 24 and stats[0].measured == 25
    assert (stats[0].scene, stats[0].appearance) == (None, None)       # announced only when asked (datagram links)
    assert stats[0].psnr_mean_db == pytest.approx(np.mean([reports[k].psnr_db for k in range(25)]), abs=0.006)
    assert stats[0].psnr_min_db == pytest.approx(min(reports[k].psnr_db for k in range(25)), abs=0.006)
    assert [k for k, r in reports.items() if r.stats_bytes] == [25] and 8 <= reports[25].stats_bytes <= 16
    ends = [p for p in enc.flush().packets if p.kind is MessageKind.STATS]        # the last 15 frames' report
    assert [decode_message(p.data).frames for p in ends] == [FRAMES - 25]
    assert all(decode_message(p.data).matches(enc.info.epoch) for p in ends)
    assert dec.report.frames_received == len(rendered) and dec.frames_lost == 0


def test_on_request_the_stats_announce_the_latest_scene_sent(tracked):
    frames, truth, *_ = tracked
    config = EncoderConfig(TrackerConfig(enrol_seconds=0.2), hysteresis=2.0, announce_setup=True)
    with Encoder((SIZE, SIZE), truth.fps, config, init=truth_start(truth)) as enc:
        packets = [p for i, f in enumerate(frames) for p in enc.process(f, int(i * 4e7)).all_packets]
        packets += enc.flush().all_packets
    stats = reports_sent(enc.info, packets)
    assert len(stats) == 2 and enc.scene_refreshes == []
    assert [(s.scene, s.appearance) for s in stats] == [(enc.scene.message.number, None)] * 2


def reports_sent(info, packets) -> list:
    """The encoder's reports in `packets`: those the frames messages carry, and stats messages of their own."""
    coder, out = ParameterDecoder(info), []
    for p in packets:
        msg = decode_message(p.data)
        if isinstance(msg, FramesMessage):
            coder.decode(msg, coder.resolve(msg))
            out += [coder.report] if coder.report is not None else []
        elif isinstance(msg, StatsMessage):
            assert msg.matches(info.epoch) and not msg.matches(info.epoch ^ 1)
            out.append(msg)
    return out


@pytest.mark.parametrize("every, bundle", [(StatsEvery.SECOND, 8), (StatsEvery.FRAME, 1)])
def test_no_report_is_lost_when_reports_come_faster_than_messages(every, bundle):
    """At 5 fps a second's report comes every 5 frames, a bundle of 8 every 8: a report that finds no message
    to carry it before the next one is made goes as a stats message of its own; so do all of `--stats frame`'s."""
    frames, truth = synthetic_sequence(FRAMES, SIZE, 4)
    config = EncoderConfig(analysis=False, stats=every, bundle=bundle)
    with Encoder((SIZE, SIZE), 5.0, config, replay=truth) as enc:
        packets = [p for i, f in enumerate(frames) for p in enc.process(f, int(i * 2e8)).all_packets]
        packets += enc.flush().all_packets
    reports = reports_sent(enc.info, packets)
    standalone = [p for p in packets if p.kind is MessageKind.STATS]
    assert sum(r.frames for r in reports) == FRAMES and [r.seq for r in reports] == sorted(r.seq for r in reports)
    assert {r.frames for r in reports[:-1]} == {5 if every is StatsEvery.SECOND else 1}
    if every is StatsEvery.SECOND:
        assert 0 < len(standalone) < len(reports)          # some rode in frames messages, some could not
    else:
        assert len(standalone) == len(reports) == FRAMES


def test_the_codec_objects_count_what_they_sent_and_received(tracked):
    _, _, enc, dec, (reports, rendered, _, packets) = tracked
    frame_bytes = [p.data for p in packets if p.kind is MessageKind.FRAMES]
    report_bytes = sum(r.stats_bytes for r in reports.values())        # the report in frame 25's message
    assert report_bytes > 0
    assert sum(r.wire_bytes for r in reports.values()) + report_bytes == sum(map(len, frame_bytes))
    coded = sum(r.coded_bytes for r in reports.values())
    assert coded + report_bytes == sum(len(decode_message(b).coded) for b in frame_bytes)
    assert dec.report.coded_bytes == coded and dec.report.report_bytes == report_bytes   # split as the encoder
    assert [enc.setup_bytes[k] for k in ("info", "scene", "texture")] == [len(p.data) for p in packets[:3]]
    assert reports[0].intra and sum(r.intra for r in reports.values()) == 1 + (len(reports) - 1) // enc.info.intra_period


def test_a_replayed_track_codes_its_quantised_rows_and_a_lost_face_freezes_the_picture():
    frames, truth = synthetic_sequence(FRAMES, SIZE, 4)
    track = truth.__class__(truth.names, truth.params.copy(), truth.shape_names, truth.shape, truth.vertices,
                            truth.image_size, truth.fps, {"lost": np.zeros(FRAMES, bool)})
    track.tracker["lost"][10] = True
    plain = EncoderConfig(hysteresis=0.0, appearance_modes=0,  # plain rounding: the decoder gets round(x / step) * step
                          scene_motion=False)
    with Encoder((SIZE, SIZE), truth.fps, plain, replay=track) as enc, Decoder() as dec:
        reports, rendered, _, _ = run_pair(frames, enc, dec)
    q = enc.info.quantiser
    assert len(rendered) == FRAMES                    # a replay is ready at once: every frame is sent
    for shown in rendered:
        i = reports[shown.frame.seq].source_index
        if i == 10:
            assert shown.frame.face_lost and shown.frame.frozen
            assert np.array_equal(shown.frame.params, q.dequantise(q.quantise(truth.params[9])))
        else:
            assert not shown.frame.frozen
            assert np.array_equal(shown.frame.params, q.dequantise(q.quantise(truth.params[i])))
    assert reports[11].intra                          # the frame after a lost face starts afresh
    assert reports[10].params is None and reports[10].residual is None


def test_request_intra_makes_the_next_frame_intra_and_no_analysis_leaves_frames_unmeasured():
    frames, truth = synthetic_sequence(FRAMES, SIZE, 4)
    with Encoder((SIZE, SIZE), truth.fps, EncoderConfig(analysis=False), replay=truth) as enc:
        first = enc.process(frames[0])
        assert first.session_started and first.frames[0].intra
        assert not enc.process(frames[1]).frames[0].intra
        enc.request_intra()
        out = enc.process(frames[2])
        assert out.frames[0].intra and out.frames[0].residual is None and enc.analysis is None
        frame = decode_message(out.packets[0].data)
        assert isinstance(frame, FramesMessage) and frame.count == 1 and frame.matches(enc.info.epoch, 2)
    with Encoder((SIZE, SIZE), truth.fps, EncoderConfig(analysis=False, stats=StatsEvery.FRAME), replay=truth) as enc:
        stats = decode_message(enc.process(frames[0]).packets[-1].data)
        assert isinstance(stats, StatsMessage) and stats.frames == 1 and stats.measured == 0    # not measured


def test_a_lighting_change_is_answered_by_a_texture_refresh_the_decoder_follows():
    frames, truth = synthetic_sequence(90, SIZE, 3)
    dimmed = [np.clip(f.astype(np.float32) * (0.65 if i >= 50 else 1.0), 0, 255).astype(np.uint8)
              for i, f in enumerate(frames)]
    config = EncoderConfig(TrackerConfig(enrol_seconds=0.4), texture_refresh=True)
    with Encoder((SIZE, SIZE), truth.fps, config, init=truth_start(truth)) as enc, Decoder() as dec:
        reports, rendered, events, _ = run_pair(dimmed, enc, dec)
    assert len(enc.refreshes) >= 1 and enc.refresh_bytes > 0
    refresh = enc.refreshes[0]
    assert reports[refresh].verdict is Verdict.REFRESH and reports[refresh].source_index >= 50
    assert sum(isinstance(e, TextureArrived) for e in events) == 1 + len(enc.refreshes)
    assert reports[refresh].refreshed and not reports[refresh + 1].refreshed
    threshold = enc.quality_loop.threshold.psnr_db
    assert all(r.psnr_db > threshold for s, r in reports.items() if refresh < s <= refresh + 10)
    for shown in rendered:                            # the decoder follows the refresh: still the prediction
        sent = reports[shown.frame.seq]
        r = face_residual(dimmed[sent.source_index], shown.rgb, outline(enc, shown))
        assert r.psnr_db == pytest.approx(sent.psnr_db, abs=1e-9)


def test_the_decoder_rejects_bad_bytes_keeps_going_and_reports_the_encoder_leaving(tracked):
    _, _, _, _, (_, _, _, packets) = tracked
    with Decoder(render=False) as dec:
        assert dec.decode(b"not a message at all") == []
        assert dec.decode(packets[0].data, MessageKind.FRAMES) == []      # info on the frames channel
        items = [x for p in packets for x in dec.decode(p.data, p.kind)]
        shown = [x for x in items if isinstance(x, RenderedFrame)]
        assert shown and all(x.rgb is None and x.frame.params is not None for x in shown)
        assert sum(dec.report.rejected.values()) == 2
        assert isinstance(dec.deliver(Presence(False, 0.0))[0], EncoderLeft)


def test_the_readme_embedding_example_prints_one_json_line_per_sent_frame(tmp_path):
    """The README's embedding example, run as it stands on a synthetic video: one JSON line per frame, from
    the first, with the pose and the six AUs."""
    import json
    import re
    import subprocess
    import sys
    from pathlib import Path

    from demo.synth_cli import write_video
    frames, _ = synthetic_sequence(FRAMES, SIZE, 4)
    write_video(str(tmp_path / "video.avi"), frames, 25.0, SIZE)
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    code = re.search(r"## Embedding.*?```python\n(.*?)```", readme, re.S).group(1)
    code = re.sub(r'video = "[^"]*"', f'video = {str(tmp_path / "video.avi")!r}', code)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                       cwd=Path(__file__).resolve().parents[2])
    assert p.returncode == 0, p.stderr
    lines = [json.loads(line) for line in p.stdout.splitlines()]
    assert [x["seq"] for x in lines] == list(range(FRAMES))
    assert set(lines[0]["pose"]) == {"rx", "ry", "rz", "scale", "tx", "ty"} and len(lines[0]["aus"]) == 6
    assert "jaw_drop" in lines[0]["aus"] and all(abs(x["pose"]["rx"]) < 0.5 for x in lines)


def test_the_automatic_start_sends_every_frame_and_draws_the_faceless_ones_blank():
    """Frames before the first face (black) go out as face-lost frames the decoder draws blank; the face's
    first frames are held until its shape is measured, then sent; nothing is left out."""
    frames, truth = synthetic_sequence(FRAMES, SIZE, 4)
    black = [np.zeros_like(frames[0])] * 3
    config = EncoderConfig(TrackerConfig(enrol_seconds=0.8, shape_seconds=0.2))
    with Encoder((SIZE, SIZE), truth.fps, config) as enc, Decoder() as dec:
        reports, rendered, _, _ = run_pair(black + frames, enc, dec)
        n_shape = enc.tracker.n_shape
    assert n_shape == 5 and sorted(r.source_index for r in reports.values()) == list(range(3 + FRAMES))
    assert [r.frame.seq for r in rendered] == list(range(3 + FRAMES))
    for shown in rendered[:3]:
        assert shown.frame.face_lost and shown.frame.params is None and not shown.rgb.any() and not shown.mask.any()
    assert all(shown.frame.params is not None and shown.mask.any() for shown in rendered[3:])
    held = [r for r in reports.values() if r.source_index < 3 + n_shape]
    assert len({r.capture_ns for r in held}) == len(held)             # each keeps its own capture time
    assert all(r.params is not None for r in reports.values() if r.source_index >= 3)


def test_a_camera_drops_the_frames_before_the_face_and_a_short_input_is_flushed():
    frames, truth = synthetic_sequence(FRAMES, SIZE, 4)
    black = [np.zeros_like(frames[0])] * 3
    config = EncoderConfig(TrackerConfig(enrol_seconds=0.8, shape_seconds=0.4), live=True)
    with Encoder((SIZE, SIZE), truth.fps, config) as enc:
        sent = [r.source_index for f in black + frames[:6] for r in enc.process(f).frames]
        assert sent == [] and not enc.started                        # 6 face frames < the 10 that measure it
        end = enc.flush()
        assert end.session_started and [r.source_index for r in end.frames] == list(range(3, 9))
        assert enc.feed.dropped == 3 and all(r.params is not None for r in end.frames)


def test_frames_that_come_before_the_texture_wait_for_it_and_are_drawn_as_the_encoder_measured(tracked):
    """The texture travels on its own key and may come after the first frames (a loaded machine, a query):
    those frames are held and drawn textured when it arrives, so the decoder still shows what the encoder's
    analysis-by-synthesis measured; without a texture they are drawn after TEXTURE_WAIT_S."""
    from decoder.codec import TEXTURE_WAIT_S
    frames, _, enc, _, (reports, rendered, _, packets) = tracked
    texture = next(p for p in packets if p.kind is MessageKind.TEXTURE)
    late = [p for p in packets if p.kind is not MessageKind.TEXTURE]
    with Decoder() as dec:
        early = [item for p in late[:6] for item in dec.decode(p.data, p.kind)]
        assert not any(isinstance(i, RenderedFrame) for i in early)          # held, not drawn untextured
        out = dec.decode(texture.data, texture.kind)
        shown = [i for i in out if isinstance(i, RenderedFrame)]
        assert isinstance(out[0], TextureArrived) and [s.frame.seq for s in shown] == list(range(len(shown)))
        assert len(shown) >= 4
        for s in shown:
            sent = reports[s.frame.seq]
            r = face_residual(frames[sent.source_index], s.rgb, outline(enc, s))
            assert r.psnr_db == pytest.approx(sent.psnr_db, abs=1e-9)
        assert dec.report.frames_drawn_before_texture == 0
    scene = next(p for p in packets if p.kind is MessageKind.SCENE)
    with Decoder() as dec:                                                    # the scene comes last
        early = [item for p in packets[:8] if p.kind is not MessageKind.SCENE for item in dec.decode(p.data, p.kind)]
        assert not any(isinstance(i, RenderedFrame) for i in early)
        shown = [i for i in dec.decode(scene.data, scene.kind) if isinstance(i, RenderedFrame)]
        first = {r.frame.seq: r.rgb for r in rendered}             # as drawn with everything there in time
        assert len(shown) >= 4 and all(np.array_equal(s.rgb, first[s.frame.seq]) for s in shown)
    with Decoder() as dec:                                                    # the texture never comes
        held = [item for p in late[:6] for item in dec.decode(p.data, p.kind, recv_time=100.0)]
        assert not any(isinstance(i, RenderedFrame) for i in held)
        waited = [i for i in dec.poll(now=time.time() + TEXTURE_WAIT_S + 0.5) if isinstance(i, RenderedFrame)]
        assert len(waited) >= 4 and dec.report.frames_drawn_before_texture == len(waited)
        assert all(w.rgb.any() for w in waited)          # the face is drawn (untextured) rather than not at all


@pytest.mark.parametrize("bundle", [1, 4])
def test_a_lasting_change_around_the_face_brings_a_new_scene_that_the_decoder_draws(bundle):
    """A lamp comes on in the corner at frame 30 and stays: once the change has lasted and settled (and the
    scenes' minimum interval has passed) the encoder sends a new scene; the decoder draws it and the picture
    outside the face matches the source again. The scene is cut in a thread and goes out once done, some
    frames later (a fixed number at the earliest). With bundles the new scene goes out before the bundle that holds
    the last frames of the old one: the decoder still draws those with the old scene (the scene's first frame),
    so every whole-frame check the encoder made is the decoder's picture to the last bit."""
    frames, truth = synthetic_sequence(170, SIZE, 3)    # room for the cut's patience (SCENE_CUT_PATIENCE)
    lit = [f.copy() for f in frames]
    for f in lit[30:]:
        f[8:60, 8:90] = (250, 230, 160)
    with Encoder((SIZE, SIZE), truth.fps, EncoderConfig(bundle=bundle), init=truth_start(truth)) as enc, \
            Decoder() as dec:
        reports, rendered, events, _ = run_pair(lit, enc, dec)
        watch = enc.scene_watch
    assert len(enc.scene_refreshes) == 1 and enc.scene_refreshes[0] >= watch.min_interval
    scenes = [e for e in events if isinstance(e, SceneArrived)]
    assert [s.number for s in scenes] == [0, 1] and np.array_equal(scenes[1].image, enc.scene.decoded)
    corner = (slice(8, 60), slice(8, 90))
    before = [r for r in rendered if 40 <= r.frame.seq < enc.scene_refreshes[0]]
    after = [r for r in rendered if r.frame.seq > enc.scene_refreshes[0]]
    assert before and after
    assert all(np.abs(r.rgb[corner].astype(int) - (250, 230, 160)).mean() > 100 for r in before)   # not there yet
    # drawn (the corner lies where the scene stretches a little as the face moves)
    assert all(np.abs(r.rgb[corner].astype(int) - (250, 230, 160)).mean() < 20 for r in after)
    old = [reports[r.frame.seq].frame_psnr_db for r in before if np.isfinite(reports[r.frame.seq].frame_psnr_db)]
    new = [reports[r.frame.seq].frame_psnr_db for r in after if np.isfinite(reports[r.frame.seq].frame_psnr_db)]
    assert old and new and min(new) > max(old) + 3          # the encoder's own check of the whole frame
    assert scenes[1].first_seq == enc.scene_refreshes[0] + 1
    # it was cut in the background from a frame at least _scene_delay frames before it went out (at most
    # SCENE_CUT_PATIENCE delays after that), at that frame's parameters; the frames between had the old scene
    from encoder.scene_capture import SCENE_CUT_PATIENCE
    cut = [s for s in reports if reports[s].params is not None
           and np.allclose(enc.scene.message.params, reports[s].params, atol=1e-5)]
    assert len(cut) == 1, cut
    assert enc._scene_delay <= enc.scene_refreshes[0] - cut[0] <= (1 + SCENE_CUT_PATIENCE) * enc._scene_delay
    checked = [r for r in rendered if np.isfinite(reports[r.frame.seq].frame_psnr_db)]
    assert len(checked) >= 20
    for r in checked:                                        # the decoder's picture is the one the encoder measured
        assert psnr(lit[reports[r.frame.seq].source_index], r.rgb) == pytest.approx(
            reports[r.frame.seq].frame_psnr_db, abs=1e-6)


def test_the_scene_watch_waits_for_a_change_to_last_and_settle():
    from encoder.analysis_by_synthesis import FrameResidual
    from encoder.scene_capture import SceneWatch
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (64, 64, 3)).astype(np.uint8)
    face = np.zeros((64, 64), bool)
    face[20:40, 20:40] = True
    w = SceneWatch(every=1, lasting=3, min_interval=10)
    frame = 0

    def check(psnr_db, source, folded=0):
        nonlocal frame
        frame += 1
        return w.observe(FrameResidual(psnr_db + 5, psnr_db, folded, face), source, frame)

    assert not any(check(40.0, base) for _ in range(3)) and w.reference_db == 40.0
    moving = [np.roll(base, k, axis=1) for k in range(8)]                 # a hand waving: never settles
    assert not any(check(30.0, m) for m in moving) and w.unsettled > 0
    assert not any(check(30.0, base) for _ in range(3))                   # still now, but not for long enough
    assert check(30.0, base) and w.refreshes == 1 and w.reference_db is None    # lasted, settled: a new scene
    assert not any(check(40.0, base) for _ in range(6))
    frame = 0                                                             # a fold counts as a mismatch too,
    assert not any(check(40.0, base, folded=2) for _ in range(3))        # but not within the minimum interval


def test_scene_refreshes_stay_within_their_budget_and_aim_at_what_the_warp_can_show():
    """With a budget, a lasting settled change waits until the credit (budget_bps over the frames checked, from
    one scene's worth at the start) covers the last scene's size; a folded mesh does not wait. A refresh aims a
    few dB above what the last scene gave fresh, within [SCENE_REFRESH_MIN_DB, SCENE_TARGET_PSNR_DB]."""
    from encoder.analysis_by_synthesis import FrameResidual
    from encoder.scene_capture import SCENE_REFRESH_MIN_DB, SCENE_TARGET_PSNR_DB, SceneWatch
    base = np.random.default_rng(1).integers(0, 255, (64, 64, 3)).astype(np.uint8)
    face = np.zeros((64, 64), bool)
    w = SceneWatch(every=5, lasting=2, min_interval=1, budget_bps=800.0, fps=25.0)   # 20 bytes a check
    w.sent(1000)
    frame = 0

    def check(psnr_db, folded=0):
        nonlocal frame
        frame += 5
        return w.observe(FrameResidual(psnr_db + 5, psnr_db, folded, face), base, frame)

    assert not any(check(31.0) for _ in range(3)) and w.reference_db == 31.0
    assert w.refresh_target_db() == SCENE_TARGET_PSNR_DB               # nothing learnt of a fresh scene yet
    assert not check(25.0) and check(25.0)                            # the start's credit pays the first one
    assert w.refresh_target_db() == pytest.approx(31.0 + 3.0)
    w.sent(1000)                                                        # credit now 1000 + 5 x 20 - 1000
    assert not any(check(20.0) for _ in range(3))                     # learning the new scene's reference
    waits = 0
    while not check(10.0):
        waits += 1
    assert w.waited == waits - 1 and w.credit_bytes >= 1000 and waits >= (1000 - 200) // 20   # the 1st: not lasting yet
    assert w.refresh_target_db() == SCENE_REFRESH_MIN_DB               # 20 + 3 dB, held at the floor
    w.sent(1000)
    assert not any(check(20.0) for _ in range(3))
    assert not check(10.0, folded=1) and check(10.0, folded=1)         # no credit, but a fold cannot wait


def test_the_scene_image_flattens_what_the_face_always_covers():
    """The part of the scene the face always covers is one colour (the mean just around it) before compression:
    the shown part is unchanged and the scene costs fewer bytes at the same quality over what is shown."""
    from encoder.scene_capture import flatten_hidden
    from protocol.texture import choose_quality
    rng = np.random.default_rng(3)
    frame = cv2.resize(rng.integers(0, 256, (36, 48, 3)).astype(np.uint8), (192, 144), interpolation=cv2.INTER_LINEAR)
    hidden = np.zeros((144, 192), bool)
    hidden[30:110, 60:130] = True
    flat = flatten_hidden(frame, hidden)
    assert np.array_equal(flat[~hidden], frame[~hidden]) and len(np.unique(flat[hidden].reshape(-1, 3), axis=0)) == 1
    assert np.array_equal(flatten_hidden(frame, np.zeros_like(hidden)), frame)
    before, after = (choose_quality(f, ~hidden, "webp", 36.0, 100_000) for f in (frame, flat))
    assert len(after.data) < 0.9 * len(before.data)


def test_the_scene_coder_keeps_one_av1_chain_an_epoch_and_starts_a_new_key_when_due(monkeypatch):
    """encoder.scene_capture.SceneCoder: the epoch's first scene is an AV1 key frame at the quality asked for (a
    key at least at SCENE_TARGET_PSNR_DB, whatever a refresh asks), each refresh an inter frame of the same chain
    (far smaller than a still of the same frame, whose covered part repeats the scene before it), a new epoch or
    CHAIN_RESTART keys' worth of refreshes start a new key, and a still picture codec cuts stills."""
    from encoder import scene_capture
    from protocol import scene_video
    from protocol.messages import CODEC_AV1, CODEC_WEBP
    if not scene_video.available():
        pytest.skip("this PyAV has no SVT-AV1 encoder or dav1d decoder")
    frames, truth = synthetic_sequence(12, SIZE, 3)
    with Encoder((SIZE, SIZE), truth.fps, EncoderConfig(analysis=False), replay=truth) as enc:
        enc.process(frames[0])
        shape = enc._shape
    coder = scene_capture.SceneCoder()
    assert coder.codec == "av1"
    p = truth.params
    cuts = [coder.cut(frames[k], p[k], shape, 7, k) for k in range(3)]
    assert [c.message.codec for c in cuts] == [CODEC_AV1] * 3 and [c.message.key for c in cuts] == [0, 0, 0]
    shown = ~scene_capture.hidden_part((SIZE, SIZE), p[0], shape)
    assert psnr(frames[0], cuts[0].decoded, shown) >= scene_capture.SCENE_TARGET_PSNR_DB
    still = scene_capture.capture_scene(frames[2], p[2], shape, 7, 2, codec="webp")
    assert len(cuts[2].message.data) < len(still.message.data) / 2
    assert coder.cut(frames[3], p[3], shape, 8, 0).message.is_key          # a new epoch: a new chain
    monkeypatch.setattr(scene_capture, "CHAIN_RESTART", 0.0)
    assert not coder.cut(frames[4], p[4], shape, 8, 1).message.is_key      # no refresh bytes yet
    restarted = coder.cut(frames[5], p[5], shape, 8, 2).message
    assert restarted.is_key and restarted.key == 2
    # a key asked for at a lower target (a refresh's, after a stale stretch) still aims at the first scene's:
    # every refresh of its chain is coded at the QP it sets
    low = coder.cut(frames[6], p[6], shape, 9, 0, target_psnr=26.0)
    assert low.message.is_key
    assert psnr(frames[6], low.decoded, ~scene_capture.hidden_part((SIZE, SIZE), p[6], shape)) >= \
        scene_capture.SCENE_TARGET_PSNR_DB
    coder.close()
    webp = scene_capture.SceneCoder("webp").cut(frames[0], p[0], shape, 7, 4).message
    assert webp.codec == CODEC_WEBP and webp.is_key
    with pytest.raises(ValueError, match="unknown scene codec"):
        scene_capture.SceneCoder("h264")


def test_the_scene_motion_travels_and_the_decoder_draws_it_exactly():
    """The whole picture drifts (a camera that pans slowly): the face's pose moves the head ring, the block
    matching finds the rest (encoder.scene_motion); each frame carries it and the decoder draws the whole frame
    the encoder's analysis-by-synthesis predicts, bit for bit. (What it buys is measured on real video: the
    synthetic scene is almost plain, 44 dB outside the face either way.)"""
    frames, truth = synthetic_sequence(FRAMES, SIZE, 4)
    drift = [cv2.warpAffine(f, np.float32([[1, 0, 0.15 * k], [0, 1, -0.1 * k]]), (SIZE, SIZE),
                            borderMode=cv2.BORDER_REFLECT) for k, f in enumerate(frames)]
    results = {}
    for on in (True, False):
        # WebP: the synthetic room is nearly plain, and AVIF or AV1 at the scene's 36 dB smooth away the faint
        # texture the block matching needs (real rooms keep their edges)
        config = EncoderConfig(TrackerConfig(enrol_seconds=0.2), hysteresis=2.0, appearance_modes=0,
                               scene_refresh=False, scene_motion=on, picture_codec="webp", scene_codec="webp")
        with Encoder((SIZE, SIZE), truth.fps, config, init=truth_start(truth)) as enc, Decoder() as dec:
            reports, rendered, _, _ = run_pair(drift, enc, dec)
            for shown in rendered:
                sent = reports[shown.frame.seq]
                if on:
                    assert np.array_equal(shown.frame.scene_motion, sent.scene_motion)
                    predicted, _ = enc.analysis.synthesise(sent.params, sent.appearance, sent.scene_motion)
                    assert np.array_equal(shown.rgb, predicted)                   # the whole frame, exactly
                else:
                    assert shown.frame.scene_motion is None and sent.scene_motion is None
            results[on] = (enc.info.n_coded - enc.info.n_params, [reports[s].scene_motion for s in reports])
    (extra, motions), (extra_off, _) = results[True], results[False]
    assert extra == 4 and extra_off == 0
    assert np.abs(motions[-1]).max() >= 1.0          # 4 px of drift by the end: a shift was found and sent


def test_the_step_scale_coarsens_the_quantiser_the_info_declares_and_the_bits_follow():
    """EncoderConfig.step_scale (encoder send --step-scale): the info's steps are the default ones times it, so a
    decoder dequantises with them, and the same track costs fewer coded bytes at coarser steps."""
    frames, truth = synthetic_sequence(FRAMES, SIZE, 4)
    coded, steps = {}, {}
    for k in (1.0, 3.0):
        with Encoder((SIZE, SIZE), truth.fps, EncoderConfig(analysis=False, step_scale=k), replay=truth) as enc:
            outs = [enc.process(f) for f in frames]
            steps[k] = enc.info.quantiser.steps[:enc.info.n_params]
            coded[k] = sum(r.coded_bytes for o in outs for r in o.frames)
    assert np.allclose(steps[3.0], 3.0 * steps[1.0], rtol=1e-12)
    assert coded[3.0] < coded[1.0]
    with pytest.raises(Exception, match="step scale"):
        EncoderConfig(step_scale=0.0)


def test_aligning_the_parameters_to_the_texture_draws_the_face_closer_to_the_source():
    """encoder.texture_alignment: the same tracked frames, sent with and without the Gauss-Newton alignment to
    the decoder's texture; aligned, the vertices are nearer the truth and the analysis-by-synthesis (what the
    decoder draws, over the face) measures a higher PSNR."""
    frames, truth = synthetic_sequence(60, SIZE, 4)
    measured = {}
    for align in (False, True):
        config = EncoderConfig(TrackerConfig(enrol_seconds=0.2), align=align, scene=False, appearance_modes=0)
        psnr, error = [], []
        with Encoder((SIZE, SIZE), truth.fps, config, init=truth_start(truth)) as enc:
            for frame in frames:
                for r in enc.process(frame).frames:
                    psnr.append(r.psnr_db)
                    error.append(np.abs(enc.analysis.shape.project(r.params, SIZE, SIZE)
                                        - truth.vertices[r.source_index]).mean())
        measured[align] = np.mean(psnr), np.mean(error)
    assert measured[True][0] > measured[False][0] + 0.4
    assert measured[True][1] < measured[False][1]
