"""`python -m demo relay`: the byte-counting, optionally impairing link (demo.link_relay) between an encoder
and a decoder on this machine, as a program (transport tooling, no paper section).

The decoder listens on the target (e.g. `--listen tcp/127.0.0.1:7447`), the encoder connects to the relay
(`--connect tcp/127.0.0.1:LISTEN_PORT`); Ctrl-C (or SIGTERM, or --seconds) stops it. --stats FILE gets the
counts as JSON every second and at the end. Both ends need Zenoh's shared memory off for the relay to see
every byte (demo.link_relay.without_shared_memory).
"""
from __future__ import annotations

import json
import os
import re
import signal
import sys
import threading
import time

from common.cli import ArgumentParser, run, stop_on_signals
from demo.link_relay import LinkRelay, LinkSpecError, parse_impairment

PROG = "python -m demo relay"
STATS_EVERY_S = 1.0
_TARGET = re.compile(r"(tcp|udp)/([^:/\s]+):(\d{1,5})")


def parse_target(text: str) -> tuple[str, str, int]:
    """("tcp" | "udp", host, port) from `tcp/HOST:PORT` or `udp/HOST:PORT`; LinkSpecError otherwise."""
    m = _TARGET.fullmatch(text.strip())
    if not m or not 0 < int(m.group(3)) < 65536:
        raise LinkSpecError(f"bad --target {text!r}: expected tcp/HOST:PORT or udp/HOST:PORT, e.g. tcp/127.0.0.1:7447")
    return m.group(1), m.group(2), int(m.group(3))


def _parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description="Relay one Zenoh link (TCP or UDP) between the side that connects "
                       "and the side that listens, counting the payload bytes each way and impairing them if asked. "
                       "Example: the decoder listens on tcp/127.0.0.1:7447; `python -m demo relay --listen-port 7448 "
                       "--target tcp/127.0.0.1:7447 --impair delay=20ms,jitter=5ms`; the encoder connects to "
                       "tcp/127.0.0.1:7448. Two Zenoh peers on one host pass messages of 3 KB or more (a texture) "
                       "through shared memory, past any relay: to count them, give both ends a --zenoh-config "
                       "with transport: { shared_memory: { enabled: false } }.")
    p.add_argument("--listen-port", type=int, required=True, metavar="P",
                   help="the port the relay listens on (0: any free port, printed at start)")
    p.add_argument("--listen-host", default="127.0.0.1", metavar="HOST",
                   help="address to listen on (default 127.0.0.1)")
    p.add_argument("--target", required=True, metavar="EP",
                   help="where the listening side is: tcp/HOST:PORT or udp/HOST:PORT")
    p.add_argument("--impair", default=None, metavar="SPEC",
                   help="e.g. delay=20ms,jitter=5ms,dist=normal,loss=1%%,dup=0.5%%,reorder=1%%,rate=64kbit,burst=1500B,"
                        "spike=2s/300ms,spare=60,fifo=1,queue=64kB,seed=1 (loss, dup, reorder: UDP only; a TCP "
                        "stream always keeps its order)")
    p.add_argument("--stats", default=None, metavar="FILE", help="write the counts as JSON every second and at the end")
    p.add_argument("--seconds", type=float, default=None, metavar="S", help="stop after S seconds (default: at Ctrl-C)")
    return p


def write_stats(path: str, relay: LinkRelay) -> None:
    doc = {"endpoint": relay.endpoint, "target": f"{relay.kind}/{relay.target[0]}:{relay.target[1]}",
           "impairment": relay.impairment.spec(), **relay.counts().to_dict()}
    tmp = f"{path}.tmp"
    with open(tmp, "w") as fh:
        json.dump(doc, fh)
    os.replace(tmp, path)


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    kind, host, port = parse_target(args.target)
    imp = parse_impairment(args.impair)
    if args.stats:
        folder = os.path.dirname(os.path.abspath(args.stats))
        if not os.path.isdir(folder):
            raise LinkSpecError(f"--stats {args.stats}: no such folder {folder}")
    stop = threading.Event()
    previous = stop_on_signals(stop)
    try:
        with LinkRelay(kind, port, imp, target_host=host, listen_port=args.listen_port,
                       listen_host=args.listen_host) as relay:
            print(f"relay: {relay.endpoint} -> {kind}/{host}:{port}"
                  + (f" impaired: {imp.spec()}" if imp.active else "") + " (Ctrl-C stops)", flush=True)
            end = None if args.seconds is None else time.monotonic() + args.seconds
            while not stop.is_set():
                wait = STATS_EVERY_S if end is None else min(STATS_EVERY_S, end - time.monotonic())
                if wait <= 0 or stop.wait(wait):
                    break
                if args.stats:
                    write_stats(args.stats, relay)
        if args.stats:
            write_stats(args.stats, relay)
        c = relay.counts()
        print(f"relay: {c.elapsed_s:.1f} s, {c.connections} {'connections' if kind == 'tcp' else 'flows'}, "
              f"up {c.up.bytes} B in {c.up.units} {'datagrams' if kind == 'udp' else 'reads'} "
              f"(dropped {c.up.dropped}), down {c.down.bytes} B (dropped {c.down.dropped})", flush=True)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


if __name__ == "__main__":
    sys.exit(run(main, prog=PROG))
