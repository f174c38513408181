"""Keeping a library's real-time scheduling out of the process (no section of the paper: the machine the codec runs
on).

SVT-AV1 (libsvtav1 4.x, through PyAV) run as root gives the thread that opens an encoder, and the threads it starts
for it, SCHED_FIFO at priority 99: real time, above every normal thread and every thread started from them later,
child processes included (the policy is inherited). The scene coder's background thread (encoder.background, nice
19) and the appearance learning's process (nice 19) would then run above the frame loop, and a pytest process that
had coded AV1 once started every later encoder and decoder at real-time priority, where Zenoh's threads and a
polling loop left nothing for the rest of a 2-core machine. `no_realtime()` puts back what such a library changed.
"""
from __future__ import annotations

import contextlib
import logging
import os
import threading

log = logging.getLogger(__name__)

_REALTIME = tuple(getattr(os, name) for name in ("SCHED_FIFO", "SCHED_RR") if hasattr(os, name))


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [threading.get_native_id()]


def _policy(tid: int) -> int | None:
    try:
        return os.sched_getscheduler(tid)
    except OSError:
        return None                          # gone since the listing


@contextlib.contextmanager
def no_realtime():
    """Around code that may make threads of this process real-time (opening an SVT-AV1 encoder): afterwards the
    calling thread has its policy and priority back, and every other thread of the process that became real-time
    inside the block is SCHED_OTHER again, at the calling thread's nice value. Does nothing where the platform has
    no scheduling policies."""
    if not hasattr(os, "sched_getscheduler") or not _REALTIME:
        yield
        return
    me = threading.get_native_id()
    own_policy, own_param = os.sched_getscheduler(0), os.sched_getparam(0)
    nice = os.getpriority(os.PRIO_PROCESS, me)
    before = {tid: _policy(tid) for tid in _threads()}
    try:
        yield
    finally:
        for tid in _threads():
            policy = _policy(tid)
            if policy not in _REALTIME or before.get(tid) in _REALTIME:
                continue
            try:
                if tid == me:
                    os.sched_setscheduler(0, own_policy, own_param)
                else:
                    os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                    os.setpriority(os.PRIO_PROCESS, tid, nice)
            except OSError as e:              # gone meanwhile, or not ours to change: said, never fatal
                log.warning("could not take thread %d off real-time scheduling: %s", tid, e)
