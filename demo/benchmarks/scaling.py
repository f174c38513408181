"""Scaling: the AAM tracker's cost against the normalised image size and texture modes (Sec. IV.D, VI),
the decoder's render rate against output size (common.renderer), and the encoder with several sessions.

Sessions: N `python -m encoder track` processes on the same synthetic video at once, on this machine's
cores; CPU from os.wait4 (the child's rusage), per-frame time from the parameter file's `ms` column.
`run(quick, progress)`: progress (demo.benchmarks.progress) steps per tracking run, render size and batch.
"""
from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

from demo.benchmarks.progress import Steps

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SIZES = ((40, 42), (80, 84), (160, 168))
MODES = (5, 10, 20)
RENDER_SIDES = (256, 512, 1024)
SESSIONS = (1, 2, 4)
QUICK_ENROL_FRAMES = 3         # quick: a 3-frame enrolment (U training dominates the cost of a config)
SINGLE_THREAD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _label(size) -> str:
    return f"{size[0]}x{size[1]}"


# ---- tracker ------------------------------------------------------------------------------------
def _sequence(frames: int, fps: float, seed: int = 3):
    from demo.synthetic import make_sequence
    seq = make_sequence(None, frames=frames, size=512, fps=fps, seed=seed, motion="gentle")
    out = list(seq.frames)
    seq.close()
    return out, seq.truth


def tracker_cost(frames, truth, size, modes: int, quick: bool) -> dict:
    """One tracking run from frame 0 of the truth: ms per frame and per iteration after enrolment."""
    from common.params import FaceParams
    from encoder.tracker import AamTracker, InitialFit, TrackerConfig
    cfg = TrackerConfig(size=size, n_modes=modes)
    if quick:
        cfg.max_enrol_frames, cfg.refine_rounds = QUICK_ENROL_FRAMES, 0
    init = InitialFit(FaceParams.from_names(truth.names, truth.params[0]), tuple(truth.shape_names), truth.shape)
    tracker = AamTracker(cfg, (512, 512), truth.fps, init)
    results = [tracker.track(f) for f in frames]
    tracker.finish()
    start = max(tracker.enrolment_indices) + 1 if tracker.enrolment_indices else 1
    after = [r for r in results[start:] if r.search is not None and not r.lost]
    if not after:
        raise RuntimeError(f"no tracked frame after enrolment at {_label(size)}, {modes} modes")
    est = np.array([r.params.vector() for r in results])
    return {"ms_per_frame": float(np.median([r.ms for r in after])),
            "ms_per_iteration": float(np.median([r.search.seconds * 1e3 / max(1, r.search.iterations)
                                                 for r in after])),
            "iterations": float(np.mean([r.iterations for r in after])),
            "training_s": float(tracker.training_seconds), "frames_timed": len(after),
            "lost": int(sum(r.lost for r in results)),
            "rotation_error": float(np.abs(est[1:, :3] - truth.params[1:, :3]).mean())}


def _frames_for(quick: bool):
    return _sequence(25 if quick else 100, 25.0)


def tracker_configs(quick: bool) -> list[tuple[tuple[int, int], int]]:
    """(size, modes): sizes at 10 modes and modes at 40x42 (quick), or the full grid."""
    return ([(s, 10) for s in SIZES] + [(SIZES[0], m) for m in MODES if m != 10] if quick
            else [(s, m) for s in SIZES for m in MODES])


def tracker_runs(quick: bool, size) -> int:
    """Runs per configuration: one at 160x168 in the full grid too (its U training alone takes about 40 s)."""
    return 1 if quick or size == SIZES[-1] else 3


def tracker_scaling(quick: bool, configs=None, step=lambda: None) -> dict:
    """`configs` (default tracker_configs(quick)), each the median of tracker_runs runs; `step()` after each."""
    frames, truth = _frames_for(quick)
    out = {}
    for size, modes in configs or tracker_configs(quick):
        runs = tracker_runs(quick, size)
        trials = []
        for _ in range(runs):
            trials.append(tracker_cost(frames, truth, size, modes, quick))
            step()
        entry = {k: statistics.median(t[k] for t in trials) for k in trials[0]}
        entry["runs"] = runs
        out[f"{_label(size)} {modes} modes"] = entry
    return out


