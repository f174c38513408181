"""The loopback's measurement on hand-made run files (no processes): decoded frames matched to their source
frames by sequence number, PSNR over the re-rendered face mask, bit rates over the video's own duration,
the summary table and the benchmark's medians."""
import json
import math

import numpy as np
import pytest

from common.params import GLOBAL_NAMES, PAPER_AUS
from common.projection import FaceShape
from common.renderer import Renderer
from demo.benchmarks.loopback import markdown, median_report
from demo.loopback_report import REPORT_KEYS, RecordedSource, measure, summary_table, target_checks
from demo.loopback_run import PairFiles

W = H = 96
FPS = 25.0
NAMES = list(GLOBAL_NAMES + PAPER_AUS)


class ListSource:
    def __init__(self, frames):
        self.frames = frames

    def __iter__(self):
        return iter(self.frames)

    def close(self):
        pass


def write_run(tmp_path, n_source=10, first=3, decoded_seqs=(0, 1, 3, 4), offset=10, fps=FPS, behind=None):
    """Five frames sent from source frames 3..7; the decoder rendered `decoded_seqs`; the source is the
    render plus `offset` grey levels everywhere, so the face PSNR is 10 log10(255^2 / offset^2)."""
    files = PairFiles(tmp_path)
    shape = FaceShape(au_names=PAPER_AUS)
    n = 5
    params = np.zeros((n, len(NAMES)))
    params[:, 1] = np.linspace(-0.2, 0.2, n)
    params[:, 6] = 0.3
    texture = np.full((32, 32, 3), 120, np.uint8)
    texture[::4] = 60
    with Renderer(W, H, shape.model) as r:
        r.set_texture(texture)
        rendered = [r.render(*shape.project_with_depth(p, W, H))[0] for p in params]
    source = [np.zeros((H, W, 3), np.uint8) for _ in range(n_source)]
    for k in range(n):
        source[first + k] = (rendered[k].astype(int) + offset).clip(0, 255).astype(np.uint8)
    t0 = 1_700_000_000_000_000_000
    sent = dict(names=np.array(NAMES), params=params, shape_names=np.array([], str), shape=np.zeros(0),
                vertices=np.zeros((n, 113, 2)), image_size=np.array([W, H]), fps=np.float64(fps),
                seq=np.arange(n), lost=np.zeros(n, bool), source_index=np.arange(first, first + n),
                capture_ns=t0 + (np.arange(n) * 1e9 / fps).astype(np.int64), coded_bytes=np.array([12, 5, 5, 6, 5]),
                wire_bytes=np.array([40, 33, 33, 34, 33]), psnr_db=np.full(n, 20 * math.log10(255 / offset)),
                ssim=np.full(n, 0.9), energy=np.full(n, offset ** 2.0), analysis_ms=np.full(n, 2.0),
                total_ms=np.array([4.0, 5, 6, 7, 8]), encode_ms=np.full(n, 2.0), iterations=np.array([3, 4, 5, 6, 7]),
                error=np.full(n, 0.01), flags=np.zeros(n, np.int64), intra=np.array([1, 0, 0, 0, 0], bool),
                verdict=np.array(["ok"] * n), refresh_seq=np.zeros(0, np.int64), info_bytes=np.int64(600),
                texture_bytes=np.int64(3000), refresh_bytes=np.int64(0), epoch=np.int64(7),
                quality_loop=np.array(json.dumps({"threshold": {"psnr_db": 25.0}})))
    if behind is not None:
        sent["schedule_behind_s"] = np.array(behind, float)
    np.savez(files.sent, **sent)
    rows = list(decoded_seqs)
    np.savez(files.decoded, names=np.array(NAMES), params=params[rows], seq=np.array(rows),
             frozen=np.zeros(len(rows), bool), latency_ms=np.array([3.0, 4.0, 5.0, 9.0])[:len(rows)],
             decoder_ms=np.full(len(rows), 1.0))
    with open(files.frames, "wb") as fh:
        for s in rows:
            fh.write(rendered[s].tobytes())
    files.link.write_text(json.dumps({          # what the relay counted: 1400 bytes up, 100 down
        "kind": "tcp", "up": {"bytes": 1400}, "down": {"bytes": 100}, "connections": 1, "first_byte_s": 0.1,
        "elapsed_s": 1.0, "series": [[0.5, 700, 50]], "started_unix": t0 * 1e-9 - 0.5, "total_bytes": 1500}))
    files.decoder_report.write_text(json.dumps({
        "frames_received": len(rows), "frames_lost": n - len(rows), "fps": FPS, "frames_rendered": len(rows),
        "latency_ms": {"p50": 4.5, "p95": 8.4, "p99": 8.9, "max": 9.0}, "decoder_ms_per_frame": {"p50": 1.0, "p99": 1.0},
        "transport_ms": {"p50": 0.5, "p95": 0.6, "p99": 0.7, "max": 0.8}}))
    return files, source


