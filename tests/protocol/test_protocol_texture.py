"""Texture message: automatic quality within 20 KB at >= 38 dB, exact round trip of the size, no bombs."""
import struct

import cv2
import numpy as np
import pytest
from skimage import data

from protocol import ProtocolError, decode_message, encode_message
from protocol.messages import CODEC_AVIF, CODEC_JPEG, CODEC_WEBP, TextureMessage
from common.quality import psnr
from protocol.texture import (avif_available, choose_quality, decode_texture, encode_texture, image_dimensions,
                              picture_codec, texture_mask)

needs_avif = pytest.mark.skipif(not avif_available(), reason="this OpenCV writes no AVIF")


@pytest.fixture(scope="module")
def face():
    """A real face (skimage's astronaut, public domain) cropped to the face and resized to 256x256."""
    return cv2.resize(data.astronaut()[30:250, 150:330], (256, 256), interpolation=cv2.INTER_AREA)


@pytest.mark.parametrize("codec", ["webp", "jpeg", pytest.param("avif", marks=needs_avif)])
def test_quality_choice_meets_targets(face, codec):
    mask = texture_mask(256, 256)
    c = choose_quality(face, mask, codec)
    assert c.meets_target and c.psnr_db >= 38.0 and c.size_bytes <= 20_000
    assert choose_quality(face, mask, codec, target_psnr=c.psnr_db + 0.01).quality > c.quality or c.quality == 100
    tight = choose_quality(face, mask, codec, target_psnr=60.0, max_bytes=c.size_bytes)
    assert tight.size_bytes <= c.size_bytes and not tight.meets_target


@pytest.mark.parametrize("codec", [None, "webp", pytest.param("avif", marks=needs_avif)])
def test_encode_decode_round_trip(face, codec):
    msg = encode_texture(face, 42, codec)
    expected = {"avif": CODEC_AVIF, "webp": CODEC_WEBP}[codec or picture_codec()]
    assert (msg.codec, msg.width, msg.height, msg.epoch) == (expected, 256, 256, 42)
    assert image_dimensions(msg.codec, msg.data) == (256, 256)
    back = decode_texture(decode_message(encode_message(msg)))
    assert back.shape == (256, 256, 3) and back.dtype == np.uint8
    assert psnr(face, back, texture_mask(256, 256)) >= 38.0
    jpg = encode_texture(face, 42, codec="jpeg", quality=90)
    assert jpg.codec == CODEC_JPEG and image_dimensions(CODEC_JPEG, jpg.data) == (256, 256)
    assert psnr(face, decode_texture(jpg)) > 30


@needs_avif
def test_avif_is_the_default_picture_and_smaller_than_webp_at_the_same_quality(face):
    """Where OpenCV writes AVIF, the encoder's pictures are AVIF: at the texture's 38 dB over the mask it takes
    fewer bytes than WebP (the reason for it)."""
    mask = texture_mask(256, 256)
    assert picture_codec() == "avif"
    avif, webp = (choose_quality(face, mask, c) for c in ("avif", "webp"))
    assert avif.meets_target and webp.meets_target and avif.size_bytes < webp.size_bytes


@needs_avif
def test_a_damaged_or_mislabelled_avif_is_refused_with_protocol_errors_only(face):
    """AVIF's size comes from its own boxes (ftyp, meta/iprp/ipco/ispe), which must fill the stream exactly: a
    truncated, padded, bit-flipped or mislabelled stream is a ProtocolError, never another exception; a large
    AVIF declared small is refused before it is decoded."""
    good = encode_texture(face, 1, "avif", quality=50)
    assert image_dimensions(CODEC_AVIF, good.data) == (256, 256)
    for bad in (good.data[:len(good.data) // 2], good.data + b"\0" * 3, b"", good.data[:7]):
        with pytest.raises(ProtocolError):
            image_dimensions(CODEC_AVIF, bad)
    with pytest.raises(ProtocolError, match="not a WebP"):
        decode_texture(TextureMessage(1, CODEC_WEBP, 256, 256, good.data))
    with pytest.raises(ProtocolError, match="not an AVIF"):
        decode_texture(TextureMessage(1, CODEC_AVIF, 256, 256, encode_texture(face, 1, "webp", quality=50).data))
    big = cv2.imencode(".avif", np.zeros((2200, 2200, 3), np.uint8), [cv2.IMWRITE_AVIF_QUALITY, 10])[1].tobytes()
    assert image_dimensions(CODEC_AVIF, big) == (2200, 2200)
    with pytest.raises(ProtocolError, match="2200x2200"):
        decode_texture(TextureMessage(1, CODEC_AVIF, 64, 64, big))
    rng = np.random.default_rng(5)
    outcomes = set()
    for _ in range(300):                       # bytes flipped anywhere: a size, an error, or a picture
        data = bytearray(good.data)
        for i in rng.integers(0, len(data), rng.integers(1, 4)):
            data[i] ^= int(rng.integers(1, 256))
        try:
            back = decode_texture(TextureMessage(1, CODEC_AVIF, 256, 256, bytes(data)))
            assert back.shape == (256, 256, 3)
            outcomes.add("decoded")
        except ProtocolError:
            outcomes.add("refused")
    assert "refused" in outcomes


def test_declared_size_must_match_the_stream(face):
    small = encode_texture(face[:64, :48].copy(), 1, "webp", quality=70)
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
