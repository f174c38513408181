"""The texture message's convention at the decoder (common.texture_space; protocol/README.md, "Texture
coordinates"): a convention-2 texture draws the open mouth's interior from the texture, a convention-1 texture
(earlier encoders) is still drawn, the mouth a black hole, and an unknown convention is rejected with its
reason while the decoder carries on - real messages, real rendering, no network."""
import struct
import zlib

import cv2
import numpy as np
import pytest

from common.candide import INNER_LIP_LOWER, INNER_LIP_UPPER
from common.projection import FaceShape
from common.warp import Normaliser
from decoder.codec import Decoder, RenderedFrame, TextureArrived
from protocol.messages import (HEADER, TEXTURE_CONVENTIONS, InfoMessage, ProtocolError, decode_message,
                               encode_message)
from protocol.parameter_coder import ParameterEncoder
from protocol.texture import encode_texture

SIZE = 256
AUS = ("jaw_drop",)
SKIN, INTERIOR = (90, 160, 60), (230, 40, 40)
P_OPEN = np.array([0, 0, 0, 0, 0, 0, 0.8])          # frontal, the mouth wide open


def texture(convention, size=256):
    """SKIN everywhere, INTERIOR on the mouth triangles' texels of `convention`'s texture space (none in 1)."""
    n = Normaliser((size, size), convention=convention)
    rgb = np.empty((size, size, 3), np.uint8)
    rgb[:] = SKIN
    mouth = np.isin(n.triangles[n.triangle], INNER_LIP_UPPER + INNER_LIP_LOWER).all(1)
    rgb[n.rows[mouth], n.cols[mouth]] = INTERIOR
    return rgb


def session(texture_bytes):
    """info, texture and one intra frame (P_OPEN) as message bytes; the frame's dequantised parameters."""
    info = InfoMessage.create(AUS, (SIZE, SIZE), 25.0, texture_size=(256, 256), first_capture_ns=1_000_000_000)
    coder = ParameterEncoder(info)
    q = info.quantiser.quantise(P_OPEN)
    coder.add(q, 1_000_000_000)
    return info, [encode_message(info), texture_bytes(info), encode_message(coder.flush())], \
        info.quantiser.dequantise(q)


def decode_all(messages):
    with Decoder() as dec:
        out = [item for m in messages for item in dec.decode(m)] + dec.flush()
        return out, dec.report


def mouth_opening(params):
    """Pixels well inside the inner lip contour at `params`."""
    uv = FaceShape(None, AUS).project(params, SIZE, SIZE)
    hole = np.zeros((SIZE, SIZE), np.uint8)
    contour = [*INNER_LIP_UPPER, *INNER_LIP_LOWER[-2:0:-1]]          # 89 82 87 81 88 83 40 84
    cv2.fillPoly(hole, [np.round(uv[contour] - 0.5).astype(np.int32)], 1)
    return cv2.erode(hole, np.ones((3, 3), np.uint8)).astype(bool)


@pytest.mark.parametrize("convention", TEXTURE_CONVENTIONS)
def test_each_convention_is_drawn_as_documented(convention):
    _, messages, params = session(lambda info: encode_message(encode_texture(texture(convention), info.epoch,
                                                                             "webp", 100, convention=convention)))
    assert decode_message(messages[1]).convention == convention
    out, report = decode_all(messages)
    arrived = [x for x in out if isinstance(x, TextureArrived)]
    frames = [x for x in out if isinstance(x, RenderedFrame)]
    assert len(arrived) == 1 and arrived[0].convention == convention and not report.rejected
    assert len(frames) == 1 and np.allclose(frames[0].frame.params, params)
    rgb, mask = frames[0].rgb, frames[0].mask
    hole = mouth_opening(params)
    assert hole.sum() > 100
    skin = mask & ~cv2.dilate(hole.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert np.abs(rgb[skin].astype(int) - SKIN).max() <= 12          # the face: the texture's skin
    if convention == 2:      # the open mouth is drawn, from the texture's mouth interior
        assert mask[hole].all()
        assert (np.abs(rgb[hole].astype(int) - INTERIOR).max(-1) <= 40).mean() > 0.9
    else:                    # the closed-mouth texture space of earlier encoders: the mouth is a black hole
        assert not mask[hole].any() and not rgb[hole].any()


def test_an_unknown_convention_is_rejected_and_the_decoder_carries_on():
    def forged(info):                # a valid texture message with convention byte 7, CRC recomputed
        good = bytearray(encode_message(encode_texture(texture(2), info.epoch, "webp", 90)))
        good[HEADER.size + 4] = 7
        body = bytes(good[:-4])
        return body + struct.pack("<I", zlib.crc32(body))

    _, messages, params = session(forged)
    with pytest.raises(ProtocolError, match="unknown texture convention 7"):
        decode_message(messages[1])
    out, report = decode_all(messages)
    assert not any(isinstance(x, TextureArrived) for x in out)
    assert any("unknown texture convention 7" in r for r in report.rejected), report.rejected
    frames = [x for x in out if isinstance(x, RenderedFrame)]
    assert len(frames) == 1 and frames[0].mask.any()               # still drawn (untextured: mid grey)
    assert np.abs(frames[0].rgb[frames[0].mask].astype(int) - 128).max() <= 1
