"""Wire messages of protocol version 2: round trips, the envelope's strict decoding with precise reasons, the
compact frames and stats layouts and their CRCs, stats aggregation and rounding, model check, key expressions."""
import itertools
import math
import struct

import numpy as np
import pytest

from common.candide import default_model
from common.cli import InputError
from common.params import PAPER_AUS
from protocol import (AppearanceMessage, FramesMessage, InfoMessage, ProtocolError, StatsMessage, TextureMessage,
                      check_info, decode_message, encode_message, message_type, session_keys)
from protocol.keys import MessageKind, SessionNameError
from protocol.messages import (CODEC_JPEG, CODEC_WEBP, HEADER, MAX_CODED_BYTES, MAX_TEXTURE_PIXELS, OVERHEAD,
                               TYPE_INFO, TYPE_TEXTURE, crc8, crc16, new_epoch)
from protocol.quantiser import Quantiser
from protocol.texture import encode_appearance
from protocol_material import reseal

EPOCH = 0xDEADBEEF


def make_info(**kw):
    args = dict(au_names=PAPER_AUS, image_size=(640, 480), fps=25.0, shape_names=("head_height", "eyes_width"),
                shape=(0.125, -0.5), epoch=EPOCH, first_capture_ns=1_700_000_000_123_456_789)
    args.update(kw)
    return InfoMessage.create(**args)


def stats(**kw):
    args = dict(seq=41, frames=25, measured=20, lost=3, reinitialised=1, refreshed=1, psnr_mean_db=33.25,
                psnr_min_db=28.5, ssim_mean=0.875, encoder_ms_p50=3.5, encoder_ms_max=9.75, iterations_mean=4.5)
    args.update(kw)
    return StatsMessage(**args)


def messages():
    return [
        make_info(),
        make_info(au_names=(), shape_names=(), shape=(), texture_size=(0, 0), first_capture_ns=2 ** 64 - 1),
        TextureMessage(7, CODEC_WEBP, 256, 256, b"RIFF....WEBPVP8 not really"),
        TextureMessage(7, CODEC_JPEG, 64, 32, b"\xff\xd8abc"),
        FramesMessage.make(EPOCH, 0, 1, b"\x12\x34"),
        FramesMessage.make(EPOCH, 2 ** 32 - 1, 1, b""),
        FramesMessage.make(EPOCH, 37, 2, b"\x01"),
        FramesMessage.make(EPOCH, 1000, 8, bytes(range(1, 200))),
        stats().signed(EPOCH),
        StatsMessage(2 ** 32 - 1, 1, 0, 1, 0, 0, 0.0, 0.0, -1.0, 0.0, 655.35, 0.0).signed(1),
    ]


@pytest.mark.parametrize("msg", messages(), ids=lambda m: type(m).__name__)
def test_round_trip_every_type(msg):
    data = encode_message(msg)
    back = decode_message(data)
    assert back == msg and type(back) is type(msg)
    assert encode_message(back) == data
    assert decode_message(bytearray(data)) == msg and decode_message(memoryview(data)) == msg
    if isinstance(msg, (InfoMessage, TextureMessage)):
        assert data[:4] == b"MBVP" and data[4] == 2 and message_type(data) == data[5]
    else:
        assert data[0] & 0x80                     # compact: never the "M" (0x4D) of an envelope


# ---- the envelope (info, texture) ---------------------------------------------------------------
def test_info_fields_and_defaults():
    info = make_info()
    assert info.names[:6] == ("rx", "ry", "rz", "scale", "tx", "ty") and info.au_names == PAPER_AUS
    assert info.n_params == 12 and info.intra_period == 50 and info.texture_size == (256, 256)
    assert info.frame_ns == 40_000_000 and info.protocol_version == 2
    assert info.model_checksum == default_model().checksum and info.model_id == default_model().version
    steps = info.quantiser.steps
    assert steps[0] == 0.002 and steps[3] == 0.001 and steps[6] == 0.01
    assert steps[4] == pytest.approx(0.1 / (480 / 4))      # 0.1 px at f = H/4
    back = decode_message(encode_message(info))
    assert back.quantiser.steps.tobytes() == steps.tobytes()   # float64 bits travel exactly


