"""`python -m encoder send INPUT --session NAME ...`: source -> tracker (or a recorded parameter file) ->
quantise and code -> publish over Zenoh, paced at the source frame rate (the encoder half of Fig. 1, Sec. II).

INPUT is a video file, an image folder or `camera:N` (tracked live with the AAM tracker, Sec. IV-VII), or a
parameter file `.npz` (replayed; `--video` gives its frames). `--params FILE` replays FILE against INPUT's
frames. The session's info and texture go out once the model is ready (after the tracker's enrolment
window), then one frame message per frame; each frame's analysis-by-synthesis residual goes on `stats` and
drives the QualityLoop (encoder.analysis_by_synthesis): tracker re-initialisation, `--texture-refresh`.
"""
from __future__ import annotations

import math
import os
import re
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from common.cli import ArgumentParser, InputError, run, stop_on_signals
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
                   "instead of tracking (INPUT then gives the texture, the analysis and the pacing)")
    p.add_argument("--video", metavar="FILE", help="with a .npz INPUT: its video (texture and analysis)")
    p.add_argument("--init-from", metavar="FILE", help="tracking: initialise from frame 0 of this parameter file")
    p.add_argument("--as-fast-as-possible", action="store_true",
                   help="do not pace files at their frame rate (cameras pace themselves)")
    p.add_argument("--fps", type=float, default=None, help="override the source frame rate")
    p.add_argument("--frames", type=int, default=None, metavar="N", help="stop after sending N frames")
    p.add_argument("--intra-period", type=int, default=None, metavar="N",
                   help="an intra frame at least every N frames (default: 2 s of frames)")
    p.add_argument("--hysteresis", type=float, default=0.0, metavar="STEPS",
                   help="quantiser noise gate in steps (0 = plain rounding)")
    p.add_argument("--no-texture", action="store_true", help="send no texture (decoders draw a grey face)")
    p.add_argument("--no-analysis", action="store_true",
                   help="skip the per-frame analysis-by-synthesis (stats then carry PSNR 0 = not measured)")
    p.add_argument("--wait-for-decoder", type=float, default=0.0, metavar="SECONDS",
                   help="wait up to SECONDS for a subscriber before the first frame (default: start at once)")
    p.add_argument("--linger", type=float, default=0.3, metavar="SECONDS",
                   help="after the last frame, wait this long before leaving so late packets flush")
    p.add_argument("--record", metavar="FILE", help="write the dequantised parameters sent (.npz) at the end, "
                   "with each frame's source index, analysis-by-synthesis residual, timings and bytes")
    p.add_argument("--save-source", metavar="FILE",
                   help="append each sent frame's source image (RGB bytes, H x W x 3 uint8, --record's row order) "
                        "to FILE, e.g. to compare a camera's frames with what a decoder drew")
    p.add_argument("--texture-refresh", action="store_true",
                   help="send a new texture when the analysis-by-synthesis residual stays past its learnt "
                        "threshold while the tracker's fit is good (a lighting change); counted in the bit rate")
    p.add_argument("--enrol-seconds", type=float, default=None, metavar="S",
                   help="tracking: length of the enrolment window (default 1 s; shorter for short inputs)")
    p.add_argument("--frame-cpu", type=int, default=None, metavar="N",
                   help="run the frame loop (capture, tracking, coding, analysis-by-synthesis) on CPU N alone; "
                        "Zenoh's threads, started first, keep the CPUs the process was given")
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


def _number(x) -> float:
    """np.nan_to_num for one float (NaN -> 0, +-inf -> +-max), without numpy's per-call overhead."""
    x = float(x)
    if math.isfinite(x):
        return x
    return 0.0 if math.isnan(x) else math.copysign(sys.float_info.max, x)


