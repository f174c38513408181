"""Where decoded frames go: a video file (the path's extension picks the codec) and/or a folder of PNGs,
written on a background thread so the receive-decode-render path never waits for the disk (no paper section).

Videos are written with PyAV:
- `.mp4`, `.m4v`, `.mov` -> H.264 (libx264, yuv420p, CRF 20; an odd width or height is padded to even by
  repeating the last column/row; `+faststart`, the index before the data): plays in browsers and players.
- `.avi`, `.mkv` -> FFV1 (pix_fmt bgr0, FFV1's RGB mode): lossless, every frame reads back bit-exact.
PNG frames (`frames_dir`, through OpenCV) and the raw file are lossless too. Frames in are RGB uint8 (H, W, 3).
"""
from __future__ import annotations

import os
import queue
import threading
from dataclasses import dataclass
from fractions import Fraction

import cv2
import numpy as np

from common.errors import InputError


class SinkError(InputError):
    """A decoded-frame output (video, PNG folder, raw file) that cannot be written."""


@dataclass(frozen=True)
class VideoCodec:
    """How PyAV encodes one kind of video file: the encoder, its pixel format, the encoder's and the
    container's options, and whether the picture must have even dimensions (4:2:0 chroma)."""

    encoder: str
    pix_fmt: str
    options: dict
    container_options: dict
    even: bool
    label: str


H264 = VideoCodec("libx264", "yuv420p", {"crf": "20", "preset": "veryfast"}, {"movflags": "+faststart"}, True,
                  "H.264")
FFV1 = VideoCodec("ffv1", "bgr0", {}, {}, False, "lossless FFV1")
VIDEO_CODECS = {".mp4": H264, ".m4v": H264, ".mov": H264, ".avi": FFV1, ".mkv": FFV1}
VIDEO_EXTENSIONS = tuple(VIDEO_CODECS)


def codec_for(path: str) -> VideoCodec:
    """The codec the path's extension selects; SinkError for any other extension."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in VIDEO_CODECS:
        kinds = "; ".join(f"{', '.join(e for e in VIDEO_EXTENSIONS if VIDEO_CODECS[e] is c)} ({c.label})"
                          for c in (H264, FFV1))
        raise SinkError(f"cannot write video {path}: the extension must be one of {kinds}")
    return VIDEO_CODECS[ext]


def check_video_path(path: str) -> None:
    """Raise SinkError now (before any network work) if `path` cannot become a video."""
    codec_for(path)
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder) or not os.access(folder, os.W_OK):
        raise SinkError(f"cannot write video {path}: {folder} is not a writable folder")


class VideoFile:
    """RGB uint8 frames (H, W, 3) into one video file through PyAV, the codec chosen by the extension
    (VIDEO_CODECS). The file is created here; the first frame sets the picture size (rounded up to even where
    the codec needs it, the last row/column repeated), and no later frame may be larger. `close()` flushes the
    encoder and finalises the file."""

    def __init__(self, path: str, fps: float):
        import av
        self.path, self.codec = str(path), codec_for(str(path))
        self._av = av
        try:
            self._container = av.open(self.path, "w", container_options=self.codec.container_options)
        except Exception as e:
            raise SinkError(f"cannot write video {path}: {e}") from None
        try:
            self._stream = self._container.add_stream(self.codec.encoder, rate=Fraction(round(fps * 1000), 1000))
        except Exception as e:                  # a PyAV build without the encoder
            self._container.close()
            raise SinkError(f"cannot write video {path}: no {self.codec.encoder} encoder in PyAV ({e})") from None
        self._context = self._stream.codec_context      # (VideoStream.pix_fmt etc. are deprecated in PyAV 19)
        self._context.pix_fmt = self.codec.pix_fmt
        self._context.options = dict(self.codec.options)
        self._size: tuple[int, int] | None = None      # (width, height) of the stream

    def write(self, rgb: np.ndarray) -> None:
        h, w = rgb.shape[:2]
        if self._size is None:
            if self.codec.even:
                w, h = (w + 1) // 2 * 2, (h + 1) // 2 * 2
            self._size = (w, h)
            self._context.width, self._context.height = self._size
        w, h = self._size
        if rgb.shape[:2] != (h, w):
            if rgb.shape[0] > h or rgb.shape[1] > w:
                raise SinkError(f"cannot write a {rgb.shape[1]}x{rgb.shape[0]} frame to the {w}x{h} video {self.path}")
            rgb = np.pad(rgb, ((0, h - rgb.shape[0]), (0, w - rgb.shape[1]), (0, 0)), mode="edge")
        frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb, np.uint8), format="rgb24")
        for packet in self._stream.encode(frame):
            self._container.mux(packet)

    def close(self) -> None:
        if self._container is None:
            return
        if self._size is not None:
            for packet in self._stream.encode():
                self._container.mux(packet)
        self._container.close()
        self._container = None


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
                raise SinkError(f"cannot create frames folder {frames_dir}: {e.strerror}") from None
        self.video, self.frames_dir, self.fps = video, frames_dir, float(fps)
        self.raw = None
        if raw:
            try:
                self.raw = open(raw, "wb")
            except OSError as e:
                raise SinkError(f"cannot write raw frames to {raw}: {e.strerror}") from None
        self.written = 0
        self.error: str | None = None
        self._writer: VideoFile | None = None
        self._q: queue.Queue = queue.Queue(maxsize=256)
        self._thread = threading.Thread(target=self._run, name="frame-sink", daemon=True)
        self._thread.start()

    @property
    def active(self) -> bool:
        return bool(self.video or self.frames_dir or self.raw)

    def write(self, frame: np.ndarray) -> None:
        if self.active and self.error is None:
            self._q.put(frame)

    def _run(self):
        while True:
            frame = self._q.get()
            if frame is None:
                return
            try:
                if self.video:
                    if self._writer is None:
                        self._writer = VideoFile(self.video, self.fps)
                    self._writer.write(frame)
                if self.raw is not None:
                    self.raw.write(np.ascontiguousarray(frame, np.uint8).data)
                if self.frames_dir:
                    path = os.path.join(self.frames_dir, f"frame_{self.written:06d}.png")
                    if not cv2.imwrite(path, cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)):
                        raise SinkError(f"cannot write {path}")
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
