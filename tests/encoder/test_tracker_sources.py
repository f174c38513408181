"""Frame sources: image folders in sorted order, video files through OpenCV, RGB out, clear errors."""
import os

import cv2
import numpy as np
import pytest

from common.cli import InputError
from encoder.sources import ReadAhead, open_source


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


def test_read_ahead_gives_a_sources_items_in_order_and_its_error_where_it_happened(tmp_path):
    """ReadAhead (the paced send's reader thread): every frame of a folder in order, with its time; a later
    image of the wrong size raises its SourceError after the frames before it, as reading it directly does."""
    for i in range(6):
        cv2.imwrite(str(tmp_path / f"{i:02d}.png"), np.full((20, 30, 3), 10 * i, np.uint8))
    cv2.imwrite(str(tmp_path / "99.png"), np.zeros((21, 30, 3), np.uint8))     # the odd one out, last
    src = open_source(str(tmp_path))
    ahead = ReadAhead(src.timed(), depth=2)
    got = []
    with pytest.raises(InputError, match="99.png is 30x21"):
        for frame, t_ns in ahead:
            got.append((int(frame[0, 0, 0]), t_ns))
    assert [v for v, _ in got] == [0, 10, 20, 30, 40, 50]
    assert all(isinstance(t, int) and t > 0 for _, t in got)
    with pytest.raises(StopIteration):
        next(ahead)                        # once ended (here by the error), it stays ended
    ahead.close()


def test_read_ahead_close_stops_a_reader_waiting_on_a_full_queue():
    """A consumer that stops early (--frames, Ctrl-C): close() ends the reader, which was blocked on its full
    queue, before the source it reads is closed."""
    pulled = []

    def endless():
        while True:
            pulled.append(len(pulled))
            yield pulled[-1]

    ahead = ReadAhead(endless(), depth=2)
    assert [next(ahead) for _ in range(3)] == [0, 1, 2]
    ahead.close()
    assert not ahead._thread.is_alive()
    assert len(pulled) <= 3 + 2 + 1        # what was taken, the queue's depth and the one it held


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two CPUs to keep one free")
def test_read_ahead_keeps_off_the_frame_loops_cpu():
    """With avoid_cpu (encoder send --frame-cpu N), the reader runs on the other CPUs: the source is read in
    the reader's thread, so what it sees of its own placement is the reader's."""
    cpu = min(os.sched_getaffinity(0))

    def placements():
        while True:
            yield os.sched_getaffinity(0)

    ahead = ReadAhead(placements(), depth=1, avoid_cpu=cpu)
    try:
        seen = next(ahead)
    finally:
        ahead.close()
    assert cpu not in seen and seen and seen <= os.sched_getaffinity(0)
