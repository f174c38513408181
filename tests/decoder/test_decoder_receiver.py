"""The decoder's receiving state machine on real protocol messages: in-order decoding, reordering, gaps
frozen until the next intra frame, epochs, early frames, rejections - no network needed."""
import copy

import numpy as np

from decoder.receiver import (DecodedFrame, EncoderLeft, EpochStarted, IntraNeeded, Receiver, SceneArrived,
                              SetupNeeded, TextureArrived)
from decoder.report import DecoderReport
from protocol.keys import MessageKind
from protocol.messages import FramesMessage, ProtocolError, decode_message, encode_message
from protocol.session import Delivery, Presence
from protocol_material import coded_walk

EVENT_NAMES = {SetupNeeded: "setup", EpochStarted: "epoch", TextureArrived: "texture", SceneArrived: "scene",
               EncoderLeft: "gone"}

AUS = ("jaw_drop", "lip_stretcher")


def session(period=10, epoch=None, n=40, seed=0):
    """info, info bytes, [(frame bytes, dequantised params)] for n frames of a smooth random walk."""
    return coded_walk(AUS, n, period, seed, epoch=epoch)


def d(kind, data, t=0.0):
    """A sample on the session key `kind`, or the encoder's liveliness token appearing ('alive') or going."""
    if kind in ("alive", "gone"):
        return Presence(kind == "alive", t, key="mbvp/s/alive")
    return Delivery(MessageKind(kind), data, t, t, key=f"mbvp/s/{kind}")


def feed_all(rx, deliveries):
    """Frames and events in the order the receiver gave them."""
    out = []
    for x in deliveries:
        out += rx.handle(x)
    return out


def feed(rx, deliveries):
    """Just the frames."""
    return [x for x in feed_all(rx, deliveries) if isinstance(x, DecodedFrame)]


def kinds(items):
    return ["frame" if isinstance(x, DecodedFrame) else EVENT_NAMES[type(x)] for x in items]


def test_in_order_frames_decode_to_the_encoders_dequantised_values():
    info, info_b, frames = session()
    rx = Receiver(DecoderReport())
    assert kinds(feed_all(rx, [d("info", info_b)])) == ["epoch"]
    out = feed(rx, [d("frames", f) for f, _ in frames])
    assert [f.seq for f in out] == list(range(40))
    for f, (_, want) in zip(out, frames):
        assert not f.frozen and np.array_equal(f.params, want)
    assert rx.frames_lost == 0 and rx.report.frames_received == 40


def test_reordered_frames_are_put_back_before_decoding():
    info, info_b, frames = session()
    rx = Receiver(DecoderReport())
    order = [0, 2, 1, 3, 5, 4] + list(range(6, 40))
    out = feed(rx, [d("info", info_b)] + [d("frames", frames[i][0]) for i in order])
    assert [f.seq for f in out] == list(range(40)) and not any(f.frozen for f in out)


def test_a_lost_frame_freezes_the_face_until_the_next_intra_frame():
    info, info_b, frames = session(period=10)
    rx = Receiver(DecoderReport(), reorder_wait=0.0)
    out = feed(rx, [d("info", info_b)] + [d("frames", f, t=i * 0.04) for i, (f, _) in enumerate(frames) if i != 13])
    out += [x for x in rx.flush() if isinstance(x, DecodedFrame)]
    assert [f.seq for f in out] == [i for i in range(40) if i != 13]
    frozen = [f.seq for f in out if f.frozen]
    assert frozen == list(range(14, 20))                  # up to the intra frame at 20
    assert all(np.array_equal(f.params, frames[12][1]) for f in out if f.frozen)   # the last good face
    assert all(np.array_equal(f.params, frames[f.seq][1]) for f in out if not f.frozen)
    assert rx.frames_lost == 1


def test_frames_before_their_info_are_kept_and_decoded_when_it_comes():
    info, info_b, frames = session()
    rx = Receiver(DecoderReport())
    items = feed_all(rx, [d("frames", f) for f, _ in frames[:5]])
    assert set(kinds(items)) == {"setup"}
    items = feed_all(rx, [d("info", info_b)])
    assert kinds(items) == ["epoch"] + ["frame"] * 5          # the new epoch first, then its frames
    out = [x for x in items if isinstance(x, DecodedFrame)]
    assert [f.seq for f in out] == [0, 1, 2, 3, 4] and not any(f.frozen for f in out)


