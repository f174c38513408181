"""The reorder buffer: in-order release, reordering repaired, gaps given up after a wait and counted."""
import random

import pytest

from decoder.jitter_buffer import ReorderBuffer


def seqs(released):
    return [r.seq for r in released]


def test_in_order_frames_leave_at_once():
    b = ReorderBuffer()
    for i in range(5):
        assert seqs(b.push(100 + i, i, now=0.0)) == [100 + i]
    assert (b.lost, b.late, len(b)) == (0, 0, 0)


def test_swapped_frames_are_put_back_in_order():
    b = ReorderBuffer()
    assert seqs(b.push(0, "a", 0.0)) == [0]
    assert b.push(2, "c", 0.0) == []
    out = b.push(1, "b", 0.01)
    assert seqs(out) == [1, 2] and [r.item for r in out] == ["b", "c"] and all(r.missing == 0 for r in out)
    assert b.lost == 0


def test_missing_frame_is_given_up_after_max_wait():
    b = ReorderBuffer(capacity=8, max_wait=0.1)
    b.push(0, 0, 0.0)
    assert b.push(2, 2, 0.0) == [] and b.push(3, 3, 0.02) == []
    assert b.poll(0.05) == []
    out = b.poll(0.11)
    assert seqs(out) == [2, 3] and out[0].missing == 1 and out[1].missing == 0
    assert b.lost == 1
    assert seqs(b.push(1, 1, 0.2)) == [] and b.late == 1      # too late now: dropped, counted


def test_capacity_bounds_the_wait():
    b = ReorderBuffer(capacity=4, max_wait=10.0)
    b.push(0, 0, 0.0)
    out = []
    for s in range(2, 6):
        out += b.push(s, s, 0.0)
    assert seqs(out) == [2, 3, 4, 5] and b.lost == 1


def test_duplicates_are_dropped():
    b = ReorderBuffer()
    b.push(7, 7, 0.0)
    assert b.push(7, 7, 0.0) == [] and b.late == 1
    b.push(9, 9, 0.0)
    assert b.push(9, 9, 0.0) == [] and b.late == 2


def test_wrap_around_of_the_sequence_numbers():
    b = ReorderBuffer(modulus=2 ** 16)
    out = []
    for s in (65534, 0, 65535, 1):
        out += b.push(s, s, 0.0)
    assert seqs(out) == [65534, 65535, 0, 1] and b.lost == 0


def test_flush_releases_everything_and_counts_gaps():
    b = ReorderBuffer(max_wait=10.0)
    b.push(0, 0, 0.0)
    b.push(3, 3, 0.0)
    b.push(4, 4, 0.0)            # follows 3: confirms it
    b.push(6, 6, 0.0)
    b.push(7, 7, 0.0)
    b.push(12, 12, 0.0)          # follows nothing, and nothing follows it: dropped at the end
    out = b.flush()
    assert seqs(out) == [3, 4, 6, 7] and [r.missing for r in out] == [2, 0, 1, 0] and b.lost == 3
    assert b.unconfirmed == 1 and [(r.seq, r.item) for r in b.dropped] == [(12, 12)] and len(b) == 0


def test_a_message_ahead_that_follows_nothing_waits_for_its_successor():
    """A message ahead of the stream with a gap before it is held, not let into the window: the window does not
    give up the frames before it, however far ahead it lies. Its successor lets it in, and then the gap is
    waited for and counted as any other; `missing` reports the gap at once (a resend is asked for)."""
    b = ReorderBuffer(capacity=8, max_wait=0.1)
    b.push(0, 0, 0.0)
    assert b.push(3, 3, 0.0) == [] and b.missing() == [(1, 2)]
    assert b.push(20, 20, 0.0) == [] and b.poll(1.0) == [] and b.lost == 0   # 19 ahead: held, not a skip
    assert b.missing() == [(1, 2)]                    # a held message 8 or more ahead asks for nothing
    assert b.push(4, 4, 0.05) == [] and b.poll(0.09) == []
    out = b.poll(0.1)                                 # the wait runs from 3's arrival
    assert seqs(out) == [3, 4] and out[0].missing == 2 and b.lost == 2
    assert b.unconfirmed == 0 and b.dropped == []


def test_a_foreign_message_ahead_of_a_flowing_stream_costs_no_frame():
    """A foreign message that passed at a number 15 ahead: the real frames keep leaving as they come, none is
    given up or dropped as late; the foreign one is dropped when the stream reaches it more than max_wait after
    it came, counted in `unconfirmed` and listed in `dropped`."""
    b = ReorderBuffer(capacity=8, max_wait=0.1)
    out = b.push(0, "real", 0.0)
    assert b.push(15, "foreign", 0.005, span=8) == []
    for s in range(1, 40):
        out += b.push(s, "real", s * 0.02)
    out += b.flush()
    assert seqs(out) == list(range(40)) and {r.item for r in out} == {"real"}
    assert (b.lost, b.late, b.unconfirmed) == (0, 0, 8) and [(r.seq, r.item) for r in b.dropped] == [(15, "foreign")]


def test_a_held_message_the_stream_reaches_in_time_is_let_in():
    b = ReorderBuffer(capacity=8, max_wait=0.1)
    b.push(0, 0, 0.0)
    assert b.push(3, 3, 0.0) == [] and b.push(2, 2, 0.01) == []      # both ahead, neither follows anything
    assert seqs(b.push(1, 1, 0.05)) == [1, 2, 3] and b.lost == 0
    assert b.push(6, 6, 0.1) == [] and b.push(5, 5, 0.15) == []
    out = b.push(4, 4, 0.25)                          # 5 came 0.1 s before: in; 6 came 0.15 s before: dropped
    assert seqs(out) == [4, 5] and seqs(b.dropped) == [6] and b.unconfirmed == 1
    assert b.push(7, 7, 0.26) == [] and b.push(8, 8, 0.27) == []      # 7 follows nothing now: held; 8 lets it in
    assert seqs(b.poll(0.37)) == [7, 8] and b.lost == 1                # the gap (6) given up after the wait


def test_reset_starts_a_new_numbering():
    b = ReorderBuffer()
    b.push(500, 0, 0.0)
    b.reset()
    assert seqs(b.push(0, 0, 0.0)) == [0] and b.late == 0


@pytest.mark.parametrize("seed", range(5))
def test_random_shuffles_within_the_window_lose_nothing(seed):
    rng = random.Random(seed)
    order = list(range(200))
    for i in range(4, 200, 4):                      # shuffle inside blocks of 4 (< capacity); the first
        # frame sets the start of the numbering (a decoder joining mid-stream), so block 0 stays in order
        block = order[i:i + 4]
        rng.shuffle(block)
        order[i:i + 4] = block
    b = ReorderBuffer(capacity=8, max_wait=1.0)
    out = []
    for k, s in enumerate(order):
        out += b.push(s, s, now=k * 0.001)
    out += b.flush()
    assert seqs(out) == list(range(200)) and b.lost == 0 and b.late == 0


def test_random_losses_are_counted_exactly():
    rng = random.Random(1)
    kept = [s for s in range(1000) if s == 0 or rng.random() > 0.1]
    b = ReorderBuffer(capacity=8, max_wait=0.05)
    out = []
    for k, s in enumerate(kept):
        out += b.push(s, s, now=k * 0.04)
        out += b.poll(now=k * 0.04)
    out += b.flush()
    assert seqs(out) == kept
    assert b.lost == kept[-1] + 1 - len(kept) == sum(r.missing for r in out)


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError):
        ReorderBuffer(capacity=0)
