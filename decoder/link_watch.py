"""The decoder program's care of a lossy link (Zenoh over UDP; issue 17, no paper section): the receiver's requests
sent on the back channel, the setup asked for until it is in, a new Zenoh session when the link's own state is
broken, and the end of a session whose end never arrived.

Zenoh 1.10 sends each declaration (key expressions, subscribers, queryables, liveliness tokens) once and never
repairs a lost one; on UDP a datagram that arrives after a later one of its channel is dropped as well (jitter
turns into loss). A lost key-expression declaration silently drops every later message that names it, in
either direction: the encoder's info or texture never arrive, or this decoder's requests never reach it. So
while a session has not got going - the setup missing although the encoder's frames or token arrive, no frame
although an epoch is followed, or nothing at all from a connected peer - `LinkWatch` declares the decoder's
subscriptions again (protocol.redeclare; the encoder does the same with its queryables and back-channel
subscriber), and when that does not help within a few seconds it reopens the decoder's session (with back-off):
a new transport declares everything again. The same when the back channel goes unheard (intra frames asked
for again and again, none coming). A new session costs seconds on a lossy link (each lost handshake
datagram stalls the handshake), so one that did deliver frames is never reopened: later trouble degrades to
freezes until the next intra frame. On a link that loses nothing (TCP) only the back channel is used.
"""
from __future__ import annotations

import enum
import logging
import time

from decoder.codec import Decoder, EncoderLeft, EpochStarted, FramesMissing, IntraNeeded, RenderedFrame
from protocol.feedback import Feedback, FeedbackKind, FeedbackSender
from protocol.keys import MessageKind
from protocol.session import Delivery, DecoderSubscription

log = logging.getLogger("decoder")

SETUP_FEEDBACK_S = 1.0   # the setup still missing this long after it was first wanted: asked on the back channel
SETUP_FEEDBACK_DATAGRAM_S = 0.3   # ... on a link that loses (UDP), where a setup query or its reply may simply be
#                                   lost: the query waits 1 s for replies that will not come, so a late joiner
#                                   whose query went missing drew nothing for ~1.5 s (the embedded default over
#                                   UDP at 1 % loss and 20 ms delay: 39 frames never drawn, 2026-12-24). Asking
#                                   too early costs one re-publication of the setup
SILENT_S = 5.0           # exit_on_end: nothing for this long and no encoder token to be found: the session ended
RESTART_SETUP_S = 3.0    # frames or the encoder's token seen, the setup still missing this long: a new session
RESTART_STALL_S = 3.0    # an epoch followed, its encoder not gone, yet no frame in this session for this long
RESTART_QUIET_S = 5.0    # a peer connected but nothing at all from it in this session for this long
UNANSWERED_INTRA = (8, 2.0)   # this many intra requests over this many seconds and no decodable frame: the
#                               back channel does not reach the encoder (its declaration lost), a new session
#                               (once: an encoder that does not answer at all is left as it is)
UNANSWERED = "intra frames asked for, none came"
REDECLARE_AFTER_S = (1.0, 2.0)   # while one of these lasts, the subscriptions are declared again this long after
RESTART_SPACING_S = (2.0, 30.0)   # restarts at least this far apart: doubling from the first to the second


class Verdict(enum.Enum):
    """What the watch says after its periodic look (`tick`)."""

    GO_ON = "go on"
    RESTART = "restart"          # close the Zenoh session and open a new one (the decoder's state is kept)
    ENDED = "ended"              # exit_on_end: the session is over