class Feed:
    """Where parameters come from. `images()` yields the source frames (None per frame for a bare parameter
    file); `analyse(i, image)` turns frame i into a FeedFrame (tracking it, or reading the recorded row);
    once `ready` (the tracker's model exists), `names`, `shape_names`, `shape` describe the session and
    `texture()` gives the one-time texture in standard texture space (or None)."""

    live = False                      # a camera: paced by the device, not by us
    ready = True
    names: list
    shape_names: list
    shape: np.ndarray
    image_size: tuple
    fps: float

    def images(self):
        raise NotImplementedError

    def analyse(self, i: int, image) -> FeedFrame:
        raise NotImplementedError

    def texture(self):
        return None

    def enrolment(self):
        """[(image, p')] of the frames the model was learnt on, or None (no enrolment: a replay)."""
        return None

    threshold_info: dict = {}

    def reinitialise(self) -> bool:
        """Ask for a re-initialisation on the next frame; False when this feed cannot (a replay)."""
        return False

    def close(self) -> None:
        pass


class ReplayFeed(Feed):
    """A recorded parameter file (`demo synth` truth or `encoder track` output), frame by frame, with the
    source's images alongside when there is a source (texture and analysis-by-synthesis)."""

    def __init__(self, track: ParamTrack, source=None):
        self.track, self.source = track, source
        self.names, self.shape_names = list(track.names), list(track.shape_names)
        self.shape = np.asarray(track.shape, float)
        self.image_size, self.fps = tuple(track.image_size), float(track.fps)
        self._first = None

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
        lost = t.tracker.get("lost")
        is_lost = bool(lost[i]) if lost is not None else not np.all(np.isfinite(t.params[i]))
        if self._first is None and image is not None and not is_lost:
            self._first = (image, t.params[i])
        get = lambda k, d: t.tracker[k][i] if k in t.tracker else d
        return FeedFrame(None if is_lost else t.params[i], image, is_lost,
                         iterations=int(get("iterations", 0)), error=float(get("error", 0.0)))

    def texture(self):
        if self._first is None:
            return None
        from common.warp import extract_texture
        image, p = self._first
        shape = FaceShape(au_names=self.names[6:], su_names=self.shape_names, sigma=self.shape)
        return extract_texture(image, shape.project(p, *self.image_size), TEXTURE_SIZE)[0]

    def close(self):
        if self.source is not None:
            self.source.close()


class TrackerFeed(Feed):
    """Live tracking with the AAM tracker (Sec. IV-VII). Frames of the enrolment window (the first second
    with a face: sigma and the texture model are learnt there) are not sent; the session starts after it."""

    def __init__(self, source, init=None, enrol_seconds=None):
        from encoder.tracker import AamTracker, TrackerConfig
        self.source = source
        self.live = bool(re.match(r"camera:\d+$", getattr(source, "name", "") or ""))
        self.image_size, self.fps = tuple(source.size), float(source.fps)
        config = TrackerConfig() if enrol_seconds is None else TrackerConfig(enrol_seconds=float(enrol_seconds))
        self.tracker = AamTracker(config, frame_size=source.size, fps=source.fps, init=init)
        self.names = list(self.tracker.names)
        self._enrol_images: dict[int, np.ndarray] = {}    # source index -> frame, while enrolling

    @property
    def ready(self) -> bool:
        return bool(self.tracker.final)

    @property
    def shape_names(self):
        return list(self.tracker.su_names)

    @property
    def shape(self):
        return np.asarray(self.tracker.sigma, float)

    def images(self):
        return iter(self.source)

    def analyse(self, i, image) -> FeedFrame:
        if not self.tracker.final:
            self._enrol_images[i] = image
        r = self.tracker.track(image)
        if not self.tracker.final and not self.tracker.collecting and self.tracker.init is None:
            self._enrol_images.clear()                   # no face yet: nothing of the window to keep
        while len(self._enrol_images) > 4 * self.tracker.n_enrol + 8:
            self._enrol_images.pop(next(iter(self._enrol_images)))
        if r.lost or r.enrolling:
            return FeedFrame(None, image, True, bool(r.recovered), int(r.iterations), _number(r.error))
        p = r.params if tuple(r.params.au_names) == tuple(self.tracker.au_names) \
            else r.params.with_aus(self.tracker.au_names)
        return FeedFrame(np.asarray(p.vector(), float), image, False, bool(r.recovered), int(r.iterations),
                         _number(r.error))

    def enrolment(self):
        """[(source frame, final fit p')] of the enrolment window (the analysis learns its threshold there)."""
        out = [(self._enrol_images[i], r.params.vector())
               for i, r in zip(self.tracker.enrolment_indices, self.tracker.enrolment_results)
               if i in self._enrol_images]
        self._enrol_images = {}
        return out

    @property
    def threshold_info(self) -> dict:
        return dict(self.tracker.threshold_info)

    def reinitialise(self) -> bool:
        """Re-initialise the tracker on the next frame: a search from a fresh landmark fit (sigma kept)
        competes with the tracked one and the better acceptable fit is kept (AamTracker.reinitialise)."""
        self.tracker.reinitialise()
        return True

    def texture(self):
        if self.tracker.texture_frame is None:
            return None
        from common.warp import extract_texture
        frame, vertices = self.tracker.texture_frame
        return extract_texture(frame, vertices, TEXTURE_SIZE)[0]

    def close(self):
        self.source.close()


