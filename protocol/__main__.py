"""`python -m protocol fap ...`: MPEG-4 .fap conversion of parameter files (protocol/README.md)."""
import sys

from common.cli import dispatch, run

COMMANDS = {"fap": ("protocol.fap_cli", "parameter file (.npz) <-> MPEG-4 .fap file")}


def main(argv=None):
    return dispatch("python -m protocol", "Protocol tools.", COMMANDS, argv)


if __name__ == "__main__":
    sys.exit(run(main, prog="python -m protocol"))
