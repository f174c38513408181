"""`python -m decoder --session NAME ...`: subscribe to a videophone session over Zenoh and hand every sample to
decoder.Decoder, which decodes the animation parameters in order and renders the textured face of every frame
(the decoder half of Fig. 1, Sec. II, as a program); the frames go to the outputs.

A decoder started before its encoder waits for it; one joining late fetches info and texture by query and
starts drawing at the next intra frame; an encoder that leaves or restarts (new epoch) is followed without a
restart. `--report FILE` writes the decoder's share of the loopback report keys (ARCHITECTURE.md).
On a lossy link (UDP) it asks the encoder, over the back channel (protocol.feedback), for frames it missed and
for an intra frame when it cannot decode, keeps asking for the setup until it has it, opens a new Zenoh session
when the link's state is broken and ends a session whose end it never heard of (decoder.link_watch).
"""
from __future__ import annotations

import logging
import queue
import sys
import threading
import time

import cv2

from common.cli import ArgumentParser, InputError, add_zenoh_arguments, run, stop_on_signals, zenoh_options
from decoder.codec import Decoder, EncoderLeft, EpochStarted, RenderedFrame, SetupNeeded
from decoder.link_watch import LinkWatch, Verdict
from decoder.record import DecodeRecord
from decoder.report import write_report
from decoder.sink import FrameSink, check_video_path
from protocol.session import (DecoderSubscription, SessionError, closing_session, config_for, datagram_link,
                              open_session)

PROG = "python -m decoder"
log = logging.getLogger("decoder")

