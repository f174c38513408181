"""Benchmark of the AAM tracker against the paper: Table II accuracy on synthetic sequences (Sec. VIII) and the
AUs' accuracy against the truth (issue 15), Table I iterations with and without motion estimation and the
every-third-frame test (Sec. VII), speed (Sec. VI), U training time (App. A) and the real video
../shared/data/franck.mp4 against dlib's landmarks.

`run(quick, progress)` returns JSON-serialisable figures (progress: demo.benchmarks.progress, a step per
tracked sequence); `markdown(result)` prints them beside the paper's numbers.
"""
from __future__ import annotations

import os
import statistics
import time

import numpy as np

from common.params import GLOBAL_NAMES, FaceParams
from demo.benchmarks.progress import Steps
from encoder.tracker import AamTracker, InitialFit, TrackerConfig

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FRANCK = os.path.join(ROOT, "..", "shared", "data", "franck.mp4")

# The paper's figures
PAPER_TABLE2 = {"rx": (0.0789, 0.0651), "ry": (0.0706, 0.1446), "rz": (0.0433, 0.0213),
                "scale": (0.0942, 0.0578), "tx": (0.0142, 0.0232), "ty": (0.0186, 0.0127)}
PAPER_TABLE1 = {"without_me": (3.04, 2.38), "with_me": (2.21, 1.86)}
TARGETS = {"rotation_rad": 0.02, "scale": 0.02, "translation_px": 1.0, "ms_per_iteration": 0.25,
           "ms_per_frame": 1.5, "franck_nme": 0.05}


# ---- material -----------------------------------------------------------------------------------
def faces() -> list[tuple[str, np.ndarray]]:
    """Three different people: skimage's astronaut (Eileen Collins), matplotlib's Grace Hopper portrait and
    frame 0 of franck.mp4 (when the shared data is there)."""
    import cv2
    from demo.synthetic import default_face
    out = [("astronaut", default_face())]
    try:
        import matplotlib.cbook
        with matplotlib.cbook.get_sample_data("grace_hopper.jpg") as fh:
            data = np.frombuffer(fh.read(), np.uint8)
        out.append(("grace_hopper", cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)))
    except Exception:          # matplotlib's sample data is optional
        pass
    if os.path.exists(FRANCK):
        cap = cv2.VideoCapture(FRANCK)
        ok, frame = cap.read()
        cap.release()
        if ok:
            out.append(("franck_frame0", cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)))
    return out


def _initial(truth) -> InitialFit:
    return InitialFit(FaceParams.from_names(truth.names, truth.params[0]), tuple(truth.shape_names), truth.shape)


def track_sequence(frames, frame_size, fps, init=None, every=1, detector=None, **config):
    """Track `frames` (every `every`-th); returns (params (N, P), FrameResults, tracker)."""
    tracker = AamTracker(TrackerConfig(**config), frame_size, fps / every, init, detector=detector)
    results = []
    for i, frame in enumerate(frames):
        if i % every == 0:
            results.append(tracker.track(frame))
    tracker.finish()
    for k, final in zip(tracker.enrolment_indices, tracker.enrolment_results):
        final.iterations, final.ms, final.search = results[k].iterations, results[k].ms, results[k].search
        results[k] = final
    return np.array([r.params.vector() for r in results]), results, tracker


def encode_sequence(frames, frame_size, fps, init=None, align: bool = True):
    """The parameters `encoder.codec.Encoder` sends for `frames` (what a decoder draws: after the alignment to
    the texture, `align`, and the quantiser's noise gate), (N, P) with NaN rows where no face went out, their
    names, and the encoder's ms per frame (median). No scene: the face's parameters alone."""
    from encoder.codec import Encoder, EncoderConfig
    config = EncoderConfig(align=align, scene=False, appearance_in_background=False)
    with Encoder(tuple(frame_size), fps, config, init=init) as enc:
        reports = []
        for i, frame in enumerate(frames):
            reports += enc.process(frame, int(i * 1e9 / fps)).frames
        reports += enc.flush().frames
        info = enc.info
    est = np.full((len(frames), info.n_params), np.nan)
    for r in reports:
        if r.params is not None:
            est[r.source_index] = r.params
    ms = [r.coded_ms for r in reports]
    return est, list(GLOBAL_NAMES) + list(info.au_names), float(np.median(ms)) if ms else 0.0


