"""`python -m protocol fap ...`: MPEG-4 .fap conversion of parameter files (protocol/README.md)."""
import sys

from common.cli import ArgumentParser, run

COMMANDS = {"fap": "protocol.fap_cli"}


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    parser = ArgumentParser(prog="python -m protocol", description="Protocol tools.")
    parser.add_argument("command", choices=list(COMMANDS),
                        help="fap: parameter file (.npz) <-> MPEG-4 .fap file")
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0 if argv else 2
    command = parser.parse_args(argv[:1]).command
    import importlib
    return importlib.import_module(COMMANDS[command]).main(argv[1:])


if __name__ == "__main__":
    sys.exit(run(main, prog="python -m protocol"))
