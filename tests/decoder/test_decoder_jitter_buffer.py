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
    b.push(5, 5, 0.0)
    out = b.flush()
    assert seqs(out) == [3, 5] and [r.missing for r in out] == [2, 1] and b.lost == 3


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
