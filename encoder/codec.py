"""The encoder half of Fig. 1 as a codec object: frames in, the protocol's messages out (paper Sec. II).

`Encoder` owns the parameter feed (the AAM tracker of Sec. IV-VII, or a recorded track), the quantiser and
the parameter coder, the one-time texture and scene (Sec. VI.C), the appearance model learnt from the session's
first seconds (Eq. 1, encoder.appearance_capture) and each frame's coefficients of it, the analysis-by-synthesis
(Sec. II.A: it renders what the decoder will show), the QualityLoop and the SceneWatch, and acts on their
verdicts itself. No Zenoh, no files.

    encoder = Encoder(frame_size, fps)
    for frame in frames:                      # RGB uint8 (H, W, 3)
        out = encoder.encode(frame)           # track, quantise, code: session setup once, then the frame
        publish(out.all_packets)              # each a protocol.messages.Packet (channel + bytes)
        publish(encoder.analyse().packets)    # Fig. 1's loop on the frame just sent: its stats (and a refresh)

`process(frame)` is both calls in one; `flush()` ends the input (frames still held go out). The frame goes out before its analysis-by-synthesis runs, so the
analysis adds nothing to the latency; a caller short of time may skip `analyse()` (the frame then counts as
not measured).
"""
from __future__ import annotations

import enum
import logging
import time
from concurrent import futures
from dataclasses import dataclass, field

import numpy as np

from common.errors import InputError
from common.param_file import ParamTrack
from common.projection import FaceShape
from encoder.analysis_by_synthesis import AnalysisBySynthesis, FrameResidual, QualityLoop, Verdict
from encoder.appearance_capture import (BUDGET_BPS as APPEARANCE_BUDGET_BPS, MAX_MODES as APPEARANCE_MODES,
                                        AppearanceChoice, AppearanceLearner, CapturedAppearance, LearningOutcome,
                                        LearningProcess, fit_coefficients, learn_elsewhere, withdrawal)
from encoder.background import to_the_background
from encoder.feeds import FeedFrame, ReplayFeed, TrackedFeed
from encoder.frame_report import EncoderOutput, FrameReport
from encoder.scene_capture import (SCENE_BUDGET_BPS, SCENE_CODECS, SCENE_CUT_DELAY_S, SCENE_CUT_PATIENCE,
                                   CapturedScene, SceneCoder, SceneWatch)
from encoder.scene_motion import EVERY as MOTION_EVERY, SceneMotion
from encoder.texture_alignment import TextureAlignment
from encoder.texture_capture import TEXTURE_SIZE, CapturedTexture, capture_texture
from encoder.tracker import AamTracker, InitialFit, TrackerConfig
from protocol.messages import (MAX_APPEARANCE_MODES, MAX_BUNDLE, SCENE_MOTION_NAMES, InfoMessage, Packet,
                               ProtocolError, StatsMessage, encode_packet)
from protocol.parameter_coder import FrameKind, ParameterEncoder
from protocol.scene_video import available as scene_video_available
from protocol.texture import PICTURE_CODECS, avif_available


log = logging.getLogger("encoder")


class EncoderError(InputError):
    """A session the encoder cannot set up (e.g. a parameter set the protocol cannot describe)."""


class StatsEvery(enum.Enum):
    """How often the encoder reports its analysis-by-synthesis."""

    FRAME = "frame"                  # one per frame, each a stats message of its own
    SECOND = "second"                # one per second of frames, aggregated (the default), in the stream of the
    #                                  next frames message (a stats message of its own when none follows)
    OFF = "off"                      # none


