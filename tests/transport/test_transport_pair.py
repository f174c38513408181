"""End to end over real Zenoh on 127.0.0.1 (free ports), encoder and decoders as separate processes:
frames and parameters arrive exactly, late joiners start at the next intra frame, a killed encoder is noticed
and its restart followed, garbage on the session's keys is rejected without stopping the decoder."""
import json
import signal
import subprocess
import time

import cv2
import numpy as np
import pytest

from common.params import PAPER_AUS
from child_process import PY, REPO, ChildProcess
from encoder.codec import EncoderConfig
from pair_material import H, W, count_video_frames, make_track, make_video
from protocol.quantiser import Quantiser
from protocol.session import free_tcp_endpoint



def encoder(ep_args, session, inp, log, *extra):
    return ChildProcess(["-m", "encoder", "send", str(inp), "--session", session, *ep_args, "--linger", "0.3", *extra], log)


def decoder(ep_args, session, log, *extra):
    return ChildProcess(["-m", "decoder", "--session", session, *ep_args, *extra], log)


def records_equal(sent_path, dec_path):
    """Decoded rows (by sequence number) equal the encoder's dequantised rows, bit for bit."""
    s, d = np.load(sent_path), np.load(dec_path)
    sent = dict(zip(s["seq"].tolist(), s["params"]))
    assert len(d["seq"]) > 0
    for seq, row, frozen in zip(d["seq"].tolist(), d["params"], d["frozen"]):
        if not frozen:
            assert np.array_equal(row, sent[seq], equal_nan=True), f"frame {seq} differs"
    return s, d


@pytest.mark.slow
def test_decoder_started_first_gets_every_frame_and_exact_parameters(tmp_path):
    n = 60
    make_track(tmp_path / "truth.npz", n)
    make_video(tmp_path / "video.avi", n)
    ep = free_tcp_endpoint()
    procs = []
    try:
        dec = decoder(["--connect", ep], "pair", tmp_path / "dec.log", "--exit-on-end",
                      "--report", str(tmp_path / "rep.json"), "--record", str(tmp_path / "dec.npz"),
                      "--out", str(tmp_path / "out.mp4"), "--frames-dir", str(tmp_path / "png"))
        procs.append(dec)
        dec.wait_for("waiting for session", 30)       # started before the encoder exists: it waits
        time.sleep(0.5)
        cfg = tmp_path / "zenoh.json5"                 # a standard Zenoh config file, used unchanged
        cfg.write_text('{\n  // the encoder listens; the decoder connects\n  mode: "peer",\n'
                       f'  listen: {{ endpoints: ["{ep}"] }},\n  scouting: {{ multicast: {{ enabled: false }} }},\n}}\n')
        enc = encoder(["--zenoh-config", str(cfg)], "pair", tmp_path / "video.avi", tmp_path / "enc.log",
                      "--params", str(tmp_path / "truth.npz"), "--wait-for-decoder", "20",
                      "--record", str(tmp_path / "sent.npz"))
        procs.append(enc)
        assert enc.wait(60) == 0, enc.text()
        assert dec.wait(30) == 0, dec.text()
        assert f"sent {n} frames" in enc.text()
        rep = json.loads((tmp_path / "rep.json").read_text())
        assert rep["frames_received"] == n and rep["frames_lost"] == 0 and rep["frames_rendered"] == n
        assert rep["rejected"] == {} and rep["epochs"] == 1 and rep["encoder_left"] == 1
        # stats are DROP / low priority by design: a loaded machine may drop some, never frames
        assert 0 < rep["stats_received"] <= n and rep["encoder_residual_psnr_db"]["mean"] > 0
        for key in ("fps", "bitrate_bps", "latency_ms", "decoder_ms_per_frame"):
            assert key in rep
        lat = rep["latency_ms"]
        assert 0 < lat["p50"] <= lat["p95"] <= lat["p99"] <= lat["max"]
        s, d = records_equal(tmp_path / "sent.npz", tmp_path / "dec.npz")
        assert d["seq"].tolist() == s["seq"].tolist() == list(range(n))
        truth = np.load(tmp_path / "truth.npz")["params"]
        # the encoder's noise gate keeps a value until the input moves more than `hysteresis` steps from it
        steps = Quantiser.default(PAPER_AUS, (W, H)).steps
        assert np.all(np.abs(d["params"] - truth) <= (EncoderConfig.hysteresis + 1e-9) * steps + 1e-12)
        assert len(list((tmp_path / "png").glob("*.png"))) == n
        cap = cv2.VideoCapture(str(tmp_path / "out.mp4"))
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == n
        ok, frame = cap.read()
        assert ok and frame.shape == (H, W, 3) and frame.max() > 0   # a textured face was drawn
    finally:
        for p in procs:
            p.close()


