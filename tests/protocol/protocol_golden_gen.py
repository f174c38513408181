"""Regenerate tests/protocol/golden_vectors.json (protocol version 2): `python tests/protocol/protocol_golden_gen.py`.

Only do this deliberately, for a new protocol version: the file is the interoperability reference that another
implementation is checked against (test_protocol_golden.py verifies it both ways). Two coded sequences: one frame
per message (25 fps) and bundles of 4 (24 fps); `SINGLE` and `BUNDLED` list what each frame is there to cover.
"""
import dataclasses
import json
import os
import sys

import cv2
import numpy as np

sys.path[:0] = [os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."),
                os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")]

from common.params import PAPER_AUS  # noqa: E402
from protocol.messages import (CODEC_AV1, CODEC_JPEG, VERSION, AppearanceMessage, InfoMessage, SceneMessage,  # noqa: E402
                               StatsMessage, TextureMessage, encode_message)
from protocol.parameter_coder import FrameKind, ParameterDecoder, ParameterEncoder  # noqa: E402
from protocol_material import nominal_ns, report_fields  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "golden_vectors.json")
T0 = 1_700_000_000_000_000_000           # info's first capture time (Unix ns) of the single-frame sequence
T1 = 1_700_000_100_000_000_000           # ... of the bundled one
T2 = 1_700_000_200_000_000_000           # ... of the one with appearance coefficients and scene motion
MS = 1_000_000

# A protocol version 1 message (the v1 README's worked `stats` example): a v2 decoder must refuse it.
V1_STATS_HEX = "4d42565001041b000000290000003d2c1b0a00000a420000783f00509a440000504006000245e62b26"

# One frame per message, 25 fps, intra period 12. Per frame: (what it covers, face lost, capture offset in ms
# from the nominal T0 + 40 ms k, request an intra frame before it, a large residual on jaw_drop). The encoder codes
# a deviation only past 2 ms (TIME_TOLERANCE_MS) from the frame's nominal time.
SINGLE = [
    ("intra, the session's first frame (states its number); 0.2 ms late: on time", False, 0.2),
    ("predicted, 1.5 ms late: within the tolerance, on time", False, 1.5),
    ("predicted, 4.6 ms late: a deviation of +5 ms", False, 4.6),
    ("predicted, 3.6 ms early (-4 ms); jaw_drop jumps 150 steps (the residual's Exp-Golomb escape)", False, 1.4,
     "escape"),
    ("predicted, on time", False, 1.0),
    ("face lost right after a face: its message states its number (the 'stated' bit 1)", True, 1.0),
    ("face lost again: not stated (the 'stated' bit 0); 1.5 ms late: on time", True, 2.5),
    ("intra, the face found again; 3 ms late against its absolute nominal time", False, 3.2),
    ("predicted, a multi-second stall: captured 3500 ms after its nominal time", False, 3503.2),
    ("predicted, on time after the stall", False, 3503.2),
    ("predicted, 3 ms late", False, 3506.0),
    ("predicted, 3 ms early", False, 3503.0),
    ("predicted", False, 3503.0),
    ("predicted", False, 3503.0),
    ("predicted", False, 3503.0),
    ("predicted", False, 3503.0),
    ("predicted", False, 3503.0),
    ("predicted", False, 3503.0),
    ("predicted, the 11th after the intra frame: the last the intra period allows", False, 3503.0),
    ("intra, periodic (intra period 12); the stall shows in its absolute deviation, +3503 ms", False, 3503.0),
    ("predicted", False, 3503.0),
]

# One frame per message, 25 fps: 12 parameters, 2 appearance coefficients, 4 scene motion values per frame.
MOTION = [
    ("intra, the session's first frame (states its number)", False, 0.0),
    ("predicted", False, 0.0),
    ("predicted, 3 ms late", False, 3.0),
    ("predicted", False, 3.0),
    ("face lost right after a face (states its number)", True, 3.0),
    ("intra, the face found again", False, 3.0),
    ("predicted", False, 3.0),
]

