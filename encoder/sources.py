"""Frame sources for the encoder: a video file, a folder of images or a camera, as RGB uint8 frames.

Input edge of the tracker (Sec. V.B's "video sequences"); OpenCV's BGR is converted to RGB here and only here.
"""
from __future__ import annotations

import logging
import os
import queue
import re
import threading
import time
from collections.abc import Iterator

import cv2
import numpy as np

from common.errors import InputError

# FFmpeg's own log lines (e.g. "moov atom not found") would break the one-line error of a bad input; the
# variable is read when OpenCV first opens a video, so setting it here (unless the user did) is enough.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")
_CAMERA = re.compile(r"^camera:(\d+)$")


class SourceError(InputError):
    """A source that cannot be opened or read (missing file, not a video, no images, a size mismatch)."""


class FrameSource:
    """Iterates RGB uint8 (H, W, 3) frames. `fps`, `size` (W, H) and `frame_count` (None for cameras)
    are known as soon as the source is open; `close()` (or a `with` block) releases it."""

    fps: float
    size: tuple[int, int]
    frame_count: int | None
    name: str
    live = False          # a camera: frames come at the device's pace and must be taken when they come

    def __iter__(self) -> Iterator[np.ndarray]:
        raise NotImplementedError

    def timed(self) -> Iterator[tuple[np.ndarray, int]]:
        """(frame, capture time in time.time_ns()) pairs: for a file, when the frame was read."""
        for frame in self:
            yield frame, time.time_ns()

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _rgb(frame: np.ndarray) -> np.ndarray:
    if frame.ndim == 2:
        return cv2.cvtColor(frame, cv2.COLOR_GRAY2RGB)
    if frame.shape[2] == 4:
        return cv2.cvtColor(frame, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)


class VideoSource(FrameSource):
    """A video file (or a camera, when `capture` is an int) read with OpenCV."""

    def __init__(self, spec, name: str, is_camera: bool = False, default_fps: float = 25.0):
        self.name = name
        self._cap = cv2.VideoCapture(spec)
        if not self._cap.isOpened():
            raise SourceError(f"cannot open {'camera' if is_camera else 'video'} {name}")
        ok, first = self._cap.read()
        if not ok or first is None:
            self._cap.release()
            raise SourceError(f"cannot read a frame from {name}: not a readable video")
        self._first = first
        fps = self._cap.get(cv2.CAP_PROP_FPS)
        self.fps = float(fps) if fps and np.isfinite(fps) and 0 < fps < 1000 else default_fps
        self.size = (int(first.shape[1]), int(first.shape[0]))
        count = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.frame_count = None if is_camera else (count if count > 0 else None)

    def __iter__(self):
        if self._first is not None:
            first, self._first = self._first, None
            yield _rgb(first)
        while True:
            ok, frame = self._cap.read()
            if not ok or frame is None:
                return
            yield _rgb(frame)

    def close(self):
        self._cap.release()


class CameraSource(VideoSource):
    """A camera: a reader thread takes every frame when the device delivers it (stamping its capture time)
    into a queue, so a frame loop that stalls for a while (the tracker's enrolment) drops nothing; only a
    backlog of more than `max_backlog_s` seconds is dropped, oldest first, and counted."""

    live = True

    def __init__(self, index: int, name: str, fps: float = 25.0, max_backlog_s: float = 10.0):
        super().__init__(index, name, is_camera=True, default_fps=fps)
        self.dropped = 0
        self._queue: queue.Queue = queue.Queue()
        self._max = max(1, int(max_backlog_s * self.fps))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, name="camera", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        first, self._first = self._first, None
        self._queue.put((first, time.time_ns()))
        while not self._stop.is_set():
            ok, frame = self._cap.read()
            if not ok or frame is None:
                break
            self._queue.put((frame, time.time_ns()))
            if self._queue.qsize() > self._max:
                self._queue.get_nowait()
                self.dropped += 1
                if self.dropped in (1, 10) or self.dropped % 100 == 0:
                    logging.getLogger("encoder").warning("%s: %d frames dropped (the frame loop is %d s behind)",
                                                         self.name, self.dropped, self._max / self.fps)
        self._queue.put(None)

    def timed(self):
        while True:
            item = self._queue.get()
            if item is None:
                return
            yield _rgb(item[0]), item[1]

    def __iter__(self):
        return (frame for frame, _ in self.timed())

    def close(self):
        self._stop.set()
        self._thread.join(timeout=2.0)
        super().close()


