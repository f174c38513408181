"""The loopback's measurements: the decoder's rendered frames against the source over the face mask, the
encoder's analysis-by-synthesis prediction of the same (Sec. II.A, Fig. 1), bit rates, latency, timings.

`measure(files, source, ...)` walks the source once, matching every decoded frame to its source frame by
sequence number (the encoder records each frame's source index), and returns the report (ARCHITECTURE.md's
keys plus extras) and the per-frame series the plots and the side-by-side video use.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from common.projection import FaceShape
from common.quality import frame_regions, outline_mask, psnr_from_mse, ssim
from decoder.report import percentiles
from encoder.analysis_by_synthesis import face_residual

def _appearance_of(sent) -> dict | None:
    """report.json 'appearance': the encoder's latest rate-distortion choice of the appearance model, with the
    coefficients each frame carried ('declared') and what each learning that came due did ('learnings'); None
    when the session declared none."""
    if "appearance" not in sent.files:
        return None
    choice = json.loads(str(sent["appearance_choice"])) if "appearance_choice" in sent.files else {}
    learnings = json.loads(str(sent["appearance_learnings"])) if "appearance_learnings" in sent.files else []
    return {"declared": int(sent["appearance"].shape[1]), **choice, "learnings": learnings}


def _learnings_line(choice) -> str:
    """The summary's note on what each appearance learning did (empty when none came due)."""
    learnings = (choice or {}).get("learnings") or []
    if not learnings:
        return ""
    return "; learnings due at " + ", ".join(f"{x['at_s']:.0f} s: {x['outcome']}" + (f" ({x['bytes']} B)"
                                                                                    if x["bytes"] else "")
                                             for x in learnings)


def _behind_line(r: dict) -> str:
    """The summary's note on the file's schedule restarts (empty when there were none)."""
    behind = r.get("schedule_behind_s") or []
    n = len(behind)
    return (f"; the file's schedule restarted {n} time{'s' * (n != 1)}, {1e3 * sum(behind):.0f} ms behind it in "
            f"all (not in these figures)") if behind else ""


def _appearance_line(choice, messages: int = 0) -> str:
    """What the encoder's latest rate-distortion choice of the appearance model measured (report.json
    'appearance'), after `messages` appearance messages went out in the run."""
    if not choice:
        return "none declared"
    if "size" not in choice:
        return f"{choice['declared']} coefficients declared, no learning finished in the run"
    if not choice["size"]:
        if messages:
            return (f"{messages} sent; the last learning sent none (no candidate gained enough over the model in "
                    f"force within the budget)")
        return "none sent: no candidate gained enough within the budget"
    quality = f", picture quality {choice['quality']}" if "quality" in choice else ""
    if choice.get("mode_scale", 1) > 1 and choice["modes"]:
        side = choice["size"] // choice["mode_scale"]
        quality = f" (the modes at {side}x{side}){quality}"
    return (f"{choice['modes']} modes at {choice['size']}x{choice['size']}{quality}: +{choice['gain_db']:.2f} dB "
            f"measured on the learning frames, ~{choice['rate_bps']:.0f} bit/s")


REPORT_KEYS = ("frames_sent", "frames_received", "frames_lost", "fps", "bitrate_bps", "wire_bitrate_bps",
               "socket_bitrate_bps", "texture_bytes", "setup_bytes", "startup_ms", "latency_ms", "psnr_db",
               "encoder_residual_psnr_db",
               "encoder_ms_per_frame", "decoder_ms_per_frame", "iterations_per_frame")

# The open issues' targets (issue numbers beside): the embedded default and franck.mp4, default options
TARGETS = {"latency_p50_ms": 8.0,             # 6, one frame per message
           "latency_p99_ms": 20.0,            # 14, one frame per message
           "socket_bps": 4000.0,              # 14, steady state, one frame per message
           "socket_bundle4_bps": 2000.0,      # 14, --bundle 4
           "coded_stream_bps": 2500.0,        # 15, parameters + appearance, the setup amortised over 60 s
           "psnr_db": 31.0, "ssim": 0.90,     # 15, over the model's filled outline
           "encoder_ms_per_frame": 5.0,       # 15, analysis-by-synthesis included
           "frame_psnr_db": 32.0, "frame_ssim": 0.90,   # 16, the whole picture
           "socket_amortised_bps": 6000.0,    # 16, steady state + the setup (scene included) over 60 s
           "socket_amortised_bundle4_bps": 4000.0}