# Bundles of 4, 24 fps, intra period 12. Per message: its frames as (what it covers, face lost, capture offset in
# ms from the nominal T1 + k / 24 s, request an intra frame before it).
BUNDLED = [
    [("intra, first (states its number)", False, 0.0), ("predicted, 3 ms late", False, 3.0),
     ("predicted, on time", False, 3.0), ("predicted, 4 ms early", False, -1.0)],
    [("predicted", False, -1.0), ("predicted", False, -1.0),
     ("predicted: an intra frame was requested before it, deferred to the next message", False, -1.0, "request"),
     ("predicted", False, -1.0)],
    [("intra, the requested one, opening its message", False, 0.0), ("predicted", False, 0.0),
     ("face lost in mid-bundle (no 'stated' bit: not a message's first frame)", True, 0.0),
     ("intra in mid-bundle, the face found again", False, 0.0)],
    [("predicted", False, 0.0), ("predicted, 1.8 ms late: within the tolerance, on time", False, 1.8),
     ("predicted", False, 0.0), ("predicted", False, 0.0)],
    [("predicted", False, 0.0)] * 3 + [("predicted, 8 frames after the intra frame", False, 0.0)],
    [("intra, periodic: 9 + 4 frames would pass the intra period 12", False, 0.0), ("predicted", False, 0.0),
     ("predicted", False, 0.0), ("predicted, 5 ms late", False, 5.0)],
    [("face lost, first in its message, after a face: states its number", True, 5.0),
     ("face lost", True, 5.0), ("intra, the face found again; 5 ms late against its absolute nominal time", False, 5.0),
     ("predicted", False, 5.0)],
    [("predicted", False, 5.0), ("predicted; the last message, flushed with 2 frames", False, 5.0)],
]


def info_fields(m: InfoMessage) -> dict:
    return {"protocol_version": m.protocol_version, "epoch": m.epoch, "model_id": m.model_id,
            "model_checksum": m.model_checksum, "au_names": list(m.au_names), "shape_names": list(m.shape_names),
            "shape": list(m.shape), "shape_hex": [float(v).hex() for v in m.shape],
            "quantiser": [{"step": e.step, "step_hex": float(e.step).hex(), "limit": e.limit,
                           "predictor": e.predictor, "intra_order": e.intra_order} for e in m.quantiser.entries],
            "image_size": list(m.image_size), "fps": m.fps, "intra_period": m.intra_period,
            "texture_size": list(m.texture_size), "first_capture_ns": m.first_capture_ns,
            "scene_size": list(m.scene_size), "appearance_modes": m.appearance_modes,
            "scene_motion": m.scene_motion}


def appearance_fields(m: AppearanceMessage) -> dict:
    return {"epoch": m.epoch, "number": m.number, "first_seq": m.first_seq, "convention": m.convention,
            "codec": m.codec, "width": m.width, "height": m.height, "gains": list(m.gains), "mode_scale": m.mode_scale,
            "data_hex": m.data.hex()}


def coded_sequence(info: InfoMessage, bundle: int, messages, t0: int, seed: int, reports=None) -> dict:
    """Code `messages` (lists of frame rows as in SINGLE/BUNDLED) and decode them back; the vectors of each.
    `reports`: {message index: the encoder's report that message carries}."""
    reports = reports or {}
    rng = np.random.default_rng(seed)
    start = [0.05, -0.1, 0.02, 0.01, 0.2, -0.1, 0.3, 0.1, 0.0, 0.05, -0.02, 0.1, 12.0, -7.0, 1.5, -0.5, 3.0, 0.0]
    q = info.quantiser.quantise(start[:info.n_coded])
    enc, dec = ParameterEncoder(info, bundle), ParameterDecoder(info)
    out, frames, k = [], [], 0
    for rows in messages:
        first = len(frames)
        for note, lost, offset_ms, *extra in rows:
            q = np.clip(q + rng.integers(-3, 4, q.shape), -info.quantiser.limits, info.quantiser.limits)
            if "escape" in extra:
                q[6] += 150
            if "request" in extra:
                enc.request_intra()
            capture_in = t0 + int(round(k * info.frame_ns)) + int(round(offset_ms * MS))
            coded = enc.add(None if lost else q.copy(), capture_in)
            nominal = nominal_ns(info, coded.seq, coded.kind, frames[-1]["capture_ns"] if k else None)
            frames.append({"note": note, "seq": coded.seq, "kind": coded.kind.value,
                           "deviation_ms": (coded.capture_ns - nominal) // MS,
                           "request_intra_before": "request" in extra,
                           "q": None if lost else [int(x) for x in q],
                           "params": None if lost else [float(x) for x in info.quantiser.dequantise(q)],
                           "capture_ns_in": capture_in, "capture_ns": coded.capture_ns})
            k += 1
        report = reports.get(len(out))
        msg = enc.flush(report)
        seq = dec.resolve(msg)
        entries = dec.decode(msg, seq)
        for f, e in zip(frames[first:], entries):
            assert e.kind.value == f["kind"] and e.capture_ns == f["capture_ns"]
            assert (e.q is None) == (f["q"] is None) and (e.q is None or e.q.tolist() == f["q"])
        assert dec.report == report
        out.append({"hex": encode_message(msg).hex(), "seq": seq, "count": msg.count, "seq_low": msg.seq_low,
                    "check": msg.check, "coded_hex": msg.coded.hex(), "states_seq": dec.states_seq(msg),
                    "frames": frames[first:], "report": report_fields(report)})
    assert dec.frames_missing == dec.frames_skipped == 0
    return {"bundle": bundle, "messages": out}