def test_decoded_frames_are_matched_by_sequence_number_and_measured_over_the_face(tmp_path):
    files, source = write_run(tmp_path)
    seen = []
    report, series = measure(files, ListSource(source), on_frame=lambda s, d, m: seen.append(int(m.sum())))
    for key in REPORT_KEYS:
        assert key in report
    expected = 20 * math.log10(255 / 10)
    assert report["psnr_db"]["mean"] == pytest.approx(expected) and report["psnr_db"]["min"] == pytest.approx(expected)
    assert report["frames_compared"] == 4 and len(seen) == 4 and min(seen) > 100
    # the whole picture: the source is the render plus 10 grey levels everywhere, background included
    assert report["frame_psnr_db"]["mean"] == pytest.approx(expected) and 0 < report["frame_ssim"] < 1
    regions = report["frame_regions"]                # the same error everywhere: each region's share its area's
    assert sum(r["area_share"] for r in regions.values()) == pytest.approx(1.0)
    for r in regions.values():
        assert r["psnr_db"] == pytest.approx(expected) and r["error_share"] == pytest.approx(r["area_share"])
    assert 0 < regions["around_face"]["area_share"] < regions["rest"]["area_share"]
    assert np.isnan(series.decoder_psnr[2]) and np.isnan(series.decoded_params[2]).all()    # seq 2 never drawn
    assert report["psnr_fidelity_db"]["max_abs_diff"] == pytest.approx(0.0, abs=1e-9)
    assert report["duration_s"] == pytest.approx(5 / FPS)
    assert report["bitrate_bps"] == pytest.approx(8 * 33 / (5 / FPS))
    assert report["wire_bitrate_bps"] == pytest.approx(8 * 173 / (5 / FPS))
    assert report["setup_bytes"] == 3600 and report["texture_bytes"] == 3000
    # the one-time messages over a 60 s call (this run is far shorter)
    assert report["amortised_over_s"] == 60.0
    assert report["coded_stream_bps"] == pytest.approx(8 * 33 / (5 / FPS) + 8 * 3600 / 60.0)
    assert report["socket_bytes"] == 1500 and report["socket_bitrate_bps"] == pytest.approx(8 * 1500 / (5 / FPS))
    assert report["socket_bitrate_steady_bps"] == report["socket_bitrate_bps"]      # too short for a steady state
    assert report["encoder_ms_per_frame"]["p50"] == pytest.approx(6.0)
    assert report["iterations_per_frame"] == pytest.approx(5.0)
    assert series.threshold_db == 25.0


def test_a_run_longer_than_a_minute_spreads_its_one_time_messages_over_its_own_length(tmp_path):
    """A long call pays its one-time messages (and the relearnt models among them) over its own length, not over
    60 s each: five frames at 0.02 fps are 250 s."""
    files, source = write_run(tmp_path, fps=0.02)
    report, _ = measure(files, ListSource(source))
    assert report["duration_s"] == pytest.approx(250.0) and report["amortised_over_s"] == pytest.approx(250.0)
    assert report["coded_stream_bps"] == pytest.approx(8 * 33 / 250.0 + 8 * 3600 / 250.0)


def test_a_recorded_source_replays_the_sent_frames_at_their_indices(tmp_path):
    files, source = write_run(tmp_path)
    with open(files.source, "wb") as fh:
        for j in range(3, 8):
            fh.write(source[j].tobytes())
    replay = list(RecordedSource(files.source, np.arange(3, 8), W, H))
    assert len(replay) == 8 and not replay[0].any()
    assert all(np.array_equal(replay[j], source[j]) for j in range(3, 8))
    report, _ = measure(files, RecordedSource(files.source, np.arange(3, 8), W, H))
    assert report["psnr_db"]["mean"] == pytest.approx(20 * math.log10(255 / 10))