@dataclass(frozen=True)
class EncoderConfig:
    """What the encoder does besides tracking (the tracker's own choices are `tracker`)."""

    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    intra_period: int | None = None      # an intra frame at least every N frames (None: 2 s of frames)
    hysteresis: float = 2.0              # quantiser noise gate in steps (0: plain rounding): tracking jitter
    #                                      under 2 steps (0.23 deg, 0.02 AU, 0.2 px) is not sent
    texture: bool = True                 # send the one-time texture (False: decoders draw a grey face)
    analysis: bool = True                # the analysis-by-synthesis of every frame (needs the texture)
    texture_refresh: bool = False        # a new texture when the residual stays past its threshold, fit good
    relight_refresh: bool = True         # a new texture when the tracker re-learnt its texture modes under a
    #                                      lasting change of the light (encoder.relighting)
    scene: bool = True                   # send the scene around the face (with the texture; False: black)
    scene_refresh: bool = True           # a new scene when the picture outside the face stays wrong
    scene_budget_bps: float | None = SCENE_BUDGET_BPS    # the refreshes' long-run rate (None: unlimited)
    appearance_modes: int = APPEARANCE_MODES     # appearance coefficients a frame may carry (0: no appearance
    #                                      model, the one-time texture throughout)
    appearance_budget_bps: float = APPEARANCE_BUDGET_BPS     # the model (amortised) and its coefficients
    appearance_in_background: bool = True   # learn the appearance model in a process of its own (False: in the
    #                                      call that finds it due: deterministic, but that frame waits for it)
    live: bool = False                   # a camera: frames before the first face are dropped, not held
    bundle: int = 1                      # frames per frames message (K - 1 frame periods of added latency)
    stats: StatsEvery = StatsEvery.SECOND
    announce_setup: bool = False         # each stats message names the latest scene and appearance message sent, so
    #                                      that a decoder notices one it lost (`encoder send` on a datagram link)
    scene_motion: bool = False           # each frame carries the scene's motion (encoder.scene_motion), with a
    #                                      scene (franck: +0.5-0.7 dB outside the face at the same refreshes, but
    #                                      under the refresh policy a wash at equal bits: off by default)
    step_scale: float = 1.0              # the quantiser's steps times this (protocol.quantiser; sent in info)
    align: bool = True                   # the parameters sent aligned to the decoder's texture
    #                                      (encoder.texture_alignment)
    picture_codec: str | None = None     # the texture's and the scenes' codec: avif, webp, jpeg (None: AVIF where
    #                                      this OpenCV has it, else WebP; decoders before 2026-12-23 read no AVIF)
    scene_codec: str | None = None       # the scenes': av1 (a key frame, then each refresh predicted from the
    #                                      scenes before it) or a still picture codec (None: av1 where PyAV has
    #                                      SVT-AV1 and dav1d, else the picture codec; decoders before 2026-12-24
    #                                      read no av1)

    def __post_init__(self):
        if self.scene_budget_bps is not None and not self.scene_budget_bps > 0:
            raise EncoderError(f"scene budget {self.scene_budget_bps} bit/s must be > 0")
        if not 1 <= int(self.bundle) <= MAX_BUNDLE:
            raise EncoderError(f"bundle of {self.bundle} frames outside 1..{MAX_BUNDLE}")
        if not 0 <= int(self.appearance_modes) <= MAX_APPEARANCE_MODES:
            raise EncoderError(f"{self.appearance_modes} appearance modes outside 0..{MAX_APPEARANCE_MODES}")
        if not self.appearance_budget_bps > 0:
            raise EncoderError(f"appearance budget {self.appearance_budget_bps} bit/s must be > 0")
        if self.intra_period is not None and not 1 <= int(self.intra_period) <= 65535:
            raise EncoderError(f"intra period {self.intra_period} outside 1..65535")
        if not self.hysteresis >= 0:
            raise EncoderError(f"hysteresis {self.hysteresis} must be >= 0")
        if not 0.1 <= self.step_scale <= 10.0:
            raise EncoderError(f"step scale {self.step_scale} outside 0.1..10")
        if self.picture_codec is not None and self.picture_codec not in PICTURE_CODECS:
            raise EncoderError(f"unknown picture codec {self.picture_codec!r} ({', '.join(PICTURE_CODECS)})")
        if self.picture_codec == "avif" and not avif_available():
            raise EncoderError("this OpenCV cannot write AVIF pictures (picture codec webp)")
        if self.scene_codec is not None and self.scene_codec not in SCENE_CODECS:
            raise EncoderError(f"unknown scene codec {self.scene_codec!r} ({', '.join(SCENE_CODECS)})")
        if self.scene_codec == "av1" and not scene_video_available():
            raise EncoderError("this PyAV cannot code AV1 scenes (SVT-AV1 and dav1d; scene codec avif or webp)")
        if self.scene_codec == "avif" and not avif_available():
            raise EncoderError("this OpenCV cannot write AVIF pictures (scene codec webp)")