def pose_errors(est: np.ndarray, truth: np.ndarray, height: int, skip_first: bool) -> dict:
    """Mean absolute errors of the global parameters; translation also in pixels (f = H/4)."""
    d = np.abs(est[:, :6] - truth[:, :6])
    if skip_first:
        d = d[1:]
    f = height / 4
    out = {n: float(d[:, i].mean()) for i, n in enumerate(("rx", "ry", "rz", "scale", "tx", "ty"))}
    out["tx_px"], out["ty_px"] = out["tx"] * f, out["ty"] * f
    out["max_rotation"] = float(d[:, :3].max())
    return out


def off_track(est: np.ndarray, truth: np.ndarray, height: int, rotation=0.1, pixels=5.0) -> int:
    """Frames visibly off track by the truth: a rotation off by more than `rotation` rad or the model
    displaced by more than `pixels`."""
    d = np.abs(est[:, :6] - truth[:, :6])
    return int(np.sum((d[:, :3].max(1) > rotation) | (np.hypot(d[:, 4], d[:, 5]) * height / 4 > pixels)))


def _after_enrolment(results, tracker):
    start = (max(tracker.enrolment_indices) + 1) if tracker.enrolment_indices else 0
    return [r for r in results[start:] if r.search is not None and not r.lost]


# ---- the measurements ---------------------------------------------------------------------------
def accuracy_and_iterations(quick: bool, steps: Steps | None = None) -> dict:
    """Table II protocol (gentle synthetic 512x512 sequences) from frame 0 of the truth and from automatic
    initialisation; Table I iterations with and without motion estimation; the every-third-frame test on
    fast motion. `steps` gets a step per tracked sequence."""
    from demo.synthetic import make_sequence
    steps = steps or Steps(None, 0)
    n = 60 if quick else 120
    out = {"frames": n, "faces": {}, "fast": {}}
    people = faces()
    gentle, fast = people[:2] if quick else people, people[:(1 if quick else 3)]
    steps.add(3 * len(gentle) + 2 * len(fast))
    for name, photo in gentle:
        seq = make_sequence(photo, frames=n, size=512, seed=0, motion="gentle")
        frames = list(seq.frames)
        seq.close()
        truth = seq.truth
        entry = {"landmark_residual_px": float(seq.residual_px)}
        for label, init, me in (("truth_me", _initial(truth), True), ("truth_no_me", _initial(truth), False),
                                ("auto_me", None, True)):
            est, results, tracker = track_sequence(frames, (512, 512), truth.fps, init, motion_estimation=me)
            after = _after_enrolment(results, tracker)
            entry[label] = {"errors": pose_errors(est, truth.params, 512, init is not None),
                            "lost": int(sum(r.lost for r in results)),
                            "iterations": float(np.mean([r.iterations for r in after])) if after else 0.0,
                            "ms_per_frame_median": float(np.median([r.ms for r in after])) if after else 0.0,
                            "training_s": float(tracker.training_seconds)}
            steps.step()
        out["faces"][name] = entry
    for name, photo in fast:
        seq = make_sequence(photo, frames=n * 3 // 2, size=512, seed=1, motion="fast")
        frames = list(seq.frames)
        seq.close()
        truth = seq.truth
        entry = {}
        for label, me in (("me", True), ("no_me", False)):
            est, results, _ = track_sequence(frames, (512, 512), truth.fps, _initial(truth), every=3,
                                             motion_estimation=me)
            entry[label] = {"lost": int(sum(r.lost for r in results)), "frames": len(results),
                            "recovered": int(sum(r.recovered for r in results)),
                            "off_track": off_track(est, truth.params[::3], 512),
                            "errors": pose_errors(est, truth.params[::3], 512, True),
                            "iterations": float(np.mean([r.iterations for r in results[1:]]))}
            steps.step()
        out["fast"][name] = entry
    return out


# Issue 15's targets for the automatic start on the synthetic protocol
AU_TARGETS = {"corr_min": 0.8, "corr_mean": 0.9, "mae": 0.05, "rotation_rad": 0.03}
AU_SEED = 2                # a gentle sequence whose first 10 s move every AU (brows and blinks included)
EYES_CLOSED = "eyes_closed"


def au_errors(est: np.ndarray, est_names, truth: np.ndarray, truth_names, skip_first: bool) -> dict:
    """Per tracked AU: correlation with the truth (None where the truth hardly moves: std < 0.01), mean
    absolute error and the truth's std; and the mean absolute rotation errors (rad)."""
    first = 1 if skip_first else 0
    truth_names = list(truth_names)
    out = {"aus": {}}
    for i, name in enumerate(est_names[6:]):
        if name not in truth_names:
            continue
        e, t = est[first:, 6 + i], truth[first:, truth_names.index(name)]
        moves = float(np.std(t)) >= 0.01 and float(np.std(e)) > 1e-9
        out["aus"][name] = {"corr": float(np.corrcoef(e, t)[0, 1]) if moves else None,
                            "mae": float(np.mean(np.abs(e - t))), "truth_std": float(np.std(t))}
    for k, name in enumerate(("rx", "ry", "rz")):
        out[name] = float(np.mean(np.abs(est[first:, k] - truth[first:, k])))
    corrs = [a["corr"] for a in out["aus"].values() if a["corr"] is not None]
    out["corr_mean"] = float(np.mean(corrs)) if corrs else None
    out["corr_min"] = float(np.min(corrs)) if corrs else None
    out["mae_max"] = float(max(a["mae"] for a in out["aus"].values())) if out["aus"] else None
    return out


def au_accuracy(quick: bool) -> dict:
    """Issue 15's evaluation: the tracked AUs and the pose against the truth, automatic start and truth start
    (frame 0), on gentle synthetic 512x512 sequences of the three faces (seed AU_SEED, with blinks; quick: two
    faces, 10 s; full: 20 s). Runs: the default tracker; the previous automatic enrolment (the model learnt
    at the window's landmark fits, unbounded search); the default set plus eyes_closed; and, from the automatic
    start, the parameters the encoder sends (`encode_sequence`: aligned to the texture, quantised), and the same
    without the alignment."""
    from common.params import PAPER_AUS
    from demo.synthetic import make_sequence
    n = 250 if quick else 500
    runs = (("auto", False, {}), ("truth", True, {}),
            ("auto, landmark-fit enrolment", False, {"bootstrap": False, "bounded": False}),
            ("auto + eyes_closed", False, {"au_names": PAPER_AUS + (EYES_CLOSED,)}),
            ("truth + eyes_closed", True, {"au_names": PAPER_AUS + (EYES_CLOSED,)}))
    out = {"frames": n, "seed": AU_SEED, "faces": {}}
    for name, photo in faces()[: (2 if quick else 3)]:
        seq = make_sequence(photo, frames=n, size=512, seed=AU_SEED, motion="gentle",
                            au_names=PAPER_AUS + (EYES_CLOSED,))
        frames = list(seq.frames)
        seq.close()
        truth = seq.truth
        entry = {}
        for label, from_truth, config in runs:
            est, results, tracker = track_sequence(frames, (512, 512), truth.fps,
                                                   _initial(truth) if from_truth else None, **config)
            after = _after_enrolment(results, tracker)
            entry[label] = au_errors(est, tracker.names, truth.params, truth.names, from_truth)
            entry[label].update(lost=int(sum(r.lost for r in results)),
                                ms_per_frame_median=float(np.median([r.ms for r in after])) if after else 0.0)
        for label, align in (("auto, sent by the encoder", True), ("auto, sent, not aligned", False)):
            est, names, ms = encode_sequence(frames, (512, 512), truth.fps, align=align)
            sent = np.isfinite(est).all(1)
            entry[label] = au_errors(est[sent], names, truth.params[sent], truth.names, False)
            entry[label].update(lost=int(len(frames) - sent.sum()), ms_per_frame_median=ms)
        out["faces"][name] = entry
    return out


def au_markdown(acc: dict) -> list[str]:
    """The AU evaluation's table (au_accuracy)."""
    aus = []
    for entry in acc["faces"].values():
        for run in entry.values():
            aus += [a for a in run["aus"] if a not in aus]
    t = AU_TARGETS
    lines = ["", f"AU accuracy (issue 15): correlation / mean absolute error of each tracked AU against the truth, "
             f"and rotation errors (rad), gentle synthetic 512x512 sequences of {acc['frames']} frames (seed "
             f"{acc['seed']}, with blinks). Targets for the automatic start: each correlation >= {t['corr_min']}, "
             f"their mean >= {t['corr_mean']}, MAE <= {t['mae']}, rx, ry <= {t['rotation_rad']}.", "",
             "| face | run | " + " | ".join(aus) + " | mean corr | rx | ry | rz | lost | ms/frame |",
             "|---|---|" + "---|" * (len(aus) + 6)]
    for face, entry in acc["faces"].items():
        for label, run in entry.items():
            cells = []
            for a in aus:
                if a not in run["aus"]:
                    cells.append("")
                    continue
                c = run["aus"][a]["corr"]
                cells.append(f"{'n/a' if c is None else f'{c:.2f}'} / {run['aus'][a]['mae']:.3f}")
            mean = run["corr_mean"]
            lines.append(f"| {face} | {label} | " + " | ".join(cells) + f" | {'' if mean is None else f'{mean:.3f}'} "
                         f"| {run['rx']:.3f} | {run['ry']:.3f} | {run['rz']:.3f} | {run['lost']} | "
                         f"{run['ms_per_frame_median']:.2f} |")
    lines.append("")
    lines.append("n/a: the truth hardly moves (std < 0.01). `auto, landmark-fit enrolment` is the automatic start "
                 "before issue 15 (model learnt at the window's landmark fits, unbounded search). `sent by the "
                 "encoder`: what `encoder send` transmits from the automatic start (encoder.texture_alignment, then "
                 "the quantiser and its noise gate; frames of the enrolment included; ms/frame: the encoder's "
                 "tracking and coding); `not aligned`: the same with `--no-align`.")
    return lines


def speed(quick: bool) -> dict:
    """`measure_speed` in a child process with single-threaded BLAS, as `encoder track` runs the tracker
    (its matrices are small; on a shared machine spinning BLAS threads distort the figures)."""
    import json
    import subprocess
    import sys
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    code = ("import json, sys; from demo.benchmarks.tracker import measure_speed; "
            f"print(json.dumps(measure_speed({bool(quick)})))")
    try:
        proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                              timeout=1800)
        out = json.loads(proc.stdout.strip().splitlines()[-1])
        out["blas_threads"] = 1
        return out
    except (subprocess.SubprocessError, ValueError, IndexError, OSError):
        out = measure_speed(quick)
        out["blas_threads"] = 0           # the parent's default
        return out


