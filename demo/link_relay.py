"""A user-space link between encoder and decoder for Zenoh's TCP and UDP links: it forwards, counts the bytes
where they travel and, when asked, impairs them (transport tooling, no paper section; issues 14 and 17).

Counting: TCP payload bytes per direction (TCP/IP headers excluded), UDP datagram payload bytes and datagrams
per direction, connections (TCP) or client flows (UDP), the time of the first byte, and a time series of the
cumulative counts every `sample_interval` seconds; totals are exact at any moment (`counts()`).

Impairments (`parse_impairment`, e.g. "delay=20ms,jitter=5ms,loss=1%,dup=0.5%,reorder=1%,rate=64kbit,
spike=2s/300ms,seed=1"), in the order a unit meets them: the rate cap (a token bucket, GCRA: a unit leaves
once the link's backlog is within `burst`), then the one-way delay plus jitter, then the delay spikes (every
period the link stalls for the hold: whatever would leave during a stall leaves at its end); a TCP stream
keeps FIFO order (a byte stream cannot reorder, so a late piece holds back the ones after it), UDP only with
`fifo=1`. Loss, duplication and reordering apply to UDP datagrams only, after the first `spare` datagrams of
each direction (a link's handshake); a reordered datagram is held back until the next one of its direction
has passed it (at most REORDER_HOLD_S). Every random draw comes from a generator per direction seeded by
`seed`, so a given sequence of datagrams meets the same fate on every run. A unit that arrives while the
relay holds `queue` bytes of one direction waits at the sender (TCP: the relay stops reading) or is dropped
(UDP: a full router queue).
Unimpaired, each direction is one thread in a blocking recv that forwards at once; the delay lines (a thread
per direction that sends each unit at its departure time) exist only when an impairment shapes time.
"""
from __future__ import annotations

import bisect
import heapq
import math
import random
import re
import selectors
import socket
import threading
import time
from dataclasses import asdict, dataclass, fields

from common.errors import InputError

KINDS = ("tcp", "udp")
SAMPLE_INTERVAL_S = 0.1
RECV_BYTES = 65536
QUEUE_BYTES = 4 * 2 ** 20      # default bound on what one direction may hold in the relay
REORDER_HOLD_S = 0.05          # a datagram held back for reordering waits at most this long for a successor
TCP_PIECE = 1448               # a rate-capped stream is paced in pieces of one Ethernet segment's TCP payload
CONNECT_TIMEOUT_S = 2.0


class LinkSpecError(InputError):
    """A malformed impairment spec, or one that does not fit the link (loss on a TCP stream)."""


# ------------------------------------------------------------------------------------------------ the spec

@dataclass(frozen=True)
class Impairment:
    """What the link does to each unit (a UDP datagram, a piece of a TCP stream); the default does nothing."""

    delay_s: float = 0.0
    jitter_s: float = 0.0          # uniform: +-jitter; normal: standard deviation
    dist: str = "uniform"
    loss: float = 0.0              # probabilities, UDP only
    dup: float = 0.0
    reorder: float = 0.0
    rate_Bps: float = 0.0          # bytes per second, 0: no cap
    burst_bytes: int = 0           # token bucket depth: 0 paces every byte at the rate
    spike_period_s: float = 0.0
    spike_hold_s: float = 0.0
    spare: int = 0                 # the first N datagrams of each direction escape loss, dup and reorder
    fifo: bool = False             # UDP: jitter keeps the order (TCP always keeps it)
    queue_bytes: int = QUEUE_BYTES
    seed: int = 0

    @property
    def shapes_time(self) -> bool:
        """Whether units need a delay line (anything but loss and duplication)."""
        return bool(self.delay_s or self.jitter_s or self.rate_Bps or self.spike_period_s or self.reorder)

    @property
    def active(self) -> bool:
        return self.shapes_time or bool(self.loss or self.dup)

    def check_link(self, kind: str) -> None:
        """LinkSpecError when the impairment cannot apply to this kind of link."""
        if kind == "tcp":
            datagram_only = [k for k, v in (("loss", self.loss), ("dup", self.dup), ("reorder", self.reorder)) if v]
            if datagram_only:
                raise LinkSpecError(f"{', '.join(datagram_only)} {'applies' if len(datagram_only) == 1 else 'apply'} "
                                    "to UDP datagrams only: a TCP stream "
                                    "delivers every byte in order (use delay, jitter, rate, spike)")

    def spec(self) -> str:
        """The canonical spec string (parse_impairment(imp.spec()) == imp); "" for no impairment."""
        default = Impairment()
        parts = []
        for key, (name, kind) in _KEYS.items():
            if key == "spike":
                if self.spike_period_s:
                    parts.append(f"spike={_fmt_s(self.spike_period_s)}/{_fmt_s(self.spike_hold_s)}")
                continue
            value = getattr(self, name)
            if value == getattr(default, name):
                continue
            parts.append(f"{key}={_FORMAT.get(kind, str)(value)}")
        return ",".join(parts)


