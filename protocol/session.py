"""Zenoh sessions of the videophone: explicit configuration, the encoder's publishers, queryables and liveliness
token, and the decoder's subscriptions (the transport of ARCHITECTURE.md's wire protocol; no paper section).

Quality of service, chosen per key (`mbvp/<session>/...`), with the bytes they cost on the socket in mind (a
put on a declared key, to a subscriber of that very key, costs 11 bytes of Zenoh framing on TCP here; a
priority other than the default, `express`, a wildcard subscription, a timestamp each add to that):
  frames   CongestionControl.DROP, the default priority (DATA), reliable, not express, no timestamp (unless
           asked for). A frame is worth nothing once the next one exists, so a full transmission queue drops
           instead of stalling the encoder (the decoder sees a gap, freezes the face until the next intra frame).
           Zenoh sends a lone message at once whether express or not (measured: the same latency).
           Best-effort instead on a datagram link (`datagram_link`: a UDP endpoint), see below.
  stats    CongestionControl.DROP, the same priority as the frames: the encoder's reports that no frames message
           carries (the last of an epoch, `--stats frame`), in order with them.
  info, texture, scene, appearance  CongestionControl.BLOCK, Priority.DATA_HIGH, reliable: sent once per encoder
           epoch (a texture, scene or appearance model again on a refresh), ahead of any frame queued behind them, and a decoder cannot render
           without them, so they wait for room rather than vanish; also served by a queryable (late joiners fetch
           them).
  alive    a liveliness token declared by the encoder for its lifetime; decoders subscribe to it (with history)
           to learn that an encoder is present and when it leaves (session closed, process killed, link lost).
On UDP (measured with demo.link_relay, issue 17) Zenoh 1.10 retransmits nothing (a reliable message takes the
UDP link all the same), sends each declaration once, and drops a datagram that arrives after a later one of its
sequence-number channel (one per priority and reliability): jitter turns into loss. So on a datagram link the
frames are best-effort, alone on their channel (reliable frames beside the stats were lost to jitter alone), a
lost one is asked for again on the back channel (protocol.feedback); info, scene and texture are put best-effort
too (reliability buys nothing there, and a session whose reliable channel stopped delivering, seen under 5 %
loss, still gets them); the encoder's puts and declarations on one
channel leave DATAGRAM_SPACING_S apart; a lost handshake datagram is retried after 0.6 s (not 10 s), a handshake
whose OpenAck was overtaken by the frame behind it (jitter) is tried again 0.1 s later, and a peer whose Close was
lost is given up after a 1 s lease. What a lost declaration breaks is declared again
(protocol.redeclare), or the decoder opens a new session (decoder.link_watch).
The decoder subscribes to each message key by name, not to `mbvp/<session>/**`: a wildcard subscription makes
every put carry its key's suffix. Shared memory is off (on one host Zenoh passes messages of 3 KB or more
through it, which would hide them from a byte count on the socket, and it is of no use between two machines).
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import socket
import threading
import time
from dataclasses import dataclass

import zenoh

from common.cli import ZENOH_MODES, ZenohOptions
from common.errors import InputError
from protocol.feedback import FeedbackResponder, FrameHistory
from protocol.keys import MessageKind, SessionKeys
from protocol.messages import Packet, ProtocolError, SceneMessage, decode_message
from protocol.redeclare import Redeclarable

FRAMES_QOS = dict(congestion_control=zenoh.CongestionControl.DROP, reliability=zenoh.Reliability.RELIABLE)
SETUP_QOS = dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.DATA_HIGH,
                 reliability=zenoh.Reliability.RELIABLE)
STATS_QOS = dict(congestion_control=zenoh.CongestionControl.DROP)

# Zenoh queues 2 batches per priority before a DROP message is dropped (after waiting 1 ms), so a sender thread
# descheduled for 2 frame periods (a loaded machine) would drop frames although the link has room. 16 batches
# (0.6 s at 25 fps) ride out such stalls; real congestion (a link slower than the stream) still drops instead of
# stalling the encoder.
FRAME_QUEUE = 16

# A peer that connects before the other side listens retries quickly (Zenoh's default backs off to 4 s),
# so a decoder started first, or an encoder restarted, is picked up within about a second.
# Zenoh numbers every frame of a link (its transport sequence number, a varint in each frame's header) at a
# resolution both ends agree on in the handshake (the smaller of the two asked for wins). Its default, 32 bits,
# starts at a random number and so costs 4 bytes a frame; 8 bits cost 1, and a put of ours is a frame of its
# own, so that is 3 bytes a frame message fewer on the socket (TCP: 11 -> 8 B of framing per put; UDP: 9 ->
# 6; measured through demo.link_relay, tests/demo/test_link_relay.py): ~600 bit/s at 25 fps. TCP keeps the
# order itself; over UDP, where Zenoh drops what it takes for a repeat or a stale frame, 8 bits still tell
# apart 128 frames in a row (over 5 s of ours), beyond the 1 s lease a link dies of (UDP_LEASE_MS).
SN_RESOLUTION = "8bit"

CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}

CLOSE_SETTLE_S = 0.1     # after a session's close, before the program goes on (closing_session)
SETUP_RETRY = 0.5        # a decoder asks the queryables for its setup at most once per this many seconds
# the setup, in the order it is sent (the appearance model follows a few seconds later, or never)
SETUP_KINDS = (MessageKind.INFO, MessageKind.SCENE, MessageKind.TEXTURE, MessageKind.APPEARANCE)

# On UDP a peer's Close may be lost: the other side notices it gone only when the lease runs out (Zenoh's
# default 10 s), and until then refuses the same peer's next link (one link per transport): 1 s (a keep-alive
# every 0.25 s on an idle link; the lease runs out only when 4 of them in a row are lost). A lost handshake
# datagram stalls the handshake for its timeout (default 10 s): 0.6 s (a dozen round trips of 50 ms).
UDP_LEASE_MS = 1000
UDP_HANDSHAKE_TIMEOUT_MS = 600
# The opener's handshake on UDP fails often, not only when a datagram is lost: the listener sends its first
# frame (its declarations) right behind its OpenAck, and a link with jitter lets that frame overtake the OpenAck
# (at +-5 ms, measured: 1 to 2 of 3 handshakes); Zenoh 1.10's opener then closes the new transport ("invalid
# message in response to an OpenSyn") and tries again after its connect retry period. So on UDP it retries
# sooner and backs off less than on TCP: a failed handshake costs a tenth of a second, not up to one.
UDP_CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 250, "period_increase_factor": 1.5}
# On a datagram link one channel's datagrams leave at least this far apart: twice the +-5 ms jitter of the
# impaired links measured (issue 17), so that a later one cannot overtake an earlier one (which Zenoh drops).
DATAGRAM_SPACING_S = 0.012
# ... and the encoder declares its queryables and back-channel subscriber again this long after the start and
# after each change of its peers (protocol.redeclare): a declaration lost to one of them is repaired, at a few bytes each; it puts its info
# again then too (about 100 bytes).
REDECLARE_AFTER_S = (0.5, 1.0, 2.0, 4.0, 8.0)
PEERS_POLL_S = 0.1       # how often the encoder looks for a change of its peers (to declare again)


# ---------------------------------------------------------------------------------------------- configuration

class SessionError(InputError):
    """A Zenoh configuration or session that cannot be made (bad endpoint, unreadable config file, port in
    use, router unreachable); the text is the one line to show."""


def config_for(options: ZenohOptions) -> zenoh.Config:
    """The zenoh.Config that the programs' Zenoh options (common.cli.zenoh_options) describe."""
    if options.config_file:
        return config_from_file(options.config_file)
    return build_config(connect=options.connect, listen=options.listen, mode=options.mode, scout=options.scout)