def test_late_joiner_waits_for_an_intra_frame():
    info, info_b, frames = session(period=10)
    rx = Receiver(DecoderReport())
    out = feed(rx, [d("info", info_b)] + [d("frames", f) for f, _ in frames[15:]])
    assert rx.report.frames_waiting_intra == 5                  # 15..19: nothing yet to place them by
    assert out[0].seq == 20 and out[0].intra and [f.seq for f in out] == list(range(20, 40))
    assert all(f.params is not None and not f.frozen for f in out) and rx.report.rejected == {}


def test_a_new_epoch_replaces_the_old_one():
    _, info1, frames1 = session(epoch=1)
    _, info2, frames2 = session(epoch=2, seed=1)
    rx = Receiver(DecoderReport())
    feed(rx, [d("info", info1)] + [d("frames", f) for f, _ in frames1[:10]])
    items = feed_all(rx, [d("info", info2)] + [d("frames", f) for f, _ in frames2[:10]])
    assert kinds(items) == ["epoch"] + ["frame"] * 10
    out2 = [x for x in items if isinstance(x, DecodedFrame)]
    assert [f.epoch for f in out2] == [2] * 10 and [f.seq for f in out2] == list(range(10))
    assert np.array_equal(out2[3].params, frames2[3][1]) and rx.report.epochs == 2
    assert feed(rx, [d("frames", frames1[10][0])]) == []   # the old encoder's stragglers are not drawn


def test_rejections_are_counted_with_their_reasons_and_change_nothing():
    info, info_b, frames = session()
    rx = Receiver(DecoderReport())
    feed(rx, [d("info", info_b)])
    bad = bytearray(frames[0][0]); bad[-6] ^= 0x10
    feed(rx, [d("frames", b"nonsense, not a message"), d("frames", bytes(bad)), d("frames", info_b), d("info", frames[0][0]),
              d("stats", b"MBVP\x01\x04" + b"\x00" * 30)])
    out = feed(rx, [d("frames", f) for f, _ in frames[:5]])
    assert [f.seq for f in out] == list(range(5))
    reasons = " ".join(rx.report.rejected)
    assert sum(rx.report.rejected.values()) == 5
    for why in ("bad magic", "check fails", "an info message on the frames key", "frames message on the info key",
                "unknown protocol version 1"):
        assert why in reasons, rx.report.rejected


def test_info_for_another_model_is_rejected():
    info, info_b, _ = session()
    body = bytearray(info_b[:-4])
    body[info_b.find(bytes.fromhex(info.model_checksum))] ^= 0xFF
    import zlib
    forged = bytes(body) + zlib.crc32(bytes(body)).to_bytes(4, "little")
    rx = Receiver(DecoderReport())
    feed(rx, [d("info", forged)])
    assert rx.epoch is None and any("model checksum" in r for r in rx.report.rejected)


def test_liveliness_events():
    rx = Receiver(DecoderReport())
    assert kinds(feed_all(rx, [d("alive", b"")])) == ["setup"] and rx.encoder_present
    assert kinds(feed_all(rx, [d("gone", b"")])) == ["gone"]
    assert not rx.encoder_present and rx.report.encoder_left == 1


def test_scenes_are_checked_kept_for_their_info_and_only_newer_ones_replace_them():
    from common.quality import psnr
    from protocol.texture import encode_scene
    info, info_b, frames = session()
    image = np.zeros((48, 64, 3), np.uint8)
    image[10:30, 20:40] = (200, 40, 90)

    def scene(number, n_params=info.n_params, epoch=info.epoch):
        return encode_message(encode_scene(image, epoch, number, np.linspace(-0.1, 0.1, n_params), quality=90))

    rx = Receiver(DecoderReport())
    out = feed_all(rx, [d("scene", scene(0)), d("info", info_b)])      # before its info: kept, applied after it
    assert kinds(out) == ["epoch", "scene"] and out[1].number == 0
    assert psnr(out[1].image, image) > 30 and out[1].params.shape == (info.n_params,)
    assert np.allclose(out[1].params, np.linspace(-0.1, 0.1, info.n_params), atol=1e-7)     # float32 on the wire
    assert kinds(feed_all(rx, [d("scene", scene(3))])) == ["scene"] and rx.epoch.scene.number == 3
    assert feed_all(rx, [d("scene", scene(2)), d("scene", scene(1, n_params=3)), d("scene", scene(4, epoch=99))]) == []
    assert rx.epoch.scene.number == 3 and rx.report.scenes == 2
    reasons = " ".join(rx.report.rejected)
    assert "scene 2 is older than scene 3" in reasons and "a scene with 3 parameters for a session of 8" in reasons
    assert kinds(feed_all(rx, [d("scene", scene(0xFFFF)), d("scene", scene(1))])) == []   # wraps: 65535 is older


