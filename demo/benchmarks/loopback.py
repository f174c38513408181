"""Benchmark of the whole loop (Fig. 1): `demo loopback` against the open issues' targets (demo.loopback_report.
TARGETS: latency capture -> rendered p50 <= 8 ms and p99 <= 20 ms, the socket <= 4000 bit/s in steady state with
one frame per message and <= 2000 with --bundle 4, face PSNR >= 31 dB and SSIM >= 0.90 over the model's filled
outline, encoder <= 5 ms per frame including the analysis-by-synthesis), on the embedded default and franck.mp4.

Full: five 10 s runs of the default (medians quoted: the machine's own noise moves a single run's encoder
time by a millisecond or more; the tracker starts from frame 0 of the truth, the paper's manual first-frame
adaptation; the encoder's frame loop on a CPU of its own, demo.loopback_run.cpu_plan), one with --bundle 4, one
with the CPUs left to the scheduler (--no-pin), one with the automatic (dlib) start, and 30 s of franck.mp4
(automatic start) with one frame per message and with --bundle 4 when ../shared/data has it. Quick: one 4 s
run of the default and one with --bundle 4. `run(quick, progress)`: progress (demo.benchmarks.progress) steps once
per run.
"""
from __future__ import annotations

import copy
import math
import os
import tempfile
from pathlib import Path

import numpy as np

from common.quality import AROUND_FACE_FRACTION
from demo.benchmarks.progress import Steps
from demo.loopback_cli import embedded_default, loopback
from demo.loopback_report import regions_line, target_checks

REPO = Path(__file__).resolve().parents[2]
FRANCK = REPO.parent / "shared" / "data" / "franck.mp4"

MEDIAN_FIGURES = ("fps", "bitrate_bps", "wire_bitrate_bps", "total_bitrate_bps", "iterations_per_frame", "ssim",
                  "socket_bitrate_bps", "socket_bitrate_steady_bps", "coded_stream_bps", "startup_ms",
                  ("latency_ms", "p50"), ("latency_ms", "p95"), ("latency_ms", "p99"), ("latency_ms", "max"),
                  ("psnr_db", "mean"), ("psnr_db", "min"), ("encoder_residual_psnr_db", "mean"),
                  ("encoder_residual_psnr_db", "min"), ("encoder_ms_per_frame", "p50"),
                  ("encoder_ms_per_frame", "p99"), ("decoder_ms_per_frame", "p50"), ("decoder_ms_per_frame", "p99"),
                  ("encoder_track_ms_per_frame", "p50"), ("encoder_analysis_ms_per_frame", "p50"),
                  ("transport_ms", "p50"), ("transport_ms", "p99"), ("psnr_fidelity_db", "max_abs_diff"),
                  ("frame_psnr_db", "mean"), ("frame_psnr_db", "min"), "frame_ssim", "socket_bitrate_amortised_bps",
                  "socket_bitrate_stream_bps", "refresh_bitrate_bps", "schedule_restarts")


def _get(d, key):
    return d[key[0]][key[1]] if isinstance(key, tuple) else d[key]


def _set(d, key, value):
    if isinstance(key, tuple):
        d[key[0]][key[1]] = value
    else:
        d[key] = value


def median_report(reports: list[dict]) -> dict:
    """The first report with its key figures replaced by their medians over `reports`."""
    out = copy.deepcopy(reports[0])
    for key in MEDIAN_FIGURES:
        try:
            _set(out, key, float(np.median([_get(r, key) for r in reports])))
        except (KeyError, TypeError):
            continue
    out["runs"] = len(reports)
    out.pop("outputs", None)
    return out


