"""Codec comparison: why model-based coding exists (paper Sec. I-II: a few hundred bit/s of animation
parameters against waveform codecs). The same frames through libx264, libx265, libsvtav1 and libvpx-vp9.

Each clip (a synthetic gentle sequence at 512x512 25 fps, and ../shared/data/franck.mp4 at 360x288 24 fps
when present) is encoded at several low bitrates with each codec's own average-bitrate rate control in a
low-delay, videophone-like setting (no B-frames, no look-ahead, one key frame), decoded back, and measured
over the face region (common.quality PSNR/SSIM over the face mask). For each codec we interpolate the
bitrate it needs to reach a target face-region PSNR/SSIM and divide it by our bitrate.

Our side ("ours") is measured here when the aggregator has nothing better: the parameters coded by the
real protocol coder (protocol.parameter_coder) plus the texture message (protocol.texture) amortised over
60 s, and the face-region quality of the model-based decoder's picture (common.renderer with the
dequantised parameters and the decoded texture). For the synthetic clip that uses the truth parameters
(tracking error excluded: an upper bound); for franck, per-frame dlib landmark fits (common.landmark_fit).
`run(quick, ours=..., targets=...)` accepts the loopback's figures instead; `progress`
(demo.benchmarks.progress) steps per clip made and per codec measured on it.

Each rate point is also measured at the socket (demo.benchmarks.codec_transport): the codec's packets, one
Zenoh put per frame with our frames key's QoS, through the byte-counting relay; "bits at equal face quality"
compares socket bytes with socket bytes (ours: the loopback's socket_bitrate_bps when given, else our coded
parameters and texture through the same link), the bitstream-only figures beside them. SVT-AV1 at CRF 63,
its lowest useful rate, is a named operating point besides the rate curve.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np

from common.scheduling import no_realtime
from demo.benchmarks import codec_transport
from demo.benchmarks.progress import Steps

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
FRANCK = os.path.join(ROOT, "..", "shared", "data", "franck.mp4")

AMORTISE_S = 60.0              # our texture, and each codec's first (key) frame, spread over a 60 s call
DEFAULT_TARGET = {"psnr_db": 30.0, "ssim": 0.90}   # issue 6's face-region PSNR target; SSIM of a fair picture
BITRATES_KBPS = (5, 10, 20, 40, 80, 160, 320)
QUICK_BITRATES_KBPS = (5, 20, 80, 320)
CLIP_SECONDS = {False: 10.0, True: 2.0}

# name -> (encoder, decoder, private options). Rate control through `bit_rate` (the generic
# AVCodecContext "b"): average bitrate for x264/x265/VP9; SVT-AV1 allows only CBR (rc=2) with its
# low-delay prediction structure (pred-struct=1). Low delay in each codec's own terms; one key frame.
CODECS: dict[str, tuple[str, str, dict]] = {
    "H.264 (libx264)": ("libx264", "h264", {"preset": "medium", "tune": "zerolatency"}),
    "H.265 (libx265)": ("libx265", "hevc", {"preset": "medium", "tune": "zerolatency",
                                             "x265-params": "log-level=error"}),
    "AV1 (libsvtav1)": ("libsvtav1", "libdav1d", {"preset": "8", "svtav1-params": "pred-struct=1:rc=2"}),
    "VP9 (libvpx-vp9)": ("libvpx-vp9", "libvpx-vp9", {"deadline": "realtime", "cpu-used": "6",
                                                       "lag-in-frames": "0", "row-mt": "1"}),
}
# Named operating points beside each codec's rate curve (not interpolated with it): name -> (options, bit_rate).
# SVT-AV1 at CRF 63, its lowest useful rate: in its low-delay structure (rc=0: CRF), and with the library's
# defaults (default preset, random-access structure with its look-ahead: not low delay), the setting the
# team's yardstick compares against.
OPERATING_POINTS: dict[str, dict[str, tuple[dict, int]]] = {
    "AV1 (libsvtav1)": {"crf63": ({"preset": "8", "crf": "63", "svtav1-params": "pred-struct=1:rc=0"}, 0),
                        "crf63, library defaults": ({"crf": "63"}, 0)},
}


@dataclass
class Clip:
    """Frames (RGB uint8) with their face masks, and our own figures for the same material."""

    name: str
    description: str
    frames: list
    masks: list
    fps: float
    ours: dict = field(default_factory=dict)
    our_payloads: dict = field(default_factory=dict)   # "frames": coded parameters per frame, "texture": bytes


# ---- measuring ----------------------------------------------------------------------------------
def face_quality(frames, decoded, masks) -> dict:
    """Mean over frames of the face-region PSNR (dB) and SSIM, measured as the loopback measures the
    decoder (encoder.analysis_by_synthesis.face_residual: common.quality on the mask's box, SSIM at the
    reference code's scale for the frame size)."""
    from encoder.analysis_by_synthesis import face_residual
    p, s = [], []
    for a, b, m in zip(frames, decoded, masks):
        r = face_residual(a, b, m)
        p.append(min(r.psnr_db, 99.0))
        s.append(r.ssim)
    return {"psnr_db": float(np.mean(p)), "ssim": float(np.mean(s)), "psnr_db_min": float(np.min(p))}


FRAME_SSIM_EVERY = 5            # SSIM of the whole frame on every 5th frame (PSNR on every frame)


def frame_quality(frames, decoded) -> dict:
    """Mean over frames of the whole picture's PSNR (dB, each capped at 200 like the loopback's) and SSIM (on
    every FRAME_SSIM_EVERY-th frame), as demo loopback measures the decoder's whole frame (issue 16)."""
    from common.quality import psnr, ssim
    p = [min(psnr(a, b), 200.0) for a, b in zip(frames, decoded)]
    s = [ssim(a, b) for a, b in list(zip(frames, decoded))[::FRAME_SSIM_EVERY]]
    return {"frame_psnr_db": float(np.mean(p)), "frame_ssim": float(np.mean(s))}


def available(encoder: str, decoder: str) -> str | None:
    """None when PyAV has both codecs, else the reason."""
    import av
    for name, mode in ((encoder, "w"), (decoder, "r")):
        try:
            av.codec.Codec(name, mode)
        except Exception as exc:     # av.codec.codec.UnknownCodecError
            return f"{name} ({'encoder' if mode == 'w' else 'decoder'}) not in this PyAV/FFmpeg build: {exc}"
    return None


def encode_decode(frames, fps: float, encoder: str, decoder: str, options: dict, bitrate_bps: int,
                  packets: list | None = None):
    """Encode RGB frames with one codec at an average bitrate (0: the options' own rate control) and decode them
    back. Returns (decoded RGB frames, packet sizes in bytes per frame in coding order, encode+decode seconds);
    `packets`, when given, receives each packet's bytes."""
    import av
    h, w = frames[0].shape[:2]
    rate = Fraction(fps).limit_denominator(1001)
    enc = av.CodecContext.create(encoder, "w")
    enc.width, enc.height, enc.pix_fmt = w, h, "yuv420p"
    enc.time_base, enc.framerate = 1 / rate, rate
    if bitrate_bps:
        enc.bit_rate = int(bitrate_bps)
    enc.gop_size = 10 * len(frames)        # one key frame: a call, not a broadcast
    enc.max_b_frames = 0
    enc.thread_count = 2
    enc.options = dict(options)
    with no_realtime():                  # SVT-AV1 as root makes its threads and the caller real-time
        enc.open()
    dec = av.CodecContext.create(decoder, "r")
    dec.thread_count = 2
    sizes, out = [], []
    t0 = time.perf_counter()

    def drain(coded):
        for packet in coded:
            sizes.append(packet.size)
            if packets is not None:
                packets.append(bytes(packet))
            out.extend(f.to_ndarray(format="rgb24") for f in dec.decode(packet))

    for i, rgb in enumerate(frames):
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24").reformat(format="yuv420p")
        frame.pts = i
        drain(enc.encode(frame))
    drain(enc.encode(None))
    try:
        out.extend(f.to_ndarray(format="rgb24") for f in dec.decode(None))
    except Exception:                      # some decoders refuse a flush after end of stream
        pass
    return out, sizes, time.perf_counter() - t0


def measure_point(clip: Clip, encoder: str, decoder: str, options: dict, bitrate_bps: int,
                  link: codec_transport.PacketLink) -> dict:
    """One operating point: bitstream and socket rates, the key frame, face quality, codec speed."""
    duration = len(clip.frames) / clip.fps
    packets: list = []
    try:
        decoded, sizes, seconds = encode_decode(clip.frames, clip.fps, encoder, decoder, options, bitrate_bps,
                                                packets)
    except Exception as exc:          # av.error.FFmpegError: a setting this build refuses
        return {"error": " ".join(str(exc).split())[:300]}
    if len(decoded) < len(clip.frames):
        return {"error": f"decoded {len(decoded)} of {len(clip.frames)} frames"}
    total = 8.0 * sum(sizes)
    first = 8.0 * sizes[0]
    q = face_quality(clip.frames, decoded[:len(clip.frames)], clip.masks)
    q.update(frame_quality(clip.frames, decoded[:len(clip.frames)]))
    return {"bitrate_bps": total / duration,
            # the key frame spread over AMORTISE_S like our texture, the rest at its own rate
            "bitrate_60s_bps": (total - first) / duration + first / AMORTISE_S,
            "key_frame_bytes": int(sizes[0]),
            **codec_transport.socket_figures(link.send(packets), duration, AMORTISE_S),
            "psnr_db": q["psnr_db"], "psnr_db_min": q["psnr_db_min"], "ssim": q["ssim"],
            "frame_psnr_db": q["frame_psnr_db"], "frame_ssim": q["frame_ssim"],
            "fps": len(clip.frames) / seconds}


def measure_codec(clip: Clip, name: str, bitrates_kbps) -> dict:
    encoder, decoder, options = CODECS[name]
    missing = available(encoder, decoder)
    if missing:
        return {"available": False, "reason": missing}
    with codec_transport.PacketLink() as link:
        points = [{"requested_kbps": kbps, **measure_point(clip, encoder, decoder, options, kbps * 1000, link)}
                  for kbps in bitrates_kbps]
        named = {label: {"options": opts, **measure_point(clip, encoder, decoder, opts, rate, link)}
                 for label, (opts, rate) in OPERATING_POINTS.get(name, {}).items()}
        transport = codec_transport.link_figures(link)
    return {"available": True, "encoder": encoder, "decoder": decoder, "options": options, "points": points,
            "named": named, "transport": transport}


def needed_bitrate(points, key: str, target: float, rate: str = "bitrate_60s_bps") -> dict:
    """The bitrate at which the rate-quality curve (points sorted by `rate`, linear in quality against
    log bitrate) first reaches `target`. `bound`: 'interpolated'; 'at_most' when the lowest point already
    reaches it (the value is that point's rate); 'above' when no point reaches it (the highest rate)."""
    pts = sorted((p[rate], p[key]) for p in points if "error" not in p)
    if not pts:
        return {"bitrate_bps": None, "bound": "none"}
    if pts[0][1] >= target:
        return {"bitrate_bps": float(pts[0][0]), "bound": "at_most"}
    for (r0, q0), (r1, q1) in zip(pts, pts[1:]):
        if q1 >= target > q0:
            t = (target - q0) / (q1 - q0)
            return {"bitrate_bps": float(math.exp(math.log(r0) + t * (math.log(r1) - math.log(r0)))),
                    "bound": "interpolated"}
    return {"bitrate_bps": float(pts[-1][0]), "bound": "above"}


# ---- our side -----------------------------------------------------------------------------------
def coded_parameter_bitrate(params: np.ndarray, au_names, image_size, fps, shape_names=(), shape=()) -> dict:
    """Code a parameter track with the real protocol coder; bit/s of the coded parameters (no headers)
    and the dequantised rows."""
    from protocol.messages import InfoMessage
    from protocol.parameter_coder import ParameterEncoder
    info = InfoMessage.create(au_names, image_size, fps, shape_names, shape)
    enc = ParameterEncoder(info)
    payloads, rows = [], []
    for k, row in enumerate(params):
        q = enc.quantise(row)
        enc.add(q, int(round(k * 1e9 / fps)))
        payloads.append(bytes(enc.flush().coded))
        rows.append(info.quantiser.dequantise(q))
    bits = 8 * sum(map(len, payloads))
    return {"bitrate_bps": bits / (len(params) / fps), "dequantised": np.array(rows), "payloads": payloads}


def coded_texture(texture: np.ndarray):
    """(the texture message's payload bytes, the texture the decoder gets back)."""
    from protocol.texture import decode_texture, encode_texture
    msg = encode_texture(texture, 0)
    return bytes(msg.data), decode_texture(msg)


def _ours(clip_frames, masks, shape, params, texture, au_names, size, fps, shape_names, sigma, source) -> tuple:
    """(our figures, our payloads: {"frames": coded parameters per frame, "texture": bytes})."""
    from common.renderer import Renderer
    coded = coded_parameter_bitrate(params, au_names, size, fps, shape_names, sigma)
    texture_data, decoded_texture = coded_texture(texture)
    texture_bytes = len(texture_data)
    decoded, coverage = [], []
    with Renderer(*size) as renderer:
        renderer.set_texture(decoded_texture)
        for row, mask in zip(coded["dequantised"], masks):
            frame, drawn = renderer.render_params(shape, row)
            decoded.append(frame)
            coverage.append((drawn & mask).sum() / mask.sum())
    q = face_quality(clip_frames, decoded, masks)
    return {"parameters_bps": coded["bitrate_bps"], "texture_bytes": texture_bytes,
            "bitrate_bps": coded["bitrate_bps"] + 8.0 * texture_bytes / AMORTISE_S,
            "psnr_db": q["psnr_db"], "ssim": q["ssim"], "mask_covered": float(np.mean(coverage)),
            "source": source}, {"frames": coded["payloads"], "texture": texture_data}


def synthetic_clip(seconds: float) -> Clip:
    """The embedded talking head (demo.synthetic, astronaut, gentle motion, seed 0) at 512x512 25 fps;
    the mask is where the truth model was rendered."""
    from common.renderer import Renderer
    from demo.synthetic import make_sequence
    fps, size = 25.0, 512
    seq = make_sequence(None, frames=int(round(seconds * fps)), size=size, fps=fps, seed=0, motion="gentle")
    shape, truth = seq.frames.shape, seq.truth
    frames, masks = [], []
    with Renderer(size, size) as renderer:
        renderer.set_texture(seq.texture)
        for row in truth.params:
            frame, mask = renderer.render_params(shape, row)
            frames.append(frame)
            masks.append(mask)
    seq.close()
    clip = Clip("synthetic", f"demo.synthetic astronaut, gentle, {size}x{size} {fps:g} fps, {len(frames)} frames",
                frames, masks, fps)
    clip.ours, clip.our_payloads = _ours(
        frames, masks, shape, truth.params, seq.texture, truth.au_names, (size, size), fps,
        truth.shape_names, truth.shape,
        "measured here: truth parameters through the protocol coder + WebP texture "
        "(tracking error excluded: an upper bound on our quality)")
    return clip


def franck_clip(seconds: float, path: str = FRANCK) -> Clip | None:
    """The first `seconds` of franck.mp4 with the face region a viewer sees as the mask - the filled outline of
    the model fitted to dlib's 68 points in each frame (common.quality.outline_mask, the region our own quality
    is measured over) - and our figures from those fits (a tracking-by-detection stand-in for the AAM track)."""
    import cv2
    from common.landmark_fit import fit_landmarks
    from common.params import PAPER_AUS
    from common.projection import FaceShape
    from common.quality import outline_mask
    from demo.synthetic import fit_face
    from encoder.landmarks import LandmarkDetector, box_from_points
    if not os.path.exists(path):
        return None
    cap = cv2.VideoCapture(path)
    fps = cap.get(cv2.CAP_PROP_FPS) or 24.0
    n = int(round(seconds * fps))
    detector = LandmarkDetector()
    frames, points = [], []
    prev = None
    while len(frames) < n:
        ok, bgr = cap.read()
        if not ok:
            break
        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
        if prev is None:
            faces = detector.detect(rgb)
            if not faces:
                continue
            pts = faces[0].points
        else:
            pts = detector.landmarks(rgb, box_from_points(prev))
        prev = pts
        frames.append(rgb)
        points.append(pts)
    cap.release()
    if not frames:
        return None
    h, w = frames[0].shape[:2]
    source = fit_face(frames[0], detector)
    shape = FaceShape(None, PAPER_AUS, source.fit.su_names, source.fit.sigma)
    params, init = [], source.fit.params
    for pts in points:
        fit = fit_landmarks(pts, w, h, PAPER_AUS, source.fit.su_names, sigma=source.fit.sigma, init=init)
        init = fit.params
        params.append(fit.params.vector())
    used = shape.model.used_vertices()
    masks = [outline_mask(shape.project(p, w, h), used, (h, w)) for p in params]
    clip = Clip("franck", f"franck.mp4 frames 0-{len(frames) - 1}, {w}x{h} {fps:g} fps", frames, masks, fps)
    clip.ours, clip.our_payloads = _ours(
        frames, masks, shape, np.array(params), source.texture, PAPER_AUS, (w, h), fps,
        source.fit.su_names, source.fit.sigma,
        "measured here: per-frame dlib landmark fits through the protocol coder + the WebP "
        "texture of frame 0 (a stand-in for the AAM track until the loopback runs on franck)")
    return clip


# ---- the benchmark ------------------------------------------------------------------------------
def run(quick: bool = False, ours: dict | None = None, targets: dict | None = None, progress=None) -> dict:
    """`ours` {clip name: {"bitrate_bps", "psnr_db", "ssim", "source"[, "socket_bitrate_bps"]}} replaces our
    figures measured here (e.g. the loopback's; its socket_bitrate_bps, when given, is ours at the socket);
    `targets` {clip name: {"psnr_db", "ssim"}} adds targets besides the default."""
    os.environ.setdefault("SVT_LOG", "1")        # SVT-AV1: errors only on stderr
    try:
        import av.logging
        av.logging.set_level(av.logging.ERROR)
    except Exception:
        pass
    seconds = CLIP_SECONDS[quick]
    bitrates = QUICK_BITRATES_KBPS if quick else BITRATES_KBPS
    result: dict = {"seconds": seconds, "bitrates_kbps": list(bitrates), "amortise_s": AMORTISE_S,
                    "default_target": dict(DEFAULT_TARGET), "clips": {}}
    steps = Steps(progress, 2 + len(CODECS) * (1 + int(os.path.exists(FRANCK))))   # the clips, each codec on each
    clips = [synthetic_clip(seconds)]
    steps.step()
    franck = franck_clip(seconds)
    steps.step()
    if franck is None:
        result["franck"] = f"{FRANCK} not found"
    else:
        clips.append(franck)
    for clip in clips:
        our = dict(clip.ours)
        estimate = None
        if ours and clip.name in ours:          # e.g. the loopback's figures; ours measured here kept beside
            estimate = our
            our = {"ssim": estimate["ssim"], **ours[clip.name]}
        entry = {"description": clip.description, "frames": len(clip.frames), "ours": our, "codecs": {},
                 "targets": {"default": dict(DEFAULT_TARGET),
                             "ours": {key: our[key] for key in QUALITY_KEYS if key in our}}}
        if estimate is not None:
            entry["ours_estimate"] = estimate
        if targets and clip.name in targets:
            entry["targets"]["given"] = dict(targets[clip.name])
        duration = len(clip.frames) / clip.fps
        entry["ours_socket"] = ({"socket_bps": float(our["socket_bitrate_bps"]),
                                 "source": our.get("socket_source", our["source"])}
                                if "socket_bitrate_bps" in our else
                                codec_transport.ours_on_socket(clip.our_payloads["frames"],
                                                               clip.our_payloads["texture"], duration, AMORTISE_S))
        for name in CODECS:
            entry["codecs"][name] = codec = measure_codec(clip, name, bitrates)
            steps.step()
            if not codec["available"]:
                continue
            codec["needed"], codec["needed_socket"] = {}, {}
            for label, target in entry["targets"].items():
                for needed, rate, base in ((codec["needed"], "bitrate_60s_bps", our["bitrate_bps"]),
                                           (codec["needed_socket"], "socket_60s_bps",
                                            entry["ours_socket"]["socket_bps"])):
                    need = {key: needed_bitrate(codec["points"], key, value, rate) for key, value in target.items()}
                    for n in need.values():
                        if n["bitrate_bps"] is not None:
                            n["ratio_to_ours"] = n["bitrate_bps"] / base
                    needed[label] = need
        result["clips"][clip.name] = entry
    return result


def _need_text(n: dict) -> str:
    if n["bitrate_bps"] is None:
        return "n/a"
    prefix = {"at_most": "<= ", "above": "> ", "interpolated": ""}[n["bound"]]
    return f"{prefix}{n['bitrate_bps'] / 1e3:.1f} kbit/s ({prefix}{n['ratio_to_ours']:.0f}x)"


def _point_row(name: str, requested, p: dict) -> str:
    if "error" in p:
        return f"| {name} | {requested} | failed: {p['error']} | | | | | | | | |"
    return (f"| {name} | {requested} | {p['bitrate_bps'] / 1e3:.1f} ({p['bitrate_60s_bps'] / 1e3:.1f}) | "
            f"{p['socket_bps'] / 1e3:.1f} ({p['socket_60s_bps'] / 1e3:.1f}) | {p['key_frame_bytes']} | "
            f"{p['framing_bytes_per_packet']:.1f} | {p['psnr_db']:.2f} | {p['ssim']:.3f} | "
            f"{p.get('frame_psnr_db', math.nan):.2f} | {p.get('frame_ssim', math.nan):.3f} | {p['fps']:.0f} |")


QUALITY_KEYS = ("psnr_db", "ssim", "frame_psnr_db", "frame_ssim")
QUALITY_LABELS = {"psnr_db": ("PSNR", "dB", 1), "ssim": ("SSIM", "", 3), "frame_psnr_db": ("frame PSNR", "dB", 1),
                  "frame_ssim": ("frame SSIM", "", 3)}


def _target_text(key: str, value: float) -> str:
    name, unit, digits = QUALITY_LABELS[key]
    return f"{name} {value:.{digits}f}" + (f" {unit}" if unit else "")


def markdown(result: dict) -> str:
    lines = ["### Codec comparison: face-region quality against bitrate, in the bitstream and at the socket", ""]
    for clip_name, clip in result["clips"].items():
        our = clip["ours"]
        sock = clip["ours_socket"]
        lines += [f"**{clip_name}**: {clip['description']}.", "",
                  f"Ours: {our['bitrate_bps']:.0f} bit/s (parameters {our.get('parameters_bps', float('nan')):.0f} "
                  + (f"bit/s + texture and scene refreshes {our['refreshes_bps']:.0f} " if our.get("refreshes_bps")
                     else "")
                  + (f"bit/s + the setup {our['setup_bytes']} B: texture" if our.get("setup_bytes") else
                     "bit/s + texture")
                  + f" {our.get('texture_bytes', 0)} B"
                  + (f" + scene {our['scene_bytes']} B" if our.get("scene_bytes") else "")
                  + (f" + appearance model {our['appearance_bytes']} B" if our.get("appearance_bytes") else "")
                  + (" + info" if our.get("setup_bytes") else "")
                  + f" over {result['amortise_s']:.0f} s), "
                  f"face PSNR {our['psnr_db']:.2f} dB, SSIM {our['ssim']:.3f}"
                  + (f", whole frame PSNR {our['frame_psnr_db']:.2f} dB, SSIM {our.get('frame_ssim', math.nan):.3f}"
                     if "frame_psnr_db" in our else "")
                  + (f", model covers {100 * our['mask_covered']:.0f} % of the mask" if "mask_covered" in our else "")
                  + f" - {our['source']}.", "",
                  f"Ours at the socket: {sock['socket_bps']:.0f} bit/s"
                  + (f" ({sock['framing_bytes_per_packet']:.1f} B of Zenoh framing per put)"
                     if "framing_bytes_per_packet" in sock else "") + f" - {sock['source']}.", ""]
        if "ours_estimate" in clip:
            e = clip["ours_estimate"]
            lines += [f"(This bench's own estimate: {e['bitrate_bps']:.0f} bit/s, face PSNR {e['psnr_db']:.2f} dB, "
                      f"SSIM {e['ssim']:.3f} - {e['source']}.)", ""]
        lines += ["| codec | requested kbit/s | bitstream kbit/s (key frame over 60 s) | socket kbit/s (key frame "
                  "over 60 s) | key frame B | framing B/packet | face PSNR dB | SSIM | frame PSNR dB | frame SSIM "
                  "| enc+dec fps |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for name, codec in clip["codecs"].items():
            if not codec["available"]:
                lines.append(f"| {name} | unavailable: {codec['reason']} | | | | | | | | | |")
                continue
            lines += [_point_row(name, p["requested_kbps"], p) for p in codec["points"]]
            lines += [_point_row(name, label, p) for label, p in codec.get("named", {}).items()]
        lines += ["", "Bitrate each codec needs for a target (key frame over 60 s) and its ratio to ours: at the "
                  "socket (against ours at the socket), then the bitstream alone (against our coded bits):", ""]
        columns = [(label, key) for label, target in clip["targets"].items() for key in QUALITY_KEYS
                   if key in target]
        header = "| codec | basis | " + " | ".join(
            f"{label}: {_target_text(key, clip['targets'][label][key])}" for label, key in columns) + " |"
        lines += [header, "|---|---|" + "---|" * len(columns)]
        for name, codec in clip["codecs"].items():
            if not codec["available"]:
                lines.append(f"| {name} | unavailable | |" + " |" * (len(columns) - 1))
                continue
            for basis, key in (("socket", "needed_socket"), ("bitstream", "needed")):
                cells = [_need_text(codec[key][label][k]) for label, k in columns]
                lines.append(f"| {name} | {basis} | " + " | ".join(cells) + " |")
        transport = next((c["transport"] for c in clip["codecs"].values() if c.get("available")), None)
        if transport:
            lines += ["", f"Socket: every byte both ways on the {transport['link']} between a publisher "
                      f"({transport['qos']}) and a listening subscriber, one put per packet, published "
                      f"{1e3 * transport['pace_s']:g} ms apart; the setup (Zenoh's handshake and declarations, "
                      f"{transport['setup_up_bytes']} B up + {transport['setup_down_bytes']} B down per link) is not "
                      f"in the rates; the receiver's keep-alives ran at "
                      f"{transport['keepalive']['down_bps']:.0f} bit/s over {transport['keepalive']['seconds']:.1f} s "
                      "(not in the rates either)."]
        lines.append("")
    if "franck" in result:
        lines += [f"franck: {result['franck']}.", ""]
    lines += [f"Targets: 'default' is {result['default_target']['psnr_db']:.0f} dB / SSIM "
              f"{result['default_target']['ssim']:.2f} (issue 6's face PSNR target; documented default), 'ours' is "
              "our own decoded quality above (the loopback's when the aggregator ran it, else this bench's "
              "estimate), 'given' a target passed to run(). '<=' : the codec's "
              "lowest measured rate already reaches the target; '>' : its highest does not. Quality is the mean "
              "over frames over the face mask (rendered truth mask; franck: the filled outline of the model fitted to dlib's 68 points, as ours); codecs "
              "in average-bitrate mode (SVT-AV1: CBR, its only bitrate mode in the low-delay structure), low delay, "
              "one key frame, via PyAV; 'bitstream' counts every packet byte over the clip, 'socket' every byte on "
              "the link, "
              "'(key frame over 60 s)' spreads the first frame over a 60 s call like our texture - the ratios use "
              "that one. Named points (crf63: SVT-AV1 at CRF 63 in its low-delay structure; 'crf63, library "
              "defaults': the library's default preset and random-access structure, not low delay) stand beside "
              "the rate curves and are not interpolated with them."]
    return "\n".join(lines)


if __name__ == "__main__":
    import sys
    print(markdown(run(quick="--quick" in sys.argv[1:])))