def test_info_payload_layout():
    info = make_info()
    data = encode_message(info)
    p = data[HEADER.size:-4]
    assert struct.unpack_from("<BIHHdHHHQHHBB", p) == (2, EPOCH, 640, 480, 25.0, 50, 256, 256,
                                                       info.first_capture_ns, 0, 0, 0, 0)
    assert p[37] == len(info.model_id) and p[38:38 + p[37]] == info.model_id.encode()
    assert p[38 + p[37]:70 + p[37]].hex() == info.model_checksum
    assert data[:10] == b"MBVP\x02\x01" + struct.pack("<I", len(p)) and len(data) == OVERHEAD + len(p)


def test_epochs_are_random_and_nonzero():
    e = {new_epoch() for _ in range(50)}
    assert len(e) == 50 and 0 not in e and all(0 < x < 2 ** 32 for x in e)


V1_FRAME = bytes.fromhex("4d425650010319000000010000003d2c1b0a005a8c38fe9c9717000100b5fc66f37880c1152e60")


@pytest.mark.parametrize("mutate, reason", [
    (lambda d: d[:10], "truncated message: 10 bytes"),
    (lambda d: d[:-1], "truncated texture"),
    (lambda d: b"MBVQ" + d[4:], "bad magic"),
    (lambda d: d[:4] + b"\x01" + d[5:], "unknown protocol version 1"),
    (lambda d: d[:4] + b"\x03" + d[5:], "unknown protocol version 3"),
    (lambda d: d[:5] + b"\x05" + d[6:], "unknown message type 5"),      # no envelope has type 5
    (lambda d: d[:5] + b"\x09" + d[6:], "unknown message type 9"),
    (lambda d: d + b"\x00", "1 trailing bytes after the texture"),
    (lambda d: d[:-5] + bytes([d[-5] ^ 1]) + d[-4:], "CRC mismatch in texture"),
    (lambda d: d[:6] + struct.pack("<I", 10 ** 8) + d[10:], "past the cap"),
    (lambda d: reseal(d[:HEADER.size + 4] + d[-4:]), "truncated texture payload"),
    (lambda d: reseal(d[:HEADER.size + 4] + b"\x03" + d[HEADER.size + 5:]), "unknown texture convention 3"),
    (lambda d: reseal(d[:HEADER.size + 5] + b"\x07" + d[HEADER.size + 6:]), "unknown texture codec 7"),
    (lambda d: reseal(d[:HEADER.size + 10] + d[-4:]), "texture of 0 bytes"),
])
def test_envelope_decoding_reasons(mutate, reason):
    data = encode_message(TextureMessage(3, CODEC_JPEG, 32, 16, b"\xff\xd8\x01\x02"))
    with pytest.raises(ProtocolError, match=reason):
        decode_message(mutate(data))


def test_v1_messages_are_refused():
    with pytest.raises(ProtocolError, match="unknown protocol version 1 \\(this decoder speaks 2\\)"):
        decode_message(V1_FRAME)
    with pytest.raises(ProtocolError, match="unknown protocol version 1"):
        message_type(V1_FRAME)


def test_info_caps_and_trailing_payload():
    data = encode_message(make_info())
    with pytest.raises(ProtocolError, match="2 trailing bytes in the info payload"):
        decode_message(reseal(data[:-4] + b"\x00\x00" + data[-4:]))
    with pytest.raises(ProtocolError, match="payload of 65537 bytes, past the cap of 65536"):
        decode_message(data[:6] + struct.pack("<I", 65537) + data[10:])
    with pytest.raises(ProtocolError, match="truncated info payload"):
        decode_message(reseal(data[:-30] + data[-4:]))
    with pytest.raises(ProtocolError, match="not a protocol message"):
        encode_message("hello")


def _info_payload_edit(info, offset, raw):
    d = bytearray(encode_message(info))
    d[HEADER.size + offset:HEADER.size + offset + len(raw)] = raw
    return reseal(bytes(d))


