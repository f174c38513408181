"""protocol.session over real Zenoh on 127.0.0.1: explicit configs, publish/subscribe of the session keys,
late-join queries, the encoder's liveliness token."""
import argparse
import json
import queue
import time

import pytest

from common.cli import InputError, add_zenoh_arguments, zenoh_options
from protocol.keys import MessageKind
from protocol.session import (DecoderSubscription, EncoderPublisher, Presence, SessionKeys, build_config,
                              config_for, free_tcp_endpoint, open_session)


def parse(argv):
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    return p.parse_args(argv)


def config_from_args(args):
    return config_for(zenoh_options(args))


def is_kind(kind):
    return lambda d: not isinstance(d, Presence) and d.kind is kind


def is_presence(alive):
    return lambda d: isinstance(d, Presence) and d.alive is alive


def wait_for(q, pred, timeout=5.0):
    """Deliveries from `q` until one satisfies pred (returned) or timeout (AssertionError)."""
    end = time.monotonic() + timeout
    seen = []
    while time.monotonic() < end:
        try:
            d = q.get(timeout=0.05)
        except queue.Empty:
            continue
        seen.append(d)
        if pred(d):
            return d, seen
    raise AssertionError(f"timed out; saw {seen}")


def test_config_is_explicit_and_scouting_off():
    ep = free_tcp_endpoint()
    c = config_from_args(parse(["--listen", ep]))
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("listen/endpoints")) == [ep]
    assert json.loads(c.get_json("mode")) == "peer"
    c = config_from_args(parse(["--connect", ep, "--mode", "client", "--scout"]))
    assert json.loads(c.get_json("scouting/multicast/enabled")) is True
    assert json.loads(c.get_json("mode")) == "client"


def test_missing_or_contradictory_endpoints_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="no Zenoh endpoint"):
        config_from_args(parse([]))
    with pytest.raises(InputError, match="no such Zenoh config"):
        config_from_args(parse(["--zenoh-config", str(tmp_path / "none.json5")]))
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer" }')
    with pytest.raises(InputError, match="unchanged"):
        config_from_args(parse(["--zenoh-config", str(f), "--listen", "tcp/127.0.0.1:1"]))
    f.write_text("{ mode: ")
    with pytest.raises(InputError, match="bad Zenoh config"):
        config_from_args(parse(["--zenoh-config", str(f)]))
    with pytest.raises(InputError, match="bad Zenoh endpoint"):
        build_config(listen=["nonsense"])


def test_zenoh_config_file_is_used_unchanged(tmp_path):
    ep = free_tcp_endpoint()
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", listen: { endpoints: ["%s"] }, scouting: { multicast: { enabled: false } },'
                 ' // a comment, JSON5\n metadata: { name: "kept" } }' % ep)
    c = config_from_args(parse(["--zenoh-config", str(f)]))
    assert json.loads(c.get_json("listen/endpoints")) == [ep]
    assert json.loads(c.get_json("metadata"))["name"] == "kept"


def test_bad_session_names_are_refused():
    for bad in ("", "a/b", "x*", "$y", " s", ".."):
        with pytest.raises(InputError):
            SessionKeys.of(bad)
    k = SessionKeys.of("room-1")
    assert k.frames == "mbvp/room-1/frames" and k.kind_of(k.texture) is MessageKind.TEXTURE and k.kind_of("x") is None


def test_no_subscriber_means_not_present():
    with open_session(build_config(listen=[free_tcp_endpoint()])) as z, EncoderPublisher(z, "alone") as pub:
        pub.announce(b"INFO")
        assert not pub.subscribers_present()


def test_port_in_use_is_an_input_error():
    ep = free_tcp_endpoint()
    with open_session(build_config(listen=[ep])):
        with pytest.raises(InputError, match="cannot open the Zenoh session"):
            open_session(build_config(listen=[ep]))