def open_feed(args) -> Feed:
    from encoder.sources import open_source
    if args.input.endswith(".npz"):
        if args.params or args.init_from:
            raise InputError("INPUT is already a parameter file: drop --params/--init-from (or give a video)")
        track = _load(args.input)
        source = open_source(args.video) if args.video else None
        _check_size(source, track, args.video)
        return ReplayFeed(track, source)
    if args.video:
        raise InputError("--video goes with a parameter-file INPUT (.npz)")
    source = open_source(args.input)
    if args.params:
        track = _load(args.params)
        _check_size(source, track, args.input)
        return ReplayFeed(track, source)
    init = None
    if args.init_from:
        from encoder.track_cli import load_initial_fit
        init = load_initial_fit(args.init_from, source.size)
    try:
        return TrackerFeed(source, init, args.enrol_seconds)
    except Exception:
        source.close()
        raise


def _check_size(source, track, name) -> None:
    if source is not None and tuple(source.size) != tuple(track.image_size):
        source.close()
        raise InputError(f"the parameters are for {track.image_size[0]}x{track.image_size[1]} images, "
                         f"{name} is {source.size[0]}x{source.size[1]}")


def _load(path) -> ParamTrack:
    try:
        return load_track(path)
    except ParamFileError as e:
        raise InputError(str(e)) from None


# ------------------------------------------------------------------------------------------------ the sender

