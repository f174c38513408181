"""The codec comparison at the socket: each frame's packet one Zenoh put through a byte-counting LinkRelay, so
codecs and ours are compared by the bytes they put on the link (issue 14 item 6; transport, no paper section).

`PacketLink` is the videophone's own transport for the frames key: a publisher with protocol.session's
FRAMES_QOS (DROP, the default priority, reliable) and no per-put timestamp, in one Zenoh session that
connects through a demo.link_relay.LinkRelay (TCP by default) to a second session that listens and
subscribes; both with Zenoh's shared memory off (demo.link_relay.without_shared_memory: on one host it would
carry every packet of 3 KB or more past the socket). `send(packets)` publishes one put per packet and returns
the bytes the relay counted both ways (TCP payload: Zenoh's framing included, TCP/IP headers excluded); the
first packet (a codec's key frame) is counted alone. The setup (Zenoh's handshake and declarations, before the
first put) is counted apart.

The packets go out PACE_S apart, not at the clip's frame rate, so that the bench stays short; that is far
enough apart that Zenoh frames each put on its own, as at the frame rate, so the bytes per put do not depend on
the pace (checked in tests/demo/test_link_relay.py). What the window misses are the keep-alives an idle direction sends (Zenoh's
default: a lease of 10 s, a keep-alive every 2.5 s, 3 bytes on TCP): the receiver's, about 10 bit/s; `PacketLink`
reports the rate it saw over its lifetime (`keepalive_bps`).
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

from demo.link_relay import LinkRelay, free_port, without_shared_memory
from protocol.session import FRAMES_QOS, build_config, open_session

KEY = "bench/codecs/frames"
PACE_S = 0.01           # apart enough that Zenoh does not batch two puts (it does when a put finds the last queued)
MATCH_TIMEOUT_S = 5.0


@dataclass(frozen=True)
class SocketCost:
    """What one run of packets cost on the link (both directions, payload bytes of the sockets)."""

    packets: int
    received: int                  # how many the subscriber got (all, on a clean link)
    payload_bytes: int
    socket_bytes: int
    up_bytes: int
    down_bytes: int
    first_payload_bytes: int
    first_socket_bytes: int

    @property
    def framing_per_packet(self) -> float:
        """Bytes the link added per packet (Zenoh's framing, both ways)."""
        return (self.socket_bytes - self.payload_bytes) / self.packets if self.packets else math.nan


class PacketLink:
    """Publisher -> LinkRelay -> listening subscriber on KEY (see the module docstring). Use in a `with` block."""

    def __init__(self, kind: str = "tcp", impairment=None, key: str = KEY):
        target = free_port(kind)
        self._lock = threading.Lock()
        self._cv = threading.Condition(self._lock)
        self._got = 0
        self._got_bytes = 0
        self._closers = []
        try:
            self._listener = open_session(without_shared_memory(build_config(listen=[f"{kind}/127.0.0.1:{target}"])))
            self._closers.append(self._listener.close)
            sub = self._listener.declare_subscriber(key, self._on_sample)
            self._closers.append(sub.undeclare)
            self.relay = LinkRelay(kind, target, impairment)
            self._closers.append(self.relay.close)
            self._sender = open_session(without_shared_memory(build_config(connect=[self.relay.endpoint])))
            self._closers.append(self._sender.close)
            self._pub = self._sender.declare_publisher(key, **FRAMES_QOS)
            self._closers.append(self._pub.undeclare)
            end = time.monotonic() + MATCH_TIMEOUT_S
            while not self._pub.matching_status.matching:
                if time.monotonic() > end:
                    raise RuntimeError(f"no subscriber matched through {self.relay.endpoint} in {MATCH_TIMEOUT_S} s")
                time.sleep(0.005)
            self.relay.wait_quiet(0.1)
            self.setup = self.relay.counts()     # the handshake and declarations
        except BaseException:
            self.close()
            raise

    def _on_sample(self, sample) -> None:
        n = len(sample.payload)
        with self._cv:
            self._got += 1
            self._got_bytes += n
            self._cv.notify_all()

    def _wait_for(self, count: int, timeout: float) -> int:
        with self._cv:
            self._cv.wait_for(lambda: self._got >= count, timeout)
            return self._got

    def send(self, packets, pace_s: float = PACE_S, timeout: float = 10.0) -> SocketCost:
        """Publish each packet (bytes) as one put, the first alone; wait until the subscriber has them all (or
        `timeout`); the relay's counts over the window."""
        packets = [bytes(p) for p in packets]
        if not packets:
            raise ValueError("no packets to send")
        with self._cv:
            start = self._got
        c0 = self.relay.counts()
        self._pub.put(packets[0])
        self._wait_for(start + 1, timeout)
        c1 = self.relay.counts()
        for p in packets[1:]:
            time.sleep(pace_s)
            self._pub.put(p)
        got = self._wait_for(start + len(packets), timeout) - start
        c2 = self.relay.counts()
        return SocketCost(len(packets), got, sum(map(len, packets)), c2.total_bytes - c0.total_bytes,
                          c2.up.bytes - c0.up.bytes, c2.down.bytes - c0.down.bytes, len(packets[0]),
                          c1.total_bytes - c0.total_bytes)

    def keepalive_bps(self) -> dict:
        """The receiver's (down) bit/s since the setup: where only the publisher sends data, its keep-alives."""
        c = self.relay.counts()
        seconds = c.elapsed_s - self.setup.elapsed_s
        down = c.down.bytes - self.setup.down.bytes
        return {"down_bps": 8.0 * down / seconds if seconds > 0 else 0.0, "seconds": seconds}

    def close(self) -> None:
        while self._closers:
            try:
                self._closers.pop()()
            except Exception:       # zenoh raises on a second undeclare after its session closed
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---- the figures the codec bench reports ----------------------------------------------------------------
def socket_figures(cost: SocketCost, seconds: float, amortise_s: float) -> dict:
    """A rate point's socket figures: bit/s over the clip, and with the first packet (the key frame) spread
    over `amortise_s` like the bitstream's `bitrate_60s_bps`."""
    first = 8.0 * cost.first_socket_bytes
    total = 8.0 * cost.socket_bytes
    return {"socket_bytes": cost.socket_bytes, "socket_bps": total / seconds,
            "socket_60s_bps": (total - first) / seconds + first / amortise_s,
            "socket_key_frame_bytes": cost.first_socket_bytes, "socket_down_bytes": cost.down_bytes,
            "framing_bytes_per_packet": cost.framing_per_packet, "packets": cost.packets,
            "packets_received": cost.received}


def link_figures(link: PacketLink) -> dict:
    """The link's own figures for the bench: setup bytes both ways, the relay's connections, keep-alives."""
    s = link.setup
    return {"link": f"{link.relay.kind} link through demo.link_relay", "key": KEY,
            "qos": "protocol.session.FRAMES_QOS, no timestamp", "pace_s": PACE_S,
            "setup_up_bytes": s.up.bytes, "setup_down_bytes": s.down.bytes, "connections": s.connections,
            "keepalive": link.keepalive_bps()}


def ours_on_socket(frames, texture: bytes, seconds: float, amortise_s: float) -> dict:
    """Our coded parameters (one put per frame, bare like the codecs' packets: no message header, no stats)
    and the texture (one put) through a PacketLink: socket bit/s with the texture over `amortise_s`."""
    with PacketLink() as link:
        params = link.send(frames)
        tex = link.send([texture])
    return {"socket_bps": 8.0 * params.socket_bytes / seconds + 8.0 * tex.socket_bytes / amortise_s,
            "parameters_socket_bps": 8.0 * params.socket_bytes / seconds,
            "texture_socket_bytes": tex.socket_bytes, "framing_bytes_per_packet": params.framing_per_packet,
            "packets_received": params.received + tex.received, "packets": params.packets + tex.packets,
            "source": "measured here: the coded parameters of each frame as one put (no message header, no "
                      "stats, like the codecs' packets) + the texture as one put, through the relay"}
