"""demo.link_relay on real sockets and real Zenoh sessions on 127.0.0.1: exact byte counts both ways (TCP and
UDP), Zenoh's framing per put through the relay, seeded loss / duplication / reordering, the rate cap, delay and
spikes (timings only as lower bounds or with wide margins), the spec parser's errors, the CLI, a clean stop."""
from __future__ import annotations

import json
import socket
import statistics
import subprocess
import sys
import threading
import time

import pytest

from common.errors import InputError
from demo.benchmarks.codec_transport import PacketLink
from demo.link_relay import (Impairment, LinkRelay, LinkSpecError, free_port, parse_impairment,
                             without_shared_memory)

ROOT = __file__.rsplit("/tests/", 1)[0]


def relay_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("relay-")]


@pytest.fixture(autouse=True)
def no_thread_left():
    yield
    assert relay_threads() == []


# ---- peers ---------------------------------------------------------------------------------------------
class TcpServer:
    """Accepts connections and serves each in a thread of its own with `handle(connection)`."""

    def __init__(self, handle):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(8)
        self.port = self.sock.getsockname()[1]
        self._handle = handle
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self):
        while True:
            try:
                c, _ = self.sock.accept()
            except OSError:
                return
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            threading.Thread(target=self._run, args=(c,), daemon=True).start()

    def _run(self, c):
        with c:
            self._handle(c)

    def close(self):
        self.sock.close()


def answering(reply, received: list):
    """A handler: read until the client half-closes, keep what came in `received`, send `reply(data)`."""
    def handle(c):
        data = b""
        while chunk := c.recv(65536):
            data += chunk
        received.append(data)
        c.sendall(reply(data))
    return handle


def echo_back(c):
    """A handler: every read straight back, for round-trip times."""
    while chunk := c.recv(65536):
        c.sendall(chunk)


def exchange(port: int, payload: bytes) -> bytes:
    """Send payload on a new connection, half-close, read the answer until the server closes."""
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(payload)
        s.shutdown(socket.SHUT_WR)
        answer = b""
        while chunk := s.recv(65536):
            answer += chunk
    return answer


def round_trips(port: int, n: int, size: int = 64) -> list[float]:
    """Seconds per echo round trip of `size` bytes, n times, on one connection."""
    out = []
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        for _ in range(n):
            t = time.perf_counter()
            s.sendall(b"r" * size)
            got = 0
            while got < size:
                got += len(s.recv(65536))
            out.append(time.perf_counter() - t)
    return out


def udp_socket(timeout: float = 2.0) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(timeout)
    return s


def wait_until(predicate, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.002)
    return predicate()


def udp_sequence(spec: str, n: int = 2000, batch: int = 20) -> tuple[list[int], LinkRelay]:
    """Send datagrams 0..n-1 (5 ASCII digits each) through a UDP relay with `spec` to a sink; returns the
    sequence numbers in arrival order and the (closed) relay. Batches wait until the relay has dealt with
    every datagram, so neither socket buffer can overflow."""
    sink = udp_socket(0.5)
    arrived: list[int] = []
    stop = threading.Event()

    def drain():
        while not stop.is_set():
            try:
                arrived.append(int(sink.recv(64)))
            except socket.timeout:
                continue
            except OSError:
                return

    reader = threading.Thread(target=drain, daemon=True)
    reader.start()
    client = udp_socket()
    with LinkRelay("udp", sink.getsockname()[1], spec) as relay:
        client.connect(("127.0.0.1", relay.port))
        for start in range(0, n, batch):
            for i in range(start, min(n, start + batch)):
                client.send(b"%05d" % i)
            sent = min(n, start + batch)
            assert wait_until(lambda: relay.counts().up.units == sent and
                              len(arrived) == sent - relay.counts().up.dropped + relay.counts().up.duplicated)
    stop.set()
    reader.join()
    client.close()
    sink.close()
    return arrived, relay