class Sender:
    """Quantises and codes each frame's parameters, publishes frame and stats messages, keeps the totals.
    With `analysis` (an AnalysisBySynthesis holding the decoder's texture) each frame's stats carry the
    residual of what the decoder will draw against the source (Fig. 1), measured after the frame is out;
    with `loop` (a QualityLoop) that residual decides re-initialisations and texture refreshes."""

    def __init__(self, publisher: EncoderPublisher, info, hysteresis: float = 0.0, analysis=None, loop=None,
                 save_source=None):
        from protocol.parameter_coder import ParameterEncoder
        self.publisher = publisher
        self.info = info
        self.coder = ParameterEncoder(info)
        self.quantiser = info.quantiser
        self.hysteresis = float(hysteresis)
        self.analysis = analysis
        self.loop = loop
        self.frames = 0
        self.coded_bytes = 0
        self.wire_bytes = 0
        self.encode_ms: list[float] = []          # capture -> published (tracking and coding)
        self.sent_seq: list[int] = []
        self.sent_params: list[np.ndarray] = []   # dequantised, NaN rows for face-lost frames
        self.first_capture = None
        self.last_capture = None
        self.setup = {"info_bytes": 0, "texture_bytes": 0}    # the session's one-time messages (wire bytes)
        self.refresh_bytes = 0                    # texture messages sent after the setup (refreshes)
        self.refreshes: list[int] = []            # seq of the frames after which a refresh went out
        self.rows: dict[str, list] = {k: [] for k in (
            "source_index", "capture_ns", "coded_bytes", "wire_bytes", "psnr_db", "ssim", "energy",
            "analysis_ms", "total_ms", "iterations", "error", "flags", "intra", "verdict")}
        self._q = None
        self._pending_flags = 0                   # stats flags of the next frame (a texture refresh)
        self.save_source = save_source            # an open binary file, or None

    def send(self, f: FeedFrame, capture_ns: int, t_capture: float, index: int = -1) -> str:
        """Code, publish and analyse one frame; returns the QualityLoop's verdict ('ok' without a loop)."""
        from protocol.messages import STATS_LOST, STATS_REINITIALISED, StatsMessage, encode_message
        refreshed = self._pending_flags
        self._pending_flags = 0
        if f.params is None:
            msg = self.coder.encode(None, capture_ns=capture_ns, face_lost=True,
                                    texture_refresh_pending=bool(refreshed))
            self._q = None
            sent = None
        else:
            x = np.asarray(f.params, float)
            q = (self.quantiser.quantise_hysteresis(x, self._q, self.hysteresis) if self.hysteresis > 0
                 else self.quantiser.quantise(x))
            msg = self.coder.encode(q, capture_ns=capture_ns, texture_refresh_pending=bool(refreshed))
            self._q = q
            sent = self.quantiser.dequantise(q)
        data = encode_message(msg)
        self.publisher.send_frame(data)
        ms = (time.perf_counter() - t_capture) * 1e3     # capture -> published, tracking included
        psnr = ssim = 0.0
        energy = max(0.0, f.error) if math.isfinite(f.error) else 0.0
        t_analysis = time.perf_counter()
        if self.analysis is not None and sent is not None and f.image is not None:
            r = self.analysis.compare(f.image, sent)    # what the decoder draws, against the source
            if r.valid:
                psnr, ssim, energy = r.psnr_db, r.ssim, r.energy
        analysis_ms = (time.perf_counter() - t_analysis) * 1e3
        verdict = "ok"
        if self.loop is not None and self.analysis is not None:
            verdict = self.loop.observe(psnr, f.error, f.lost or sent is None)
        flags = (STATS_LOST if f.lost else 0) | (STATS_REINITIALISED if f.reinitialised else 0) | refreshed
        self.publisher.send_stats(encode_message(StatsMessage.measured(
            msg.seq, self.info.epoch, psnr, ssim, energy, ms, min(f.iterations, 65535), flags)))
        self.frames += 1
        self.coded_bytes += len(msg.coded)
        self.wire_bytes += len(data)
        self.encode_ms.append(ms)
        self.sent_seq.append(msg.seq)
        self.sent_params.append(np.full(self.info.n_params, np.nan) if sent is None else sent)
        for k, v in (("source_index", index), ("capture_ns", capture_ns), ("coded_bytes", len(msg.coded)),
                     ("wire_bytes", len(data)), ("psnr_db", psnr), ("ssim", ssim), ("energy", energy),
                     ("analysis_ms", analysis_ms), ("total_ms", (time.perf_counter() - t_capture) * 1e3),
                     ("iterations", f.iterations), ("error", f.error), ("flags", flags), ("intra", msg.intra),
                     ("verdict", verdict)):
            self.rows[k].append(v)
        if self.save_source is not None:
            w, h = self.info.image_size
            image = f.image if f.image is not None else np.zeros((h, w, 3), np.uint8)
            self.save_source.write(np.ascontiguousarray(image, np.uint8).data)
        t = capture_ns * 1e-9
        self.first_capture = t if self.first_capture is None else self.first_capture
        self.last_capture = t
        return verdict

    def refresh_texture(self, image: np.ndarray) -> int:
        """Send a new texture cut from `image` at the parameters just sent (what the decoder has now), and
        draw with it from the next frame on, here and at the decoder. Returns the message's bytes."""
        from common.warp import extract_texture
        from protocol.messages import STATS_TEXTURE_REFRESHED, encode_message
        from protocol.texture import decode_texture, encode_texture
        p = self.sent_params[-1]
        if self.analysis is None or image is None or not np.all(np.isfinite(p)):
            return 0
        w, h = self.info.image_size
        texture = extract_texture(image, self.analysis.shape.project(p, w, h), TEXTURE_SIZE)[0]
        msg = encode_texture(texture, self.info.epoch)
        data = encode_message(msg)
        self.publisher.publish_texture(data)
        self.analysis.set_texture(decode_texture(msg))
        self.refresh_bytes += len(data)
        self.refreshes.append(self.sent_seq[-1])
        self._pending_flags = STATS_TEXTURE_REFRESHED
        return len(data)

    def summary(self) -> str:
        span = (self.last_capture - self.first_capture) if self.frames > 1 else 0.0
        duration = span * self.frames / (self.frames - 1) if self.frames > 1 else 0.0
        bps = 8.0 * self.coded_bytes / duration if duration > 0 else 0.0
        wire = 8.0 * self.wire_bytes / duration if duration > 0 else 0.0
        ms = float(np.mean(self.encode_ms)) if self.encode_ms else 0.0
        text = (f"sent {self.frames} frames in {duration:.1f} s: {bps:.0f} bit/s coded parameters "
                f"({wire:.0f} bit/s on the wire), {ms:.2f} ms per frame (mean)")
        if self.refreshes:
            rate = 8.0 * self.refresh_bytes / duration if duration > 0 else 0.0
            text += f", {len(self.refreshes)} texture refreshes ({self.refresh_bytes} bytes, {rate:.0f} bit/s)"
        if self.loop is not None and self.loop.reinitialisations:
            text += f", {self.loop.reinitialisations} re-initialisations asked by the analysis"
        return text

    def record(self, path) -> None:
        info = self.info
        shape = FaceShape(au_names=info.au_names, su_names=info.shape_names, sigma=info.shape)
        w, h = info.image_size
        params = np.array(self.sent_params, float).reshape(-1, info.n_params)
        verts = np.array([shape.project(p, w, h) if np.all(np.isfinite(p)) else np.full((113, 2), np.nan)
                          for p in params]).reshape(-1, 113, 2)
        extra = {"seq": np.array(self.sent_seq, np.int64), "lost": ~np.all(np.isfinite(params), axis=1)}
        kinds = {"source_index": np.int64, "capture_ns": np.int64, "coded_bytes": np.int64, "wire_bytes": np.int64,
                 "iterations": np.int64, "flags": np.int64, "intra": bool, "verdict": str}
        for k, v in self.rows.items():
            extra[k] = np.array(v, kinds.get(k, float))
        extra["encode_ms"] = np.array(self.encode_ms, float)
        extra["refresh_seq"] = np.array(self.refreshes, np.int64)
        extra["info_bytes"] = np.int64(self.setup["info_bytes"])
        extra["texture_bytes"] = np.int64(self.setup["texture_bytes"])
        extra["refresh_bytes"] = np.int64(self.refresh_bytes)
        extra["epoch"] = np.int64(info.epoch)
        extra["frame_loop_cpus"] = np.array(sorted(os.sched_getaffinity(0)), np.int64)   # this (the loop's) thread
        if self.loop is not None:
            import json
            extra["quality_loop"] = np.array(json.dumps(self.loop.as_dict()))
        track = ParamTrack(list(info.names), params, list(info.shape_names), np.asarray(info.shape, float),
                           verts, (w, h), info.fps, extra)
        try:
            track.save(path)
        except ParamFileError as e:
            raise InputError(str(e)) from None