@pytest.mark.parametrize("offset, raw, reason", [
    (9, struct.pack("<d", math.nan), "fps is not finite"),
    (9, struct.pack("<d", -25.0), "fps -25.0 outside"),
    (5, struct.pack("<H", 0), "image size 0x480"),
    (17, struct.pack("<H", 0), "intra period is 0"),
    (19, struct.pack("<HH", 4096, 4096), "passes the cap"),
    (19, struct.pack("<HH", 5000, 10), "texture size 5000x10 outside"),
    (0, b"\x07", "info declares protocol version 7, header says 2"),
    (0, b"\x01", "info declares protocol version 1"),
])
def test_info_out_of_range_values(offset, raw, reason):
    with pytest.raises(ProtocolError, match=reason):
        decode_message(_info_payload_edit(make_info(), offset, raw))


def test_info_absurd_counts_and_names():
    info = make_info(shape_names=(), shape=())
    data = encode_message(info)
    n_off = HEADER.size + 37 + 1 + len(info.model_id) + 32     # the AU count byte
    assert data[n_off] == 6
    with pytest.raises(ProtocolError, match="200 AUs"):
        decode_message(reseal(data[:n_off] + b"\xc8" + data[n_off + 1:]))
    with pytest.raises(ProtocolError, match="bad AU name 'jaw-drop'"):
        decode_message(reseal(data.replace(b"jaw_drop", b"jaw-drop")))
    with pytest.raises(ProtocolError, match="AU name is not ASCII"):
        decode_message(reseal(data.replace(b"jaw_drop", b"jaw\xffdrop")))
    step0 = data.replace(struct.pack("<d", 0.002), struct.pack("<d", 0.0), 1)
    with pytest.raises(ProtocolError, match="step 0 is not positive"):
        decode_message(reseal(step0))
    inf_step = data.replace(struct.pack("<d", 0.002), struct.pack("<d", math.inf), 1)
    with pytest.raises(ProtocolError, match="step 0 is not finite"):
        decode_message(reseal(inf_step))


def test_constructor_validation():
    with pytest.raises(ProtocolError, match="passes the cap"):
        TextureMessage(1, CODEC_WEBP, 4096, 4096, b"x")
    assert 2048 * 2048 == MAX_TEXTURE_PIXELS
    with pytest.raises(ProtocolError, match="quantiser has 6 rows"):
        make_info(quantiser=Quantiser.default((), (640, 480)))
    with pytest.raises(ProtocolError, match="first capture time -1 outside"):
        make_info(first_capture_ns=-1)
    with pytest.raises(ProtocolError, match="info protocol version 1 != 2"):
        InfoMessage(*[getattr(make_info(), f) for f in ("epoch", "model_id", "model_checksum", "au_names",
                                                        "shape_names", "shape", "quantiser", "image_size", "fps",
                                                        "intra_period", "texture_size", "first_capture_ns")], 1)
    with pytest.raises(ProtocolError, match="message must be bytes"):
        decode_message(None)
    with pytest.raises(ProtocolError, match="truncated message: 0 bytes"):
        decode_message(b"")


# ---- frames (compact) ---------------------------------------------------------------------------
def test_frames_layout_and_check():
    coded = b"\x55\x66\x77"
    one = FramesMessage.make(EPOCH, 69, 1, coded)               # 69 = 2 * 32 + 5
    prefix = struct.pack("<II", EPOCH, 69)
    assert encode_message(one) == bytes([0x85, crc8(prefix + b"\x85" + coded)]) + coded
    assert (one.seq_low, one.count, one.overhead_bytes) == (5, 1, 2)
    four = FramesMessage.make(EPOCH, 69, 4, coded)
    assert encode_message(four) == bytes([0xA5, 2, crc8(prefix + b"\xa5\x02" + coded)]) + coded
    assert four.overhead_bytes == 3
    assert one.matches(EPOCH, 69) and not one.matches(EPOCH, 69 + 32) and not one.matches(EPOCH, 70)
    assert not one.matches(EPOCH ^ 1, 69)
    assert not FramesMessage(5, 1, one.check, b"\x55\x66\x76").matches(EPOCH, 69)
    assert not FramesMessage(5, 2, four.check, coded).matches(EPOCH, 69)     # the count is covered