def measure_speed(quick: bool) -> dict:
    """ms per iteration and per frame (search + motion estimation + resampling; no decoding) on a gentle
    synthetic sequence, 10 RGB modes at 40x42 and 80x84 (and grey 40x42)."""
    from demo.synthetic import make_sequence
    seq = make_sequence(frames=60 if quick else 150, size=512, seed=4, motion="gentle")
    frames = list(seq.frames)
    seq.close()
    truth = seq.truth
    out = {}
    for label, cfg in (("40x42 rgb", {}), ("80x84 rgb", {"size": (80, 84)}), ("40x42 grey", {"colour": False})):
        runs = []
        for _ in range(1 if quick else 3):
            _, results, tracker = track_sequence(frames, (512, 512), truth.fps, _initial(truth), **cfg)
            after = _after_enrolment(results, tracker)
            per_iter = [r.search.seconds * 1e3 / max(1, r.search.iterations) for r in after]
            runs.append({"ms_per_frame": float(np.median([r.ms for r in after])),
                         "ms_per_frame_mean": float(np.mean([r.ms for r in after])),
                         "ms_per_iteration": float(np.median(per_iter)),
                         "ms_per_evaluation": float(np.median([r.search.seconds * 1e3 / r.search.evaluations
                                                               for r in after])),
                         "iterations": float(np.mean([r.iterations for r in after]))})
        out[label] = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
        out[label]["runs"] = len(runs)
    return out


