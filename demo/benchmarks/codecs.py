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
`run(quick, ours=..., targets=...)` accepts the loopback's figures instead.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np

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


@dataclass
class Clip:
    """Frames (RGB uint8) with their face masks, and our own figures for the same material."""

    name: str
    description: str
    frames: list
    masks: list
    fps: float
    ours: dict = field(default_factory=dict)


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


def available(encoder: str, decoder: str) -> str | None:
    """None when PyAV has both codecs, else the reason."""
    import av
    for name, mode in ((encoder, "w"), (decoder, "r")):
        try:
            av.codec.Codec(name, mode)
        except Exception as exc:     # av.codec.codec.UnknownCodecError
            return f"{name} ({'encoder' if mode == 'w' else 'decoder'}) not in this PyAV/FFmpeg build: {exc}"
    return None


def encode_decode(frames, fps: float, encoder: str, decoder: str, options: dict, bitrate_bps: int):
    """Encode RGB frames with one codec at an average bitrate and decode them back. Returns (decoded
    RGB frames, packet sizes in bytes per frame in coding order, encode+decode seconds)."""
    import av
    h, w = frames[0].shape[:2]
    rate = Fraction(fps).limit_denominator(1001)
    enc = av.CodecContext.create(encoder, "w")
    enc.width, enc.height, enc.pix_fmt = w, h, "yuv420p"
    enc.time_base, enc.framerate = 1 / rate, rate
    enc.bit_rate = int(bitrate_bps)
    enc.gop_size = 10 * len(frames)        # one key frame: a call, not a broadcast
    enc.max_b_frames = 0
    enc.thread_count = 2
    enc.options = dict(options)
    dec = av.CodecContext.create(decoder, "r")
    dec.thread_count = 2
    sizes, out = [], []
    t0 = time.perf_counter()

    def drain(packets):
        for packet in packets:
            sizes.append(packet.size)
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


def measure_codec(clip: Clip, name: str, bitrates_kbps) -> dict:
    encoder, decoder, options = CODECS[name]
    missing = available(encoder, decoder)
    if missing:
        return {"available": False, "reason": missing}
    duration = len(clip.frames) / clip.fps
    points = []
    for kbps in bitrates_kbps:
        try:
            decoded, sizes, seconds = encode_decode(clip.frames, clip.fps, encoder, decoder, options, kbps * 1000)
        except Exception as exc:          # av.error.FFmpegError: a setting this build refuses
            points.append({"requested_kbps": kbps, "error": " ".join(str(exc).split())[:300]})
            continue
        if len(decoded) < len(clip.frames):
            points.append({"requested_kbps": kbps, "error": f"decoded {len(decoded)} of {len(clip.frames)} frames"})
            continue
        total = 8.0 * sum(sizes)
        first = 8.0 * sizes[0]
        q = face_quality(clip.frames, decoded[:len(clip.frames)], clip.masks)
        points.append({"requested_kbps": kbps,
                       "bitrate_bps": total / duration,
                       # the key frame spread over AMORTISE_S like our texture, the rest at its own rate
                       "bitrate_60s_bps": (total - first) / duration + first / AMORTISE_S,
                       "key_frame_bytes": int(sizes[0]),
                       "psnr_db": q["psnr_db"], "psnr_db_min": q["psnr_db_min"], "ssim": q["ssim"],
                       "fps": len(clip.frames) / seconds})
    return {"available": True, "encoder": encoder, "decoder": decoder, "options": options, "points": points}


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
    bits, rows = 0, []
    for row in params:
        q = enc.quantise(row)
        bits += 8 * len(enc.encode(q).coded)
        rows.append(info.quantiser.dequantise(q))
    return {"bitrate_bps": bits / (len(params) / fps), "dequantised": np.array(rows)}


def coded_texture(texture: np.ndarray):
    """(bytes of the texture message payload, the texture the decoder gets back)."""
    from protocol.texture import decode_texture, encode_texture
    msg = encode_texture(texture, 0)
    return len(msg.data), decode_texture(msg)


