"""`python -m encoder track|send ...`: the encoder's command lines (ARCHITECTURE.md)."""
import os
import sys

# The tracker's matrices are small (tens by thousands): BLAS threads only add hand-over latency, and on a
# loaded machine spinning threads make a 0.05 ms product take milliseconds. Set before numpy loads
# (common.cli imports no numpy).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from common.cli import dispatch, run  # noqa: E402

COMMANDS = {"track": ("encoder.track_cli", "track a video and write a parameter file"),
            "send": ("encoder.send_cli", "track and publish the coded session over Zenoh")}


def main(argv=None):
    return dispatch("python -m encoder", "Model-based videophone encoder.", COMMANDS, argv)


if __name__ == "__main__":
    sys.exit(run(main, prog="python -m encoder"))