def test_crc_definitions_match_the_catalogue():
    assert crc8(b"123456789") == 0xF4            # CRC-8/SMBUS: poly 0x07, init 0, no reflection, no final XOR
    assert crc16(b"123456789") == 0x31C3         # CRC-16/XMODEM: poly 0x1021, init 0, no reflection, no final XOR
    assert crc8(b"") == 0 and crc16(b"") == 0


def _syndromes(n):
    """The CRC-8 of each single-bit error of a transmitted single-frame message of n bytes (head, check, coded)."""
    out = []
    for byte, bit in itertools.product(range(n), range(8)):
        if byte == 1:
            out.append(1 << bit)                 # an error in the check byte itself
        else:
            covered = bytearray(8 + n - 1)       # epoch, seq, head, coded: what the check covers
            covered[8 + (byte if byte == 0 else byte - 1)] = 1 << bit
            out.append(crc8(bytes(covered)))
    return out


def test_crc8_detects_every_error_of_up_to_3_bits_in_15_bytes():
    s = _syndromes(15)
    assert 0 not in s and len(set(s)) == len(s)                             # 1 and 2 bits
    assert not any(a ^ b ^ c == 0 for a, b, c in itertools.combinations(s, 3))
    assert any(a == b for a, b in itertools.combinations(_syndromes(16), 2))  # 2 bits 127 apart: not in 16 bytes


@pytest.mark.parametrize("data, reason", [
    (b"\x85", "truncated frames message: 1 bytes"),
    (b"\xa5\x02", "truncated frames bundle: 2 bytes"),
    (b"\xa5\x07\x00", "frames bundle count byte 7"),
    (b"\xa5\xff\x00\x01", "frames bundle count byte 255"),
    (b"\x85\x00" + b"\x01" * (MAX_CODED_BYTES + 1), "8193 coded bytes \\(at most 8192\\)"),
])
def test_frames_decoding_reasons(data, reason):
    with pytest.raises(ProtocolError, match=reason):
        decode_message(data)


def test_frames_constructor_validation():
    with pytest.raises(ProtocolError, match="0 frames in a message"):
        FramesMessage(1, 0, 0)
    with pytest.raises(ProtocolError, match="9 frames in a message"):
        FramesMessage.make(1, 2, 9, b"")
    with pytest.raises(ProtocolError, match="low bits 32 outside 0..31"):
        FramesMessage(32, 1, 0)
    with pytest.raises(ProtocolError, match="sequence number -1"):
        FramesMessage.make(1, -1, 1, b"")
    with pytest.raises(ProtocolError, match="frames check 256"):
        FramesMessage(1, 1, 256)


# ---- stats (compact) ----------------------------------------------------------------------------
def test_stats_layout_and_check():
    m = stats().signed(EPOCH)
    data = encode_message(m)
    body = struct.pack("<BIBBBBBHHhHHH", 0xC0, 41, 25, 20, 3, 1, 1, 3325, 2850, round(0.875 * 32767), 350, 975, 450)
    assert len(data) == 24 and data[:22] == body
    assert data[22:] == struct.pack("<H", crc16(struct.pack("<II", EPOCH, 41) + body))
    assert m.matches(EPOCH) and not m.matches(EPOCH + 1) and not stats().matches(EPOCH)
    assert not StatsMessage(**{**m.__dict__, "seq": 42}).matches(EPOCH)
    assert not StatsMessage(**{**m.__dict__, "psnr_min_db": 28.51}).matches(EPOCH)
    assert decode_message(data).matches(EPOCH)