def tracker_single_thread(quick: bool, step=lambda: None) -> dict:
    """The sizes at 10 modes again in a child process with one BLAS thread (OPENBLAS_NUM_THREADS=1): numpy's
    multi-threaded BLAS can cost more than it saves on the search's mid-size matrix products. `step()` once
    per size when the child is done."""
    import json
    cmd = [sys.executable, "-m", "demo.benchmarks.scaling", "--tracker-child"] + (["--quick"] if quick else [])
    env = {**os.environ, **SINGLE_THREAD_ENV}
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    if done.returncode != 0:
        tail = done.stderr.strip().splitlines()
        raise RuntimeError(f"single-thread child exited {done.returncode}: {tail[-1] if tail else ''}")
    for _ in SIZES:
        step()
    return json.loads(done.stdout.strip().splitlines()[-1])


# ---- decoder rendering --------------------------------------------------------------------------
def render_scaling(quick: bool, step=lambda: None) -> dict:
    """Frames/s of the decoder's drawing step (project the parameters, render, read back) per output size:
    the median of several runs over a gentle parameter track; `step()` after each size."""
    from common.projection import FaceShape
    from common.renderer import Renderer, RendererError
    from demo.synthetic import default_face
    import cv2
    shape = FaceShape()
    rng = np.random.default_rng(0)
    params = np.zeros((50, 12))
    params[:, :3] = rng.uniform(-0.2, 0.2, (50, 3))
    texture = cv2.resize(default_face()[30:230, 150:320], (256, 256), interpolation=cv2.INTER_AREA)
    runs = 3 if quick else 7
    out = {}
    try:
        for side in RENDER_SIDES:
            with Renderer(side, side) as renderer:
                renderer.set_texture(texture)
                n = {256: 200, 512: 100, 1024: 30}[side] // (4 if quick else 1)
                for row in params[:5]:
                    renderer.render_params(shape, row)          # warm-up
                times = []
                for _ in range(runs):
                    t0 = time.perf_counter()
                    for i in range(n):
                        renderer.render_params(shape, params[i % len(params)])
                    times.append((time.perf_counter() - t0) / n)
                ms = statistics.median(times) * 1e3
                out[f"{side}x{side}"] = {"ms": ms, "fps": 1e3 / ms, "frames": n, "runs": runs}
                step()
    except RendererError as exc:
        return {"error": str(exc)}
    return out


# ---- encoder sessions ---------------------------------------------------------------------------
def _write_clip(folder: str, frames: int, fps: float) -> tuple[str, str]:
    from demo.synth_cli import write_video
    from demo.synthetic import make_sequence
    seq = make_sequence(None, frames=frames, size=512, fps=fps, seed=2, motion="gentle")
    video, truth = os.path.join(folder, "video.avi"), os.path.join(folder, "truth.npz")
    try:
        write_video(video, seq.frames, fps, 512)
        seq.truth.save(truth)
    finally:
        seq.close()
    return video, truth