def main():
    info = InfoMessage.create(PAPER_AUS, (512, 384), 25.0, ("head_height", "mouth_width"), (0.0625, -0.125),
                              intra_period=12, epoch=0x0A1B2C3D, first_capture_ns=T0, scene_size=(8, 8))
    info24 = InfoMessage.create(PAPER_AUS, (640, 480), 24.0, intra_period=12, texture_size=(0, 0),
                                epoch=0x5EED0002, first_capture_ns=T1, appearance_modes=2)
    # a session with a scene, 2 appearance coefficients and the scene's motion (4 values) per frame
    info_motion = InfoMessage.create(PAPER_AUS, (320, 240), 25.0, intra_period=12, epoch=0x3C0FFEE5,
                                     first_capture_ns=T2, scene_size=(320, 240), appearance_modes=2, scene_motion=4)
    tiny = np.zeros((8, 8, 3), np.uint8)
    tiny[2:6, 2:6] = (255, 128, 0)
    jpeg = cv2.imencode(".jpg", tiny, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    texture = TextureMessage(info.epoch, CODEC_JPEG, 8, 8, jpeg, 2)
    scene = SceneMessage(info.epoch, 1, CODEC_JPEG, 8, 8, (0.0, 0.25, -0.125, 0.5, -0.75, 0.0625) + (0.0,) * 6, jpeg,
                         first_seq=250)
    # an AV1 chain of two 16 x 16 scenes: key frame (scene 2) and a refresh predicted from it (scene 3)
    from protocol.scene_video import SceneChainEncoder
    first = np.zeros((16, 16, 3), np.uint8)
    first[4:12, 4:12] = (255, 128, 0)
    second = first.copy()
    second[8:16, 0:8] = (0, 64, 255)
    chain = SceneChainEncoder(16, 16, 30)
    key_data, delta_data = chain.encode(first)[0], chain.encode(second)[0]
    chain.close()
    pose = (0.0, 0.25, -0.125, 0.5, -0.75, 0.0625) + (0.0,) * 6
    chain_scenes = [SceneMessage(info.epoch, 2, CODEC_AV1, 16, 16, pose, key_data, 300, 2),
                    SceneMessage(info.epoch, 3, CODEC_AV1, 16, 16, pose, delta_data, 400, 2)]
    tiles = np.zeros((8, 16, 3), np.uint8)          # a mean and one mode (128 + mode / gain)
    tiles[:, :8] = (200, 150, 120)
    tiles[:, 8:] = 128
    tiles[2:6, 10:14] = (160, 140, 130)
    tiles_jpeg = cv2.imencode(".jpg", tiles, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    appearance = AppearanceMessage(info24.epoch, 0, 120, CODEC_JPEG, 8, 8, (0.25,), tiles_jpeg, 2)
    withdrawal = AppearanceMessage(info24.epoch, 1, 600, 0, 0, 0, ())
    scaled_tiles = np.full((8, 16, 3), 128, np.uint8)   # a mean, then 3 modes of 4 x 4 in a block of 2 x 2 (one unused)
    scaled_tiles[:, :8] = (90, 120, 200)
    scaled_tiles[0:4, 8:12] = 160
    scaled_tiles[0:4, 12:16] = 100
    scaled_tiles[4:8, 8:12] = (140, 128, 116)
    scaled_jpeg = cv2.imencode(".jpg", scaled_tiles, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    scaled = AppearanceMessage(info24.epoch, 2, 720, CODEC_JPEG, 8, 8, (0.5, 0.25, 0.125), scaled_jpeg, 2, 2)
    stats = StatsMessage(seq=24, frames=25, measured=23, lost=2, reinitialised=1, refreshed=0, psnr_mean_db=34.56,
                         psnr_min_db=29.1, ssim_mean=0.9375, encoder_ms_p50=3.25, encoder_ms_max=12.5,
                         iterations_mean=4.2).signed(info.epoch)
    stats_fields = {name: getattr(stats, name) for name in
                    ("seq", "frames", "measured", "lost", "reinitialised", "refreshed", "psnr_mean_db", "psnr_min_db",
                     "ssim_mean", "encoder_ms_p50", "encoder_ms_max", "iterations_mean", "check")}
    # the same report announcing scene 3 and appearance message 1 (a datagram link's encoder)
    announcing = dataclasses.replace(stats, scene=3, appearance=1).signed(info.epoch)
    announcing_fields = {**{name: getattr(announcing, name) for name in stats_fields}, "scene": 3, "appearance": 1}
    # reports in the stream: frames 0 ... 8 reported in frame 9's message; in the bundles, frames 0 ... 15 in
    # the message of frames 16 ... 19, announcing scene 3 and appearance message 1
    in_single = dataclasses.replace(stats, seq=8, frames=9, measured=7, lost=2, reinitialised=0, check=0)
    in_bundle = dataclasses.replace(stats, seq=15, frames=16, measured=15, lost=1, reinitialised=0, refreshed=1,
                                    check=0, scene=3, appearance=1)
    single = coded_sequence(info, 1, [[row] for row in SINGLE], T0, 2024, {9: in_single})
    bundled = coded_sequence(info24, 4, BUNDLED, T1, 2025, {4: in_bundle})
    motion = coded_sequence(info_motion, 1, [[row] for row in MOTION], T2, 2026)
    doc = {
        "about": "mbvp wire protocol version 2 golden vectors (protocol/README.md); regenerate only deliberately "
                 "with python tests/protocol/protocol_golden_gen.py",
        "protocol_version": VERSION,
        "info": {"hex": encode_message(info).hex(), "fields": info_fields(info)},
        "info_24fps": {"hex": encode_message(info24).hex(), "fields": info_fields(info24)},
        "info_motion": {"hex": encode_message(info_motion).hex(), "fields": info_fields(info_motion)},
        "texture": {"hex": encode_message(texture).hex(),
                    "fields": {"epoch": texture.epoch, "convention": texture.convention, "codec": texture.codec,
                               "width": texture.width, "height": texture.height, "data_hex": texture.data.hex()}},
        "scene": {"hex": encode_message(scene).hex(),
                  "fields": {"epoch": scene.epoch, "number": scene.number, "codec": scene.codec, "width": scene.width,
                             "height": scene.height, "params": list(scene.params), "data_hex": scene.data.hex(),
                             "first_seq": scene.first_seq, "key": scene.key}},
        "scene_chain": [{"hex": encode_message(m).hex(),
                         "fields": {"epoch": m.epoch, "number": m.number, "key": m.key, "codec": m.codec,
                                    "width": m.width, "height": m.height, "params": list(m.params),
                                    "data_hex": m.data.hex(), "first_seq": m.first_seq}} for m in chain_scenes],
        "appearance": {"hex": encode_message(appearance).hex(), "fields": appearance_fields(appearance)},
        "appearance_withdrawn": {"hex": encode_message(withdrawal).hex(), "fields": appearance_fields(withdrawal)},
        "appearance_scaled": {"hex": encode_message(scaled).hex(), "fields": appearance_fields(scaled)},
        "stats": {"hex": encode_message(stats).hex(), "epoch": info.epoch, "fields": stats_fields},
        "stats_announcing": {"hex": encode_message(announcing).hex(), "epoch": info.epoch, "fields": announcing_fields},
        "v1_refused": {"hex": V1_STATS_HEX, "reason": "unknown protocol version 1"},
        "frame_sequence": dict(info="info", **single),
        "bundle_sequence": dict(info="info_24fps", **bundled),
        "motion_sequence": dict(info="info_motion", **motion),
    }
    assert [f["kind"] for m in single["messages"] for f in m["frames"]].count(FrameKind.INTRA.value) == 3
    with open(OUT, "w") as fh:
        json.dump(doc, fh, indent=1)
        fh.write("\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
