"""Frame sources: image folders in sorted order, video files through OpenCV, RGB out, clear errors."""
import cv2
import numpy as np
import pytest

from common.cli import InputError
from encoder.sources import open_source


def test_image_folder_is_sorted_rgb(tmp_path):
    for i, name in enumerate(["b.png", "a.png", "c.jpg"]):
        img = np.zeros((40, 50, 3), np.uint8)
        img[:, :, 2] = 200                 # BGR red
        img[0, 0, 0] = 10 * i
        cv2.imwrite(str(tmp_path / name), img)
    (tmp_path / "notes.txt").write_text("ignored")
    src = open_source(str(tmp_path), fps=12)
    assert src.size == (50, 40) and src.frame_count == 3 and src.fps == 12
    frames = list(src)
    assert [int(f[0, 0, 2]) for f in frames[:2]] == [10, 0]   # a.png (i=1) first, then b.png (i=0)
    assert frames[0][5, 5, 0] == 200 and frames[0][5, 5, 2] == 0   # red in RGB


def test_video_file(tmp_path):
    path = str(tmp_path / "v.avi")
    out = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 15, (64, 48))
    for i in range(5):
        out.write(np.full((48, 64, 3), 40 * i, np.uint8))
    out.release()
    with open_source(path) as src:
        assert src.size == (64, 48) and src.fps == pytest.approx(15) and src.frame_count == 5
        frames = list(src)
    assert len(frames) == 5 and frames[0].shape == (48, 64, 3) and frames[0].dtype == np.uint8


def test_errors(tmp_path):
    with pytest.raises(InputError, match="no such"):
        open_source(str(tmp_path / "missing.mp4"))
    (tmp_path / "x.mp4").write_bytes(b"\0" * 100)
    with pytest.raises(InputError):
        open_source(str(tmp_path / "x.mp4"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no images"):
        open_source(str(tmp_path / "empty"))