def test_a_short_raw_frame_file_is_refused(tmp_path):
    files, source = write_run(tmp_path)
    files.frames.write_bytes(files.frames.read_bytes()[:-1])
    with pytest.raises(ValueError, match="bytes of decoded frames"):
        measure(files, ListSource(source))


def test_summary_table_and_benchmark_markdown(tmp_path):
    files, source = write_run(tmp_path)
    report, _ = measure(files, ListSource(source), initialisation="automatic (dlib landmarks)")
    text = summary_table(report, "title")
    assert text.startswith("title") and "5 / 4 / 1" in text
    assert f"face {20 * math.log10(255 / 10):.2f} (" in text and "around it" in text and "the rest" in text
    assert len(text.splitlines()) < 30                                       # one screen
    checks = target_checks(report)
    assert checks["latency p50 (ms)"][2] and checks["latency p99 (ms)"][2]
    assert not checks["socket steady (bit/s)"][2] and not checks["face PSNR (dB)"][2]   # 60 kbit/s, 28.1 dB
    other = json.loads(json.dumps(report))
    other["latency_ms"]["p50"] = 10.5
    third = json.loads(json.dumps(report))
    third["latency_ms"]["p50"] = 6.5
    med = median_report([report, other, third])
    assert med["latency_ms"]["p50"] == pytest.approx(6.5) and med["runs"] == 3
    from demo.benchmarks.loopback import checks as bench_checks
    result = {"fps": FPS, "seconds": 4.0, "runs": 3, "synthetic": med, "targets": {"synthetic": bench_checks(med)}}
    md = markdown(result)
    assert "| latency p50 (ms) | 6.50 met | <= 8 |" in md
    assert "Whole frame by region" in md and f"face {20 * math.log10(255 / 10):.2f} (" in md
    assert "| face PSNR (dB) | 28.13 **not met** | >= 31 |" in md
    bundled = {**med, "bundle": 4}                       # the socket's limit is the run's own: 4000, or 2000 bundled
    md = markdown({**result, "synthetic_bundle4": bundled,
                   "targets": {"synthetic": bench_checks(med), "synthetic_bundle4": bench_checks(bundled)}})
    socket = [row for row in md.splitlines() if row.startswith("| socket steady")][0]
    assert socket.endswith("| <= 4000 / <= 2000 |"), socket


def test_a_restart_of_the_files_schedule_is_reported_beside_the_latency_it_is_not_in(tmp_path):
    runs = ((None, None), ((), None), ((0.93, 0.2), "restarted 2 times, 1130 ms behind it in all"))
    for k, (behind, line) in enumerate(runs):           # None: a record from before the restarts were kept
        (tmp_path / str(k)).mkdir()
        files, source = write_run(tmp_path / str(k), behind=behind)
        report, _ = measure(files, ListSource(source))
        assert report["schedule_behind_s"] == pytest.approx(list(behind or ()))
        latency = [row for row in summary_table(report).splitlines() if row.strip().startswith("latency")][0]
        assert (line in latency) if line else ("restarted" not in latency)
        assert report["schedule_restarts"] == len(behind or ())
    from demo.benchmarks.loopback import checks as bench_checks
    md = markdown({"fps": FPS, "seconds": 4.0, "runs": 1, "synthetic": report,
                   "targets": {"synthetic": bench_checks(report)}})
    assert "| 4.50 / 8.90 / 9.0 (2) |" in md                # latency p50 / p99 / max (restarts)


def test_the_appearance_line_names_the_models_sent_before_a_last_learning_that_sent_none():
    from demo.loopback_report import _appearance_line
    none = {"declared": 8, "size": 0}
    assert _appearance_line(none) == "none sent: no candidate gained enough within the budget"
    assert _appearance_line(none, 3).startswith("3 sent; the last learning sent none")


