"""`python -m protocol.router --listen EP`: a minimal Zenoh router (a Python session in router mode) that
encoders and decoders join as clients when they cannot reach each other directly (transport; no paper section).
"""
from __future__ import annotations

import sys
import threading

from common.cli import ArgumentParser, run, stop_on_signals
from protocol.session import build_config, open_session


def main(argv=None) -> int:
    parser = ArgumentParser(prog="python -m protocol.router",
                            description="A Zenoh router for videophone sessions (clients connect to it).")
    parser.add_argument("--listen", action="append", default=[], metavar="EP", required=True,
                        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    parser.add_argument("--connect", action="append", default=[], metavar="EP",
                        help="another router to join (repeatable)")
    parser.add_argument("--scout", action="store_true", help="turn multicast scouting on (off by default)")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    stop = threading.Event()
    stop_on_signals(stop)
    config = build_config(connect=args.connect, listen=args.listen, mode="router", scout=args.scout)
    with open_session(config) as zs:
        print(f"router {zs.zid()} listening on {', '.join(args.listen)}", flush=True)
        while not stop.wait(0.5):
            pass
    return 0


if __name__ == "__main__":
    sys.exit(run(main, prog="python -m protocol.router"))
