"""`python -m encoder send INPUT --session NAME ...`: frames from a source, through encoder.Encoder, published over
Zenoh at the source frame rate (the encoder half of Fig. 1, Sec. II, as a program).

INPUT is a video file, an image folder or `camera:N` (tracked live, Sec. IV-VII), or a parameter file `.npz`
(replayed; `--video` gives its frames). `--params FILE` replays FILE against INPUT's frames. The session's info
and texture go out once the model is ready, then one frame message per frame, each followed by its
analysis-by-synthesis stats once it is out (encoder.codec), and the decoders' back channel answered (protocol.feedback).
"""
from __future__ import annotations

import itertools
import os
import sys
import threading
import time

from common.cli import (ArgumentParser, InputError, add_zenoh_arguments, pin_this_thread, run, stop_on_signals,
                        zenoh_options)
from common.param_file import load_track
from common.params import SENT_AUS
from encoder.codec import Encoder, EncoderConfig, StatsEvery
from encoder.analysis_by_synthesis import Verdict
from encoder.recorders import SendRecord, SentTotals, SourceRecorder
from encoder.scene_capture import SCENE_CODECS
from encoder.sources import ReadAhead, open_source
from encoder.tracker_config import TrackerConfig, load_initial_fit, parse_aus
from protocol.messages import MAX_BUNDLE
from protocol.session import EncoderPublisher, config_for, datagram_link, session_of
from protocol.texture import PICTURE_CODECS

