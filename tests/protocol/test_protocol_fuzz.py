"""Every decoder, fed tens of thousands of random, truncated and bit-flipped byte strings derived from
valid messages, raises nothing but ProtocolError (and never hangs or crashes)."""
import struct
import zlib

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from common.params import PAPER_AUS
from protocol import (InfoMessage, ParameterDecoder, ParameterEncoder, ProtocolError, StatsMessage,
                      decode_message, encode_message)
from protocol.messages import HEADER, FrameMessage, TextureMessage
from protocol.texture import decode_texture, encode_texture

N_MUTATIONS = 12_000   # per decoder


def reseal(body: bytes) -> bytes:
    """A mutated envelope with a consistent length field and CRC, so the payload parsers see it."""
    body = bytearray(body[:-4]) if len(body) >= 14 else bytearray(body)
    if len(body) >= HEADER.size:
        struct.pack_into("<I", body, 6, len(body) - HEADER.size)
    return bytes(body) + struct.pack("<I", zlib.crc32(bytes(body)))


def mutate(rng: np.random.Generator, data: bytes) -> bytes:
    """One random corruption: truncation, bit flips, byte overwrites, insertion, deletion or noise."""
    kind = rng.integers(7)
    d = bytearray(data)
    if kind == 0:
        return bytes(d[:rng.integers(len(d) + 1)])
    if kind == 1:
        for _ in range(rng.integers(1, 4)):
            i = rng.integers(len(d))
            d[i] ^= 1 << int(rng.integers(8))
    elif kind == 2:
        for _ in range(rng.integers(1, 4)):
            d[rng.integers(len(d))] = int(rng.integers(256))
    elif kind == 3:
        i = rng.integers(len(d) + 1)
        d[i:i] = rng.bytes(int(rng.integers(1, 9)))
    elif kind == 4:
        i = rng.integers(len(d))
        del d[i:i + int(rng.integers(1, 9))]
    elif kind == 5:
        return rng.bytes(int(rng.integers(0, 64)))
    else:
        i = rng.integers(HEADER.size, max(HEADER.size + 1, len(d)))
        d[i:] = rng.bytes(len(d) - i)
    return bytes(d)


def samples():
    info = InfoMessage.create(PAPER_AUS, (512, 512), 25.0, ("head_height",), (0.25,), intra_period=8, epoch=77)
    enc = ParameterEncoder(info)
    rng = np.random.default_rng(0)
    q = np.zeros(12, np.int64)
    frames = []
    for i in range(16):
        q = np.clip(q + rng.integers(-30, 31, 12), -info.quantiser.limits, info.quantiser.limits)
        frames.append(enc.encode(q, face_lost=(i == 11)))
    tex = np.zeros((32, 32, 3), np.uint8)
    tex[8:24, 8:24] = (200, 120, 90)
    texture = encode_texture(tex, 77, quality=80)
    jpeg = encode_texture(tex, 77, codec="jpeg", quality=80)
    return info, frames, (texture, jpeg), [info, texture, jpeg, StatsMessage(1, 77, 33.0, 0.9, 1.5, 3.0, 4, 1)] + frames


def test_decode_message_raises_only_protocol_error():
    _, _, _, msgs = samples()
    valid = [encode_message(m) for m in msgs]
    rng = np.random.default_rng(1)
    counts = {"ok": 0, "rejected": 0}
    for k in range(N_MUTATIONS):
        data = mutate(rng, valid[k % len(valid)])
        if k % 2:
            data = reseal(data)          # half of them reach the payload parsers
        try:
            decode_message(data)
            counts["ok"] += 1
        except ProtocolError:
            counts["rejected"] += 1
    assert counts["rejected"] > N_MUTATIONS // 2 and counts["ok"] > 0


def test_parameter_decoder_raises_only_protocol_error():
    info, frames, _, _ = samples()
    coded = [m for m in frames if not m.face_lost]
    rng = np.random.default_rng(2)
    outcomes = {"decoded": 0, "none": 0, "rejected": 0}
    for k in range(N_MUTATIONS):
        dec = ParameterDecoder(info)
        j = int(rng.integers(len(coded)))
        start = max(0, j - int(rng.integers(0, 4)))
        for m in coded[start:j]:            # some decoders have state (mid-GOP) when the bad frame comes
            try:
                dec.decode_q(m)
            except ProtocolError:
                pass
        m = coded[j]
        payload = mutate(rng, m.coded) if m.coded else rng.bytes(int(rng.integers(0, 8)))
        flags = m.flags ^ (1 if rng.random() < 0.1 else 0)
        try:
            bad = FrameMessage(m.seq, m.epoch, m.capture_ns, flags, 0 if flags & 1 else max(1, m.intra_pos),
                               payload[:1024])
            out = dec.decode_q(bad)
            outcomes["none" if out is None else "decoded"] += 1
            if out is not None:
                assert out.shape == (12,) and np.all(np.abs(out) <= info.quantiser.limits)
        except ProtocolError:
            outcomes["rejected"] += 1
    assert outcomes["rejected"] > 0 and outcomes["decoded"] > 0


def test_texture_decoder_raises_only_protocol_error():
    _, _, textures, _ = samples()
    rng = np.random.default_rng(3)
    decoded = rejected = 0
    for k in range(N_MUTATIONS):
        texture = textures[k % 2]
        try:
            data = mutate(rng, texture.data)
            msg = TextureMessage(texture.epoch, int(rng.choice([1, 2])) if k % 10 == 0 else texture.codec,
                                 texture.width, texture.height, data)
            img = decode_texture(decode_message(encode_message(msg)))
            assert img.shape == (32, 32, 3) and img.dtype == np.uint8
            decoded += 1
        except ProtocolError:
            rejected += 1
    assert rejected > 0 and decoded > 0
    for t in textures:
        assert decode_texture(decode_message(encode_message(t))).shape == (32, 32, 3)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_arbitrary_bytes(data):
    for d in (data, reseal(b"MBVP\x01" + data[:1] + b"\0\0\0\0" + data[1:] + b"\0\0\0\0")):
        try:
            decode_message(d)
        except ProtocolError:
            pass
