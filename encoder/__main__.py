"""`python -m encoder track|send ...`: the encoder's command lines (ARCHITECTURE.md)."""
import sys

from common.cli import ArgumentParser, run


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    parser = ArgumentParser(prog="python -m encoder", description="Model-based videophone encoder.")
    parser.add_argument("command", choices=["track", "send"], help="track: write a parameter file; "
                        "send: publish over Zenoh")
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0 if argv else 2
    command, rest = parser.parse_args(argv[:1]).command, argv[1:]
    if command == "track":
        from encoder.track_cli import main as sub
    else:
        from encoder.send_cli import main as sub
    return sub(rest)


if __name__ == "__main__":
    sys.exit(run(main, prog="python -m encoder"))
