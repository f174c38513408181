"""Work done beside the encoder's frame loop (scene cuts, the tracker's final enrolment): in a thread at the
lowest CPU priority, free to run on any CPU, so that it takes only the time the loop and the rest leave and no
frame waits for work that can finish later. (Not in the paper, whose coder did all its work frame by frame.)"""
from __future__ import annotations

import os
import threading
from concurrent.futures import Future, ThreadPoolExecutor


def to_the_background() -> None:
    """The calling thread at the lowest CPU priority (Linux: a thread's own nice value) and on any CPU the
    process may use: a thread started by a frame loop pinned to one CPU (`--frame-cpu`) inherits the pin, and
    would only have the loop's own idle time. Elsewhere nothing changes."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
    except (OSError, AttributeError):
        pass
    try:
        os.sched_setaffinity(0, range(os.cpu_count() or 1))   # this thread only (Linux); the cpuset still applies
    except (OSError, AttributeError, ValueError):
        pass


def aside(name: str, function, *args) -> Future:
    """`function(*args)` in a thread of its own (named `name`) in the background (`to_the_background`); its
    Future. The thread ends with the call."""
    pool = ThreadPoolExecutor(1, thread_name_prefix=name, initializer=to_the_background)
    try:
        return pool.submit(function, *args)
    finally:
        pool.shutdown(wait=False)