def test_socket_figures_split_the_steady_state_per_frame():
    """10 s of 25 fps frames; a 3000-byte setup burst, then 500 B/s: the steady rate is 4000 bit/s and each
    frame's 20 bytes split into coded parameters, our headers, stats and Zenoh."""
    from demo.loopback_report import socket_figures
    n, t0 = 250, 1000.0
    capture = ((t0 + np.arange(n) / 25.0) * 1e9).astype(np.int64)
    times = np.arange(0.0, 12.01, 0.1)                          # relay seconds; it started at t0 - 1
    total = np.where(times < 1.0, 0.0, 3000.0 + 500.0 * (times - 1.0))
    link = {"series": [[t, int(b), 0] for t, b in zip(times, total)], "elapsed_s": 12.0,
            "up": {"bytes": int(total[-1])}, "down": {"bytes": 0}, "total_bytes": int(total[-1]),
            "connections": 1, "started_unix": t0 - 1.0}
    sent = {"capture_ns": capture, "coded_bytes": np.full(n, 5), "wire_bytes": np.full(n, 7),
            "stats_bytes": np.where(np.arange(n) % 25 == 24, 25, 0)}

    class Sent(dict):
        files = ("stats_bytes",)
    r = socket_figures(link, Sent(sent), startup_ms=10.0, duration=n / 25.0)
    assert r["socket_bitrate_bps"] == pytest.approx(8 * total[-1] / 10.0)
    assert r["socket_bitrate_steady_bps"] == pytest.approx(4000.0, rel=1e-6)
    per = r["socket_bytes_per_frame"]
    assert per["total"] == pytest.approx(20.0, rel=1e-3) and per["coded_parameters"] == 5 and per["our_headers"] == 2
    assert 0.85 < per["stats"] <= 1.0 and per["zenoh"] == pytest.approx(20.0 - 7.0 - per["stats"], rel=1e-3)
    assert r["socket_bitrate_stream_bps"] == r["socket_bitrate_steady_bps"]
    assert r["socket_one_time_bytes_in_window"] == 0


def test_one_time_messages_in_the_window_are_counted_once():
    """An appearance model sent inside the steady window is in the steady rate; the stream rate leaves it out (so
    that issue 16's figure, the stream plus every one-time message over 60 s, does not count it twice), and a
    model sent before the window is not subtracted from it."""
    from demo.loopback_report import one_time_bytes_in, socket_figures
    n, t0 = 250, 1000.0
    capture = ((t0 + np.arange(n) / 25.0) * 1e9).astype(np.int64)
    times = np.arange(0.0, 12.01, 0.1)
    total = np.where(times < 1.0, 0.0, 3000.0 + 500.0 * (times - 1.0)) + np.where(times >= 6.0, 2500.0, 0.0)
    link = {"series": [[t, int(b), 0] for t, b in zip(times, total)], "elapsed_s": 12.0,
            "up": {"bytes": int(total[-1])}, "down": {"bytes": 0}, "total_bytes": int(total[-1]),
            "connections": 1, "started_unix": t0 - 1.0}
    seq = np.arange(n) + 7                                       # seq numbers need not start at 0
    sent = {"capture_ns": capture, "coded_bytes": np.full(n, 5), "wire_bytes": np.full(n, 7), "seq": seq,
            "appearance_seq": np.array([3, 7 + 125]), "appearance_message_bytes": np.array([900, 2500])}

    class Sent(dict):
        files = ("seq", "appearance_seq", "appearance_message_bytes")
    r = socket_figures(link, Sent(sent), startup_ms=10.0, duration=n / 25.0)
    window = r["socket_steady_window_s"]
    assert r["socket_one_time_bytes_in_window"] == 2500                # the model at 5 s; not the one before
    assert r["socket_bitrate_steady_bps"] == pytest.approx(4000.0 + 8 * 2500 / window, rel=1e-3)
    assert r["socket_bitrate_stream_bps"] == pytest.approx(4000.0, rel=1e-3)
    assert one_time_bytes_in(Sent(sent), 0, 100) == 0 and one_time_bytes_in(Sent(sent), 0, n - 1) == 2500

    class Old(dict):                                                 # a record from before the sizes were kept
        files = ("seq",)
    assert one_time_bytes_in(Old(sent), 0, n - 1) == 0


