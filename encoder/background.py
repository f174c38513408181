"""Work done beside the encoder's frame loop (scene cuts, the tracker's final enrolment): in a thread at the
lowest CPU priority, so that it takes only the time the loop leaves (paper Sec. II.A's real-time coder: a frame
must not wait for work that can finish later)."""
from __future__ import annotations

import os
import threading
from concurrent.futures import Future, ThreadPoolExecutor


def lower_priority() -> None:
    """The calling thread at the lowest CPU priority (Linux: a thread's own nice value), so that work done beside
    the frame loop takes only the time the loop leaves; elsewhere nothing changes."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
    except (OSError, AttributeError):
        pass


def aside(name: str, function, *args) -> Future:
    """`function(*args)` in a thread of its own (named `name`) at the lowest priority; its Future. The thread
    ends with the call."""
    pool = ThreadPoolExecutor(1, thread_name_prefix=name, initializer=lower_priority)
    try:
        return pool.submit(function, *args)
    finally:
        pool.shutdown(wait=False)
