"""The golden test vectors (golden_vectors.json, made by protocol_golden_gen.py) hold both ways: the hex
decodes to the listed values, and the values encode to the very same bytes."""
import json
import os

import numpy as np
import pytest

from protocol import (FrameMessage, InfoMessage, ParameterDecoder, ParameterEncoder, StatsMessage, TextureMessage,
                      check_info, decode_message, encode_message)
from protocol.quantiser import Quantiser, QuantiserEntry
from protocol.texture import decode_texture, image_dimensions

GOLDEN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "golden_vectors.json")


@pytest.fixture(scope="module")
def golden():
    with open(GOLDEN) as fh:
        return json.load(fh)


def info_from_fields(f) -> InfoMessage:
    assert all(float.fromhex(e["step_hex"]) == e["step"] for e in f["quantiser"])
    q = Quantiser([QuantiserEntry(float.fromhex(e["step_hex"]), e["limit"], e["predictor"], e["intra_order"])
                   for e in f["quantiser"]])
    return InfoMessage(f["epoch"], f["model_id"], f["model_checksum"], tuple(f["au_names"]), tuple(f["shape_names"]),
                       tuple(float.fromhex(h) for h in f["shape_hex"]), q, tuple(f["image_size"]), f["fps"],
                       f["intra_period"], tuple(f["texture_size"]), f["protocol_version"])


def test_info_both_ways(golden):
    g = golden["info"]
    info = info_from_fields(g["fields"])
    assert encode_message(info).hex() == g["hex"]
    assert decode_message(bytes.fromhex(g["hex"])) == info
    check_info(info)          # made for the shipped model


def test_texture_both_ways(golden):
    g, f = golden["texture"], golden["texture"]["fields"]
    msg = TextureMessage(f["epoch"], f["codec"], f["width"], f["height"], bytes.fromhex(f["data_hex"]), f["convention"])
    assert encode_message(msg).hex() == g["hex"]
    back = decode_message(bytes.fromhex(g["hex"]))
    assert back == msg and image_dimensions(back.codec, back.data) == (8, 8)
    assert decode_texture(back).shape == (8, 8, 3)


def test_stats_both_ways(golden):
    g, f = golden["stats"], golden["stats"]["fields"]
    msg = StatsMessage(f["seq"], f["epoch"], f["psnr_db"], f["ssim"], f["residual_energy"], f["encoder_ms"],
                       f["iterations"], f["flags"])
    assert encode_message(msg).hex() == g["hex"]
    assert decode_message(bytes.fromhex(g["hex"])) == msg


def test_frame_sequence_both_ways(golden):
    info = decode_message(bytes.fromhex(golden["info"]["hex"]))
    frames = golden["frame_sequence"]["frames"]
    assert [f["flags"] & 3 for f in frames] == [1, 0, 0, 0, 1, 0, 2, 1, 0, 0]   # I P P P I P lost I P P
    enc, dec = ParameterEncoder(info), ParameterDecoder(info)
    for f in frames:
        msg = decode_message(bytes.fromhex(f["hex"]))
        assert msg == FrameMessage(f["seq"], f["epoch"], f["capture_ns"], f["flags"], f["intra_pos"],
                                   bytes.fromhex(f["coded_hex"]))
        q = dec.decode_q(msg)
        if f["face_lost"]:
            assert q is None
            mine = enc.encode(None, capture_ns=f["capture_ns"], face_lost=True)
        else:
            assert q.tolist() == f["q"]
            assert info.quantiser.dequantise(q).tolist() == f["params"]     # bit-identical float64
            mine = enc.encode(np.array(f["q"], np.int64), force_intra=f["force_intra"], capture_ns=f["capture_ns"])
        assert encode_message(mine).hex() == f["hex"]
