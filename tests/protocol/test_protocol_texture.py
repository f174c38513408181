"""Texture message: automatic quality within 20 KB at >= 38 dB, exact round trip of the size, no bombs."""
import struct

import cv2
import numpy as np
import pytest
from skimage import data

from protocol import ProtocolError, decode_message, encode_message
from protocol.messages import CODEC_JPEG, CODEC_WEBP, TextureMessage
from common.quality import psnr
from protocol.texture import choose_quality, decode_texture, encode_texture, image_dimensions, texture_mask


@pytest.fixture(scope="module")
def face():
    """A real face (skimage's astronaut, public domain) cropped to the face and resized to 256x256."""
    return cv2.resize(data.astronaut()[30:250, 150:330], (256, 256), interpolation=cv2.INTER_AREA)


@pytest.mark.parametrize("codec", ["webp", "jpeg"])
def test_quality_choice_meets_targets(face, codec):
    mask = texture_mask(256, 256)
    c = choose_quality(face, mask, codec)
    assert c.meets_target and c.psnr_db >= 38.0 and c.size_bytes <= 20_000
    assert choose_quality(face, mask, codec, target_psnr=c.psnr_db + 0.01).quality > c.quality or c.quality == 100
    tight = choose_quality(face, mask, codec, target_psnr=60.0, max_bytes=c.size_bytes)
    assert tight.size_bytes <= c.size_bytes and not tight.meets_target


def test_encode_decode_round_trip(face):
    msg = encode_texture(face, 42)
    assert (msg.codec, msg.width, msg.height, msg.epoch) == (CODEC_WEBP, 256, 256, 42)
    back = decode_texture(decode_message(encode_message(msg)))
    assert back.shape == (256, 256, 3) and back.dtype == np.uint8
    assert psnr(face, back, texture_mask(256, 256)) >= 38.0
    jpg = encode_texture(face, 42, codec="jpeg", quality=90)
    assert jpg.codec == CODEC_JPEG and image_dimensions(CODEC_JPEG, jpg.data) == (256, 256)
    assert psnr(face, decode_texture(jpg)) > 30


def test_declared_size_must_match_the_stream(face):
    small = encode_texture(face[:64, :48].copy(), 1, quality=70)
    with pytest.raises(ProtocolError, match="stream is 48x64, the message declares 256x256"):
        decode_texture(TextureMessage(1, CODEC_WEBP, 256, 256, small.data))
    with pytest.raises(ProtocolError, match="not a JPEG"):
        decode_texture(TextureMessage(1, CODEC_JPEG, 48, 64, small.data))


def test_decompression_bomb_is_refused_before_decoding():
    # a real 2200 x 2200 WebP (14.5 MB of pixels, a few KB compressed) declared as 64 x 64: refused from its header
    big = cv2.imencode(".webp", np.zeros((2200, 2200, 3), np.uint8), [cv2.IMWRITE_WEBP_QUALITY, 10])[1].tobytes()
    assert len(big) < 2200 * 2200 // 100 and image_dimensions(CODEC_WEBP, big) == (2200, 2200)
    with pytest.raises(ProtocolError, match="2200x2200"):
        decode_texture(TextureMessage(1, CODEC_WEBP, 64, 64, big))
    with pytest.raises(ProtocolError, match="passes the cap"):
        TextureMessage(1, CODEC_WEBP, 2200, 2200, big)
    # the cap also holds for a message edited on the wire
    wire = bytearray(encode_message(TextureMessage(1, CODEC_WEBP, 64, 64, big)))
    struct.pack_into("<HH", wire, 16, 2200, 2200)
    import zlib
    struct.pack_into("<I", wire, len(wire) - 4, zlib.crc32(bytes(wire[:-4])))
    with pytest.raises(ProtocolError, match="passes the cap"):
        decode_message(bytes(wire))


def test_jpeg_header_parser_and_garbage(face):
    jpg = encode_texture(face, 3, codec="jpeg", quality=50).data
    assert image_dimensions(CODEC_JPEG, jpg) == (256, 256)
    for bad in (jpg[:100], b"\xff\xd8\xff\xd9", b"RIFF" + b"\0" * 40):
        with pytest.raises(ProtocolError):
            decode_texture(TextureMessage(3, CODEC_JPEG, 256, 256, bad))
    with pytest.raises(ValueError, match="RGB uint8"):
        encode_texture(face.astype(np.float32), 1)
    with pytest.raises(ValueError, match="codec"):
        encode_texture(face, 1, codec="png")