@pytest.mark.slow
def test_late_joiner_renders_within_one_intra_period_next_to_a_first_decoder(tmp_path):
    n, period = 200, 25
    make_track(tmp_path / "truth.npz", n)
    ep = free_tcp_endpoint()
    procs = []
    try:
        enc = encoder(["--listen", ep], "late", tmp_path / "truth.npz", tmp_path / "enc.log", "--fps", "50",
                      "--intra-period", str(period), "--wait-for-decoder", "20", "--record", str(tmp_path / "sent.npz"))
        procs.append(enc)
        a = decoder(["--connect", ep], "late", tmp_path / "a.log", "--exit-on-end",
                    "--report", str(tmp_path / "a.json"), "--record", str(tmp_path / "a.npz"))
        procs.append(a)
        a.wait_for("following encoder epoch", 30)
        time.sleep(1.0)                                   # about 50 frames into the stream
        b = decoder(["--connect", ep], "late", tmp_path / "b.log", "--exit-on-end",
                    "--report", str(tmp_path / "b.json"), "--record", str(tmp_path / "b.npz"))
        procs.append(b)
        assert enc.wait(60) == 0, enc.text()
        assert a.wait(30) == 0 and b.wait(30) == 0, a.text() + b.text()
        ra = json.loads((tmp_path / "a.json").read_text())
        rb = json.loads((tmp_path / "b.json").read_text())
        assert ra["frames_received"] == n and ra["frames_lost"] == 0
        records_equal(tmp_path / "sent.npz", tmp_path / "a.npz")
        assert 0 < rb["frames_received"] < n and rb["frames_lost"] == 0
        assert rb["frames_waiting_intra"] < period           # drew within one intra period of joining
        assert rb["first_rendered_intra"] is True             # ... starting at an intra frame
        assert rb["frames_rendered"] == rb["frames_received"] - rb["frames_waiting_intra"]
        s, d = records_equal(tmp_path / "sent.npz", tmp_path / "b.npz")
        assert d["seq"][-1] == n - 1 and not d["frozen"].any()
    finally:
        for p in procs:
            p.close()


@pytest.mark.slow
def test_killed_encoder_is_noticed_and_its_restart_followed(tmp_path):
    make_track(tmp_path / "long.npz", 1000, seed=1)
    make_track(tmp_path / "short.npz", 40, seed=2)
    ep = free_tcp_endpoint()
    procs = []
    try:
        dec = decoder(["--connect", ep], "restart", tmp_path / "dec.log", "--report", str(tmp_path / "rep.json"),
                      "--record", str(tmp_path / "dec.npz"))
        procs.append(dec)
        dec.wait_for("waiting for session", 30)
        first = encoder(["--listen", ep], "restart", tmp_path / "long.npz", tmp_path / "enc1.log", "--fps", "50",
                        "--wait-for-decoder", "20")
        procs.append(first)
        dec.wait_for("following encoder epoch", 30)
        time.sleep(0.5)
        first.p.send_signal(signal.SIGKILL)                 # no goodbye: the link just dies
        first.p.wait(5)
        dec.wait_for("the encoder left", 15)
        second = encoder(["--listen", ep], "restart", tmp_path / "short.npz", tmp_path / "enc2.log", "--fps", "50",
                         "--wait-for-decoder", "20", "--record", str(tmp_path / "sent.npz"))
        procs.append(second)
        assert second.wait(60) == 0, second.text()
        dec.wait_for("the encoder left", 15, count=2)
        dec.p.send_signal(signal.SIGTERM)                   # the report is written on SIGTERM
        assert dec.wait(15) == 0, dec.text()
        assert dec.text().count("following encoder epoch") == 2
        rep = json.loads((tmp_path / "rep.json").read_text())
        assert rep["epochs"] == 2 and rep["encoder_left"] == 2
        s, d = records_equal(tmp_path / "sent.npz", tmp_path / "dec.npz")   # the record holds the last epoch
        assert d["seq"].tolist() == list(range(40))
    finally:
        for p in procs:
            p.close()


