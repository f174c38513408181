"""`python -m decoder --session NAME ...`: subscribe to a videophone session over Zenoh, decode the animation
parameters in order and render the textured face for every frame (the decoder half of Fig. 1, Sec. II).

A decoder started before its encoder waits for it; one joining late fetches info and texture by query and
starts drawing at the next intra frame; an encoder that leaves or restarts (new epoch) is followed without a
restart. `--report FILE` writes the decoder's share of the loopback report keys (ARCHITECTURE.md).
"""
from __future__ import annotations

import logging
import queue
import sys
import threading
import time

import numpy as np

from common.cli import ArgumentParser, InputError, run, stop_on_signals
from decoder.receiver import DecodedFrame, Receiver
from decoder.report import DecoderReport, write_report
from decoder.sink import FrameSink, check_video_path
from protocol.session import DecoderSubscription, add_zenoh_arguments, config_from_args, open_session

PROG = "python -m decoder"
log = logging.getLogger("decoder")

END_GRACE = 0.5          # seconds to wait for straggling frames after the encoder's token went away
SETUP_RETRY = 0.5        # at most one info/texture query per this many seconds


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description="Receive a videophone session over Zenoh and render the face.")
    p.add_argument("--session", required=True, help="session name: keys mbvp/NAME/...")
    add_zenoh_arguments(p)
    p.add_argument("--out", metavar="VIDEO", help="write the rendered frames to a video "
                   "(.mp4/.mov/.m4v: mp4v, .avi: MJPG, .mkv: H.264 via PyAV)")
    p.add_argument("--frames-dir", metavar="DIR", help="also write every rendered frame as a PNG into DIR")
    p.add_argument("--frames-raw", metavar="FILE", help="also append every rendered frame's RGB bytes (H x W x 3, "
                   "uint8, rendering order = --record's rows) to FILE: lossless, cheaper than PNG")
    p.add_argument("--report", metavar="FILE", help="write a JSON report when the decoder stops")
    p.add_argument("--record", metavar="FILE", help="write the decoded parameters (.npz) when the decoder stops")
    p.add_argument("--exit-on-end", action="store_true",
                   help="exit when the encoder leaves (its liveliness token goes) after sending frames")
    p.add_argument("--max-seconds", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--reorder-frames", type=int, default=8, metavar="N", help="reorder buffer depth (frames)")
    p.add_argument("--reorder-ms", type=float, default=100.0, metavar="MS",
                   help="longest wait for a missing frame before it is counted lost")
    p.add_argument("--quiet", action="store_true", help="warnings and the final line only")
    return p


class SetupRequester:
    """Runs the info/texture queries on a worker thread (a Zenoh get blocks), one at a time: a request made
    while one runs is done right after it; repeated requests are spaced by SETUP_RETRY seconds."""

    def __init__(self, sub: DecoderSubscription):
        self.sub = sub
        self._lock = threading.Lock()
        self._running = False
        self._again = False
        self._last = -SETUP_RETRY

    def request(self, urgent: bool = False) -> None:
        with self._lock:
            if self._running:
                self._again = True
                return
            if not urgent and time.monotonic() - self._last < SETUP_RETRY:
                return
            self._running = True
        threading.Thread(target=self._work, name="setup-query", daemon=True).start()

    def _work(self) -> None:
        while True:
            self._last = time.monotonic()
            try:
                self.sub.request_setup(timeout=1.0)
            except Exception as e:   # a closing session: nothing to do
                log.debug("setup query failed: %s", e)
            with self._lock:
                if not self._again:
                    self._running = False
                    return
                self._again = False


class Display:
    """Rendering and output for whichever epoch is current: one FaceAnimator per epoch, one FrameSink."""

    def __init__(self, sink: FrameSink, report: DecoderReport, record: bool):
        self.sink, self.report = sink, report
        self.animator = None
        self.size = None
        self.rows = []           # (seq, epoch, params, frozen, latency ms, decoder ms) per frame, for --record
        self._record = record
        self.info = None

    @staticmethod
    def warm_up() -> None:
        """Create the GL context and compile the face program now, not when the first frame is due."""
        from common.renderer import Renderer
        from common.projection import FaceShape
        with Renderer(64, 64) as r:
            r.render_params(FaceShape(), np.zeros(12))

    def new_epoch(self, info) -> None:
        from decoder.animator import FaceAnimator
        if self.animator is not None:
            self.animator.close()
        self.info = info
        self.animator = FaceAnimator(info)
        self.animator.draw(np.zeros(info.n_params))    # warm up the GL pipeline before the first frame
        if self.size is None:
            self.size = tuple(info.image_size)
            self.sink.fps = info.fps

    def set_texture(self, texture) -> None:
        self.animator.set_texture(texture)

    def show(self, f) -> None:
        if self.info is None or f.epoch != self.info.epoch:
            return               # not this epoch's (cannot happen in the Receiver's order; defensive)
        if f.params is None:     # before the first decodable (intra) frame of this epoch
            self.report.frames_waiting_intra += 1
            return
        frame, _ = self.animator.draw(f.params)
        done = time.time()
        latency, decode = (done - f.capture_time) * 1e3, (done - f.recv_time) * 1e3
        self.report.rendered(latency, decode, f.frozen)
        if self.report.first_rendered_intra_pos is None:
            self.report.first_rendered_intra_pos = f.intra_pos
        if self.sink.active:
            if frame.shape[:2] != (self.size[1], self.size[0]):
                import cv2
                frame = cv2.resize(frame, self.size, interpolation=cv2.INTER_AREA)
            self.sink.write(frame)
        if self._record:
            self.rows.append((f.seq, f.epoch, f.params.copy(), f.frozen, latency, decode))

    def close(self) -> None:
        if self.animator is not None:
            self.animator.close()
        self.sink.close()


def write_record(path, rows, info) -> None:
    from common.param_file import ParamFileError, ParamTrack
    from common.projection import FaceShape
    if info is None:
        sys.stderr.write(f"{PROG}: warning: no session was received, {path} not written\n")
        return
    shape = FaceShape(au_names=info.au_names, su_names=info.shape_names, sigma=info.shape)
    w, h = info.image_size
    rows = [r for r in rows if r[1] == info.epoch]     # the last epoch (its parameter names)
    params = np.array([r[2] for r in rows], float).reshape(-1, info.n_params)
    verts = np.array([shape.project(p, w, h) for p in params]).reshape(-1, 113, 2)
    track = ParamTrack(list(info.names), params, list(info.shape_names), np.asarray(info.shape, float), verts,
                       (w, h), info.fps, {"seq": np.array([r[0] for r in rows], np.int64),
                                          "frozen": np.array([r[3] for r in rows], bool),
                                          "latency_ms": np.array([r[4] for r in rows], float),
                                          "decoder_ms": np.array([r[5] for r in rows], float)})
    try:
        track.save(path)
    except ParamFileError as e:
        raise InputError(str(e)) from None


def main(argv=None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format=f"{PROG}: %(message)s", stream=sys.stderr)
    if args.out:
        check_video_path(args.out)
    if args.reorder_frames < 1 or args.reorder_ms < 0:
        raise InputError("--reorder-frames must be >= 1 and --reorder-ms >= 0")
    config = config_from_args(args)
    report = DecoderReport()
    receiver = Receiver(report, reorder_capacity=args.reorder_frames, reorder_wait=args.reorder_ms / 1e3)
    display = Display(FrameSink(args.out, args.frames_dir, raw=args.frames_raw), report, bool(args.record))
    display.warm_up()
    stop = threading.Event()
    stop_on_signals(stop)
    deliveries: queue.Queue = queue.Queue()
    started = time.monotonic()
    try:
        with open_session(config) as zs, DecoderSubscription(zs, args.session, deliveries.put) as sub:
            log.info("waiting for session %r", args.session)
            setup = SetupRequester(sub)
            setup.request()
            receive(args, receiver, display, deliveries, setup, stop, started)
            for item in receiver.flush():
                display.show(item)
    finally:
        display.close()
    result = report.as_dict(receiver.frames_lost, receiver.buffer.late)
    if display.sink.error:
        sys.stderr.write(f"{PROG}: warning: video output stopped: {display.sink.error}\n")
    if args.report:
        write_report(args.report, result)
    if args.record:
        write_record(args.record, display.rows, display.info)
    lat = result["latency_ms"]
    sys.stderr.write(f"{PROG}: received {result['frames_received']} frames, lost {result['frames_lost']}, "
                     f"{result['fps']:.1f} fps, {result['bitrate_bps']:.0f} bit/s, latency p50 {lat['p50']:.1f} "
                     f"p99 {lat['p99']:.1f} ms, {sum(result['rejected'].values())} rejected\n")
    return 0


def receive(args, receiver: Receiver, display: Display, deliveries, setup, stop, started) -> None:
    """The loop: samples in, frames drawn, until stopped (signal, --max-seconds, or --exit-on-end)."""
    end_at = None
    last_progress = time.monotonic()
    while not stop.is_set():
        now = time.monotonic()
        if args.max_seconds is not None and now - started >= args.max_seconds:
            break
        try:   # wake often only while the reorder buffer waits for a missing frame or the end is near
            d = deliveries.get(timeout=0.005 if len(receiver.buffer) or end_at is not None else 0.1)
        except queue.Empty:
            d = None
        items = receiver.handle(d) if d is not None else []
        items += receiver.poll(time.time())
        for item in items:                       # frames and events, in the order they happened
            if isinstance(item, DecodedFrame):
                display.show(item)
            elif item.kind == "setup":
                setup.request(urgent=receiver.epoch is None)
            elif item.kind == "epoch":
                display.new_epoch(item.value)
                end_at = None
            elif item.kind == "texture":
                display.set_texture(item.value)
            elif item.kind == "gone":
                log.info("the encoder left")
                if args.exit_on_end and receiver.report.frames_received > 0:
                    end_at = time.monotonic() + END_GRACE
        if end_at is not None and time.monotonic() >= end_at and deliveries.empty():
            break
        if not args.quiet and receiver.report.frames_received and time.monotonic() - last_progress >= 10.0:
            last_progress = time.monotonic()
            r = receiver.report
            log.info("%d frames received, %d lost, %d rendered", r.frames_received, receiver.frames_lost,
                     r.frames_rendered)


if __name__ == "__main__":
    sys.exit(run(main, prog=PROG))