# spec key -> (Impairment field, value kind)
_KEYS = {"delay": ("delay_s", "duration"), "jitter": ("jitter_s", "duration"), "dist": ("dist", "dist"),
         "loss": ("loss", "fraction"), "dup": ("dup", "fraction"), "reorder": ("reorder", "fraction"),
         "rate": ("rate_Bps", "rate"), "burst": ("burst_bytes", "size"), "spike": (None, "spike"),
         "spare": ("spare", "count"), "fifo": ("fifo", "flag"), "queue": ("queue_bytes", "size"),
         "seed": ("seed", "count")}
DISTRIBUTIONS = ("uniform", "normal")
_NUMBER = r"(\d+(?:\.\d*)?|\.\d+)"
_DURATION = re.compile(_NUMBER + r"(us|ms|s)")
_SIZE = re.compile(_NUMBER + r"([kMG]?)B")
_RATE = re.compile(_NUMBER + r"([kKMG]?)(bit|B)(?:/s|ps)?")
_PREFIX = {"": 1, "k": 1e3, "K": 1e3, "M": 1e6, "G": 1e9}


def _fmt_s(seconds: float) -> str:
    return f"{seconds * 1e3:.12g}ms"


_FORMAT = {"duration": _fmt_s, "fraction": lambda v: f"{v * 100:.12g}%", "rate": lambda v: f"{v:.12g}B",
           "size": lambda v: f"{v}B", "flag": lambda v: str(int(v))}


def _duration(key: str, text: str) -> float:
    m = _DURATION.fullmatch(text)
    if not m:
        raise LinkSpecError(f"{key}={text}: expected a duration with its unit, e.g. 20ms, 1.5s or 500us")
    return float(m.group(1)) * {"us": 1e-6, "ms": 1e-3, "s": 1.0}[m.group(2)]


def _fraction(key: str, text: str) -> float:
    try:
        value = float(text[:-1]) / 100 if text.endswith("%") else float(text)
    except ValueError:
        raise LinkSpecError(f"{key}={text}: expected a probability, e.g. 1% or 0.01") from None
    if not 0.0 <= value <= 1.0:
        raise LinkSpecError(f"{key}={text}: a probability lies between 0 and 100 %")
    return value


def _rate(key: str, text: str) -> float:
    m = _RATE.fullmatch(text)
    if not m:
        raise LinkSpecError(f"{key}={text}: expected a rate with its unit, e.g. 64kbit, 2Mbit or 8kB "
                            "(bit for bits, B for bytes, per second)")
    value = float(m.group(1)) * _PREFIX[m.group(2)] / (8.0 if m.group(3) == "bit" else 1.0)
    if value <= 0:
        raise LinkSpecError(f"{key}={text}: a rate cap must be above 0")
    return value


def _size(key: str, text: str) -> int:
    m = _SIZE.fullmatch(text)
    if not m:
        raise LinkSpecError(f"{key}={text}: expected a size in bytes, e.g. 1500B, 64kB or 1MB")
    return int(round(float(m.group(1)) * _PREFIX[m.group(2)]))


def _count(key: str, text: str) -> int:
    if not re.fullmatch(r"\d+", text):
        raise LinkSpecError(f"{key}={text}: expected a whole number >= 0")
    return int(text)


