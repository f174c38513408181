"""The protocol version 2 golden vectors (golden_vectors.json, made by protocol_golden_gen.py) hold both ways: the
hex decodes to the listed values, and the values encode to the very same bytes; decoding each coded sequence
gives the listed quantised values, capture times and the deviations the README's nominal-time rule implies."""
import json
import os

import numpy as np
import pytest

from common.appearance import AppearanceModel

from protocol import (VERSION, AppearanceMessage, FrameKind, FramesMessage, InfoMessage, ParameterDecoder, ParameterEncoder,
                      ProtocolError, SceneMessage, StatsMessage, TextureMessage, check_info, decode_message,
                      encode_message)
from protocol.quantiser import Quantiser, QuantiserEntry
from protocol.messages import CODEC_AV1
from protocol.scene_video import SceneDecoder, av1_dimensions
from protocol.texture import decode_scene, decode_texture, image_dimensions
from protocol_material import nominal_ns, report_fields

GOLDEN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "golden_vectors.json")
SEQUENCES = ("frame_sequence", "bundle_sequence", "motion_sequence")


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
                       f["intra_period"], tuple(f["texture_size"]), f["first_capture_ns"], f["protocol_version"],
                       tuple(f["scene_size"]), f["appearance_modes"], f["scene_motion"])


def test_version(golden):
    assert golden["protocol_version"] == VERSION == 2


@pytest.mark.parametrize("name", ["info", "info_24fps", "info_motion"])
def test_info_both_ways(golden, name):
    g = golden[name]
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


def test_scene_both_ways(golden):
    g, f = golden["scene"], golden["scene"]["fields"]
    msg = SceneMessage(f["epoch"], f["number"], f["codec"], f["width"], f["height"], tuple(f["params"]),
                       bytes.fromhex(f["data_hex"]), f["first_seq"], f["key"])
    assert encode_message(msg).hex() == g["hex"]
    back = decode_message(bytes.fromhex(g["hex"]))
    assert back == msg and back.first_seq == 250 and back.is_key
    assert decode_scene(back).shape == (f["height"], f["width"], 3)


def test_scene_chain_both_ways(golden):
    """An AV1 key scene and a refresh predicted from it: the bytes both ways, the key's sequence header declares
    the message's size, the refresh decodes only after the key, and it shows the change."""
    messages = []
    for g in golden["scene_chain"]:
        f = g["fields"]
        msg = SceneMessage(f["epoch"], f["number"], f["codec"], f["width"], f["height"], tuple(f["params"]),
                           bytes.fromhex(f["data_hex"]), f["first_seq"], f["key"])
        assert encode_message(msg).hex() == g["hex"] and decode_message(bytes.fromhex(g["hex"])) == msg
        messages.append(msg)
    key, refresh = messages
    assert key.codec == CODEC_AV1 and key.is_key and not refresh.is_key and refresh.key == key.number
    assert av1_dimensions(key.data) == (16, 16) and av1_dimensions(refresh.data) is None
    scenes = SceneDecoder()
    assert scenes.offer(refresh) == [] and scenes.waiting
    (m1, first), (m2, second) = scenes.offer(key)
    assert (m1.number, m2.number) == (2, 3) and not scenes.waiting
    assert first.shape == second.shape == (16, 16, 3)
    assert first[12, 4, 2] < 100 < second[12, 4, 2]          # the refresh's blue square, not in the key


@pytest.mark.parametrize("name", ["appearance", "appearance_withdrawn", "appearance_scaled"])
def test_appearance_both_ways(golden, name):
    g, f = golden[name], golden[name]["fields"]
    msg = AppearanceMessage(f["epoch"], f["number"], f["first_seq"], f["codec"], f["width"], f["height"],
                            tuple(f["gains"]), bytes.fromhex(f["data_hex"]), f["convention"], f["mode_scale"])
    assert encode_message(msg).hex() == g["hex"]
    back = decode_message(bytes.fromhex(g["hex"]))
    assert back == msg
    if name == "appearance":
        assert back.picture_size == (16, 8) and decode_texture(back).shape == (8, 16, 3)
    elif name == "appearance_scaled":          # 3 modes of 4 x 4 in one block of 2 x 2 beside the 8 x 8 mean
        assert back.mode_scale == 2 and back.picture_size == (16, 8)
        model = AppearanceModel.from_picture(decode_texture(back), back.gains, back.convention, back.mode_scale)
        assert model.modes.shape == (3, 8, 8, 3)
        assert model.modes[0].mean() > 10 and model.modes[1].mean() < -2 and abs(model.modes[2].mean()) < 1.5
    else:
        assert back.withdrawn and back.n_modes == 0