OWN_FRACTION = 0.90       # 17, an impaired link: sent frames rendered with their own parameters
AMORTISE_S = 60.0          # one-time bytes (info, texture, scene, appearance models) spread over a 60 s call, or
#                            over the run when it is longer (then they are its own: a long call's relearnt models
#                            recur, and the run's rate is what it paid)
FIDELITY_DB = 0.1          # decoder PSNR = encoder prediction within this (same renderer, parameters, texture)


@dataclass
class Series:
    """Per-frame figures, for plots: one entry per sent frame (index by seq order) and per decoded frame."""

    seq: np.ndarray
    source_index: np.ndarray
    coded_bits: np.ndarray
    intra: np.ndarray
    encoder_psnr: np.ndarray         # NaN where not measured
    decoder_psnr: np.ndarray         # NaN where the frame was not rendered
    latency_ms: np.ndarray           # per rendered frame
    sent_params: np.ndarray          # (N, P) dequantised
    decoded_params: np.ndarray       # (N, P) NaN where not rendered
    names: list
    truth: np.ndarray | None = None  # (N, P') truth rows at the source indices (when truth exists)
    truth_names: list = field(default_factory=list)
    threshold_db: float | None = None
    refresh_seq: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


def _regions(regions: np.ndarray) -> dict:
    """report.json 'frame_regions': where the whole frame's error is, over the frames with a face drawn - per
    region (the face's outline, the band around it, the rest), the PSNR of its mean squared error, its share of
    the frame's squared error and of its pixels."""
    sse, n = regions[:, 0], regions[:, 1]
    out = {}
    for name, e, k in zip(("face", "around_face", "rest"), sse, n):
        out[name] = {"psnr_db": min(psnr_from_mse(e / (3 * k)), 200.0) if k else None,
                     "error_share": float(e / sse.sum()) if sse.sum() > 0 else 0.0,
                     "area_share": float(k / n.sum()) if n.sum() else 0.0}
    return out


def regions_line(regions) -> str:
    """The whole frame's PSNR by region and each region's share of its error, for the summary."""
    if not regions:
        return "not measured"
    if regions["face"]["area_share"] == 0:
        return "no face drawn"

    def db(v):
        return "-" if v is None else f"{v:.2f}"
    return "by region " + ", ".join(
        f"{label} {db(regions[k]['psnr_db'])} ({100 * regions[k]['error_share']:.0f} %)"
        for k, label in (("face", "face"), ("around_face", "around it"), ("rest", "the rest")))


def _stat(values) -> dict:
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return {"mean": float(v.mean()) if v.size else 0.0, "min": float(v.min()) if v.size else 0.0}


def _p50_p99(values) -> dict:
    p = percentiles(values)
    return {"p50": p["p50"], "p99": p["p99"]}


def decoded_frames(path, n: int, width: int, height: int) -> np.ndarray:
    """The decoder's `--frames-raw` file as an (n, H, W, 3) uint8 array (memory-mapped). Take frames out of it
    with `np.array(frames[k])` (a copy), not a view: OpenCV's vectorised kernels may read a few bytes past an
    image's end, and past the last frame there is no mapped page when the file ends on a page boundary
    (a 512x512 frame is 192 pages): a segmentation fault, seen with opencv-python-headless 5.1."""
    import os
    size = os.path.getsize(path) if os.path.exists(path) else 0
    if size != n * width * height * 3:
        raise ValueError(f"{path}: {size} bytes of decoded frames for {n} rendered {width}x{height} frames")
    if n == 0:
        return np.zeros((0, height, width, 3), np.uint8)
    return np.memmap(path, np.uint8, "r", shape=(n, height, width, 3))


class RecordedSource:
    """The source frames the encoder saved (`--save-source`, one per sent frame) replayed as a source: frame j
    is the saved frame of the sent row with source index j (black where nothing was sent)."""

    def __init__(self, path, source_index, width: int, height: int):
        self.frames = decoded_frames(path, len(source_index), width, height)
        self.at = {int(j): k for k, j in enumerate(source_index)}
        self.blank = np.zeros((height, width, 3), np.uint8)

    def __iter__(self):
        for j in range(max(self.at) + 1 if self.at else 0):
            k = self.at.get(j)
            yield self.blank if k is None else np.array(self.frames[k])

    def close(self):
        pass


def recorded_shape(record) -> FaceShape:
    """The person's model a parameter record (`encoder send --record`, `decoder --record`) was made with."""
    names = [str(x) for x in record["names"]]
    return FaceShape(au_names=names[6:], su_names=[str(x) for x in record["shape_names"]],
                     sigma=np.asarray(record["shape"], float))