def parse_impairment(spec: str | None) -> Impairment:
    """An Impairment from "key=value,..." (keys: delay, jitter, dist, loss, dup, reorder, rate, burst, spike,
    spare, fifo, queue, seed); "", "none" or None: no impairment. LinkSpecError says what is wrong."""
    if spec is None or spec.strip() in ("", "none"):
        return Impairment()
    values: dict = {}
    seen = set()
    for item in spec.split(","):
        item = item.strip()
        key, sep, text = item.partition("=")
        key, text = key.strip(), text.strip()
        if not sep or not key or not text:
            raise LinkSpecError(f"{item!r} in impairment {spec!r}: expected key=value, e.g. delay=20ms")
        if key not in _KEYS:
            raise LinkSpecError(f"unknown impairment {key!r} in {spec!r}: known are {', '.join(_KEYS)}")
        if key in seen:
            raise LinkSpecError(f"{key} given twice in {spec!r}")
        seen.add(key)
        name, kind = _KEYS[key]
        if kind == "spike":
            period, slash, hold = text.partition("/")
            if not slash:
                raise LinkSpecError(f"spike={text}: expected PERIOD/HOLD, e.g. spike=2s/300ms")
            values["spike_period_s"], values["spike_hold_s"] = _duration(key, period), _duration(key, hold)
            if not 0 < values["spike_hold_s"] < values["spike_period_s"]:
                raise LinkSpecError(f"spike={text}: the hold must be above 0 and shorter than the period")
        elif kind == "dist":
            if text not in DISTRIBUTIONS:
                raise LinkSpecError(f"dist={text}: expected one of {', '.join(DISTRIBUTIONS)}")
            values[name] = text
        elif kind == "flag":
            if text not in ("0", "1"):
                raise LinkSpecError(f"{key}={text}: expected 0 or 1")
            values[name] = text == "1"
        else:
            values[name] = {"duration": _duration, "fraction": _fraction, "rate": _rate, "size": _size,
                            "count": _count}[kind](key, text)
    if values.get("queue_bytes", 1) <= 0:
        raise LinkSpecError("queue must hold at least one byte")
    return Impairment(**values)


# ---------------------------------------------------------------------------------------------- the counts

@dataclass(frozen=True)
class DirectionCounts:
    """One direction of the link. `bytes`/`units` are what its sender put on the link (payload bytes; UDP
    datagrams, TCP reads), `delivered_*` what left the relay towards the receiver."""

    bytes: int = 0
    units: int = 0
    delivered_bytes: int = 0
    delivered_units: int = 0
    dropped: int = 0               # datagrams lost (the loss draw or a full queue)
    duplicated: int = 0
    reordered: int = 0             # datagrams that left after their successor

    @property
    def datagrams(self) -> int:
        return self.units


@dataclass(frozen=True)
class LinkCounts:
    """The relay's counts at one moment. Times are seconds since the relay started (`LinkRelay.now()`);
    `series` holds (time, up bytes, down bytes) cumulative samples."""

    kind: str
    up: DirectionCounts            # client (the side that connects to the relay) -> target
    down: DirectionCounts
    connections: int               # TCP connections accepted, UDP client flows
    first_byte_s: float | None
    elapsed_s: float
    series: tuple = ()
    started_unix: float = 0.0      # time.time() when the relay started: its times + this = Unix seconds

    @property
    def total_bytes(self) -> int:
        return self.up.bytes + self.down.bytes

    def to_dict(self) -> dict:
        d = asdict(self)
        d["series"] = [list(s) for s in self.series]
        d["total_bytes"] = self.total_bytes
        return d


class _Tally:
    """Mutable counters of one direction, updated by the relay's threads under one lock."""

    def __init__(self, lock: threading.Lock):
        self._lock = lock
        self.v = {f.name: 0 for f in fields(DirectionCounts)}

    def add(self, **inc) -> None:
        with self._lock:
            for k, n in inc.items():
                self.v[k] += n


# ------------------------------------------------------------------------------------ one direction's fate