PROG = "python -m encoder send"
STALL_FRAMES = 3         # a file's schedule restarts when the loop is this many frames behind it
ENROL_ASIDE_S = 2.0      # the tracker's final model is learnt beside the frame loop and takes over this long after
#                          the enrolment window (TrackerConfig.enrol_aside_seconds): in the loop it froze the call
#                          for ~0.9 s a second in (franck.mp4 here); aside, the first learning takes ~0.9-1.3 s of
#                          a core that the decoder and the scene cuts share
INTRA_PERIOD_S = 10.0    # an intra frame at least this often: the decoders ask for one sooner over the back channel
#                          (a gap, a damaged message; a late joiner's setup query), so the periodic one serves only
#                          a decoder that has none (--no-feedback); franck.mp4's first 30 s code 782 bit/s at 2 s,
#                          706 at 10 s (the contexts adapt for longer), the same picture


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description="Track (or replay) a face and publish its coded animation "
                       "parameters over Zenoh: info + texture once, then one frame message per frame.")
    p.add_argument("input", metavar="INPUT", help="video file, image folder, camera:N, or a parameter file .npz")
    p.add_argument("--session", required=True, help="session name: keys mbvp/NAME/...")
    add_zenoh_arguments(p)
    p.add_argument("--params", metavar="FILE", help="replay this parameter file against INPUT's frames "
                   "instead of tracking (INPUT then gives the texture, the analysis and the pacing)")
    p.add_argument("--video", metavar="FILE", help="with a .npz INPUT: its video (texture and analysis)")
    p.add_argument("--init-from", metavar="FILE", help="tracking: initialise from frame 0 of this parameter file")
    p.add_argument("--as-fast-as-possible", action="store_true", help="do not pace files (cameras pace themselves)")
    p.add_argument("--fps", type=float, default=None, help="override the source frame rate")
    p.add_argument("--frames", type=int, default=None, metavar="N", help="send the first N source frames")
    p.add_argument("--intra-period", type=int, default=None, metavar="N",
                   help=f"an intra frame at least every N frames (default {INTRA_PERIOD_S:g} s of them; a decoder "
                        "asks for one sooner when it needs one)")
    p.add_argument("--hysteresis", type=float, default=EncoderConfig.hysteresis, metavar="STEPS",
                   help=f"quantiser noise gate in steps (default {EncoderConfig.hysteresis:g}; 0 = plain rounding)")
    p.add_argument("--step-scale", type=float, default=EncoderConfig.step_scale, metavar="X",
                   help="the quantiser's steps times X (0.1..10; default 1: 0.11 degree, 0.1 px, 0.01 AU): coarser "
                        "steps, fewer bits, a coarser face")
    p.add_argument("--picture-codec", choices=PICTURE_CODECS, default=None,
                   help="the texture's and the scenes' image codec (default: avif where this OpenCV writes it, "
                        "else webp; decoders older than 2026-12-23 read webp and jpeg only)")
    p.add_argument("--scene-codec", choices=SCENE_CODECS, default=None,
                   help="the scenes' codec: av1 (the first scene an AV1 key frame, each refresh an inter frame "
                        "predicted from the scenes before it) or a still picture codec (default: av1 where this "
                        "PyAV has SVT-AV1 and dav1d, else the picture codec; decoders older than 2026-12-24 read "
                        "no av1)")
    p.add_argument("--bundle", type=int, default=1, metavar="K",
                   help=f"K consecutive frames in one frames message (1..{MAX_BUNDLE}): fewer bytes on the socket "
                        "for K - 1 frame periods of added latency (at 25 fps, K = 4 adds 120 ms)")
    p.add_argument("--stats", choices=[e.value for e in StatsEvery], default=StatsEvery.SECOND.value,
                   help="how often the analysis-by-synthesis report goes out: every frame (a stats message each), "
                        "aggregated over each second (default: in the next frames message, ~12 bytes), or never")
    p.add_argument("--zenoh-timestamps", action="store_true", help="a Zenoh timestamp on each frames message (~26 B)")
    p.add_argument("--no-texture", action="store_true", help="send no texture (decoders draw a grey face)")
    p.add_argument("--scene", choices=("refresh", "once", "off"), default="refresh", help="the picture around the "
                   "face: sent once, and again when it changes lastingly (default), only once, or not (black)")
    p.add_argument("--scene-budget", type=float, default=EncoderConfig.scene_budget_bps, metavar="BIT/S",
                   help=f"long-run rate of the scene refreshes (default {EncoderConfig.scene_budget_bps:g})")
    p.add_argument("--appearance-modes", type=int, default=EncoderConfig.appearance_modes, metavar="K",
                   help="appearance coefficients a frame may carry: after the first seconds the encoder learns the "
                        "person's appearance model (PCA of the face texture) and sends it with up to K modes when "
                        f"that measurably pays; 0: the one-time texture throughout (default "
                        f"{EncoderConfig.appearance_modes})")
    p.add_argument("--appearance-budget", type=float, default=EncoderConfig.appearance_budget_bps, metavar="BIT/S",
                   help="what the appearance model (amortised over 60 s) and its coefficients may cost together "
                        f"(default {EncoderConfig.appearance_budget_bps:g})")
    p.add_argument("--no-analysis", action="store_true", help="skip the analysis-by-synthesis (nothing measured)")
    p.add_argument("--wait-for-decoder", type=float, default=0.0, metavar="SECONDS",
                   help="wait up to SECONDS for a subscriber before the first frame (default: start at once)")
    p.add_argument("--linger", type=float, default=0.3, metavar="S", help="wait S s after the last frame (flush)")
    p.add_argument("--record", metavar="FILE", help="write the dequantised parameters sent (.npz) at the end, "
                   "with each frame's source index, analysis-by-synthesis residual, timings and bytes")
    p.add_argument("--save-source", metavar="FILE",
                   help="append each sent frame's source image (RGB bytes, H x W x 3 uint8, --record's row order) "
                        "to FILE, e.g. to compare a camera's frames with what a decoder drew")
    p.add_argument("--texture-refresh", action="store_true",
                   help="send a new texture when the analysis-by-synthesis residual stays past its learnt "
                        "threshold while the tracker's fit is good (a lighting change); counted in the bit rate")
    p.add_argument("--no-align", action="store_true",
                   help="send the tracker's parameters as found, not aligned to the decoder's texture by the "
                        "encoder's Gauss-Newton refinement (encoder.texture_alignment)")
    p.add_argument("--scene-motion", action="store_true",
                   help="frames also carry the scene's motion: the shifts of the scene mesh's head and outer rings "
                        "that block matching finds beyond what the face's pose moves (encoder.scene_motion; 4 "
                        "values a frame); off by default: the scene follows the face's pose alone")
    p.add_argument("--aus", default=",".join(SENT_AUS), metavar="A,B,...",
                   help="tracking: the action units tracked and sent (Candide-3's names; default: the paper's six "
                        "and eyes_closed)")
    p.add_argument("--enrol-seconds", type=float, default=None, metavar="S",
                   help="tracking: length of the enrolment window (default 1 s; shorter for short inputs)")
    p.add_argument("--frame-cpu", type=int, default=None, metavar="N",
                   help="run the frame loop (capture, tracking, coding, analysis-by-synthesis) on CPU N alone; "
                        "Zenoh's threads, started first, keep the CPUs the process was given")
    p.add_argument("--quiet", action="store_true", help="only the final summary line")
    return p