def measure(files, source, truth=None, on_frame=None, live: bool = False, initialisation: str = "automatic"):
    """The report and Series of one loopback run. `source`: an open FrameSource of the input (read once,
    from its first frame); `truth`: a ParamTrack of the input or None; `on_frame(source_rgb, decoded_rgb,
    mask)` is called for every decoded frame in order (the side-by-side video)."""

    sent = np.load(files.sent, allow_pickle=False)
    dec = np.load(files.decoded, allow_pickle=False)
    with open(files.decoder_report) as fh:
        drep = json.load(fh)
    names = [str(x) for x in sent["names"]]
    w, h = (int(x) for x in sent["image_size"])
    nominal_fps = float(sent["fps"])
    seq = sent["seq"].astype(np.int64)
    n_sent = int(seq.size)
    src_of = dict(zip(seq.tolist(), sent["source_index"].tolist()))
    row_of = {s: k for k, s in enumerate(seq.tolist())}

    # ---- decoder frames against the source, matched by sequence number
    dseq = dec["seq"].astype(np.int64)
    dparams = np.asarray(dec["params"], float)
    rendered = decoded_frames(files.frames, len(dseq), w, h)
    shape = recorded_shape(sent)
    decoder_psnr = np.full(n_sent, np.nan)
    decoder_ssim = np.full(n_sent, np.nan)
    frame_psnr = np.full(n_sent, np.nan)      # the whole picture (issue 16), every decoded frame
    frame_ssim = np.full(n_sent, np.nan)
    regions = np.zeros((3, 2))                # the whole picture's error by region, summed over the frames
    decoded_params = np.full((n_sent, len(names)), np.nan)
    order = sorted(range(len(dseq)), key=lambda k: src_of.get(int(dseq[k]), -1))
    outline = shape.model.used_vertices()
    frames = iter(source)
    j, image = -1, None
    for k in order:
        s = int(dseq[k])
        if s not in src_of:
            continue
        target = src_of[s]
        while j < target:
            image = next(frames, None)
            j += 1
            if image is None:
                break
        if image is None:
            break
        decoded = np.array(rendered[k])
        drawn = bool(np.all(np.isfinite(dparams[k])))     # else drawn blank: no face seen yet
        mask = (outline_mask(shape.project(dparams[k], w, h), outline, (h, w)) if drawn   # the face a viewer sees
                else np.zeros((h, w), bool))
        parts = frame_regions(image, decoded, mask)       # the frame's squared error, by region
        frame_psnr[row_of[s]] = min(psnr_from_mse(parts[:, 0].sum() / (3 * h * w)), 200.0)
        frame_ssim[row_of[s]] = ssim(image, decoded)
        if not drawn:
            if on_frame is not None:
                on_frame(image, decoded, mask)
            continue
        regions += parts
        r = face_residual(image, decoded, mask)
        if r.valid:
            decoder_psnr[row_of[s]] = min(r.psnr_db, 200.0)
            decoder_ssim[row_of[s]] = r.ssim
        decoded_params[row_of[s]] = dparams[k]
        if on_frame is not None:
            on_frame(image, decoded, mask)

    # ---- the encoder's own figures
    enc_psnr = np.where(sent["psnr_db"] > 0, sent["psnr_db"], np.nan)
    enc_ssim = np.where(sent["psnr_db"] > 0, sent["ssim"], np.nan)
    both = np.isfinite(enc_psnr) & np.isfinite(decoder_psnr)
    diff = np.abs(decoder_psnr[both] - enc_psnr[both])
    coded_bytes = int(sent["coded_bytes"].sum())
    wire_bytes = int(sent["wire_bytes"].sum())
    capture = sent["capture_ns"].astype(np.float64) * 1e-9
    span = float(capture[-1] - capture[0]) if n_sent > 1 else 0.0
    measured_fps = (n_sent - 1) / span if span > 0 else nominal_fps
    # bit rates per second of video: the source's own clock for files (so an encoder that fell behind real
    # time does not look cheaper), the capture clock for a camera
    rate = measured_fps if live else nominal_fps
    duration = n_sent / rate if rate > 0 else 0.0
    per_s = (lambda b: 8.0 * b / duration) if duration > 0 else (lambda b: 0.0)
    refresh_bytes = int(sent["refresh_bytes"])
    scene_bytes = int(sent["scene_bytes"]) if "scene_bytes" in sent.files else 0
    scene_refresh_bytes = int(sent["scene_refresh_bytes"]) if "scene_refresh_bytes" in sent.files else 0
    appearance_bytes = int(sent["appearance_bytes"]) if "appearance_bytes" in sent.files else 0
    # the one-time messages, amortised: info, texture, scene and the appearance model(s)
    setup_bytes = int(sent["info_bytes"]) + int(sent["texture_bytes"]) + scene_bytes + appearance_bytes
    spread_s = max(AMORTISE_S, duration)     # over a 60 s call, or over the run when it is longer
    tracked = ~sent["lost"].astype(bool)
    loop = json.loads(str(sent["quality_loop"])) if "quality_loop" in sent.files else None
    flags = sent["flags"].astype(np.int64)
    behind = [float(x) for x in sent["schedule_behind_s"]] if "schedule_behind_s" in sent.files else []

    report = {
        "frames_sent": n_sent,
        "frames_received": int(drep["frames_received"]),
        "frames_lost": int(drep["frames_lost"]),
        "fps": float(drep["fps"]),
        "bitrate_bps": per_s(coded_bytes),
        "wire_bitrate_bps": per_s(wire_bytes),
        "texture_bytes": int(sent["texture_bytes"]),
        "setup_bytes": setup_bytes,
        "scene_bytes": scene_bytes,
        "appearance_bytes": appearance_bytes,
        "appearance": _appearance_of(sent),
        "appearance_messages": int(len(sent["appearance_seq"])) if "appearance_seq" in sent.files else 0,
        "latency_ms": dict(drep["latency_ms"]),
        "startup_ms": float(drep.get("startup_ms", 0.0)),
        # a paced file's schedule restarts (the encoder fell behind it): seconds behind, each time; the frames'
        # latency does not count that time (a camera's frames would have waited it)
        "schedule_behind_s": behind,
        "schedule_restarts": len(behind),
        "psnr_db": _stat(decoder_psnr),
        "frame_psnr_db": _stat(frame_psnr),
        "frame_ssim": float(np.nanmean(frame_ssim)) if np.isfinite(frame_ssim).any() else 0.0,
        "frame_regions": _regions(regions),
        "encoder_residual_psnr_db": _stat(enc_psnr),
        "encoder_ms_per_frame": _p50_p99(sent["total_ms"]),
        "decoder_ms_per_frame": dict(drep["decoder_ms_per_frame"]),
        "iterations_per_frame": float(sent["iterations"][tracked].mean()) if tracked.any() else 0.0,
        # ---- extras
        "duration_s": duration,
        "coded_bytes": coded_bytes,
        "wire_bytes": wire_bytes,
        "nominal_fps": nominal_fps,
        "sent_fps": measured_fps,
        "frames_rendered": int(drep.get("frames_rendered", len(dseq))),
        "frames_startup": int(drep.get("frames_startup", 0)),
        "first_source_index": int(sent["source_index"][0]) if n_sent else -1,
        "frames_compared": int(np.isfinite(decoder_psnr).sum()),
        "frames_face_lost": int((~tracked).sum()),
        "ssim": float(np.nanmean(decoder_ssim)) if np.isfinite(decoder_ssim).any() else 0.0,
        "encoder_residual_ssim": float(np.nanmean(enc_ssim)) if np.isfinite(enc_ssim).any() else 0.0,
        "psnr_fidelity_db": {"max_abs_diff": float(diff.max()) if diff.size else 0.0,
                             "mean_abs_diff": float(diff.mean()) if diff.size else 0.0,
                             "frames": int(both.sum()), "tolerance": FIDELITY_DB},
        "encoder_track_ms_per_frame": _p50_p99(sent["encode_ms"]),
        "encoder_analysis_ms_per_frame": _p50_p99(sent["analysis_ms"]),
        "transport_ms": dict(drep.get("transport_ms", {})),
        "texture_refreshes": int(sent["refresh_seq"].size),
        "texture_refresh_bytes": refresh_bytes,
        "scene_refreshes": int(sent["scene_refresh_seq"].size) if "scene_refresh_seq" in sent.files else 0,
        "scene_refresh_bytes": scene_refresh_bytes,
        "total_bitrate_bps": per_s(coded_bytes + refresh_bytes + scene_refresh_bytes),
        "refresh_bitrate_bps": per_s(refresh_bytes + scene_refresh_bytes),
        "coded_stream_bps": per_s(coded_bytes + refresh_bytes + scene_refresh_bytes) + 8.0 * setup_bytes / spread_s,
        "amortised_over_s": spread_s,
        "reinitialisations": int(np.count_nonzero(flags & 0x02)),
        "quality_loop": loop,
        "initialisation": initialisation,
        "image_size": [w, h],
        "rejected": dict(drep.get("rejected", {})),
        # held TEXTURE_WAIT_S for a late texture or scene, then drawn without it (not what the encoder measured)
        "frames_drawn_before_setup": int(drep.get("frames_drawn_before_texture", 0)),
    }
    report["delivery"] = delivery_figures(seq, sent["params"], dseq, dparams, dec["frozen"], drep.get("intra_period"))
    report["back_channel"] = {k: drep.get(k) for k in ("feedback", "sessions_reopened", "reopened_because")}
    if getattr(files, "link", None) is not None and files.link.exists():
        counts = json.loads(files.link.read_text())
        report.update(socket_figures(counts, sent, report["startup_ms"], duration))
        # issue 16's figure: the steady stream without the one-time messages it carried (the appearance models,
        # learnt seconds into the call), and every one-time message (info, texture, scene, appearance models)
        # spread over AMORTISE_S - each counted once, not once in the window and again in the setup
        stream = report.get("socket_bitrate_stream_bps", report["socket_bitrate_steady_bps"])
        report["socket_bitrate_amortised_bps"] = stream + 8.0 * setup_bytes / spread_s
        report["link_units"] = {d: {k: counts[d].get(k, 0) for k in ("units", "dropped", "duplicated", "reordered")}
                                for d in ("up", "down")}
    truth_rows = None
    truth_names: list = []
    if truth is not None:
        idx = sent["source_index"].astype(np.int64)
        ok = (idx >= 0) & (idx < len(truth.params))
        truth_names = list(truth.names)
        truth_rows = np.full((n_sent, len(truth_names)), np.nan)
        truth_rows[ok] = np.asarray(truth.params, float)[idx[ok]]
        report["pose_error_vs_truth"] = pose_errors(decoded_params, names, truth_rows, truth_names)
    threshold = (loop or {}).get("threshold")
    series = Series(seq, sent["source_index"].astype(np.int64), 8 * sent["coded_bytes"].astype(np.int64),
                    sent["intra"].astype(bool), enc_psnr, decoder_psnr,
                    np.asarray(dec["latency_ms"], float) if "latency_ms" in dec.files else np.zeros(0),
                    np.asarray(sent["params"], float), decoded_params, names, truth_rows, truth_names,
                    threshold["psnr_db"] if threshold else None,
                    sent["refresh_seq"].astype(np.int64))
    return report, series


