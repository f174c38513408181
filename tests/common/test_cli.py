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
        assert stop.is_set()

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
