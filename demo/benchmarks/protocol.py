"""Benchmark of the protocol: bits per frame, bit/s and intra share of the coded animation parameters, the
quantisation loss (vertices in pixels and rendered PSNR), and the texture message's size and PSNR.

Measures paper Sec. II's claim that model-based coding needs only a few hundred bit/s for the parameters.
`measure_track(track)` codes any ParamTrack (demo synth truth, encoder track output); `run(quick, paths, progress)`
(progress: demo.benchmarks.progress).
"""
from __future__ import annotations

import contextlib
import io
import math
import os
import statistics
import tempfile
import time

import numpy as np

from common.param_file import ParamTrack, load_track
from common.params import GLOBAL_NAMES, PAPER_AUS
from common.projection import FaceShape
from demo.benchmarks.progress import Steps
from protocol.messages import InfoMessage, decode_message, encode_message
from protocol.parameter_coder import ParameterDecoder, ParameterEncoder

BITRATE_TARGET_BPS = 1000.0      # issue 4, at 25 fps for the 12-parameter set
BITRATE_STRETCH_BPS = 500.0
PSNR_LOSS_TARGET_DB = 0.3
TEXTURE_TARGET = (20_000, 38.0)   # bytes, dB
ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..")
FRANCK = os.path.join(ROOT, "..", "shared", "data", "franck.mp4")
# Tracking jitter of the stand-in "tracked" track (white, per frame): a guess at an AAM tracker's, to be
# replaced by the real tracked franck video when it exists.
JITTER = {"rotation": 0.003, "scale": 0.002, "translation_px": 0.25, "au": 0.02}
# the codings compared: the default, the encoder's dead-zone rate control, steps halved
CODINGS = {"plain": {}, "deadzone_0.5": {"deadzone": 0.5}, "half_steps": {"step_scale": 0.5}}
LABELS = {"plain": "default steps, round to nearest", "deadzone_0.5": "default steps, dead zone 0.5 step",
          "half_steps": "steps halved, round to nearest"}


# ---- test tracks --------------------------------------------------------------------------------
def add_jitter(params: np.ndarray, image_height: int, seed: int = 1, scale: float = 1.0) -> np.ndarray:
    """Parameter rows plus white tracking jitter of JITTER's size (times `scale`)."""
    f = image_height / 4.0
    sigma = np.array([JITTER["rotation"]] * 3 + [JITTER["scale"]] + [JITTER["translation_px"] / f] * 2
                     + [JITTER["au"]] * (params.shape[1] - 6))
    return params + np.random.default_rng(seed).normal(size=params.shape) * sigma * scale


def synthetic_track(n_frames=250, fps=25.0, size=512, seed=0, motion="gentle", jitter=False,
                    shape: FaceShape | None = None) -> ParamTrack:
    """The truth track of `demo synth` (demo.synthetic.make_motion: gentle or fast head motion, speech-like
    AUs) for `shape` (default: the mean face), optionally with tracking jitter (a stand-in for a tracker's
    output until the tracked franck video is wired in)."""
    from demo.synthetic import make_motion
    shape = shape or FaceShape(au_names=PAPER_AUS)
    p = make_motion(n_frames, size, fps, seed, motion, shape)
    if jitter:
        p = add_jitter(p, size, seed + 1)
    vertices = np.stack([shape.project(row, size, size) for row in p])
    return ParamTrack(list(GLOBAL_NAMES + PAPER_AUS), p, list(shape.su_names), shape.sigma.copy(), vertices,
                      (size, size), float(fps))


