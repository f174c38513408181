"""Regenerate tests/protocol/golden_vectors.json: `python tests/protocol/protocol_golden_gen.py`.

Only do this deliberately, for a new protocol version: the file is the interoperability reference that
another implementation is checked against (test_protocol_golden.py verifies it both ways).
"""
import json
import os
import sys

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))

from common.params import PAPER_AUS  # noqa: E402
from protocol.messages import (CODEC_JPEG, VERSION, InfoMessage, StatsMessage, TextureMessage,  # noqa: E402
                               encode_message)
from protocol.parameter_coder import ParameterDecoder, ParameterEncoder  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "golden_vectors.json")
T0 = 1_700_000_000_000_000_000


def info_fields(m: InfoMessage) -> dict:
    return {"protocol_version": m.protocol_version, "epoch": m.epoch, "model_id": m.model_id,
            "model_checksum": m.model_checksum, "au_names": list(m.au_names), "shape_names": list(m.shape_names),
            "shape": list(m.shape), "shape_hex": [float(v).hex() for v in m.shape],
            "quantiser": [{"step": e.step, "step_hex": float(e.step).hex(), "limit": e.limit,
                           "predictor": e.predictor, "intra_order": e.intra_order} for e in m.quantiser.entries],
            "image_size": list(m.image_size), "fps": m.fps, "intra_period": m.intra_period,
            "texture_size": list(m.texture_size)}


def main():
    info = InfoMessage.create(PAPER_AUS, (512, 384), 25.0, ("head_height", "mouth_width"), (0.0625, -0.125),
                              intra_period=4, epoch=0x0A1B2C3D)
    tiny = np.zeros((8, 8, 3), np.uint8)
    tiny[2:6, 2:6] = (255, 128, 0)
    jpeg = cv2.imencode(".jpg", tiny, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    texture = TextureMessage(info.epoch, CODEC_JPEG, 8, 8, jpeg)
    stats = StatsMessage(41, info.epoch, 34.5, 0.96875, 1234.5, 3.25, 6, 0x02)

    # a short coded sequence: I P P P | I P lost | I P P, one large residual (escape) at frame 2
    rng = np.random.default_rng(2024)
    q = info.quantiser.quantise([0.05, -0.1, 0.02, 0.01, 0.2, -0.1, 0.3, 0.1, 0.0, 0.05, -0.02, 0.1])
    frames, enc, dec = [], ParameterEncoder(info), ParameterDecoder(info)
    for k in range(10):
        q = q + rng.integers(-3, 4, q.shape)
        if k == 2:
            q[6] += 200
        lost = k == 6
        force = k == 7
        msg = enc.encode(None if lost else q, force_intra=force, capture_ns=T0 + 40_000_000 * k, face_lost=lost)
        out = dec.decode_q(msg)
        assert (out is None) == lost and (lost or np.array_equal(out, q))
        frames.append({"hex": encode_message(msg).hex(), "seq": msg.seq, "epoch": msg.epoch,
                       "capture_ns": msg.capture_ns, "flags": msg.flags, "intra_pos": msg.intra_pos,
                       "coded_hex": msg.coded.hex(), "face_lost": lost, "force_intra": force,
                       "q": None if lost else [int(x) for x in q],
                       "params": None if lost else [float(x) for x in info.quantiser.dequantise(q)]})
    doc = {
        "about": "mbvp wire protocol golden vectors (protocol/README.md); regenerate only deliberately with "
                 "python tests/protocol/protocol_golden_gen.py",
        "protocol_version": VERSION,
        "info": {"hex": encode_message(info).hex(), "fields": info_fields(info)},
        "texture": {"hex": encode_message(texture).hex(),
                    "fields": {"epoch": texture.epoch, "convention": texture.convention, "codec": texture.codec,
                               "width": texture.width, "height": texture.height, "data_hex": texture.data.hex()}},
        "stats": {"hex": encode_message(stats).hex(),
                  "fields": {"seq": stats.seq, "epoch": stats.epoch, "psnr_db": stats.psnr_db, "ssim": stats.ssim,
                             "residual_energy": stats.residual_energy, "encoder_ms": stats.encoder_ms,
                             "iterations": stats.iterations, "flags": stats.flags}},
        "frame_sequence": {"info": "the info above", "frames": frames},
    }
    with open(OUT, "w") as fh:
        json.dump(doc, fh, indent=1)
        fh.write("\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
