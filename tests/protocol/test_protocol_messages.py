"""Wire messages: round trips, strict decoding with precise reasons, model check, key expressions."""
import math
import struct
import zlib

import numpy as np
import pytest

from common.candide import default_model
from common.cli import InputError
from common.params import PAPER_AUS
from protocol import (FLAG_FACE_LOST, FLAG_INTRA, FrameMessage, InfoMessage, ProtocolError, StatsMessage,
                      TextureMessage, check_info, decode_message, encode_message, message_type, session_keys)
from protocol.keys import MessageKind, SessionNameError
from protocol.messages import (HEADER, MAX_TEXTURE_PIXELS, OVERHEAD, TYPE_FRAME, TYPE_INFO, CODEC_JPEG,
                               CODEC_WEBP, new_epoch)
from protocol.quantiser import Quantiser


def reseal(data: bytes) -> bytes:
    """Fix the length field and the CRC of an edited envelope (to reach the payload checks)."""
    body = bytearray(data[:-4])
    struct.pack_into("<I", body, 6, len(body) - HEADER.size)
    return bytes(body) + struct.pack("<I", zlib.crc32(bytes(body)))


def make_info(**kw):
    args = dict(au_names=PAPER_AUS, image_size=(640, 480), fps=25.0, shape_names=("head_height", "eyes_width"),
                shape=(0.125, -0.5), epoch=0xDEADBEEF)
    args.update(kw)
    return InfoMessage.create(**args)


def messages():
    return [
        make_info(),
        make_info(au_names=(), shape_names=(), shape=(), texture_size=(0, 0)),
        TextureMessage(7, CODEC_WEBP, 256, 256, b"RIFF....WEBPVP8 not really"),
        TextureMessage(7, CODEC_JPEG, 64, 32, b"\xff\xd8abc"),
        FrameMessage(0, 1, 0, FLAG_INTRA, 0, b"\x12\x34"),
        FrameMessage(2 ** 32 - 1, 2 ** 32 - 1, 2 ** 64 - 1, 0, 65535, b""),
        FrameMessage(5, 9, 123456789, FLAG_FACE_LOST, 0, b""),
        StatsMessage(3, 4, 31.5, 0.93, 12.25, 4.5, 7, 1),
    ]


@pytest.mark.parametrize("msg", messages(), ids=lambda m: type(m).__name__)
def test_round_trip_every_type(msg):
    data = encode_message(msg)
    back = decode_message(data)
    assert back == msg and type(back) is type(msg)
    assert encode_message(back) == data
    assert data[:4] == b"MBVP" and data[4] == 1
    assert message_type(data) == data[5]


def test_info_fields_and_defaults():
    info = make_info()
    assert info.names[:6] == ("rx", "ry", "rz", "scale", "tx", "ty") and info.au_names == PAPER_AUS
    assert info.n_params == 12 and info.intra_period == 50 and info.texture_size == (256, 256)
    assert info.model_checksum == default_model().checksum and info.model_id == default_model().version
    steps = info.quantiser.steps
    assert steps[0] == 0.002 and steps[3] == 0.001 and steps[6] == 0.01
    assert steps[4] == pytest.approx(0.1 / (480 / 4))      # 0.1 px at f = H/4
    back = decode_message(encode_message(info))
    assert back.quantiser.steps.tobytes() == steps.tobytes()   # float64 bits travel exactly


def test_epochs_are_random_and_nonzero():
    e = {new_epoch() for _ in range(50)}
    assert len(e) == 50 and 0 not in e and all(0 < x < 2 ** 32 for x in e)


@pytest.mark.parametrize("mutate, reason", [
    (lambda d: d[:10], "truncated message"),
    (lambda d: d[:-1], "truncated frame"),
    (lambda d: b"MBVQ" + d[4:], "bad magic"),
    (lambda d: d[:4] + b"\x02" + d[5:], "unknown protocol version 2"),
    (lambda d: d[:5] + b"\x09" + d[6:], "unknown message type 9"),
    (lambda d: d + b"\x00", "1 trailing bytes after the frame"),
    (lambda d: d[:-5] + bytes([d[-5] ^ 1]) + d[-4:], "CRC mismatch"),
    (lambda d: d[:6] + struct.pack("<I", 10 ** 6) + d[10:], "past the cap"),
    (lambda d: reseal(d[:-4] + b"\x00" * 2000 + d[-4:]), "payload of 2021 bytes, past the cap of 1043"),
    (lambda d: reseal(d[:HEADER.size + 16] + b"\x80" + d[HEADER.size + 17:]), "unknown frame flags"),
    (lambda d: reseal(d[:HEADER.size + 5] + d[-4:]), "truncated frame payload"),
])
def test_frame_decoding_reasons(mutate, reason):
    data = encode_message(FrameMessage(1, 2, 3, 0, 1, b"\x55\x66"))
    with pytest.raises(ProtocolError, match=reason):
        decode_message(mutate(data))


def _info_payload_edit(info, offset, raw):
    d = bytearray(encode_message(info))
    d[HEADER.size + offset:HEADER.size + offset + len(raw)] = raw
    return reseal(bytes(d))


