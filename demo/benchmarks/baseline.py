"""Tracker comparison: per-frame dlib (tracking by detection, what a user would otherwise pick) against the
AAM tracker (Sec. IV-VII), on synthetic truth (Sec. VIII) beside the paper's Tables I and II.

Baselines, on every frame: dlib HOG detection + the 68-point predictor, then the pose either
- "dlib + solvePnP": cv2.solvePnP of the person's Candide shape at the rigid correspondence points (nose and
  eyes, iBUG 27-47) with a long-focal camera, converted to our weak-perspective parameters (`pnp_to_params`), or
- "dlib + landmark fit": common.landmark_fit.fit_landmarks (Eq. 3, pose + the paper's six AUs, the person's
  sigma), which is our weak-perspective model itself.
The AAM tracker is initialised from frame 0 of the truth (the paper's Table II protocol).
`run(quick, progress)`: progress (demo.benchmarks.progress) steps per face and tracker.
"""
from __future__ import annotations

import math
import os
import statistics
import time

import numpy as np

from demo.benchmarks.progress import Steps

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FRANCK = os.path.join(ROOT, "..", "shared", "data", "franck.mp4")

# Paper Table II (mean absolute error, sequence 1 / sequence 2, the paper's units: radians, scale, and
# translation in its own normalised image units) and Table I (iterations per frame).
PAPER_TABLE2 = {"rx": (0.0789, 0.0651), "ry": (0.0706, 0.1446), "rz": (0.0433, 0.0213),
                "scale": (0.0942, 0.0578), "tx": (0.0142, 0.0232), "ty": (0.0186, 0.0127)}
PAPER_TABLE1 = {"without_me": (3.04, 2.38), "with_me": (2.21, 1.86)}

RIGID_POINTS = tuple(range(27, 48))   # iBUG nose (27-35) and eyes (36-47): no AU moves them
PNP_FOCAL_FACTOR = 100.0              # camera focal length = 100 H px: practically the weak perspective rendered
FRANCK_TIMES_S = (0.0, 100.0)         # franck frames used as further faces (seconds into the video)
SIZE = 512


# ---- the perspective-n-point baseline -----------------------------------------------------------
def camera(width: int, height: int) -> np.ndarray:
    f = PNP_FOCAL_FACTOR * height
    return np.array([[f, 0, width / 2.0], [0, f, height / 2.0], [0, 0, 1]])


def euler_from_matrix(r: np.ndarray) -> tuple[float, float, float]:
    """rx, ry, rz with R = Rz(rz) Ry(ry) Rx(rx) (common.projection.rotation_matrix); |ry| < pi/2."""
    ry = math.atan2(-r[2, 0], math.hypot(r[2, 1], r[2, 2]))
    return math.atan2(r[2, 1], r[2, 2]), ry, math.atan2(r[1, 0], r[0, 0])


# OpenCV's camera frame (x right, y down, z into the scene) is ours (x right, y up, z towards the camera)
# turned half a turn about x.
FLIP = np.diag([1.0, -1.0, -1.0])


def pnp_to_params(rvec, tvec, width: int, height: int) -> np.ndarray:
    """An OpenCV pose (X_cam = R_cv X + t) of a model in our coordinates to our weak-perspective globals
    [rx, ry, rz, scale, tx, ty] (Eq. 3): R = FLIP R_cv; at the model origin's depth t_z the camera scales by
    F / t_z px per unit, ours by f (1 + scale) with f = H/4, so 1 + scale = F / (f t_z); u = W/2 + F (X + t_x)/t_z
    gives tx = t_x (1 + scale) and v = H/2 + F (-Y + t_y)/t_z gives ty = -t_y (1 + scale)."""
    import cv2
    r_cv, _ = cv2.Rodrigues(np.asarray(rvec, float))
    rx, ry, rz = euler_from_matrix(FLIP @ r_cv)
    t = np.asarray(tvec, float).ravel()
    k = camera(width, height)[0, 0] / ((height / 4.0) * t[2])
    return np.array([rx, ry, rz, k - 1.0, t[0] * k, -t[1] * k])