def test_delivery_figures_sort_the_sent_frames_by_fate():
    from demo.loopback_report import delivery_figures
    sent = np.arange(10.0)[:, None] * np.ones((1, 3))              # frame q's parameters: q, q, q
    # decoded: 0-2 own, 3 never, 4-5 frozen (showing frame 2), 6 garbage, 7-9 own; 42 was never sent
    seq = [0, 1, 2, 4, 5, 6, 7, 8, 9, 42]
    params = [sent[0], sent[1], sent[2], sent[2], sent[2], sent[5], sent[7], sent[8], sent[9], sent[0]]
    frozen = [False, False, False, True, True, False, False, False, False, False]
    d = delivery_figures(np.arange(10), sent, seq, np.array(params), frozen, intra_period=50)
    assert (d["frames_sent"], d["rendered_own"], d["rendered_frozen"], d["never_rendered"], d["garbage"]) == \
        (10, 6, 2, 1, 1)
    assert d["own_fraction"] == pytest.approx(0.6)
    assert d["frozen_stretches"] == {"count": 1, "longest_frames": 4, "intra_period_frames": 50}   # frames 3..6


def test_the_side_by_side_shows_the_whole_frame_residual_and_names_both_psnrs(tmp_path):
    """Issue 16: the residual panel covers the scene around the face too (an error outside the face region is
    seen), the face region's outline drawn on it; the video has the three panels side by side."""
    import av
    from demo.loopback_media import RESIDUAL_GAIN, SideBySide, residual_image
    source = np.full((64, 64, 3), 100, np.uint8)
    decoded = source.copy()
    decoded[2:10, 2:10] = 110                      # outside the face
    decoded[30:34, 30:34] = 90                     # inside it
    mask = np.zeros((64, 64), bool)
    mask[20:44, 20:44] = True
    r = residual_image(source, decoded, mask)
    assert (r[4, 4] == 10 * RESIDUAL_GAIN).all() and (r[32, 32] == 10 * RESIDUAL_GAIN).all()
    assert (r[20, 30] == 96).all() and (r[50, 50] == 0).all()          # the outline; equal pixels black
    side = SideBySide(str(tmp_path / "sbs.mp4"), 25.0)
    for _ in range(3):
        side.write(source, decoded, mask)
    side.close()
    with av.open(str(tmp_path / "sbs.mp4")) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == 3 and frames[0].shape == (64, 192, 3)


def test_the_stills_are_frames_spread_evenly_over_the_run_and_chosen_before_any_is_seen(tmp_path):
    """`demo loopback --stills N`: the middle frame of each of N equal spans of the compared frames, each as the
    side-by-side video's three panels, one row per still, in the run's order; what the frames show does not
    change which are taken."""
    import cv2
    from demo.loopback_media import Stills, side_by_side
    mask = np.zeros((32, 40), bool)
    mask[8:24, 10:30] = True
    stills = Stills(str(tmp_path / "stills.png"), 20, 4)
    assert stills.chosen == [2, 7, 12, 17]
    rows = []
    for k in range(20):
        source = np.full((32, 40, 3), 10 * k, np.uint8)
        decoded = np.full((32, 40, 3), 200 - 5 * k, np.uint8)       # the worst frames are the first ones
        if k in stills.chosen:
            rows.append(side_by_side(source, decoded, mask))
        stills.write(source, decoded, mask)
    assert stills.close()
    picture = cv2.cvtColor(cv2.imread(str(tmp_path / "stills.png")), cv2.COLOR_BGR2RGB)
    assert picture.shape == (4 * 32, 3 * 40, 3)
    assert np.array_equal(picture, np.concatenate(rows, 0))            # PNG: lossless
    assert Stills(str(tmp_path / "one.png"), 5, 1).chosen == [2]
    assert Stills(str(tmp_path / "all.png"), 3, 8).chosen == [0, 1, 2]          # fewer frames than stills
    empty = Stills(str(tmp_path / "none.png"), 0, 3)
    assert empty.chosen == [] and not empty.close() and not (tmp_path / "none.png").exists()


def test_the_summary_names_what_each_appearance_learning_did():
    from demo.loopback_report import _learnings_line
    assert _learnings_line(None) == "" and _learnings_line({"declared": 8, "learnings": []}) == ""
    learnings = [{"at_s": 8.0, "seq": 235, "outcome": "sent", "bytes": 3629},
                 {"at_s": 38.04, "seq": 913, "outcome": "no room in the budget", "bytes": 0}]
    assert (_learnings_line({"declared": 8, "learnings": learnings})
            == "; learnings due at 8 s: sent (3629 B), 38 s: no room in the budget")
