"""Impaired links without netem (issue 17): real encoder and decoder processes over real Zenoh, through
demo.link_relay's user-space relay. UDP with 20 +- 5 ms and 1 % or 5 % of the datagrams lost from the first
one on (the handshake, the declarations and the setup puts too): the session starts, >= 90 % of the sent
frames are drawn with their own parameters, bit for bit, every frozen stretch is shorter than one intra
period, the rest is frozen (the last good face), never garbage, and the decoder recovers. TCP under delay
spikes: every frame arrives, none waits longer than a spike's hold (plus the delay and some slack for a loaded
machine), and the latency does not build up from one spike to the next.
"""
import json

import numpy as np
import pytest

from child_process import ChildProcess
from demo.link_relay import LinkRelay, free_port
from demo.loopback_report import delivery_figures
from pair_material import make_track, make_video

pytestmark = pytest.mark.slow

FPS = 25.0
PERIOD = 50                 # 2 s of frames: a frozen stretch ends sooner (resends, intra frames asked for; the
#                             encoder's own periodic intra frame is 10 s apart)
UDP_FRAMES = 500                # 20 s: a start that needs a second session costs a few per cent of it
SPIKE_HOLD_MS, DELAY_MS = 300, 20


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    folder = tmp_path_factory.mktemp("clip")
    make_track(folder / "truth.npz", UDP_FRAMES, FPS)
    make_video(folder / "video.avi", UDP_FRAMES, FPS)
    return folder


def pair(tmp_path, clip, kind, spec, frames):
    """Decoder listening, encoder replaying the clip through an impairing relay; (sent, decoded, decoder report,
    relay counts, encoder log)."""
    port = free_port(kind)
    procs = []
    with LinkRelay(kind, port, spec) as relay:
        try:
            dec = ChildProcess(["-m", "decoder", "--session", "imp", "--listen", f"{kind}/127.0.0.1:{port}",
                                "--exit-on-end", "--max-seconds", "60", "--record", str(tmp_path / "dec.npz"),
                                "--report", str(tmp_path / "dec.json")], tmp_path / "dec.log")
            procs.append(dec)
            dec.wait_for("waiting for session", 30)
            enc = ChildProcess(["-m", "encoder", "send", str(clip / "video.avi"), "--params", str(clip / "truth.npz"),
                                "--session", "imp", "--connect", relay.endpoint, "--frames", str(frames),
                                "--wait-for-decoder", "20", "--linger", "0.5", "--record", str(tmp_path / "sent.npz")],
                               tmp_path / "enc.log")
            procs.append(enc)
            assert enc.wait(90) == 0, enc.text()
            assert dec.wait(60) == 0, dec.text()
        finally:
            for p in procs:
                p.close()
        counts = relay.counts()
    report = json.loads((tmp_path / "dec.json").read_text())
    return np.load(tmp_path / "sent.npz"), np.load(tmp_path / "dec.npz"), report, counts, enc.text()


def fates(sent, dec, intra_period):
    """demo.loopback_report's account of the sent frames (own parameters, frozen, never, garbage, stretches)."""
    return delivery_figures(sent["seq"], sent["params"], dec["seq"], dec["params"], dec["frozen"], intra_period)


@pytest.mark.parametrize("loss, seed", [(1, 3), (5, 5)])
def test_udp_loss_from_the_first_datagram_freezes_briefly_never_draws_garbage_and_recovers(tmp_path, clip, loss, seed):
    spec = f"delay=20ms,jitter=5ms,loss={loss}%,seed={seed}"       # lossy from the handshake on: the start too
    sent, dec, rep, counts, enc_log = pair(tmp_path, clip, "udp", spec, UDP_FRAMES)
    fig = fates(sent, dec, rep["intra_period"])
    assert fig["frames_sent"] == UDP_FRAMES and rep["epochs"] == 1      # the session started, once
    assert counts.up.dropped >= 2, counts                               # the link did lose datagrams
    assert fig["garbage"] == 0                                          # never a wrong face
    assert fig["own_fraction"] >= 0.90, (fig, rep)
    assert fig["frozen_stretches"]["longest_frames"] < PERIOD, fig
    # the decoder saw the gaps and asked; the encoder answered from its history
    assert rep["feedback"]["sent"]["resend"] >= 1 and "frames messages sent again" in enc_log
    # it recovers: the last intra period is drawn with its own parameters but for a stray loss
    tail = fates({k: sent[k][-PERIOD:] for k in ("seq", "params")}, dec, PERIOD)
    assert tail["own_fraction"] >= 0.8, tail
    frozen_rows = dec["params"][dec["frozen"]]
    assert np.all(np.isfinite(frozen_rows))                            # a frozen frame shows the last good face


def test_tcp_delay_spikes_delay_frames_by_at_most_the_hold_and_lose_none(tmp_path, clip):
    spec = f"delay={DELAY_MS}ms,spike=2s/{SPIKE_HOLD_MS}ms"
    n = 175                                                           # 7 s: three spikes
    sent, dec, rep, counts, _ = pair(tmp_path, clip, "tcp", spec, n)
    fig = fates(sent, dec, rep["intra_period"])
    assert fig["rendered_own"] == n and rep["frames_lost"] == 0       # TCP: every frame, in order, exact
    latency = dec["latency_ms"]
    assert np.percentile(latency, 50) < DELAY_MS + 100
    # a frame captured during a stall leaves when it ends: the spikes did happen ...
    assert np.mean(latency > SPIKE_HOLD_MS / 2) >= 0.03, np.sort(latency)[-20:]
    # ... and delay frames by at most the hold, with room for a loaded machine: nothing queues up behind them
    assert latency.max() < SPIKE_HOLD_MS + DELAY_MS + 500, np.sort(latency)[-20:]
    last = latency[-25:]
    assert np.median(last) < DELAY_MS + 100                           # the last second as quick as the first