def check_args(args) -> None:
    if args.frames is not None and args.frames < 1:
        raise InputError("--frames must be at least 1")
    if args.fps is not None and not (0 < args.fps <= 1000):
        raise InputError("--fps must be in (0, 1000]")
    parse_aus(args.aus)
    if not 0.1 <= args.step_scale <= 10.0:
        raise InputError("--step-scale must be in [0.1, 10]")
    if args.enrol_seconds is not None and not (0 < args.enrol_seconds <= 60):
        raise InputError("--enrol-seconds must be in (0, 60]")
    if args.frame_cpu is not None and not 0 <= args.frame_cpu < (os.cpu_count() or 1):
        raise InputError(f"--frame-cpu {args.frame_cpu}: this machine has CPUs 0..{(os.cpu_count() or 1) - 1}")
    if args.input.endswith(".npz") and (args.params or args.init_from):
        raise InputError("INPUT is already a parameter file: drop --params/--init-from (or give a video)")
    if args.video and not args.input.endswith(".npz"):
        raise InputError("--video goes with a parameter-file INPUT (.npz)")


def open_input(args):
    """(source or None, replayed ParamTrack or None): INPUT's frames and, for a replay, its parameters."""
    replay = load_track(args.input if args.input.endswith(".npz") else args.params) \
        if args.input.endswith(".npz") or args.params else None
    spec = args.video if args.input.endswith(".npz") else args.input
    return (open_source(spec) if spec else None), replay


def frames_of(source, replay):
    """(frame, capture time ns) to encode: the source's (as many as the replayed rows, if replaying), or no
    frame per row of a bare parameter file."""
    if source is None:
        return ((None, time.time_ns()) for _ in range(len(replay)))
    return itertools.islice(source.timed(), len(replay) if replay is not None else None)


def make_encoder(args, source, replay, datagram: bool = False) -> Encoder:
    size = tuple(source.size if source is not None else replay.image_size)
    fps = float(args.fps or (source.fps if source is not None else replay.fps))
    enrol = {} if args.enrol_seconds is None else {"enrol_seconds": float(args.enrol_seconds)}
    tracker = TrackerConfig(au_names=parse_aus(args.aus), enrol_aside_seconds=ENROL_ASIDE_S, **enrol)
    period = args.intra_period if args.intra_period is not None else max(1, round(INTRA_PERIOD_S * fps))
    config = EncoderConfig(tracker, period, args.hysteresis, not args.no_texture, not args.no_analysis,
                           args.texture_refresh, args.scene != "off", args.scene == "refresh",
                           live=source is not None and source.live, bundle=args.bundle, stats=StatsEvery(args.stats),
                           scene_budget_bps=args.scene_budget, appearance_modes=args.appearance_modes,
                           appearance_budget_bps=args.appearance_budget, scene_motion=args.scene_motion,
                           step_scale=args.step_scale, picture_codec=args.picture_codec,
                           scene_codec=args.scene_codec,
                           align=not args.no_align, announce_setup=datagram)
    init = load_initial_fit(args.init_from, size) if args.init_from and replay is None else None
    return Encoder(size, fps, config, init=init, replay=replay)


def say(args, text: str) -> None:
    if not args.quiet and text:
        print(f"{PROG}: {text}", file=sys.stderr, flush=True)


def start_session(args, encoder: Encoder, pub: EncoderPublisher, setup, stop: threading.Event) -> None:
    """The session exists: wait for a decoder if asked, then publish its setup (which a decoder that comes
    later fetches by query) and declare the liveliness token; a word about it."""
    deadline = time.monotonic() + args.wait_for_decoder
    while not pub.subscribers_present() and time.monotonic() < deadline and not stop.is_set():
        time.sleep(0.01)
    for packet in setup:
        pub.publish(packet)
    pub.announce()
    pub.on_setup_query = encoder.request_intra        # a late joiner gets an intra frame at once
    if args.wait_for_decoder > 0:
        time.sleep(0.05)          # the subscriber is there; let the setup reach it before the frames
    info, b = encoder.info, encoder.setup_bytes
    say(args, f"session {args.session!r} epoch {info.epoch:08x}: {info.image_size[0]}x{info.image_size[1]} at "
              f"{info.fps:g} fps, {info.n_params} parameters, intra every {info.intra_period} frames, texture "
              f"{b['texture']} bytes, scene {b['scene']} bytes")


def publish(args, encoder: Encoder, pub: EncoderPublisher, out, stop: threading.Event) -> bool:
    """Put one encode()'s packets on the wire (the session's setup first when it just started); True when it
    started the session."""
    if out.session_started:
        start_session(args, encoder, pub, out.setup, stop)
    for packet in out.packets:
        pub.publish(packet)
    return out.session_started


