"""`python -m demo loopback [INPUT] [--report report.json] [--out DIR]`: the encoder and decoder processes over
Zenoh on 127.0.0.1, then the numbers: bit rate, latency, decoded face quality vs the encoder's prediction.

The whole of Fig. 1 (Sec. II) on one machine. With no INPUT it runs the embedded default, a synthetic talking
head (Sec. VIII) made from scikit-image's astronaut photo: DIR/video.avi + DIR/truth.npz, 10 s at 25 fps.
Writes DIR/report.json (ARCHITECTURE.md's keys and extras), DIR/side_by_side.mp4 (source | decoded |
residual), DIR/parameters.png (Fig. 12 style), latency.png, bits.png, psnr.png, with `--stills N` DIR/stills.jpg
(the video's panels of N frames spread evenly over the run); prints a summary table.
`--link udp` runs the pair over Zenoh's UDP link, `--impair SPEC` has the relay between them impair it (delay,
jitter, loss ...: demo.link_relay); the report then says how the sent frames fared (rendered with their own
parameters, frozen, never rendered, the frozen stretches against the intra period).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.cli import ArgumentParser, InputError, run, stop_on_signals
from demo.link_relay import KINDS, parse_impairment
from encoder.codec import EncoderConfig
from protocol.messages import MAX_APPEARANCE_MODES, MAX_BUNDLE

PROG = "python -m demo loopback"
DEFAULT_OUT = "loopback-out"
DEFAULT_SECONDS = 10.0
DEFAULT_SIZE = 512
DEFAULT_FPS = 25.0
DEFAULT_HYSTERESIS = EncoderConfig.hysteresis   # the encoder's own default noise gate
MAX_STILLS = 16             # --stills: rows in the one picture
FACE_PROBE_SECONDS = 2.0     # a face must show within this much of the input (checked before the run)


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description="Run the encoder and decoder over Zenoh on this machine and "
                       "measure them: report.json, a side-by-side video, plots and a summary table.")
    p.add_argument("input", metavar="INPUT", nargs="?", default=None,
                   help="video file, image folder or camera:N (default: the embedded synthetic talking head)")
    p.add_argument("--out", metavar="DIR", default=DEFAULT_OUT, help=f"output folder (default {DEFAULT_OUT}/)")
    p.add_argument("--report", metavar="FILE", default=None, help="report JSON (default DIR/report.json)")
    p.add_argument("--seconds", type=float, default=None, metavar="S",
                   help=f"embedded default: its length (default {DEFAULT_SECONDS:g} s); a file: send at most S s "
                        "of it (from its first frame); a camera: stop after S s (default: at Ctrl-C)")
    p.add_argument("--frames", type=int, default=None, metavar="N", help="send at most N frames (from the first)")
    p.add_argument("--truth", metavar="FILE", help="truth parameters of INPUT (default: truth.npz beside it, if any)")
    p.add_argument("--auto-init", action="store_true",
                   help="initialise the tracker automatically (dlib) even where truth exists (default there: "
                        "frame 0 of the truth, like the paper's manual first-frame adaptation)")
    p.add_argument("--texture-refresh", action="store_true",
                   help="let the encoder refresh the texture when its analysis-by-synthesis asks (lighting)")
    p.add_argument("--bundle", type=int, default=1, metavar="K",
                   help="the encoder sends K frames per message (K - 1 frame periods of added latency)")
    p.add_argument("--link", choices=KINDS, default="tcp",
                   help="Zenoh's link between encoder and decoder (default tcp; udp: frames best-effort, lost ones "
                        "asked for again on the back channel)")
    p.add_argument("--impair", metavar="SPEC", default=None,
                   help="impair that link in the relay, e.g. delay=20ms,jitter=5ms,loss=1%%,spare=30,seed=1 "
                        "(loss, dup, reorder: UDP only; spike=2s/300ms: delay spikes; see python -m demo relay -h)")
    p.add_argument("--hysteresis", type=float, default=DEFAULT_HYSTERESIS, metavar="STEPS",
                   help=f"the encoder's quantiser noise gate in steps (default {DEFAULT_HYSTERESIS:g}; 0: plain rounding)")
    p.add_argument("--appearance-modes", type=int, default=EncoderConfig.appearance_modes, metavar="K",
                   help="the encoder's appearance coefficients per frame (encoder send --appearance-modes; 0: the "
                        f"one-time texture throughout; default {EncoderConfig.appearance_modes})")
    p.add_argument("--no-video", action="store_true", help="no side-by-side video")
    p.add_argument("--stills", type=int, default=0, metavar="N",
                   help="also DIR/stills.jpg: the side-by-side video's panels of N frames spread evenly over the run "
                        "(the middle of N equal spans), one above the other")
    p.add_argument("--keep-frames", action="store_true", help="keep the decoder's lossless frames (DIR/work/)")
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="give up after S seconds (default: 4x the input's length + 3 minutes; none for cameras)")
    p.add_argument("--no-pin", action="store_true",
                   help="leave the processes' CPUs to the scheduler (default: the encoder's frame loop gets a CPU "
                        "of its own; its Zenoh threads, the decoder and the monitor share the others, as on two "
                        "machines)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


@dataclass
class LoopbackResult:
    report: dict
    paths: dict        # report, video, plots..., work


# ------------------------------------------------------------------------------------------------ input

def prepare_out(path: str) -> Path:
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise InputError(f"cannot write to output folder {path}: {e.strerror or e}") from None
    return out


def embedded_default(out: Path, seconds: float, fps: float = DEFAULT_FPS, size: int = DEFAULT_SIZE,
                     seed: int = 0, motion: str = "gentle") -> tuple[str, str]:
    """DIR/video.avi + DIR/truth.npz of the synthetic talking head (reused when DIR already holds the same
    one: DIR/synthetic.json records how it was made)."""
    from demo.synth_cli import write_video
    from demo.synthetic import default_face, make_sequence
    frames = max(2, int(round(seconds * fps)))
    spec = {"face": "skimage.data.astronaut", "frames": frames, "size": size, "fps": fps, "seed": seed,
            "motion": motion}
    video, truth, meta = out / "video.avi", out / "truth.npz", out / "synthetic.json"
    try:
        if video.exists() and truth.exists() and meta.exists() and json.loads(meta.read_text()) == spec:
            return str(video), str(truth)
    except (OSError, ValueError):
        pass
    seq = make_sequence(default_face(), frames, size, fps, seed, motion)
    try:
        write_video(str(video), seq.frames, fps, size)
        seq.truth.save(str(truth))
    finally:
        seq.close()
    meta.write_text(json.dumps(spec))
    return str(video), str(truth)


def probe_input(spec: str, check_face: bool):
    """Open INPUT (InputError when missing or unreadable) and, unless told not to, make sure a face shows in
    its first FACE_PROBE_SECONDS; returns (fps, size, frame_count or None, is_camera)."""
    from encoder.sources import open_source
    source = open_source(spec)
    try:
        fps, size, count = float(source.fps), tuple(source.size), source.frame_count
        camera = spec.startswith("camera:")
        if check_face and not camera:
            from encoder.landmarks import LandmarkDetector
            detector = LandmarkDetector()
            step = max(1, int(round(fps / 5)))
            limit = int(round(FACE_PROBE_SECONDS * fps))
            for i, frame in enumerate(source):
                if i >= limit:
                    raise InputError(f"no face found in the first {FACE_PROBE_SECONDS:g} s of {spec}")
                if i % step == 0 and detector.detect(frame):
                    break
            else:
                raise InputError(f"no face found in {spec}")
    finally:
        source.close()
    return fps, size, count, camera


def truth_for(spec: str | None, given: str | None):
    """The truth ParamTrack of the input: --truth, or truth.npz beside a video file; None when there is none."""
    from common.param_file import ParamFileError, load_track
    path = given
    if path is None and spec and os.path.isfile(spec):
        beside = os.path.join(os.path.dirname(os.path.abspath(spec)), "truth.npz")
        path = beside if os.path.isfile(beside) else None
    if path is None:
        return None, None
    if not os.path.isfile(path):
        raise InputError(f"no such truth file: {path}")
    try:
        return load_track(path), path
    except ParamFileError as e:
        raise InputError(str(e)) from None


# -------------------------------------------------------------------------------------------------- run

def loopback(input: str | None = None, out: str = DEFAULT_OUT, report_path: str | None = None,
             seconds: float | None = None, frames: int | None = None, truth: str | None = None,
             auto_init: bool = False, texture_refresh: bool = False, video: bool = True, plots: bool = True,
             keep_frames: bool = False, timeout: float | None = None, progress: bool = True,
             stop: threading.Event | None = None, hysteresis: float = DEFAULT_HYSTERESIS,
             record_source: bool | None = None, pin: bool = True, bundle: int = 1, link: str = "tcp",
             impair: str | None = None, appearance_modes: int = EncoderConfig.appearance_modes,
             stills: int = 0) -> LoopbackResult:
    """Run the pair on `input` (None: the embedded default) and measure it; the CLI and the benchmark's entry.
    `record_source` (default: for a camera) has the encoder save the frames it sent, which are then compared
    with the decoder's instead of reading the input again."""
    from demo.loopback_run import PairOptions, run_pair
    if frames is not None and frames < 1:
        raise InputError("--frames must be at least 1")
    if seconds is not None and not (0 < seconds <= 24 * 3600):
        raise InputError("--seconds must be positive")
    if hysteresis < 0 or (timeout is not None and timeout <= 0):
        raise InputError("--hysteresis must be >= 0 and --timeout > 0")
    if not 1 <= bundle <= MAX_BUNDLE:
        raise InputError(f"--bundle must be in 1..{MAX_BUNDLE}")
    if not 0 <= appearance_modes <= MAX_APPEARANCE_MODES:
        raise InputError(f"--appearance-modes must be in 0..{MAX_APPEARANCE_MODES}")
    if not 0 <= stills <= MAX_STILLS:
        raise InputError(f"--stills must be in 0..{MAX_STILLS}")
    impairment = parse_impairment(impair)          # LinkSpecError (an InputError) before anything is made
    impairment.check_link(link)
    out_dir = prepare_out(out)
    if input is None:
        input, truth = embedded_default(out_dir, seconds or DEFAULT_SECONDS)
        seconds = None                                    # the whole generated sequence
    track, truth_path = truth_for(input, truth)
    init_from = truth_path if (track is not None and not auto_init) else None
    fps, size, count, camera = probe_input(input, check_face=init_from is None)
    if track is not None and tuple(track.image_size) != tuple(size):
        raise InputError(f"the truth is for {track.image_size[0]}x{track.image_size[1]} frames, {input} is "
                         f"{size[0]}x{size[1]}")
    send_frames = frames
    if seconds is not None and not camera:
        n = max(1, int(round(seconds * fps)))
        send_frames = n if send_frames is None else min(send_frames, n)
    enrol_seconds = None
    if count is not None and count / fps < 4.0:           # a short clip: a shorter enrolment window
        enrol_seconds = max(1.0 / fps, min(1.0, 0.25 * count / fps))
    if timeout is None and not camera:
        length = (count or 0) / fps if send_frames is None else send_frames / fps + 2.0
        timeout = 4.0 * length + 180.0
    if camera and seconds is not None:
        timeout = None
    work = out_dir / "work"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir()
    opts = PairOptions(input, init_from=init_from, frames=send_frames, enrol_seconds=enrol_seconds,
                       texture_refresh=texture_refresh, timeout=timeout,
                       save_source=camera if record_source is None else bool(record_source),
                       extra_encoder_args=("--hysteresis", f"{hysteresis:g}", "--appearance-modes", str(appearance_modes))
                       + (("--bundle", str(bundle)) if bundle > 1 else ()), pin=pin, link=link,
                       impairment=impairment)
    expected = send_frames if send_frames is not None else count          # every source frame is sent
    stop = stop or threading.Event()
    timer = None
    if camera and seconds is not None:
        timer = threading.Timer(seconds, stop.set)
        timer.daemon = True
        timer.start()
    bar = _progress_bar(expected, progress)
    try:
        files = run_pair(opts, work, bar.update if bar else None, stop)
    finally:
        if timer is not None:
            timer.cancel()
        if bar:
            bar.close()
    return measure_run(files, input, fps, track, out_dir, report_path, camera, video, plots, keep_frames,
                       "truth frame 0 (--init-from)" if init_from else "automatic (dlib landmarks)", opts, stills)


