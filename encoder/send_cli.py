"""`python -m encoder send INPUT --session NAME ...`: source -> tracker (or a recorded parameter file) ->
quantise and code -> publish over Zenoh, paced at the source frame rate (the encoder half of Fig. 1, Sec. II).

INPUT is a video file, an image folder or `camera:N` (tracked live), or a parameter file `.npz` (replayed;
with `--video` its frames give the texture). `--params FILE` replays FILE's parameters against INPUT's frames.
"""
from __future__ import annotations

import signal
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from common.cli import ArgumentParser, InputError, run
from common.param_file import ParamFileError, ParamTrack, load_track
from common.projection import FaceShape
from protocol.session import EncoderPublisher, add_zenoh_arguments, config_from_args, open_session

PROG = "python -m encoder send"
TEXTURE_SIZE = (256, 256)


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description="Track (or replay) a face and publish its coded animation "
                       "parameters over Zenoh: info + texture once, then one frame message per frame.")
    p.add_argument("input", metavar="INPUT", help="video file, image folder, camera:N, or a parameter file .npz")
    p.add_argument("--session", required=True, help="session name: keys mbvp/NAME/...")
    add_zenoh_arguments(p)
    p.add_argument("--params", metavar="FILE", help="replay this parameter file against INPUT's frames "
                   "instead of tracking (INPUT then only gives the texture and the pacing)")
    p.add_argument("--video", metavar="FILE", help="with a .npz INPUT: the video whose first frame gives the texture")
    p.add_argument("--as-fast-as-possible", action="store_true",
                   help="do not pace files at their frame rate (cameras pace themselves)")
    p.add_argument("--fps", type=float, default=None, help="override the source frame rate")
    p.add_argument("--frames", type=int, default=None, metavar="N", help="stop after N frames")
    p.add_argument("--intra-period", type=int, default=None, metavar="N",
                   help="an intra frame at least every N frames (default: 2 s of frames)")
    p.add_argument("--hysteresis", type=float, default=0.0, metavar="STEPS",
                   help="quantiser noise gate in steps (0 = plain rounding)")
    p.add_argument("--no-texture", action="store_true", help="send no texture (decoders draw a grey face)")
    p.add_argument("--wait-for-decoder", type=float, default=0.0, metavar="SECONDS",
                   help="wait up to SECONDS for a subscriber before the first frame (default: start at once)")
    p.add_argument("--linger", type=float, default=0.3, metavar="SECONDS",
                   help="after the last frame, wait this long before leaving so late packets flush")
    p.add_argument("--record", metavar="FILE", help="write the dequantised parameters sent (.npz) at the end")
    p.add_argument("--quiet", action="store_true", help="only the final summary line")
    return p


# ---------------------------------------------------------------------------------------------- frame feeds

@dataclass
class FeedFrame:
    """One frame's worth of encoder input: parameters p' (Eq. 6) and what the tracker says about them."""

    params: np.ndarray | None         # (P,) or None when the face is lost
    image: np.ndarray | None = None   # RGB source frame, when there is one
    lost: bool = False
    reinitialised: bool = False
    iterations: int = 0
    error: float = 0.0


class Feed:
    """Where parameters come from: names, shape sigma, image size and frame rate; `images()` yields the
    source frames (None per frame for a bare parameter file), `analyse(i, image)` turns frame i into a
    FeedFrame (tracking it, or reading the recorded row), `texture()` gives the one-time texture."""

    live = False                      # a camera: paced by the device, not by us

    def images(self):
        raise NotImplementedError

    def analyse(self, i: int, image) -> FeedFrame:
        raise NotImplementedError

    has_texture = False

    def texture(self):
        return None

    def close(self) -> None:
        pass


class ReplayFeed(Feed):
    """A recorded parameter file (`demo synth` truth or `encoder track` output), frame by frame, with the
    source's images alongside when there is a source (they give the texture and, later, the analysis)."""

    def __init__(self, track: ParamTrack, source=None):
        self.track, self.source = track, source
        self.names, self.shape_names = list(track.names), list(track.shape_names)
        self.shape = np.asarray(track.shape, float)
        self.image_size, self.fps = tuple(track.image_size), float(track.fps)
        self._first = None
        self.has_texture = source is not None

    def images(self):
        if self.source is None:
            yield from (None for _ in range(len(self.track)))
            return
        for i, image in enumerate(self.source):
            if i >= len(self.track):
                return
            yield image

    def analyse(self, i, image) -> FeedFrame:
        t = self.track
        if i == 0:
            self._first = image
        lost = t.tracker.get("lost")
        is_lost = bool(lost[i]) if lost is not None else not np.all(np.isfinite(t.params[i]))
        get = lambda k, d: t.tracker[k][i] if k in t.tracker else d
        return FeedFrame(None if is_lost else t.params[i], image, is_lost,
                         iterations=int(get("iterations", 0)), error=float(get("error", 0.0)))

    def texture(self):
        if self._first is None:
            return None
        from common.warp import extract_texture
        t = self.track
        shape = FaceShape(au_names=t.au_names, su_names=t.shape_names, sigma=t.shape)
        return extract_texture(self._first, shape.project(t.params[0], *t.image_size))[0]

    def close(self):
        if self.source is not None:
            self.source.close()


