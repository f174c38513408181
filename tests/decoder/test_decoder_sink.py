"""The decoder's outputs (decoder/sink.py): H.264 for .mp4/.m4v/.mov and lossless FFV1 for .avi/.mkv through
PyAV, read back with PyAV; PNG folders; bad paths are SinkErrors (common.errors.InputError)."""
import struct

import av
import cv2
import numpy as np
import pytest

from common.errors import InputError
from common.quality import psnr
from decoder.sink import FrameSink, SinkError, check_video_path

CODECS = {".mp4": "h264", ".m4v": "h264", ".mov": "h264", ".avi": "ffv1", ".mkv": "ffv1"}


def frames(n=12, w=64, h=48, seed=0):
    """A smooth picture with a moving bright square and noise: something a real codec has to work at."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w]
    base = np.stack([x * 255 // max(1, w - 1), y * 255 // max(1, h - 1), (x + y) * 127 // max(1, w + h)], axis=2)
    out = []
    for i in range(n):
        f = base.astype(np.int16) + rng.integers(-6, 7, (h, w, 3))
        f[h // 4:h // 2, (i * 3) % (w // 2):(i * 3) % (w // 2) + w // 4] = (250, 240, 230)
        out.append(np.clip(f, 0, 255).astype(np.uint8))
    return out


def write(path, src, fps=25.0):
    sink = FrameSink(str(path), None, fps=fps)
    for f in src:
        sink.write(f)
    sink.close()
    assert sink.error is None and sink.written == len(src)


def read_back(path):
    """(codec name, pix_fmt, container format, frames as RGB arrays) through PyAV."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        codec, pix_fmt = stream.codec_context.name, stream.codec_context.pix_fmt
        back = [frame.to_ndarray(format="rgb24") for frame in container.decode(stream)]
        return codec, pix_fmt, container.format.name, back


def top_level_boxes(path):
    """The ISO-BMFF (mp4/mov) top-level box types in file order."""
    data = path.read_bytes()
    boxes, at = [], 0
    while at + 8 <= len(data):
        size, kind = struct.unpack(">I4s", data[at:at + 8])
        if size == 1:
            size = struct.unpack(">Q", data[at + 8:at + 16])[0]
        boxes.append(kind.decode("latin-1"))
        if size < 8:
            break
        at += size
    return boxes


@pytest.mark.parametrize("ext", list(CODECS))
def test_every_frame_reads_back_with_the_extensions_codec(tmp_path, ext):
    src = frames()
    path = tmp_path / f"out{ext}"
    write(path, src)
    codec, pix_fmt, _, back = read_back(path)
    assert codec == CODECS[ext]
    assert len(back) == len(src)
    assert all(f.shape == (48, 64, 3) for f in back)
    if codec == "ffv1":
        assert pix_fmt == "bgr0"
        for a, b in zip(src, back):
            np.testing.assert_array_equal(a, b)       # lossless: bit-exact RGB
    else:
        assert pix_fmt == "yuv420p"                   # what browsers decode
        worst = min(psnr(a, b) for a, b in zip(src, back))
        assert 30.0 < worst < 99.0                    # close (CRF 20 on noise: about 32-35 dB), not lossless


@pytest.mark.parametrize("ext", [".mp4", ".mov"])
def test_h264_files_start_with_their_index(tmp_path, ext):
    """+faststart: the moov box (the index) before mdat, so a browser plays while downloading."""
    path = tmp_path / f"out{ext}"
    write(path, frames(5))
    boxes = top_level_boxes(path)
    assert "moov" in boxes and "mdat" in boxes
    assert boxes.index("moov") < boxes.index("mdat")


def test_odd_sizes_pad_for_h264_and_stay_exact_for_ffv1(tmp_path):
    src = frames(4, w=63, h=47)
    write(tmp_path / "odd.mp4", src)
    write(tmp_path / "odd.mkv", src)
    _, _, _, h264 = read_back(tmp_path / "odd.mp4")
    _, _, _, ffv1 = read_back(tmp_path / "odd.mkv")
    assert [f.shape for f in h264] == [(48, 64, 3)] * 4          # even for 4:2:0, the last row/column repeated
    assert min(psnr(a, b[:47, :63]) for a, b in zip(src, h264)) > 30.0
    for a, b in zip(src, ffv1):
        np.testing.assert_array_equal(a, b)


def test_frame_rate_is_the_sessions(tmp_path):
    write(tmp_path / "rate.mkv", frames(3), fps=12.5)
    with av.open(str(tmp_path / "rate.mkv")) as container:
        assert float(container.streams.video[0].average_rate) == pytest.approx(12.5)


def test_png_frames_are_lossless_rgb(tmp_path):
    sink = FrameSink(None, str(tmp_path / "png"), fps=25.0)
    src = frames(3)
    for f in src:
        sink.write(f)
    sink.close()
    files = sorted((tmp_path / "png").glob("*.png"))
    assert [p.name for p in files] == ["frame_000000.png", "frame_000001.png", "frame_000002.png"]
    back = cv2.cvtColor(cv2.imread(str(files[1])), cv2.COLOR_BGR2RGB)
    assert np.array_equal(back, src[1])


def test_bad_paths_are_sink_errors(tmp_path):
    with pytest.raises(SinkError, match=r"extension must be one of \.mp4, \.m4v, \.mov \(H\.264\); "
                                        r"\.avi, \.mkv \(lossless FFV1\)"):
        check_video_path(str(tmp_path / "x.gif"))
    with pytest.raises(SinkError, match="not a writable folder"):
        check_video_path(str(tmp_path / "missing" / "x.mp4"))
    (tmp_path / "file").write_text("")
    with pytest.raises(SinkError, match="frames folder"):
        FrameSink(None, str(tmp_path / "file" / "png"))
    assert issubclass(SinkError, InputError)         # common.cli.run makes it one line and exit 2
