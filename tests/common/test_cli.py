"""The shared command-line conventions: the stop-on-signal handler every long-running program installs."""
import signal
import threading

from common.cli import stop_on_signals


def test_a_signal_after_the_first_touches_no_lock():
    """A second SIGTERM can arrive while the main thread is inside the first one's stop.set() (holding the
    Event's non-reentrant lock): the handler must then return at once instead of blocking on that lock,
    which would hang the process for ever (a killed loopback's encoder did)."""
    stop = threading.Event()
    previous = stop_on_signals(stop)
    try:
        handler = signal.getsignal(signal.SIGTERM)
        assert signal.getsignal(signal.SIGINT) is handler
        handler(signal.SIGTERM, None)
        assert stop.wait(5.0)

        def nested():
            with stop._cond:                  # as if interrupted inside the first handler's stop.set()
                handler(signal.SIGTERM, None)

        t = threading.Thread(target=nested, daemon=True)
        t.start()
        t.join(5.0)
        assert not t.is_alive(), "the second signal blocked on the Event's lock"
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
    assert signal.getsignal(signal.SIGTERM) is previous[signal.SIGTERM]


def test_the_first_signal_during_stop_wait_does_not_deadlock():
    """The first SIGINT can arrive while the main thread is inside `stop.wait()` holding the Event's lock
    (an encoder's paced frame loop waits there): the handler returns at once and the event is set as soon
    as the lock is free."""
    stop = threading.Event()
    previous = stop_on_signals(stop)
    try:
        handler = signal.getsignal(signal.SIGINT)
        returned = threading.Event()

        def interrupted_inside_wait():
            with stop._cond:                  # as if interrupted between two bytecodes of stop.wait()
                handler(signal.SIGINT, None)
                returned.set()
                assert not stop.is_set()      # it cannot be set while the lock is held here

        t = threading.Thread(target=interrupted_inside_wait, daemon=True)
        t.start()
        t.join(5.0)
        assert not t.is_alive() and returned.is_set(), "the first signal blocked on the Event's lock"
        assert stop.wait(5.0)                 # set once the lock was let go
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