def delivery_figures(sent_seq, sent_params, dec_seq, dec_params, dec_frozen, intra_period: int | None) -> dict:
    """How the sent frames fared at the decoder (issue 17): rendered with their own parameters (a row not frozen
    and equal to the sent row bit for bit), rendered frozen (the last good face), never rendered; a row not
    frozen that differs from the sent one is `garbage`. The frozen stretches are the runs of consecutive sent
    frames not rendered with their own parameters, in frames, against the intra period."""
    sent = {int(q): np.asarray(p, float) for q, p in zip(sent_seq, sent_params)}
    own, frozen, garbage = set(), set(), set()
    for q, row, fr in zip(np.asarray(dec_seq).tolist(), dec_params, np.asarray(dec_frozen, bool).tolist()):
        if q not in sent:
            continue
        if fr:
            frozen.add(q)
        elif np.array_equal(np.asarray(row, float), sent[q], equal_nan=True):
            own.add(q)
        else:
            garbage.add(q)
    stretches, run = [], 0
    for q in sorted(sent):
        if q in own:
            stretches += [run] if run else []
            run = 0
        else:
            run += 1
    stretches += [run] if run else []
    n = len(sent)
    return {"frames_sent": n, "rendered_own": len(own), "rendered_frozen": len(frozen - own),
            "never_rendered": n - len(own | frozen | garbage), "garbage": len(garbage - own - frozen),
            "own_fraction": len(own) / n if n else 0.0,
            "frozen_stretches": {"count": len(stretches), "longest_frames": max(stretches, default=0),
                                 "intra_period_frames": intra_period}}