class _Shaper:
    """When each unit of one direction leaves, and (datagrams) whether it is lost, duplicated or held back.
    Its own seeded generator; every unit draws the same numbers in the same order whatever befalls it."""

    def __init__(self, imp: Impairment, t0: float, fifo: bool, seed_key: str):
        self.imp = imp
        self.t0 = t0
        self.fifo = fifo
        self.rng = random.Random(f"{imp.seed}/{seed_key}")    # a str seed: the same stream on every run
        self._tat = 0.0               # token bucket (GCRA): the theoretical time the backlog is sent
        self._tau = imp.burst_bytes / imp.rate_Bps if imp.rate_Bps else 0.0
        self.last = 0.0               # the latest departure so far (FIFO)
        self.seen = 0

    def departure(self, now: float, size: int) -> float:
        imp = self.imp
        t = now
        if imp.rate_Bps:
            self._tat = max(self._tat, now) + size / imp.rate_Bps
            t = max(now, self._tat - self._tau)
        if imp.jitter_s:
            j = (self.rng.uniform(-imp.jitter_s, imp.jitter_s) if imp.dist == "uniform"
                 else self.rng.gauss(0.0, imp.jitter_s))
        else:
            j = 0.0
        t = max(t, t + imp.delay_s + j)            # delay and jitter never send a unit before it came
        if imp.spike_period_s:
            phase = t - self.t0
            k = math.floor(phase / imp.spike_period_s)
            if k >= 1 and phase - k * imp.spike_period_s < imp.spike_hold_s:
                t = self.t0 + k * imp.spike_period_s + imp.spike_hold_s
        if self.fifo:
            t = max(t, self.last)
        self.last = max(self.last, t)
        return t

    def fate(self) -> tuple[bool, bool, bool]:
        """(lost, duplicated, reordered) for the next datagram."""
        imp = self.imp
        u_loss, u_dup, u_reorder = self.rng.random(), self.rng.random(), self.rng.random()
        self.seen += 1
        if self.seen <= imp.spare:
            return False, False, False
        return u_loss < imp.loss, u_dup < imp.dup, u_reorder < imp.reorder


class _DelayLine:
    """Units waiting for their departure time; one thread sends each when it is due, through `send(item)`
    (item None marks the end of a TCP stream: `send(None)` half-closes, and the thread ends)."""

    def __init__(self, send, tally: _Tally, limit_bytes: int, name: str):
        self._send = send
        self._tally = tally
        self._limit = limit_bytes
        self._heap: list = []
        self._seq = 0
        self._held = None             # (due, size, item, deadline): a datagram waiting to be overtaken
        self._queued = 0
        self._closed = False
        self._cv = threading.Condition()
        self.thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.thread.start()

    def _push(self, due: float, size: int, item, reordered: bool = False) -> None:
        self._seq += 1
        heapq.heappush(self._heap, (due, self._seq, size, item, reordered))
        self._queued += size

    def put(self, due: float, size: int, item, *, hold: bool = False, block: bool = False) -> bool:
        """Queue `item` to leave at `due`; hold=True keeps it back until the next unit has been queued before
        it. A full line blocks the caller (block=True: TCP backpressure) or refuses the unit (False)."""
        with self._cv:
            if block:
                while self._queued + size > self._limit and self._queued and not self._closed:
                    self._cv.wait(0.1)
            elif self._queued + size > self._limit:
                return False
            if self._closed:
                return False
            if hold and self._held is None:
                self._held = (due, size, item, time.monotonic() + REORDER_HOLD_S)
                self._queued += size
            else:
                self._push(due, size, item)
                if self._held is not None:          # the held datagram leaves right after this one
                    h_due, h_size, h_item, _ = self._held
                    self._held = None
                    self._queued -= h_size
                    self._push(max(h_due, due), h_size, h_item, reordered=True)
            self._cv.notify_all()
            return True

    def stop(self) -> None:
        """Stop without waiting; what is still queued is dropped, a blocked put() returns False."""
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    def close(self) -> None:
        self.stop()
        self.thread.join()

    def _next(self):
        """The next due unit (due, seq, size, item, reordered), waiting for it; None once stopped."""
        with self._cv:
            while not self._closed:
                now = time.monotonic()
                if self._held is not None and now >= self._held[3]:    # nobody overtook it in time
                    h_due, h_size, h_item, _ = self._held
                    self._held = None
                    self._queued -= h_size
                    self._push(h_due, h_size, h_item)
                if self._heap and self._heap[0][0] <= now:
                    unit = heapq.heappop(self._heap)
                    self._queued -= unit[2]
                    self._cv.notify_all()
                    return unit
                wake = min(self._heap[0][0] if self._heap else math.inf,
                           self._held[3] if self._held is not None else math.inf)
                self._cv.wait(None if wake == math.inf else wake - now)
        return None

    def _run(self) -> None:
        while (unit := self._next()) is not None:
            _, _, size, item, reordered = unit
            try:
                self._send(item)
            except OSError:
                pass                              # the receiver went away: the link's owner cleans up
            if item is None:
                return
            self._tally.add(delivered_bytes=size, delivered_units=1, reordered=int(reordered))