@pytest.mark.parametrize("name", ["stats", "stats_announcing"])
def test_stats_both_ways(golden, name):
    g, f = golden[name], golden[name]["fields"]
    msg = StatsMessage(**{k: v for k, v in f.items() if k != "check"})
    assert msg.signed(g["epoch"]).check == f["check"]
    assert encode_message(msg.signed(g["epoch"])).hex() == g["hex"]
    back = decode_message(bytes.fromhex(g["hex"]))
    assert back == msg.signed(g["epoch"]) and back.matches(g["epoch"]) and not back.matches(g["epoch"] + 1)
    assert len(bytes.fromhex(g["hex"])) == (28 if name == "stats_announcing" else 24)
    assert (back.scene, back.appearance) == ((3, 1) if name == "stats_announcing" else (None, None))


def test_v1_message_is_refused(golden):
    with pytest.raises(ProtocolError, match=golden["v1_refused"]["reason"]):
        decode_message(bytes.fromhex(golden["v1_refused"]["hex"]))


def test_sequences_cover_what_the_readme_promises(golden):
    single = [f for m in golden["frame_sequence"]["messages"] for f in m["frames"]]
    assert "".join(f["kind"][0] for f in single) == "ipppplli" + "p" * 11 + "ip"   # periodic intra at 19
    assert [m["states_seq"] for m in golden["frame_sequence"]["messages"][4:8]] == [False, True, False, True]
    deviations = [f["deviation_ms"] for f in single]
    assert min(deviations) < -2 and 2 < max(deviations[1:8]) and max(deviations) > 3000     # early, late, a stall
    assert any(0 < f["capture_ns_in"] - f["capture_ns"] <= 2_000_000 for f in single)     # within the tolerance
    bundles = golden["bundle_sequence"]["messages"]
    assert [m["count"] for m in bundles] == [4] * 7 + [2]
    assert [f["kind"][0] for f in bundles[2]["frames"]] == ["i", "p", "l", "i"]     # lost, then intra mid-bundle
    assert bundles[1]["frames"][2]["request_intra_before"] and bundles[1]["frames"][2]["kind"] == "predicted"


@pytest.mark.parametrize("name", SEQUENCES)
def test_coded_sequence_decodes_to_the_listed_values(golden, name):
    seq_doc = golden[name]
    info = decode_message(bytes.fromhex(golden[seq_doc["info"]]["hex"]))
    dec, previous = ParameterDecoder(info), None
    for m in seq_doc["messages"]:
        msg = decode_message(bytes.fromhex(m["hex"]))
        assert msg == FramesMessage(m["seq_low"], m["count"], m["check"], bytes.fromhex(m["coded_hex"]))
        assert msg == FramesMessage.make(info.epoch, m["seq"], m["count"], bytes.fromhex(m["coded_hex"]))
        assert dec.states_seq(msg) == m["states_seq"]
        seq = dec.resolve(msg)
        assert seq == m["seq"]
        entries = dec.decode(msg, seq)
        assert len(entries) == m["count"]
        for e, f in zip(entries, m["frames"]):
            assert e.seq == f["seq"] and e.kind is FrameKind(f["kind"]) and e.capture_ns == f["capture_ns"]
            nominal = nominal_ns(info, e.seq, e.kind, previous)                 # README 'Capture time'
            assert e.capture_ns - nominal == f["deviation_ms"] * 1_000_000
            error = abs(f["capture_ns_in"] - e.capture_ns)
            assert error <= 2_000_000 and (f["deviation_ms"] == 0 or error <= 500_000)
            previous = e.capture_ns
            if f["q"] is None:
                assert e.q is None and e.kind is FrameKind.LOST
            else:
                assert e.q.tolist() == f["q"]
                assert dec.dequantise(e).tolist() == f["params"]          # bit-identical float64
            assert report_fields(dec.report) == m["report"]
    assert dec.frames_missing == dec.frames_skipped == dec.frames_stale == 0


def report_of(fields: dict | None):
    """The report a message of the vectors carries, made from its listed values."""
    return None if fields is None else StatsMessage(**fields)


@pytest.mark.parametrize("name", SEQUENCES)
def test_listed_values_encode_to_the_same_bytes(golden, name):
    seq_doc = golden[name]
    info = info_from_fields(golden[seq_doc["info"]]["fields"])
    enc = ParameterEncoder(info, seq_doc["bundle"])
    for m in seq_doc["messages"]:
        for f in m["frames"]:
            if f["request_intra_before"]:
                enc.request_intra()
            coded = enc.add(None if f["q"] is None else np.array(f["q"], np.int64), f["capture_ns_in"])
            assert (coded.seq, coded.kind.value, coded.capture_ns) == (f["seq"], f["kind"], f["capture_ns"])
        assert encode_message(enc.flush(report_of(m["report"]))).hex() == m["hex"]