def training(quick: bool) -> dict:
    """U training time (App. A, K = 40, h = 0.01, Np = 12) against the number of enrolment frames."""
    from common.projection import FaceShape
    from common.warp import normaliser
    from demo.synthetic import make_sequence
    from encoder.aam import ModelProjection, WorkingImage
    from encoder.texture_model import TextureModel, mirror_permutation
    from encoder.update_matrix import UpdateMatrix
    seq = make_sequence(frames=25, size=512, seed=5, motion="gentle")
    frames = list(seq.frames)
    seq.close()
    truth = seq.truth
    shape = FaceShape(None, truth.au_names, truth.shape_names, truth.shape)
    proj = ModelProjection(shape, (512, 512))
    norm = normaliser((40, 42))
    works = [WorkingImage.from_frame(f, 2) for f in frames]
    tex = np.stack([norm.vector(w.image, proj.vertices(p, w)) for w, p in zip(works, truth.params)])
    tm = TextureModel.train(tex, 10, mirror_permutation(norm))
    out = {}
    for n in ((1, 5) if quick else (1, 5, 10, 25)):
        times = []
        for _ in range(1 if quick else 3):
            um = UpdateMatrix.train(proj, norm, tm, works[:n], list(truth.params[:n]))
            times.append(um.seconds)
        out[str(n)] = {"seconds": statistics.median(times), "residual_images": um.n_residuals * 2}
    return out