# ---- measurements -------------------------------------------------------------------------------
def code_track(track: ParamTrack, fps: float | None = None, intra_period: int | None = None,
               predictor: int = 5, deadzone: float = 0.0, step_scale: float = 1.0) -> tuple[dict, np.ndarray]:
    """Code a parameter track through the real encoder, envelope and decoder: (measures, decoded rows)."""
    fps = float(fps or track.fps)
    info = InfoMessage.create(track.au_names, track.image_size, fps, track.shape_names, track.shape,
                              intra_period=intra_period, predictor=predictor, step_scale=step_scale)
    enc, dec = ParameterEncoder(info), ParameterDecoder(info)
    quant = info.quantiser
    bits, wire_bytes, intra, t_enc, t_dec, xq = [], 0, [], [], [], []
    period_ns = 1e9 / fps
    for k, row in enumerate(track.params):
        t0 = time.perf_counter()
        q = enc.quantise(row, deadzone)
        coded = enc.add(q, int(round(k * period_ns)))       # frames on time: the capture time costs ~nothing
        msg = enc.flush()
        t1 = time.perf_counter()
        wire = encode_message(msg)
        got = decode_message(wire)
        back = dec.dequantise(dec.decode(got, dec.resolve(got))[0])
        t2 = time.perf_counter()
        if back is None or not np.array_equal(back, quant.dequantise(q)):
            raise AssertionError("decoder disagrees with the encoder")
        t_enc.append(t1 - t0)
        t_dec.append(t2 - t1)
        bits.append(8 * len(msg.coded))
        wire_bytes += len(wire)
        intra.append(coded.kind.value == "intra")
        xq.append(back)
    xq = np.array(xq)
    n = len(track.params)
    bits = np.array(bits, float)
    intra = np.array(intra)
    err = xq - track.params
    w, h = track.image_size
    shape = FaceShape(au_names=track.au_names, su_names=track.shape_names, sigma=track.shape)
    used = shape.model.used_vertices()
    every = max(1, n // 200)
    dv = np.array([np.linalg.norm(shape.project(a, w, h)[used] - shape.project(b, w, h)[used], axis=1).max()
                   for a, b in zip(xq[::every], track.params[::every])])
    result = {
        "frames": n, "fps": fps, "intra_period": info.intra_period, "deadzone": deadzone,
        "step_scale": step_scale,
        "bits_per_frame": float(bits.mean()),
        "bits_per_p_frame": float(bits[~intra].mean()) if (~intra).any() else 0.0,
        "bits_per_intra_frame": float(bits[intra].mean()),
        "bitrate_bps": float(bits.mean() * fps),
        "wire_bitrate_bps": float(wire_bytes * 8 / n * fps),
        "intra_share": float(intra.mean()),
        "max_abs_error_steps": float(np.max(np.abs(err) / quant.steps)),
        "vertex_error_px": {"mean": float(dv.mean()), "max": float(dv.max())},
        "encode_us_per_frame": float(np.median(t_enc) * 1e6),
        "decode_us_per_frame": float(np.median(t_dec) * 1e6),
    }
    return result, xq


def measure_track(track: ParamTrack, fps: float | None = None, intra_period: int | None = None,
                  predictor: int = 5, deadzone: float = 0.0, step_scale: float = 1.0) -> dict:
    """Bits per frame (P and intra), bit/s at `fps` (default the track's), wire bit/s with our headers,
    intra share, quantisation error in steps and in projected vertex pixels, coder time per frame."""
    return code_track(track, fps, intra_period, predictor, deadzone, step_scale)[0]


def _finite_db(x: float, cap: float = 100.0) -> float:
    return cap if not math.isfinite(x) else min(x, cap)


def render_loss(track: ParamTrack, texture: np.ndarray, frames: int = 50, seed: int = 1,
                deadzone: float = 0.0, estimate: ParamTrack | None = None, step_scale: float = 1.0) -> dict:
    """The PSNR lost to quantisation, rendered with the common renderer and the face texture, `track`
    being the truth x and the source frame render(x) (as `demo synth` makes it):
    `quantised_vs_original_db`: PSNR(render(Q(x)), render(x)) over the union of both face masks;
    `loss_db`: for an estimate x' of the truth (`estimate`, e.g. `encoder track` on the synthetic video;
    default x + JITTER as a stand-in): PSNR(render(x'), source) - PSNR(render(Q(x')), source) over the
    source's face mask, PSNR of the sequence (mean squared error over the sampled frames; the per-frame
    differences' median and 90th percentile beside), i.e. what quantising costs the decoder's picture on
    top of the tracking error (issue 4: <= 0.3 dB)."""
    from common.quality import psnr, residual_energy
    from common.renderer import Renderer
    w, h = track.image_size
    shape = FaceShape(au_names=track.au_names, su_names=track.shape_names, sigma=track.shape)
    jittered = estimate or ParamTrack(track.names, add_jitter(track.params, h, seed), track.shape_names,
                                      track.shape, track.vertices, track.image_size, track.fps)
    _, xq = code_track(track, deadzone=deadzone, step_scale=step_scale)
    _, jq = code_track(jittered, deadzone=deadzone, step_scale=step_scale)
    idx = np.linspace(0, len(track) - 1, min(frames, len(track))).astype(int)
    quant_db, e_est, e_q = [], [], []
    with Renderer(w, h) as r:
        r.set_texture(texture)
        for i in idx:
            src, m_src = r.render_params(shape, track.params[i])
            qimg, m_q = r.render_params(shape, xq[i])
            quant_db.append(_finite_db(psnr(qimg, src, m_src | m_q)))
            est, _ = r.render_params(shape, jittered.params[i])
            est_q, _ = r.render_params(shape, jq[i])
            e_est.append(residual_energy(est, src, m_src))
            e_q.append(residual_energy(est_q, src, m_src))
    e_est, e_q = np.array(e_est), np.array(e_q)
    frame_loss = 10 * np.log10(np.maximum(e_q, 1e-6) / np.maximum(e_est, 1e-6))
    seq = lambda e: 10 * math.log10(255.0 ** 2 / max(float(np.mean(e)), 1e-12))
    return {"frames": len(idx), "deadzone": deadzone, "step_scale": step_scale,
            "estimate": "given" if estimate is not None else "truth + jitter",
            "quantised_vs_original_db": {"mean": float(np.mean(quant_db)), "min": float(np.min(quant_db))},
            "tracked_psnr_db": seq(e_est), "tracked_quantised_psnr_db": seq(e_q),
            "loss_db": {"sequence": seq(e_est) - seq(e_q), "frame_median": float(np.median(frame_loss)),
                        "frame_p90": float(np.percentile(frame_loss, 90))}}


def texture_report(texture: np.ndarray, mask: np.ndarray) -> dict:
    """Size, chosen quality and own PSNR (over `mask`) of the texture message, WebP and JPEG."""
    from protocol.messages import OVERHEAD
    from protocol.texture import choose_quality, encode_texture
    out = {"size": [int(texture.shape[1]), int(texture.shape[0])]}
    for codec in ("webp", "jpeg"):
        times = []
        for _ in range(3):
            t0 = time.perf_counter()
            c = choose_quality(texture, mask, codec)
            times.append(time.perf_counter() - t0)
        msg = encode_texture(texture, 1, codec, quality=c.quality)
        out[codec] = {"quality": c.quality, "bytes": c.size_bytes, "psnr_db": _finite_db(c.psnr_db),
                      "message_bytes": len(msg.data) + OVERHEAD + 10, "meets_target": bool(c.meets_target),
                      "choose_ms": statistics.median(times) * 1e3}
    return out


def _face():
    """The embedded default face fitted like `demo synth` does (texture 256x256), or None without dlib."""
    from demo.synthetic import default_face, fit_face
    return fit_face(default_face(), texture_size=256)


def _quiet(main, argv) -> int:
    """Run a project CLI's main(argv) in-process with its output swallowed."""
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        return main(argv)


def real_tracks(n: int, workdir: str, notes: list, step=lambda: None) -> dict:
    """Tracker output where the tracker exists: `demo synth` (gentle, n frames, default face) tracked with
    `encoder track --init-from` frame 0 of its truth (returns truth too), and franck.mp4 tracked from its
    automatic initialisation (n frames at full size, when ../shared/data is there). `step()` after each
    of the two, done or skipped."""
    out = {}
    try:
        from demo.synth_cli import main as synth_main
        from demo.synthetic import default_face
        from encoder.track_cli import main as track_main
    except ImportError as e:
        notes.append(f"no tracker ({e}); tracked tracks skipped")
        step()
        step()
        return out
    try:
        import cv2
        face = os.path.join(workdir, "face.png")
        cv2.imwrite(face, cv2.cvtColor(default_face(), cv2.COLOR_RGB2BGR))
        synth = os.path.join(workdir, "synth")
        if _quiet(synth_main, ["--face", face, "--out", synth, "--frames", str(n)]) == 0 and \
                _quiet(track_main, [os.path.join(synth, "video.avi"), "--out", os.path.join(synth, "tracked.npz"),
                                    "--init-from", os.path.join(synth, "truth.npz"), "--quiet"]) == 0:
            out["synth gentle, tracked"] = (load_track(os.path.join(synth, "tracked.npz")),
                                            load_track(os.path.join(synth, "truth.npz")))
    except Exception as e:
        notes.append(f"synthetic video not tracked ({type(e).__name__}: {e})")
    step()
    if os.path.exists(FRANCK):
        try:
            path = os.path.join(workdir, "franck.npz")
            if _quiet(track_main, [FRANCK, "--out", path, "--frames", str(n), "--quiet"]) == 0:
                out["franck.mp4, tracked"] = (load_track(path), None)
        except Exception as e:
            notes.append(f"franck.mp4 not tracked ({type(e).__name__}: {e})")
    else:
        notes.append("../shared/data/franck.mp4 absent: no real-video track")
    step()
    return out


def run(quick: bool = False, paths=(), progress=None) -> dict:
    """Bitrate of the demo-synth gentle and fast truth tracks, the tracker's output on the synthetic video
    and on franck.mp4 (where the tracker and the video exist), the gentle truth with white jitter, and any
    parameter files in `paths`, each at 25 fps with the default 2 s intra period (also with the encoder's
    dead zone and with halved steps); the rendered quantisation loss; the texture message."""
    n = 250 if quick else 1500
    out = {"frames": n, "tracks": {}, "notes": []}
    # the face, the synthetic tracks, the two tracked videos, then each track's coding, the rendered loss
    # of each coding and the texture
    steps = Steps(progress, 4 + len(CODINGS) + 1)
    try:
        face = _face()
        shape = FaceShape(au_names=PAPER_AUS, su_names=face.fit.su_names, sigma=face.fit.sigma)
    except Exception as e:   # no dlib model or no face: the mean face and no texture
        face, shape = None, FaceShape(au_names=PAPER_AUS)
        out["notes"].append(f"default face not fitted ({type(e).__name__}: {e}); mean face used")
    steps.step()
    tracks = {"synth gentle (truth)": synthetic_track(n, motion="gentle", shape=shape),
              "synth fast (truth)": synthetic_track(n, motion="fast", shape=shape)}
    steps.step()
    with tempfile.TemporaryDirectory() as tmp:
        real = real_tracks(n, tmp, out["notes"], steps.step)
    for name, (track, _) in real.items():
        tracks[name] = track
    tracks["synth gentle + white jitter (stand-in)"] = synthetic_track(n, motion="gentle", jitter=True, shape=shape)
    for path in paths:
        tracks[str(path)] = load_track(path)
    steps.add(len(tracks))
    for name, track in tracks.items():
        out["tracks"][name] = {mode: measure_track(track, fps=25.0, **kw) for mode, kw in CODINGS.items()}
        steps.step()
    if face is not None:
        try:
            if "synth gentle, tracked" in real:
                estimate, truth = real["synth gentle, tracked"]
            else:
                estimate, truth = None, tracks["synth gentle (truth)"]
            frames = 50 if quick else 150
            out["render_loss"] = {}
            for mode, kw in CODINGS.items():
                out["render_loss"][mode] = render_loss(truth, face.texture, frames, estimate=estimate, **kw)
                steps.step()
        except Exception as e:   # no EGL
            out["render_loss_error"] = f"{type(e).__name__}: {e}"
        out["texture"] = texture_report(face.texture, face.texture_mask)
        steps.step()
    return out


def markdown(result: dict) -> str:
    lines = ["### Protocol: coded animation parameters, quantisation loss, texture message", "",
             f"12 parameters (pose + the paper's six AUs), 25 fps, intra frame every 2 s, {result['frames']} "
             "frames per track; bit/s counts the entropy-coded payload only, wire bit/s adds our 33-byte "
             "frame envelope.", "",
             f"| track | coding | bits/frame | P bits | I bits | bit/s (target <= {BITRATE_TARGET_BPS:.0f}, "
             f"stretch <= {BITRATE_STRETCH_BPS:.0f}) | intra share | wire bit/s | max vertex error |",
             "|---|---|---|---|---|---|---|---|---|"]
    for name, entry in result["tracks"].items():
        for mode, r in entry.items():
            lines.append(f"| {name} | {LABELS[mode]} | {r['bits_per_frame']:.1f} | {r['bits_per_p_frame']:.1f} | "
                         f"{r['bits_per_intra_frame']:.0f} | {r['bitrate_bps']:.0f} | {r['intra_share']:.1%} | "
                         f"{r['wire_bitrate_bps']:.0f} | {r['vertex_error_px']['max']:.2f} px |")
    if "render_loss" in result:
        est = next(iter(result["render_loss"].values()))["estimate"]
        lines += ["", f"Quantisation loss, rendered with the face texture over the source's face mask; estimate x' = "
                      f"{'the tracker on the synthetic video' if est == 'given' else 'truth + white jitter'}, "
                      "source = render(truth):", "",
                      f"| coding | PSNR render(Q(x)) vs render(x), mean / min | PSNR x' / Q(x') vs source (sequence) | "
                      f"loss (sequence; target <= {PSNR_LOSS_TARGET_DB} dB) | per-frame loss median / p90 |",
                  "|---|---|---|---|---|"]
        for mode, r in result["render_loss"].items():
            q, l = r["quantised_vs_original_db"], r["loss_db"]
            lines.append(f"| {LABELS[mode]} ({r['frames']} frames) | {q['mean']:.1f} / {q['min']:.1f} dB | "
                         f"{r['tracked_psnr_db']:.2f} / {r['tracked_quantised_psnr_db']:.2f} dB | "
                         f"{l['sequence']:.2f} dB | {l['frame_median']:.2f} / {l['frame_p90']:.2f} dB |")
    elif "render_loss_error" in result:
        lines.append(f"\nRendered loss unavailable: {result['render_loss_error']}")
    if "texture" in result:
        t = result["texture"]
        lines += ["", f"| texture {t['size'][0]}x{t['size'][1]} | quality | bytes (target <= "
                      f"{TEXTURE_TARGET[0]}) | own PSNR over the mask (target >= {TEXTURE_TARGET[1]:.0f} dB) |",
                  "|---|---|---|---|"]
        for codec in ("webp", "jpeg"):
            c = t[codec]
            lines.append(f"| {codec} | {c['quality']} | {c['bytes']} | {c['psnr_db']:.2f} dB |")
    coder = next(iter(result["tracks"].values()))["plain"]
    lines += ["", f"Coder time (pure Python, median, contended machine): encode {coder['encode_us_per_frame']:.0f} us, "
                  f"envelope + decode {coder['decode_us_per_frame']:.0f} us per frame."]
    lines += [f"Note: {n}" for n in result.get("notes", [])]
    return "\n".join(lines)


if __name__ == "__main__":
    import sys
    args = [a for a in sys.argv[1:] if a != "--quick"]
    print(markdown(run(quick="--quick" in sys.argv[1:], paths=args)))