def analyse(args, encoder: Encoder, pub: EncoderPublisher, totals: SentTotals, record, saver) -> None:
    """The analysis-by-synthesis of the frames just published, its stats (and any refresh) on the wire."""
    learnt = len(encoder.appearance_learnings)
    done = encoder.analyse()
    for packet in done.packets:
        pub.publish(packet)
    for outcome in encoder.appearance_learnings[learnt:]:
        say(args, outcome.describe())
    for report in done.frames:
        if report.verdict is Verdict.REFRESH and encoder.refreshes and encoder.refreshes[-1] == report.seq:
            say(args, f"texture refresh after frame {report.seq} ({len(encoder.texture.packet.data)} bytes): "
                      f"the residual stayed below {encoder.quality_loop.threshold.psnr_db:.2f} dB with a good fit")
        if saver is not None:
            saver.write(report.image)
        if record is not None:
            record.add(report)
        totals.add(report)
        if totals.frames % max(1, int(round(encoder.fps * 10))) == 0:
            say(args, totals.summary(encoder))


def stream(args, encoder: Encoder, frames, pub: EncoderPublisher, live: bool, stop: threading.Event,
           record: SendRecord | None, saver: SourceRecorder | None) -> SentTotals:
    """The frame loop: pace, capture, encode, publish, analyse, publish its stats. A file is paced at its
    frame rate, each frame captured at its time on that schedule (read ahead by main's ReadAhead while the loop
    waits, as a camera's frames arrive decoded; a frame read late is late from then on);
    when the encoder fell behind by more than STALL_FRAMES frames, the schedule restarts: a file's frames are not
    owed for that time (a camera's would have waited it: `totals.behind_s` keeps each restart, the summary line
    and the record say so). A camera's frames carry the time they were taken."""
    totals = SentTotals()
    fps = encoder.fps
    paced = not (live or args.as_fast_as_possible)
    wall = time.time() - time.monotonic()          # monotonic -> Unix seconds
    t0 = None            # monotonic time of source frame 0
    i = 0                # source frame index
    while not stop.is_set() and (args.frames is None or i < args.frames):
        if t0 is not None and paced:
            delay = t0 + i / fps - time.monotonic()
            if delay < -STALL_FRAMES / fps:
                totals.behind_s.append(-delay)
                t0 -= delay
            elif delay > 0 and stop.wait(delay):
                break
        item = next(frames, StopIteration)
        if item is StopIteration:
            break
        t0 = time.monotonic() if t0 is None else t0
        image, capture_ns = item
        if paced:
            capture_ns = int((wall + t0 + i / fps) * 1e9)
        out = encoder.encode(image, capture_ns)
        i += 1
        if not encoder.started and i == 1:
            say(args, "enrolling the face (the session starts when the model is ready)")
        if publish(args, encoder, pub, out, stop):
            t0 = time.monotonic() - (i - 1) / fps     # the start and the wait took their time: no frames owed
        analyse(args, encoder, pub, totals, record, saver)
    if not stop.is_set():
        publish(args, encoder, pub, encoder.finish(), stop)          # an input shorter than the start
        analyse(args, encoder, pub, totals, record, saver)
    return totals


def main(argv=None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    check_args(args)
    config = config_for(zenoh_options(args))
    source, replay = open_input(args)
    stop = threading.Event()
    stop_on_signals(stop)
    saver = ahead = None
    try:
        encoder = make_encoder(args, source, replay, datagram_link(config))
        live = source is not None and source.live
        saver = SourceRecorder(args.save_source, encoder.frame_size) if args.save_source else None
        record = SendRecord() if args.record else None
        with encoder, session_of(config) as zs, EncoderPublisher(
                zs, args.session, args.zenoh_timestamps, datagram_link(config), intra=encoder.request_intra) as pub:
            frames = frames_of(source, replay)
            if source is not None and not (live or args.as_fast_as_possible):
                frames = ahead = ReadAhead(frames, avoid_cpu=args.frame_cpu)   # a paced file: read while the loop waits
            pin_this_thread(args.frame_cpu)        # the frame loop only: Zenoh's threads, started first, run elsewhere
            totals = stream(args, encoder, frames, pub, live, stop, record, saver)
            pub.close(linger=args.linger)
    finally:
        if ahead is not None:
            ahead.close()
        if source is not None:
            source.close()
        if saver is not None:
            saver.close()
    if not encoder.started:
        if stop.is_set():
            print(f"{PROG}: stopped before the session started: nothing sent", file=sys.stderr, flush=True)
            return 0
        raise InputError("no face found: nothing was sent")
    print(f"{PROG}: {totals.summary(encoder)}", file=sys.stderr, flush=True)
    say(args, pub.feedback.describe())
    if record is not None:
        record.save(args.record, encoder, totals)
    return 0


if __name__ == "__main__":
    sys.exit(run(main, prog=PROG))
