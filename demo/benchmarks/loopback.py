"""Benchmark of the whole loop (Fig. 1): `demo loopback` on the embedded default at 25 fps, against issue 6's
targets - latency capture -> rendered p50 <= 8 ms and p99 <= 20 ms, <= 1000 bit/s, face PSNR >= 30 dB,
encoder <= 5 ms per frame including the analysis-by-synthesis - plus franck.mp4 and an automatic start.

Full: five 10 s runs of the default (medians quoted: the machine's own noise moves a single run's encoder
time by a millisecond or more; the tracker starts from frame 0 of the truth, the paper's manual first-frame
adaptation; the encoder's frame loop on a CPU of its own, demo.loopback_run.cpu_plan), one run with the CPUs left to the
scheduler (--no-pin), one with the automatic (dlib) start, 10 s of franck.mp4 when ../shared/data has it.
Quick: one 4 s run of the default. `run(quick, progress)`: progress (demo.benchmarks.progress) steps once per run.
"""
from __future__ import annotations

import copy
import os
import tempfile
from pathlib import Path

import numpy as np

from demo.benchmarks.progress import Steps
from demo.loopback_report import FIDELITY_DB, TARGETS

REPO = Path(__file__).resolve().parents[2]
FRANCK = REPO.parent / "shared" / "data" / "franck.mp4"

MEDIAN_FIGURES = ("fps", "bitrate_bps", "wire_bitrate_bps", "total_bitrate_bps", "iterations_per_frame", "ssim",
                  ("latency_ms", "p50"), ("latency_ms", "p95"), ("latency_ms", "p99"), ("latency_ms", "max"),
                  ("psnr_db", "mean"), ("psnr_db", "min"), ("encoder_residual_psnr_db", "mean"),
                  ("encoder_residual_psnr_db", "min"), ("encoder_ms_per_frame", "p50"),
                  ("encoder_ms_per_frame", "p99"), ("decoder_ms_per_frame", "p50"), ("decoder_ms_per_frame", "p99"),
                  ("encoder_track_ms_per_frame", "p50"), ("encoder_analysis_ms_per_frame", "p50"),
                  ("transport_ms", "p50"), ("transport_ms", "p99"), ("psnr_fidelity_db", "max_abs_diff"))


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
    return {"psnr_db_mean": r["psnr_db"]["mean"], "psnr_db_min": r["psnr_db"]["min"],
            "bitrate_bps": r["bitrate_bps"], "latency_p50_ms": r["latency_ms"]["p50"],
            "latency_p99_ms": r["latency_ms"]["p99"], "encoder_ms_p50": r["encoder_ms_per_frame"]["p50"],
            "frames_sent": r["frames_sent"], "frames_received": r["frames_received"],
            "initialisation": r["initialisation"], "pose_error_vs_truth": r.get("pose_error_vs_truth", {})}


def checks(r: dict) -> dict:
    lat = r["latency_ms"]
    return {
        "latency_p50_ms": {"value": lat["p50"], "target": TARGETS["latency_p50_ms"], "met": lat["p50"] <= TARGETS["latency_p50_ms"]},
        "latency_p99_ms": {"value": lat["p99"], "target": TARGETS["latency_p99_ms"], "met": lat["p99"] <= TARGETS["latency_p99_ms"]},
        "bitrate_bps": {"value": r["bitrate_bps"], "target": TARGETS["bitrate_bps"], "met": r["bitrate_bps"] <= TARGETS["bitrate_bps"]},
        "psnr_db": {"value": r["psnr_db"]["mean"], "target": TARGETS["psnr_db"], "met": r["psnr_db"]["mean"] >= TARGETS["psnr_db"]},
        "encoder_ms_per_frame": {"value": r["encoder_ms_per_frame"]["p50"], "target": TARGETS["encoder_ms_per_frame"],
                                 "met": r["encoder_ms_per_frame"]["p50"] <= TARGETS["encoder_ms_per_frame"]},
        "decoder_psnr_equals_prediction_db": {"value": r["psnr_fidelity_db"]["max_abs_diff"], "target": FIDELITY_DB,
                                              "met": r["psnr_fidelity_db"]["max_abs_diff"] <= FIDELITY_DB},
    }


