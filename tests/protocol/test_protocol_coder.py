"""Quantiser, range coder and intra/predicted parameter coding: identity, gaps, late start, corruption."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.params import PAPER_AUS
from protocol import (FrameMessage, InfoMessage, ParameterDecoder, ParameterEncoder, ProtocolError,
                      decode_message, encode_message)
from protocol.entropy import CodingError, RangeDecoder, RangeEncoder, unzigzag, zigzag
from protocol.quantiser import Quantiser, QuantiserEntry, translation_step


def make_info(aus=PAPER_AUS, period=10, predictor=5, epoch=0x1234):
    return InfoMessage.create(aus, (512, 512), 25.0, intra_period=period, epoch=epoch, predictor=predictor)


def walk(rng, n, info, scale=3.0, jumps=0.0):
    """A random walk of quantised vectors within the limits, with occasional large jumps."""
    lim = info.quantiser.limits
    q = np.zeros(info.n_params, np.int64)
    out = []
    for _ in range(n):
        q = q + np.rint(rng.normal(size=q.shape) * scale).astype(np.int64)
        if jumps and rng.random() < jumps:
            q[rng.integers(len(q))] = rng.integers(-lim.min(), lim.min() + 1)
        q = np.clip(q, -lim, lim)
        out.append(q.copy())
    return out


# ---- quantiser ----------------------------------------------------------------------------------
def test_quantiser_defaults_and_error_bound():
    q = Quantiser.default(PAPER_AUS, (640, 512))
    assert list(q.steps[:4]) == [0.002, 0.002, 0.002, 0.001] and list(q.steps[6:]) == [0.01] * 6
    assert q.steps[4] == q.steps[5] == translation_step(512) == 0.1 / 128
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.5, 0.5, (200, 12))
    err = np.array([q.dequantise(q.quantise(r)) - r for r in x])
    assert np.all(np.abs(err) <= q.steps / 2 + 1e-15)
    assert np.all(q.quantise(np.full(12, 1e9)) == q.limits)
    with pytest.raises(ValueError, match="non-finite"):
        q.quantise(np.full(12, np.nan))


def test_dequantise_is_integer_times_float64_step():
    q = Quantiser([QuantiserEntry(0.1, 100), QuantiserEntry(1 / 3, 100)])
    out = q.dequantise([3, -7])
    assert out.dtype == np.float64 and out[0] == 3 * 0.1 and out[1] == -7 * (1 / 3)


def test_hysteresis_keeps_small_moves():
    q = Quantiser([QuantiserEntry(1.0, 100)])
    assert q.quantise_hysteresis([10.9], [10], 1.0)[0] == 10
    assert q.quantise_hysteresis([11.2], [10], 1.0)[0] == 11


# ---- range coder --------------------------------------------------------------------------------
@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.integers(0, 3), st.integers(0, 1)), max_size=300),
       st.lists(st.integers(0, 10 ** 6), max_size=20))
def test_range_coder_round_trip(bits, values):
    enc = RangeEncoder()
    probs = [100, 2048, 4000, 3000]
    for adaptive, ctx, bit in bits:
        if adaptive:
            enc.encode_bit(probs, ctx, bit)
        else:
            enc.encode_direct(bit, 1)
    for v in values:
        enc.encode_exp_golomb(v, 3)
    data = enc.finish()
    assert not data.endswith(b"\x00")
    dec = RangeDecoder(data)
    probs = [100, 2048, 4000, 3000]
    for adaptive, ctx, bit in bits:
        assert (dec.decode_bit(probs, ctx) if adaptive else dec.decode_direct(1)) == bit
    assert [dec.decode_exp_golomb(3) for _ in values] == values
    dec.check_consumed()


def test_range_coder_edge_cases():
    assert RangeEncoder().finish() == b""                     # nothing coded: nothing sent
    with pytest.raises(CodingError, match="zero byte"):
        RangeDecoder(b"\x01\x00")
    with pytest.raises(CodingError, match="initial code"):
        RangeDecoder(b"\xff\xff\xff\xff")
    dec = RangeDecoder(b"\x01\x02\x03\x04\x05\x06\x07")
    dec.decode_direct(2)
    with pytest.raises(CodingError, match="unread trailing bytes"):
        dec.check_consumed()
    ones = RangeEncoder()
    for _ in range(40):
        ones.encode_direct(1, 1)
    with pytest.raises(CodingError, match="Exp-Golomb prefix"):
        RangeDecoder(ones.finish()).decode_exp_golomb(0)
    assert [unzigzag(zigzag(v)) for v in range(-5, 6)] == list(range(-5, 6))
    assert [zigzag(v) for v in (0, -1, 1, -2, 2)] == [0, 1, 2, 3, 4]


# ---- parameter coding ---------------------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2 ** 32 - 1), st.integers(1, 30), st.sampled_from([0, 2, 4, 5]),
       st.lists(st.booleans(), min_size=1, max_size=80), st.floats(0.0, 40.0), st.integers(0, 6))
def test_encode_decode_identity(seed, period, predictor, force, scale, n_aus):
    info = make_info(PAPER_AUS[:n_aus], period, predictor)
    rng = np.random.default_rng(seed)
    qs = walk(rng, len(force), info, scale, jumps=0.05)
    enc, dec = ParameterEncoder(info), ParameterDecoder(info)
    for q, f in zip(qs, force):
        msg = decode_message(encode_message(enc.encode(q, force_intra=f)))
        out = dec.decode_q(msg)
        assert out is not None and np.array_equal(out, q)
        assert msg.intra == (f or msg.intra_pos == 0) and msg.intra_pos < period
    assert dec.frames_decoded == len(qs) and dec.frames_missing == 0


def test_intra_period_and_dequantised_values():
    info = make_info(period=5)
    enc, dec = ParameterEncoder(info), ParameterDecoder(info)
    msgs = [enc.encode(q) for q in walk(np.random.default_rng(1), 12, info)]
    assert [m.intra for m in msgs] == [i % 5 == 0 for i in range(12)]
    assert [m.intra_pos for m in msgs] == [i % 5 for i in range(12)]
    assert [m.seq for m in msgs] == list(range(12))
    x = dec.decode(msgs[0])
    assert x.dtype == np.float64 and np.array_equal(x, info.quantiser.dequantise(dec.last_q))


def test_static_face_costs_nothing():
    info = make_info(period=50)
    enc = ParameterEncoder(info)
    q = info.quantiser.quantise(np.zeros(12))
    sizes = [len(enc.encode(q).coded) for _ in range(20)]
    assert sizes[0] <= 4 and sum(sizes[5:]) == 0           # all-zero residuals: empty payloads


def test_gap_freezes_until_next_intra_then_exact():
    info = make_info(period=6)
    enc, dec = ParameterEncoder(info), ParameterDecoder(info)
    qs = walk(np.random.default_rng(2), 20, info)
    msgs = [enc.encode(q) for q in qs]
    out = [dec.decode_q(m) for i, m in enumerate(msgs) if i != 3]    # frame 3 (a P frame) lost
    kept = [q for i, q in enumerate(qs) if i != 3]
    for i, (o, q) in enumerate(zip(out, kept)):
        frame = i if i < 3 else i + 1
        if 3 <= frame < 6:
            assert o is None, frame
        else:
            assert np.array_equal(o, q), frame
    assert dec.frames_missing == 1 and dec.frames_skipped == 2


def test_decoder_started_mid_stream_waits_for_intra():
    info = make_info(period=8)
    enc = ParameterEncoder(info)
    qs = walk(np.random.default_rng(3), 30, info)
    msgs = [enc.encode(q) for q in qs]
    dec = ParameterDecoder(info)
    res = [dec.decode_q(m) for m in msgs[11:]]
    assert all(r is None for r in res[:5])                 # frames 11..15 are P frames
    assert all(np.array_equal(r, q) for r, q in zip(res[5:], qs[16:]))


def test_face_lost_duplicates_and_stale_frames():
    info = make_info(period=50)
    enc, dec = ParameterEncoder(info), ParameterDecoder(info)
    qs = walk(np.random.default_rng(4), 6, info)
    m0, m1 = enc.encode(qs[0]), enc.encode(qs[1])
    lost = enc.encode(None, face_lost=True)
    m3 = enc.encode(qs[3])
    assert lost.face_lost and not lost.coded and m3.intra          # found again: intra
    assert np.array_equal(dec.decode_q(m0), qs[0]) and np.array_equal(dec.decode_q(m1), qs[1])
    assert dec.decode_q(m1) is None and dec.decode_q(m0) is None   # duplicate and older frame
    assert dec.frames_stale == 2
    assert dec.decode_q(lost) is None and dec.waiting_for_intra
    assert np.array_equal(dec.decode_q(m3), qs[3])
    enc.request_intra()
    assert enc.encode(qs[4]).intra


def test_sequence_numbers_wrap():
    info = make_info(period=4)
    enc, dec = ParameterEncoder(info), ParameterDecoder(info)
    enc.seq = 2 ** 32 - 3
    qs = walk(np.random.default_rng(5), 8, info)
    msgs = [enc.encode(q) for q in qs]
    assert msgs[3].seq == 0
    assert all(np.array_equal(dec.decode_q(m), q) for m, q in zip(msgs, qs))


def test_corrupt_predicted_frame_is_rejected_and_recovered():
    info = make_info(period=5)
    enc, dec = ParameterEncoder(info), ParameterDecoder(info)
    qs = walk(np.random.default_rng(6), 10, info, scale=20)
    msgs = [enc.encode(q) for q in qs]
    assert np.array_equal(dec.decode_q(msgs[0]), qs[0]) and np.array_equal(dec.decode_q(msgs[1]), qs[1])
    bad = FrameMessage(msgs[2].seq, msgs[2].epoch, msgs[2].capture_ns, 0, 2, msgs[2].coded + b"\x01\x02\x03\x04\x05")
    with pytest.raises(ProtocolError, match="frame 2"):
        dec.decode_q(bad)
    assert dec.waiting_for_intra and dec.decode_q(msgs[3]) is None and dec.decode_q(msgs[4]) is None
    assert all(np.array_equal(dec.decode_q(m), q) for m, q in zip(msgs[5:], qs[5:]))


def test_foreign_epoch_and_wrong_intra_position():
    info = make_info(period=5)
    enc, dec = ParameterEncoder(info), ParameterDecoder(info)
    q = walk(np.random.default_rng(7), 1, info)[0]
    m = enc.encode(q)
    with pytest.raises(ProtocolError, match="epoch"):
        dec.decode_q(FrameMessage(m.seq, m.epoch + 1, m.capture_ns, m.flags, 0, m.coded))
    dec.decode_q(m)
    p = enc.encode(q)
    with pytest.raises(ProtocolError, match="intra position 3, expected 1"):
        dec.decode_q(FrameMessage(p.seq, p.epoch, p.capture_ns, 0, 3, p.coded))


def test_out_of_range_inputs_and_decoded_values():
    info = make_info()
    enc = ParameterEncoder(info)
    with pytest.raises(ValueError, match="outside"):
        enc.encode(np.full(12, 10 ** 7, np.int64))
    with pytest.raises(ValueError, match="integers"):
        enc.encode(np.zeros(12))
    # an intra frame whose values pass the limits (coded with a wider table) is refused
    wide = InfoMessage.create(PAPER_AUS, (512, 512), 25.0, epoch=info.epoch,
                              quantiser=Quantiser([QuantiserEntry(e.step, 10 ** 6, e.predictor, e.intra_order)
                                                   for e in info.quantiser.entries]))
    m = ParameterEncoder(wide).encode(np.full(12, 10 ** 5, np.int64))
    with pytest.raises(ProtocolError, match="outside"):
        ParameterDecoder(info).decode_q(m)


def test_deadzone_quantisation_bounds_error_and_saves_bits():
    info = make_info(period=50)
    rng = np.random.default_rng(8)
    x = np.cumsum(rng.normal(size=(200, 12)) * 0.5, axis=0) * info.quantiser.steps \
        + rng.normal(size=(200, 12)) * 1.5 * info.quantiser.steps
    bits = {}
    for dz in (0.0, 0.5):
        enc, dec = ParameterEncoder(info), ParameterDecoder(info)
        total = 0
        for row in x:
            msg, q = enc.encode_values(row, deadzone=dz)
            out = dec.decode(msg)
            assert np.array_equal(out, info.quantiser.dequantise(q))
            assert np.all(np.abs(out - row) <= (0.5 + dz) * info.quantiser.steps * (1 + 1e-9))
            total += len(msg.coded)
        bits[dz] = total
    assert bits[0.5] < bits[0.0]
