"""`python -m demo synth|loopback|bench ...`: test material, the loopback run and the benchmarks."""
import sys

from common.cli import ArgumentParser, run

COMMANDS = {"synth": "demo.synth_cli", "loopback": "demo.loopback_cli", "bench": "demo.bench_cli"}


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    parser = ArgumentParser(prog="python -m demo", description="Synthetic sequences, loopback, benchmarks.")
    parser.add_argument("command", choices=list(COMMANDS),
                        help="synth: synthetic ground truth (Sec. VIII); loopback: run the pair; bench: measure")
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0 if argv else 2
    command = parser.parse_args(argv[:1]).command
    import importlib
    return importlib.import_module(COMMANDS[command]).main(argv[1:])


if __name__ == "__main__":
    sys.exit(run(main, prog="python -m demo"))
