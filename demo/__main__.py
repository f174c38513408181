"""`python -m demo synth|loopback|bench|relay|ceiling ...`: test material, the loopback run, the benchmarks, the
counting (optionally impairing) link between encoder and decoder, and the appearance ceilings of a run."""
import sys

from common.cli import dispatch, run

COMMANDS = {"synth": ("demo.synth_cli", "synthetic ground truth (Sec. VIII)"),
            "loopback": ("demo.loopback_cli", "run the encoder/decoder pair over Zenoh and report"),
            "bench": ("demo.bench_cli", "measure everything on this machine"),
            "relay": ("demo.relay_cli", "count (and impair) the bytes between encoder and decoder"),
            "ceiling": ("demo.ceiling_cli", "how far appearance in the stream could take a loopback run's face")}


def main(argv=None):
    return dispatch("python -m demo", "Synthetic sequences, loopback, benchmarks.", COMMANDS, argv)


if __name__ == "__main__":
    sys.exit(run(main, prog="python -m demo"))
