"""A real network: two network namespaces joined by a veth pair with a 20 ms one-way delay (`tc netem` delay
and 1 % loss where the kernel has netem, else a delaying TCP relay in the decoder's namespace), the encoder in
one, the decoder in the other, directly or both as clients of a router (`python -m protocol.router`).

Needs root with `ip` and `tc`; skipped with the reason otherwise. Addresses (10.213.x.0/24) exist only on the
veth pair these tests create; the namespaces are deleted in a finally.
"""
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from child_process import ChildProcess
from common.param_file import ParamTrack
from common.params import GLOBAL_NAMES, PAPER_AUS
from common.projection import FaceShape

DELAY_MS = 20
LOSS_PCT = 1


def _sh(*cmd, check=True):
    return subprocess.run(list(cmd), capture_output=True, text=True, timeout=20, check=check)


def _why_not() -> str | None:
    """Why these tests cannot run here (cheap checks only: nothing is created at collection time)."""
    if os.name != "posix" or os.geteuid() != 0:
        return "needs root (network namespaces)"
    for tool in ("ip", "tc"):
        if shutil.which(tool) is None:
            return f"needs `{tool}`"
    return None


def _skip_without_netns() -> None:
    probe = f"mbvp{os.getpid()}p"
    r = _sh("ip", "netns", "add", probe, check=False)
    if r.returncode != 0:
        pytest.skip(f"cannot create a network namespace: {r.stderr.strip()}")
    _sh("ip", "netns", "del", probe, check=False)


def _netem_missing() -> str | None:
    """None when `tc qdisc ... netem` works here, else why not (e.g. a kernel without sch_netem)."""
    ns = f"mbvp{os.getpid()}q"
    try:
        _sh("ip", "netns", "add", ns)
        r = _sh("ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", "lo", "root", "netem", "delay", "1ms",
                check=False)
        return None if r.returncode == 0 else f"tc netem unavailable: {r.stderr.strip()}"
    finally:
        _sh("ip", "netns", "del", ns, check=False)


WHY_NOT = _why_not()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(WHY_NOT is not None, reason=str(WHY_NOT))]


class VethPair:
    """Namespaces `enc` and `dec` joined by a veth pair: 10.213.S.1 (enc) <-> 10.213.S.2 (dec), with
    netem delay/loss on both directions' egress when available."""

    def __init__(self, netem: bool):
        pid = os.getpid()
        self.enc, self.dec = f"mbvp{pid}e", f"mbvp{pid}d"
        subnet = 10 + pid % 240
        self.enc_ip, self.dec_ip = f"10.213.{subnet}.1", f"10.213.{subnet}.2"
        self.netem = netem
        a, b = f"mbv{pid}a"[:15], f"mbv{pid}b"[:15]
        try:
            _sh("ip", "netns", "add", self.enc)
            _sh("ip", "netns", "add", self.dec)
            _sh("ip", "link", "add", a, "netns", self.enc, "type", "veth", "peer", "name", b, "netns", self.dec)
            for ns, dev, ip in ((self.enc, a, self.enc_ip), (self.dec, b, self.dec_ip)):
                _sh("ip", "-n", ns, "addr", "add", f"{ip}/24", "dev", dev)
                _sh("ip", "-n", ns, "link", "set", dev, "up")
                _sh("ip", "-n", ns, "link", "set", "lo", "up")
                if netem:   # half the delay each way would hide asymmetry; the frames' direction gets it all
                    spec = ["delay", f"{DELAY_MS}ms", "loss", f"{LOSS_PCT}%"] if ns == self.enc else ["delay", "1ms"]
                    _sh("ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", dev, "root", "netem", *spec)
        except Exception:
            self.close()
            raise

    def close(self):
        for ns in (self.enc, self.dec):
            _sh("ip", "netns", "del", ns, check=False)


# Where the kernel has no netem, this relay (run in the decoder's namespace) gives the link its delay instead:
# every chunk read from one side is written to the other DELAY after it arrived (no loss: TCP would hide it).
RELAY = r'''
import asyncio, sys, time
listen_host, listen_port, to_host, to_port, delay = sys.argv[1], int(sys.argv[2]), sys.argv[3], int(sys.argv[4]), float(sys.argv[5]) / 1e3

async def pipe(reader, writer):
    q = asyncio.Queue()
    async def pump():
        while True:
            t, data = await q.get()
            if data is None:
                writer.close()
                return
            await asyncio.sleep(max(0.0, t + delay - time.monotonic()))
            writer.write(data)
            await writer.drain()
    task = asyncio.ensure_future(pump())
    while True:
        data = await reader.read(65536)
        q.put_nowait((time.monotonic(), data or None))
        if not data:
            break
    await task

async def serve(r, w):
    try:
        r2, w2 = await asyncio.open_connection(to_host, to_port)
    except OSError:
        w.close()
        return
    await asyncio.gather(pipe(r, w2), pipe(r2, w), return_exceptions=True)

async def main():
    server = await asyncio.start_server(serve, listen_host, listen_port)
    print("relay up", flush=True)
    async with server:
        await server.serve_forever()

asyncio.run(main())
'''