class PnpPose:
    """Pose from 68 landmarks by cv2.solvePnP (iterative LM, started from the previous frame's pose) of the
    person's neutral Candide shape at the rigid correspondence points."""

    def __init__(self, shape, width: int, height: int):
        from common.landmark_fit import candide_points
        self.model_points = candide_points(shape.standard)[list(RIGID_POINTS)]
        self.k = camera(width, height)
        self.width, self.height = width, height
        self._rvec = self._tvec = None

    def pose(self, points68) -> np.ndarray:
        import cv2
        image_points = np.ascontiguousarray(np.asarray(points68, float)[list(RIGID_POINTS)])
        if self._rvec is None:
            # a frontal start at the distance that gives the landmarks' spread: X_cam = FLIP X, t_z from size
            spread = np.ptp(image_points, axis=0).mean() / np.ptp(self.model_points[:, :2], axis=0).mean()
            rvec0, _ = cv2.Rodrigues(FLIP)
            centre = image_points.mean(0) - np.array([self.width / 2.0, self.height / 2.0])
            tz = self.k[0, 0] / spread
            self._rvec = rvec0.ravel().copy()
            self._tvec = np.array([centre[0] * tz / self.k[0, 0], centre[1] * tz / self.k[0, 0], tz])
        ok, rvec, tvec = cv2.solvePnP(self.model_points, image_points, self.k, None, self._rvec.copy(),
                                      self._tvec.copy(), useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            raise RuntimeError("solvePnP failed")
        self._rvec, self._tvec = rvec.ravel(), tvec.ravel()
        return pnp_to_params(rvec, tvec, self.width, self.height)


# ---- material -----------------------------------------------------------------------------------
def faces(quick: bool) -> list[tuple[str, np.ndarray]]:
    """The human faces we have: skimage's astronaut, matplotlib's Grace Hopper portrait (when its sample
    data is installed), and franck.mp4 at FRANCK_TIMES_S (when ../shared/data is present)."""
    import cv2
    from demo.synthetic import default_face
    out = [("astronaut", default_face())]
    if quick:
        return out
    try:
        import matplotlib.cbook
        with matplotlib.cbook.get_sample_data("grace_hopper.jpg") as fh:
            data = np.frombuffer(fh.read(), np.uint8)
        out.append(("grace_hopper", cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)))
    except Exception:
        pass
    if os.path.exists(FRANCK):
        cap = cv2.VideoCapture(FRANCK)
        fps = cap.get(cv2.CAP_PROP_FPS) or 24.0
        for t in FRANCK_TIMES_S:
            cap.set(cv2.CAP_PROP_POS_FRAMES, int(round(t * fps)))
            ok, frame = cap.read()
            if ok:
                out.append((f"franck_{t:g}s", cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)))
        cap.release()
    return out


def pose_errors(est: np.ndarray, truth: np.ndarray, height: int) -> dict:
    """Mean absolute errors of the globals over the rows given; translations also in pixels (f = H/4)."""
    signed = np.asarray(est)[:, :6] - np.asarray(truth)[:, :6]
    d = np.abs(signed)
    names = ("rx", "ry", "rz", "scale", "tx", "ty")
    out = {n: float(d[:, i].mean()) for i, n in enumerate(names)}
    out["tx_px"], out["ty_px"] = out["tx"] * height / 4.0, out["ty"] * height / 4.0
    out["bias"] = {n: float(signed[:, i].mean()) for i, n in enumerate(names)}   # constant offset part
    return out