class _Bar:
    def __init__(self, total):
        from tqdm import tqdm
        tqdm.monitor_interval = 0      # no monitor thread
        self.t = tqdm(total=total, unit="frame", desc="loopback", file=sys.stderr, dynamic_ncols=True,
                      leave=False)
        self.t.set_postfix_str("enrolling")

    def update(self, frames: int, psnr_db: float) -> None:
        if frames > self.t.n:
            if self.t.total is not None and frames > self.t.total:
                self.t.total = frames
            self.t.update(frames - self.t.n)
            self.t.set_postfix_str(f"PSNR {psnr_db:.1f} dB", refresh=False)

    def close(self) -> None:
        self.t.close()


def _progress_bar(total, enabled: bool):
    return _Bar(total) if enabled else None


def measure_run(files, input, fps, track, out_dir: Path, report_path, camera, video, plots, keep_frames,
                initialisation: str, opts, stills: int = 0) -> LoopbackResult:
    from demo.loopback_media import SideBySide, Stills, write_plots
    from demo.loopback_report import TARGETS, RecordedSource, measure
    from encoder.sources import open_source
    paths = {"work": str(files.work)}
    writers = []
    if video:
        paths["video"] = str(out_dir / "side_by_side.mp4")
        writers.append(SideBySide(paths["video"], fps))
    if stills:
        # the frames the comparison will see: those decoded that were sent
        compared = np.isin(np.load(files.decoded)["seq"], np.load(files.sent)["seq"]).sum()
        writers.append(Stills(str(out_dir / "stills.jpg"), int(compared), stills))

    def on_frame(source_rgb, decoded_rgb, mask):
        for writer in writers:
            writer.write(source_rgb, decoded_rgb, mask)
    try:
        if opts.save_source:             # what the encoder saw (a camera cannot be read twice)
            sent = np.load(files.sent)
            w, h = (int(x) for x in sent["image_size"])
            source = RecordedSource(files.source, sent["source_index"], w, h)
        else:
            source = open_source(input)
        try:
            report, series = measure(files, source, track, on_frame if writers else None, live=camera,
                                     initialisation=initialisation)
        finally:
            source.close()
    finally:
        for writer in writers:
            if writer.close() and isinstance(writer, Stills):
                paths["stills"] = writer.path
    made = Path(input).parent / "synthetic.json"
    report["input"] = (f"embedded default (synthetic astronaut, {json.loads(made.read_text())['frames']} frames)"
                       if Path(input).name == "video.avi" and made.exists() else str(input))
    report["texture_refresh_enabled"] = bool(opts.texture_refresh)
    report["encoder_options"] = list(opts.extra_encoder_args)
    ex = list(opts.extra_encoder_args)
    report["bundle"] = int(ex[ex.index("--bundle") + 1]) if "--bundle" in ex else 1
    report["cpus"] = files.cpus                  # None: placed by the scheduler
    report["link"] = {"kind": opts.link, "impairment": opts.impairment.spec() if opts.impairment else ""}
    if plots:
        paths.update({f"plot_{k}": v for k, v in write_plots(series, report, str(out_dir), TARGETS).items()})
    paths["report"] = str(report_path or out_dir / "report.json")
    report["outputs"] = dict(paths)
    from decoder.report import write_report
    write_report(paths["report"], report)
    if not keep_frames:
        files.frames.unlink(missing_ok=True)
        files.source.unlink(missing_ok=True)
    return LoopbackResult(report, paths)


def main(argv=None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    stop = threading.Event()
    previous = stop_on_signals(stop)
    from demo.loopback_run import Interrupted
    try:
        result = loopback(args.input, args.out, args.report, args.seconds, args.frames, args.truth, args.auto_init,
                          args.texture_refresh, not args.no_video, True, args.keep_frames, args.timeout,
                          not args.quiet, stop, args.hysteresis, pin=not args.no_pin, bundle=args.bundle,
                          link=args.link, impair=args.impair, appearance_modes=args.appearance_modes,
                          stills=args.stills)
    except Interrupted as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 130
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    from demo.loopback_report import summary_table
    r = result.report
    print(summary_table(r, f"{PROG}: {r['input']}, {r['image_size'][0]}x{r['image_size'][1]} at "
                           f"{r['nominal_fps']:g} fps"))
    shown = [result.paths["report"]] + [v for k, v in result.paths.items()
                                        if k in ("video", "stills") or k.startswith("plot_")]
    print(f"  written: {', '.join(shown)}")
    return 0


if __name__ == "__main__":
    sys.exit(run(main, prog=PROG))