class ImageFolderSource(FrameSource):
    """A folder of images, read in sorted file-name order (or one image file); every image must have the
    first one's size."""

    def __init__(self, folder: str, fps: float = 25.0):
        self.name = folder
        if os.path.isfile(folder):
            self._files = [folder]
        else:
            self._files = sorted(os.path.join(folder, f) for f in os.listdir(folder)
                                 if f.lower().endswith(IMAGE_EXTENSIONS))
        if not self._files:
            raise SourceError(f"no images ({', '.join(IMAGE_EXTENSIONS)}) in folder {folder}")
        first = self._read(self._files[0])
        self.size = (int(first.shape[1]), int(first.shape[0]))
        self.fps = float(fps)
        self.frame_count = len(self._files)

    @staticmethod
    def _read(path: str) -> np.ndarray:
        img = cv2.imread(path, cv2.IMREAD_COLOR)
        if img is None:
            raise SourceError(f"cannot read image {path}")
        return img

    def __iter__(self):
        for path in self._files:
            img = self._read(path)
            if (img.shape[1], img.shape[0]) != self.size:
                raise SourceError(f"{path} is {img.shape[1]}x{img.shape[0]}, the folder's first image "
                                 f"{self.size[0]}x{self.size[1]}")
            yield _rgb(img)


class ReadAhead:
    """The items of `items` (a source's `timed()`) read `depth` ahead in a thread of its own, so that a paced
    file's next frame is decoded while the frame loop waits for its time and reading it adds nothing to the
    frame's latency, as a camera's frames arrive decoded (the embedded default's lossless 512x512 frames take
    ~5 ms each to read here). `avoid_cpu`: the reader keeps off that CPU (the frame loop's own), where it would
    take time from the loop. What the reader raises is raised where the item would have come; `close()` stops
    the reader (call it before closing the source it reads)."""

    class _End:
        def __init__(self, error: BaseException | None = None):
            self.error = error

    def __init__(self, items, depth: int = 2, avoid_cpu: int | None = None):
        self._items = iter(items)
        self._avoid_cpu = avoid_cpu
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, int(depth)))
        self._stop = threading.Event()
        self._done = False
        self._thread = threading.Thread(target=self._read, name="read-ahead", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        if self._avoid_cpu is not None:       # off the frame loop's own CPU (encoder send --frame-cpu)
            try:
                others = os.sched_getaffinity(0) - {int(self._avoid_cpu)}
                if others:
                    os.sched_setaffinity(0, others)
            except (AttributeError, OSError):
                pass
        try:
            for item in self._items:
                if not self._offer(item):
                    return
        except BaseException as e:      # handed to the consumer, which raises it
            self._offer(self._End(e))
            return
        self._offer(self._End())

    def _offer(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                pass
        return False

    def __iter__(self):
        return self

    def __next__(self):
        if self._done:
            raise StopIteration
        item = self._queue.get()
        if isinstance(item, self._End):
            self._done = True
            if item.error is not None:
                raise item.error
            raise StopIteration
        return item

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)


def open_source(spec: str, fps: float | None = None) -> FrameSource:
    """Open `spec`: `camera:N`, a folder of images, or a video file. Raises SourceError when it cannot.
    `fps` overrides the rate of folders and cameras (files keep their own)."""
    spec = str(spec)
    m = _CAMERA.match(spec)
    if m:
        return CameraSource(int(m.group(1)), spec, fps=fps or 25.0)
    if os.path.isdir(spec):
        return ImageFolderSource(spec, fps or 25.0)
    if not os.path.exists(spec):
        raise SourceError(f"no such file or folder: {spec}")
    if not os.path.isfile(spec) or not os.access(spec, os.R_OK):
        raise SourceError(f"cannot read {spec}")
    if spec.lower().endswith(IMAGE_EXTENSIONS):
        return ImageFolderSource(spec, fps or 25.0)   # a single image: a one-frame sequence
    return VideoSource(spec, spec, default_fps=fps or 25.0)
