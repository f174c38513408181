"""Declarations made again (protocol.redeclare), between two real Zenoh sessions on 127.0.0.1 through a counting
relay: Zenoh sends nothing for a second subscriber on a key its session already declared, a variant of the key
goes on the wire; a subscription or queryable declared several times hands every sample or query over once."""
import time

import zenoh

from demo.link_relay import LinkRelay, free_port
from protocol.keys import MessageKind
from protocol.messages import InfoMessage, encode_message
from protocol.redeclare import variant
from protocol.session import DecoderSubscription, EncoderPublisher, build_config, open_session

INFO = encode_message(InfoMessage.create(("jaw_drop",), (64, 48), 25.0, intra_period=50, texture_size=(0, 0),
                                         first_capture_ns=10**9))


def test_variants_match_the_key_and_run_out():
    assert [variant("mbvp/s/info", n) for n in range(8)] == [
        "mbvp/s/info", "$*mbvp/s/info", "m$*bvp/s/info", "mb$*vp/s/info", "mbv$*p/s/info", "mbvp$*/s/info",
        "$*m$*bvp/s/info", "$*mb$*vp/s/info"]
    every = [variant("mbvp/s/info", n) for n in range(32)]
    assert len(set(every)) == 32 and every[-1] == "$*m$*b$*v$*p$*/s/info" and variant("mbvp/s/info", 32) is None
    for v in every:                                   # each a valid key expression matching the key, and no other
        k = zenoh.KeyExpr(v)
        assert k.intersects(zenoh.KeyExpr("mbvp/s/info")) and not k.intersects(zenoh.KeyExpr("mbvp/s/frames"))


def settle(cond, timeout=3.0):
    end = time.monotonic() + timeout
    while not cond() and time.monotonic() < end:
        time.sleep(0.02)
    time.sleep(0.2)                 # and whatever else was on its way


def test_a_subscription_declared_again_goes_on_the_wire_and_delivers_once(tmp_path):
    port = free_port("tcp")
    got = []
    with LinkRelay("tcp", port) as relay:
        dec = open_session(build_config(listen=[f"tcp/127.0.0.1:{port}"]))
        enc = open_session(build_config(connect=[relay.endpoint]))
        try:
            settle(lambda: any(dec.info.peers_zid()))
            twin = dec.declare_subscriber("mbvp/t/frames", lambda s: None)
            sub = DecoderSubscription(dec, "t", got.append)
            pub = EncoderPublisher(enc, "t", intra=lambda: None)
            settle(pub.subscribers_present)
            before = relay.counts().down.bytes          # decoder -> encoder
            extra = dec.declare_subscriber("mbvp/t/frames", lambda s: None)    # a twin: Zenoh sends nothing
            settle(lambda: False, 0.3)
            assert relay.counts().down.bytes == before
            sub.declare_again([MessageKind.FRAMES])                            # a variant: a declaration
            settle(lambda: relay.counts().down.bytes > before)
            assert relay.counts().down.bytes > before
            enc.put("mbvp/t/frames", b"\x80abc")
            pub.publish_info(INFO)
            settle(lambda: len(got) >= 2)
            assert sorted(d.kind.value for d in got) == ["frames", "info"]         # each once
            pub.redeclare()                                                   # queryables (and feedback) again
            got.clear()
            assert sub.request_setup(timeout=2.0) == 1 and [d.kind for d in got] == [MessageKind.INFO]
            pub.close(linger=0)
            sub.close()
            extra.undeclare()
            twin.undeclare()
        finally:
            enc.close()
            dec.close()