# ------------------------------------------------------------------------------------------------ the relay

SHARED_MEMORY_KEY = "transport/shared_memory/enabled"


def without_shared_memory(config):
    """The zenoh.Config given, with Zenoh's shared memory off, for sessions whose bytes a relay must see: by
    default two peers on one host hand every message of 3 KB or more (transport_optimization's threshold,
    texture and key frames) over through shared memory and send the socket only a reference of ~25 bytes,
    which no link between two machines can do."""
    config.insert_json5(SHARED_MEMORY_KEY, "false")
    return config


def free_port(kind: str, host: str = "127.0.0.1") -> int:
    """A TCP or UDP port on `host` that was free a moment ago (bind to port 0 and release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM if kind == "tcp" else socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class LinkRelay:
    """The link between the side that connects (`endpoint`, e.g. the encoder) and the side that listens
    (`target_host:target_port`, e.g. the decoder). Starts at once; `with` closes it (no thread left, every
    socket closed). `impairment`: an Impairment, a spec string for parse_impairment, or None."""

    def __init__(self, kind: str, target_port: int, impairment: Impairment | str | None = None, *,
                 target_host: str = "127.0.0.1", listen_port: int = 0, listen_host: str = "127.0.0.1",
                 sample_interval: float = SAMPLE_INTERVAL_S):
        if kind not in KINDS:
            raise LinkSpecError(f"unknown link {kind!r}: expected tcp or udp")
        imp = impairment if isinstance(impairment, Impairment) else parse_impairment(impairment)
        imp.check_link(kind)
        self.kind, self.impairment = kind, imp
        self.target = (target_host, int(target_port))
        self._t0 = time.monotonic()
        self.started_unix = time.time()
        self._lock = threading.Lock()
        self._up, self._down = _Tally(self._lock), _Tally(self._lock)
        self._connections = 0
        self._first_byte: float | None = None
        self._series: list = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._wake_r, self._wake_w = socket.socketpair()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM if kind == "tcp" else socket.SOCK_DGRAM)
        try:
            if kind == "tcp":
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._sock.bind((listen_host, int(listen_port)))
            if kind == "tcp":
                self._sock.listen(16)
        except OSError as e:
            self._close_sockets()
            raise LinkSpecError(f"cannot listen on {kind}/{listen_host}:{listen_port}: {e.strerror or e}") from None
        self.port = self._sock.getsockname()[1]
        self.endpoint = f"{kind}/{listen_host}:{self.port}"
        self._conns: list[_TcpConnection] = []
        self._interval = sample_interval
        self._spawn(self._accept_loop if kind == "tcp" else self._udp_loop, f"relay-{kind}-{self.port}")
        self._spawn(self._sample_loop, f"relay-sample-{self.port}")

    # ---- the public side
    def now(self) -> float:
        """Seconds since the relay started: the clock of counts().series and rate_bps()."""
        return time.monotonic() - self._t0

    def counts(self) -> LinkCounts:
        with self._lock:
            up, down = DirectionCounts(**self._up.v), DirectionCounts(**self._down.v)
            series = tuple(self._series)
            first = None if self._first_byte is None else self._first_byte - self._t0
            connections = self._connections
        return LinkCounts(self.kind, up, down, connections, first, self.now(), series, self.started_unix)

    def rate_bps(self, t0: float, t1: float, direction: str = "both") -> float:
        """Bits per second on the link between t0 and t1 (relay seconds: now()), both directions or "up" or
        "down", from the cumulative series linearly interpolated between samples (exact totals: counts())."""
        if t1 <= t0:
            raise ValueError("rate_bps needs t1 > t0")
        c = self.counts()
        samples = [(0.0, 0, 0), *c.series, (c.elapsed_s, c.up.bytes, c.down.bytes)]
        times = [p[0] for p in samples]
        cols = {"both": (1, 2), "up": (1,), "down": (2,)}[direction]
        totals = [sum(p[i] for i in cols) for p in samples]

        def at(t: float) -> float:
            k = bisect.bisect_right(times, t)
            if k == 0:
                return 0.0
            if k == len(times):
                return float(totals[-1])
            ta, tb = times[k - 1], times[k]
            return totals[k - 1] + (totals[k] - totals[k - 1]) * (t - ta) / (tb - ta)

        return 8.0 * (at(t1) - at(t0)) / (t1 - t0)

    def wait_quiet(self, quiet_s: float = 0.1, timeout: float = 2.0) -> bool:
        """Wait until no byte has crossed for `quiet_s` (e.g. after a handshake); False after `timeout`."""
        end = time.monotonic() + timeout
        last, since = self.counts().total_bytes, time.monotonic()
        while time.monotonic() < end:
            time.sleep(min(quiet_s / 4, 0.02))
            now_total = self.counts().total_bytes
            if now_total != last:
                last, since = now_total, time.monotonic()
            elif time.monotonic() - since >= quiet_s:
                return True
        return False

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        for t in self._threads:          # the accept loop first: no connection comes after this
            t.join()
        with self._lock:
            conns = list(self._conns)
        for conn in conns:
            conn.abort()
        for conn in conns:
            conn.join()
        with self._lock:
            self._series.append((self.now(), self._up.v["bytes"], self._down.v["bytes"]))
        self._close_sockets()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ---- the threads
    def _spawn(self, target, name: str) -> None:
        t = threading.Thread(target=target, name=name, daemon=True)
        self._threads.append(t)
        t.start()

    def _close_sockets(self) -> None:
        for s in (self._sock, self._wake_r, self._wake_w):
            s.close()

    def _arrived(self, tally: _Tally, size: int) -> float:
        now = time.monotonic()
        if self._first_byte is None:
            with self._lock:
                if self._first_byte is None:
                    self._first_byte = now
        tally.add(bytes=size, units=1)
        return now

    def _sample_loop(self) -> None:
        while not self._stop.wait(self._interval):
            with self._lock:
                self._series.append((self.now(), self._up.v["bytes"], self._down.v["bytes"]))

    def _accept_loop(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self._sock, selectors.EVENT_READ)
        sel.register(self._wake_r, selectors.EVENT_READ)
        n = 0
        try:
            while not self._stop.is_set():
                for key, _ in sel.select():
                    if key.fileobj is not self._sock or self._stop.is_set():
                        continue
                    try:
                        client, _ = self._sock.accept()
                    except OSError:
                        continue
                    try:
                        upstream = socket.create_connection(self.target, timeout=CONNECT_TIMEOUT_S)
                    except OSError:
                        client.close()           # the target does not listen (yet): the client retries
                        continue
                    upstream.settimeout(None)
                    n += 1
                    conn = _TcpConnection(self, client, upstream, n)
                    with self._lock:
                        self._connections += 1
                        self._conns.append(conn)
                    conn.start()
        finally:
            sel.close()

    def _udp_loop(self) -> None:
        imp = self.impairment
        sel = selectors.DefaultSelector()
        sel.register(self._sock, selectors.EVENT_READ, "client")
        sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        flows: dict = {}                  # client address -> its upstream socket (a NAT's mapping)
        paths = {d: _DatagramPath(self, tally, imp, d) for d, tally in (("up", self._up), ("down", self._down))}
        try:
            while not self._stop.is_set():
                for key, _ in sel.select():
                    if key.data == "wake":
                        continue
                    try:
                        data, addr = key.fileobj.recvfrom(RECV_BYTES)
                    except OSError:               # e.g. ICMP port unreachable from a target not listening
                        continue
                    if key.data == "client":
                        up = flows.get(addr)
                        if up is None:
                            up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                            up.connect(self.target)
                            flows[addr] = up
                            sel.register(up, selectors.EVENT_READ, addr)
                            with self._lock:
                                self._connections += 1
                        paths["up"].carry(data, up, None)
                    else:                         # from the target, back to its client
                        paths["down"].carry(data, self._sock, key.data)
        finally:
            for path in paths.values():
                path.close()
            for up in flows.values():
                up.close()
            sel.close()


class _DatagramPath:
    """One direction of the UDP link: each datagram is counted, meets its fate (_Shaper) and leaves through
    `sock` (to `addr`, or the socket's connected peer when None), at once or from a delay line."""

    def __init__(self, relay: LinkRelay, tally: _Tally, imp: Impairment, name: str):
        self.relay, self.tally = relay, tally
        self.shaper = _Shaper(imp, relay._t0, imp.fifo, name) if imp.active else None
        self.line = (_DelayLine(self._send, tally, imp.queue_bytes, f"relay-{name}-{relay.port}")
                     if imp.shapes_time else None)

    @staticmethod
    def _send(item) -> None:
        data, sock, addr = item
        if addr is None:
            sock.send(data)
        else:
            sock.sendto(data, addr)

    def carry(self, data: bytes, sock: socket.socket, addr) -> None:
        now = self.relay._arrived(self.tally, len(data))
        item = (data, sock, addr)
        copies, hold, due = 1, False, now
        if self.shaper is not None:
            lost, dup, hold = self.shaper.fate()
            due = self.shaper.departure(now, len(data))
            if lost:
                self.tally.add(dropped=1)
                return
            if dup:
                copies = 2
                self.tally.add(duplicated=1)
        for i in range(copies):
            if self.line is not None:
                if not self.line.put(due, len(data), item, hold=hold and i == 0):
                    self.tally.add(dropped=1)         # the queue is full: a router drops the tail
                continue
            try:
                self._send(item)
            except OSError:
                return
            self.tally.add(delivered_bytes=len(data), delivered_units=1)

    def close(self) -> None:
        if self.line is not None:
            self.line.close()


class _TcpConnection:
    """One accepted connection and its upstream: a pump thread per direction (and a delay line each when
    the impairment shapes time). Ends when both directions have ended."""

    def __init__(self, relay: LinkRelay, client: socket.socket, upstream: socket.socket, n: int):
        self.relay = relay
        self.sockets = (client, upstream)
        for s in self.sockets:
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        imp = relay.impairment
        self._lock = threading.Lock()
        self._open = 2
        self._lines: dict = {}
        self._pumps: list[threading.Thread] = []
        self._plan = []
        for src, dst, tally, name in ((client, upstream, relay._up, "up"), (upstream, client, relay._down, "down")):
            shaper = _Shaper(imp, relay._t0, True, f"tcp{n}/{name}") if imp.shapes_time else None
            line = None
            if shaper is not None:
                line = _DelayLine(self._sender(dst), tally, imp.queue_bytes, f"relay-{name}-{relay.port}-{n}")
                self._lines[name] = line
            self._plan.append((src, dst, tally, shaper, line, f"relay-pump-{name}-{relay.port}-{n}"))

    @staticmethod
    def _sender(dst: socket.socket):
        def send(data):
            if data is None:
                dst.shutdown(socket.SHUT_WR)
            else:
                dst.sendall(data)
        return send

    def start(self) -> None:
        for src, dst, tally, shaper, line, name in self._plan:
            t = threading.Thread(target=self._pump, args=(src, dst, tally, shaper, line), name=name, daemon=True)
            self._pumps.append(t)
            t.start()

    def _pump(self, src, dst, tally: _Tally, shaper: _Shaper | None, line: _DelayLine | None) -> None:
        relay = self.relay
        piece = TCP_PIECE if relay.impairment.rate_Bps else RECV_BYTES
        clean_end = False
        try:
            while True:
                data = src.recv(RECV_BYTES)
                if not data:
                    clean_end = True
                    break
                now = relay._arrived(tally, len(data))
                if line is None:
                    dst.sendall(data)
                    tally.add(delivered_bytes=len(data), delivered_units=1)
                    continue
                for i in range(0, len(data), piece):
                    chunk = data[i:i + piece]
                    if not line.put(shaper.departure(now, len(chunk)), len(chunk), chunk, block=True):
                        raise OSError("relay closing")
        except OSError:
            pass
        if clean_end and not relay._stop.is_set():
            if line is None:
                try:
                    dst.shutdown(socket.SHUT_WR)
                except OSError:
                    pass
            else:
                line.put(max(time.monotonic(), shaper.last), 0, None, block=True)
                line.thread.join()
        else:
            self.abort()
        with self._lock:
            self._open -= 1
            last = self._open == 0
        if last:
            for line in self._lines.values():
                line.close()
            for s in self.sockets:
                s.close()

    def abort(self) -> None:
        """Break both directions now (a reset, or the relay closing)."""
        for line in self._lines.values():
            line.stop()
        for s in self.sockets:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def join(self) -> None:
        for t in self._pumps:
            t.join()
