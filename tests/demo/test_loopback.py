"""`python -m demo loopback` end to end: real encoder and decoder processes over Zenoh on 127.0.0.1, the report's
keys and their consistency, decoder PSNR = encoder prediction (Sec. II.A, Fig. 1), a texture refresh after a
lighting change, franck.mp4, bad input, and no child outliving the loopback (interrupted or killed)."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from demo.loopback_report import FIDELITY_DB, REPORT_KEYS

REPO = Path(__file__).resolve().parents[2]
FRANCK = REPO.parent / "shared" / "data" / "franck.mp4"
PY = sys.executable
RUN_TIMEOUT = 600          # seconds: generous, the test machine is shared

pytestmark = pytest.mark.slow


def loopback(*args, timeout=RUN_TIMEOUT):
    return subprocess.run([PY, "-m", "demo", "loopback", *map(str, args), "--quiet"], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def children_of(marker: str) -> list[str]:
    """Command lines of live processes mentioning `marker` (the test's folder): leftovers of a loopback."""
    found = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = Path(f"/proc/{pid}/stat").read_text().split(") ")[-1][:1]
        except OSError:
            continue
        if marker in cmd and state != "Z" and "-m pytest" not in cmd:
            found.append(cmd)
    return found


def wait_gone(marker: str, timeout: float = 20.0) -> list[str]:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        left = children_of(marker)
        if not left:
            return []
        time.sleep(0.2)
    return children_of(marker)


def check_report(r: dict) -> None:
    for key in REPORT_KEYS:
        assert key in r, key
    assert r["frames_sent"] > 0 and r["frames_received"] == r["frames_sent"] and r["frames_lost"] == 0
    assert r["bitrate_bps"] == pytest.approx(8.0 * r["coded_bytes"] / r["duration_s"], rel=1e-9)
    assert r["wire_bitrate_bps"] > r["bitrate_bps"] > 0
    assert r["duration_s"] == pytest.approx(r["frames_sent"] / r["nominal_fps"])
    lat = r["latency_ms"]
    assert 0 < lat["p50"] <= lat["p95"] <= lat["p99"] <= lat["max"]
    for key in ("encoder_ms_per_frame", "decoder_ms_per_frame"):
        assert 0 < r[key]["p50"] <= r[key]["p99"]
    assert r["psnr_db"]["min"] <= r["psnr_db"]["mean"]
    assert r["setup_bytes"] > r["texture_bytes"] > 0
    assert r["iterations_per_frame"] > 0
    fid = r["psnr_fidelity_db"]
    assert fid["frames"] == r["frames_compared"] == r["frames_sent"]
    assert fid["max_abs_diff"] <= FIDELITY_DB                 # the decoder draws what the encoder predicted
    assert abs(r["psnr_db"]["mean"] - r["encoder_residual_psnr_db"]["mean"]) <= FIDELITY_DB


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("default")
    p = loopback("--seconds", 3.5, "--out", out, "--stills", 2)
    assert p.returncode == 0, p.stderr
    return out, p


def test_default_loopback_reports_every_frame_and_the_predicted_quality(default_run):
    import cv2
    out, p = default_run
    r = json.loads((out / "report.json").read_text())
    check_report(r)
    assert r["psnr_db"]["mean"] > 27.0 and r["psnr_db"]["min"] > 20.0     # synthetic, truth frame-0 start
    assert r["initialisation"].startswith("truth frame 0") and "pose_error_vs_truth" in r
    assert r["frames_sent"] == 88 and r["first_source_index"] == 0         # 3.5 s: every frame, from frame 0
    assert r["startup_ms"] > 0 and r["frames_startup"] >= 1
    for name in ("side_by_side.mp4", "parameters.png", "latency.png", "bits.png", "psnr.png",
                 "video.avi", "truth.npz"):
        assert (out / name).stat().st_size > 0, name
    assert not (out / "work" / "decoded_frames.rgb").exists()                 # the big lossless frames are gone
    stills = cv2.imread(str(out / "stills.jpg"))                               # --stills 2: two rows of three
    assert stills.shape == (2 * 512, 3 * 512, 3) and r["outputs"]["stills"] == str(out / "stills.jpg")
    assert "frames sent / received / lost" in p.stdout and "targets" in p.stdout
    assert wait_gone(str(out)) == []


def test_the_encoder_runs_on_a_cpu_of_its_own(default_run, tmp_path):
    """With two or more CPUs the plan gives the encoder's frame loop one CPU and everything else the others;
    the children really start with their affinity (set by the trampoline before exec); --no-pin: none."""
    from demo.loopback_run import Child, cpu_plan
    out, _ = default_run
    r = json.loads((out / "report.json").read_text())
    cpus = sorted(os.sched_getaffinity(0))
    assert cpu_plan(pin=False) is None
    if len(cpus) < 2:
        assert cpu_plan() is None and r["cpus"] is None
        return
    plan = cpu_plan()
    assert r["cpus"] == plan and plan["encoder_frame_loop"] == cpus[:1]
    assert plan["encoder"] == plan["decoder"] == plan["monitor"] == cpus[1:]
    sent = np.load(out / "work" / "sent.npz")
    assert sent["frame_loop_cpus"].tolist() == plan["encoder_frame_loop"]      # where the frame loop ran
    child = Child("probe", ["-c", "import os; print(sorted(os.sched_getaffinity(0)))"], tmp_path / "probe.log",
                  plan["decoder"])
    child.p.wait(30)
    child.close()
    assert child.text().strip() == str(plan["decoder"])


def test_side_by_side_video_has_every_decoded_frame_three_panels_wide(default_run):
    import cv2
    out, _ = default_run
    r = json.loads((out / "report.json").read_text())
    cap = cv2.VideoCapture(str(out / "side_by_side.mp4"))
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        n += 1
        assert frame.shape == (512, 3 * 512, 3)
    assert n == r["frames_received"]


def test_the_appearance_ceilings_of_a_run(default_run, tmp_path):
    """`demo ceiling` on the run's folder: the run's own decoded geometry and video, one row each."""
    out, _ = default_run
    ceiling = [PY, "-m", "demo", "ceiling"]
    p = subprocess.run([*ceiling, out, "--train-s", "1", "--every", "1,4", "--modes", "2", "--lowpass", "8",
                        "--json", tmp_path / "c.json"], cwd=REPO, capture_output=True, text=True, timeout=RUN_TIMEOUT)
    assert p.returncode == 0, p.stderr
    doc = json.loads((tmp_path / "c.json").read_text())
    rows = {r["what"]: r["face_psnr_db"] for r in doc["rows"]}
    assert doc["frames"] == 88 and len(rows) == 6 and "88 frames" in p.stdout
    held, own = rows["held: the first frame's texture"], rows["the frame's own texture every 1 frames"]
    assert held < rows["the frame's own texture every 4 frames"] < own       # the face's look changes
    for args, words in [((tmp_path / "none",), "no loopback records"), ((out, "--every", "0"), "at least 1"),
                        ((out, "--video", tmp_path / "gone.mp4"), "no such file"),
                        ((out, "--av1", "24:99"), "QP lies between 1 and 63")]:
        p = subprocess.run([*ceiling, *map(str, args)], cwd=REPO, capture_output=True, text=True, timeout=120)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and words in lines[0], p.stderr


def test_lighting_change_is_answered_by_a_texture_refresh_the_decoder_follows(tmp_path):
    from demo.synth_cli import write_video
    from demo.synthetic import make_sequence
    seq = make_sequence(None, 90, 256, 25.0, 3, "gentle")
    try:
        frames = [np.clip(f.astype(np.float32) * (0.65 if i >= 50 else 1.0), 0, 255).astype(np.uint8)
                  for i, f in enumerate(seq.frames)]
        write_video(str(tmp_path / "video.avi"), frames, 25.0, 256)
        seq.truth.save(str(tmp_path / "truth.npz"))
    finally:
        seq.close()
    out = tmp_path / "out"
    from demo.loopback_cli import loopback as run_loopback
    # in-process this time, and compared with the source frames the encoder saved (the camera path)
    result = run_loopback(str(tmp_path / "video.avi"), str(out), texture_refresh=True, video=False,
                          progress=False, record_source=True)
    r = json.loads((out / "report.json").read_text())
    assert r == json.loads(json.dumps(result.report))
    check_report(r)
    assert not (out / "work" / "source_frames.rgb").exists()
    assert r["texture_refreshes"] >= 1 and r["texture_refresh_bytes"] > 0
    assert r["total_bitrate_bps"] > r["bitrate_bps"]
    loop = r["quality_loop"]
    assert loop["mismatch_frames"] >= loop["refresh_after"] and loop["reinitialisations"] == 0
    sent = np.load(out / "work" / "sent.npz")
    refresh = int(sent["refresh_seq"][0])
    psnr, seq_ = sent["psnr_db"], sent["seq"]
    change = int(np.flatnonzero(sent["source_index"] >= 50)[0])
    threshold = loop["threshold"]["psnr_db"]
    assert np.all(psnr[change:change + loop["refresh_after"]] < threshold)      # the dimmed face no longer matches
    after = psnr[seq_ > refresh][:10]
    assert np.all(after > threshold)                                          # ... until the new texture


@pytest.mark.skipif(not FRANCK.exists(), reason=f"franck.mp4 not found at {FRANCK}")
def test_franck_first_seconds_run_through_the_loopback(tmp_path):
    p = loopback(FRANCK, "--seconds", 4, "--out", tmp_path)
    assert p.returncode == 0, p.stderr
    r = json.loads((tmp_path / "report.json").read_text())
    check_report(r)
    assert r["frames_sent"] == 96 and r["initialisation"].startswith("automatic")      # 4 s at 24 fps
    assert r["image_size"] == [360, 288] and "pose_error_vs_truth" not in r
    assert (tmp_path / "side_by_side.mp4").stat().st_size > 0
    assert wait_gone(str(tmp_path)) == []


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    from demo.synth_cli import write_video
    (tmp_path / "notes.mp4").write_text("not a video")
    write_video(str(tmp_path / "grey.avi"), [np.full((128, 128, 3), 90, np.uint8)] * 12, 25.0, 128)
    cases = {tmp_path / "missing.mp4": "no such file", tmp_path / "notes.mp4": "cannot",
             tmp_path / "grey.avi": "no face"}
    for path, words in cases.items():
        p = loopback(path, "--out", tmp_path / "out", timeout=120)
        assert p.returncode == 2, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and words in lines[0] and "Traceback" not in p.stderr, p.stderr
    assert wait_gone(str(tmp_path)) == []


@pytest.mark.parametrize("how", ["interrupt", "kill"])
def test_no_child_outlives_an_interrupted_or_killed_loopback(default_run, tmp_path, how):
    src, _ = default_run                       # the generated default (truth beside it)
    out = tmp_path / "out"
    proc = subprocess.Popen([PY, "-m", "demo", "loopback", str(src / "video.avi"), "--no-video", "--out", str(out)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        log = out / "work" / "encoder.log"
        end = time.monotonic() + 300
        started = "' epoch "                  # the encoder's "session 'NAME' epoch ..." line
        while time.monotonic() < end and started not in (log.read_text() if log.exists() else ""):
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.2)
        assert started in log.read_text(), "the encoder never started its session"
        time.sleep(0.5)
        assert children_of(str(out)), "no encoder/decoder found while running"
        if how == "interrupt":
            proc.send_signal(signal.SIGINT)    # stops the encoder cleanly; the run is measured up to there
            stdout, stderr = proc.communicate(timeout=300)
            assert proc.returncode == 0, stderr
            r = json.loads((out / "report.json").read_text())
            assert 0 < r["frames_sent"] < 66 and r["frames_received"] == r["frames_sent"]
        else:
            proc.kill()                        # no cleanup runs in the loopback: the children must still go
            proc.wait(30)
        assert wait_gone(str(out)) == []
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)


def test_a_bad_impairment_is_one_line_and_exit_2(tmp_path):
    for args, words in ((("--impair", "loss=5"), "loss=5"), (("--impair", "delay=20"), "delay=20"),
                        (("--impair", "loss=1%"), "UDP datagrams only"), (("--impair", "wobble=1"), "unknown")):
        p = loopback("--out", tmp_path / "out", *args, timeout=60)
        assert p.returncode == 2, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1 and words in lines[0] and "Traceback" not in p.stderr, p.stderr


@pytest.mark.slow
def test_an_impaired_udp_loopback_reports_how_the_sent_frames_fared(tmp_path):
    spec = "delay=20ms,jitter=5ms,loss=1%,seed=3"
    p = loopback("--seconds", 6, "--out", tmp_path, "--link", "udp", "--impair", spec, "--no-video", timeout=300)
    assert p.returncode == 0, p.stderr
    r = json.loads((tmp_path / "report.json").read_text())
    assert r["link"] == {"kind": "udp", "impairment": spec}
    d = r["delivery"]
    assert d["frames_sent"] == r["frames_sent"] > 0 and d["garbage"] == 0
    assert d["rendered_own"] + d["rendered_frozen"] + d["never_rendered"] == d["frames_sent"]
    assert d["own_fraction"] >= 0.9, d
    assert d["frozen_stretches"]["longest_frames"] < d["frozen_stretches"]["intra_period_frames"]
    assert r["link_units"]["up"]["units"] > 0
    assert "own / frozen / never" in p.stdout + p.stderr