END_GRACE = 0.5          # seconds to wait for straggling frames after the encoder's token went away
REORDER_MS, REORDER_MS_DATAGRAM = 100.0, 200.0   # default waits for a missing frame: TCP, UDP (a resend: 1 RTT)
REOPEN_TRIES = 20        # a new Zenoh session: its listener may need the old one's port a moment longer


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description="Receive a videophone session over Zenoh and render the face.")
    p.add_argument("--session", required=True, help="session name: keys mbvp/NAME/...")
    add_zenoh_arguments(p)
    p.add_argument("--out", metavar="VIDEO", help="write the rendered frames to a video "
                   "(.mp4/.m4v/.mov: H.264, browser-playable; .avi/.mkv: lossless FFV1)")
    p.add_argument("--frames-dir", metavar="DIR", help="also write every rendered frame as a PNG into DIR")
    p.add_argument("--frames-raw", metavar="FILE", help="also append every rendered frame's RGB bytes (H x W x 3, "
                   "uint8, rendering order = --record's rows) to FILE: lossless, cheaper than PNG")
    p.add_argument("--report", metavar="FILE", help="write a JSON report when the decoder stops")
    p.add_argument("--record", metavar="FILE", help="write the decoded parameters (.npz) when the decoder stops")
    p.add_argument("--exit-on-end", action="store_true",
                   help="exit when the encoder leaves (its liveliness token goes) after sending frames")
    p.add_argument("--max-seconds", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--reorder-frames", type=int, default=8, metavar="N", help="reorder buffer depth (frames)")
    p.add_argument("--reorder-ms", type=float, default=None, metavar="MS",
                   help=f"longest wait for a missing frame before it is counted lost (default {REORDER_MS:g}; "
                        f"{REORDER_MS_DATAGRAM:g} on a UDP link, where a lost frame is sent again on request)")
    p.add_argument("--no-feedback", action="store_true",
                   help="never ask the encoder for missed frames, intra frames or the setup (no back channel)")
    p.add_argument("--quiet", action="store_true", help="warnings and the final line only")
    return p


class Outputs:
    """Where the rendered frames go: the video/PNG/raw sink (at the first epoch's size) and the record."""

    def __init__(self, args):
        self.sink = FrameSink(args.out, args.frames_dir, raw=args.frames_raw)
        self.record = DecodeRecord() if args.record else None
        self.size = None

    def new_epoch(self, info) -> None:
        if self.size is None:
            self.size = tuple(info.image_size)
            self.sink.fps = info.fps

    def show(self, shown: RenderedFrame) -> None:
        if self.sink.active:
            frame = shown.rgb
            if frame.shape[:2] != (self.size[1], self.size[0]):
                frame = cv2.resize(frame, self.size, interpolation=cv2.INTER_AREA)
            self.sink.write(frame)
        if self.record is not None:
            self.record.add(shown)


def receive(args, decoder: Decoder, outputs: Outputs, sub: DecoderSubscription, deliveries, stop, started,
            watch: LinkWatch) -> bool:
    """The loop: samples in, frames drawn and written, until stopped (signal, --max-seconds, --exit-on-end);
    True when it stopped for a new Zenoh session (the link watch's verdict)."""
    end_at = None
    last_progress = time.monotonic()
    report = decoder.report
    while not stop.is_set():
        now = time.monotonic()
        if args.max_seconds is not None and now - started >= args.max_seconds:
            break
        try:   # wake often only while the reorder buffer waits for a missing frame or the end is near
            d = deliveries.get(timeout=0.005 if len(decoder.receiver.buffer) or end_at is not None else 0.1)
        except queue.Empty:
            d = None
        if d is not None:
            watch.arrived(d)
        items = decoder.deliver(d) if d is not None else []
        if deliveries.empty():      # what came while this process was descheduled first: a resend may be there
            items += decoder.poll(time.time())
        for item in items:                       # frames and events, in the order they happened
            watch.event(item)
            if isinstance(item, RenderedFrame):
                outputs.show(item)
            elif isinstance(item, SetupNeeded):
                sub.request_setup_soon(urgent=item.urgent)
            elif isinstance(item, EpochStarted):
                outputs.new_epoch(item.info)
                end_at = None
            elif isinstance(item, EncoderLeft):
                log.info("the encoder left")
                if args.exit_on_end and report.frames_received > 0:
                    end_at = time.monotonic() + END_GRACE
        if end_at is not None and time.monotonic() >= end_at and deliveries.empty():
            break
        verdict = watch.tick(time.monotonic())
        if verdict is Verdict.ENDED:
            break
        if verdict is Verdict.RESTART:
            return True
        if not args.quiet and report.frames_received and time.monotonic() - last_progress >= 10.0:
            last_progress = time.monotonic()
            log.info("%d frames received, %d lost, %d rendered", report.frames_received, decoder.frames_lost,
                     report.frames_rendered)


def reopen(config):
    """A new Zenoh session for the decoder, retried while the old one's listener still holds its port."""
    for attempt in range(REOPEN_TRIES):
        try:
            return open_session(config)
        except SessionError:
            if attempt == REOPEN_TRIES - 1:
                raise
            time.sleep(0.1)


def main(argv=None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format=f"{PROG}: %(message)s", stream=sys.stderr)
    if args.out:
        check_video_path(args.out)
    if args.reorder_frames < 1 or (args.reorder_ms or 0) < 0:
        raise InputError("--reorder-frames must be >= 1 and --reorder-ms >= 0")
    config = config_for(zenoh_options(args))
    datagram = datagram_link(config)
    reorder_ms = args.reorder_ms if args.reorder_ms is not None else REORDER_MS_DATAGRAM if datagram else REORDER_MS
    decoder = Decoder(args.reorder_frames, reorder_ms)
    outputs = Outputs(args)
    stop = threading.Event()
    stop_on_signals(stop)
    deliveries: queue.Queue = queue.Queue()
    started = time.monotonic()
    watch = LinkWatch(decoder, args.session, not args.no_feedback, args.exit_on_end, datagram)
    try:
        again, zs = True, open_session(config)
        while again:
            with closing_session(zs), DecoderSubscription(zs, args.session, deliveries.put, datagram) as sub:
                if not watch.restarts:                   # the session name is checked: say it once
                    log.info("waiting for session %r", args.session)
                watch.attach(zs, sub)
                sub.request_setup_soon()
                again = receive(args, decoder, outputs, sub, deliveries, stop, started, watch)
            zs = reopen(config) if again else None
        for item in decoder.flush():
            if isinstance(item, RenderedFrame):
                outputs.show(item)
    finally:
        decoder.close()
        outputs.sink.close()
    result = decoder.report.as_dict(decoder.frames_lost, decoder.receiver.buffer.late)
    result.update(watch.summary())
    result["intra_period"] = decoder.info.intra_period if decoder.info is not None else None
    if outputs.sink.error:
        sys.stderr.write(f"{PROG}: warning: video output stopped: {outputs.sink.error}\n")
    if args.report:
        write_report(args.report, result)
    if outputs.record is not None:
        if decoder.info is None:
            sys.stderr.write(f"{PROG}: warning: no session was received, {args.record} not written\n")
        else:
            outputs.record.save(args.record, decoder.info)
    lat = result["latency_ms"]
    sys.stderr.write(f"{PROG}: received {result['frames_received']} frames, lost {result['frames_lost']}, "
                     f"{result['fps']:.1f} fps, {result['bitrate_bps']:.0f} bit/s, latency p50 {lat['p50']:.1f} "
                     f"p99 {lat['p99']:.1f} ms, {sum(result['rejected'].values())} rejected\n")
    return 0


if __name__ == "__main__":
    sys.exit(run(main, prog=PROG))