# ---- the spec ------------------------------------------------------------------------------------------
def test_spec_parses_every_key_and_round_trips():
    imp = parse_impairment("delay=20ms,jitter=5ms,dist=normal,loss=1%,dup=0.5%,reorder=0.01,rate=64kbit,"
                           "burst=1500B,spike=2s/300ms,spare=60,fifo=1,queue=64kB,seed=7")
    assert imp == Impairment(delay_s=0.02, jitter_s=0.005, dist="normal", loss=0.01, dup=0.005, reorder=0.01,
                             rate_Bps=8000.0, burst_bytes=1500, spike_period_s=2.0, spike_hold_s=0.3, spare=60,
                             fifo=True, queue_bytes=64000, seed=7)
    assert parse_impairment(imp.spec()) == imp
    assert parse_impairment("rate=2Mbit").rate_Bps == 250_000 and parse_impairment("rate=8kB/s").rate_Bps == 8000
    assert parse_impairment("delay=500us").delay_s == pytest.approx(0.0005)
    for empty in (None, "", " none "):
        assert parse_impairment(empty) == Impairment() and not parse_impairment(empty).active
    assert Impairment().spec() == ""


@pytest.mark.parametrize("spec, words", [
    ("delay=20", "unit"), ("delay=fast", "duration"), ("loss=120%", "between 0 and 100"), ("loss=x", "probability"),
    ("speed=1ms", "unknown impairment"), ("delay=1ms,delay=2ms", "twice"), ("delay", "key=value"),
    ("delay=1ms,,loss=1%", "key=value"), ("spike=2s", "PERIOD/HOLD"), ("spike=1s/2s", "shorter than the period"),
    ("dist=cauchy", "uniform, normal"), ("rate=64k", "unit"), ("rate=64kb", "unit"), ("rate=0kbit", "above 0"),
    ("fifo=yes", "0 or 1"), ("seed=-1", "whole number"), ("queue=0B", "at least one byte"), ("burst=1500", "size"),
])
def test_bad_specs_raise_link_spec_errors(spec, words):
    with pytest.raises(LinkSpecError, match=words) as info:
        parse_impairment(spec)
    assert isinstance(info.value, InputError) and "\n" not in str(info.value)


def test_datagram_impairments_are_refused_on_tcp():
    for spec in ("loss=1%", "dup=1%", "reorder=1%"):
        with pytest.raises(LinkSpecError, match="UDP datagrams only"):
            LinkRelay("tcp", 9, spec)
    with pytest.raises(LinkSpecError, match="tcp or udp"):
        LinkRelay("sctp", 9)