GARBAGE = r'''
import os, sys, time, zlib, random
from protocol.session import build_config, open_session
from protocol.messages import InfoMessage, encode_message
ep, session, seconds, stop = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4]
rng = random.Random(7)
info = InfoMessage.create(["jaw_drop"], (64, 48), 25.0)
good_info = encode_message(info)
# an info for another model: same layout, checksum bytes changed, CRC recomputed (valid envelope, foreign model)
body = bytearray(good_info[:-4]); body[good_info.find(bytes.fromhex(info.model_checksum))] ^= 0xFF
foreign = bytes(body) + zlib.crc32(bytes(body)).to_bytes(4, "little")
with open_session(build_config(connect=[ep])) as z:
    pubs = {k: z.declare_publisher(f"mbvp/{session}/{k}") for k in ("info", "texture", "frames", "stats", "x")}
    print("garbage on", flush=True)
    end = time.monotonic() + seconds
    while time.monotonic() < end and not os.path.exists(stop):
        for k, p in pubs.items():
            choice = rng.randrange(7)
            if choice == 6:                                                  # a frames head, random check and bytes
                p.put(bytes([0x80 | rng.randrange(32)]) + os.urandom(rng.randrange(1, 10)))
            elif choice == 0:
                p.put(os.urandom(rng.randrange(0, 64)))
            elif choice == 1:
                p.put(good_info[:rng.randrange(len(good_info))])              # truncated
            elif choice == 2:
                b = bytearray(good_info); b[rng.randrange(len(b))] ^= 1 << rng.randrange(8); p.put(bytes(b))
            elif choice == 3:
                p.put(b"MBVP" + os.urandom(30))
            elif choice == 4 and k != "info":
                p.put(good_info)                                             # a valid message, wrong key
            else:
                p.put(foreign)
        time.sleep(0.01)
'''


@pytest.mark.slow
def test_garbage_on_the_session_keys_does_not_stop_the_decoder(tmp_path):
    n = 80
    make_track(tmp_path / "truth.npz", n)
    ep = free_tcp_endpoint()
    procs = []
    try:
        dec = decoder(["--listen", ep], "noisy", tmp_path / "dec.log", "--exit-on-end", "--quiet",
                      "--report", str(tmp_path / "rep.json"), "--record", str(tmp_path / "dec.npz"))
        procs.append(dec)
        junk = ChildProcess(["-c", GARBAGE, ep, "noisy", "30", str(tmp_path / "stop")], tmp_path / "junk.log")
        procs.append(junk)
        junk.wait_for("garbage on", 30)
        time.sleep(0.5)                                      # garbage before the session exists, then during it
        enc = encoder(["--connect", ep], "noisy", tmp_path / "truth.npz", tmp_path / "enc.log", "--fps", "50",
                      "--wait-for-decoder", "20", "--record", str(tmp_path / "sent.npz"))
        procs.append(enc)
        assert enc.wait(60) == 0, enc.text()
        assert dec.wait(30) == 0, dec.text()                 # garbage all along, after the encoder's end too
        (tmp_path / "stop").touch()
        assert junk.wait(30) == 0, junk.text()
        rep = json.loads((tmp_path / "rep.json").read_text())
        # random bytes on the frames key that happen to pass the CRC-8 (1/256 per candidate position,
        # protocol/README.md) are counted as received frames: a few at most, each at most a bundle of 8 (those
        # before the first real frame, which nothing places, wait for an intra frame). One placed ahead of the
        # stream costs no real frame (decoder/jitter_buffer.py): none is counted lost
        placed = rep["frames_received"] - rep["frames_waiting_intra"]
        assert n <= placed <= n + 16 and rep["frames_lost"] == 0 and rep["epochs"] == 1
        assert sum(rep["rejected"].values()) > 50
        reasons = " ".join(rep["rejected"])
        for why in ("CRC", "truncated", "model checksum", "message on the", "check fails"):
            assert why in reasons, rep["rejected"]
        s, d = np.load(tmp_path / "sent.npz"), np.load(tmp_path / "dec.npz")
        assert set(s["seq"].tolist()) <= set(d["seq"].tolist())            # every real frame was drawn
        assert np.array_equal(d["params"][-1], s["params"][-1])              # and the last exactly
        assert "rejected a sample" in dec.text()            # logged, with the reason
    finally:
        for p in procs:
            p.close()