def _compact(r: dict) -> dict:
    """The headline figures of a run (not report-shaped, so the bench's codec section ignores it)."""
    return {"psnr_db_mean": r["psnr_db"]["mean"], "psnr_db_min": r["psnr_db"]["min"], "ssim": r["ssim"],
            "bitrate_bps": r["bitrate_bps"], "socket_steady_bps": r.get("socket_bitrate_steady_bps", 0.0),
            "latency_p50_ms": r["latency_ms"]["p50"], "latency_p99_ms": r["latency_ms"]["p99"],
            "encoder_ms_p50": r["encoder_ms_per_frame"]["p50"], "frames_sent": r["frames_sent"],
            "frames_received": r["frames_received"], "bundle": r.get("bundle", 1),
            "initialisation": r["initialisation"], "pose_error_vs_truth": r.get("pose_error_vs_truth", {})}


def checks(r: dict) -> dict:
    return {name: {"value": float(value), "target": limit, "met": bool(met)}
            for name, (value, limit, met) in target_checks(r).items()}


def run(quick: bool, progress=None) -> dict:
    seconds = 4.0 if quick else 10.0
    runs = 1 if quick else 5
    # the default material, each run of it, --bundle 4; the full run: unpinned, automatic start, franck.mp4 twice
    steps = Steps(progress, 2 + runs + (0 if quick else 2 + 2 * int(FRANCK.exists())))
    common = dict(video=False, plots=False, progress=False)
    with tempfile.TemporaryDirectory(prefix="mbvp-loopback-") as tmp:
        video, _ = embedded_default(Path(tmp), seconds)
        steps.step()
        reports = []
        for k in range(runs):
            reports.append(loopback(video, os.path.join(tmp, f"run{k}"), **common).report)
            steps.step()
        result = {"fps": 25.0, "seconds": seconds, "runs": runs, "synthetic": median_report(reports),
                  "synthetic_runs": [_compact(r) for r in reports]}
        bundled = loopback(video, os.path.join(tmp, "bundle4"), bundle=4, **common).report
        bundled.pop("outputs", None)
        result["synthetic_bundle4"] = bundled
        steps.step()
        if not quick:
            unpinned = loopback(video, os.path.join(tmp, "unpinned"), pin=False, **common).report
            result["synthetic_unpinned"] = _compact(unpinned)
            steps.step()
            auto = loopback(video, os.path.join(tmp, "auto"), auto_init=True, **common).report
            result["synthetic_automatic_start"] = _compact(auto)
            steps.step()
            if FRANCK.exists():
                for name, bundle in (("franck", 1), ("franck_bundle4", 4)):
                    r = loopback(str(FRANCK), os.path.join(tmp, name), seconds=30.0, bundle=bundle, **common).report
                    r.pop("outputs", None)
                    result[name] = r
                    steps.step()
    result["targets"] = {key: checks(result[key]) for key in ("synthetic", "synthetic_bundle4", "franck",
                                                               "franck_bundle4") if key in result}
    result["all_targets_met"] = all(c["met"] for t in result["targets"].values() for c in t.values())
    return result