# ------------------------------------------------------------------------------------------------- the program

def start_session(args, feed: Feed, pub: EncoderPublisher, fps: float) -> Sender:
    """Describe the session (info), publish info and texture (also served to late joiners), declare the
    liveliness token; returns the Sender for its frames."""
    from protocol.messages import InfoMessage, ProtocolError, encode_message
    from protocol.texture import decode_texture, encode_texture
    texture = None if args.no_texture else feed.texture()
    try:
        info = InfoMessage.create(feed.names[6:], feed.image_size, fps, feed.shape_names, feed.shape,
                                  intra_period=args.intra_period,
                                  texture_size=TEXTURE_SIZE if texture is not None else (0, 0))
    except ProtocolError as e:
        raise InputError(f"cannot describe this session: {e}") from None
    info_data = encode_message(info)
    pub.publish_info(info_data)
    analysis = loop = None
    tex_data = b""
    if texture is not None:
        tex_msg = encode_texture(texture, info.epoch)
        tex_data = encode_message(tex_msg)
        pub.publish_texture(tex_data)
        if not args.no_analysis:
            analysis, loop = start_analysis(args, feed, info, decode_texture(tex_msg), fps)
    pub.announce(info_data)
    if not args.quiet:
        print(f"{PROG}: session {args.session!r} epoch {info.epoch:08x}: {info.image_size[0]}x"
              f"{info.image_size[1]} at {fps:g} fps, {info.n_params} parameters, intra every "
              f"{info.intra_period} frames, texture {'%d bytes' % len(tex_msg.data) if texture is not None else 'none'}",
              file=sys.stderr, flush=True)
    save = None
    if args.save_source:
        try:
            save = open(args.save_source, "wb")
        except OSError as e:
            raise InputError(f"cannot write {args.save_source}: {e.strerror}") from None
    sender = Sender(pub, info, args.hysteresis, analysis, loop, save)
    sender.setup.update(info_bytes=len(info_data), texture_bytes=len(tex_data))
    pub.on_setup_query = sender.coder.request_intra    # a late joiner gets an intra frame at once
    return sender


