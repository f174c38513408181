"""The decoder under loss, on real protocol messages and no network: a gap is reported at once (FramesMissing, to
ask for a resend) and a resend that comes in time is decoded as if nothing happened; a gap given up freezes the
face until the next intra frame, asks for one (IntraNeeded, again while it lasts), never draws a wrong face."""
import numpy as np

from decoder.jitter_buffer import ReorderBuffer
from decoder.receiver import (INTRA_RETRY_S, RESEND_RETRY_S, RESEND_TRIES, DecodedFrame, FramesMissing, IntraNeeded,
                              Receiver)
from decoder.report import DecoderReport
from protocol.keys import MessageKind
from protocol.session import Delivery
from protocol_material import coded_walk

PERIOD = 25 * 2          # 2 s of frames at 25 fps


def stream(n, period=PERIOD, seed=1):
    """info bytes and n (frames message bytes, dequantised parameters) of a random walk, one frame each."""
    _, info, frames = coded_walk(("jaw_drop",), n, period, seed, sigma=0.02)
    return info, frames


def frames_msg(data, t):
    return Delivery(MessageKind.FRAMES, data, None, t, key="mbvp/s/frames")


def run(rx, schedule, poll_every=0.01, until=None):
    """Deliver (time, bytes) in time order, polling in between; every item out, with the time it came."""
    out, t = [], 0.0
    end = until if until is not None else max(s for s, _ in schedule) + 0.5
    pending = sorted(schedule, key=lambda x: x[0])
    while t <= end:
        while pending and pending[0][0] <= t:
            when, data = pending.pop(0)
            out += [(when, x) for x in rx.handle(frames_msg(data, when))]
        out += [(t, x) for x in rx.poll(t)]
        t = round(t + poll_every, 6)
    return out


def test_reorder_buffer_names_the_gaps_it_waits_on():
    b = ReorderBuffer(capacity=8, max_wait=0.1)
    b.push(10, "a", 0.0)
    assert b.missing() == []
    b.push(12, "c", 0.0)
    b.push(15, "f", 0.0, span=2)
    assert b.missing() == [(11, 1), (13, 2)]
    b.push(11, "b", 0.0)                                   # the first gap filled: 10..12 left
    assert b.missing() == [(13, 2)]


def test_a_gap_is_reported_at_once_and_a_timely_resend_decodes_every_frame_exactly():
    info, frames = stream(30)
    rx = Receiver(DecoderReport(), reorder_wait=0.1)
    rx.handle(Delivery(MessageKind.INFO, info, None, 0.0))
    schedule = [(0.04 * i, data) for i, (data, _) in enumerate(frames) if i != 7]
    schedule.append((0.04 * 8 + 0.05, frames[7][0]))       # the resend: a round trip after the gap was seen
    out = run(rx, schedule)
    asks = [(t, x) for t, x in out if isinstance(x, FramesMissing)]
    assert [x for _, x in asks] == [FramesMissing(7, 1)]   # once, when frame 8 came
    assert asks[0][0] == 0.04 * 8
    shown = [x for _, x in out if isinstance(x, DecodedFrame)]
    assert [f.seq for f in shown] == list(range(30)) and not any(f.frozen for f in shown)
    for f, (_, params) in zip(shown, frames):
        assert np.array_equal(f.params, params)
    assert not any(isinstance(x, IntraNeeded) for _, x in out) and rx.frames_lost == 0


def test_a_gap_given_up_freezes_until_the_next_intra_frame_and_asks_for_it_until_then():
    info, frames = stream(60)
    rx = Receiver(DecoderReport(), reorder_wait=0.1)
    rx.handle(Delivery(MessageKind.INFO, info, None, 0.0))
    schedule = [(0.04 * i, data) for i, (data, _) in enumerate(frames) if i != 5]   # 5 never comes
    out = run(rx, schedule)
    shown = {x.seq: x for _, x in out if isinstance(x, DecodedFrame)}
    assert 5 not in shown and rx.frames_lost == 1
    frozen = sorted(s for s, f in shown.items() if f.frozen)
    assert frozen == list(range(6, PERIOD))                  # frozen up to the next intra frame (50), then back
    for s, f in shown.items():                               # a frozen frame shows the last good face, never garbage
        assert np.array_equal(f.params, frames[4][1] if f.frozen else frames[s][1])
    intra = [(t, x) for t, x in out if isinstance(x, IntraNeeded)]
    assert intra[0][1] == IntraNeeded(6)
    gaps = np.diff([t for t, _ in intra])
    assert len(intra) >= 2 and np.all(gaps >= INTRA_RETRY_S - 1e-9)      # asked again while it lasted, spaced
    assert intra[-1][0] < 0.04 * PERIOD                      # and no more once decoding is back


def test_a_resend_is_asked_for_again_once_and_requests_start_afresh_with_a_new_epoch():
    info, frames = stream(12)
    rx = Receiver(DecoderReport(), reorder_wait=0.3)
    rx.handle(Delivery(MessageKind.INFO, info, None, 0.0))
    out = []
    for i in (0, 1, 3, 4, 5, 6, 7, 8):
        out += [(0.04 * i, x) for x in rx.handle(frames_msg(frames[i][0], 0.04 * i))]
    asks = [(t, x) for t, x in out if isinstance(x, FramesMissing)]
    assert [x for _, x in asks] == [FramesMissing(2, 1)] * RESEND_TRIES          # asked again, then no more
    assert asks[0][0] == 0.04 * 3 and asks[1][0] - asks[0][0] >= RESEND_RETRY_S - 1e-9
    info2, frames2 = stream(6, seed=2)                        # another encoder epoch numbers from 0 again
    out = rx.handle(Delivery(MessageKind.INFO, info2, None, 1.0))
    for i in (0, 2):
        out += rx.handle(frames_msg(frames2[i][0], 1.0 + 0.04 * i))
    assert [x for x in out if isinstance(x, FramesMissing)] == [FramesMissing(1, 1)]


def test_a_lost_first_intra_frame_is_asked_for_at_the_first_frame_that_cannot_be_placed():
    # the epoch's frame 0 (intra, the only one stating its number) lost: the predicted frames after it cannot
    # even be placed, so the decoder asks for an intra frame at once (seq 0: it knows no number yet), again
    # while it lasts, draws nothing meanwhile, and decodes exactly from the intra frame on
    info, frames = stream(60)
    rx = Receiver(DecoderReport(), reorder_wait=0.1)
    rx.handle(Delivery(MessageKind.INFO, info, None, 0.0))
    out = run(rx, [(0.04 * i, data) for i, (data, _) in enumerate(frames) if i != 0])
    intra = [(t, x) for t, x in out if isinstance(x, IntraNeeded)]
    assert intra and intra[0] == (0.04, IntraNeeded(0))                   # at the first frame that came
    assert len(intra) >= 2 and np.all(np.diff([t for t, _ in intra]) >= INTRA_RETRY_S - 1e-9)
    assert intra[-1][0] < 0.04 * PERIOD                                   # none once the intra frame came
    shown = [x for _, x in out if isinstance(x, DecodedFrame)]
    assert [f.seq for f in shown] == list(range(PERIOD, 60)) and not any(f.frozen for f in shown)
    for f in shown:
        assert np.array_equal(f.params, frames[f.seq][1])
    assert rx.report.frames_waiting_intra == PERIOD - 1
