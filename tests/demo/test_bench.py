"""`python -m demo bench`: the aggregator's bench.json is complete and finite (never its timings), sections
that are missing or raise are recorded, and the pieces of the codec and baseline sections are right."""
from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from demo import bench_cli
from demo.bench_cli import SECTIONS, clean, run_section, section_markdown

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _numbers(value, path=""):
    """Every number in a JSON document, with its path."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _numbers(v, f"{path}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _numbers(v, f"{path}[{i}]")
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        yield path, value


def _strict_json(path):
    def reject(constant):
        raise ValueError(f"{path} holds {constant}")
    with open(path) as fh:
        return json.load(fh, parse_constant=reject)


def _bench(tmp_path, *args, timeout=900):
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "demo", "bench", "--quick", "--out", str(out), *args],
                          cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    return done, out


def _check_document(doc, sections):
    assert set(doc) >= {"date", "machine", "quick", "sections", "wall_s"}
    assert doc["quick"] is True
    assert set(doc["machine"]) >= {"cpu", "cores", "memory_gib", "python", "numpy", "opencv", "moderngl",
                                   "gl_renderer"}
    assert list(doc["sections"]) == list(sections)
    for name, entry in doc["sections"].items():
        assert entry["status"] in ("ok", "not built", "error"), name
        assert isinstance(entry["wall_s"], float) and entry["wall_s"] >= 0
        if entry["status"] == "ok":
            assert isinstance(entry["result"], dict) and entry["result"], name
        elif entry["status"] == "error":
            assert isinstance(entry["error"], str) and entry["error"], name
        else:
            assert "does not exist" in entry["reason"]
        assert "nonfinite" not in entry, f"{name}: non-finite values at {entry.get('nonfinite')}"
    bad = [p for p, v in _numbers(doc) if not math.isfinite(v)]
    assert not bad


@pytest.mark.slow
def test_bench_quick_is_complete_and_finite(tmp_path):
    """The CI run: every section present (results, or an explicit not built / error entry), every number
    finite; this team's sections (codecs, baseline, scaling) produce results."""
    done, out = _bench(tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    doc = _strict_json(out / "bench.json")
    _check_document(doc, SECTIONS)
    for name in ("codecs", "baseline", "scaling"):
        assert doc["sections"][name]["status"] == "ok", doc["sections"][name].get("error")
    md = (out / "bench.md").read_text()
    assert md.startswith("# Benchmarks") and doc["date"] in md
    for name in SECTIONS:
        assert f"| {name} |" in md
    codecs = doc["sections"]["codecs"]["result"]
    synthetic = codecs["clips"]["synthetic"]
    assert synthetic["ours"]["bitrate_bps"] > 0
    for codec in synthetic["codecs"].values():
        if codec["available"]:
            assert len(codec["points"]) == len(codecs["bitrates_kbps"])
            assert set(codec["needed"]) >= {"default", "ours"}
    baseline = doc["sections"]["baseline"]["result"]
    assert "astronaut" in baseline["faces"]
    assert {"pnp", "fit"} <= set(baseline["faces"]["astronaut"])
    scaling = doc["sections"]["scaling"]["result"]
    for batches in scaling["sessions"]["environments"].values():
        assert set(batches) == {"1", "2", "4"}
    assert set(scaling["render"]) == {"256x256", "512x512", "1024x1024"}


def test_bench_bad_output_folder_is_one_line(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    done = subprocess.run([sys.executable, "-m", "demo", "bench", "--out", str(blocker / "sub"), "--only",
                           "foundation"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "cannot write" in done.stderr


def test_bench_unknown_section_is_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "demo", "bench", "--out", str(tmp_path), "--only", "nope"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert len(done.stderr.strip().splitlines()) == 1 and "unknown section nope" in done.stderr


def test_bench_records_missing_raising_and_nonfinite_sections(tmp_path, monkeypatch):
    """Real modules in a real package: one raises, one returns NaN and numpy values, one is absent."""
    pkg = tmp_path / "benchpkg_for_test"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "broken.py").write_text("def run(quick):\n    raise RuntimeError('no material here')\n"
                                   "def markdown(result):\n    return ''\n")
    (pkg / "odd.py").write_text("import numpy as np\n"
                                "def run(quick):\n    return {'x': float('nan'), 'n': np.int64(3), "
                                "'a': np.arange(3), 'q': quick}\n"
                                "def markdown(result):\n    return '### odd\\n\\nn = %d' % result['n']\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    results = {}
    broken = run_section("broken", True, results, package="benchpkg_for_test")
    assert broken["status"] == "error" and "no material here" in broken["error"]
    missing = run_section("absent", True, results, package="benchpkg_for_test")
    assert missing["status"] == "not built"
    assert "not built" in section_markdown("absent", missing, package="benchpkg_for_test")
    odd = run_section("odd", True, results, package="benchpkg_for_test")
    assert odd["status"] == "ok" and "odd" in results
    nonfinite = []
    cleaned = clean(odd, "odd", nonfinite)
    assert nonfinite == ["odd.result.x"]
    assert cleaned["result"] == {"x": None, "n": 3, "a": [0, 1, 2], "q": True}
    json.dumps(cleaned, allow_nan=False)
    assert "n = 3" in section_markdown("odd", {**cleaned, "nonfinite": nonfinite}, package="benchpkg_for_test")


def test_bench_gives_progress_to_the_sections_that_take_it(tmp_path, monkeypatch):
    """A section with `progress` (or **kwargs) reports its steps through demo.benchmarks.progress.Steps; one
    written without it still runs."""
    pkg = tmp_path / "benchpkg_progress"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "stepped.py").write_text("from demo.benchmarks.progress import Steps\n"
                                    "def run(quick, progress=None):\n    steps = Steps(progress, 3)\n"
                                    "    for _ in range(3):\n        steps.step()\n    return {'n': 3}\n")
    (pkg / "grows.py").write_text("from demo.benchmarks.progress import Steps\n"
                                  "def run(quick, **kwargs):\n    steps = Steps(kwargs.get('progress'), 1)\n"
                                  "    steps.add(1)\n    steps.step(3)\n    return {'n': 1}\n")
    (pkg / "plain.py").write_text("def run(quick):\n    return {'n': 0}\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    for name, expected in (("stepped", [(0, 3), (1, 3), (2, 3), (3, 3)]),
                           ("grows", [(0, 1), (0, 2), (3, 3)]),       # more steps than announced: the total follows
                           ("plain", [])):
        calls = []
        entry = run_section(name, True, {}, package="benchpkg_progress", progress=lambda d, t: calls.append((d, t)))
        assert entry["status"] == "ok", entry
        assert calls == expected, name
    assert run_section("stepped", True, {}, package="benchpkg_progress")["status"] == "ok"   # no progress given


def test_every_bench_section_reports_progress():
    import importlib
    for name in SECTIONS:
        assert bench_cli.takes_progress(importlib.import_module(f"demo.benchmarks.{name}").run), name


def test_bench_shows_a_bar_per_section_on_stderr_and_quiet_silences_it(tmp_path):
    """The foundation section's 10 steps on a tqdm bar with an ETA ([elapsed<remaining]), all on stderr;
    --quiet leaves only the closing line."""
    done = subprocess.run([sys.executable, "-m", "demo", "bench", "--quick", "--only", "foundation", "--out",
                           str(tmp_path / "a")], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout == ""
    assert "bench [1/1] foundation" in done.stderr
    assert re.search(r"\| 10/10 \[\d\d:\d\d<\d\d:\d\d", done.stderr), done.stderr[-2000:]
    assert re.search(r" [1-9]/10 \[\d\d:\d\d<\d\d:\d\d", done.stderr)            # an ETA while it runs
    quiet = subprocess.run([sys.executable, "-m", "demo", "bench", "--quick", "--quiet", "--only", "foundation",
                            "--out", str(tmp_path / "b")], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert quiet.returncode == 0, quiet.stderr[-2000:]
    assert quiet.stdout == "" and len(quiet.stderr.strip().splitlines()) == 1
    assert quiet.stderr.startswith("bench: 1 sections") and "\r" not in quiet.stderr


def test_bench_codecs_read_the_loopback_report():
    report = {"psnr_db": {"mean": 31.5, "min": 29.0}, "bitrate_bps": 600.0, "texture_bytes": 15000}
    inputs = bench_cli._codec_inputs({"loopback": report})
    ours = inputs["ours"]["synthetic"]
    assert ours["psnr_db"] == 31.5
    assert ours["bitrate_bps"] == pytest.approx(600.0 + 8 * 15000 / 60.0)
    assert bench_cli._codec_inputs({"loopback": {"franck.mp4": report}})["ours"].keys() == {"franck"}
    # a loopback result holding reports beside a table of targets that merely looks like one
    decoy = {"psnr_db": {"value": 30.6, "target": 30.0}, "bitrate_bps": {"value": 1184.0, "target": 1000.0}}
    both = bench_cli._codec_inputs({"loopback": {"synthetic": {**report, "ssim": 0.95}, "targets": decoy}})
    assert both["ours"]["synthetic"]["psnr_db"] == 31.5 and both["ours"]["synthetic"]["ssim"] == 0.95
    assert bench_cli._codec_inputs({}) == {}
    # issue 16: the whole frame and the scene, and the socket with the setup over 60 s like a codec's key frame
    full = {**report, "scene_bytes": 3000, "frame_psnr_db": {"mean": 27.5, "min": 20.0}, "frame_ssim": 0.9,
            "socket_bitrate_steady_bps": 4000.0, "socket_bitrate_amortised_bps": 5000.0}
    ours = bench_cli._codec_inputs({"loopback": full})["ours"]["synthetic"]
    assert ours["bitrate_bps"] == pytest.approx(600.0 + 8 * 18000 / 60.0)
    assert (ours["frame_psnr_db"], ours["frame_ssim"], ours["socket_bitrate_bps"]) == (27.5, 0.9, 5000.0)
    # the coded stream, when the report has it: the texture and scene refreshes count too
    refreshed = {**full, "refresh_bitrate_bps": 450.0, "coded_stream_bps": 600.0 + 450.0 + 8 * 18100 / 60.0}
    ours = bench_cli._codec_inputs({"loopback": refreshed})["ours"]["synthetic"]
    assert ours["bitrate_bps"] == pytest.approx(1050.0 + 8 * 18100 / 60.0) and ours["refreshes_bps"] == 450.0


# ---- codecs -----------------------------------------------------------------------------------
def test_codecs_needed_bitrate_interpolates_in_log_rate():
    from demo.benchmarks.codecs import needed_bitrate
    pts = [{"bitrate_60s_bps": 10_000.0, "psnr_db": 25.0}, {"bitrate_60s_bps": 40_000.0, "psnr_db": 35.0},
           {"bitrate_60s_bps": 20_000.0, "psnr_db": 30.0}]
    mid = needed_bitrate(pts, "psnr_db", 27.5)
    assert mid["bound"] == "interpolated"
    assert mid["bitrate_bps"] == pytest.approx(math.sqrt(10_000.0 * 20_000.0))
    assert needed_bitrate(pts, "psnr_db", 20.0) == {"bitrate_bps": 10_000.0, "bound": "at_most"}
    assert needed_bitrate(pts, "psnr_db", 40.0) == {"bitrate_bps": 40_000.0, "bound": "above"}
    assert needed_bitrate([], "psnr_db", 30.0)["bound"] == "none"


def test_codecs_h264_round_trip_and_face_quality():
    """A real libx264 encode/decode of a few frames: every frame comes back, more bits give more quality."""
    from demo.benchmarks.codecs import CODECS, available, encode_decode, face_quality, frame_quality
    encoder, decoder, options = CODECS["H.264 (libx264)"]
    if available(encoder, decoder):
        pytest.skip(available(encoder, decoder))
    rng = np.random.default_rng(0)
    base = (rng.random((8, 8, 3)) * 255).astype(np.uint8)
    import cv2
    frames = [np.roll(cv2.resize(base, (128, 128), interpolation=cv2.INTER_LINEAR), i, axis=1) for i in range(12)]
    mask = np.zeros((128, 128), bool)
    mask[32:96, 32:96] = True
    masks = [mask] * len(frames)
    low, low_sizes, _ = encode_decode(frames, 25.0, encoder, decoder, options, 20_000)
    high, high_sizes, _ = encode_decode(frames, 25.0, encoder, decoder, options, 2_000_000)
    assert len(low) == len(high) == len(frames)
    assert sum(high_sizes) > sum(low_sizes)
    q_low, q_high = face_quality(frames, low, masks), face_quality(frames, high, masks)
    assert q_high["psnr_db"] > q_low["psnr_db"] and q_high["psnr_db"] > 30
    assert 0 < q_low["ssim"] <= q_high["ssim"] <= 1
    f_low, f_high = frame_quality(frames, low), frame_quality(frames, high)       # the whole picture
    assert f_high["frame_psnr_db"] > f_low["frame_psnr_db"] and 0 < f_low["frame_ssim"] <= f_high["frame_ssim"] <= 1


def test_codecs_missing_codec_is_reported():
    from demo.benchmarks.codecs import available
    assert "not in this PyAV" in available("no-such-encoder", "h264")


# ---- baseline ---------------------------------------------------------------------------------
def test_baseline_euler_angles_invert_rotation_matrix():
    from common.projection import rotation_matrix
    from demo.benchmarks.baseline import euler_from_matrix
    for angles in ((0.1, -0.2, 0.3), (-0.4, 0.5, -0.1), (0.0, 0.0, 0.0)):
        assert np.allclose(euler_from_matrix(rotation_matrix(*angles)), angles)


@pytest.mark.parametrize("p", [[0.1, -0.2, 0.05, 0.03, 0.1, -0.05], [-0.15, 0.25, -0.1, -0.05, -0.1, 0.05]])
def test_baseline_pnp_recovers_weak_perspective_pose(p):
    """solvePnP on the exact projected Candide points, converted back, gives the pose that projected them
    (the long-focal camera approximates the weak perspective to well under the trackers' errors)."""
    from common.landmark_fit import candide_points
    from common.projection import FaceShape
    from demo.benchmarks.baseline import PnpPose
    shape = FaceShape()
    params = np.array(p + [0.0] * 6)
    points = candide_points(shape.project(params, 512, 512))
    est = PnpPose(shape, 512, 512).pose(points)
    assert np.abs(est[:3] - params[:3]).max() < 2e-3
    assert abs(est[3] - params[3]) < 1e-3
    assert np.abs(est[4:6] - params[4:6]).max() * 512 / 4 < 0.1   # pixels