# The files a Zenoh config may name, with the PEM block each must hold (None: any text). They are read before
# Zenoh opens the session: a listener fails on a missing one with a message that may not name it, and a peer
# that connects retries for ever, without a word, when it cannot read its CA or its certificate.
CONFIG_FILES = {
    "transport/link/tls/root_ca_certificate": "CERTIFICATE",
    "transport/link/tls/listen_certificate": "CERTIFICATE",
    "transport/link/tls/listen_private_key": "PRIVATE KEY",
    "transport/link/tls/connect_certificate": "CERTIFICATE",
    "transport/link/tls/connect_private_key": "PRIVATE KEY",
    "transport/auth/usrpwd/dictionary_file": None,
}


def config_from_file(path: str) -> zenoh.Config:
    """A standard Zenoh JSON5 config file, used unchanged; the certificate, key and password files it names
    must be readable (and hold PEM certificates or keys where Zenoh expects them)."""
    if not os.path.isfile(path):
        raise SessionError(f"no such Zenoh config file: {path}")
    try:
        config = zenoh.Config.from_file(path)
    except Exception as e:  # zenoh raises ZError (or ValueError) with its parser's message
        raise SessionError(f"bad Zenoh config file {path}: {_first_line(e)}") from None
    for key, pem in CONFIG_FILES.items():
        named = json.loads(config.get_json(key))
        if named is None:
            continue
        try:
            with open(named, "rb") as f:
                text = f.read()
        except OSError as e:
            raise SessionError(f"bad Zenoh config file {path}: {key} names {named}: {e.strerror}") from None
        if pem is not None and f"{pem}-----".encode() not in text:   # -----BEGIN [EC |RSA ]PRIVATE KEY-----
            raise SessionError(f"bad Zenoh config file {path}: {key} names {named}, which holds no PEM "
                               f"{pem.lower()}")
    return config


