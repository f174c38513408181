"""The decoder half of Fig. 1 as a codec object: message bytes in, rendered frames and events out (paper Sec. II).

`Decoder` wraps the Receiver (session setup, epochs, the reorder buffer, the parameter decoder) and draws
every decoded frame with the person's textured Candide (decoder.animator, the common renderer). No Zenoh:

    decoder = Decoder()
    for data in messages:                        # bytes of info, texture, frames, stats messages
        for item in decoder.decode(data):
            if isinstance(item, RenderedFrame):  # item.rgb (H, W, 3) uint8, item.mask, item.frame.params
                show(item.rgb)
    for item in decoder.flush(): ...             # what the reorder buffer still holds at the end

Over a network, hand it what protocol.session.DecoderSubscription delivers (`deliver`), and call `poll`
regularly so a frame waiting for a lost predecessor is released in time.
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from common.projection import FaceShape
from common.renderer import Renderer
from decoder.animator import FaceAnimator
from decoder.receiver import (AppearanceArrived, DecodedFrame, EncoderLeft, EpochStarted, Event,  # noqa: F401
                              FramesMissing, IntraNeeded, Receiver, SceneArrived, SetupNeeded, TextureArrived)
from decoder.report import DecoderReport
from protocol.keys import MessageKind
from protocol.messages import InfoMessage
from protocol.parameter_coder import seq_at_or_after
from protocol.session import Delivery, Presence

TEXTURE_WAIT_S = 1.0     # longest a decoded frame waits for its epoch's declared texture (and scene) before it is
#                          drawn without


@dataclass
class RenderedFrame:
    """One decoded frame as drawn: the decoded frame (seq, parameters p' - None for a face-lost frame before
    any face, drawn blank - frozen, capture time ...), its picture (None when the Decoder does not render) and
    face mask, and when it was drawn (Unix seconds)."""

    frame: DecodedFrame
    rgb: np.ndarray | None
    mask: np.ndarray | None
    rendered_time: float

    @property
    def latency_ms(self) -> float:
        """Capture at the encoder -> drawn here."""
        return (self.rendered_time - self.frame.capture_time) * 1e3

    @property
    def decoder_ms(self) -> float:
        """The message's arrival in this process -> drawn."""
        return (self.rendered_time - self.frame.recv_time) * 1e3