def franck(quick: bool, step=lambda: None) -> dict:
    """The real video: automatic initialisation, every frame tracked, with and without motion estimation;
    lost frames, ms per frame (decoding excluded), iterations, mean residual, and the normalised mean error
    of the tracked Candide points against dlib's 68 landmarks on every 10th frame (inter-ocular distance,
    common.landmark_fit.normalised_mean_error). `step()` after each of the two runs (or both skipped)."""
    if not os.path.exists(FRANCK):
        step()
        step()
        return {"skipped": f"{FRANCK} not found"}
    import itertools
    from common.landmark_fit import candide_points, normalised_mean_error
    from encoder.landmarks import LandmarkDetector
    from encoder.sources import open_source
    limit = 400 if quick else None
    detector = LandmarkDetector()
    with open_source(FRANCK) as src:
        size, fps = src.size, src.fps
        t0 = time.perf_counter()
        frames = list(itertools.islice(src, limit))
        decode_ms = (time.perf_counter() - t0) / max(1, len(frames)) * 1e3
    checks = []
    for i in range(0, len(frames), 10):
        found = detector.detect(frames[i])
        if found:
            checks.append((i, found[0].points))
    out = {"frames": len(frames), "decode_ms_per_frame": decode_ms, "nme_frames": len(checks)}
    for label, me in (("me", True), ("no_me", False)):
        _, results, tracker = track_sequence(frames, size, fps, None, motion_estimation=me, detector=None)
        nme = [normalised_mean_error(candide_points(results[i].vertices), pts) for i, pts in checks]
        after = _after_enrolment(results, tracker)
        errors = [r.error for r in results if np.isfinite(r.error)]
        out[label] = {"lost": int(sum(r.lost for r in results)),
                      "recovered": int(sum(r.recovered for r in results)),
                      "ms_per_frame_median": float(np.median([r.ms for r in after])),
                      "ms_per_frame_mean": float(np.mean([r.ms for r in after])),
                      "iterations": float(np.mean([r.iterations for r in after])),
                      "mean_residual": float(np.mean(errors)), "threshold": float(tracker.threshold),
                      "nme_mean": float(np.mean(nme)), "nme_median": float(np.median(nme)),
                      "nme_p95": float(np.percentile(nme, 95)), "enrolment_s": float(tracker.training_seconds)}
        step()
    return out


