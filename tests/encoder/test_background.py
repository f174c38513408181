"""Work beside the frame loop (encoder.background): its own thread, the lowest priority, any CPU."""
import os
import threading

import pytest

from encoder.background import aside


def _placement():
    return threading.get_ident(), os.getpriority(os.PRIO_PROCESS, threading.get_native_id()), os.sched_getaffinity(0)


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity on this platform")
def test_work_aside_runs_in_a_thread_of_its_own_at_the_lowest_priority_on_every_cpu_of_a_pinned_caller():
    allowed = os.sched_getaffinity(0)
    pinned = {min(allowed)}
    result = {}

    def pinned_loop():                     # a frame loop pinned to one CPU (--frame-cpu), as encoder send's
        os.sched_setaffinity(0, pinned)
        result["loop"] = _placement()
        result["aside"] = aside("test", _placement).result()

    loop = threading.Thread(target=pinned_loop)
    loop.start()
    loop.join()
    ident, nice, cpus = result["aside"]
    assert ident not in (result["loop"][0], threading.get_ident())
    assert nice == 19 and result["loop"][1] != 19
    assert result["loop"][2] == pinned and cpus == allowed
