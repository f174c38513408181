"""Command-line conventions shared by every program: bad input is one clear line on stderr and exit 2."""
from __future__ import annotations

import argparse
import sys


class InputError(Exception):
    """Bad input from the user (missing file, no face, unreadable video): reported in one line, exit 2."""


class ArgumentParser(argparse.ArgumentParser):
    """argparse whose usage errors are a single line on stderr with exit status 2."""

    def error(self, message):
        sys.stderr.write(f"{self.prog}: error: {message} (see --help)\n")
        sys.exit(2)


def run(main, argv=None, prog: str = "") -> int:
    """Run `main(argv)`; an InputError (or ValueError subclass raised for input) becomes one line and exit 2.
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