def test_frames_setup_query_and_liveliness_over_loopback():
    ep = free_tcp_endpoint()
    q = queue.Queue()
    with open_session(build_config(listen=[ep])) as enc_z, open_session(build_config(connect=[ep])) as dec_z:
        with DecoderSubscription(dec_z, "t1", q.put) as sub:
            with EncoderPublisher(enc_z, "t1", timestamps=True) as pub:
                deadline = time.monotonic() + 5
                while not pub.subscribers_present() and time.monotonic() < deadline:
                    time.sleep(0.02)
                assert pub.subscribers_present()
                pub.announce(b"INFO", b"TEXTURE")
                wait_for(q, is_presence(True))
                for i in range(20):
                    pub.send_frame(bytes([i]))
                pub.send_stats(b"S")
                d, seen = wait_for(q, is_kind(MessageKind.STATS))
                frames = [x for x in seen if is_kind(MessageKind.FRAMES)(x)]
                while len(frames) < 20:
                    d, more = wait_for(q, is_kind(MessageKind.FRAMES))
                    frames += [x for x in more if is_kind(MessageKind.FRAMES)(x)]
                assert [f.data for f in frames] == [bytes([i]) for i in range(20)]
                assert all(f.sent_time is not None and abs(f.recv_time - f.sent_time) < 5 for f in frames)
                # a late joiner asks the queryables
                assert sub.request_setup(timeout=2.0) == 2
                got = {}
                while len(got) < 2:
                    d, _ = wait_for(q, lambda d: getattr(d, "via_query", False))
                    got[d.kind] = d.data
                assert got == {MessageKind.INFO: b"INFO", MessageKind.TEXTURE: b"TEXTURE"}
                assert sub.encoder_alive()
                pub.publish_texture(b"REFRESHED")          # a refresh replaces what is served
                assert sub.request_setup(timeout=2.0) == 2
                d, _ = wait_for(q, lambda d: getattr(d, "via_query", False) and d.kind is MessageKind.TEXTURE)
                assert d.data == b"REFRESHED"
            wait_for(q, is_presence(False))       # the encoder closed: its token went away
            assert not sub.encoder_alive(timeout=0.5)
            assert sub.request_setup(timeout=0.5) == 0


def test_a_late_joiner_gets_the_whole_scene_chain_in_order():
    """AV1 scenes (protocol.scene_video) decode only after the scenes they are predicted from: the scene queryable
    answers a late joiner with every scene from the chain's key on, in order (no reply consolidated away), and a
    re-publication puts them all; a new key starts the chain afresh."""
    from protocol.messages import CODEC_AV1, SceneMessage, decode_message, encode_message

    def scene(number, key):
        return encode_message(SceneMessage(9, number, CODEC_AV1, 64, 48, (0.0,) * 6, bytes([number]) * 5, 0, key))

    ep = free_tcp_endpoint()
    q = queue.Queue()
    with open_session(build_config(listen=[ep])) as enc_z, open_session(build_config(connect=[ep])) as dec_z:
        with EncoderPublisher(enc_z, "t3") as pub:
            pub.announce(b"INFO")
            for number in range(4):
                pub.publish_setup(MessageKind.SCENE, scene(number, 0))
            with DecoderSubscription(dec_z, "t3", q.put) as sub:
                time.sleep(0.3)
                assert sub.request_setup(timeout=2.0) == 1 + 4
                got = []
                while len(got) < 4:
                    d, _ = wait_for(q, lambda d: getattr(d, "via_query", False) and d.kind is MessageKind.SCENE)
                    got.append(decode_message(d.data).number)
                assert got == [0, 1, 2, 3]
                pub.republish_setup([MessageKind.SCENE])
                again = []
                while len(again) < 4:
                    d, _ = wait_for(q, lambda d: not isinstance(d, Presence) and not d.via_query
                                    and d.kind is MessageKind.SCENE)
                    again.append(decode_message(d.data).number)
                assert again == [0, 1, 2, 3]
                pub.publish_setup(MessageKind.SCENE, scene(4, 4))          # a new key
                pub.publish_setup(MessageKind.SCENE, scene(5, 4))
                assert sub.request_setup(timeout=2.0) == 1 + 2