def _first_line(e: Exception) -> str:
    """The first line of a Zenoh error, without the Rust source locations (` at /…/file.rs:123.`) it carries."""
    text = str(e).splitlines()[0] if str(e) else repr(e)
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", text).strip()


def build_config(connect=(), listen=(), mode: str = "peer", scout: bool = False) -> zenoh.Config:
    """An explicit Zenoh config: these endpoints, this mode, multicast scouting on only when asked."""
    if mode not in ZENOH_MODES:
        raise SessionError(f"unknown Zenoh mode {mode!r}: expected one of {', '.join(ZENOH_MODES)}")
    c = zenoh.Config()
    try:
        c.insert_json5("mode", json.dumps(mode))
        c.insert_json5("scouting/multicast/enabled", json.dumps(bool(scout)))
        c.insert_json5("connect/endpoints", json.dumps(list(connect)))
        c.insert_json5("listen/endpoints", json.dumps(list(listen)))
        c.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
        c.insert_json5("transport/link/tx/queue/size/data", json.dumps(FRAME_QUEUE))
        c.insert_json5("transport/link/tx/sequence_number_resolution", json.dumps(SN_RESOLUTION))
        c.insert_json5("transport/shared_memory/enabled", json.dumps(False))
        if any(str(e).startswith("udp/") for e in [*connect, *listen]):
            c.insert_json5("connect/retry", json.dumps(UDP_CONNECT_RETRY))
            c.insert_json5("transport/link/tx/lease", json.dumps(UDP_LEASE_MS))
            c.insert_json5("transport/unicast/open_timeout", json.dumps(UDP_HANDSHAKE_TIMEOUT_MS))
            c.insert_json5("transport/unicast/accept_timeout", json.dumps(UDP_HANDSHAKE_TIMEOUT_MS))
    except Exception as e:
        raise SessionError(f"bad Zenoh endpoint in {list(connect) + list(listen)}: {_first_line(e)}") from None
    return c


def endpoints_of(config: zenoh.Config) -> list[str]:
    """The connect and listen endpoints a Zenoh config names (a list, or one list per mode)."""
    out = []
    for key in ("connect/endpoints", "listen/endpoints"):
        named = json.loads(config.get_json(key))
        for group in (named.values() if isinstance(named, dict) else [named or []]):
            out += [str(e) for e in group]
    return out


def datagram_link(config: zenoh.Config) -> bool:
    """Whether a session of this config may run over a datagram link (a UDP endpoint): see the module's notes."""
    return any(e.startswith("udp/") for e in endpoints_of(config))


