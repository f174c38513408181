"""The decoder's outputs: videos (the extension picks OpenCV mp4v/MJPG or PyAV H.264) and PNG folders."""
import cv2
import numpy as np
import pytest

from common.cli import InputError
from decoder.sink import FrameSink, check_video_path


def frames(n=12, w=64, h=48):
    for i in range(n):
        f = np.zeros((h, w, 3), np.uint8)
        f[:, :, 0] = 20 * i % 255
        f[h // 4:h // 2, w // 4:w // 2] = (255, 255, 255)
        yield f


@pytest.mark.parametrize("ext", [".mp4", ".avi", ".mkv"])
def test_videos_have_every_frame(tmp_path, ext):
    path = str(tmp_path / f"out{ext}")
    sink = FrameSink(path, None, fps=25.0)
    for f in frames():
        sink.write(f)
    sink.close()
    assert sink.error is None and sink.written == 12
    cap = cv2.VideoCapture(path)
    n = 0
    while True:
        ok, f = cap.read()
        if not ok:
            break
        assert f.shape == (48, 64, 3)
        n += 1
    assert n == 12


def test_png_frames_are_lossless_rgb(tmp_path):
    sink = FrameSink(None, str(tmp_path / "png"), fps=25.0)
    src = list(frames(3))
    for f in src:
        sink.write(f)
    sink.close()
    files = sorted((tmp_path / "png").glob("*.png"))
    assert [p.name for p in files] == ["frame_000000.png", "frame_000001.png", "frame_000002.png"]
    back = cv2.cvtColor(cv2.imread(str(files[1])), cv2.COLOR_BGR2RGB)
    assert np.array_equal(back, src[1])


def test_bad_paths_are_input_errors(tmp_path):
    with pytest.raises(InputError, match="extension"):
        check_video_path(str(tmp_path / "x.gif"))
    with pytest.raises(InputError, match="not a writable folder"):
        check_video_path(str(tmp_path / "missing" / "x.mp4"))
    (tmp_path / "file").write_text("")
    with pytest.raises(InputError, match="frames folder"):
        FrameSink(None, str(tmp_path / "file" / "png"))
