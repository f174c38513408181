"""A small synthetic clip for the encoder-decoder pair tests: a smooth parameter track in the contract layout
(`--params`) and a textured video to go with it (the texture and the analysis read it)."""
import cv2
import numpy as np

from common.param_file import ParamTrack
from common.params import GLOBAL_NAMES, PAPER_AUS
from common.projection import FaceShape

W, H = 160, 120


def make_track(path, n, fps=50.0, seed=0):
    """A smooth synthetic parameter track (head turns, jaw) in the contract layout."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fps
    p = np.zeros((n, 12))
    p[:, 0] = 0.1 * np.sin(0.9 * t + rng.uniform(0, 6))
    p[:, 1] = 0.2 * np.sin(1.3 * t + rng.uniform(0, 6))
    p[:, 4] = 0.05 * np.sin(0.4 * t)
    p[:, 6] = 0.5 + 0.5 * np.sin(4 * t)
    shape = FaceShape(au_names=PAPER_AUS)
    v = np.array([shape.project(x, W, H) for x in p])
    ParamTrack(list(GLOBAL_NAMES + PAPER_AUS), p, [], np.zeros(0), v, (W, H), fps).save(path)
    return p


def make_video(path, n, fps=50.0):
    """A small MJPG video of textured frames (the texture and the analysis read it)."""
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H))
    rng = np.random.default_rng(1)
    base = cv2.GaussianBlur(rng.integers(0, 255, (H, W, 3), dtype=np.uint8), (9, 9), 3)
    for i in range(n):
        w.write(np.roll(base, i, axis=1))
    w.release()


def count_video_frames(path) -> int:
    """How many frames OpenCV reads from the video at `path`."""
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n