@pytest.mark.parametrize("offset, raw, reason", [
    (9, struct.pack("<d", math.nan), "fps is not finite"),
    (9, struct.pack("<d", -25.0), "fps -25.0 outside"),
    (5, struct.pack("<H", 0), "image side|image size"),
    (17, struct.pack("<H", 0), "intra period is 0"),
    (19, struct.pack("<HH", 4096, 4096), "passes the cap"),
    (0, b"\x07", "protocol version 7"),
])
def test_info_out_of_range_values(offset, raw, reason):
    with pytest.raises(ProtocolError, match=reason):
        decode_message(_info_payload_edit(make_info(), offset, raw))


def test_info_absurd_counts_and_names():
    info = make_info(shape_names=(), shape=())
    data = encode_message(info)
    n_off = HEADER.size + 23 + 1 + len(info.model_id) + 32     # the AU count byte
    assert data[n_off] == 6
    with pytest.raises(ProtocolError, match="200 AUs"):
        decode_message(reseal(data[:n_off] + b"\xc8" + data[n_off + 1:]))
    bad = data.replace(b"jaw_drop", b"jaw-drop")
    with pytest.raises(ProtocolError, match="bad AU name 'jaw-drop'"):
        decode_message(reseal(bad))
    step0 = data.replace(struct.pack("<d", 0.002), struct.pack("<d", 0.0), 1)
    with pytest.raises(ProtocolError, match="step 0 is not positive"):
        decode_message(reseal(step0))
    nan_step = data.replace(struct.pack("<d", 0.002), struct.pack("<d", math.inf), 1)
    with pytest.raises(ProtocolError, match="step 0 is not finite"):
        decode_message(reseal(nan_step))


def test_stats_rejects_nan_and_clamps_measurements():
    data = encode_message(StatsMessage(1, 2, 30.0, 0.9, 1.0, 2.0, 3))
    nan = data[:HEADER.size + 8] + struct.pack("<f", math.nan) + data[HEADER.size + 12:]
    with pytest.raises(ProtocolError, match="not finite"):
        decode_message(reseal(nan))
    with pytest.raises(ProtocolError, match="SSIM"):
        StatsMessage(1, 2, 30.0, 1.5, 1.0, 2.0, 3)
    m = StatsMessage.measured(1, 2, math.inf, 1.0000001, 0.0, 0.0, 0)
    assert m.psnr_db == 200.0 and m.ssim == 1.0
    with pytest.raises(ProtocolError):
        StatsMessage.measured(1, 2, math.nan, 0.5, 0.0, 0.0, 0)


def test_constructor_validation():
    with pytest.raises(ProtocolError, match="intra frame with intra position 3"):
        FrameMessage(1, 2, 3, FLAG_INTRA, 3)
    with pytest.raises(ProtocolError, match="face-lost frame carries no parameters"):
        FrameMessage(1, 2, 3, FLAG_FACE_LOST, 0, b"\x01")
    with pytest.raises(ProtocolError, match="sequence number -1"):
        FrameMessage(-1, 2, 3, FLAG_INTRA, 0)
    with pytest.raises(ProtocolError, match="passes the cap"):
        TextureMessage(1, CODEC_WEBP, 4096, 4096, b"x")
    assert 2048 * 2048 == MAX_TEXTURE_PIXELS
    with pytest.raises(ProtocolError, match="quantiser has 6 rows"):
        make_info(quantiser=Quantiser.default((), (640, 480)))
    with pytest.raises(ProtocolError, match="not a protocol message"):
        encode_message("hello")
    with pytest.raises(ProtocolError, match="message must be bytes"):
        decode_message(None)


def test_check_info_against_the_model():
    info = make_info()
    check_info(info, default_model())
    foreign = InfoMessage(info.epoch, info.model_id, "0" * 64, info.au_names, info.shape_names, info.shape,
                          info.quantiser, info.image_size, info.fps, info.intra_period)
    with pytest.raises(ProtocolError, match="does not match"):
        check_info(foreign)
    unknown = make_info(au_names=("jaw_drop", "tongue_roll"))
    with pytest.raises(ProtocolError, match="tongue_roll"):
        check_info(unknown)
    with pytest.raises(ProtocolError, match="shape units"):
        check_info(make_info(shape_names=("no_such_unit",), shape=(0.0,)))


def test_key_expressions():
    k = session_keys("room-1.a_b")
    assert (k.info, k.texture, k.frames, k.stats, k.alive) == (
        "mbvp/room-1.a_b/info", "mbvp/room-1.a_b/texture", "mbvp/room-1.a_b/frames", "mbvp/room-1.a_b/stats",
        "mbvp/room-1.a_b/alive")
    assert k.all == "mbvp/room-1.a_b/**" and k.kind_of("mbvp/room-1.a_b/frames") is MessageKind.FRAMES
    assert k.kind_of("mbvp/other/frames") is None
    for bad in ("", "a/b", "a*", "a b", "$x", "x?", "#", "..", "x" * 65):
        with pytest.raises(SessionNameError):
            session_keys(bad)
    assert issubclass(SessionNameError, InputError) and issubclass(SessionNameError, ValueError)


def test_overhead_and_frame_size():
    data = encode_message(FrameMessage(1, 2, 3, 0, 1, b"\x01\x02\x03"))
    assert len(data) == OVERHEAD + 19 + 3 == 36
    assert data[5] == TYPE_FRAME and encode_message(make_info())[5] == TYPE_INFO
    assert np.frombuffer(data[6:10], "<u4")[0] == 22