STEADY_AFTER_S = 1.0       # the steady state starts this long after the first frame was drawn


def one_time_bytes_in(sent, k0: int, k1: int) -> int:
    """The bytes of the one-time messages that go out after the setup - the appearance models (and withdrawals);
    texture and scene refreshes recur and belong to the stream - sent while frames k0 .. k1-1 were: a model in
    force from frame `first_seq` goes out right after the frame before it. 0 for a record without their sizes."""
    if "appearance_message_bytes" not in sent.files or "seq" not in sent.files:
        return 0
    seq = sent["seq"].astype(np.int64)
    first, last = int(seq[k0]), int(seq[k1])
    return int(sum(int(b) for s, b in zip(sent["appearance_seq"], sent["appearance_message_bytes"])
                   if first < int(s) <= last))


def socket_figures(link: dict, sent, startup_ms: float, duration: float) -> dict:
    """What the encoder-decoder connection carried (the relay's counts: TCP payload both ways, Zenoh's framing
    and keep-alives and the setup included, TCP/IP headers excluded): over the whole run (per second of
    video), and in steady state - from STEADY_AFTER_S after the first frame was drawn to the last frame's
    capture - with the per-frame split into coded parameters, our message headers, stats and Zenoh."""
    series = np.array([[0.0, 0, 0]] + [list(x) for x in link["series"]] +
                      [[link["elapsed_s"], link["up"]["bytes"], link["down"]["bytes"]]], float)
    cumulative = series[:, 1] + series[:, 2]
    at = lambda unix: float(np.interp(unix - link["started_unix"], series[:, 0], cumulative))   # noqa: E731
    capture = sent["capture_ns"].astype(np.float64) * 1e-9
    total = int(link["total_bytes"])
    out = {"socket_bytes": total, "socket_bitrate_bps": 8.0 * total / duration if duration > 0 else 0.0,
           "socket_connections": int(link["connections"])}
    after = np.flatnonzero(capture >= capture[0] + startup_ms * 1e-3 + STEADY_AFTER_S)
    if len(after) < 2 or capture[-1] - capture[after[0]] < 2.0:
        out["socket_bitrate_steady_bps"] = out["socket_bitrate_bps"]
        out["socket_steady_window_s"] = 0.0
        return out
    k0, k1 = int(after[0]), len(capture) - 1           # frames k0 .. k1-1: one frame period each
    t0, t1 = capture[k0], capture[k1]
    n = k1 - k0
    socket_bytes = at(t1) - at(t0)
    coded = float(sent["coded_bytes"][k0:k1].sum())
    headers = float(sent["wire_bytes"][k0:k1].sum()) - coded
    stats = float(sent["stats_bytes"][k0:k1].sum()) if "stats_bytes" in sent.files else 0.0
    refreshes = float(sent["refreshes_after_bytes"][k0:k1].sum()) if "refreshes_after_bytes" in sent.files else 0.0
    one_time = one_time_bytes_in(sent, k0, k1)
    out.update({"socket_bitrate_steady_bps": 8.0 * socket_bytes / (t1 - t0), "socket_steady_window_s": t1 - t0,
                # the same window less the one-time messages in it (their Zenoh framing stays: a few bytes)
                "socket_bitrate_stream_bps": 8.0 * (socket_bytes - one_time) / (t1 - t0),
                "socket_one_time_bytes_in_window": one_time,
                "socket_bytes_per_frame": {"coded_parameters": coded / n, "our_headers": headers / n,
                                           "stats": stats / n, "refreshes": refreshes / n,
                                           "zenoh": (socket_bytes - coded - headers - stats - refreshes) / n,
                                           "total": socket_bytes / n, "frames": n}})
    return out


