"""demo.benchmarks.codec_transport: a real codec's packets (PyAV) published over a real Zenoh link through the
byte-counting relay cost more on the socket than in the bitstream, by a sane framing per packet."""
from __future__ import annotations

import numpy as np
import pytest

from demo.benchmarks import codec_transport
from demo.benchmarks.codecs import AMORTISE_S, CODECS, OPERATING_POINTS, Clip, available, measure_point


def moving_clip(n: int = 20, size: int = 96, fps: float = 25.0) -> Clip:
    """A textured disc drifting over a gradient, its mask the disc: enough for a codec to spend bits on."""
    yy, xx = np.mgrid[:size, :size]
    frames, masks = [], []
    for i in range(n):
        cx, cy = 30 + i, 40 + i // 2
        disc = (xx - cx) ** 2 + (yy - cy) ** 2 < 20 ** 2
        rgb = np.stack([(xx * 2 + i) % 256, (yy * 2) % 256, ((xx + yy) * 3) % 256], -1).astype(np.uint8)
        rgb[disc] = (np.array([200, 120, 90]) + 40 * np.sin((xx[disc] + yy[disc] + i) / 3)[:, None]).astype(np.uint8)
        frames.append(rgb)
        masks.append(disc)
    return Clip("moving", "a drifting disc", frames, masks, fps)


def test_h264_packets_cost_more_on_the_socket_than_in_the_bitstream():
    encoder, decoder, options = CODECS["H.264 (libx264)"]
    if available(encoder, decoder):
        pytest.skip(available(encoder, decoder))
    clip = moving_clip()
    with codec_transport.PacketLink() as link:
        point = measure_point(clip, encoder, decoder, options, 40_000, link)
        transport = codec_transport.link_figures(link)
    assert "error" not in point, point
    seconds = len(clip.frames) / clip.fps
    bitstream_bytes = point["bitrate_bps"] * seconds / 8
    assert point["packets"] == point["packets_received"] == len(clip.frames)      # one packet per frame
    assert point["socket_bytes"] > bitstream_bytes
    assert 5 <= point["framing_bytes_per_packet"] <= 60
    assert point["socket_bytes"] == pytest.approx(bitstream_bytes + point["packets"] *
                                                  point["framing_bytes_per_packet"])
    assert point["socket_bps"] > point["bitrate_bps"] and point["socket_60s_bps"] > point["bitrate_60s_bps"]
    assert point["key_frame_bytes"] < point["socket_key_frame_bytes"] < point["key_frame_bytes"] + 60
    assert point["socket_60s_bps"] == pytest.approx(
        8 * (point["socket_bytes"] - point["socket_key_frame_bytes"]) / seconds
        + 8 * point["socket_key_frame_bytes"] / AMORTISE_S)
    assert transport["setup_up_bytes"] > 0 and transport["setup_down_bytes"] > 0 and transport["connections"] == 1


def test_svt_av1_crf63_is_a_named_point_with_its_own_rate_control():
    encoder, decoder, _ = CODECS["AV1 (libsvtav1)"]
    if available(encoder, decoder):
        pytest.skip(available(encoder, decoder))
    points = OPERATING_POINTS["AV1 (libsvtav1)"]
    assert points["crf63"][0]["crf"] == "63" and points["crf63"][1] == 0    # no bitrate: CRF decides
    clip = moving_clip(n=12, size=128)
    with codec_transport.PacketLink() as link:
        point = measure_point(clip, encoder, decoder, *points["crf63"], link)
    assert "error" not in point, point
    assert point["packets_received"] == len(clip.frames) and point["socket_bps"] > point["bitrate_bps"]


def test_ours_on_the_socket_counts_framing_per_frame_and_the_texture_once():
    frames = [bytes([i % 7]) * (3 + i % 4) for i in range(25)]
    texture = bytes(range(256)) * 20                       # 5120 B: above Zenoh's shared-memory threshold
    ours = codec_transport.ours_on_socket(frames, texture, seconds=1.0, amortise_s=60.0)
    payload = sum(map(len, frames))
    assert ours["packets_received"] == ours["packets"] == 26
    assert 5 <= ours["framing_bytes_per_packet"] <= 60
    assert ours["parameters_socket_bps"] == pytest.approx(8 * (payload + 25 * ours["framing_bytes_per_packet"]))
    assert len(texture) < ours["texture_socket_bytes"] < len(texture) + 60
    assert ours["socket_bps"] == pytest.approx(ours["parameters_socket_bps"] + 8 * ours["texture_socket_bytes"] / 60)