def test_stats_may_announce_the_latest_scene_and_appearance_message():
    plain = encode_message(stats().signed(EPOCH))
    for scene, appearance, head, tail in ((7, None, 0xE0, struct.pack("<H", 7)), (None, 2, 0xD0, struct.pack("<H", 2)),
                                          (65535, 0, 0xF0, struct.pack("<HH", 65535, 0))):
        m = stats(scene=scene, appearance=appearance).signed(EPOCH)
        data = encode_message(m)
        assert data[0] == head and data[1:22] == plain[1:22] and data[22:-2] == tail
        assert data[-2:] == struct.pack("<H", crc16(struct.pack("<II", EPOCH, 41) + data[:-2]))   # the check covers it
        back = decode_message(data)
        assert back == m and (back.scene, back.appearance) == (scene, appearance) and back.matches(EPOCH)
    announcing = encode_message(stats(scene=7, appearance=2).signed(EPOCH))
    with pytest.raises(ProtocolError, match="stats message of 26 bytes"):    # the head says 28
        decode_message(announcing[:22] + announcing[24:])
    with pytest.raises(ProtocolError, match="stats message of 28 bytes"):    # the head says 24
        decode_message(b"\xc0" + announcing[1:])
    with pytest.raises(ProtocolError, match="stats scene number 65536"):
        stats(scene=65536)


def test_stats_values_are_rounded_to_their_units_and_clamped():
    m = stats(psnr_mean_db=33.254, psnr_min_db=-3.0, ssim_mean=1.5, encoder_ms_p50=3.125, encoder_ms_max=700.0,
              iterations_mean=4.006)
    assert m.psnr_mean_db == 33.25 and m.psnr_min_db == 0.0 and m.ssim_mean == 1.0
    assert m.encoder_ms_p50 == 3.12 and m.encoder_ms_max == 655.35 and m.iterations_mean == 4.01   # ties: to even
    assert stats(psnr_mean_db=250.0).psnr_mean_db == 200.0 and stats(ssim_mean=-7.0).ssim_mean == -1.0
    assert stats(ssim_mean=0.5).ssim_mean == round(0.5 * 32767) / 32767
    for bad, reason in ((dict(psnr_mean_db=math.nan), "not finite"), (dict(encoder_ms_p50=math.inf), "not finite"),
                        (dict(frames=0), "stats of 0 frames"), (dict(frames=256), "stats of 256 frames"),
                        (dict(measured=26), "measured 26 > frames 25"), (dict(seq=-1), "sequence number -1"),
                        (dict(lost=True), "must be an integer")):
        with pytest.raises(ProtocolError, match=reason):
            stats(**bad)