def _ours(clip_frames, masks, shape, params, texture, au_names, size, fps, shape_names, sigma, source) -> dict:
    from common.renderer import Renderer
    coded = coded_parameter_bitrate(params, au_names, size, fps, shape_names, sigma)
    texture_bytes, decoded_texture = coded_texture(texture)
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
            "source": source}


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
    clip.ours = _ours(frames, masks, shape, truth.params, seq.texture, truth.au_names, (size, size), fps,
                      truth.shape_names, truth.shape,
                      "measured here: truth parameters through the protocol coder + WebP texture "
                      "(tracking error excluded: an upper bound on our quality)")
    return clip


def franck_clip(seconds: float, path: str = FRANCK) -> Clip | None:
    """The first `seconds` of franck.mp4 with the convex hull of dlib's 68 points as the face mask, and
    our figures from per-frame landmark fits (a tracking-by-detection stand-in for the AAM track)."""
    import cv2
    from common.landmark_fit import fit_landmarks
    from common.params import PAPER_AUS
    from common.projection import FaceShape
    from demo.synthetic import fit_face
    from encoder.landmarks import LandmarkDetector, box_from_points
    if not os.path.exists(path):
        return None
    cap = cv2.VideoCapture(path)
    fps = cap.get(cv2.CAP_PROP_FPS) or 24.0
    n = int(round(seconds * fps))
    detector = LandmarkDetector()
    frames, masks, points = [], [], []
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
        mask = np.zeros(rgb.shape[:2], np.uint8)
        cv2.fillConvexPoly(mask, cv2.convexHull(np.round(pts).astype(np.int32)), 1)
        frames.append(rgb)
        masks.append(mask.astype(bool))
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
    clip = Clip("franck", f"franck.mp4 frames 0-{len(frames) - 1}, {w}x{h} {fps:g} fps", frames, masks, fps)
    clip.ours = _ours(frames, masks, shape, np.array(params), source.texture, PAPER_AUS, (w, h), fps,
                      source.fit.su_names, source.fit.sigma,
                      "measured here: per-frame dlib landmark fits through the protocol coder + the WebP "
                      "texture of frame 0 (a stand-in for the AAM track until the loopback runs on franck)")
    return clip


# ---- the benchmark ------------------------------------------------------------------------------
def run(quick: bool = False, ours: dict | None = None, targets: dict | None = None) -> dict:
    """`ours` {clip name: {"bitrate_bps", "psnr_db", "ssim", "source"}} replaces our figures measured here
    (e.g. the loopback's); `targets` {clip name: {"psnr_db", "ssim"}} adds targets besides the default."""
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
    clips = [synthetic_clip(seconds)]
    franck = franck_clip(seconds)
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
                             "ours": {"psnr_db": our["psnr_db"], "ssim": our["ssim"]}}}
        if estimate is not None:
            entry["ours_estimate"] = estimate
        if targets and clip.name in targets:
            entry["targets"]["given"] = dict(targets[clip.name])
        for name in CODECS:
            entry["codecs"][name] = codec = measure_codec(clip, name, bitrates)
            if not codec["available"]:
                continue
            codec["needed"] = {}
            for label, target in entry["targets"].items():
                need = {key: needed_bitrate(codec["points"], key, value) for key, value in target.items()}
                for n in need.values():
                    if n["bitrate_bps"] is not None:
                        n["ratio_to_ours"] = n["bitrate_bps"] / our["bitrate_bps"]
                codec["needed"][label] = need
        result["clips"][clip.name] = entry
    return result


def _need_text(n: dict) -> str:
    if n["bitrate_bps"] is None:
        return "n/a"
    prefix = {"at_most": "<= ", "above": "> ", "interpolated": ""}[n["bound"]]
    return f"{prefix}{n['bitrate_bps'] / 1e3:.1f} kbit/s ({prefix}{n['ratio_to_ours']:.0f}x)"