def _tracker_feed(source) -> Feed:
    """Live tracking with the AAM tracker (Sec. IV-VII)."""
    source.close()
    raise InputError("live tracking is not wired in yet; replay a parameter file with --params FILE")


def open_feed(args) -> Feed:
    from encoder.sources import open_source
    if args.input.endswith(".npz"):
        if args.params:
            raise InputError("INPUT is already a parameter file: drop --params (or give a video as INPUT)")
        track = _load(args.input)
        source = open_source(args.video) if args.video else None
        return ReplayFeed(track, source)
    if args.video:
        raise InputError("--video goes with a parameter-file INPUT (.npz)")
    source = open_source(args.input)
    if args.params:
        track = _load(args.params)
        if tuple(source.size) != tuple(track.image_size):
            source.close()
            raise InputError(f"{args.params} was tracked on {track.image_size[0]}x{track.image_size[1]} images, "
                             f"{args.input} is {source.size[0]}x{source.size[1]}")
        return ReplayFeed(track, source)
    return _tracker_feed(source)


def _load(path) -> ParamTrack:
    try:
        return load_track(path)
    except ParamFileError as e:
        raise InputError(str(e)) from None


# ------------------------------------------------------------------------------------------------ the sender

class Sender:
    """Quantises and codes each frame's parameters, publishes frame and stats messages, keeps the totals."""

    def __init__(self, publisher: EncoderPublisher, info, hysteresis: float = 0.0):
        from protocol.parameter_coder import ParameterEncoder
        self.publisher = publisher
        self.info = info
        self.coder = ParameterEncoder(info)
        self.quantiser = info.quantiser
        self.hysteresis = float(hysteresis)
        self.frames = 0
        self.coded_bytes = 0
        self.wire_bytes = 0
        self.encode_ms: list[float] = []
        self.sent_seq: list[int] = []
        self.sent_params: list[np.ndarray] = []   # dequantised, NaN rows for face-lost frames
        self.first_capture = None
        self.last_capture = None
        self._q = None

    def send(self, f: FeedFrame, capture_ns: int, t_start: float) -> None:
        from protocol.messages import STATS_LOST, STATS_REINITIALISED, StatsMessage, encode_message
        if f.params is None:
            msg = self.coder.encode(None, capture_ns=capture_ns, face_lost=True)
            self._q = None
            sent = np.full(self.info.n_params, np.nan)
        else:
            x = np.asarray(f.params, float)
            q = (self.quantiser.quantise_hysteresis(x, self._q, self.hysteresis) if self.hysteresis > 0
                 else self.quantiser.quantise(x))
            msg = self.coder.encode(q, capture_ns=capture_ns)
            self._q = q
            sent = self.quantiser.dequantise(q)
        data = encode_message(msg)
        self.publisher.send_frame(data)
        ms = (time.perf_counter() - t_start) * 1e3     # capture -> published, tracking included
        flags = (STATS_LOST if f.lost else 0) | (STATS_REINITIALISED if f.reinitialised else 0)
        # PSNR/SSIM come from the analysis-by-synthesis loop (issue 6); 0 here means "not measured".
        self.publisher.send_stats(encode_message(StatsMessage.measured(
            msg.seq, self.info.epoch, 0.0, 0.0, max(0.0, f.error), ms, f.iterations, flags)))
        self.frames += 1
        self.coded_bytes += len(msg.coded)
        self.wire_bytes += len(data)
        self.encode_ms.append(ms)
        self.sent_seq.append(msg.seq)
        self.sent_params.append(sent)
        t = capture_ns * 1e-9
        self.first_capture = t if self.first_capture is None else self.first_capture
        self.last_capture = t

    def summary(self) -> str:
        span = (self.last_capture - self.first_capture) if self.frames > 1 else 0.0
        duration = span * self.frames / (self.frames - 1) if self.frames > 1 else 0.0
        bps = 8.0 * self.coded_bytes / duration if duration > 0 else 0.0
        wire = 8.0 * self.wire_bytes / duration if duration > 0 else 0.0
        ms = float(np.mean(self.encode_ms)) if self.encode_ms else 0.0
        return (f"sent {self.frames} frames in {duration:.1f} s: {bps:.0f} bit/s coded parameters "
                f"({wire:.0f} bit/s on the wire), {ms:.2f} ms per frame (mean)")

    def record(self, path, feed: Feed) -> None:
        shape = FaceShape(au_names=feed.names[6:], su_names=feed.shape_names, sigma=feed.shape)
        w, h = feed.image_size
        params = np.array(self.sent_params, float).reshape(-1, self.info.n_params)
        verts = np.array([shape.project(p, w, h) if np.all(np.isfinite(p)) else np.full((113, 2), np.nan)
                          for p in params]).reshape(-1, 113, 2)
        track = ParamTrack(list(feed.names), params, list(feed.shape_names), feed.shape, verts, (w, h), feed.fps,
                           {"seq": np.array(self.sent_seq, np.int64),
                            "lost": ~np.all(np.isfinite(params), axis=1)})
        try:
            track.save(path)
        except ParamFileError as e:
            raise InputError(str(e)) from None