def start_analysis(args, feed: Feed, info, decoded_texture, fps: float):
    """The encoder's copy of the decoder (Fig. 1) and the QualityLoop acting on its residual, its threshold
    learnt from the enrolment frames (quantised fits, decoded texture: what the decoder would have drawn)."""
    from encoder.analysis_by_synthesis import AnalysisBySynthesis, QualityLoop
    shape = FaceShape(au_names=info.au_names, su_names=info.shape_names, sigma=info.shape)
    analysis = AnalysisBySynthesis(*info.image_size, shape, decoded_texture)
    enrolment = feed.enrolment()
    psnrs = None
    if enrolment:
        q = info.quantiser
        psnrs = [analysis.compare(image, q.dequantise(q.quantise(p))).psnr_db for image, p in enrolment]
    loop = QualityLoop.for_session(fps, psnrs, feed.threshold_info, args.texture_refresh,
                                   can_reinitialise=isinstance(feed, TrackerFeed))
    if not args.quiet and loop.threshold is not None:
        t = loop.threshold
        print(f"{PROG}: analysis-by-synthesis threshold {t.psnr_db:.2f} dB (enrolment residual PSNR "
              f"{t.mean_db:.2f} +- {t.std_db:.2f} dB over {t.frames} frames)", file=sys.stderr, flush=True)
    return analysis, loop


def act(verdict: str, sender: Sender, feed: Feed, image, quiet: bool) -> None:
    """What the analysis-by-synthesis asked for: re-initialise the tracker, or refresh the texture."""
    if verdict == "reinitialise":
        feed.reinitialise()
    elif verdict == "refresh":
        n = sender.refresh_texture(image)
        if n and not quiet:
            print(f"{PROG}: texture refresh after frame {sender.sent_seq[-1]} ({n} bytes): the residual stayed "
                  f"below {sender.loop.threshold.psnr_db:.2f} dB with a good fit", file=sys.stderr, flush=True)