class Decoder:
    """Message bytes in (`decode`, or `deliver` for what a Zenoh subscription hands over), RenderedFrames and
    events (SetupNeeded, EpochStarted, TextureArrived, SceneArrived, AppearanceArrived, EncoderLeft, FramesMissing,
    IntraNeeded) out, in the order they happen.

    `render=False` decodes the parameters without drawing (rgb and mask are None). Rendering belongs to the
    thread that made the Decoder: call it from one thread.

    A frame decoded before the texture or scene its epoch's info declares (they travel on other keys and may
    come later, or by query) is held, up to TEXTURE_WAIT_S, and drawn when they have come: the picture the
    encoder's analysis-by-synthesis measured, not an untextured face on black."""

    def __init__(self, reorder_frames: int = 8, reorder_ms: float = 100.0, render: bool = True, model=None,
                 report: DecoderReport | None = None):
        self.report = report or DecoderReport()
        self.receiver = Receiver(self.report, model, reorder_capacity=reorder_frames, reorder_wait=reorder_ms / 1e3)
        self.render = bool(render)
        self.model = self.receiver.model
        self.animator: FaceAnimator | None = None
        self._held: deque = deque()     # (DecodedFrame, held since) waiting for the epoch's texture
        self._switches: dict = {}       # SceneArrived / AppearanceArrived -> the newest, drawn from its first frame on
        if self.render:
            with Renderer(64, 64, self.model) as r:      # the GL context and the face program, made now
                r.render_params(FaceShape(self.model), np.zeros(12))

    @property
    def info(self) -> InfoMessage | None:
        """The session description of the epoch followed now."""
        return self.receiver.epoch.info if self.receiver.epoch is not None else None

    @property
    def frames_lost(self) -> int:
        return self.receiver.frames_lost

    def decode(self, data: bytes, kind: MessageKind | None = None, recv_time: float | None = None,
               sent_time: float | None = None) -> list:
        """One message (bytes). `kind`: the channel it came on, checked against the message (None: any)."""
        now = time.time() if recv_time is None else recv_time
        return self.deliver(Delivery(kind, bytes(data), sent_time, now))

    def deliver(self, item: Delivery | Presence) -> list:
        """A sample or a liveliness change from protocol.session.DecoderSubscription."""
        return self._show(self.receiver.handle(item))

    def poll(self, now: float | None = None) -> list:
        """Frames whose wait for a missing predecessor has run out."""
        now = time.time() if now is None else now
        out = self._show(self.receiver.poll(now))
        if self._held and now - self._held[0][1] > TEXTURE_WAIT_S:
            out += self._release_held(before_setup=True)    # the texture is late: show the face moving without it
        return out

    def flush(self) -> list:
        """Everything the reorder buffer still holds (end of session), and any frame still held for the texture."""
        out = self._show(self.receiver.flush())
        return out + self._release_held(before_setup=True)

    def close(self) -> None:
        if self.animator is not None:
            self.animator.close()
            self.animator = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _waiting_for_setup(self) -> bool:
        a = self.animator
        return a is not None and ((not a.textured and tuple(a.info.texture_size) != (0, 0))
                                  or (not a.has_scene and tuple(a.info.scene_size) != (0, 0)))

    def _release_held(self, before_setup: bool = False) -> list:
        """Draw the held frames in their order; `before_setup`: without the setup they waited for (counted)."""
        if before_setup:
            self.report.frames_drawn_before_texture += len(self._held)
        out = []
        while self._held:
            shown = self._draw(self._held.popleft()[0])
            if shown is not None:
                out.append(shown)
        return out

    def _show(self, items) -> list:
        out = []
        for item in items:
            if isinstance(item, DecodedFrame):
                if self._waiting_for_setup():
                    self._held.append((item, time.time()))
                    continue
                shown = self._draw(item)
                if shown is not None:
                    out.append(shown)
                continue
            if isinstance(item, EpochStarted) and self.render:
                out += self._release_held(before_setup=True)    # the old epoch's frames, with its face
                if self.animator is not None:
                    self.animator.close()
                self.animator = FaceAnimator(item.info, self.model)
                self._switches.clear()
                self.animator.draw(np.zeros(item.info.n_params))    # warm the GL pipeline before the first frame
            elif isinstance(item, AppearanceArrived) and self.animator is not None:
                self._switches[AppearanceArrived] = item     # frames before its first one are the old appearance's
            elif isinstance(item, (TextureArrived, SceneArrived)) and self.animator is not None:
                if isinstance(item, TextureArrived):
                    self.animator.set_texture(item.texture, item.convention)
                elif self.animator.has_scene:
                    self._switches[SceneArrived] = item     # frames before its first may still come: the old scene's
                else:
                    self._switch(item)
                out.append(item)
                if not self._waiting_for_setup():
                    out += self._release_held()          # drawn now, as the encoder predicted, in their order
                continue
            out.append(item)
        return out

    def _switch(self, item: SceneArrived | AppearanceArrived) -> None:
        """Draw with this scene, or this appearance model, from now on."""
        if isinstance(item, SceneArrived):
            self.animator.set_scene(item.image, item.params, item.number)
        else:
            self.animator.set_appearance(item.model, item.number)

    def _draw(self, f: DecodedFrame) -> RenderedFrame | None:
        info = self.animator.info if self.animator is not None else self.info
        if info is None or f.epoch != info.epoch:
            return None          # not this epoch's (cannot happen in the Receiver's order; defensive)
        if f.params is None and not f.face_lost:     # before the first decodable (intra) frame of this epoch
            self.report.frames_waiting_intra += 1
            return None
        rgb = mask = None
        for kind, nxt in list(self._switches.items()):
            if seq_at_or_after(f.seq, nxt.first_seq):
                self._switch(nxt)
                del self._switches[kind]
        if self.render:
            rgb, mask = self.animator.draw(f.params, f.appearance, f.scene_motion)     # no face seen yet (params None): blank
        shown = RenderedFrame(f, rgb, mask, time.time())
        self.report.rendered(shown.latency_ms, shown.decoder_ms, f.frozen, f.capture_time, shown.rendered_time)
        if self.report.first_rendered_intra is None and f.params is not None:
            self.report.first_rendered_intra = f.intra
        return shown