def _peak_rss_mib(pid: int) -> float:
    """VmHWM of a running process (its own peak; rusage's ru_maxrss of a child starts from the forking
    parent's size), 0 when it has gone."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return 0.0


def _session_batch(n: int, video: str, truth: str, tmp: str, env: dict, enrol: int, deadline_s: float) -> dict:
    """Start n `encoder track` processes at once and reap them with os.wait4 (their own rusage); those still
    running after `deadline_s` are killed and the batch is reported as timed out."""
    procs = []
    t0 = time.perf_counter()
    for k in range(n):
        params = os.path.join(tmp, f"params-{n}-{k}.npz")
        cmd = [sys.executable, "-m", "encoder", "track", video, "--out", params, "--init-from", truth, "--quiet"]
        log = open(os.path.join(tmp, f"stderr-{n}-{k}.txt"), "w+")
        procs.append({"proc": subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=log),
                      "params": params, "log": log})
    pending = {p["proc"].pid: p for p in procs}
    while pending:
        for pid, p in list(pending.items()):
            p["peak_rss_mib"] = max(p.get("peak_rss_mib", 0.0), _peak_rss_mib(pid))
            done_pid, status, usage = os.wait4(pid, os.WNOHANG)
            if done_pid:
                p.update(status=os.waitstatus_to_exitcode(status), usage=usage, wall=time.perf_counter() - t0)
                p["proc"].returncode = p["status"]
                del pending[pid]
        if pending and time.perf_counter() - t0 > deadline_s:
            for pid, p in pending.items():          # only the processes this batch started
                p["proc"].kill()
                p["proc"].wait()
            return {"processes": n, "timed_out": True, "deadline_s": deadline_s,
                    "finished": n - len(pending)}
        if pending:
            time.sleep(0.05)
    rows = []
    for p in procs:
        p["log"].seek(0)
        err = p["log"].read().strip().splitlines()
        p["log"].close()
        if p["status"] != 0:
            return {"processes": n, "error": f"encoder track exited {p['status']}: {err[-1] if err else ''}"}
        ms = np.load(p["params"])["ms"]
        cpu = p["usage"].ru_utime + p["usage"].ru_stime
        rows.append({"cpu_s": cpu, "wall_s": p["wall"], "cpu_ms_per_frame": cpu / len(ms) * 1e3,
                     "track_ms_per_frame": float(np.median(ms[enrol:])),
                     "peak_rss_mib": p["peak_rss_mib"], "frames": len(ms)})
    total_wall = time.perf_counter() - t0
    entry = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    entry.update(processes=n, timed_out=False, all_wall_s=total_wall,
                 steady_fps_per_session=1e3 / entry["track_ms_per_frame"])
    entry["steady_fps_total"] = n * entry["steady_fps_per_session"]
    entry["frames_per_s_overall"] = sum(r["frames"] for r in rows) / total_wall   # start-up and enrolment in
    return entry


def session_environments(quick: bool) -> dict:
    """{label: environment} for the session batches: the inherited one, and (full run) one BLAS thread."""
    envs = {"inherited": dict(os.environ)}
    if not quick:                 # the quick run keeps to the environment users get
        envs["one BLAS thread"] = {**os.environ, **SINGLE_THREAD_ENV}
    return envs


def sessions(quick: bool, step=lambda: None) -> dict:
    """N simultaneous `python -m encoder track` processes on one synthetic video (initialised from its
    truth, so no detector start-up), with the inherited environment and with one BLAS thread per process:
    per process CPU seconds (user + sys, os.wait4), wall seconds, CPU per frame (start-up and enrolment
    included), and the median wall ms per frame after the enrolment window from the file's `ms` column
    (the steady-state cost under that contention). `step()` after the clip and after each batch."""
    # quick: a 5 fps clip, so the one-second enrolment window is 5 frames
    fps, frames = (5.0, 15) if quick else (25.0, 125)
    deadline = 60.0 if quick else 600.0
    enrol = int(round(fps))
    out = {"clip": {"frames": frames, "fps": fps, "size": 512, "enrolment_frames": enrol},
           "cores": os.cpu_count(), "deadline_s": deadline, "environments": {}}
    with tempfile.TemporaryDirectory(prefix="bench-sessions-") as tmp:
        video, truth = _write_clip(tmp, frames, fps)
        step()
        for label, env in session_environments(quick).items():
            batches = out["environments"][label] = {}
            for n in SESSIONS:
                batches[str(n)] = _session_batch(n, video, truth, tmp, env, enrol, deadline)
                step()
    return out


def run(quick: bool = False, progress=None) -> dict:
    """Each part on its own: one that fails records {"error": ...} and the others still run."""
    result = {"quick": bool(quick), "blas_threads_env": {k: os.environ.get(k) for k in SINGLE_THREAD_ENV}}
    t0 = time.perf_counter()
    steps = Steps(progress, sum(tracker_runs(quick, size) for size, _ in tracker_configs(quick)) + len(SIZES)
                  + len(RENDER_SIDES) + 1 + len(session_environments(quick)) * len(SESSIONS))
    for key, part in (("tracker", tracker_scaling), ("tracker_single_thread", tracker_single_thread),
                      ("render", render_scaling), ("sessions", sessions)):
        try:
            result[key] = part(quick, step=steps.step)
        except Exception as exc:
            result[key] = {"error": f"{type(exc).__name__}: {' '.join(str(exc).split())[:300]}"}
    result["seconds"] = time.perf_counter() - t0
    return result


def markdown(result: dict) -> str:
    lines = ["### Scaling", "",
             "Tracker (from frame 0 of the truth, gentle 512x512 synthetic, RGB; median over frames after enrolment, "
             "median of 3 runs (1 at 160x168 and in the quick run)"
             + (f"; quick: {QUICK_ENROL_FRAMES} enrolment frames, no refinement" if result["quick"] else "")
             + "; first with numpy's default BLAS threads (the AamTracker API in a process that set nothing), then "
             "with one BLAS thread in a child process (as `encoder track` runs: it sets OPENBLAS_NUM_THREADS=1 "
             "unless given)):", "",
             "| normalised image, modes | ms/frame | ms/iteration | iterations/frame | U + model training s | "
             "rotation error rad |", "|---|---|---|---|---|---|"]
    rows = []
    for key, suffix in (("tracker", ""), ("tracker_single_thread", ", 1 BLAS thread")):
        part = result.get(key, {})
        if "error" in part:
            lines.append(f"| {key}: error: {part['error']} | | | | | |")
            continue
        rows += [(label + suffix, e) for label, e in part.items()]
    for label, e in rows:
        lines.append(f"| {label} | {e['ms_per_frame']:.2f} | {e['ms_per_iteration']:.3f} | {e['iterations']:.2f} | "
                     f"{e['training_s']:.2f} | {e['rotation_error']:.4f} |")
    lines += ["", "Decoder drawing (project + render + read-back, common.renderer):", "",
              "| output | frames/s | ms/frame |", "|---|---|---|"]
    if "error" in result["render"]:
        lines.append(f"| - | unavailable: {result['render']['error']} | |")
    else:
        for label, e in result["render"].items():
            lines.append(f"| {label} | {e['fps']:.0f} | {e['ms']:.2f} |")
    s = result["sessions"]
    if "error" in s:
        lines += ["", f"Encoder sessions: error: {s['error']}"]
        return "\n".join(lines)
    c = s["clip"]
    lines += ["", f"Encoder sessions: N `python -m encoder track --init-from` processes at once on a "
              f"{c['size']}x{c['size']} {c['fps']:g} fps clip of {c['frames']} frames, {s['cores']} cores; "
              "'inherited': this process's environment (encoder track itself defaults to one BLAS thread), "
              "'one BLAS thread': OPENBLAS/OMP/MKL_NUM_THREADS=1 forced (full run only):", "",
              "| BLAS threads | sessions | CPU s/process | wall s/process | CPU ms/frame (incl. start-up + "
              "enrolment) | track ms/frame after enrolment | steady fps per session (total) | frames/s overall | "
              "peak RSS MiB (last seen) |", "|---|---|---|---|---|---|---|---|---|"]
    for label, batches in s["environments"].items():
        for n, e in batches.items():
            if e.get("timed_out"):
                lines.append(f"| {label} | {n} | timed out: {e['finished']} of {n} done in {e['deadline_s']:.0f} s, "
                             "the rest killed | | | | | | |")
            elif "error" in e:
                lines.append(f"| {label} | {n} | error: {e['error']} | | | | | | |")
            else:
                lines.append(f"| {label} | {n} | {e['cpu_s']:.1f} | {e['wall_s']:.1f} | {e['cpu_ms_per_frame']:.0f} | "
                             f"{e['track_ms_per_frame']:.2f} | {e['steady_fps_per_session']:.0f} "
                             f"({e['steady_fps_total']:.0f}) | {e['frames_per_s_overall']:.1f} | "
                             f"{e['peak_rss_mib']:.0f} |")
    lines += ["", "Medians over runs/processes; timings on a shared, contended machine."]
    return "\n".join(lines)


if __name__ == "__main__":
    if "--tracker-child" in sys.argv[1:]:      # tracker_single_thread's child: one JSON line on stdout
        import json
        print(json.dumps(tracker_scaling("--quick" in sys.argv[1:], [(s, 10) for s in SIZES])))
    else:
        print(markdown(run(quick="--quick" in sys.argv[1:])))