def stream(args, feed: Feed, pub: EncoderPublisher, fps: float, stop: threading.Event):
    """The frame loop: pace, capture, analyse (track or replay), code and publish. Returns the Sender (None
    when the session never started: no face found before the input ended)."""
    sender = None
    images = feed.images()
    t0 = None            # monotonic time of source frame 0
    i = 0                # source frame index
    told = False
    while not stop.is_set() and (args.frames is None or sender is None or sender.frames < args.frames):
        if t0 is not None and not (feed.live or args.as_fast_as_possible):
            delay = t0 + i / fps - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
        image = next(images, StopIteration)
        if image is StopIteration:
            break
        capture_ns, t_capture = time.time_ns(), time.perf_counter()
        if t0 is None:
            t0 = time.monotonic()
        was_ready = feed.ready
        f = feed.analyse(i, image)
        i += 1
        if sender is None:
            if not feed.ready:
                if not told and not args.quiet:
                    print(f"{PROG}: enrolling the face (the session starts when the model is ready)",
                          file=sys.stderr, flush=True)
                    told = True
                continue
            sender = start_session(args, feed, pub, fps)
            deadline = time.monotonic() + args.wait_for_decoder
            while not pub.subscribers_present() and time.monotonic() < deadline and not stop.is_set():
                time.sleep(0.01)
            if args.wait_for_decoder > 0:
                time.sleep(0.05)          # the subscriber is there; let its info/texture queries settle
            # the schedule restarts here: enrolment and waiting took their time, frames are not owed for it
            t0 = time.monotonic() - (i - 1) / fps
            if not was_ready:
                continue                  # this frame finished the enrolment (seconds ago): not a live frame
            capture_ns, t_capture = time.time_ns(), time.perf_counter()
        act(sender.send(f, capture_ns, t_capture, i - 1), sender, feed, image, args.quiet)
        if not args.quiet and sender.frames % max(1, int(round(fps * 10))) == 0:
            print(f"{PROG}: {sender.summary()}", file=sys.stderr, flush=True)
    return sender


def main(argv=None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    if args.frames is not None and args.frames < 1:
        raise InputError("--frames must be at least 1")
    if args.fps is not None and not (0 < args.fps <= 1000):
        raise InputError("--fps must be in (0, 1000]")
    if args.enrol_seconds is not None and not (0 < args.enrol_seconds <= 60):
        raise InputError("--enrol-seconds must be in (0, 60]")
    if args.frame_cpu is not None and not 0 <= args.frame_cpu < (os.cpu_count() or 1):
        raise InputError(f"--frame-cpu {args.frame_cpu}: this machine has CPUs 0..{(os.cpu_count() or 1) - 1}")
    config = config_from_args(args)
    feed = open_feed(args)
    stop = threading.Event()
    stop_on_signals(stop)
    try:
        fps = float(args.fps or feed.fps)
        with open_session(config) as zs, EncoderPublisher(zs, args.session) as pub:
            if args.frame_cpu is not None:
                try:
                    os.sched_setaffinity(0, {args.frame_cpu})     # this thread only: Zenoh's run elsewhere
                except OSError as e:
                    raise InputError(f"--frame-cpu {args.frame_cpu}: {e.strerror}") from None
            sender = stream(args, feed, pub, fps, stop)
            pub.close(linger=args.linger)
    finally:
        feed.close()
    if sender is None:
        if stop.is_set():
            print(f"{PROG}: stopped before the session started: nothing sent", file=sys.stderr, flush=True)
            return 0
        raise InputError("no face found: nothing was sent")
    if sender.analysis is not None:
        sender.analysis.close()
    if sender.save_source is not None:
        sender.save_source.close()
    print(f"{PROG}: {sender.summary()}", file=sys.stderr, flush=True)
    if args.record:
        sender.record(args.record)
    return 0


if __name__ == "__main__":
    sys.exit(run(main, prog=PROG))
