"""`python -m encoder track`: bad input is one line on stderr and exit 2; a real run writes the contract file."""
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from common.param_file import load_track

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def track(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "encoder", "track", *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def one_line_error(proc):
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0] and "Traceback" not in proc.stderr, proc.stderr
    return lines[0]


def test_missing_input(tmp_path):
    line = one_line_error(track(tmp_path / "nope.avi", "--out", tmp_path / "p.npz"))
    assert "nope.avi" in line


def test_unreadable_video(tmp_path):
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(b"not a video at all" * 100)
    one_line_error(track(bad, "--out", tmp_path / "p.npz"))


def test_no_face_in_the_input(tmp_path):
    folder = tmp_path / "blank"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"{i:03d}.png"), np.full((120, 160, 3), 90, np.uint8))
    line = one_line_error(track(folder, "--out", tmp_path / "p.npz", "--quiet"))
    assert "no face" in line


def test_bad_init_file_and_unwritable_output(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "0.png"), np.zeros((64, 64, 3), np.uint8))
    (tmp_path / "truth.npz").write_bytes(b"garbage")
    one_line_error(track(folder, "--out", tmp_path / "p.npz", "--init-from", tmp_path / "truth.npz"))
    one_line_error(track(folder, "--out", tmp_path / "no" / "such" / "dir" / "p.npz"))
    one_line_error(track(folder, "--out", tmp_path / "p.npz", "--size", "33x33"))
    one_line_error(track(folder, "--out", tmp_path / "p.npz", "--aus", "jaw_drop,not_an_au"))


@pytest.mark.slow
def test_tracks_a_synthetic_video_from_its_truth(tmp_path):
    from demo.synthetic import make_sequence
    seq = make_sequence(frames=30, size=256, seed=2)
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(seq.frames):
        cv2.imwrite(str(folder / f"{i:04d}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    seq.close()
    seq.truth.save(tmp_path / "truth.npz")
    proc = track(folder, "--out", tmp_path / "p.npz", "--init-from", tmp_path / "truth.npz", "--every", 2)
    assert proc.returncode == 0, proc.stderr
    est = load_track(tmp_path / "p.npz")
    assert len(est) == 15 and est.names == seq.truth.names and est.image_size == (256, 256)
    assert est.shape_names == seq.truth.shape_names and np.allclose(est.shape, seq.truth.shape)
    for key in ("iterations", "error", "lost", "ms"):
        assert est.tracker[key].shape == (15,)
    assert not est.tracker["lost"].any()
    err = np.abs(est.params[:, :6] - seq.truth.params[::2, :6])
    assert err[:, :3].mean() < 0.03 and (err[:, 4:6] * 64).mean() < 1.5


def test_the_tracked_action_units_are_chosen_on_the_command_line():
    """`--aus` (encoder track and encoder send): Candide-3's AU names, in order; unknown, repeated or no names
    are one-line input errors."""
    from common.errors import InputError
    from encoder.send_cli import build_parser, make_encoder
    from common.params import PAPER_AUS
    from encoder.tracker_config import parse_aus

    assert parse_aus("jaw_drop, eyes_closed") == ("jaw_drop", "eyes_closed")
    for bad, why in (("jaw_drop,smile", "unknown AU 'smile'"), ("jaw_drop,jaw_drop", "twice"), (" , ", "no AU")):
        with pytest.raises(InputError, match=why):
            parse_aus(bad)

    class Source:
        size, fps, live = (64, 48), 25.0, False
    args = build_parser().parse_args(["x.mp4", "--session", "s", "--listen", "tcp/127.0.0.1:1",
                                      "--aus", "jaw_drop,eyes_closed", "--no-analysis", "--scene-motion"])
    encoder = make_encoder(args, Source(), None)
    try:
        assert encoder.config.tracker.au_names == ("jaw_drop", "eyes_closed") and encoder.config.scene_motion
    finally:
        encoder.close()
    default = make_encoder(build_parser().parse_args(["x.mp4", "--session", "s", "--listen", "tcp/127.0.0.1:1",
                                                      "--no-analysis"]), Source(), None)
    try:                                         # by default the paper's six and eye closure (issue 15 item 2)
        assert default.config.tracker.au_names == PAPER_AUS + ("eyes_closed",)
        assert default.config.intra_period == 250     # 10 s of frames: decoders ask for intra frames sooner
    finally:
        default.close()
    given = make_encoder(build_parser().parse_args(["x.mp4", "--session", "s", "--listen", "tcp/127.0.0.1:1",
                                                    "--no-analysis", "--intra-period", "12"]), Source(), None)
    try:
        assert given.config.intra_period == 12
    finally:
        given.close()
    for datagram in (False, True):                   # a datagram link's stats announce the setup (protocol README)
        encoder = make_encoder(args, Source(), None, datagram)
        try:
            assert encoder.config.announce_setup == datagram
        finally:
            encoder.close()


def test_encoder_send_takes_a_step_scale_within_its_range():
    """`encoder send --step-scale X`, `--picture-codec` and `--no-align`: into the encoder's config (aligned by
    default); a step scale outside 0.1..10 is a one-line input error."""
    from common.errors import InputError
    from encoder.send_cli import build_parser, check_args, make_encoder

    class Source:
        size, fps, live = (64, 48), 25.0, False
    base = ["x.mp4", "--session", "s", "--listen", "tcp/127.0.0.1:1", "--no-analysis"]
    args = build_parser().parse_args(base + ["--step-scale", "2.5", "--picture-codec", "webp"])
    check_args(args)
    encoder = make_encoder(args, Source(), None)
    try:
        assert encoder.config.step_scale == 2.5 and encoder.config.picture_codec == "webp"
        assert encoder.config.align
    finally:
        encoder.close()
    encoder = make_encoder(build_parser().parse_args(base + ["--no-align"]), Source(), None)
    try:
        assert not encoder.config.align
    finally:
        encoder.close()
    for bad in ("0", "11", "nan"):
        with pytest.raises(InputError, match="--step-scale"):
            check_args(build_parser().parse_args(base + ["--step-scale", bad]))