class LinkWatch:
    """Attach it to each Zenoh session (`attach`); hand it every delivery (`arrived`) and every event
    (`event`), and call `tick` regularly. `feedback`: whether to use the back channel at all."""

    def __init__(self, decoder: Decoder, session: str, feedback: bool = True, exit_on_end: bool = False,
                 datagram: bool = True):
        self.decoder, self.session, self.use_feedback, self.exit_on_end = decoder, session, feedback, exit_on_end
        self.datagram = datagram          # a link that loses (UDP): declarations repaired, sessions reopened
        self.zsession = self.sub = self.sender = None
        self.left = False
        self.restarts: list[str] = []                # why each new session was opened
        self.sent = {kind.name.lower(): 0 for kind in FeedbackKind}
        self.feedback_bytes = 0
        self._spacing = RESTART_SPACING_S[0]
        self._restart_after = 0.0
        self.last_sample = self.last_frames = self.attached = self.epoch_at = time.monotonic()
        self.redeclarations = 0

    # ---- the session
    def attach(self, zsession, sub: DecoderSubscription) -> None:
        """A (new) Zenoh session and its subscription: the symptoms are judged from now on."""
        self.zsession, self.sub = zsession, sub
        self.sender = FeedbackSender(zsession, self.session) if self.use_feedback else None
        self.attached = time.monotonic()
        self._redeclared = 0                              # declarations made again for the symptom seen now
        self._unanswered, self._unanswered_since = 0, None    # intra requests since the last decodable frame
        self.frames_here = self.samples_here = 0        # what this session delivered
        self._setup_wanted: float | None = None
        self._setup_asked = -SETUP_FEEDBACK_S

    def arrived(self, d) -> None:
        now = time.monotonic()
        self.last_sample = now
        self.samples_here += 1
        if isinstance(d, Delivery) and d.kind is MessageKind.FRAMES:
            self.last_frames = now
            self.frames_here += 1

    def event(self, item) -> None:
        """Act on one of the decoder's events: requests go on the back channel."""
        info = self.decoder.info
        if isinstance(item, FramesMissing) and info is not None:
            self._send(Feedback(FeedbackKind.RESEND, item.seq, min(item.count, 255)), info.epoch)
        elif isinstance(item, IntraNeeded) and info is not None:
            self._send(Feedback(FeedbackKind.INTRA, item.seq), info.epoch)
            self._unanswered += 1
            if self._unanswered_since is None:
                self._unanswered_since = time.monotonic()
        elif isinstance(item, RenderedFrame) and not item.frame.frozen:
            self._unanswered, self._unanswered_since = 0, None       # decoding again
        elif isinstance(item, EpochStarted):
            self.left = False
            self.epoch_at = time.monotonic()
        elif isinstance(item, EncoderLeft):
            self.left = True

    def _send(self, feedback: Feedback, epoch: int) -> None:
        if self.sender is not None:
            self.feedback_bytes += self.sender.send(feedback, epoch)
            self.sent[feedback.kind.name.lower()] += 1

    # ---- the periodic look
    def tick(self, now: float) -> Verdict:
        self._setup(now)
        if self.exit_on_end and self.decoder.report.frames_received and now - self.last_sample >= SILENT_S \
                and (self.samples_here or not any(self.zsession.info.peers_zid())):  # else: a session to reopen
            if not self.sub.encoder_alive(timeout=0.5):
                log.info("nothing for %.0f s and no encoder token: the session ended", now - self.last_sample)
                return Verdict.ENDED
            self.last_sample = now
        why = self._broken(now) if self.datagram else None
        if why is None:
            if self.frames_here:
                self._spacing = RESTART_SPACING_S[0]          # it got going: the back-off starts over
            return Verdict.GO_ON
        if now < self._restart_after:
            return Verdict.GO_ON
        self._restart_after = now + self._spacing
        self._spacing = min(2 * self._spacing, RESTART_SPACING_S[1])
        self.restarts.append(why)
        log.info("%s: opening a new Zenoh session", why)
        return Verdict.RESTART

    def _broken(self, now: float) -> str | None:
        """Why this session looks as if it never got going (a new session is due), or None. While a symptom
        lasts, the subscriptions are declared again REDECLARE_AFTER_S after it began (protocol.redeclare)."""
        symptom = self._symptom(now)
        if symptom is None:
            self._redeclared = 0
            return None
        why, since, limit = symptom
        if self._redeclared < len(REDECLARE_AFTER_S) and now - since >= REDECLARE_AFTER_S[self._redeclared]:
            self._redeclared += 1
            self.redeclarations += 1
            self.sub.declare_again()
        return f"{why} for {now - since:.1f} s" if now - since >= limit else None

    def _symptom(self, now: float):
        """(what is wrong, since when, how long before a new session is due), or None."""
        if self._setup_wanted is not None:
            return "the session's setup missing", self._setup_wanted, RESTART_SETUP_S
        if (self._unanswered >= UNANSWERED_INTRA[0] and self.sender is not None
                and not any(r.startswith(UNANSWERED) for r in self.restarts)):   # once: the encoder may not answer
            return UNANSWERED, self._unanswered_since, UNANSWERED_INTRA[1]
        if self.frames_here:
            return None
        if self.decoder.info is not None and not self.left:
            return "an epoch followed but no frame", max(self.epoch_at, self.attached), RESTART_STALL_S
        if not self.samples_here and any(self.zsession.info.peers_zid()):
            return "nothing from the connected peer", self.attached, RESTART_QUIET_S
        return None

    def _setup(self, now: float) -> None:
        """The setup asked for by query (spaced by SETUP_RETRY) while it is missing, and after SETUP_FEEDBACK_S
        (SETUP_FEEDBACK_DATAGRAM_S on a link that loses) on the back channel too, as often while it stays
        missing (the query, its reply or the queryables' declarations may be what was lost)."""
        if not self.decoder.receiver.setup_missing:
            self._setup_wanted = None
            return
        self.sub.request_setup_soon()
        if self._setup_wanted is None:
            self._setup_wanted = now
        wait = SETUP_FEEDBACK_DATAGRAM_S if self.datagram else SETUP_FEEDBACK_S
        if now - self._setup_wanted >= wait and now - self._setup_asked >= wait:
            self._setup_asked = now
            self._send(Feedback(FeedbackKind.SETUP), 0)

    def summary(self) -> dict:
        fb = {"sent": dict(self.sent), "bytes": self.feedback_bytes} if self.use_feedback else None
        return {"feedback": fb,
                "sessions_reopened": len(self.restarts), "reopened_because": list(self.restarts),
                "redeclarations": self.redeclarations}