def texture_message(image: np.ndarray, info):
    """The protocol's texture message for a standard-texture-space image."""
    from protocol.texture import encode_texture
    return encode_texture(image, info.epoch)


def main(argv=None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    if args.frames is not None and args.frames < 1:
        raise InputError("--frames must be at least 1")
    if args.fps is not None and not (0 < args.fps <= 1000):
        raise InputError("--fps must be in (0, 1000]")
    config = config_from_args(args)
    from protocol.messages import InfoMessage, ProtocolError
    feed = open_feed(args)
    try:
        fps = float(args.fps or feed.fps)
        with_texture = feed.has_texture and not args.no_texture
        try:
            info = InfoMessage.create(feed.names[6:], feed.image_size, fps, feed.shape_names, feed.shape,
                                      intra_period=args.intra_period,
                                      texture_size=TEXTURE_SIZE if with_texture else (0, 0))
        except ProtocolError as e:
            raise InputError(f"cannot describe this session: {e}") from None
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        with open_session(config) as zs, EncoderPublisher(zs, args.session) as pub:
            sender = Sender(pub, info, args.hysteresis)
            if not args.quiet:
                print(f"{PROG}: session {args.session!r}, epoch {info.epoch:08x}, {feed.image_size[0]}x"
                      f"{feed.image_size[1]} at {fps:g} fps, {len(feed.names)} parameters",
                      file=sys.stderr, flush=True)
            stream(args, feed, pub, sender, info, with_texture, fps, stop)
            pub.close(linger=args.linger)
    finally:
        feed.close()
    print(f"{PROG}: {sender.summary()}", file=sys.stderr, flush=True)
    if args.record:
        sender.record(args.record, feed)
    return 0


def stream(args, feed, pub, sender, info, with_texture, fps, stop) -> None:
    """The frame loop: pace, capture, analyse (track or replay), code and publish; info and texture go out
    with the first frame's analysis, the liveliness token then says the encoder is here."""
    from protocol.messages import encode_message
    t0 = None
    images = feed.images()
    i = 0
    while not stop.is_set() and (args.frames is None or i < args.frames):
        if t0 is not None and not (feed.live or args.as_fast_as_possible):
            delay = t0 + i / fps - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
        image = next(images, StopIteration)
        if image is StopIteration:
            break
        capture_ns, t_capture = time.time_ns(), time.perf_counter()
        f = feed.analyse(i, image)
        if i == 0:
            # session setup: published (and served to late joiners) before the first frame
            pub.publish_info(encode_message(info))
            texture = feed.texture() if with_texture else None
            if texture is not None:
                pub.publish_texture(encode_message(texture_message(texture, info)))
            pub.announce(encode_message(info))
            deadline = time.monotonic() + args.wait_for_decoder
            while not pub.subscribers_present() and time.monotonic() < deadline and not stop.is_set():
                time.sleep(0.01)
            if args.wait_for_decoder > 0:
                time.sleep(0.05)   # the subscriber is declared; let its queries for info/texture settle
                capture_ns, t_capture = time.time_ns(), time.perf_counter()
            t0 = time.monotonic()
        sender.send(f, capture_ns, t_capture)
        i += 1
        if not args.quiet and i % max(1, int(round(fps * 10))) == 0:
            print(f"{PROG}: {sender.summary()}", file=sys.stderr, flush=True)


if __name__ == "__main__":
    sys.exit(run(main, prog=PROG))