def in_namespace(ns, args, log: Path) -> ChildProcess:
    """`python ARGS` inside network namespace `ns`."""
    return ChildProcess(args, log, prefix=("ip", "netns", "exec", ns))


def make_track(path, n, fps=25.0, w=160, h=120):
    t = np.arange(n) / fps
    p = np.zeros((n, 12))
    p[:, 1] = 0.2 * np.sin(1.3 * t)
    p[:, 6] = 0.5 + 0.5 * np.sin(4 * t)
    shape = FaceShape(au_names=PAPER_AUS)
    v = np.array([shape.project(x, w, h) for x in p])
    ParamTrack(list(GLOBAL_NAMES + PAPER_AUS), p, [], np.zeros(0), v, (w, h), fps).save(path)


@pytest.mark.parametrize("topology", ["direct", "router"])
def test_frames_cross_a_real_link_with_the_latency_its_delay_implies(tmp_path, topology):
    _skip_without_netns()
    netem_missing = _netem_missing()
    n = 100
    make_track(tmp_path / "truth.npz", n)
    net = VethPair(netem=netem_missing is None)
    procs = []
    try:
        port, relay_port = 7447, 7448

        def relay(to_host):
            """The user-space delay (no netem): the frames' path goes through it; returns its endpoint."""
            if netem_missing is None:
                return f"tcp/{to_host}:{port}"
            r = in_namespace(net.dec, ["-c", RELAY, net.dec_ip, str(relay_port), to_host, str(port), str(DELAY_MS)],
                       tmp_path / "relay.log")
            procs.append(r)
            r.wait_for("relay up", 30)
            return f"tcp/{net.dec_ip}:{relay_port}"

        if topology == "direct":
            enc_z = ["--listen", f"tcp/{net.enc_ip}:{port}"]
            dec_z = ["--connect", relay(net.enc_ip)]
        else:
            router = in_namespace(net.dec, ["-m", "protocol.router", "--listen", f"tcp/{net.dec_ip}:{port}"],
                            tmp_path / "router.log")
            procs.append(router)
            router.wait_for("listening on", 30)
            enc_z = ["--mode", "client", "--connect", relay(net.dec_ip)]          # encoder -> (delay) -> router
            dec_z = ["--mode", "client", "--connect", f"tcp/{net.dec_ip}:{port}"]
        dec = in_namespace(net.dec, ["-m", "decoder", "--session", "net", *dec_z, "--exit-on-end", "--quiet",
                               "--report", str(tmp_path / "rep.json"), "--record", str(tmp_path / "dec.npz")],
                     tmp_path / "dec.log")
        procs.append(dec)
        if topology == "direct":
            time.sleep(0.5)
        enc = in_namespace(net.enc, ["-m", "encoder", "send", str(tmp_path / "truth.npz"), "--session", "net", *enc_z,
                               "--wait-for-decoder", "20", "--linger", "1.0", "--record", str(tmp_path / "sent.npz"),
                               "--zenoh-timestamps"],
                     tmp_path / "enc.log")
        procs.append(enc)
        assert enc.wait(90) == 0, enc.text()
        assert dec.wait(30) == 0, dec.text()
        rep = json.loads((tmp_path / "rep.json").read_text())
        # every frame arrives, in order, none counted lost (TCP repairs netem's losses)
        assert rep["frames_received"] == n and rep["frames_lost"] == 0, (rep, dec.text())
        s, d = np.load(tmp_path / "sent.npz"), np.load(tmp_path / "dec.npz")
        assert np.array_equal(s["params"], d["params"])
        # the one-way delay of the frames' direction shows in the transport time; retransmissions of lost
        # segments (netem) only add to the tail
        t = rep["transport_ms"]
        assert DELAY_MS <= t["p50"] < DELAY_MS + 15, t
        assert rep["latency_ms"]["p50"] >= DELAY_MS
        print(f"{topology}: delay by {'netem' if netem_missing is None else 'relay (' + netem_missing + ')'}; "
              f"transport {t}")
    finally:
        for p in procs:
            p.close()
        net.close()
