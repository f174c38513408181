"""No thread of ours is left at real-time priority by a library (common.scheduling): SVT-AV1 run as root makes the
thread that opens an encoder, and those it starts, SCHED_FIFO 99, which every later thread and child inherits."""
import os
import threading

import numpy as np
import pytest

from common.scheduling import no_realtime
from protocol import scene_video

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="no scheduling policies here")
REALTIME = (os.SCHED_FIFO, os.SCHED_RR)


def policies() -> dict[int, int]:
    out = {}
    for t in os.listdir("/proc/self/task"):
        try:
            out[int(t)] = os.sched_getscheduler(int(t))
        except OSError:
            pass
    return out


def can_go_realtime() -> bool:
    """Whether this process may make a thread real-time (root, or CAP_SYS_NICE): tried in a thread of its own."""
    result = []

    def attempt():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            result.append(True)
        except OSError:
            result.append(False)
    t = threading.Thread(target=attempt)
    t.start()
    t.join()
    return result[0]


def test_threads_made_real_time_inside_the_block_come_out_as_they_were():
    if not can_go_realtime():
        pytest.skip("this process may not make threads real-time (not root, no CAP_SYS_NICE): nothing to undo")
    os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 3)
    started, stop = threading.Event(), threading.Event()
    worker = {}

    def realtime_worker():                      # a library's thread that makes itself real-time
        worker["tid"] = threading.get_native_id()
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(99))
        started.set()
        stop.wait(10)
    try:
        with no_realtime():
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(99))     # and the caller, as SVT-AV1 does
            t = threading.Thread(target=realtime_worker)
            t.start()
            assert started.wait(10)
            assert os.sched_getscheduler(0) == os.SCHED_FIFO
        assert os.sched_getscheduler(0) == os.SCHED_BATCH                  # the caller's own policy back
        assert os.sched_getscheduler(worker["tid"]) == os.SCHED_OTHER      # the library's thread: normal
        assert os.getpriority(os.PRIO_PROCESS, worker["tid"]) == 3         # at the caller's nice value
    finally:
        stop.set()
        t.join()
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


@pytest.mark.skipif(not scene_video.available(), reason="this PyAV has no SVT-AV1 encoder")
def test_coding_a_scene_chain_leaves_no_thread_real_time():
    before = policies()
    assert not any(p in REALTIME for p in before.values())
    chain = scene_video.SceneChainEncoder(64, 64, 40)
    for level in (0, 90, 180):
        chain.encode(np.full((64, 64, 3), level, np.uint8))
    after = policies()
    assert not [t for t, p in after.items() if p in REALTIME], after
    assert os.sched_getscheduler(0) == before[threading.get_native_id()]