def run(quick: bool, progress=None) -> dict:
    from demo.loopback_cli import embedded_default, loopback
    seconds = 4.0 if quick else 10.0
    runs = 1 if quick else 5
    # the default material, each run of it; the full run: unpinned, automatic start, franck.mp4
    steps = Steps(progress, 1 + runs + (0 if quick else 2 + int(FRANCK.exists())))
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
        if not quick:
            unpinned = loopback(video, os.path.join(tmp, "unpinned"), pin=False, **common).report
            result["synthetic_unpinned"] = _compact(unpinned)
            steps.step()
            auto = loopback(video, os.path.join(tmp, "auto"), auto_init=True, **common).report
            result["synthetic_automatic_start"] = _compact(auto)
            steps.step()
            if FRANCK.exists():
                franck = loopback(str(FRANCK), os.path.join(tmp, "franck"), seconds=10.0, **common).report
                franck.pop("outputs", None)
                result["franck"] = franck
                steps.step()
    result["targets"] = checks(result["synthetic"])
    result["all_targets_met"] = all(c["met"] for c in result["targets"].values())
    return result


def markdown(result: dict) -> str:
    s = result["synthetic"]
    names = {"latency_p50_ms": "latency capture->rendered p50 (ms)", "latency_p99_ms": "latency p99 (ms)",
             "bitrate_bps": "coded parameters (bit/s)", "psnr_db": "face-region PSNR, decoder (dB)",
             "encoder_ms_per_frame": "encoder ms/frame p50 (incl. analysis-by-synthesis)",
             "decoder_psnr_equals_prediction_db": "decoder PSNR - encoder prediction, max (dB)"}
    lines = [f"### Loopback (embedded default, {result['fps']:g} fps, {result['runs']} x {result['seconds']:g} s, "
             f"medians; {s['initialisation']})", "",
             "| figure | measured | target | |", "|---|---|---|---|"]
    for key, c in result["targets"].items():
        cmp = ">=" if key == "psnr_db" else "<="
        lines.append(f"| {names[key]} | {c['value']:.3f} | {cmp} {c['target']:g} | {'met' if c['met'] else 'NOT met'} |")
    lines += ["", "| run | frames sent/received | bit/s | wire bit/s | texture B | latency p50/p99 ms | "
                  "PSNR mean/min dB | predicted dB | encoder ms p50 (track / A-b-S) | decoder ms p50 |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    rows = [("synthetic (median)", s)]
    if "franck" in result:
        rows.append(("franck.mp4, 10 s (automatic start)", result["franck"]))
    for name, r in rows:
        lines.append(
            f"| {name} | {r['frames_sent']}/{r['frames_received']} | {r['bitrate_bps']:.0f} | {r['wire_bitrate_bps']:.0f} | "
            f"{r['texture_bytes']} | {r['latency_ms']['p50']:.2f} / {r['latency_ms']['p99']:.2f} | "
            f"{r['psnr_db']['mean']:.2f} / {r['psnr_db']['min']:.2f} | {r['encoder_residual_psnr_db']['mean']:.2f} | "
            f"{r['encoder_ms_per_frame']['p50']:.2f} ({r['encoder_track_ms_per_frame']['p50']:.2f} / "
            f"{r['encoder_analysis_ms_per_frame']['p50']:.2f}) | {r['decoder_ms_per_frame']['p50']:.2f} |")
    lines += ["", "Encoder ms/frame p50 of each run: " + ", ".join(f"{r['encoder_ms_p50']:.2f}"
                                                            for r in result.get("synthetic_runs", []))
              + (f"; CPUs left to the scheduler (--no-pin): {result['synthetic_unpinned']['encoder_ms_p50']:.2f}, "
                 f"latency p50/p99 {result['synthetic_unpinned']['latency_p50_ms']:.2f} / "
                 f"{result['synthetic_unpinned']['latency_p99_ms']:.2f} ms" if "synthetic_unpinned" in result else "")
              + "."]
    if "synthetic_automatic_start" in result:
        a = result["synthetic_automatic_start"]
        lines += ["", f"Automatic (dlib) start on the same default: PSNR {a['psnr_db_mean']:.2f} dB mean, "
                      f"{a['bitrate_bps']:.0f} bit/s, latency p50 {a['latency_p50_ms']:.2f} ms."]
    lines += ["", "Latency and encoder time are wall-clock on a shared 2-core machine (other work running); "
                  "PSNR is over the rendered face mask, decoder frames stored losslessly."]
    return "\n".join(lines)
