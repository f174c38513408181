"""Benchmark of the automatic initialisation (the paper fitted by hand, Sec. VIII): dlib face detection and
68 landmarks, the least-squares Candide fit (Eq. 3) - its speed and its landmark residual on real faces.

`run(quick, progress)` returns medians of several timed runs after a warm-up (progress:
demo.benchmarks.progress); `markdown(result)` formats them.
"""
from __future__ import annotations

import os

import numpy as np

from common.landmark_fit import fit_landmarks, fit_sequence
from encoder.landmarks import LandmarkDetector
from demo.benchmarks.progress import Steps
from demo.benchmarks.timing import median_ms

FRANCK = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "..", "shared", "data", "franck.mp4")
FIT_TARGET_MS = 5.0   # "a few ms" per frame, so tracking by detection can fit every frame


def _franck_frames(step: int, limit: int):
    import cv2
    if not os.path.exists(FRANCK):
        return []
    cap = cv2.VideoCapture(FRANCK)
    frames, i = [], 0
    while len(frames) < limit:
        ok, frame = cap.read()
        if not ok:
            break
        if i % step == 0:
            frames.append(np.ascontiguousarray(frame[:, :, ::-1]))
        i += 1
    cap.release()
    return frames


def run(quick: bool = False, progress=None) -> dict:
    from skimage import data

    runs = 3 if quick else 7
    every, limit = (100, 12) if quick else (40, 120)      # franck.mp4: every n-th frame, up to `limit`
    steps = Steps(progress, 1 + (limit + 1 if os.path.exists(FRANCK) else 0))   # the astronaut, franck's frames
    detector = LandmarkDetector()
    astronaut = data.astronaut()
    result: dict = {"runs": runs}
    face = detector.detect(astronaut)[0]
    h, w = astronaut.shape[:2]
    fit = fit_landmarks(face.points, w, h)
    result["astronaut"] = {"residual_px": fit.residual_px, "iterations": fit.iterations,
                           "detect_ms": median_ms(lambda: detector.detect(astronaut), 3, runs),
                           "landmarks_ms": median_ms(lambda: detector.landmarks(astronaut, face.box), 10, runs),
                           "fit_ms": median_ms(lambda: fit_landmarks(face.points, w, h), 10, runs),
                           "fit_fixed_sigma_ms": median_ms(
                               lambda: fit_landmarks(face.points, w, h, sigma=fit.sigma, init=fit.params), 10, runs)}
    steps.step()
    frames = _franck_frames(every, limit)
    if frames:
        fh, fw = frames[0].shape[:2]
        points = []
        for frame in frames:
            points += [f.points for f in detector.detect(frame)[:1]]
            steps.step()
        residuals = [fit_landmarks(p, fw, fh).residual_px for p in points]
        joint = fit_sequence(points[:10], fw, fh)
        result["franck"] = {"frames": len(frames), "faces": len(points),
                            "residual_px_median": float(np.median(residuals)),
                            "residual_px_max": float(np.max(residuals)),
                            "shared_sigma_residual_px_median": float(np.median([f.residual_px for f in joint])),
                            "detect_ms": median_ms(lambda: detector.detect(frames[0]), 3, runs),
                            "fit_sequence_10_ms": median_ms(lambda: fit_sequence(points[:10], fw, fh), 1, runs)}
        steps.step()
    return result


def markdown(result: dict) -> str:
    a = result["astronaut"]
    lines = ["### Automatic initialisation: dlib 68 landmarks and the Candide fit", "",
             "| measure | median | target |", "|---|---|---|",
             f"| dlib HOG detection, astronaut 512x512 | {a['detect_ms']:.1f} ms | |",
             f"| dlib 68 landmarks for a box | {a['landmarks_ms']:.2f} ms | |",
             f"| fit pose + 11 SUs + 6 AUs | {a['fit_ms']:.2f} ms | <= {FIT_TARGET_MS:.0f} ms |",
             f"| fit pose + 6 AUs, sigma fixed (re-initialisation) | {a['fit_fixed_sigma_ms']:.2f} ms | <= {FIT_TARGET_MS:.0f} ms |",
             f"| landmark residual, astronaut | {a['residual_px']:.2f} px | a few px |"]
    if "franck" in result:
        f = result["franck"]
        lines += [f"| dlib HOG detection, franck 360x288 | {f['detect_ms']:.1f} ms | |",
                  f"| landmark residual, franck ({f['faces']} of {f['frames']} frames) | {f['residual_px_median']:.2f} px "
                  f"(max {f['residual_px_max']:.2f}) | a few px |",
                  f"| same, one sigma over 10 frames (fit_sequence) | {f['shared_sigma_residual_px_median']:.2f} px | |",
                  f"| fit_sequence, 10 frames | {f['fit_sequence_10_ms']:.1f} ms | |"]
    else:
        lines.append("| franck | ../shared/data/franck.mp4 not found | |")
    lines += ["", f"Medians of {result['runs']} runs after a warm-up (2 shared cores: contended)."]
    return "\n".join(lines)


if __name__ == "__main__":
    import sys
    print(markdown(run(quick="--quick" in sys.argv[1:])))