def pose_errors(est, est_names, truth, truth_names) -> dict:
    """RMS error of the six global parameters of the decoded track against the truth (rotations in
    degrees, scale as is, translations in model units), over frames where both exist."""
    out = {}
    for name in ("rx", "ry", "rz", "scale", "tx", "ty"):
        if name not in est_names or name not in truth_names:
            continue
        d = est[:, est_names.index(name)] - truth[:, truth_names.index(name)]
        d = d[np.isfinite(d)]
        if d.size:
            out[name] = float(np.sqrt(np.mean(d * d)) * (180.0 / math.pi if name in ("rx", "ry", "rz") else 1.0))
    return out


# ------------------------------------------------------------------------------------------- the table

def _check(ok: bool) -> str:
    return "ok" if ok else "MISSED"


def target_checks(report: dict) -> dict:
    """{target: (figure, limit text, met)} for the open issues' targets (TARGETS)."""
    lat = report["latency_ms"]
    bundle = int(report.get("bundle", 1))
    single = bundle == 1
    socket_limit = TARGETS["socket_bps"] if single else TARGETS["socket_bundle4_bps"]
    rows = {
        "frames lost": (report["frames_lost"], "= 0", report["frames_lost"] == 0),
        "socket steady (bit/s)": (report.get("socket_bitrate_steady_bps", math.nan), f"<= {socket_limit:g}",
                                  report.get("socket_bitrate_steady_bps", math.inf) <= socket_limit),
        "coded stream (bit/s)": (report["coded_stream_bps"], f"<= {TARGETS['coded_stream_bps']:g}",
                                 report["coded_stream_bps"] <= TARGETS["coded_stream_bps"]),
        "face PSNR (dB)": (report["psnr_db"]["mean"], f">= {TARGETS['psnr_db']:g}",
                           report["psnr_db"]["mean"] >= TARGETS["psnr_db"]),
        "face SSIM": (report["ssim"], f">= {TARGETS['ssim']:g}", report["ssim"] >= TARGETS["ssim"]),
        "encoder ms/frame p50": (report["encoder_ms_per_frame"]["p50"], f"<= {TARGETS['encoder_ms_per_frame']:g}",
                                 report["encoder_ms_per_frame"]["p50"] <= TARGETS["encoder_ms_per_frame"]),
        "decoder = encoder PSNR (dB)": (report["psnr_fidelity_db"]["max_abs_diff"], f"<= {FIDELITY_DB:g}",
                                        report["psnr_fidelity_db"]["max_abs_diff"] <= FIDELITY_DB),
    }
    if "frame_psnr_db" in report:
        amortised_limit = TARGETS["socket_amortised_bps"] if single else TARGETS["socket_amortised_bundle4_bps"]
        amortised = report.get("socket_bitrate_amortised_bps", math.nan)
        rows["whole frame PSNR (dB)"] = (report["frame_psnr_db"]["mean"], f">= {TARGETS['frame_psnr_db']:g}",
                                         report["frame_psnr_db"]["mean"] >= TARGETS["frame_psnr_db"])
        rows["whole frame SSIM"] = (report["frame_ssim"], f">= {TARGETS['frame_ssim']:g}",
                                    report["frame_ssim"] >= TARGETS["frame_ssim"])
        spread = report.get("amortised_over_s", AMORTISE_S)
        rows[f"socket + setup/{spread:.0f} s (bit/s)"] = (amortised, f"<= {amortised_limit:g}",
                                                          amortised <= amortised_limit)
    if single:
        rows["latency p50 (ms)"] = (lat["p50"], f"<= {TARGETS['latency_p50_ms']:g}", lat["p50"] <= TARGETS["latency_p50_ms"])
        rows["latency p99 (ms)"] = (lat["p99"], f"<= {TARGETS['latency_p99_ms']:g}", lat["p99"] <= TARGETS["latency_p99_ms"])
    if (report.get("link") or {}).get("impairment") and "delivery" in report:
        d = report["delivery"]
        period = d["frozen_stretches"]["intra_period_frames"] or 0
        rows["own parameters (%)"] = (100 * d["own_fraction"], f">= {100 * OWN_FRACTION:g}",
                                      d["own_fraction"] >= OWN_FRACTION)
        rows["longest frozen (frames)"] = (d["frozen_stretches"]["longest_frames"], f"< {period}",
                                           d["frozen_stretches"]["longest_frames"] < period)
    return rows