def markdown(result: dict) -> str:
    lines = ["### Codec comparison: face-region quality against bitrate", ""]
    for clip_name, clip in result["clips"].items():
        our = clip["ours"]
        lines += [f"**{clip_name}**: {clip['description']}.", "",
                  f"Ours: {our['bitrate_bps']:.0f} bit/s (parameters {our.get('parameters_bps', float('nan')):.0f} "
                  f"bit/s + texture {our.get('texture_bytes', 0)} B over {result['amortise_s']:.0f} s), "
                  f"face PSNR {our['psnr_db']:.2f} dB, SSIM {our['ssim']:.3f}"
                  + (f", model covers {100 * our['mask_covered']:.0f} % of the mask" if "mask_covered" in our else "")
                  + f" - {our['source']}.", ""]
        if "ours_estimate" in clip:
            e = clip["ours_estimate"]
            lines += [f"(This bench's own estimate: {e['bitrate_bps']:.0f} bit/s, face PSNR {e['psnr_db']:.2f} dB, "
                      f"SSIM {e['ssim']:.3f} - {e['source']}.)", ""]
        lines += ["| codec | requested kbit/s | coded kbit/s (key frame over 60 s) | key frame B | face PSNR dB | "
                  "SSIM | enc+dec fps |", "|---|---|---|---|---|---|---|"]
        for name, codec in clip["codecs"].items():
            if not codec["available"]:
                lines.append(f"| {name} | unavailable: {codec['reason']} | | | | | |")
                continue
            for p in codec["points"]:
                if "error" in p:
                    lines.append(f"| {name} | {p['requested_kbps']} | failed: {p['error']} | | | | |")
                    continue
                lines.append(f"| {name} | {p['requested_kbps']} | {p['bitrate_bps'] / 1e3:.1f} "
                             f"({p['bitrate_60s_bps'] / 1e3:.1f}) | {p['key_frame_bytes']} | {p['psnr_db']:.2f} | "
                             f"{p['ssim']:.3f} | {p['fps']:.0f} |")
        lines += ["", "Bitrate each codec needs for a target (key frame over 60 s) and its ratio to ours:", ""]
        labels = list(clip["targets"])
        header = "| codec | " + " | ".join(
            f"{label}: PSNR {clip['targets'][label]['psnr_db']:.1f} dB | {label}: SSIM {clip['targets'][label]['ssim']:.3f}"
            for label in labels) + " |"
        lines += [header, "|---|" + "---|---|" * len(labels)]
        for name, codec in clip["codecs"].items():
            if not codec["available"]:
                lines.append(f"| {name} | unavailable |" + " |" * (2 * len(labels) - 1))
                continue
            cells = []
            for label in labels:
                need = codec["needed"][label]
                cells += [_need_text(need["psnr_db"]), _need_text(need["ssim"])]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    if "franck" in result:
        lines += [f"franck: {result['franck']}.", ""]
    lines += [f"Targets: 'default' is {result['default_target']['psnr_db']:.0f} dB / SSIM "
              f"{result['default_target']['ssim']:.2f} (issue 6's face PSNR target; documented default), 'ours' is "
              "our own decoded quality above (the loopback's when the aggregator ran it, else this bench's "
              "estimate), 'given' a target passed to run(). '<=' : the codec's "
              "lowest measured rate already reaches the target; '>' : its highest does not. Quality is the mean "
              "over frames over the face mask (rendered truth mask; franck: hull of dlib's 68 points); codecs "
              "in average-bitrate mode (SVT-AV1: CBR, the only mode of its low-delay structure), low delay, one key "
              "frame, via PyAV; 'coded' counts every packet byte over the clip, '(key frame over 60 s)' spreads the "
              "first frame over a 60 s call like our texture - the ratios use that one."]
    return "\n".join(lines)


if __name__ == "__main__":
    import sys
    print(markdown(run(quick="--quick" in sys.argv[1:])))