def test_a_refresh_that_comes_before_its_key_waits_for_it_and_asks_for_the_chain():
    """AV1 scenes (protocol.scene_video): a refresh whose key has not come is held and the setup asked for (the
    encoder serves and re-publishes the chain from its key); when the key comes both are drawn, in order; the
    chain again (a query's replies) changes nothing and is not counted as rejected."""
    import pytest
    from protocol import scene_video
    if not scene_video.available():
        pytest.skip("this PyAV has no SVT-AV1 encoder or dav1d decoder")
    from protocol.messages import CODEC_AV1, SceneMessage
    info, info_b, frames = session()
    chain = scene_video.SceneChainEncoder(64, 48, 30)
    room = np.full((48, 64, 3), 90, np.uint8)
    scenes = []
    for k in range(3):
        room[10:30, 5 + 8 * k:25 + 8 * k] = (200, 40, 90)
        data, decoded = chain.encode(room)
        scenes.append((encode_message(SceneMessage(info.epoch, k, CODEC_AV1, 64, 48, (0.0,) * info.n_params, data,
                                                   5 * k, 0)), decoded))
    chain.close()
    rx = Receiver(DecoderReport())
    feed_all(rx, [d("info", info_b)])
    assert kinds(feed_all(rx, [d("scene", scenes[1][0])])) == ["setup"] and rx.epoch.scene is None
    assert rx.report.scenes_waiting == 1
    out = feed_all(rx, [d("scene", scenes[0][0])])
    assert kinds(out) == ["scene", "scene"] and [s.number for s in out] == [0, 1]
    assert all(np.array_equal(s.image, scenes[k][1]) for k, s in enumerate(out))      # the encoder's own copies
    assert [s.first_seq for s in out] == [0, 5]
    assert feed_all(rx, [d("scene", scenes[0][0]), d("scene", scenes[1][0])]) == [] and not rx.report.rejected
    out = feed_all(rx, [d("scene", scenes[2][0])])
    assert kinds(out) == ["scene"] and rx.epoch.scene.number == 2 and rx.report.scenes == 3


def test_a_scene_the_encoder_announces_but_that_never_came_has_the_setup_asked_for():
    """A datagram link may lose the last scene refresh (or appearance message) sent, with nothing behind it to
    show the gap: the stats then announce the latest of each; one missing in two reports running has the setup
    asked for (one report alone may have overtaken it), then not again until two more say so."""
    from protocol.messages import StatsMessage
    from protocol.texture import encode_scene
    info, info_b, frames = session()
    image = np.full((48, 64, 3), 80, np.uint8)

    def scene(number):
        return d("scene", encode_message(encode_scene(image, info.epoch, number, np.zeros(info.n_params), quality=90)))

    def stats(seq, scene=None, appearance=None):
        report = StatsMessage.of([(seq, 30.0, 0.9, 3.0, 4, False, False)], scene=scene, appearance=appearance)
        return d("stats", encode_message(report.signed(info.epoch)))

    rx = Receiver(DecoderReport())
    feed_all(rx, [d("info", info_b), scene(0)])
    assert kinds(feed_all(rx, [stats(1, scene=0), stats(2, scene=0)])) == []           # what it has: nothing asked
    assert kinds(feed_all(rx, [stats(3, scene=1)])) == []                               # once: perhaps in flight
    assert kinds(feed_all(rx, [scene(1), stats(4, scene=1)])) == ["scene"]              # ... it was: it came
    assert kinds(feed_all(rx, [stats(5, scene=2)])) == [] and rx.report.setup_missing == 0
    assert kinds(feed_all(rx, [stats(6, scene=2)])) == ["setup"] and rx.report.setup_missing == 1   # lost: ask
    assert kinds(feed_all(rx, [stats(7, scene=2)])) == []                               # asked: wait two more
    assert kinds(feed_all(rx, [stats(8, scene=2)])) == ["setup"]
    # an appearance message announced (a model or a withdrawal, number 0 here) that never came
    assert kinds(feed_all(rx, [scene(2), stats(9, scene=2, appearance=0), stats(10, scene=2, appearance=0)])) == \
        ["scene", "setup"]
    assert rx.report.setup_missing == 3 and not rx.report.rejected