def test_bad_command_lines_are_one_line_errors(tmp_path):
    cases = [
        (["-m", "decoder", "--session", "s"], "no Zenoh endpoint"),
        (["-m", "decoder", "--session", "a/b", "--listen", free_tcp_endpoint()], "bad session name"),
        (["-m", "decoder", "--session", "s", "--listen", free_tcp_endpoint(), "--out", str(tmp_path / "x.gif")],
         "extension"),
        (["-m", "encoder", "send", str(tmp_path / "none.npz"), "--session", "s", "--listen", free_tcp_endpoint()],
         "no such parameter file"),
        (["-m", "encoder", "send", str(tmp_path / "none.mp4"), "--session", "s", "--listen", free_tcp_endpoint()],
         "no such file"),
        (["-m", "encoder", "send", str(tmp_path / "none.mp4"), "--session", "s", "--listen", free_tcp_endpoint(),
          "--frame-cpu", "4096"], "--frame-cpu 4096"),
        (["-m", "encoder", "send", str(tmp_path / "none.mp4"), "--session", "s", "--listen", free_tcp_endpoint(),
          "--aus", "jaw_drop,smile"], "unknown AU 'smile'"),
    ]
    for args, needle in cases:
        r = subprocess.run([PY, *args], cwd=REPO, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (args, r.stderr)
        assert needle in r.stderr and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, \
            (args, r.stderr)


@pytest.mark.slow
def test_sigint_stops_the_encoder_cleanly_and_the_decoder_sees_the_end(tmp_path):
    make_track(tmp_path / "long.npz", 2000)
    ep = free_tcp_endpoint()
    procs = []
    try:
        dec = decoder(["--listen", ep], "stop", tmp_path / "dec.log", "--exit-on-end", "--report",
                      str(tmp_path / "rep.json"))
        procs.append(dec)
        enc = encoder(["--connect", ep], "stop", tmp_path / "long.npz", tmp_path / "enc.log", "--fps", "50",
                      "--wait-for-decoder", "20")
        procs.append(enc)
        dec.wait_for("following encoder epoch", 30)
        time.sleep(0.5)
        enc.p.send_signal(signal.SIGINT)
        assert enc.wait(20) == 0, enc.text()
        last = enc.text().strip().splitlines()[-1]
        assert "sent" in last and "bit/s" in last and "ms per frame" in last, last
        sent = int(last.split("sent ")[1].split()[0])
        assert dec.wait(20) == 0, dec.text()                 # --exit-on-end: the token went away
        rep = json.loads((tmp_path / "rep.json").read_text())
        assert 0 < sent < 2000 and rep["frames_received"] == sent and rep["frames_lost"] == 0
    finally:
        for p in procs:
            p.close()


FRANCK = REPO.parent / "shared" / "data" / "franck.mp4"


@pytest.mark.slow
@pytest.mark.skipif(not FRANCK.exists(), reason=f"test video {FRANCK} not present")
def test_live_tracking_of_a_real_video_reaches_the_decoder(tmp_path):
    ep = free_tcp_endpoint()
    procs = []
    try:
        dec = decoder(["--listen", ep], "live", tmp_path / "dec.log", "--exit-on-end",
                      "--report", str(tmp_path / "rep.json"), "--record", str(tmp_path / "dec.npz"))
        procs.append(dec)
        enc = encoder(["--connect", ep], "live", FRANCK, tmp_path / "enc.log", "--frames", "30",
                      "--as-fast-as-possible", "--wait-for-decoder", "20", "--record", str(tmp_path / "sent.npz"))
        procs.append(enc)
        assert enc.wait(240) == 0, enc.text()
        assert dec.wait(30) == 0, dec.text()
        rep = json.loads((tmp_path / "rep.json").read_text())
        assert rep["frames_received"] == 30 and rep["frames_lost"] == 0
        assert rep["encoder_residual_psnr_db"]["mean"] > 20          # the tracked face matches the video
        s, d = records_equal(tmp_path / "sent.npz", tmp_path / "dec.npz")
        assert len(s["shape_names"]) > 0 and np.array_equal(s["shape"], d["shape"])   # sigma travelled in info
    finally:
        for p in procs:
            p.close()


@pytest.mark.slow
def test_every_frame_of_a_file_is_decoded_from_the_first(tmp_path):
    """Issue 13: `encoder send` on a 75-frame file with the automatic start: the decoder receives and draws all
    75 frames, the first at source frame 0, and its video has 75 frames."""
    from demo.synth_cli import write_video
    from synthetic_material import synthetic_sequence
    frames, _ = synthetic_sequence(75, 256, 5)
    write_video(str(tmp_path / "video.avi"), frames, 25.0, 256)
    ep = free_tcp_endpoint()
    procs = []
    try:
        dec = decoder(["--listen", ep], "all", tmp_path / "dec.log", "--exit-on-end", "--out", str(tmp_path / "out.avi"),
                      "--report", str(tmp_path / "rep.json"), "--record", str(tmp_path / "dec.npz"))
        procs.append(dec)
        dec.wait_for("waiting for session", 60)
        enc = encoder(["--connect", ep], "all", tmp_path / "video.avi", tmp_path / "enc.log",
                      "--wait-for-decoder", "20", "--record", str(tmp_path / "sent.npz"))
        procs.append(enc)
        assert enc.wait(240) == 0, enc.text()
        assert dec.wait(30) == 0, dec.text()
        rep = json.loads((tmp_path / "rep.json").read_text())
        assert rep["frames_received"] == 75 and rep["frames_lost"] == 0 and rep["frames_rendered"] == 75
        assert rep["startup_ms"] > 0 and rep["frames_startup"] >= 1
        s, d = records_equal(tmp_path / "sent.npz", tmp_path / "dec.npz")
        assert s["source_index"].tolist() == list(range(75)) and d["seq"].tolist() == list(range(75))
        assert count_video_frames(tmp_path / "out.avi") == 75
    finally:
        for p in procs:
            p.close()