class Pacer:
    """Spaces the puts of one channel by `spacing` seconds (0: no wait); thread-safe, the caller waits."""

    def __init__(self, spacing: float = 0.0):
        self.spacing = float(spacing)
        self._next = 0.0
        self._lock = threading.Lock()

    def wait(self) -> None:
        if not self.spacing:
            return
        with self._lock:
            now = time.monotonic()
            if now < self._next:
                time.sleep(self._next - now)
            self._next = max(now, self._next) + self.spacing


def open_session(config: zenoh.Config) -> zenoh.Session:
    """zenoh.open with its failures (port in use, router unreachable) turned into one-line SessionErrors."""
    try:
        return zenoh.open(config)
    except Exception as e:
        raise SessionError(f"cannot open the Zenoh session: {_first_line(e)}") from None


@contextlib.contextmanager
def closing_session(zsession: zenoh.Session):
    """A `with` block around an open Zenoh session that closes it at the end; a close that fails (on UDP it
    times out when the peer went without a word) is logged, not raised: the session is over either way."""
    try:
        yield zsession
    finally:
        try:
            zsession.close()
        except Exception as e:
            logging.getLogger("protocol").warning("closing the Zenoh session: %s", _first_line(e))
        # Zenoh's own threads let go of the Python callbacks after the close returns; one still doing so when
        # the interpreter finalises aborts the process ("FATAL: exception not rethrown", seen about once in 20
        # UDP runs): give them a moment.
        time.sleep(CLOSE_SETTLE_S)


