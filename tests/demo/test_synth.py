"""Synthetic ground truth (demo/synthetic.py) and `python -m demo synth` (demo/synth_cli.py)."""
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from common.landmark_fit import AU_BOUNDS, fold_free
from common.param_file import load_track
from common.params import GLOBAL_NAMES, PAPER_AUS
from common.projection import FaceShape
from demo.synthetic import default_face, make_sequence
from encoder.landmarks import LandmarkDetector

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture(scope="module")
def detector():
    return LandmarkDetector()


@pytest.fixture(scope="module")
def face():
    return default_face()


def sequence(face, detector, **kw):
    args = dict(frames=10, size=128, fps=25.0, seed=0, motion="gentle")
    args.update(kw)
    return make_sequence(face, detector=detector, **args)


def test_same_seed_same_truth_bytes_different_seed_differs(face, detector):
    a, b, c = (sequence(face, detector, seed=s) for s in (3, 3, 4))
    assert a.truth.params.tobytes() == b.truth.params.tobytes()
    assert a.truth.vertices.tobytes() == b.truth.vertices.tobytes()
    assert not np.array_equal(a.truth.params, c.truth.params)
    assert np.array_equal(a.frames[4], b.frames[4]) and np.array_equal(a.frames[4], a.frames[4])
    for s in (a, b, c):
        s.close()


def test_truth_is_the_contract_layout_and_eq3(face, detector):
    seq = sequence(face, detector, frames=12)
    t = seq.truth
    assert t.names == list(GLOBAL_NAMES + PAPER_AUS)
    assert t.params.shape == (12, 12) and t.vertices.shape == (12, 113, 2)
    assert t.image_size == (128, 128) and t.fps == 25.0 and len(t.shape) == len(t.shape_names)
    shape = FaceShape(None, PAPER_AUS, t.shape_names, t.shape)
    for row, v in zip(t.params, t.vertices):
        np.testing.assert_array_equal(shape.project(row, 128, 128), v)
    np.testing.assert_array_equal(t.shape, seq.source.fit.sigma)
    assert seq.residual_px < 3.0
    seq.close()


def test_frames_show_the_face_on_black_where_the_truth_says(face, detector):
    seq = sequence(face, detector, frames=3, size=256)
    frame = seq.frames[1]
    assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8
    hull = cv2.convexHull(seq.truth.vertices[1].astype(np.float32)).astype(np.int32)
    inside = np.zeros((256, 256), np.uint8)
    cv2.fillConvexPoly(inside, hull, 1)
    grey = frame.mean(2)
    assert grey[inside > 0].mean() > 40
    assert grey[cv2.dilate(inside, np.ones((5, 5))) == 0].max() == 0     # black outside the face
    height = np.ptp(seq.truth.vertices[1][:, 1])
    assert 0.35 * 256 < height < 0.65 * 256                               # about half the image height
    assert np.abs(seq.truth.vertices[1].mean(0) - 128).max() < 30         # centred
    seq.close()


def test_gentle_motion_is_smooth_speech_like_and_never_folds(face, detector):
    seq = sequence(face, detector, frames=150, size=512)   # 6 s at 25 fps; no frame is rendered here
    p = seq.truth.params
    assert np.abs(p[:, :3]).max() <= 0.25 and np.abs(p[:, :3]).max() > 0.05
    assert np.abs(np.diff(p[:, :3], axis=0)).max() < 0.02                 # smooth
    jaw = p[:, 6 + PAPER_AUS.index("jaw_drop")]
    assert jaw.max() > 0.2 and (jaw < 0.02).sum() > 10                    # opens, and closes/pauses
    openings = np.sum((jaw[1:] > 0.1) & (jaw[:-1] <= 0.1))
    assert 6 <= openings <= 30                                            # syllables at a few Hz
    for k, name in enumerate(PAPER_AUS):
        lo, hi = AU_BOUNDS[name]
        assert lo <= p[:, 6 + k].min() and p[:, 6 + k].max() <= hi
    shape = FaceShape(None, PAPER_AUS, seq.truth.shape_names, seq.truth.shape)
    assert all(fold_free(shape.model_points(row[6:])) for row in p)


def test_fast_motion_turns_further_and_jumps_about_ten_pixels_a_frame(face, detector):
    seq = sequence(face, detector, frames=100, size=512, motion="fast", seed=2)
    p = seq.truth.params
    assert 0.25 < np.abs(p[:, :3]).max() <= 0.4
    step = np.linalg.norm(np.diff(p[:, 4:6], axis=0), axis=1) * 128       # pixels at 512 (f = 128)
    assert 7.0 < np.median(step) < 13.0
    v = seq.truth.vertices
    assert v.min() > 0 and v.max() < 512                                   # the face stays in the frame


def run_cli(*args):
    p = subprocess.run([sys.executable, "-m", "demo", "synth", *args], capture_output=True, text=True,
                       cwd=ROOT, timeout=300)
    return p.returncode, p.stdout, p.stderr


def test_cli_writes_a_lossless_video_and_deterministic_truth(tmp_path, face, detector):
    photo = tmp_path / "face.png"
    cv2.imwrite(str(photo), face[:, :, ::-1])
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        rc, so, se = run_cli("--face", str(photo), "--out", str(out), "--frames", "6", "--size", "128",
                             "--seed", "5", "--motion", "fast")
        assert rc == 0, se
        assert "residual" in so and len(so.strip().splitlines()) == 1
    assert (outs[0] / "truth.npz").read_bytes() == (outs[1] / "truth.npz").read_bytes()
    truth = load_track(outs[0] / "truth.npz")
    assert truth.params.shape == (6, 12) and truth.image_size == (128, 128)
    cap = cv2.VideoCapture(str(outs[0] / "video.avi"))
    decoded = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        decoded.append(frame[:, :, ::-1])
    cap.release()
    assert len(decoded) == 6
    seq = make_sequence(cv2.imread(str(photo))[:, :, ::-1], 6, 128, 25.0, 5, "fast", detector=detector)
    np.testing.assert_array_equal(seq.truth.params, truth.params)
    for i in (0, 5):
        np.testing.assert_array_equal(decoded[i], seq.frames[i])           # FFV1 is lossless
    seq.close()


@pytest.mark.parametrize("case", ["missing", "unreadable", "no_face", "unwritable", "bad_motion", "no_out"])
def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, face, case):
    photo = tmp_path / "face.png"
    cv2.imwrite(str(photo), face[:, :, ::-1])
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((200, 200, 3), 128, np.uint8))
    text = tmp_path / "notes.png"
    text.write_text("not an image\n")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    out = str(tmp_path / "out")
    args = {
        "missing": ["--face", str(tmp_path / "nope.png"), "--out", out],
        "unreadable": ["--face", str(text), "--out", out],
        "no_face": ["--face", str(blank), "--out", out],
        "unwritable": ["--face", str(photo), "--out", str(blocker / "sub")],
        "bad_motion": ["--face", str(photo), "--out", out, "--motion", "wild"],
        "no_out": ["--face", str(photo)],
    }[case]
    rc, so, se = run_cli(*args, "--frames", "2", "--size", "64")
    lines = [ln for ln in se.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "Traceback" not in se, se
    assert "error" in lines[0]
