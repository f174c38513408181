"""The decoder's watch over its Zenoh session (decoder.link_watch), with a real session on 127.0.0.1: a missing
setup is asked for on the back channel, sooner on a link that loses."""
import time

import numpy as np

from decoder.codec import Decoder
from decoder.link_watch import SETUP_FEEDBACK_DATAGRAM_S, SETUP_FEEDBACK_S, LinkWatch
from demo.link_relay import free_port
from protocol.session import DecoderSubscription, Presence, build_config, open_session


def test_a_missing_setup_is_asked_for_on_the_back_channel_sooner_on_a_link_that_loses():
    """An encoder's token is there but no info: the setup is queried at once, and asked for on the back channel
    once it has been missing SETUP_FEEDBACK_DATAGRAM_S on UDP (a lost query waits 1 s for nothing), only after
    SETUP_FEEDBACK_S on TCP, and again as often while it stays missing."""
    assert SETUP_FEEDBACK_DATAGRAM_S < SETUP_FEEDBACK_S
    z = open_session(build_config(listen=[f"tcp/127.0.0.1:{free_port('tcp')}"]))
    try:
        for datagram, wait in ((True, SETUP_FEEDBACK_DATAGRAM_S), (False, SETUP_FEEDBACK_S)):
            decoder = Decoder()
            watch = LinkWatch(decoder, f"w{int(datagram)}", feedback=True, datagram=datagram)
            with DecoderSubscription(z, f"w{int(datagram)}", lambda d: None) as sub:
                watch.attach(z, sub)
                decoder.deliver(Presence(True, time.time(), f"mbvp/w{int(datagram)}/alive"))
                assert decoder.receiver.setup_missing
                t0 = time.monotonic()
                asked = {}
                for dt in np.round(np.arange(0.0, 2.0 * SETUP_FEEDBACK_S + 0.01, 0.05), 2):
                    watch.tick(t0 + dt)
                    asked[float(dt)] = watch.sent["setup"]
            times = [dt for dt, n in asked.items() if n > asked.get(round(dt - 0.05, 2), 0)]   # each ask
            assert wait - 1e-6 <= times[0] < wait + 0.1, (datagram, asked)
            gaps = np.diff(times)
            assert len(times) >= 2 and np.all(gaps >= wait - 0.05) and np.all(gaps < wait + 0.1), (datagram, asked)
    finally:
        z.close()