def session_of(config: zenoh.Config):
    """`with session_of(config) as zs`: open_session, then closing_session."""
    return closing_session(open_session(config))


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """`tcp/HOST:PORT` with a port that was free a moment ago (bind to port 0 and release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


def ntp_seconds(ts) -> float | None:
    """A zenoh.Timestamp as Unix seconds (float), None when absent."""
    if ts is None:
        return None
    return ts.get_time_as_ntp64().as_secs_f64()


# ---------------------------------------------------------------------------------------------------- encoder

def _scene_chain(chain: list, data: bytes) -> list:
    """The scenes a decoder needs once scene message `data` went out: an AV1 scene predicted from a key
    continues the chain of that key (same epoch), anything else (a key, a still picture) starts afresh."""
    try:
        msg = decode_message(data)
    except ProtocolError:                 # not a scene message (a test's bytes): served as it is
        return [data]
    if not isinstance(msg, SceneMessage) or msg.is_key or not chain:
        return [data]
    first = decode_message(chain[0])
    return chain + [data] if (first.epoch, first.number) == (msg.epoch, msg.key) else [data]


class EncoderPublisher:
    """The encoder's side of a session: publishes info/scene/texture (and serves them to late joiners), frames and
    stats; holds the liveliness token for its lifetime. Use in a `with` block (or call close()).
    `on_setup_query`, when set, is called after each info query it answered (a decoder joining).
    `datagram`: the link may be UDP (`datagram_link(config)`; the module's notes): best-effort frames, puts and
    declarations of a channel paced. `intra`, when given, makes it answer the decoders' back channel
    (`feedback`, a protocol.feedback.FeedbackResponder): the frames messages sent last stay in `history` and go
    again when a decoder missed them, an intra frame is asked of `intra()`, the setup is re-published."""

    def __init__(self, zsession: zenoh.Session, name: str, timestamps: bool = False, datagram: bool = False,
                 intra=None):
        self.zsession = zsession
        self.keys = SessionKeys.of(name)
        self.timestamps = bool(timestamps)   # a Zenoh timestamp on every frames put (~26 bytes more each)
        self._lock = threading.Lock()
        self._setup = {}          # MessageKind -> bytes, the latest info / scene / texture, served by the queryables
        self._scene_chain = []    # the scenes from the latest AV1 key scene on (protocol.scene_video): a decoder
        #                           needs them all, in order, so they are served and re-published together
        self.bytes_sent = {kind: 0 for kind in MessageKind}
        self.history = FrameHistory()
        spacing = DATAGRAM_SPACING_S if datagram else 0.0
        self.pace = {channel: Pacer(spacing) for channel in ("frames", "setup", "declarations")}
        frames_qos = dict(FRAMES_QOS, reliability=zenoh.Reliability.BEST_EFFORT) if datagram else FRAMES_QOS
        self._frames = zsession.declare_publisher(self.keys.frames, **frames_qos)
        self._stats = zsession.declare_publisher(self.keys.stats, **STATS_QOS)
        setup_qos = dict(SETUP_QOS, reliability=zenoh.Reliability.BEST_EFFORT) if datagram else SETUP_QOS
        self._setup_publishers = {kind: zsession.declare_publisher(self.keys.key(kind), **setup_qos)
                                  for kind in SETUP_KINDS}
        self._queryables = []
        for kind in SETUP_KINDS:
            self.pace["declarations"].wait()
            self._queryables.append(Redeclarable(self.keys.key(kind), self._declare_queryable, self._serve(kind),
                                                 stale=lambda query: query.drop()))
        self._token = None
        self._closed = False
        self._stopping = threading.Event()
        self._again = None                # the thread that declares again (a datagram link)
        self.on_setup_query = None    # called (on a Zenoh thread) after a late joiner fetched the info
        self._epoch = None            # the epoch of the info published last
        self.feedback = None
        if intra is not None:
            self.pace["declarations"].wait()
            self.feedback = FeedbackResponder(zsession, name, lambda: self._epoch, self.history, self.resend_frame,
                                              intra, self.republish_setup, self.redeclare)

    def _declare_queryable(self, key: str, callback):
        return self.zsession.declare_queryable(key, callback, complete=True)

    def _serve(self, kind):
        def reply(query):
            with self._lock:
                data = self._setup.get(kind)
                chain = list(self._scene_chain) if kind is MessageKind.SCENE else []
            for part in chain or ([data] if data is not None else []):
                query.reply(self.keys.key(kind), part)   # a reply travels with the query's QoS
            query.drop()
            if kind is MessageKind.INFO and data is not None and self.on_setup_query is not None:
                self.on_setup_query()    # a decoder is joining: e.g. send an intra frame next
        return reply

    def publish(self, packet: Packet) -> None:
        """Put one encoded message on its channel; the setup (info, scene, texture) is also kept for the
        queryables."""
        if packet.kind is MessageKind.FRAMES:
            self.send_frame(packet.data)
        elif packet.kind is MessageKind.STATS:
            self.send_stats(packet.data)
        else:
            self.publish_setup(packet.kind, packet.data)

    def announce(self, info: bytes | None = None, texture: bytes | None = None) -> None:
        """Publish info (and texture) when given, keep them for the queryables, then declare the liveliness
        token: the session exists."""
        if info is not None:
            self.publish_info(info)
        if texture is not None:
            self.publish_texture(texture)
        if self._token is None:
            self.pace["declarations"].wait()
            self._token = self.zsession.liveliness().declare_token(self.keys.alive)
            if self.pace["declarations"].spacing:          # a datagram link: see protocol.redeclare
                self._again = threading.Thread(target=self._declare_again, name="redeclare", daemon=True)
                self._again.start()

    def _declare_again(self) -> None:
        """The queryables and the back channel's subscriber declared again, and the info put again,
        REDECLARE_AFTER_S after the start and after each change of the peers connected (a decoder's new
        session: the declarations a new transport exchanges at its start may be lost as well). On a datagram
        link neither a lost info put nor a lost declaration of the queryables that serve the setup then keeps
        a decoder from starting; scene and texture, kilobytes, come by query or on the back channel's request."""
        start, due, peers = time.monotonic(), 0, self._peers()
        while not self._stopping.wait(PEERS_POLL_S):
            now_peers = self._peers()
            if now_peers != peers:
                start, due, peers = time.monotonic(), 0, now_peers
            if due >= len(REDECLARE_AFTER_S) or time.monotonic() - start < REDECLARE_AFTER_S[due]:
                continue
            due += 1
            try:
                self.redeclare()
                self.republish_setup([MessageKind.INFO])
            except Exception as e:          # closed under it: nothing left to repair
                logging.getLogger("protocol").debug("declaring again stopped: %s", e)
                return

    def _peers(self) -> set:
        try:
            return {str(z) for z in self.zsession.info.peers_zid()}
        except Exception:                   # a closing session
            return set()

    def redeclare(self) -> None:
        """Declare the queryables (and the back channel's subscriber) once more (protocol.redeclare)."""
        for q in [*self._queryables, *([self.feedback.subscriber] if self.feedback is not None else [])]:
            self.pace["declarations"].wait()
            q.again()                                      # nothing once closed

    def publish_setup(self, kind: MessageKind, data: bytes) -> None:
        """Info, scene or texture (the one-time setup, or a refresh): published and served to whoever asks later
        (a new info is a new epoch: the frame history starts afresh)."""
        with self._lock:
            if kind is MessageKind.INFO and self._setup.get(kind) != bytes(data):
                self.history.reset()
                try:
                    self._epoch = decode_message(data).epoch
                except ProtocolError:             # not an info message (a test's bytes): nothing to answer for
                    self._epoch = None
            self._setup[kind] = bytes(data)
            if kind is MessageKind.SCENE:
                self._scene_chain = _scene_chain(self._scene_chain, bytes(data))
        self.pace["setup"].wait()
        self._setup_publishers[kind].put(data)
        self.bytes_sent[kind] += len(data)

    def publish_info(self, data: bytes) -> None:
        self.publish_setup(MessageKind.INFO, data)

    def publish_texture(self, data: bytes) -> None:
        self.publish_setup(MessageKind.TEXTURE, data)

    def send_frame(self, data: bytes) -> None:
        self.pace["frames"].wait()
        if self.timestamps:
            self._frames.put(data, timestamp=self.zsession.new_timestamp())
        else:
            self._frames.put(data)
        if self.feedback is not None:
            self.history.add(data)             # to send again when a decoder asks
        with self._lock:
            self.bytes_sent[MessageKind.FRAMES] += len(data)

    def resend_frame(self, data: bytes) -> None:
        """A frames message from `history` once more (a decoder missed it; from any thread)."""
        self.pace["frames"].wait()
        self._frames.put(data)

    def republish_setup(self, kinds=SETUP_KINDS) -> None:
        """Put the setup (info, scene, texture) once more (a decoder lacks it and its queries do not get through)."""
        with self._lock:
            setup = dict(self._setup)
            chain = list(self._scene_chain)
        for kind in kinds:
            for part in (chain if kind is MessageKind.SCENE and chain else [setup[kind]] if kind in setup else []):
                self.pace["setup"].wait()
                self._setup_publishers[kind].put(part)

    def send_stats(self, data: bytes) -> None:
        self._stats.put(data)
        self.bytes_sent[MessageKind.STATS] += len(data)

    def subscribers_present(self) -> bool:
        """Whether some decoder currently subscribes to the frames."""
        return bool(self._frames.matching_status.matching)

    def close(self, linger: float = 0.2) -> None:
        """Let queued frames leave (`linger` seconds), then undeclare: decoders see the token go after the last
        frame, which is how they know the session ended."""
        if self._closed:
            return
        self._closed = True
        self._stopping.set()
        time.sleep(linger)
        if self._again is not None:
            self._again.join(2.0)        # not in a Zenoh call when the session closes (that aborts the process)
        if self.feedback is not None:
            self.feedback.close()        # no resend after the publishers went
        if self._token is not None:
            self._token.undeclare()
        for q in self._queryables:
            q.undeclare()
        for p in (self._frames, self._stats, *self._setup_publishers.values()):
            p.undeclare()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------------------------------------- decoder

@dataclass
class Delivery:
    """One sample on a session key as the decoder sees it: which channel (None: a key of the session that is
    no message channel), its bytes, when the encoder sent it (Zenoh timestamp, Unix seconds, None if absent)
    and when it arrived here."""

    kind: MessageKind | None
    data: bytes
    sent_time: float | None
    recv_time: float
    key: str = ""
    via_query: bool = False
    via_early: bool = False       # the decoder held it once for an info to come (decoder.receiver)


@dataclass
class Presence:
    """The encoder's liveliness token appeared (`alive`) or went away (session closed, process killed,
    link lost)."""

    alive: bool
    recv_time: float
    key: str = ""


class DecoderSubscription:
    """The decoder's side of a session: subscribes to its keys and to the encoder's liveliness token and hands
    every sample to `deliver(Delivery | Presence)` (called on Zenoh's threads: keep it short, e.g. queue.put)."""

    def __init__(self, zsession: zenoh.Session, name: str, deliver, datagram: bool = False):
        self.zsession = zsession
        self.keys = SessionKeys.of(name)
        self._deliver = deliver
        self._setup_lock = threading.Lock()
        self._setup_running = self._setup_again = False
        self._setup_last = -SETUP_RETRY
        self._worker = None
        self._pace = Pacer(DATAGRAM_SPACING_S if datagram else 0.0)
        self._subs = {}
        for kind in MessageKind:
            self._pace.wait()
            self._subs[kind] = Redeclarable(self.keys.key(kind), zsession.declare_subscriber, self._on_sample)
        self._alive = zsession.liveliness().declare_subscriber(self.keys.alive, self._on_token, history=True)

    def _on_sample(self, sample) -> None:
        now = time.time()
        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.DELETE:
            return
        self._deliver(Delivery(self.keys.kind_of(key), sample.payload.to_bytes(), ntp_seconds(sample.timestamp),
                               now, key))

    def _on_token(self, sample) -> None:
        self._deliver(Presence(sample.kind == zenoh.SampleKind.PUT, time.time(), str(sample.key_expr)))

    def request_setup(self, timeout: float = 2.0) -> int:
        """Ask the encoder's queryables for its setup (info, scene, texture: a late joiner); replies are delivered
        like samples with via_query=True. Returns how many replies came back."""
        n = 0
        for kind in SETUP_KINDS:
            # no consolidation: the scene queryable answers with every scene of an AV1 chain, all on one key
            for reply in self.zsession.get(self.keys.key(kind), timeout=timeout,
                                           priority=SETUP_QOS["priority"],
                                           congestion_control=SETUP_QOS["congestion_control"],
                                           consolidation=zenoh.ConsolidationMode.NONE):
                if reply.ok is not None:
                    s = reply.ok
                    self._deliver(Delivery(kind, s.payload.to_bytes(), None, time.time(), str(s.key_expr),
                                           via_query=True))
                    n += 1
        return n

    def request_setup_soon(self, urgent: bool = False) -> None:
        """`request_setup` on a worker thread (a Zenoh get blocks), one at a time: a request made while one
        runs is done right after it; repeated requests are spaced by SETUP_RETRY seconds unless `urgent`."""
        with self._setup_lock:
            if self._setup_running:
                self._setup_again = True
                return
            if not urgent and time.monotonic() - self._setup_last < SETUP_RETRY:
                return
            self._setup_running = True
        self._worker = threading.Thread(target=self._setup_worker, name="setup-query", daemon=True)
        self._worker.start()

    def _setup_worker(self) -> None:
        while True:
            self._setup_last = time.monotonic()
            try:
                self.request_setup(timeout=1.0)
            except Exception as e:      # a closing session: nothing to do
                logging.getLogger("protocol").debug("setup query failed: %s", e)
            with self._setup_lock:
                if not self._setup_again:
                    self._setup_running = False
                    return
                self._setup_again = False

    def declare_again(self, kinds=tuple(MessageKind)) -> None:
        """Declare the subscribers of these keys once more (protocol.redeclare), spaced on a datagram link."""
        for kind in kinds:
            self._pace.wait()
            self._subs[kind].again()

    def encoder_alive(self, timeout: float = 1.0) -> bool:
        """Whether an encoder's liveliness token exists now (a liveliness query)."""
        return any(r.ok is not None for r in self.zsession.liveliness().get(self.keys.alive, timeout=timeout))

    def close(self) -> None:
        """Undeclare, after a setup query still running (closing the session under it fails)."""
        with self._setup_lock:
            self._setup_again = False
        if self._worker is not None:
            self._worker.join(3.0)
        self._alive.undeclare()
        for sub in self._subs.values():
            sub.undeclare()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