def markdown(result: dict) -> str:
    runs = [("synthetic", f"embedded default, median of {result['runs']} x {result['seconds']:g} s"),
            ("synthetic_bundle4", "embedded default, --bundle 4"), ("franck", "franck.mp4, 30 s, automatic start"),
            ("franck_bundle4", "franck.mp4, 30 s, --bundle 4")]
    runs = [(k, title) for k, title in runs if k in result]
    lines = [f"### Loopback ({result['fps']:g} fps; {result['synthetic']['initialisation']} on the default)", "",
             "| target | " + " | ".join(title for _, title in runs) + " | limit |",
             "|---|" + "---|" * (len(runs) + 1)]
    names = list(dict.fromkeys(n for k, _ in runs for n in result["targets"][k]))
    for name in names:
        cells, limits = [], []
        for k, _ in runs:
            c = result["targets"][k].get(name)
            cells.append("—" if c is None else f"{c['value']:.2f} {'met' if c['met'] else '**not met**'}")
            if c is not None and c["target"] not in limits:
                limits.append(c["target"])           # each run's own (one frame per message, bundled)
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {' / '.join(limits)} |")
    lines += ["", "| run | frames sent/received/lost | coded bit/s | socket bit/s steady (whole run; without the "
                  "appearance models) | bytes/frame: "
                  "coded / headers / stats / Zenoh | start-up ms | latency p50/p99/max ms (the file's schedule "
                  "restarts) | face PSNR mean/min dB, SSIM | "
                  "encoder ms p50 (track / A-b-S) |", "|---|---|---|---|---|---|---|---|---|"]
    for k, title in runs:
        r = result[k]
        per = r.get("socket_bytes_per_frame", {})
        split = " / ".join(f"{per.get(x, 0.0):.2f}" for x in ("coded_parameters", "our_headers", "stats", "zenoh"))
        lines.append(
            f"| {title} | {r['frames_sent']}/{r['frames_received']}/{r['frames_lost']} | {r['bitrate_bps']:.0f} | "
            f"{r.get('socket_bitrate_steady_bps', 0):.0f} ({r.get('socket_bitrate_bps', 0):.0f}; "
            f"{r.get('socket_bitrate_stream_bps', math.nan):.0f}) | {split} | "
            f"{r.get('startup_ms', 0):.0f} | {r['latency_ms']['p50']:.2f} / {r['latency_ms']['p99']:.2f} / "
            f"{r['latency_ms']['max']:.1f} ({r.get('schedule_restarts', 0):g}) | "
            f"{r['psnr_db']['mean']:.2f} / {r['psnr_db']['min']:.2f}, {r['ssim']:.3f} | "
            f"{r['encoder_ms_per_frame']['p50']:.2f} ({r['encoder_track_ms_per_frame']['p50']:.2f} / "
            f"{r['encoder_analysis_ms_per_frame']['p50']:.2f}) |")
    lines += ["", "Whole frame by region (PSNR of each region's mean squared error, dB; its share of the frame's "
                  f"error; around the face: a band {AROUND_FACE_FRACTION:g} of the face's width wide): "
              + "; ".join(f"{title}: {regions_line(result[k].get('frame_regions'))}" for k, title in runs) + "."]
    lines += ["", "Encoder ms/frame p50 of each run: " + ", ".join(f"{r['encoder_ms_p50']:.2f}"
                                                            for r in result.get("synthetic_runs", []))
              + (f"; CPUs left to the scheduler (--no-pin): {result['synthetic_unpinned']['encoder_ms_p50']:.2f}, "
                 f"latency p50/p99 {result['synthetic_unpinned']['latency_p50_ms']:.2f} / "
                 f"{result['synthetic_unpinned']['latency_p99_ms']:.2f} ms" if "synthetic_unpinned" in result else "")
              + "."]
    if "synthetic_automatic_start" in result:
        a = result["synthetic_automatic_start"]
        lines += ["", f"Automatic (dlib) start on the same default: PSNR {a['psnr_db_mean']:.2f} dB mean, "
                      f"{a['bitrate_bps']:.0f} bit/s coded, socket {a['socket_steady_bps']:.0f} bit/s, latency p50 "
                      f"{a['latency_p50_ms']:.2f} ms."]
    lines += ["", "Socket: every byte of the encoder-decoder TCP connection both ways (Zenoh's framing and keep-alives "
                  "included, TCP/IP headers excluded), counted by demo.link_relay between the two processes; steady "
                  "state from 1 s after the first frame was drawn (the appearance models sent in it included; the "
                  "figure without them, plus every one-time message over 60 s, is 'socket + setup/60 s'). Face "
                  "PSNR/SSIM over the decoded model's filled outline (mouth opening and eyes included). Latency and "
                  "encoder time are wall-clock on a shared 2-core machine. A paced file's schedule restarts when the "
                  "encoder falls more than 3 frames behind it (its frames are not owed for that time, so no latency "
                  "counts it): the number of restarts is beside the latency."]
    return "\n".join(lines)