# ---- the trackers -------------------------------------------------------------------------------
def track_by_detection(frames, truth, detector) -> dict:
    """dlib on every frame, pose by solvePnP and by our landmark fit; errors on the frames with a face."""
    from common.landmark_fit import fit_landmarks
    from common.params import FaceParams
    from common.projection import FaceShape
    h, w = frames[0].shape[:2]
    shape = FaceShape(None, truth.au_names, truth.shape_names, truth.shape)
    pnp = PnpPose(shape, w, h)
    init = FaceParams.from_names(truth.names, truth.params[0])
    rows = {"pnp": [], "fit": []}
    ms = {"detect": [], "pnp": [], "fit": []}
    found = []
    for i, frame in enumerate(frames):
        t0 = time.perf_counter()
        faces = detector.detect(frame)
        t1 = time.perf_counter()
        if not faces:
            continue
        points = faces[0].points
        rows["pnp"].append(pnp.pose(points))
        t2 = time.perf_counter()
        fit = fit_landmarks(points, w, h, truth.au_names, truth.shape_names, sigma=truth.shape, init=init)
        init = fit.params
        rows["fit"].append(fit.params.vector()[:6])
        t3 = time.perf_counter()
        ms["detect"].append((t1 - t0) * 1e3)
        ms["pnp"].append((t2 - t1) * 1e3)
        ms["fit"].append((t3 - t2) * 1e3)
        found.append(i)
    out = {"frames": len(frames), "no_face": len(frames) - len(found)}
    if not found:
        return out
    detect = statistics.median(ms["detect"])
    for key in ("pnp", "fit"):
        out[key] = {"errors": pose_errors(np.array(rows[key]), truth.params[found], h),
                    "ms_per_frame": detect + statistics.median(ms[key]), "pose_ms": statistics.median(ms[key])}
    out["detect_landmarks_ms"] = detect
    return out


def track_aam(frames, truth, quick: bool, motion_estimation: bool = True) -> dict:
    """The AAM tracker from frame 0 of the truth (Table II protocol); errors after frame 0, iterations and
    ms per frame after the enrolment window."""
    from common.params import FaceParams
    from encoder.tracker import AamTracker, InitialFit, TrackerConfig
    cfg = TrackerConfig(motion_estimation=motion_estimation)
    if quick:                               # a smaller enrolment keeps the quick run short
        cfg.max_enrol_frames, cfg.refine_rounds = 8, 0
    init = InitialFit(FaceParams.from_names(truth.names, truth.params[0]), tuple(truth.shape_names), truth.shape)
    h, w = frames[0].shape[:2]
    tracker = AamTracker(cfg, (w, h), truth.fps, init)
    results = [tracker.track(f) for f in frames]
    tracker.finish()
    for k, final in zip(tracker.enrolment_indices, tracker.enrolment_results):
        final.iterations, final.ms = results[k].iterations, results[k].ms
        results[k] = final
    est = np.array([r.params.vector() for r in results])
    start = max(tracker.enrolment_indices) + 1 if tracker.enrolment_indices else 1
    after = results[start:] or results[1:]
    return {"errors": pose_errors(est[1:], truth.params[1:], h), "lost": int(sum(r.lost for r in results)),
            "iterations": float(np.mean([r.iterations for r in after])),
            "ms_per_frame": float(np.median([r.ms for r in after])), "enrolment_frames": tracker.n_enrol,
            "training_s": float(tracker.training_seconds), "frames_timed": len(after)}


def run(quick: bool = False, progress=None) -> dict:
    from demo.synthetic import FaceNotFound, make_sequence
    from encoder.landmarks import LandmarkDetector
    n = 40 if quick else 120
    detector = LandmarkDetector()
    result: dict = {"frames": n, "size": SIZE, "quick": bool(quick), "faces": {}, "skipped": {},
                    "pnp_focal_px": PNP_FOCAL_FACTOR * SIZE, "rigid_points": [RIGID_POINTS[0], RIGID_POINTS[-1]]}
    try:
        import encoder.tracker  # noqa: F401
        aam_error = None
    except Exception as exc:
        aam_error = f"encoder.tracker not importable: {type(exc).__name__}: {exc}"
    people = faces(quick)
    per_face = 2 if quick else 3         # the sequence and dlib on it, the AAM (and the AAM without ME)
    steps = Steps(progress, per_face * len(people))
    for name, photo in people:
        try:
            seq = make_sequence(photo, frames=n, size=SIZE, seed=0, motion="gentle", detector=detector)
        except FaceNotFound:
            result["skipped"][name] = "no face found in the photo"
            steps.step(per_face)
            continue
        frames = list(seq.frames)
        seq.close()
        entry = track_by_detection(frames, seq.truth, detector)
        steps.step()
        if aam_error is None:
            try:
                entry["aam"] = track_aam(frames, seq.truth, quick, True)
                steps.step()
                if not quick:
                    entry["aam_no_me"] = track_aam(frames, seq.truth, quick, False)
                    steps.step()
            except Exception as exc:          # the tracker is still being finished: report it, go on
                entry["aam_error"] = f"{type(exc).__name__}: {' '.join(str(exc).split())[:300]}"
        else:
            entry["aam_error"] = aam_error
        result["faces"][name] = entry
    return result