# ---- exact counts --------------------------------------------------------------------------------------
def test_tcp_counts_every_payload_byte_both_ways():
    received = []
    server = TcpServer(answering(lambda data: b"A" * (len(data) // 3), received))
    try:
        with LinkRelay("tcp", server.port) as relay:
            assert relay.endpoint == f"tcp/127.0.0.1:{relay.port}"
            assert exchange(relay.port, b"x" * 100_000) == b"A" * 33_333
            assert exchange(relay.port, bytes(range(256)) * 10) == b"A" * 853
            assert wait_until(lambda: relay.counts().down.delivered_bytes == 33_333 + 853)
            c = relay.counts()
        assert received == [b"x" * 100_000, bytes(range(256)) * 10]
        assert (c.up.bytes, c.down.bytes, c.connections) == (102_560, 34_186, 2)
        assert (c.up.delivered_bytes, c.down.delivered_bytes) == (c.up.bytes, c.down.bytes)
        assert c.total_bytes == 136_746 and c.kind == "tcp"
        assert 0 <= c.first_byte_s <= c.elapsed_s
    finally:
        server.close()


def test_udp_counts_datagrams_and_tracks_each_client_like_a_nat():
    target = udp_socket()
    clients = [udp_socket(), udp_socket()]
    with LinkRelay("udp", target.getsockname()[1]) as relay:
        sizes = (1, 100, 1400, 7)
        for k, size in enumerate(sizes):
            client = clients[k % 2]
            client.sendto(bytes([k]) * size, ("127.0.0.1", relay.port))
            data, addr = target.recvfrom(65536)
            assert data == bytes([k]) * size
            target.sendto(b"re:" + bytes([k]) * (size // 2), addr)     # to the relay's upstream socket of it
            assert client.recvfrom(65536) == (b"re:" + bytes([k]) * (size // 2), ("127.0.0.1", relay.port))
        c = relay.counts()
    assert (c.up.bytes, c.up.datagrams) == (sum(sizes), 4)
    assert (c.down.bytes, c.down.datagrams) == (sum(3 + s // 2 for s in sizes), 4)
    assert c.connections == 2 and c.up.dropped == c.down.dropped == 0
    for s in [target, *clients]:
        s.close()


def test_rate_over_a_window_agrees_with_the_totals():
    server = TcpServer(answering(lambda data: b"", []))
    try:
        with LinkRelay("tcp", server.port, sample_interval=0.02) as relay:
            for _ in range(5):
                exchange(relay.port, b"y" * 10_000)
                time.sleep(0.03)
            c = relay.counts()
            assert len(c.series) >= 3
            assert [s[0] for s in c.series] == sorted(s[0] for s in c.series)
            assert relay.rate_bps(0.0, c.elapsed_s) * c.elapsed_s / 8 == pytest.approx(50_000, abs=1)
            assert relay.rate_bps(0.0, c.elapsed_s, "down") == 0
            with pytest.raises(ValueError):
                relay.rate_bps(1.0, 1.0)
    finally:
        server.close()


# ---- Zenoh through the relay ---------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["tcp", "udp"])
def test_zenoh_puts_all_arrive_and_cost_their_framing(kind, record_property):
    """A publisher (FRAMES_QOS, no timestamp) connecting through the relay to a listening subscriber: every
    put arrives, the relay sees more than the payloads, by Zenoh's framing (reported per put)."""
    with PacketLink(kind) as link:
        setup = link.setup
        assert setup.connections == 1 and setup.up.bytes > 0 and setup.down.bytes > 0
        six = link.send([b"abcdef"] * 50)
        mixed = link.send([bytes([i]) * (1 + 37 * i) for i in range(40)])   # 1..1444 B: one datagram each on UDP
        slow = link.send([b"abcdef"] * 25, pace_s=0.04)                      # 25 fps instead of 10 ms apart
        c = link.relay.counts()
    for cost in (six, mixed, slow):
        assert cost.received == cost.packets
        assert cost.socket_bytes > cost.payload_bytes
        assert 5 <= cost.framing_per_packet <= 60, cost
    # 8-bit transport sequence numbers (protocol.session.SN_RESOLUTION): a 6-byte put costs 8 bytes of framing
    # on TCP, 6 on UDP (Zenoh's default 32 bits: 11 and 9); batching on a loaded machine only lowers it
    assert six.framing_per_packet <= {"tcp": 9.0, "udp": 7.0}[kind], six
    # the pace hardly changes the bytes per put: at 10 ms a loaded machine may let Zenoh batch a put or two
    assert slow.framing_per_packet - 1.0 <= six.framing_per_packet <= slow.framing_per_packet
    if kind == "udp":
        assert c.up.datagrams - setup.up.datagrams >= 50 + 40 + 25
    record_property(f"zenoh_{kind}_framing_per_6B_put", six.framing_per_packet)
    record_property(f"zenoh_{kind}_setup_bytes", setup.total_bytes)
    print(f"\nZenoh over {kind} through the relay: {six.framing_per_packet:.1f} B of framing per 6-byte put "
          f"(both ways), {mixed.framing_per_packet:.2f} B per put of 1-1444 B; setup {setup.up.bytes} B up + "
          f"{setup.down.bytes} B down")


def test_large_payloads_cross_the_socket_with_shared_memory_off():
    """Payloads over Zenoh's 3 KB shared-memory threshold, again and again: each costs at least itself on the
    socket (with shared memory on, the repeats would pass as ~25-byte references)."""
    with PacketLink("tcp") as link:
        costs = [link.send([bytes(5000)]) for _ in range(4)]
    assert all(c.received == 1 and 5000 < c.socket_bytes < 5000 + 60 for c in costs)


def test_without_shared_memory_sets_the_key():
    import zenoh
    config = without_shared_memory(zenoh.Config())
    assert json.loads(config.get_json("transport/shared_memory/enabled")) is False


# ---- impairments ---------------------------------------------------------------------------------------
def test_udp_loss_drops_about_the_asked_share_and_the_same_ones_for_a_seed():
    arrived, relay = udp_sequence("loss=10%,seed=3")
    c = relay.counts().up
    assert c.units == 2000 and len(arrived) == 2000 - c.dropped
    assert 140 <= c.dropped <= 260                       # 10 % of 2000, +- 4.5 sigma
    again, _ = udp_sequence("loss=10%,seed=3")
    other, _ = udp_sequence("loss=10%,seed=4")
    assert again == arrived and other != arrived
    assert arrived == sorted(arrived)                     # loss alone never reorders


def test_udp_loss_spares_the_first_datagrams():
    arrived, relay = udp_sequence("loss=50%,spare=100,seed=1", n=400)
    assert list(range(100)) == arrived[:100]
    assert 100 <= relay.counts().up.dropped <= 200       # half of the 300 after them, +- 5.8 sigma


def test_udp_duplication_and_reordering():
    arrived, relay = udp_sequence("dup=10%,seed=5", n=1000)
    c = relay.counts().up
    assert 50 <= c.duplicated <= 150 and len(arrived) == 1000 + c.duplicated
    assert sorted(set(arrived)) == list(range(1000))
    arrived, relay = udp_sequence("reorder=10%,seed=5", n=1000)
    c = relay.counts().up
    inversions = sum(a > b for a, b in zip(arrived, arrived[1:]))
    assert sorted(arrived) == list(range(1000)) and 50 <= c.reordered <= 150
    assert inversions == c.reordered                      # each held datagram leaves right after its successor


def test_rate_cap_bounds_throughput_on_tcp_and_udp():
    cap = 50_000                                          # bytes/s (400 kbit/s)
    server = TcpServer(answering(lambda data: b"", []))
    try:
        with LinkRelay("tcp", server.port, "rate=400kbit") as relay:
            t = time.perf_counter()
            exchange(relay.port, b"z" * 60_000)
            tcp_s = time.perf_counter() - t
    finally:
        server.close()
    assert 0.95 * 60_000 / cap <= tcp_s < 20
    sink = udp_socket()
    with LinkRelay("udp", sink.getsockname()[1], "rate=400kbit") as relay:
        client = udp_socket()
        for _ in range(60):
            client.sendto(bytes(1000), ("127.0.0.1", relay.port))
        times = []
        for _ in range(60):
            sink.recv(2000)
            times.append(time.perf_counter())
        client.close()
    sink.close()
    assert 0.95 * 59 * 1000 / cap <= times[-1] - times[0] < 20


def test_delay_adds_at_least_the_asked_delay_each_way():
    echo = TcpServer(echo_back)
    try:
        with LinkRelay("tcp", echo.port, "delay=30ms") as relay:
            tcp = round_trips(relay.port, 10)
        with LinkRelay("tcp", echo.port, "delay=20ms,jitter=10ms,seed=2") as relay:
            jittered = round_trips(relay.port, 20)
    finally:
        echo.close()
    assert min(tcp) >= 0.060 and statistics.median(tcp) < 1.0
    assert min(jittered) >= 0.020 and max(jittered) < 2.0
    target = udp_socket()
    with LinkRelay("udp", target.getsockname()[1], "delay=25ms") as relay:
        client = udp_socket()
        t = time.perf_counter()
        client.sendto(b"ping", ("127.0.0.1", relay.port))
        data, addr = target.recvfrom(64)
        one_way = time.perf_counter() - t
        target.sendto(b"pong", addr)
        assert client.recv(64) == b"pong"
        rtt = time.perf_counter() - t
        client.close()
    target.close()
    assert one_way >= 0.025 and rtt >= 0.050 and rtt < 2.0


def test_tcp_spike_holds_the_stream_and_keeps_its_order():
    """A byte every 10 ms through spike=0.4s/150ms: the receiver sees a gap of about the hold, and every byte
    in order."""
    received, times = [], []
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def receive():
        c, _ = srv.accept()
        with c:
            while chunk := c.recv(64):
                now = time.perf_counter()
                received.extend(chunk)
                times.extend([now] * len(chunk))

    reader = threading.Thread(target=receive)
    reader.start()
    with LinkRelay("tcp", srv.getsockname()[1], "spike=400ms/150ms,delay=5ms,jitter=4ms,seed=1") as relay:
        with socket.create_connection(("127.0.0.1", relay.port)) as s:
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            for i in range(60):
                s.send(bytes([i]))
                time.sleep(0.01)
        reader.join(10)
    srv.close()
    assert received == list(range(60))
    assert max(b - a for a, b in zip(times, times[1:])) >= 0.14


def test_unimpaired_relay_adds_well_under_a_millisecond():
    echo = TcpServer(echo_back)
    try:
        direct = statistics.median(round_trips(echo.port, 300))
        with LinkRelay("tcp", echo.port) as relay:
            relayed = statistics.median(round_trips(relay.port, 300))
    finally:
        echo.close()
    added = relayed - direct                             # two passes through the relay
    print(f"\nrelay adds {1e3 * added / 2:.3f} ms per direction (median RTT {1e3 * direct:.3f} -> "
          f"{1e3 * relayed:.3f} ms)")
    assert added < 0.002


def test_close_leaves_no_thread_and_frees_the_ports():
    echo = TcpServer(echo_back)
    relays = [LinkRelay("tcp", echo.port), LinkRelay("tcp", echo.port, "delay=5ms,rate=1Mbit"),
              LinkRelay("udp", free_port("udp")), LinkRelay("udp", free_port("udp"), "delay=5ms,loss=1%")]
    conns = [socket.create_connection(("127.0.0.1", r.port)) for r in relays[:2]]   # left open on purpose
    for s in conns:
        s.sendall(b"hello")
    time.sleep(0.05)
    assert relay_threads()
    for r in relays:
        r.close()
        r.close()                                          # twice is harmless
    assert relay_threads() == []
    for r in relays:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM if r.kind == "tcp" else socket.SOCK_DGRAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("127.0.0.1", r.port))
    for s in conns:
        assert s.recv(64) in (b"", b"hello")              # the relay closed its side
        s.close()
    echo.close()


# ---- the CLI -------------------------------------------------------------------------------------------
def run_cli(*args, timeout=30):
    return subprocess.run([sys.executable, "-m", "demo", "relay", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.parametrize("args, words", [
    (["--target", "tcp/127.0.0.1:9", "--impair", "loss=1%"], "UDP datagrams only"),
    (["--target", "tcp/127.0.0.1:9", "--impair", "delay=20"], "unit"),
    (["--target", "tcp://127.0.0.1:9"], "tcp/HOST:PORT"),
    (["--target", "udp/127.0.0.1:9", "--stats", "/no/such/folder/s.json"], "no such folder"),
])
def test_cli_bad_input_is_one_line_and_exit_2(args, words):
    done = run_cli("--listen-port", "0", *args)
    assert done.returncode == 2
    assert words in done.stderr and len(done.stderr.strip().splitlines()) == 1 and "Traceback" not in done.stderr


def test_cli_relays_counts_and_writes_stats(tmp_path):
    server = TcpServer(answering(lambda data: data[::-1], []))
    port = free_port("tcp")
    stats = tmp_path / "relay.json"
    proc = subprocess.Popen([sys.executable, "-m", "demo", "relay", "--listen-port", str(port), "--target",
                             f"tcp/127.0.0.1:{server.port}", "--impair", "delay=2ms", "--stats", str(stats)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().startswith(f"relay: tcp/127.0.0.1:{port} -> tcp/127.0.0.1:{server.port}")
        assert exchange(port, b"0123456789" * 100) == (b"0123456789" * 100)[::-1]
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=20)
        server.close()
    assert proc.returncode == 0, err
    doc = json.loads(stats.read_text())
    assert (doc["up"]["bytes"], doc["down"]["bytes"], doc["connections"]) == (1000, 1000, 1)
    assert doc["impairment"] == "delay=2ms" and doc["total_bytes"] == 2000
    assert "up 1000 B" in out