def summary_table(report: dict, title: str = "") -> str:
    """The one-screen summary printed at the end of `demo loopback`."""
    r = report
    lat, enc, dec = r["latency_ms"], r["encoder_ms_per_frame"], r["decoder_ms_per_frame"]
    fid = r["psnr_fidelity_db"]
    n_app = r.get("appearance_messages", 0)
    rows = [
        ("frames sent / received / lost", f"{r['frames_sent']} / {r['frames_received']} / {r['frames_lost']}"),
        ("frame rate (fps)", f"{r['fps']:.2f} received, {r['nominal_fps']:g} nominal"),
        ("bit rate, coded parameters", f"{r['bitrate_bps']:.0f} bit/s ({r['coded_bytes']} bytes in "
                                        f"{r['duration_s']:.2f} s; {r['wire_bitrate_bps']:.0f} with our headers)"),
        ("bit rate on the socket", f"{r.get('socket_bitrate_steady_bps', 0):.0f} bit/s steady ("
                                   f"{r.get('socket_bitrate_bps', 0):.0f} over the whole run, setup included; "
                                   f"{r.get('socket_bitrate_stream_bps', math.nan):.0f} without the appearance "
                                   f"models, {r.get('socket_bitrate_amortised_bps', math.nan):.0f} with every "
                                   f"one-time message over {r.get('amortised_over_s', AMORTISE_S):.0f} s)"),
        ("texture / scene / appearance / setup bytes", f"{r['texture_bytes']} / {r.get('scene_bytes', 0)} / "
                                                       f"{r.get('appearance_bytes', 0)} / {r['setup_bytes']}; "
                                                       f"appearance: {_appearance_line(r.get('appearance'), n_app)}"
                                                       f"{_learnings_line(r.get('appearance'))}"),
        ("texture / scene refreshes", f"{r['texture_refreshes']} / {r.get('scene_refreshes', 0)} ("
                                      f"{r['texture_refresh_bytes'] + r.get('scene_refresh_bytes', 0)} bytes; "
                                      f"params + refreshes {r['total_bitrate_bps']:.0f} bit/s)"),
        ("start-up: first frame's latency (ms)", f"{r['startup_ms']:.1f} (frame {r['first_source_index']} of the "
                                                f"source; {r['frames_startup']} frames held for the start)"),
        ("latency capture->rendered (ms)", f"p50 {lat['p50']:.2f}  p95 {lat['p95']:.2f}  p99 {lat['p99']:.2f}  "
                                          f"max {lat['max']:.2f} (steady state){_behind_line(r)}"),
        ("face PSNR, decoder (dB)", f"mean {r['psnr_db']['mean']:.2f}  min {r['psnr_db']['min']:.2f}  "
                                    f"(SSIM {r['ssim']:.3f}, {r['frames_compared']} frames)"),
        ("whole frame PSNR, decoder (dB)", f"mean {r['frame_psnr_db']['mean']:.2f}  min "
                                           f"{r['frame_psnr_db']['min']:.2f}  (SSIM {r['frame_ssim']:.3f}); "
                                           f"{regions_line(r.get('frame_regions'))}"),
        ("face PSNR, encoder predicted (dB)", f"mean {r['encoder_residual_psnr_db']['mean']:.2f}  "
                                              f"min {r['encoder_residual_psnr_db']['min']:.2f}; decoder - prediction "
                                              f"max |diff| {fid['max_abs_diff']:.4f} over {fid['frames']} frames"),
        ("encoder ms/frame (track+code+A-b-S)", f"p50 {enc['p50']:.2f}  p99 {enc['p99']:.2f}  (analysis "
                                                f"p50 {r['encoder_analysis_ms_per_frame']['p50']:.2f})"),
        ("decoder ms/frame (in->rendered)", f"p50 {dec['p50']:.2f}  p99 {dec['p99']:.2f}"),
        ("AAM iterations; re-inits / face lost", f"{r['iterations_per_frame']:.2f} per frame; "
                                                 f"{r['reinitialisations']} / {r['frames_face_lost']} frames"),
        ("initialisation", r["initialisation"]),
    ]
    shaped = bool(r.get("link")) and bool(r["link"]["impairment"] or r["link"]["kind"] != "tcp")
    if shaped:
        units = r.get("link_units") or {}
        dropped = "; dropped " + " / ".join(f"{units[d]['dropped']} of {units[d]['units']} {d}" for d in units) \
            if units else ""
        rows.append(("link (relay)", f"{r['link']['kind']}, {r['link']['impairment'] or 'not impaired'}{dropped}"))
    if "delivery" in r and shaped:
        d, st = r["delivery"], r["delivery"]["frozen_stretches"]
        rows.append(("sent frames: own / frozen / never", f"{d['rendered_own']} / {d['rendered_frozen']} / "
                     f"{d['never_rendered']} of {d['frames_sent']} ({100 * d['own_fraction']:.1f} % own, "
                     f"{d['garbage']} garbage)"))
        rows.append(("frozen stretches", f"{st['count']}, longest {st['longest_frames']} frames (intra period "
                                         f"{st['intra_period_frames']})"))
    bc = r.get("back_channel") or {}
    if bc.get("feedback") and any(bc["feedback"]["sent"].values()):
        sent = bc["feedback"]["sent"]
        rows.append(("back channel (decoder -> encoder)", f"{sent['resend']} resend, {sent['intra']} intra, "
                     f"{sent['setup']} setup requests, {bc['feedback']['bytes']} bytes; "
                     f"{bc.get('sessions_reopened') or 0} sessions reopened"))
    if "cpus" in r:
        c = r["cpus"]
        rows.append(("CPUs", "left to the scheduler (--no-pin)" if not c else
                     f"encoder frame loop {','.join(map(str, c['encoder_frame_loop']))} | its Zenoh threads, "
                     f"decoder, monitor {','.join(map(str, c['decoder']))}"))
    if r.get("pose_error_vs_truth"):
        e = r["pose_error_vs_truth"]
        rows.append(("pose RMS vs truth", "  ".join(f"{k} {v:.3g}{'deg' if k[0] == 'r' else ''}"
                                                    for k, v in e.items())))
    width = max(len(k) for k, _ in rows)
    lines = [title] if title else []
    lines += [f"  {k:<{width}}  {v}" for k, v in rows]
    lines.append(f"  targets (issues 6, 14, 15, 16; {'one frame' if r.get('bundle', 1) == 1 else str(r['bundle']) + ' frames'}"
                 " per message):")
    for name, (value, limit, met) in target_checks(r).items():
        lines.append(f"    {name:<28} {value:10.3f}   {limit:<8} {_check(met)}")
    return "\n".join(lines)
