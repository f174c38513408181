"""Benchmark of the transport: what Zenoh adds between the encoder's `put` and the decoder's receipt of each
frame, on loopback at 25 fps, and whether any frame is lost on a reliable link (issue 5's targets).

Two measurements, each with the real `python -m encoder send` replaying a synthetic parameter track in real
time: (1) a probe subscriber that only timestamps samples (the transport alone, several runs, medians
quoted), (2) the real decoder (`--report`), whose transport time includes waiting for its own busy thread
and whose capture -> rendered latency is the whole chain. Targets: transport p99 <= 2 ms, no frame lost.
`run(quick, progress)`: progress (demo.benchmarks.progress) steps once per run.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from common.param_file import ParamTrack
from common.params import GLOBAL_NAMES, PAPER_AUS
from common.projection import FaceShape
from demo.benchmarks.progress import Steps

FPS = 25.0
TARGET_P99_MS = 2.0
W, H = 320, 240
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _track(path: str, seconds: float) -> int:
    n = int(round(seconds * FPS))
    rng = np.random.default_rng(0)
    t = np.arange(n) / FPS
    p = np.zeros((n, 12))
    for j, amp in ((0, 0.1), (1, 0.25), (2, 0.05), (4, 0.05), (5, 0.05), (6, 0.5), (8, 0.3)):
        p[:, j] = amp * np.sin(2 * np.pi * rng.uniform(0.1, 1.0) * t + rng.uniform(0, 6))
    shape = FaceShape(au_names=PAPER_AUS)
    v = np.array([shape.project(x, W, H) for x in p])
    ParamTrack(list(GLOBAL_NAMES + PAPER_AUS), p, [], np.zeros(0), v, (W, H), FPS).save(path)
    return n


def _spawn(args, log):
    return subprocess.Popen([sys.executable, *args], cwd=REPO, stdout=log, stderr=subprocess.STDOUT)


def _finish(procs, timeout):
    end = time.monotonic() + timeout
    codes = []
    for p in procs:
        try:
            codes.append(p.wait(max(0.1, end - time.monotonic())))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            codes.append(-9)
    return codes


def _stats(ms) -> dict:
    v = np.asarray(ms, float)
    if not v.size:
        return {"p50": 0.0, "p95": 0.0, "p99": 0.0, "max": 0.0}
    return {"p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max())}


def probe_run(track: str, n: int, seconds: float, workdir: str) -> dict:
    """One run: the encoder replays `track` in real time to a probe subscriber that timestamps frames."""
    from protocol.session import free_tcp_endpoint
    ep = free_tcp_endpoint()
    out = os.path.join(workdir, "probe.json")
    with open(os.path.join(workdir, "probe.log"), "w") as log:
        sub = _spawn(["-m", "demo.benchmarks.transport", "probe", ep, out], log)
        time.sleep(1.0)
        enc = _spawn(["-m", "encoder", "send", track, "--session", "bench", "--connect", ep, "--quiet",
                      "--wait-for-decoder", "20", "--zenoh-timestamps"], log)
        codes = _finish([enc, sub], seconds + 60)
    r = json.load(open(out)) if os.path.exists(out) else {"transport_ms": [], "seqs": []}
    seqs = r["seqs"]
    missing = sorted(set(range(n)) - set(seqs))
    return {"frames_sent": n, "frames_received": len(seqs), "frames_lost": len(missing), "missing": missing[:20],
            "transport_ms": _stats(r["transport_ms"]), "exit_codes": codes}


def pair_run(track: str, n: int, seconds: float, workdir: str) -> dict:
    """The real encoder and decoder; the decoder's report."""
    from protocol.session import free_tcp_endpoint
    ep = free_tcp_endpoint()
    rep = os.path.join(workdir, "decoder.json")
    with open(os.path.join(workdir, "pair.log"), "w") as log:
        dec = _spawn(["-m", "decoder", "--session", "bench", "--listen", ep, "--exit-on-end", "--quiet",
                      "--report", rep], log)
        time.sleep(1.0)
        enc = _spawn(["-m", "encoder", "send", track, "--session", "bench", "--connect", ep, "--quiet",
                      "--no-analysis", "--wait-for-decoder", "20", "--zenoh-timestamps"], log)
        codes = _finish([enc, dec], seconds + 60)
    r = json.load(open(rep)) if os.path.exists(rep) else {}
    return {"frames_sent": n, "frames_received": int(r.get("frames_received", 0)),
            "frames_lost": max(int(r.get("frames_lost", n)), n - int(r.get("frames_received", 0))),
            "transport_ms": r.get("transport_ms", _stats([])), "latency_ms": r.get("latency_ms", _stats([])),
            "decoder_ms_per_frame": r.get("decoder_ms_per_frame", {"p50": 0.0, "p99": 0.0}),
            "bitrate_bps": float(r.get("bitrate_bps", 0.0)), "exit_codes": codes}


