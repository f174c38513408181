"""Where decoded frames go: a video file (the path's extension picks the codec) and/or a folder of PNGs,
written on a background thread so the receive-decode-render path never waits for the disk (no paper section).

`.mp4/.m4v/.mov` -> OpenCV VideoWriter, mp4v; `.avi` -> OpenCV, MJPG; `.mkv` -> PyAV, libx264 (yuv420p).
Frames in are RGB uint8 (H, W, 3); the conversion to OpenCV's BGR happens here, at the output edge.
"""
from __future__ import annotations

import os
import queue
import threading

import cv2
import numpy as np

from common.cli import InputError

OPENCV_CODECS = {".mp4": "mp4v", ".m4v": "mp4v", ".mov": "mp4v", ".avi": "MJPG"}
PYAV_CODECS = {".mkv": "libx264"}
VIDEO_EXTENSIONS = tuple(OPENCV_CODECS) + tuple(PYAV_CODECS)


def check_video_path(path: str) -> None:
    """Raise InputError now (before any network work) if `path` cannot become a video."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in VIDEO_EXTENSIONS:
        raise InputError(f"cannot write video {path}: the extension must be one of {', '.join(VIDEO_EXTENSIONS)}")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder) or not os.access(folder, os.W_OK):
        raise InputError(f"cannot write video {path}: {folder} is not a writable folder")


class _OpenCvVideo:
    def __init__(self, path, fps, size, fourcc):
        self._w = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*fourcc), float(fps), tuple(size))
        if not self._w.isOpened():
            raise InputError(f"cannot write video {path} with OpenCV ({fourcc})")

    def write(self, rgb):
        self._w.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))

    def close(self):
        self._w.release()


class _PyAvVideo:
    def __init__(self, path, fps, size, codec):
        import av
        from fractions import Fraction
        try:
            self._c = av.open(path, "w")
        except Exception as e:
            raise InputError(f"cannot write video {path}: {e}") from None
        self._s = self._c.add_stream(codec, rate=Fraction(round(fps * 1000), 1000))
        self._s.width, self._s.height = (size[0] + 1) // 2 * 2, (size[1] + 1) // 2 * 2
        self._s.pix_fmt = "yuv420p"
        self._av = av

    def write(self, rgb):
        h, w = self._s.height, self._s.width
        if rgb.shape[:2] != (h, w):
            rgb = np.pad(rgb, ((0, h - rgb.shape[0]), (0, w - rgb.shape[1]), (0, 0)), mode="edge")
        for packet in self._s.encode(self._av.VideoFrame.from_ndarray(rgb, format="rgb24")):
            self._c.mux(packet)

    def close(self):
        for packet in self._s.encode():
            self._c.mux(packet)
        self._c.close()


class FrameSink:
    """Writes RGB frames to a video (`video` path, or None), numbered PNGs (`frames_dir`, or None) and/or one
    raw file (`raw`: the frames' RGB bytes one after the other, lossless and cheap; or None) on a
    writer thread; `write(frame)` only queues. The video is opened on the first frame (its size decides).
    `close()` drains the queue and finalises the files. `fps` is the session's frame rate."""

    def __init__(self, video: str | None = None, frames_dir: str | None = None, fps: float = 25.0,
                 raw: str | None = None):
        if video:
            check_video_path(video)
        if frames_dir:
            try:
                os.makedirs(frames_dir, exist_ok=True)
            except OSError as e:
                raise InputError(f"cannot create frames folder {frames_dir}: {e.strerror}") from None
        self.video, self.frames_dir, self.fps = video, frames_dir, float(fps)
        self.raw = None
        if raw:
            try:
                self.raw = open(raw, "wb")
            except OSError as e:
                raise InputError(f"cannot write raw frames to {raw}: {e.strerror}") from None
        self.written = 0
        self.error: str | None = None
        self._writer = None
        self._q: queue.Queue = queue.Queue(maxsize=256)
        self._thread = threading.Thread(target=self._run, name="frame-sink", daemon=True)
        self._thread.start()

    @property
    def active(self) -> bool:
        return bool(self.video or self.frames_dir or self.raw)

    def write(self, frame: np.ndarray) -> None:
        if self.active and self.error is None:
            self._q.put(frame)

    def _open(self, frame):
        ext = os.path.splitext(self.video)[1].lower()
        size = (frame.shape[1], frame.shape[0])
        if ext in PYAV_CODECS:
            return _PyAvVideo(self.video, self.fps, size, PYAV_CODECS[ext])
        return _OpenCvVideo(self.video, self.fps, size, OPENCV_CODECS[ext])

    def _run(self):
        while True:
            frame = self._q.get()
            if frame is None:
                return
            try:
                if self.video:
                    if self._writer is None:
                        self._writer = self._open(frame)
                    self._writer.write(frame)
                if self.raw is not None:
                    self.raw.write(np.ascontiguousarray(frame, np.uint8).data)
                if self.frames_dir:
                    path = os.path.join(self.frames_dir, f"frame_{self.written:06d}.png")
                    if not cv2.imwrite(path, cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)):
                        raise InputError(f"cannot write {path}")
                self.written += 1
            except Exception as e:   # keep decoding; report once at close
                self.error = str(e)
                return

    def close(self) -> None:
        if self._thread.is_alive():
            self._q.put(None)
            self._thread.join()
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self.raw is not None:
            self.raw.close()
            self.raw = None