class Encoder:
    """Frames in, protocol messages out. `frame_size` (W, H) and `fps` describe the source. Tracking by
    default (automatic start, or `init`: a given first-frame fit); `replay`: a recorded parameter track,
    frame i of which goes with the i-th frame given (frames may then be None: no texture, no analysis).

    The session starts when the person's shape is known (a fraction of a second after the first face, at
    once with `init` or a replay): that call's setup holds `info`, `scene` and `texture`, followed by every frame held
    until then (for a file, from frame 0; `config.live`: from the first face), so every frame is sent.
    Single-threaded: call from one thread (the renderer of the analysis belongs to it), except
    `request_intra`, which any thread may call."""

    def __init__(self, frame_size, fps: float, config: EncoderConfig | None = None, *,
                 init: InitialFit | None = None, replay: ParamTrack | None = None, detector=None):
        self.config = config or EncoderConfig()
        self.frame_size = (int(frame_size[0]), int(frame_size[1]))
        self.fps = float(fps)
        if replay is not None:
            if tuple(replay.image_size) != self.frame_size:
                raise EncoderError(f"the parameters are for {replay.image_size[0]}x{replay.image_size[1]} images, "
                                   f"the frames are {self.frame_size[0]}x{self.frame_size[1]}")
            self.feed = ReplayFeed(replay)
        else:
            tracker = AamTracker(self.config.tracker, self.frame_size, self.fps, init, detector)
            if init is None:
                tracker.detector            # load the face detector now, not on the first frame
            self.feed = TrackedFeed(tracker, hold_before_face=not self.config.live, max_held=int(10 * self.fps) + 1)
        self.info: InfoMessage | None = None
        self.texture: CapturedTexture | None = None      # the texture the decoder has now
        self._alignment: TextureAlignment | None = None  # the parameters sent aligned to it
        self.scene: CapturedScene | None = None          # the scene the decoder has now
        self._scene_motion: SceneMotion | None = None    # its motion's block matching (info scene_motion)
        self._shape: FaceShape | None = None
        self.analysis: AnalysisBySynthesis | None = None
        self.quality_loop: QualityLoop | None = None
        self.scene_watch: SceneWatch | None = None
        self.setup_bytes = {"info": 0, "texture": 0, "scene": 0}     # the session's one-time messages
        self.refreshes: list[int] = []       # seq of the frames after which a texture refresh went out
        self.refresh_bytes = 0
        self.scene_refreshes: list[int] = []     # seq of the frames after which a new scene went out
        self.scene_refresh_bytes = 0
        self._scene_seq = 0                  # the frame the current scene went out with
        self._scene_job = None               # (future, seq of the frame it goes out after) of a scene being cut
        self._scene_pool: futures.ThreadPoolExecutor | None = None   # where scenes are cut (one thread)
        self._scenes = SceneCoder(self.config.scene_codec, self.config.picture_codec)   # and how
        self._scene_delay = max(1, int(round(SCENE_CUT_DELAY_S * self.fps)))   # frames from the cut to its sending
        self.appearance: CapturedAppearance | None = None    # the appearance model in force (None: the texture)
        self.appearance_choice: AppearanceChoice | None = None   # what the latest learning measured
        self.appearance_learnings: list[LearningOutcome] = []    # what each learning that came due did
        self._learning_at_s = 0.0            # when the learning under way came due (the call's time)
        self.appearance_sent: list[int] = []     # first frame of each appearance message (models, withdrawals)
        self.appearance_sizes: list[int] = []    # ... and its bytes
        self._learner: AppearanceLearner | None = None
        self._learning: futures.Future | None = None    # the learning under way (or done, not yet sent)
        self._worker: LearningProcess | None = None     # where learnings run in the background
        self._appearance_number = 0          # the next appearance message's number
        self.frames_in = 0
        self._coder: ParameterEncoder | None = None
        self._q = None                       # the last frame's quantised vector (the noise gate's reference)
        self._open: list[FrameReport] = []   # frames coded into the frames message not yet closed
        self._stats_rows: list[tuple] = []   # analysed frames not yet reported
        self._report: StatsMessage | None = None   # a report waiting for the next frames message to carry it
        self._finished = False
        self._to_analyse: list[FrameReport] = []
        self._captured: dict[int, tuple[int, float]] = {}   # source index -> (capture ns, perf time), until coded

    # ---- the codec ---------------------------------------------------------------------------------
    @property
    def started(self) -> bool:
        return self.info is not None

    @property
    def appearance_bytes(self) -> int:
        """The bytes of every appearance message sent (models and withdrawals)."""
        return sum(self.appearance_sizes)

    @property
    def tracker(self) -> AamTracker | None:
        return self.feed.tracker if isinstance(self.feed, TrackedFeed) else None

    def encode(self, frame: np.ndarray | None, capture_ns: int | None = None) -> EncoderOutput:
        """Track (or replay) one source frame and code what can be coded: nothing while the person's shape is
        not known yet (the frames are held); then the session's setup and every held frame, in order; then
        this frame alone."""
        t0 = time.perf_counter()
        capture_ns = time.time_ns() if capture_ns is None else int(capture_ns)
        self._to_analyse = []                # frames whose analyse() the caller skipped stay not measured
        index = self.frames_in
        self.frames_in += 1
        self._captured[index] = (capture_ns, t0)
        out = self._code_ready(self.feed.analyse(index, frame))
        if len(self._captured) > 2 * self.fps * 60:      # held frames the feed dropped (it says how many)
            self._captured = {i: c for i, c in self._captured.items() if i >= index - self.fps * 60}
        return out

    def finish(self) -> EncoderOutput:
        """End of input: frames still held (an input shorter than the shape measurement) are fitted with what
        there is and coded, the session starting for them, and an open bundle goes out; the next `analyse`
        reports what is left."""
        self._to_analyse = []
        out = self._code_ready(self.feed.finish())
        if self._open:
            out.packets.append(self._close_message())
        self._finished = True
        return out

    def _code_ready(self, ready: list[FeedFrame]) -> EncoderOutput:
        out = EncoderOutput()
        if ready and self.info is None:
            out.setup = self._start_session(ready)
        for f in ready:
            capture, start = self._captured.pop(f.index)
            report = self._code(f, f.index, capture, start)
            if self._coder.full:
                out.packets.append(self._close_message())
            out.frames.append(report)
        return out

    def analyse(self) -> EncoderOutput:
        """The analysis-by-synthesis of the frames coded since the last call (Fig. 1): each one's residual,
        the QualityLoop's verdict acted on (the tracker re-initialised, or a texture refresh whose message
        follows), and its stats message."""
        out = EncoderOutput()
        for report in self._to_analyse:
            report.published_ms = (time.perf_counter() - report._t0) * 1e3
            t = time.perf_counter()
            image = report.image
            frame = None                     # the whole frame's check, on the frames the scene's watch looks at
            if self.analysis is not None and report.params is not None and image is not None:
                if self.scene_watch is not None and not report.lost and self.scene_watch.due(report.seq):
                    frame = self.analysis.compare_frame(image, report.params, report.appearance,
                                                        report.scene_motion)     # the face's figures too
                    r = frame.face_residual
                else:
                    r = self.analysis.compare(image, report.params, report.appearance,   # what the decoder draws
                                              report.scene_motion)
                report.residual = r if r.valid else None
            report.analysis_ms = (time.perf_counter() - t) * 1e3
            if self.quality_loop is not None and self.analysis is not None:
                if not self.quality_loop.knows_fits:         # the tracker's model came after the session
                    self.quality_loop.learn_fits(self.feed.threshold_info)
                report.verdict = self.quality_loop.observe(report.psnr_db, report.error,
                                                           report.lost or report.params is None)
            if report.verdict is Verdict.REINITIALISE:
                self.feed.reinitialise()
            elif report.verdict is Verdict.REFRESH or (report.relit and self.config.relight_refresh):
                out.packets += self._refresh_texture(report.image, report)
            if frame is not None and report.residual is not None:
                self._check_scene(image, report, frame)
            if self._scene_job is not None:
                out.packets += self._send_scene(report)
            self._stats_rows.append((report.seq, report.psnr_db if report.residual is not None else None,
                                     report.ssim, report.published_ms, report.iterations, report.lost,
                                     report.reinitialised, report.refreshed))
            report.total_ms = (time.perf_counter() - report._t0) * 1e3
            out.frames.append(report)
        if self._learner is not None and self.analysis is not None:
            packets = self._learn_appearance()
            out.packets += packets
            if out.frames and packets:
                out.frames[-1].refresh_bytes += len(packets[0].data)
        self._to_analyse = []
        every = {StatsEvery.FRAME: 1, StatsEvery.SECOND: max(1, int(round(self.fps))), StatsEvery.OFF: 0}
        n = every[self.config.stats]
        while n and self._stats_rows and (len(self._stats_rows) >= n or self._finished):
            rows, self._stats_rows = self._stats_rows[:n], self._stats_rows[n:]
            stats = StatsMessage.of([r[:7] for r in rows], refreshed=sum(r[7] for r in rows), **self._announced())
            if self._report is not None:                 # the one before found no message to carry it
                self._send_report(out)
            self._report = stats
            if self.config.stats is StatsEvery.FRAME:
                self._send_report(out)
        if self._finished and self._report is not None:  # no frames message follows the last one
            self._send_report(out)
        return out

    def _send_report(self, out: EncoderOutput) -> None:
        """The waiting report as a stats message of its own."""
        out.packets.append(encode_packet(self._report.signed(self.info.epoch)))
        self._report = None
        if out.frames:
            out.frames[-1].stats_bytes += len(out.packets[-1].data)

    def _announced(self) -> dict:
        """What a stats message announces (config.announce_setup): the numbers of the latest scene and appearance
        message sent, those sent at all."""
        if not self.config.announce_setup:
            return {}
        return {"scene": self.scene.message.number if self.scene is not None else None,
                "appearance": (self._appearance_number - 1) & 0xFFFF if self.appearance_sent else None}

    def process(self, frame: np.ndarray | None, capture_ns: int | None = None) -> EncoderOutput:
        """`encode` then `analyse`: every packet of this frame in order (for offline use)."""
        out = self.encode(frame, capture_ns)
        after = self.analyse()
        return EncoderOutput(out.setup, out.packets + after.packets, after.frames or out.frames)

    def flush(self) -> EncoderOutput:
        """`finish` then `analyse`: the end of input for offline use (what `process` is to `encode`)."""
        out = self.finish()
        after = self.analyse()
        return EncoderOutput(out.setup, out.packets + after.packets, after.frames or out.frames)

    def wait_for_learning(self, timeout: float | None = None) -> bool:
        """Wait until an appearance learning under way in the background is done (its model then goes out with
        the next `analyse`); False if `timeout` seconds passed first. For offline runs and tests."""
        return self._learning is None or bool(futures.wait([self._learning], timeout).done)

    def request_intra(self) -> None:
        """The next coded frame will be intra (e.g. a decoder joined late); safe from any thread."""
        if self._coder is not None:
            self._coder.request_intra()

    def close(self) -> None:
        if self._scene_pool is not None:
            self._scene_pool.shutdown(wait=True, cancel_futures=True)
            self._scene_pool = None
        self._scenes.close()
        if self._worker is not None:
            self._worker.shutdown(wait=True, cancel_futures=True)
            self._worker = None
        if self.analysis is not None:
            self.analysis.close()
            self.analysis = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---- inside ------------------------------------------------------------------------------------
    def _start_session(self, first: list[FeedFrame]) -> list[Packet]:
        """Describe the session (info), cut the texture from the most frontal of its `first` frames, set up
        the analysis-by-synthesis and the loop."""
        feed, cfg = self.feed, self.config
        faces = [f for f in first if f.params is not None and f.image is not None] if cfg.texture else []
        try:
            info = InfoMessage.create(feed.names[6:], self.frame_size, self.fps, feed.shape_names, feed.shape,
                                      intra_period=cfg.intra_period, step_scale=cfg.step_scale,
                                      texture_size=TEXTURE_SIZE if faces else (0, 0),
                                      first_capture_ns=self._captured[first[0].index][0],
                                      scene_size=self.frame_size if faces and cfg.scene else (0, 0),
                                      appearance_modes=cfg.appearance_modes if faces else 0,
                                      scene_motion=len(SCENE_MOTION_NAMES) if faces and cfg.scene and cfg.scene_motion
                                      else 0)
        except ProtocolError as e:
            raise EncoderError(f"cannot describe this session: {e}") from None
        shape = self._shape = FaceShape(au_names=info.au_names, su_names=info.shape_names, sigma=info.shape)
        self.info = info
        self._coder = ParameterEncoder(info, cfg.bundle)
        packets = [encode_packet(info)]
        self.setup_bytes["info"] = len(packets[0].data)
        if faces:
            best = min(faces, key=lambda f: abs(f.params[0]) + abs(f.params[1]) + abs(f.params[2]))
            # the scene is cut in a thread while the texture is cut here: two image codings side by side (the
            # session's start waits for both)
            with futures.ThreadPoolExecutor(1, thread_name_prefix="scene-cut") as pool:
                scene = (pool.submit(self._scenes.cut, best.image, best.params, shape, info.epoch, 0)
                         if cfg.scene else None)
                texture = self.texture = capture_texture(best.image, shape.project(best.params, *self.frame_size),
                                                         info.epoch, codec=cfg.picture_codec)
                if scene is not None:      # before the texture: a decoder draws once it has both
                    self._set_scene(scene.result())
                    self._scene_seq = 0
                    packets.append(self.scene.packet)
                    self.setup_bytes["scene"] = len(self.scene.packet.data)
            packets.append(texture.packet)
            self.setup_bytes["texture"] = len(texture.packet.data)
            if cfg.align and isinstance(feed, TrackedFeed):   # a replay sends its track as recorded
                self._alignment = TextureAlignment(shape, self.frame_size, texture.decoded)
            if cfg.analysis:
                # the encoder's copy of the decoder (Fig. 1) and the QualityLoop acting on its residual; the
                # loop learns its threshold from the session's first second of frames
                self.analysis = AnalysisBySynthesis(*info.image_size, shape, texture.decoded)
                if info.appearance_modes:       # a model is chosen by what the analysis-by-synthesis measures
                    self._learner = AppearanceLearner(self.fps, info.appearance_modes, cfg.appearance_budget_bps,
                                                      codec=cfg.picture_codec)
                self.quality_loop = QualityLoop.for_session(self.fps, None, feed.threshold_info, cfg.texture_refresh,
                                                            can_reinitialise=feed.can_reinitialise)
                if self.scene is not None:
                    self.analysis.set_scene(self.scene.decoded, self.scene.mesh)
                    if cfg.scene_refresh:
                        self.scene_watch = SceneWatch.for_session(self.fps, cfg.scene_budget_bps)
                        self.scene_watch.sent(len(self.scene.packet.data))
        return packets

    def _code(self, f: FeedFrame, index: int, capture_ns: int, t0: float) -> FrameReport:
        """Quantise (with the noise gate) and code one frame into the open frames message; the report waits
        for its analysis."""
        appearance = motion = None
        if f.params is None:
            coded = self._coder.add(None, capture_ns)
            self._q = None
            sent = None
        else:
            q, sent, appearance, motion = self._quantise(f)
            coded = self._coder.add(q, capture_ns)
            self._q = q
        report = FrameReport(coded.seq, index, capture_ns, sent, coded.kind is FrameKind.INTRA, 0, 0, f.lost,
                             f.reinitialised, f.iterations, f.error, (time.perf_counter() - t0) * 1e3,
                             image=f.image, _t0=t0, relit=f.relit, appearance=appearance, scene_motion=motion)
        self._to_analyse.append(report)
        self._open.append(report)
        return report

    def _quantise(self, f: FeedFrame):
        """(q, the parameters p' sent, the appearance coefficients sent or None, the scene motion sent or None)
        of a frame with a face: the parameters aligned to the decoder's texture (encoder.texture_alignment; a
        tracked feed's, unless config.align is off) and through the noise gate, then - at the geometry the decoder
        will have - the face's coefficients of the appearance model in force (Eq. 8), zeros without one, and the
        scene's motion (encoder.scene_motion); the learning gets the face."""
        info = self.info
        quantiser, h, n, k = info.quantiser, self.config.hysteresis, info.n_params, info.appearance_modes
        x = np.zeros(info.n_coded)
        x[:n] = f.params if self._alignment is None or f.image is None else self._alignment.refine(f.image, f.params)
        if self._q is not None:
            x[n:] = quantiser.dequantise(self._q)[n:]    # the extra values stay until known (the gate keeps them)
        gate = (lambda v: quantiser.quantise_hysteresis(v, self._q, h)) if h > 0 else quantiser.quantise
        q = gate(x)
        full = quantiser.dequantise(q)
        sent = full[:n]
        if info.n_coded == n:
            return q, sent, None, None
        vertices = None
        if f.image is not None and (self.appearance is not None or self._learner is not None
                                    or self._scene_motion is not None):
            vertices = self._shape.project(sent, *self.frame_size)
        if k and self.appearance is None:
            x[n:n + k] = 0.0                             # no model in force
        elif k and vertices is not None:                 # (no picture: the coefficients stay)
            model = self.appearance.model
            x[n:n + k] = 0.0
            x[n:n + model.n_modes] = fit_coefficients(model, f.image, vertices)
        if self._scene_motion is not None and vertices is not None and self._coder.seq % MOTION_EVERY == 0:
            x[n + k:] = self._scene_motion.estimate(f.image, vertices).reshape(-1)   # else: the last one stays
        q = gate(x)                                      # the parameters' part is the same as before
        if k and self.appearance is None:
            q[n:n + k] = 0                               # no model in force: the coefficients mean nothing
        full = quantiser.dequantise(q)
        if self._learner is not None and vertices is not None:
            self._learner.add(f.image, vertices, sent)
        _, appearance, motion = info.split(full)
        return q, sent, appearance, motion

    def _set_scene(self, scene: CapturedScene) -> None:
        """The scene the decoder draws from now on, and the block matching of its motion."""
        self.scene = scene
        self._scene_motion = SceneMotion(scene.decoded, scene.mesh) if self.info.scene_motion else None

    def _learn_appearance(self) -> list[Packet]:
        """The appearance model: a learning started when one is due - chosen by rate-distortion against what
        the decoder draws now; it takes a few hundred ms of CPU, so it runs in a process of its own at the
        lowest priority unless `config.appearance_in_background` is off - and, once its result is in, the model
        sent, in force from the next frame coded (here and at the decoder); nothing when none is worth its bits."""
        if self._learning is None and self._learner.due:
            self._learning_at_s = self._learner.frames_seen / self._learner.fps
            learning = self._learner.start()
            if learning is None:
                self._learnt(self._learner.refused)
            else:
                current = self.appearance.model if self.appearance is not None else self.texture.decoded
                if self.config.appearance_in_background:
                    self._worker = self._worker or LearningProcess()
                    scene = (self.scene.decoded, self.scene.mesh) if self.scene is not None else None
                    self._learning = self._worker.submit(learn_elsewhere, learning, current, self.frame_size,
                                                         self.analysis.shape, self.texture.decoded, scene)
                else:
                    self._learning = futures.Future()
                    self._learning.set_result(learning.run(current, self.analysis.mse_with))
        if self._learning is None or not self._learning.done():
            return []
        done, self._learning = self._learning, None
        try:
            learned, self.appearance_choice = done.result()
        except Exception as e:               # the learning's process failed: logged, the session goes on as it was
            log.warning("appearance model not learnt: %s", e)
            self._learnt(LearningOutcome.FAILED)
            return []
        if learned is None:
            self._learnt(LearningOutcome.NONE_WORTH_IT, self.appearance_choice)
            return []
        self._learner.sent(learned)
        packets = self._send_appearance(learned.captured(self.info.epoch, self._appearance_number, self._coder.seq))
        self._learnt(LearningOutcome.SENT, self.appearance_choice, len(packets[0].data))
        return packets

    def _learnt(self, outcome: str, choice: AppearanceChoice | None = None, message_bytes: int = 0) -> None:
        """What the learning that came due did (`appearance_learnings`)."""
        self.appearance_learnings.append(LearningOutcome(self._learning_at_s, self._coder.seq, outcome, choice,
                                                         message_bytes))

    def _send_appearance(self, captured: CapturedAppearance) -> list[Packet]:
        self._appearance_number = (self._appearance_number + 1) & 0xFFFF
        self.appearance = captured if captured.model is not None else None
        self.analysis.set_appearance(captured.model)
        self.appearance_sent.append(captured.message.first_seq)
        self.appearance_sizes.append(len(captured.packet.data))
        return [captured.packet]

    def _close_message(self) -> Packet:
        """The open frames message, carrying the waiting report; its bytes counted on the frame that closed it:
        the parameters' stream, the message, and apart from both what the report added."""
        msg = self._coder.flush(self._report)
        self._report = None
        packet = encode_packet(msg)
        last = self._open[-1]
        extra = self._coder.report_bytes
        last.coded_bytes, last.wire_bytes = len(msg.coded) - extra, len(packet.data) - extra
        last.stats_bytes += extra
        self._open = []
        return packet

    def _refresh_texture(self, image, report: FrameReport) -> list[Packet]:
        """A new texture cut from `image` at the parameters just sent (what the decoder has now), drawn with
        from the next frame on, here and at the decoder."""
        if self.analysis is None or image is None or report.params is None:
            return []
        w, h = self.frame_size
        texture = self.texture = capture_texture(image, self.analysis.shape.project(report.params, w, h),
                                                 self.info.epoch, codec=self.config.picture_codec)
        self.analysis.set_texture(texture.decoded)
        if self._alignment is not None:
            self._alignment.set_texture(texture.decoded)
        self.refresh_bytes += len(texture.packet.data)
        self.refreshes.append(report.seq)
        report.refreshed = True
        report.refresh_bytes += len(texture.packet.data)
        packets = [texture.packet]
        if self._learner is not None:
            # the model was learnt against the old face: withdrawn (the new texture is drawn from the next
            # frame on) and learnt again from the frames to come
            if self.appearance is not None:
                packets += self._send_appearance(withdrawal(self.info.epoch, self._appearance_number, self._coder.seq))
                report.refresh_bytes += len(packets[-1].data)
            self._learning = None           # a learning under way was against the old texture: dropped
            self._learner.restart()
        return packets

    def _check_scene(self, image, report: FrameReport, frame: FrameResidual) -> None:
        """The whole frame's analysis-by-synthesis (`frame`, AnalysisBySynthesis.compare_frame of `image`); when
        the SceneWatch says the picture outside the face has stayed wrong, a new scene is cut from `image` at the
        parameters just sent - in a thread at the lowest priority, while the frame loop goes on (choosing its
        quality costs ~0.1-0.2 s of image coding, which would hold up the next frames); it goes out once done, `_scene_delay` frames on at the earliest (_send_scene).
        While one is being cut the watch waits; the whole frame is still measured. A cut that takes long goes out
        stale, the reference the watch then learns is low and the next refresh comes late (AVIF with a plain
        bisection of its quality, ~0.3 s: 2 refreshes instead of 4 on franck's first 720 frames, frame PSNR -2 dB);
        protocol.texture.choose_quality scouts AVIF's quality at its fastest speed for that reason.
        """
        report.frame_psnr_db = frame.psnr_db
        if self._scene_job is not None or not self.scene_watch.observe(frame, image, report.seq - self._scene_seq):
            return
        number = (self.scene.message.number + 1) & 0xFFFF
        if self._scene_pool is None:
            self._scene_pool = futures.ThreadPoolExecutor(1, thread_name_prefix="scene-cut",
                                                          initializer=to_the_background)
        job = self._scene_pool.submit(self._scenes.cut, image.copy(), np.array(report.params, np.float64),
                                      self.analysis.shape, self.info.epoch, number, 0,
                                      self.scene_watch.refresh_target_db())
        self._scene_job = (job, (report.seq + self._scene_delay) & 0xFFFFFFFF)

    def _send_scene(self, report: FrameReport) -> list[Packet]:
        """The scene being cut, once it is done and frame `report` - the last one drawn with the old scene - is
        at least `_scene_delay` frames past the one it was cut from: in force here and at the decoder from the
        next frame on (its first_seq). Past SCENE_CUT_PATIENCE delays the frame loop waits for the cut."""
        job, earliest = self._scene_job
        late = (report.seq - earliest) & 0xFFFFFFFF
        if late >= 1 << 31:                                          # not yet (serial-number arithmetic)
            return []
        if not job.done() and late < SCENE_CUT_PATIENCE * self._scene_delay:
            return []                                                # still being cut: the next frame looks again
        self._scene_job = None
        scene = job.result().drawn_from(report.seq + 1)
        self._set_scene(scene)
        self.analysis.set_scene(scene.decoded, scene.mesh)
        self.scene_watch.sent(len(scene.packet.data))
        self._scene_seq = report.seq
        self.scene_refresh_bytes += len(scene.packet.data)
        self.scene_refreshes.append(report.seq)
        report.scene_refreshed = True
        report.refresh_bytes += len(scene.packet.data)
        return [scene.packet]
