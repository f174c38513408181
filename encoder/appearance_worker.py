"""The appearance model's learning in a process of its own (encoder.appearance_capture.learn_elsewhere): the
encoder starts `python -c` with LAUNCH, which lowers its own priority and frees its CPU placement before
anything heavy is imported, reads one pickled job from stdin and writes the pickled result to what was stdout
(anything a library prints goes to stderr). A learning takes a few hundred ms of CPU; this way it takes nothing
from the frame loop but a share of the CPUs nobody else needs. (Paper Eq. 1, 8: the model learnt.)
"""
from __future__ import annotations

import os
import pickle
import sys

LAUNCH = ("import os, sys; os.nice(19); "
          "from encoder.appearance_worker import serve; serve()")


def serve() -> None:
    """Run one job from stdin: (function, args) pickled; write (True, result) or (False, error text)."""
    try:
        os.sched_setaffinity(0, range(os.cpu_count() or 1))
    except (AttributeError, OSError, ValueError):
        pass
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)                            # stray prints cannot corrupt the result
    job = pickle.load(sys.stdin.buffer)
    try:
        function, args = job
        reply = (True, function(*args))
    except Exception as e:                   # reported to the encoder, which logs it and goes on without a model
        reply = (False, f"{type(e).__name__}: {e}")
    pickle.dump(reply, out, protocol=pickle.HIGHEST_PROTOCOL)
    out.flush()