def run(quick: bool, progress=None) -> dict:
    seconds = 5.0 if quick else 60.0      # quick: CI checks completeness, the full run measures
    runs = 1 if quick else 3
    steps = Steps(progress, runs + 1)     # each probe run, the decoder's run (the track costs little)
    with tempfile.TemporaryDirectory(prefix="mbvp-transport-") as tmp:
        track = os.path.join(tmp, "track.npz")
        n = _track(track, seconds)
        probes = []
        for _ in range(runs):
            probes.append(probe_run(track, n, seconds, tmp))
            steps.step()
        pair = pair_run(track, n, seconds, tmp)
        steps.step()
    med = lambda key: float(np.median([p["transport_ms"][key] for p in probes]))
    transport = {k: med(k) for k in ("p50", "p95", "p99", "max")}
    lost = int(sum(p["frames_lost"] for p in probes)) + pair["frames_lost"]
    return {
        "fps": FPS, "seconds_per_run": seconds, "runs": runs, "frames_per_run": n,
        "transport_ms": transport,                       # medians over the probe runs
        "probe_runs": probes,
        "pair": pair,
        "frames_lost_total": lost,
        "target_p99_ms": TARGET_P99_MS,
        "meets_latency_target": bool(transport["p99"] <= TARGET_P99_MS),
        "meets_loss_target": bool(lost == 0),
    }


def markdown(result: dict) -> str:
    t, p = result["transport_ms"], result["pair"]
    lines = [
        f"### Transport (loopback, {result['fps']:g} fps, {result['runs']} x {result['seconds_per_run']:g} s)",
        "",
        "| measurement | p50 ms | p95 ms | p99 ms | max ms | frames lost |",
        "|---|---|---|---|---|---|",
        f"| put -> probe subscriber (median of runs) | {t['p50']:.2f} | {t['p95']:.2f} | {t['p99']:.2f} | "
        f"{t['max']:.2f} | {sum(r['frames_lost'] for r in result['probe_runs'])} |",
        f"| put -> decoder process | {p['transport_ms']['p50']:.2f} | {p['transport_ms']['p95']:.2f} | "
        f"{p['transport_ms']['p99']:.2f} | {p['transport_ms']['max']:.2f} | {p['frames_lost']} |",
        f"| capture -> rendered (decoder) | {p['latency_ms']['p50']:.2f} | {p['latency_ms']['p95']:.2f} | "
        f"{p['latency_ms']['p99']:.2f} | {p['latency_ms']['max']:.2f} | |",
        "",
        f"Target: transport p99 <= {result['target_p99_ms']:g} ms: "
        f"{'met' if result['meets_latency_target'] else 'NOT met'}; no frame lost: "
        f"{'met' if result['meets_loss_target'] else 'NOT met'} "
        f"({result['frames_lost_total']} lost of {result['frames_per_run'] * (result['runs'] + 1)}).",
    ]
    return "\n".join(lines)


def _probe(ep: str, out: str) -> int:
    """Subscriber that only timestamps: `python -m demo.benchmarks.transport probe EP OUT.json` (the frames are
    placed by a parameter-only decoder.Decoder, which needs the session's info: it asks for it)."""
    import queue

    from decoder.codec import Decoder, RenderedFrame, SetupNeeded
    from protocol.keys import MessageKind
    from protocol.session import DecoderSubscription, Presence, build_config, open_session
    q: queue.Queue = queue.Queue()
    transport, seqs = [], []
    seen_frames = False
    decoder = Decoder(render=False)
    with open_session(build_config(listen=[ep])) as zs, DecoderSubscription(zs, "bench", q.put) as sub:
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            try:
                d = q.get(timeout=0.5)
            except queue.Empty:
                continue
            if isinstance(d, Presence) and not d.alive and seen_frames:
                break
            if not isinstance(d, Presence) and d.kind is MessageKind.FRAMES and d.sent_time is not None:
                transport.append((d.recv_time - d.sent_time) * 1e3)
            for item in decoder.deliver(d):
                if isinstance(item, SetupNeeded):
                    sub.request_setup_soon(urgent=item.urgent)
                elif isinstance(item, RenderedFrame):
                    seqs.append(item.frame.seq)
                    seen_frames = True
    with open(out, "w") as fh:
        json.dump({"transport_ms": transport, "seqs": seqs}, fh)
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "probe":
        sys.exit(_probe(sys.argv[2], sys.argv[3]))
    quick = "--quick" in sys.argv
    res = run(quick)
    print(markdown(res))
    print(json.dumps(res, indent=1))