def a_passing_foreign_message(info, seq, count, rng):
    """Random coded bytes with the check that holds at frame `seq` of this epoch: what a foreign or damaged
    message that passed its 8-bit check looks like (protocol/README.md, *Damaged and foreign messages*)."""
    return encode_message(FramesMessage.make(info.epoch, seq, count, rng.bytes(int(rng.integers(1, 9)))))


def test_a_foreign_message_placed_ahead_costs_the_real_stream_nothing():
    """One that passed at a number 12 ahead is held (it follows nothing) and dropped when the real stream,
    arriving in order, reaches it: no real frame is given up or dropped as late, all decode exactly."""
    info, info_b, frames = session(period=100, n=60)
    rx = Receiver(DecoderReport())
    out = feed(rx, [d("info", info_b)] + [d("frames", f, t=i * 0.02) for i, (f, _) in enumerate(frames[:20])])
    out += feed(rx, [d("frames", a_passing_foreign_message(info, 32, 8, np.random.default_rng(5)), t=0.39)])
    out += feed(rx, [d("frames", f, t=i * 0.02) for i, (f, _) in enumerate(frames) if i >= 20])
    out += [x for x in rx.flush() if isinstance(x, DecodedFrame)]
    assert [f.seq for f in out] == list(range(60)) and not any(f.frozen for f in out)
    assert all(np.array_equal(f.params, frames[f.seq][1]) for f in out)
    assert rx.frames_lost == 0 and rx.buffer.late == 0
    assert [r[:55] for r in rx.report.rejected] == ["frames placed ahead of the stream that nothing followed"]


def test_a_second_different_message_for_a_frame_has_the_decoder_wait_for_an_intra_frame():
    """A foreign message that passed at the very next number is decoded in the real one's place (the check
    cannot tell). When the real one comes, the two differ: the decoder cannot tell which was foreign, so it
    decodes no predicted frame until the next intra frame and asks for one; it never shows wrong values."""
    info, info_b, frames = session(period=10, n=40)
    rx = Receiver(DecoderReport())
    out = feed(rx, [d("info", info_b)] + [d("frames", f, t=i * 0.02) for i, (f, _) in enumerate(frames[:12])])
    rng = np.random.default_rng(3)
    while True:                                           # one that decodes as a predicted frame
        fake = a_passing_foreign_message(info, 12, 1, rng)
        trial = copy.deepcopy(rx.epoch.coder)
        try:
            if trial.decode(decode_message(fake), 12)[0].q is not None:
                break
        except ProtocolError:
            pass
    events = feed_all(rx, [d("frames", fake, t=0.235)])
    events += feed_all(rx, [d("frames", f, t=i * 0.02) for i, (f, _) in enumerate(frames) if i >= 12])
    out += [x for x in events if isinstance(x, DecodedFrame)]
    assert [f.seq for f in out] == list(range(40))
    assert [x.seq for x in events if isinstance(x, IntraNeeded)][:1] == [12]
    assert [f.seq for f in out if f.frozen] == list(range(13, 20))          # until the intra frame at 20
    assert all(np.array_equal(f.params, frames[f.seq][1]) for f in out if f.seq != 12 and not f.frozen)
    assert "a second, different frames message at frame 12" in " ".join(rx.report.rejected)


def test_a_report_of_frames_that_all_waited_for_an_intra_frame():
    """Frames of the followed epoch came, but none could be placed (its first, intra message lost): the report
    counts them as waiting for an intra frame and has no capture span to take the rate from (the decoder
    program crashed here on a lossy link, 2026-12-24)."""
    info, info_b, frames = session(period=100, n=12)
    rx = Receiver(DecoderReport())
    assert feed(rx, [d("info", info_b)] + [d("frames", f, t=i * 0.04) for i, (f, _) in enumerate(frames) if i]) == []
    rep = rx.report.as_dict(rx.frames_lost, fps_nominal=25.0)
    assert (rep["frames_received"], rep["frames_waiting_intra"], rep["frames_rendered"]) == (11, 11, 0)
    assert rep["fps"] == 25.0
