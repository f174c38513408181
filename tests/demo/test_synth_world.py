"""`python -m demo synth --scene NAME` (demo/synth_cli.py over demo/synthetic_world.py): the world in front of the
camera as files - video, the person's truth, the scene's flags - and its bad input."""
import os
import subprocess
import sys

import numpy as np
import pytest

from common.param_file import load_track
from pair_material import count_video_frames

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def synth(*args):
    return subprocess.run([sys.executable, "-m", "demo", "synth", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)


def test_scene_writes_video_truth_and_flags(tmp_path):
    done = synth("--scene", "occlusion", "--out", str(tmp_path), "--frames", "80", "--size", "256")
    assert done.returncode == 0, done.stderr
    truth = load_track(str(tmp_path / "truth.npz"))
    scene = np.load(tmp_path / "scene.npz")
    assert truth.params.shape[0] == 80 and tuple(truth.image_size) == (256, 256)
    assert str(scene["scene"]) == "occlusion" and scene["occluded"].sum() == 25 and scene["visible"].all()
    assert count_video_frames(tmp_path / "video.avi") == 80


def test_two_faces_scene_has_the_stranger(tmp_path):
    done = synth("--scene", "two-faces", "--out", str(tmp_path), "--frames", "50", "--size", "256")
    assert done.returncode == 0, done.stderr
    scene = np.load(tmp_path / "scene.npz")
    assert scene["stranger_params"].shape == (50, 12) and scene["stranger_vertices"].shape == (50, 113, 2)


@pytest.mark.parametrize("args, message", [
    (["--out", "OUT"], "--face IMAGE is needed"),
    (["--scene", "crowd", "--out", "OUT"], "invalid choice"),
    (["--scene", "absent", "--motion", "fast", "--out", "OUT"], "--motion does not go with --scene"),
    (["--scene", "absent", "--frames", "0", "--out", "OUT"], "--frames must be at least 1"),
])
def test_bad_scene_input_is_one_line_and_exit_2(tmp_path, args, message):
    done = synth(*[str(tmp_path) if a == "OUT" else a for a in args])
    assert done.returncode == 2 and message in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr
