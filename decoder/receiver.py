"""The decoder's receiving state machine: session setup (info, scene, texture, appearance model), encoder epochs, the
reorder buffer and the parameter decoder, turning samples from Zenoh into decoded frames in order (the decoder half
of Fig. 1).

Every sample is checked: a message that does not parse, that arrived on the wrong key, that belongs to a
different model, or to an encoder epoch we do not follow, is rejected with a logged reason; nothing stops it.
"""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass

import numpy as np

from common.appearance import AppearanceModel
from common.candide import default_model
from decoder.jitter_buffer import ReorderBuffer
from protocol.messages import (AppearanceMessage, FramesMessage, InfoMessage, ProtocolError, SceneMessage,
                               StatsMessage, TextureMessage, check_info, decode_message, number_before)
from protocol.parameter_coder import FrameKind, ParameterDecoder
from protocol.session import Delivery, Presence
from protocol.scene_video import MAX_PENDING, SceneDecoder
from protocol.texture import decode_texture

log = logging.getLogger("decoder")

EARLY_FRAMES = 256       # frames of a not-yet-described epoch kept until its info arrives
INTRA_RETRY_S = 0.25     # while frames stay undecodable, an intra frame is asked for again this often
ASKED_MEMORY = 256       # sequence numbers whose resend was asked for, remembered (the reorder window is 8)
SEEN_MEMORY = 256        # frames whose message is remembered, to notice a second, different one
RESEND_TRIES = 2         # a missing frame is asked for this many times at most ...
RESEND_RETRY_S = 0.08    # ... this far apart (a round trip and a frame: the request or the resend may be lost)


# ---- events: what the caller acts on, in order with the frames ------------------------------------------
@dataclass(frozen=True)
class SetupNeeded:
    """Ask the encoder's queryables for the setup: info, scene, texture (`urgent`: no session is followed yet)."""

    urgent: bool


@dataclass(frozen=True)
class EpochStarted:
    """A new encoder epoch is followed from here on: its session description."""

    info: InfoMessage


@dataclass(frozen=True)
class TextureArrived:
    """The current epoch's texture (RGB uint8), decoded, and its texture-coordinate convention (the message's:
    which texture space it is laid out in, common.texture_space)."""

    texture: np.ndarray
    convention: int


@dataclass(frozen=True)
class SceneArrived:
    """The current epoch's scene around the face (RGB uint8, decoded) and the parameters p the face had in it
    (common.scene places the scene's mesh from them); `number`: the epoch's scene count (0 first); `first_seq`:
    the first frame to draw in front of it."""

    image: np.ndarray
    params: np.ndarray
    number: int
    first_seq: int = 0


@dataclass(frozen=True)
class AppearanceArrived:
    """The current epoch's appearance model (common.appearance; None: withdrawn, the texture is drawn again),
    in force from frame `first_seq` on; `number`: the epoch's model count (0 first)."""

    model: AppearanceModel | None
    number: int
    first_seq: int


@dataclass(frozen=True)
class EncoderLeft:
    """The encoder's liveliness token went away (it closed, was killed, or the link went down)."""


@dataclass(frozen=True)
class FramesMissing:
    """Frames seq .. seq + count - 1 are missing behind newer ones (the reorder buffer waits for them): ask
    the encoder to send them again (protocol.feedback RESEND)."""

    seq: int
    count: int


@dataclass(frozen=True)
class IntraNeeded:
    """Frame seq (and those after it) cannot be decoded - a gap given up, a damaged message, frames of the epoch
    that nothing places yet (its first, intra frame lost, or a late join: seq 0): ask the encoder for an intra
    frame (protocol.feedback INTRA); repeated every INTRA_RETRY_S while it lasts."""

    seq: int


Event = (SetupNeeded | EpochStarted | TextureArrived | SceneArrived | AppearanceArrived | EncoderLeft | FramesMissing
         | IntraNeeded)


@dataclass
class DecodedFrame:
    """A frame ready to draw: its parameters p' (dequantised, Eq. 6), or the last good ones when this frame
    cannot be decoded (`frozen`: a gap before the next intra frame, or the encoder lost the face)."""

    seq: int
    epoch: int
    params: np.ndarray | None         # None before the first decodable frame of the epoch
    frozen: bool
    face_lost: bool
    intra: bool
    capture_time: float               # Unix seconds (as coded; estimated from the frame period when unknown)
    recv_time: float                  # Unix seconds, when the message reached this process
    missing_before: int = 0
    appearance: np.ndarray | None = None   # the frame's appearance coefficients (info appearance_modes of them)
    scene_motion: np.ndarray | None = None  # its scene motion (2, 2) pixels, when the info declares it


class Epoch:
    """One encoder run, as described by its info message."""

    def __init__(self, info: InfoMessage):
        self.info = info
        self.id = info.epoch
        self.coder = ParameterDecoder(info)
        self.texture = None            # RGB image, once the texture message came
        self.scene = None              # the latest SceneArrived
        self.scenes = SceneDecoder()   # its scenes decoded in the order they are predicted in
        self.appearance = None         # the latest AppearanceArrived
        self.missing = None            # what the last stats announced that had not come (Receiver._announced)
        self.last_params = None
        self.last_time = (0, info.first_capture_ns)    # (seq, capture ns) of the last frame whose time is known

    def capture_ns(self, seq: int, coded: int | None) -> int:
        """Frame `seq`'s capture time: as coded, else from the last known one and the frame period."""
        if coded is not None:
            self.last_time = (seq, coded)
            return coded
        s0, t0 = self.last_time
        return t0 + int(round(((seq - s0) & 0xFFFFFFFF) * self.info.frame_ns))


class Receiver:
    """Feed it `Delivery`s and `Presence` changes (in arrival order) with `handle`; call `poll(now)` regularly.
    Both return, in the order they happen, the DecodedFrames that are ready (in sequence order) and the events
    to act on; a frame always follows the EpochStarted of its encoder, so draw and switch in the order given."""

    def __init__(self, report, model=None, reorder_capacity: int = 8, reorder_wait: float = 0.1):
        self.model = model or default_model()
        self.report = report
        self.buffer = ReorderBuffer(reorder_capacity, reorder_wait)
        self.epoch: Epoch | None = None
        self.encoder_present = False
        self._out: list = []
        self.lost_before = 0              # gaps counted in epochs already left
        self.stats = []                   # StatsMessages of the current epoch (latest last; bounded)
        self._pending = {}                # epoch id -> {message type: (message, Delivery)} that came before its info
        self._early: list = []            # frames messages that came before any info
        self._asked: dict[int, list] = {}  # seq -> [last asked, times] of frames asked for (oldest first)
        self._seen: dict[int, bytes] = {}  # seq -> the bytes of the message placed there (oldest first)
        self._intra_asked: float | None = None   # when an intra frame was last asked for (None: decoding)
        self._now = 0.0
        self._handlers = {InfoMessage: self._on_info, TextureMessage: self._on_picture, SceneMessage: self._on_picture,
                          AppearanceMessage: self._on_picture, FramesMessage: self._on_frames,
                          StatsMessage: self._on_stats}

    # ---------------------------------------------------------------------------------------- intake
    def handle(self, d: Delivery | Presence) -> list:
        self._out = []
        self._now = d.recv_time
        if isinstance(d, Presence):
            self.encoder_present = d.alive
            if d.alive and self.epoch is None:
                self._out.append(SetupNeeded(urgent=True))
            elif not d.alive:
                self.report.encoder_left += 1
                self._out.append(EncoderLeft())
        else:
            self._message(d)
        return self._out

    def _message(self, d: Delivery) -> None:
        try:
            msg = decode_message(d.data)
        except ProtocolError as e:
            return self._reject(d, str(e))
        if d.kind is None and d.key:
            return self._reject(d, f"a {msg.kind.value} message on {d.key}, which carries no messages")
        if d.kind is not None and msg.kind is not d.kind:
            article = "an" if msg.kind.value[0] in "aeiou" else "a"
            return self._reject(d, f"{article} {msg.kind.value} message on the {d.kind.value} key")
        self._handlers[type(msg)](msg, d)

    def poll(self, now: float) -> list:
        self._out = []
        self._now = now
        self._decode(self.buffer.poll(now))
        return self._out

    def flush(self) -> list:
        """Everything the reorder buffer still holds (end of session)."""
        self._out = []
        self._decode(self.buffer.flush())
        return self._out

    @property
    def frames_lost(self) -> int:
        return self.lost_before + self.buffer.lost

    def _reject(self, d: Delivery, reason: str) -> None:
        self.report.reject(reason)
        n = sum(self.report.rejected.values())
        if n <= 20 or n % 100 == 0:
            log.warning("rejected a sample on %s: %s%s", d.key or (d.kind.value if d.kind else "?"), reason,
                        f" ({n} rejected so far)" if n > 20 else "")

    # ------------------------------------------------------------------------------------- messages
    def _on_info(self, info, d: Delivery) -> None:
        if self.epoch is not None and info.epoch == self.epoch.id:
            return                                      # the same session again (a query reply)
        try:
            check_info(info, self.model)
        except ProtocolError as e:
            return self._reject(d, str(e))
        if self.epoch is not None:
            self._decode(self.buffer.flush())           # the old encoder's last frames, before the switch
        self.lost_before += self.buffer.lost
        self.buffer.lost = 0
        self.buffer.reset()
        self._asked.clear()                             # the new epoch numbers its frames from 0
        self._seen.clear()
        self.epoch = Epoch(info)
        self.stats = []
        self.report.epochs += 1
        self.report.setup_bytes += len(d.data)
        self._out.append(EpochStarted(info))
        log.info("following encoder epoch %08x: %dx%d at %g fps, %d parameters, intra every %d frames",
                 info.epoch, *info.image_size, info.fps, info.n_params, info.intra_period)
        pending = self._pending.pop(info.epoch, {})
        self._pending.clear()
        for msg, fd in [*pending.get(SceneMessage, []), *(pending[t] for t in (TextureMessage, AppearanceMessage)
                                                          if t in pending)]:
            self._set_picture(msg, fd)
        if ((info.texture_size != (0, 0) and TextureMessage not in pending)
                or (info.scene_size != (0, 0) and SceneMessage not in pending)):
            self._out.append(SetupNeeded(urgent=False))   # make sure they come, by query if need be
        early, self._early = self._early, []
        for msg, fd in early:
            self._on_frames(msg, fd)

    def _on_picture(self, msg, d: Delivery) -> None:
        """A texture, scene or appearance model: kept for its epoch's info when that has not come yet (newest of
        each kind)."""
        if self.epoch is None or msg.epoch != self.epoch.id:
            held = self._pending.setdefault(msg.epoch, {})     # its info may still be on the way
            if isinstance(msg, SceneMessage):                  # a chain's scenes, in the order they came
                held[SceneMessage] = (held.get(SceneMessage, []) + [(msg, d)])[-MAX_PENDING:]
            else:
                held[type(msg)] = (msg, d)
            if len(self._pending) > 4:
                self._pending.pop(next(iter(self._pending)))
            return
        self._set_picture(msg, d)

    def _set_picture(self, msg, d: Delivery) -> None:
        info = self.epoch.info
        if isinstance(msg, AppearanceMessage):
            return self._set_appearance(msg, d)
        if isinstance(msg, SceneMessage):
            return self._set_scene(msg, d)
        try:
            image = decode_texture(msg)
        except ProtocolError as e:
            return self._reject(d, str(e))
        self.report.setup_bytes += len(d.data)
        self.epoch.texture = image
        self._out.append(TextureArrived(image, msg.convention))

    def _set_scene(self, msg: SceneMessage, d: Delivery) -> None:
        """A scene: drawn from its first frame on once decoded; one predicted from scenes not yet here waits for
        them, and the setup is asked for again (protocol.scene_video.SceneDecoder)."""
        info = self.epoch.info
        if len(msg.params) != info.n_params:
            return self._reject(d, f"a scene with {len(msg.params)} parameters for a session of {info.n_params}")
        try:
            decoded = self.epoch.scenes.offer(msg)
        except ProtocolError as e:
            return self._reject(d, str(e))
        self.report.setup_bytes += len(d.data)
        for m, image in decoded:
            self.epoch.scene = SceneArrived(image, np.asarray(m.params, np.float64), m.number, m.first_seq)
            self.report.scenes += 1
            self._out.append(self.epoch.scene)
        if self.epoch.scenes.waiting:
            log.info("scene %d waits for the scenes of its chain before it (key %d): asking for them", msg.number,
                     msg.key)
            self.report.scenes_waiting += 1
            self._out.append(SetupNeeded(urgent=False))

    def _set_appearance(self, msg: AppearanceMessage, d: Delivery) -> None:
        info, last = self.epoch.info, self.epoch.appearance
        if msg.n_modes > info.appearance_modes:
            return self._reject(d, f"an appearance model of {msg.n_modes} modes for a session of "
                                   f"{info.appearance_modes} coefficients")
        if last is not None and number_before(msg.number, last.number):
            return self._reject(d, f"appearance {msg.number} is older than appearance {last.number}")
        if last is not None and msg.number == last.number:
            return                                      # the same again (a query reply, a re-publication)
        model = None
        if not msg.withdrawn:
            try:
                model = AppearanceModel.from_picture(decode_texture(msg), msg.gains, msg.convention, msg.mode_scale)
            except ProtocolError as e:
                return self._reject(d, str(e))
        self.report.setup_bytes += len(d.data)
        self.epoch.appearance = AppearanceArrived(model, msg.number, msg.first_seq)
        self._out.append(self.epoch.appearance)

    def _on_stats(self, msg: StatsMessage, d: Delivery) -> None:
        if self.epoch is None:
            return                                      # whose report it is, only an info can tell
        if not msg.matches(self.epoch.id):
            return self._reject(d, "a stats message whose check fails (another encoder epoch's, or damaged)")
        self._on_report(msg)

    def _on_report(self, msg: StatsMessage) -> None:
        """The encoder's report: a stats message of its own, or one a frames message carried (its check is the
        message's)."""
        self.report.encoder_stats(msg)
        self.stats.append(msg)
        if len(self.stats) > 1024:
            del self.stats[:512]
        self._announced(msg)

    def _announced(self, msg: StatsMessage) -> None:
        """On a datagram link a scene or appearance message can be lost with nothing after it to show the gap (a
        refresh is noticed by the next one): the encoder's reports then announce the latest of each it sent. One
        that has not come, announced by two reports running (not merely one still in flight: a report follows
        its frames, not the setup), has the setup asked for again."""
        e = self.epoch
        missing = []
        if msg.scene is not None and (e.scenes.current is None or number_before(e.scenes.current, msg.scene)):
            missing.append(f"scene {msg.scene}")
        if msg.appearance is not None and (e.appearance is None or number_before(e.appearance.number, msg.appearance)):
            missing.append(f"appearance {msg.appearance}")
        missing = tuple(missing) or None
        if missing is not None and missing == e.missing:
            log.info("the encoder announces %s, which has not come: asking for the setup", " and ".join(missing))
            self.report.setup_missing += 1
            self._out.append(SetupNeeded(urgent=False))
            missing = None                              # asked: two more reports before asking again
        e.missing = missing

    def _on_frames(self, msg: FramesMessage, d: Delivery) -> None:
        if self.epoch is None:
            # No info yet (a late joiner, or frames overtaking their info): keep a bounded number; they are
            # placed and decoded as soon as an info tells whose they are.
            if not self._early:
                log.info("frames before the session's info: asking for the session setup")
            self._out.append(SetupNeeded(urgent=True))
            return self._hold_early(msg, d)
        coder = self.epoch.coder
        seq = coder.resolve(msg, d.recv_time)
        if seq is None and not coder.placed and not coder.states_seq(msg):
            self.report.message(msg.count, len(msg.coded), len(d.data), None)
            self.report.frames_waiting_intra += msg.count   # joined late, or the epoch's first (intra) frame lost:
            self._ask_intra(0)                              # nothing to place it by until an intra frame comes
            return
        if seq is None:
            self._reject(d, "a frames message whose check fails (another encoder epoch's, or damaged)")
            if not d.via_early:                          # perhaps a new encoder whose info has not come yet:
                self._out.append(SetupNeeded(urgent=False))
                self._hold_early(msg, d)                 # held, and tried again against the next info
            return
        transport_ms = (d.recv_time - d.sent_time) * 1e3 if d.sent_time is not None else None
        self.report.message(msg.count, len(msg.coded), len(d.data), transport_ms)
        if self._second_message(seq, msg.count, d):
            return
        self._decode(self.buffer.push(seq, (msg, d), d.recv_time, msg.count))
        self._ask_missing()

    def _second_message(self, seq: int, count: int, d: Delivery) -> bool:
        """Whether another message than this one was placed at one of its frames. A resend is the same bytes;
        a different one means that one of the two is foreign or damaged and passed its check (1/256), and which
        one cannot be told: the frames decoded from here on may be wrong, so the decoder waits for an intra
        frame, and asks for one. Else remember this message's frames."""
        frames = [(seq + k) & 0xFFFFFFFF for k in range(count)]
        clash = next((s for s in frames if self._seen.get(s, d.data) != d.data), None)
        if clash is not None:
            self._reject(d, f"a second, different frames message at frame {clash} (one of the two another "
                            "encoder epoch's, or damaged): waiting for an intra frame")
            self.epoch.coder.distrust()
            self._ask_intra(clash)
            return True
        for s in frames:
            self._seen.pop(s, None)
            self._seen[s] = d.data
        while len(self._seen) > SEEN_MEMORY:
            del self._seen[next(iter(self._seen))]
        return False

    @property
    def setup_missing(self) -> bool:
        """Whether the session's setup is still to come although an encoder is there: no info while its token
        or its frames are seen, or no texture or scene yet for the epoch followed when its info declares one."""
        if self.epoch is None:
            return self.encoder_present or bool(self._early)
        info = self.epoch.info
        return ((self.epoch.texture is None and tuple(info.texture_size) != (0, 0))
                or (self.epoch.scene is None and tuple(info.scene_size) != (0, 0)))

    def _ask_missing(self) -> None:
        """A FramesMissing for the frames of each gap the reorder buffer waits on that were not asked for yet,
        or asked for RESEND_RETRY_S ago and still missing (RESEND_TRIES times at most: the buffer waits only a
        few round trips)."""
        for seq, count in self.buffer.missing():
            new = []
            for s in ((seq + k) & 0xFFFFFFFF for k in range(count)):
                asked = self._asked.get(s)
                if asked is None or (asked[1] < RESEND_TRIES and self._now - asked[0] >= RESEND_RETRY_S):
                    new.append(s)
            if not new:
                continue
            for s in new:
                tries = self._asked.pop(s, [0.0, 0])[1]
                self._asked[s] = [self._now, tries + 1]
            while len(self._asked) > ASKED_MEMORY:
                del self._asked[next(iter(self._asked))]
            self._out.append(FramesMissing(new[0], ((new[-1] - new[0]) & 0xFFFFFFFF) + 1))

    def _ask_intra(self, seq: int) -> None:
        """An IntraNeeded for undecodable frame `seq`, unless one was asked for less than INTRA_RETRY_S ago."""
        if self._intra_asked is None or self._now - self._intra_asked >= INTRA_RETRY_S:
            self._intra_asked = self._now
            self._out.append(IntraNeeded(seq))

    def _hold_early(self, msg: FramesMessage, d: Delivery) -> None:
        """Keep a frames message no followed epoch claims until the next info (bounded: the oldest goes,
        counted as rejected unless it was counted already)."""
        if len(self._early) >= EARLY_FRAMES:
            _, old = self._early.pop(0)
            if self.epoch is None:
                self._reject(old, "frames before any info (early-frame buffer full)")
        self._early.append((msg, dataclasses.replace(d, via_early=True)))

    # ------------------------------------------------------------------------------------- decoding
    def _decode(self, released) -> None:
        for r in self.buffer.dropped:
            self._reject(r.item[1], "frames placed ahead of the stream that nothing followed (another encoder "
                                    "epoch's, or damaged)")
            for k in range(r.span):                      # not placed after all: the real one may still come
                self._seen.pop((r.seq + k) & 0xFFFFFFFF, None)
        self.buffer.dropped.clear()
        out = self._out
        ep = self.epoch
        for r in released:
            msg, d = r.item
            try:
                entries = ep.coder.decode(msg, r.seq)
            except ProtocolError as e:
                self._reject(d, str(e))
                entries = [None] * msg.count
            if ep.coder.report is not None:
                self.report.carried_report(ep.coder.report_bytes)
                self._on_report(ep.coder.report)
            for j, entry in enumerate(entries):
                seq = (r.seq + j) & 0xFFFFFFFF
                params = ep.coder.dequantise(entry) if entry is not None else None     # then the coefficients
                frozen = params is None
                if params is not None:
                    ep.last_params = params
                    self._intra_asked = None
                else:
                    params = ep.last_params
                    if entry is None or entry.kind is None:      # not the face lost: undecodable
                        self._ask_intra(seq)
                lost = entry is not None and entry.kind is FrameKind.LOST
                if lost:
                    self.report.frames_face_lost += 1
                capture = ep.capture_ns(seq, entry.capture_ns if entry is not None else None)
                self.report.captured(capture * 1e-9)
                p, appearance, motion = ep.info.split(params) if params is not None else (None, None, None)
                out.append(DecodedFrame(seq, ep.id, p, frozen, lost,
                                        entry is not None and entry.kind is FrameKind.INTRA, capture * 1e-9,
                                        d.recv_time, r.missing if j == 0 else 0, appearance, motion))
