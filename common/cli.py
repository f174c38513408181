"""Command-line conventions shared by every program: bad input is one clear line on stderr and exit 2."""
from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading
from dataclasses import dataclass

from common.errors import InputError  # noqa: F401  (the programs' own checks raise it too)

ZENOH_MODES = ("peer", "client", "router")


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose usage errors are a single line on stderr with exit status 2."""

    def error(self, message):
        sys.stderr.write(f"{self.prog}: error: {message} (see --help)\n")
        sys.exit(2)


def run(main, argv=None, prog: str = "") -> int:
    """Run `main(argv)`; an InputError (common.errors: any package's bad-input error) becomes one line and exit 2.
    Ctrl-C exits 130 without a traceback."""
    try:
        rc = main(argv)
        return 0 if rc is None else int(rc)
    except InputError as e:
        sys.stderr.write(f"{prog}: error: {e}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"{prog}: interrupted\n")
        return 130


def dispatch(prog: str, description: str, commands: dict, argv=None) -> int:
    """`python -m PACKAGE COMMAND ...`: pick COMMAND's module from `commands` {name: (module, help)} and run its
    `main(rest_of_argv)`; modules are imported only when chosen."""
    argv = sys.argv[1:] if argv is None else argv
    parser = ArgumentParser(prog=prog, description=description)
    parser.add_argument("command", choices=list(commands),
                        help="; ".join(f"{name}: {text}" for name, (_, text) in commands.items()))
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0 if argv else 2
    command = parser.parse_args(argv[:1]).command
    return importlib.import_module(commands[command][0]).main(argv[1:])


def stop_on_signals(stop: threading.Event, signals=(signal.SIGINT, signal.SIGTERM)) -> dict:
    """Set `stop` on SIGINT/SIGTERM; returns the previous handlers {signal: handler} for restoring.

    The handler runs in the main thread between two bytecodes, possibly while that thread is inside
    `stop.wait()` (a paced frame loop waits there most of the time) or inside `stop.set()`, which hold the
    Event's non-reentrant lock: a `stop.set()` in the handler itself would then block on that lock forever
    (seen: an encoder that never stopped after SIGINT). So the handler sets the event from a thread of its
    own, which waits for the main thread to let go of the lock, and a signal after the first (a loopback
    killed with SIGKILL sends its children SIGTERM, and more can follow) touches nothing but a plain flag."""
    fired = []

    def handler(*_):
        if fired:
            return
        fired.append(True)
        threading.Thread(target=stop.set, name="stop-on-signal", daemon=True).start()

    return {sig: signal.signal(sig, handler) for sig in signals}


# ---- Zenoh options (the transport itself is protocol.session's) ------------------------------------
@dataclass(frozen=True)
class ZenohOptions:
    """How a program reaches the other side: endpoints to connect to and listen on, the Zenoh mode and
    multicast scouting, or a standard Zenoh config file used unchanged (protocol.session.config_for)."""

    connect: tuple = ()
    listen: tuple = ()
    mode: str = "peer"
    scout: bool = False
    config_file: str | None = None


def pin_this_thread(cpu: int | None, option: str = "--frame-cpu") -> None:
    """Run the calling thread (and the threads it starts later) on CPU `cpu` alone; None: leave it. A CPU this
    process may not use is an InputError naming `option`."""
    if cpu is None:
        return
    try:
        os.sched_setaffinity(0, {int(cpu)})
    except OSError as e:
        raise InputError(f"{option} {cpu}: {e.strerror}") from None


def add_zenoh_arguments(parser) -> None:
    """The Zenoh flags both programs share: --connect/--listen (repeatable), --mode, --scout, --zenoh-config."""
    g = parser.add_argument_group("zenoh")
    g.add_argument("--connect", action="append", default=[], metavar="EP",
                   help="endpoint to connect to, e.g. tcp/192.168.1.5:7447 (repeatable)")
    g.add_argument("--listen", action="append", default=[], metavar="EP",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    g.add_argument("--mode", choices=ZENOH_MODES, default=None,
                   help="Zenoh mode (default peer; client when talking to a router)")
    g.add_argument("--scout", action="store_true",
                   help="turn multicast scouting on (off by default: endpoints are explicit)")
    g.add_argument("--zenoh-config", metavar="FILE", default=None,
                   help="a standard Zenoh JSON5 config file (TLS, authentication, routers), used unchanged; "
                        "--connect/--listen/--mode are then not allowed")


def zenoh_options(args) -> ZenohOptions:
    """The ZenohOptions of the parsed flags; InputError for contradictory or missing endpoints."""
    if args.zenoh_config:
        if args.connect or args.listen or args.mode or args.scout:
            raise InputError("--zenoh-config is used unchanged: give endpoints, mode and scouting in the file, "
                             "not with --connect/--listen/--mode/--scout")
        return ZenohOptions(config_file=args.zenoh_config)
    if not (args.connect or args.listen or args.scout):
        raise InputError("no Zenoh endpoint: give --listen EP or --connect EP (e.g. tcp/127.0.0.1:7447), "
                         "or --scout, or --zenoh-config FILE")
    return ZenohOptions(tuple(args.connect), tuple(args.listen), args.mode or "peer", bool(args.scout))