# ---- report -------------------------------------------------------------------------------------
def markdown(result: dict) -> str:
    lines = ["### Tracker comparison: per-frame dlib (tracking by detection) against the AAM", "",
             f"Gentle synthetic {result['size']}x{result['size']} sequences of {result['frames']} frames "
             f"(demo.synthetic, seed 0) of: {', '.join(result['faces']) or 'none'}"
             + (f"; skipped {result['skipped']}" if result["skipped"] else "") + ". Mean absolute error "
             "(rotations rad, scale, translation px); ms per frame median (video decoding excluded).", "",
             "| face | tracker | rx | ry | rz | scale | tx px | ty px | ms/frame | iterations/frame | lost/no face |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]

    def row(face, label, e, ms, iters="", lost=""):
        return (f"| {face} | {label} | {e['rx']:.4f} | {e['ry']:.4f} | {e['rz']:.4f} | {e['scale']:.4f} | "
                f"{e['tx_px']:.2f} | {e['ty_px']:.2f} | {ms:.1f} | {iters} | {lost} |")

    for face, entry in result["faces"].items():
        if "pnp" in entry:
            lines.append(row(face, "dlib + solvePnP", entry["pnp"]["errors"], entry["pnp"]["ms_per_frame"],
                             lost=entry["no_face"]))
            lines.append(row(face, "dlib + landmark fit", entry["fit"]["errors"], entry["fit"]["ms_per_frame"],
                             lost=entry["no_face"]))
        else:
            lines.append(f"| {face} | dlib | no face in any frame | | | | | | | | {entry['no_face']} |")
        for key, label in (("aam", "AAM (ME on)"), ("aam_no_me", "AAM (ME off)")):
            if key in entry:
                a = entry[key]
                lines.append(row(face, label, a["errors"], a["ms_per_frame"], f"{a['iterations']:.2f}", a["lost"]))
        if "aam_error" in entry:
            lines.append(f"| {face} | AAM | pending: {entry['aam_error']} | | | | | | | | |")
    p, t = PAPER_TABLE2, PAPER_TABLE1
    lines.append(f"| paper Table II (seq. 1 / 2) | AAM, manual init | {p['rx'][0]} / {p['rx'][1]} | "
                 f"{p['ry'][0]} / {p['ry'][1]} | {p['rz'][0]} / {p['rz'][1]} | {p['scale'][0]} / {p['scale'][1]} | "
                 f"{p['tx'][0]} / {p['tx'][1]} (paper units) | {p['ty'][0]} / {p['ty'][1]} (paper units) | "
                 f"~30 (500 MHz P-III) | Table I: {t['with_me'][0]} / {t['with_me'][1]} with ME, "
                 f"{t['without_me'][0]} / {t['without_me'][1]} without | |")
    lines += ["", f"solvePnP: cv2.SOLVEPNP_ITERATIVE from the previous pose, the person's neutral Candide shape "
              f"(truth sigma, AUs 0) at the iBUG points {result['rigid_points'][0]}-{result['rigid_points'][1]} "
              f"(nose, eyes), camera focal length {result['pnp_focal_px']:.0f} px (near the weak perspective the "
              "frames were rendered with); its pose is converted to ours with R = FLIP R_cv (FLIP = diag(1, -1, -1)), "
              "R = Rz Ry Rx, 1 + scale = F / (f t_z), tx = t_x (1 + scale), ty = -t_y (1 + scale). The landmark fit "
              "holds the truth sigma and fits pose + the paper's six AUs. Both get the same shape the AAM gets. "
              "AAM: initialised from frame 0 of the truth; errors over frames 1..N, ms and iterations after "
              "its enrolment window" + (" (quick: 8 enrolment frames, no refinement)" if result["quick"] else "")
              + ". Timings on a shared, contended 2-core machine."]
    return "\n".join(lines)


if __name__ == "__main__":
    import sys
    print(markdown(run(quick="--quick" in sys.argv[1:])))