def test_stats_aggregate_the_frames_they_cover():
    rows = [(10, 30.0, 0.9, 2.0, 5, False, False), (11, None, 0.0, 4.0, 6, False, True),
            (12, 0.0, 0.0, 9.0, 0, True, False), (13, math.inf, 1.0, 3.0, 4, False, False),
            (14, 250.0, 0.8, 1.0, 7, False, False), (15, math.nan, 0.5, 5.0, 3, False, False)]
    m = StatsMessage.of(rows, refreshed=1)
    assert (m.seq, m.frames, m.measured, m.lost, m.reinitialised, m.refreshed) == (15, 6, 3, 1, 1, 1)
    assert m.psnr_mean_db == round((30 + 200 + 200) / 3 / 0.01) * 0.01 and m.psnr_min_db == 30.0   # inf: 200 dB
    assert m.ssim_mean == round((0.9 + 1.0 + 0.8) / 3 * 32767) / 32767
    assert m.encoder_ms_p50 == 3.0 and m.encoder_ms_max == 9.0         # the lower median of 1 2 3 4 5 9
    assert m.iterations_mean == 5.0                                     # over the 5 tracked frames
    none = StatsMessage.of([(3, None, 0.0, 1.0, 2, True, False)])
    assert (none.measured, none.psnr_mean_db, none.ssim_mean, none.iterations_mean) == (0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("edit, reason", [
    (lambda d: d[:-1], "stats message of 23 bytes"),
    (lambda d: d + b"\x00", "stats message of 25 bytes"),
    (lambda d: b"\xc1" + d[1:], "reserved bits set in the stats head 0xc1"),
    (lambda d: d[:5] + b"\x00" + d[6:], "stats of 0 frames"),
    (lambda d: d[:6] + b"\xff" + d[7:], "measured 255 > frames 25"),
    (lambda d: d[:10] + struct.pack("<H", 20001) + d[12:], "stats PSNR 20001"),
    (lambda d: d[:14] + struct.pack("<h", -32768) + d[16:], "stats SSIM -32768"),
])
def test_stats_decoding_reasons(edit, reason):
    with pytest.raises(ProtocolError, match=reason):
        decode_message(edit(encode_message(stats().signed(EPOCH))))


# ---- model, keys --------------------------------------------------------------------------------
def test_check_info_against_the_model():
    info = make_info()
    check_info(info, default_model())
    foreign = InfoMessage(info.epoch, info.model_id, "0" * 64, info.au_names, info.shape_names, info.shape,
                          info.quantiser, info.image_size, info.fps, info.intra_period)
    with pytest.raises(ProtocolError, match="does not match"):
        check_info(foreign)
    with pytest.raises(ProtocolError, match="tongue_roll"):
        check_info(make_info(au_names=("jaw_drop", "tongue_roll")))
    with pytest.raises(ProtocolError, match="shape units"):
        check_info(make_info(shape_names=("no_such_unit",), shape=(0.0,)))


def test_key_expressions():
    k = session_keys("room-1.a_b")
    assert (k.info, k.texture, k.scene, k.frames, k.stats, k.alive) == (
        "mbvp/room-1.a_b/info", "mbvp/room-1.a_b/texture", "mbvp/room-1.a_b/scene", "mbvp/room-1.a_b/frames",
        "mbvp/room-1.a_b/stats", "mbvp/room-1.a_b/alive")
    assert k.all == "mbvp/room-1.a_b/**" and k.kind_of("mbvp/room-1.a_b/frames") is MessageKind.FRAMES
    assert [k.key(kind) for kind in MessageKind] == [k.info, k.texture, k.scene, k.appearance, k.frames, k.stats]
    assert k.appearance == "mbvp/room-1.a_b/appearance"
    assert k.kind_of("mbvp/other/frames") is None
    for bad in ("", "a/b", "a*", "a b", "$x", "x?", "#", "..", "x" * 65):
        with pytest.raises(SessionNameError):
            session_keys(bad)
    assert issubclass(SessionNameError, InputError) and issubclass(SessionNameError, ValueError)


def test_message_sizes():
    assert len(encode_message(FramesMessage.make(1, 2, 1, b"\x01\x02\x03"))) == 5
    assert len(encode_message(FramesMessage.make(1, 2, 4, b"\x01\x02\x03"))) == 6
    assert len(encode_message(stats().signed(1))) == 24
    assert encode_message(make_info())[5] == TYPE_INFO and OVERHEAD == 14
    assert encode_message(TextureMessage(1, CODEC_JPEG, 8, 8, b"x"))[5] == TYPE_TEXTURE
    assert np.frombuffer(encode_message(TextureMessage(1, CODEC_JPEG, 8, 8, b"xy"))[6:10], "<u4")[0] == 12


def test_scene_round_trip_layout_and_refusals():
    from protocol.messages import SceneMessage, CODEC_AV1, CODEC_WEBP
    m = SceneMessage(5, 7, CODEC_WEBP, 320, 240, (0.1, -0.25, 3.0), b"RIFF....", first_seq=0xFFFFFFF0)
    data = encode_message(m)
    assert data[5] == 3 and decode_message(data) == SceneMessage(5, 7, CODEC_WEBP, 320, 240,
                                                                 tuple(float(np.float32(x)) for x in m.params),
                                                                 b"RIFF....", 0xFFFFFFF0)
    p = data[HEADER.size:-4]
    assert struct.unpack_from("<IHHIBHHB", p) == (5, 7, 7, 0xFFFFFFF0, CODEC_WEBP, 320, 240, 3)
    assert np.frombuffer(p[18:30], "<f4").tolist() == [np.float32(0.1), -0.25, 3.0] and p[30:] == b"RIFF...."
    for kwargs, reason in ((dict(codec=9), "unknown scene codec 9"), (dict(params=()), "0 scene parameters"),
                           (dict(key=6), "a webp scene stands alone"),
                           (dict(codec=CODEC_AV1, key=(7 - 257) & 0xFFFF), "more than 256 after it"),
                           (dict(codec=CODEC_AV1, key=8), "more than 256 after it"),
                           (dict(params=(math.nan,)), "scene parameter is not finite"),
                           (dict(width=0), "scene size 0x240 outside"), (dict(number=70000), "scene number"),
                           (dict(first_seq=1 << 32), "scene's first frame"),
                           (dict(data=b""), "scene of 0 bytes")):
        args = dict(epoch=5, number=7, codec=CODEC_WEBP, width=320, height=240, params=(0.0,), data=b"x")
        args.update(kwargs)
        with pytest.raises(ProtocolError, match=reason):
            SceneMessage(**args)
    with pytest.raises(ProtocolError, match="truncated scene payload"):
        decode_message(reseal(data[:HEADER.size + 20] + data[-4:]))
    chained = SceneMessage(5, 1, CODEC_AV1, 320, 240, (0.0,), b"x", key=0xFFFF)      # the key before 0, serially
    assert decode_message(encode_message(chained)) == chained and not chained.is_key and chained.key == 0xFFFF


def test_scene_motion_values_follow_the_appearance_coefficients():
    """info byte 36: the scene motion values each frame carries (0 or 4: the head ring's and the outer ring's
    shift in pixels), after the parameters and the appearance coefficients, with rows of half a pixel."""
    info = InfoMessage.create(["jaw_drop"], (320, 240), 25.0, appearance_modes=2, scene_motion=4)
    back = decode_message(encode_message(info))
    assert back == info and back.n_coded == 7 + 2 + 4 and encode_message(info)[HEADER.size + 36] == 4
    assert back.coded_names[-4:] == ("head_ring_dx", "head_ring_dy", "outer_ring_dx", "outer_ring_dy")
    assert [e.step for e in back.quantiser.entries[-4:]] == [0.5] * 4
    p, a, m = back.split(np.arange(13.0))
    assert p.tolist() == list(range(7)) and a.tolist() == [7.0, 8.0] and m.tolist() == [[9.0, 10.0], [11.0, 12.0]]
    assert InfoMessage.create(["jaw_drop"], (320, 240), 25.0).split(np.zeros(7))[1:] == (None, None)
    for bad in (1, 3, 5):
        with pytest.raises(ProtocolError, match="scene motion values"):
            InfoMessage.create(["jaw_drop"], (320, 240), 25.0, scene_motion=bad)
    with pytest.raises(ProtocolError, match="scene motion values"):
        decode_message(_info_payload_edit(InfoMessage.create(["jaw_drop"], (320, 240), 25.0), 36, b"\x03"))


def test_an_appearance_model_s_mode_scale_must_fit_its_tiles():
    data = encode_appearance(np.full((16, 32, 3), 128, np.uint8), 7, 0, 1, (0.5, 0.5, 0.5), codec="jpeg", quality=90,
                             mode_scale=2).data
    ok = AppearanceMessage(7, 0, 1, CODEC_JPEG, 16, 16, (0.5, 0.5, 0.5), data, mode_scale=2)
    assert ok.picture_size == (32, 16) and decode_message(encode_message(ok)) == ok
    assert AppearanceMessage(7, 0, 1, CODEC_JPEG, 16, 16, (0.5,) * 5, data, mode_scale=2).picture_size == (48, 16)
    for scale, w, match in ((0, 16, "mode scale 0"), (5, 20, "mode scale 5"), (3, 16, "3 times smaller")):
        with pytest.raises(ProtocolError, match=match):
            AppearanceMessage(7, 0, 1, CODEC_JPEG, w, 16, (0.5, 0.5, 0.5), data, mode_scale=scale)
    with pytest.raises(ProtocolError, match="withdrawal"):
        AppearanceMessage(7, 0, 1, 0, 0, 0, (), mode_scale=2)
    raw = bytearray(encode_message(ok))
    raw[HEADER.size + 17] = 9                        # the mode scale byte, after the K byte
    with pytest.raises(ProtocolError, match="mode scale 9"):
        decode_message(reseal(bytes(raw)))