def run(quick: bool = False, progress=None) -> dict:
    t0 = time.perf_counter()
    steps = Steps(progress, 5)          # AUs, speed, training, franck with and without ME; the synthetic ones add theirs
    result = {"quick": bool(quick), "synthetic": accuracy_and_iterations(quick, steps)}
    result["au_accuracy"] = au_accuracy(quick)
    steps.step()
    result["speed"] = speed(quick)
    steps.step()
    result["training"] = training(quick)
    steps.step()
    result["franck"] = franck(quick, steps.step)
    result["seconds"] = time.perf_counter() - t0
    return result


# ---- report -------------------------------------------------------------------------------------
def markdown(result: dict) -> str:
    syn = result["synthetic"]
    lines = ["### AAM tracker (Sec. IV-VIII, App. A)", "",
             f"Table II protocol: mean absolute error of the global parameters, gentle synthetic 512x512 "
             f"sequences of {syn['frames']} frames (rotations rad, translation px; paper: seq. 1 / seq. 2).", "",
             "| face | init | ME | rx | ry | rz | scale | tx px | ty px | lost | iterations/frame |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for face, entry in syn["faces"].items():
        for label, init, me in (("truth_me", "truth frame 0", "on"), ("truth_no_me", "truth frame 0", "off"),
                                ("auto_me", "automatic", "on")):
            e = entry[label]["errors"]
            lines.append(f"| {face} | {init} | {me} | {e['rx']:.4f} | {e['ry']:.4f} | {e['rz']:.4f} | "
                         f"{e['scale']:.4f} | {e['tx_px']:.2f} | {e['ty_px']:.2f} | {entry[label]['lost']} | "
                         f"{entry[label]['iterations']:.2f} |")
    p = PAPER_TABLE2
    lines.append(f"| paper (Table II) | manual | - | {p['rx'][0]} / {p['rx'][1]} | {p['ry'][0]} / {p['ry'][1]} | "
                 f"{p['rz'][0]} / {p['rz'][1]} | {p['scale'][0]} / {p['scale'][1]} | "
                 f"{p['tx'][0] / 0.007:.1f} / {p['tx'][1] / 0.007:.1f} | {p['ty'][0] / 0.007:.1f} / "
                 f"{p['ty'][1] / 0.007:.1f} | | |")
    lines.append(f"| target | | | <= {TARGETS['rotation_rad']} | <= {TARGETS['rotation_rad']} | "
                 f"<= {TARGETS['rotation_rad']} | <= {TARGETS['scale']} | <= {TARGETS['translation_px']} | "
                 f"<= {TARGETS['translation_px']} | | |")
    if "au_accuracy" in result:
        lines += au_markdown(result["au_accuracy"])
    lines += ["", "Table I: iterations per frame (after enrolment) without and with motion estimation:", "",
              "| sequence | without ME | with ME | improvement |", "|---|---|---|---|"]
    for face, entry in syn["faces"].items():
        a, b = entry["truth_no_me"]["iterations"], entry["truth_me"]["iterations"]
        lines.append(f"| {face} gentle, from truth | {a:.2f} | {b:.2f} | {a - b:.2f} |")
    for face, entry in syn["fast"].items():
        a, b = entry["no_me"]["iterations"], entry["me"]["iterations"]
        lines.append(f"| {face} fast, every 3rd frame, from truth | {a:.2f} | {b:.2f} | {a - b:.2f} |")
    fr = result["franck"]
    if "skipped" not in fr:
        a, b = fr["no_me"]["iterations"], fr["me"]["iterations"]
        lines.append(f"| franck.mp4 ({fr['frames']} frames), automatic | {a:.2f} | {b:.2f} | {a - b:.2f} |")
    t1 = PAPER_TABLE1
    lines.append(f"| paper seq. 1 / seq. 2 | {t1['without_me'][0]} / {t1['without_me'][1]} | "
                 f"{t1['with_me'][0]} / {t1['with_me'][1]} | 0.83 / 0.52 |")
    lines += ["", "Sec. VII robustness: fast synthetic motion, every third frame kept:", "",
              "| face | frames | lost with / without ME | off track (truth) with / without ME | "
              "re-detections with / without ME | mean rot. err (max) with ME | without ME | "
              "tx px with / without ME |",
              "|---|---|---|---|---|---|---|---|"]
    for face, entry in syn["fast"].items():
        e, n = entry["me"]["errors"], entry["no_me"]["errors"]
        lines.append(f"| {face} | {entry['me']['frames']} | {entry['me']['lost']} / {entry['no_me']['lost']} | "
                     f"{entry['me']['off_track']} / {entry['no_me']['off_track']} | "
                     f"{entry['me']['recovered']} / {entry['no_me']['recovered']} | "
                     f"{(e['rx'] + e['ry'] + e['rz']) / 3:.4f} ({e['max_rotation']:.3f}) | "
                     f"{(n['rx'] + n['ry'] + n['rz']) / 3:.4f} ({n['max_rotation']:.3f}) | "
                     f"{e['tx_px']:.2f} / {n['tx_px']:.2f} |")
    lines.append("| paper | | 0 with ME; \"a few times\" without | | | | | |")
    lines.append("")
    lines.append("Off track: a rotation error > 0.1 rad or a translation error > 5 px against the truth "
                 "(lost: the tracker's own flag). Re-detections: frames where the detector's fit replaced "
                 "the tracked one (e above the lost threshold, or a jump to suspect_ratio x its recent "
                 "median).")
    lines += ["", "Speed (Sec. VI; median over post-enrolment frames; decoding excluded; 10 modes; single-threaded "
              "BLAS as in `encoder track`):", "",
              "| normalised image | ms/iteration | ms/evaluation | ms/frame median (mean) | iterations | target |",
              "|---|---|---|---|---|---|"]
    for label, s in result["speed"].items():
        if not isinstance(s, dict):
            continue
        target = (f"<= {TARGETS['ms_per_iteration']} ms/it, <= {TARGETS['ms_per_frame']} ms/frame"
                  if label == "40x42 rgb" else "")
        lines.append(f"| {label} | {s['ms_per_iteration']:.3f} | {s['ms_per_evaluation']:.3f} | "
                     f"{s['ms_per_frame']:.2f} ({s['ms_per_frame_mean']:.2f}) | {s['iterations']:.2f} | {target} |")
    lines.append("| paper (500 MHz P-III) | ~7 ms (\"a few\") | | ~30 ms | < 10 | |")
    lines += ["", "U training time (App. A: K = 40, h = 0.01, Np = 12, 40x42 RGB):", "",
              "| enrolment frames | residual images (Eq. 16, x2 for +-) | seconds |", "|---|---|---|"]
    for n, t in result["training"].items():
        lines.append(f"| {n} | {t['residual_images']} | {t['seconds']:.3f} |")
    lines.append("| paper | 79 200 (330 images) | |")
    lines += ["", f"Real video ../shared/data/franck.mp4 (automatic initialisation, every frame; decoding "
              f"{fr.get('decode_ms_per_frame', 0):.2f} ms/frame excluded):", ""]
    if "skipped" in fr:
        lines.append(f"skipped: {fr['skipped']}")
    else:
        lines += ["| ME | frames | lost | recovered | ms/frame median (mean) | iterations | mean residual e | "
                  "NME vs dlib mean / median / p95 (every 10th frame) | target NME |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for label, me in (("me", "on"), ("no_me", "off")):
            f = fr[label]
            lines.append(f"| {me} | {fr['frames']} | {f['lost']} | {f['recovered']} | "
                         f"{f['ms_per_frame_median']:.2f} ({f['ms_per_frame_mean']:.2f}) | {f['iterations']:.2f} | "
                         f"{f['mean_residual']:.4f} | {f['nme_mean']:.4f} / {f['nme_median']:.4f} / "
                         f"{f['nme_p95']:.4f} ({fr['nme_frames']} frames) | <= {TARGETS['franck_nme']} |")
    lines += ["", f"{'Quick' if result['quick'] else 'Full'} run, {result['seconds']:.0f} s; timings on a "
              f"shared, contended machine."]
    return "\n".join(lines)


if __name__ == "__main__":
    import json
    import sys
    res = run(quick="--quick" in sys.argv[1:])
    print(markdown(res))
    if "--json" in sys.argv[1:]:
        print(json.dumps(res, indent=1))
