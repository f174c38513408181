"""Quantiser, range coder and the v2 frames stream (ParameterEncoder.add/flush, ParameterDecoder.resolve/decode):
round trips of single frames and bundles, the intra period, gaps, late joiners, the check keyed by epoch and full
sequence number, the time bound after a silence, duplicates, capture times, corruption."""
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.params import PAPER_AUS
from protocol import FrameKind, FramesMessage, InfoMessage, ParameterDecoder, ParameterEncoder, ProtocolError
from protocol.entropy import CodingError, RangeDecoder, RangeEncoder, unzigzag, zigzag
from protocol import parameter_coder
from protocol.messages import MAX_BUNDLE, StatsMessage, crc8, decode_message, encode_message, stats_fields
from protocol.parameter_coder import MAX_DEVIATION_MS, MS, RESTATE, TIME_TOLERANCE_MS
from protocol.quantiser import Quantiser, QuantiserEntry, translation_step
from protocol_material import FRAME_NS, T0, a_report, code, make_info, nominal_ns, place_and_decode, walk


def decode_all(dec, stream, skip=(), now=None):
    """Feed a stream's messages in order (but those in `skip`) through the wire bytes; the entries per frame
    index of the stream (None: never decoded, its message skipped or not placed)."""
    out = [None] * len(stream.q)
    for i, m in enumerate(stream.messages):
        if i in skip:
            continue
        got = place_and_decode(dec, decode_message(encode_message(m)), now)
        for k, e in zip(stream.frames_of(i), got or []):
            out[k] = e
    return out


def assert_capture_times(entries, stream):
    """Every decoded capture time is within the encoder's tolerance (2 ms) of the capture time it was given,
    within 0.5 ms where it sent a deviation (by README 'Capture time')."""
    previous = None
    for k, e in enumerate(entries):
        nominal = nominal_ns(stream.info, e.seq, e.kind, previous)
        error = abs(e.capture_ns - stream.capture_in[k])
        assert error <= TIME_TOLERANCE_MS * MS and (e.capture_ns == nominal or error <= MS // 2), k
        previous = e.capture_ns


def assert_exact(entry, stream, k):
    """Frame k decoded to what the encoder coded: kind, values and capture time."""
    assert entry is not None and entry.seq == stream.coded[k].seq and entry.kind is stream.coded[k].kind, k
    if stream.q[k] is None:
        assert entry.q is None
    else:
        assert np.array_equal(entry.q, stream.q[k]), k
    assert entry.capture_ns == stream.coded[k].capture_ns, k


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
    # eye closure, whose lids move least of the AUs, gets a coarser step; its limit still covers +-4 AU
    eyes = Quantiser.default(PAPER_AUS + ("eyes_closed",), (640, 512), step_scale=2.0)
    assert list(eyes.steps[6:]) == [0.02] * 6 + [0.1] and eyes.limits[-1] == 40


def test_dequantise_is_integer_times_float64_step():
    q = Quantiser([QuantiserEntry(0.1, 100), QuantiserEntry(1 / 3, 100)])
    out = q.dequantise([3, -7])
    assert out.dtype == np.float64 and out[0] == 3 * 0.1 and out[1] == -7 * (1 / 3)


def test_hysteresis_keeps_small_moves():
    q = Quantiser([QuantiserEntry(1.0, 100)])
    assert q.quantise_hysteresis([10.9], [10], 1.0)[0] == 10
    assert q.quantise_hysteresis([11.2], [10], 1.0)[0] == 11


# ---- range coder --------------------------------------------------------------------------------
@settings(max_examples=200, deadline=None, derandomize=True)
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


@settings(max_examples=60)
@given(st.lists(st.tuples(st.booleans(), st.integers(0, 3), st.integers(0, 1)), min_size=1, max_size=300))
def test_the_coders_agree_on_the_bytes_read_at_every_symbol(bits):
    """RangeEncoder.position after each symbol is RangeDecoder.position after decoding it: how both ends count a
    part of the stream's bytes (the encoder's report)."""
    enc, probs, at = RangeEncoder(), [100, 2048, 4000, 3000], []
    for adaptive, ctx, bit in bits:
        enc.encode_bit(probs, ctx, bit) if adaptive else enc.encode_direct(bit, 1)
        at.append(enc.position)
    dec, probs = RangeDecoder(enc.finish()), [100, 2048, 4000, 3000]
    assert dec.position == 4
    for (adaptive, ctx, _), position in zip(bits, at):
        dec.decode_bit(probs, ctx) if adaptive else dec.decode_direct(1)
        assert dec.position == position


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


# ---- round trips --------------------------------------------------------------------------------
def test_random_sessions_round_trip_exactly():
    """60 seeded sessions: any intra period, predictor, bundle, AU set, face-lost spells, capture jitter and
    early flushes; every frame decodes to its values and its capture time within 0.5 ms."""
    for case in range(60):
        rng = np.random.default_rng(case)
        period, bundle = int(rng.integers(1, 31)), int(rng.integers(1, MAX_BUNDLE + 1))
        info = make_info(PAPER_AUS[:int(rng.integers(0, 7))], period, int(rng.choice([0, 2, 4, 5])))
        n = int(rng.integers(1, 90))
        qs = walk(rng, n, info, float(rng.uniform(0, 40)), jumps=0.05)
        lost = rng.random(n) < rng.choice([0.0, 0.1, 0.4])
        qs = [None if x else q for q, x in zip(qs, lost)]
        capture = T0 + FRAME_NS * np.arange(n) + rng.integers(-30 * MS, 30 * MS, n)
        flush = set(np.flatnonzero(rng.random(n) < 0.15).tolist())
        stream = code(info, qs, bundle, capture, flush_after=flush)
        dec = ParameterDecoder(info)
        got = decode_all(dec, stream)
        for k, e in enumerate(got):
            assert_exact(e, stream, k)
        assert_capture_times(got, stream)
        assert dec.frames_decoded == sum(q is not None for q in qs)
        assert dec.frames_missing == dec.frames_skipped == dec.frames_stale == 0


@pytest.mark.parametrize("bundle", range(2, MAX_BUNDLE + 1))
def test_bundles_of_2_to_8_frames(bundle):
    info = make_info(period=50)
    qs = walk(np.random.default_rng(bundle), 41, info)
    stream = code(info, qs, bundle)
    counts = [m.count for m in stream.messages]
    assert counts == [bundle] * (41 // bundle) + ([41 % bundle] if 41 % bundle else [])
    for m in stream.messages:
        data = encode_message(m)
        assert m.overhead_bytes == (3 if m.count > 1 else 2) and len(data) == m.overhead_bytes + len(m.coded)
        assert data[0] & 0xE0 == (0xA0 if m.count > 1 else 0x80) and (m.count == 1 or data[1] == m.count - 2)
    got = decode_all(ParameterDecoder(info), stream)
    assert all(assert_exact(e, stream, k) is None for k, e in enumerate(got))


# ---- intra frames -------------------------------------------------------------------------------
@pytest.mark.parametrize("period, bundle", [(5, 1), (12, 4), (8, 8), (7, 3), (2, 4), (1, 3), (1, 1)])
def test_the_encoder_keeps_the_intra_period(period, bundle):
    """No predicted frame at `period` or more frames after an intra frame; with bundle <= period every intra
    frame that follows a predicted one opens its message. A bundle longer than the period (only then) gets
    intra frames inside it."""
    info = make_info(period=period)
    stream = code(info, walk(np.random.default_rng(period), 60, info), bundle)
    kinds = [c.kind for c in stream.coded]
    since = 0
    for k, kind in enumerate(kinds):
        since = 0 if kind is FrameKind.INTRA else since + 1
        assert since < period, k
    opening = {r.start for r in (stream.frames_of(i) for i in range(len(stream.messages)))}
    intra_inside = [k for k, kind in enumerate(kinds) if kind is FrameKind.INTRA and k not in opening]
    assert (intra_inside == []) == (bundle <= period)
    assert all(assert_exact(e, stream, k) is None for k, e in enumerate(decode_all(ParameterDecoder(info), stream)))


def test_a_predicted_frame_past_the_intra_period_is_refused():
    loose = make_info(period=100)
    strict = InfoMessage(loose.epoch, loose.model_id, loose.model_checksum, loose.au_names, loose.shape_names,
                         loose.shape, loose.quantiser, loose.image_size, loose.fps, 10, loose.texture_size,
                         loose.first_capture_ns)
    qs = walk(np.random.default_rng(1), 30, loose)
    stream = code(loose, qs, 1, requests=[20])               # predicted up to frame 19, intra at 20
    dec = ParameterDecoder(strict)
    for i in range(10):
        assert_exact(place_and_decode(dec, stream.messages[i])[0], stream, i)
    with pytest.raises(ProtocolError, match="frame 10: 10 frames after an intra frame, past the intra period 10"):
        place_and_decode(dec, stream.messages[10])
    assert dec.waiting_for_intra
    assert [place_and_decode(dec, m)[0].kind for m in stream.messages[11:20]] == [None] * 9
    assert_exact(place_and_decode(dec, stream.messages[20])[0], stream, 20)


def test_a_requested_intra_frame_waits_for_the_next_message():
    info = make_info(period=50)
    stream = code(info, walk(np.random.default_rng(2), 16, info), 4, requests=[5])
    kinds = "".join(c.kind.value[0] for c in stream.coded)
    assert kinds == "ipppppppipppp" "ppp"          # asked before frame 5: the message of 8..11 opens with it
    enc = ParameterEncoder(info)
    enc.add(stream.q[0], T0)
    enc.flush()
    enc.request_intra()
    assert enc.next_is_intra() and enc.add(stream.q[1], T0 + FRAME_NS).kind is FrameKind.INTRA
    assert not enc.next_is_intra()                # the request is spent


# ---- gaps, late joiners, placement ----------------------------------------------------------------
@pytest.mark.parametrize("bundle", [1, 4])
def test_a_lost_message_freezes_the_face_until_the_next_intra_frame(bundle):
    info = make_info(period=12)
    stream = code(info, walk(np.random.default_rng(3), 40, info), bundle)
    lost = stream.message_of(5)
    dec = ParameterDecoder(info)
    got = decode_all(dec, stream, skip={lost})
    next_intra = next(k for k in range(stream.frames_of(lost).stop, 40) if stream.coded[k].kind is FrameKind.INTRA)
    for k, e in enumerate(got):
        if k in stream.frames_of(lost):
            assert e is None
        elif stream.frames_of(lost).stop <= k < next_intra:
            assert e.kind is None and e.q is None and e.capture_ns is None, k      # frozen
        else:
            assert_exact(e, stream, k)
    assert dec.frames_missing == len(stream.frames_of(lost))
    assert dec.frames_skipped == next_intra - stream.frames_of(lost).stop


def test_a_late_joiner_is_placed_only_by_a_message_that_states_its_number():
    info = make_info(period=12)
    qs = walk(np.random.default_rng(4), 40, info)
    qs[17:19] = [None, None]                          # the face lost at 17 and 18
    stream = code(info, qs, 1)
    dec = ParameterDecoder(info)
    for k in range(13, 17):                           # predicted frames: nothing to place them by
        assert not dec.states_seq(stream.messages[k]) and dec.resolve(stream.messages[k]) is None
        assert not dec.placed
    assert dec.states_seq(stream.messages[17])        # face lost after a face: states its number
    entries = place_and_decode(dec, stream.messages[17])
    assert dec.placed and entries[0].kind is FrameKind.LOST and entries[0].seq == 17
    assert entries[0].capture_ns is None              # relative to frame 16, which this decoder lacks
    assert not dec.states_seq(stream.messages[18])    # placed now by the candidates
    assert place_and_decode(dec, stream.messages[18])[0].seq == 18
    for k in range(19, 40):
        assert_exact(place_and_decode(dec, stream.messages[k])[0], stream, k)


def test_face_lost_messages_state_their_number_after_a_face_and_every_32_frames():
    info = make_info(period=12)
    qs = walk(np.random.default_rng(5), 3, info) + [None] * 80 + walk(np.random.default_rng(6), 2, info)
    stream = code(info, qs, 1)
    dec = ParameterDecoder(info)
    stated = [k for k, m in enumerate(stream.messages) if dec.states_seq(m)]
    assert stated == [0, 3, 3 + RESTATE, 3 + 2 * RESTATE, 83]        # intra, lost after a face, restated, intra
    joiner = ParameterDecoder(info)
    assert [joiner.resolve(m) for m in stream.messages[4:35]] == [None] * 31
    assert joiner.resolve(stream.messages[35]) == 35 and joiner.resolve(stream.messages[36]) == 36


def test_the_check_rejects_other_epochs():
    info = make_info(period=12, epoch=0x1234)
    qs = walk(np.random.default_rng(7), 30, info)
    mine = code(info, qs, 1)
    dec = ParameterDecoder(info)
    decode_all(dec, mine)
    coded = mine.messages[29].coded                   # the next message's content, as another epoch sends it
    assert FramesMessage.make(0x1234, 30, 1, coded).matches(0x1234, 30)
    foreign = FramesMessage.make(0x1235, 30, 1, coded)
    assert not foreign.matches(0x1234, 30) and dec.resolve(foreign) is None
    # over 2560 other epochs, a message passes one candidate about 1/256 of the time (10 expected)
    passed = sum(FramesMessage.make(epoch, 30, 1, coded).matches(0x1234, 30) for epoch in range(0x10000, 0x10A00))
    assert 2 <= passed <= 25


def test_the_check_is_linear_so_a_foreign_message_passes_by_its_epoch_and_number_alone():
    """The CRC-8 has no final XOR and a zero start: whether another epoch's message passes depends on the
    XOR of the two epochs and of the two sequence numbers only, never on the message's content (README
    'Damaged and foreign messages'). An epoch pair whose XOR the CRC maps to 0, with counters in step,
    passes every message."""
    info_a = make_info(period=12, epoch=0x01234567)
    delta = next(d for d in range(1, 1 << 16) if crc8(struct.pack("<II", d, 0)) == 0)
    info_b = make_info(period=12, epoch=0x01234567 ^ delta)
    rng = np.random.default_rng(8)
    b = code(info_b, walk(rng, 40, info_b, 20.0), 1)
    assert all(m.matches(info_a.epoch, k) for k, m in enumerate(b.messages))
    c = make_info(period=12, epoch=0x01234567 ^ delta ^ 1)
    assert not any(m.matches(info_a.epoch, k) for k, m in enumerate(code(c, walk(rng, 40, c), 1).messages))


@pytest.mark.parametrize("seq", [0, 1000, 65120, 0x7FFFFEE0, 2 ** 32 - 300])
def test_the_check_rejects_wrong_full_sequence_numbers(seq):
    """An undamaged message passes at no other sequence number less than 288 frames away (exhaustively over
    all 32-bit numbers, README); the first that does is 288 frames away, at 0x7FFFFEE0."""
    msg = FramesMessage.make(0x1234, seq, 1, b"\x12\x34\x56")
    others = [(seq + d) & 0xFFFFFFFF for d in range(-287, 288) if d]
    assert msg.matches(0x1234, seq) and not any(msg.matches(0x1234, s) for s in others)
    if seq == 0x7FFFFEE0:
        assert msg.matches(0x1234, seq + 288)


def test_a_message_stating_another_number_is_refused():
    info = make_info(period=12)
    stream = code(info, walk(np.random.default_rng(9), 14, info), 1)
    dec = ParameterDecoder(info)
    decode_all(dec, stream)
    intra = stream.messages[12]
    assert dec.states_seq(intra)
    fake = FramesMessage.make(info.epoch, 14, 1, intra.coded)        # the check holds at 14, the stream says 12
    assert dec.resolve(fake) == 14
    with pytest.raises(ProtocolError, match="states another sequence number"):
        dec.decode(fake, 14)
    assert dec.waiting_for_intra


def test_after_a_long_silence_the_time_since_bounds_the_candidates():
    """40 frames lost (more than the 32 the low bits tell apart): a predicted message is placed when the time
    since the last message allows that many frames, not before; an intra one is placed by its number."""
    info = make_info(period=60)
    stream = code(info, walk(np.random.default_rng(10), 60, info), 1, requests=[55])
    assert stream.coded[50].kind is FrameKind.PREDICTED and stream.coded[55].kind is FrameKind.INTRA
    dec = ParameterDecoder(info)
    for k in range(10):
        assert place_and_decode(dec, stream.messages[k], now=k * 0.04)[0].seq == k
    late = stream.messages[50]                          # frames 10..49 never came
    assert dec.resolve(late, now=9 * 0.04 + 0.05) is None          # 50 ms later: at most 32 + 3 frames ahead
    assert dec.resolve(late, now=9 * 0.04 + 1.64) == 50            # 1.64 s later: up to 32 + 82
    got = dec.decode(late, 50)
    assert got[0].kind is None and dec.frames_missing == 40 and dec.waiting_for_intra
    assert dec.resolve(stream.messages[55], now=9 * 0.04 + 0.05) == 55   # stated (intra)
    assert_exact(dec.decode(stream.messages[55], 55)[0], stream, 55)


def test_duplicates_and_stale_messages_are_ignored_and_change_nothing():
    info = make_info(period=50)
    stream = code(info, walk(np.random.default_rng(11), 20, info), 4)
    dec = ParameterDecoder(info)
    for i in range(3):
        place_and_decode(dec, stream.messages[i])
    assert place_and_decode(dec, stream.messages[2]) == [] and place_and_decode(dec, stream.messages[0]) == []
    assert dec.frames_stale == 8 and dec.expected == 12
    got = place_and_decode(dec, stream.messages[3])
    assert all(assert_exact(e, stream, k) is None for k, e in zip(stream.frames_of(3), got))


# ---- capture times ------------------------------------------------------------------------------
def test_capture_times_are_reconstructed_within_the_tolerance():
    info = make_info(period=25, fps=30.0)
    rng = np.random.default_rng(12)
    n = 300
    capture = info.first_capture_ns + np.round(np.arange(n) * info.frame_ns).astype(np.int64)
    capture = capture + rng.integers(-25 * MS, 25 * MS, n)           # jitter, early and late
    capture[100:] += 4_200 * MS                                         # a 4.2 s stall
    capture[200:] -= 3_000 * MS                                         # and a clock step back
    qs = walk(rng, n, info)
    qs[150:153] = [None] * 3
    stream = code(info, qs, 3, capture)
    got = decode_all(ParameterDecoder(info), stream)
    assert_capture_times(got, stream)
    deviations = [e.capture_ns - nominal_ns(info, e.seq, e.kind, p.capture_ns if p else None)
                  for p, e in zip([None] + got, got)]
    assert sum(d != 0 for d in deviations) > n // 2 and max(deviations) > 4000 * MS and min(deviations) < -2900 * MS
    # after a gap: relative times are unknown (None) until an intra frame, which is absolute again
    dec = ParameterDecoder(info)
    lost = stream.message_of(149)
    got = decode_all(dec, stream, skip={lost})
    for k in range(stream.frames_of(lost).stop, 175):
        intra = stream.coded[k].kind is FrameKind.INTRA
        assert (got[k].capture_ns is None) == (k < 153), k            # face-lost frames 150..152: relative
        if intra:
            assert got[k].capture_ns == stream.coded[k].capture_ns


def test_frames_within_the_tolerance_cost_what_frames_on_time_cost():
    info = make_info(period=25, fps=24.0)
    qs = walk(np.random.default_rng(16), 50, info)
    nominal = info.first_capture_ns + np.round(np.arange(50) * info.frame_ns).astype(np.int64)
    on_time = code(info, qs, 2, nominal)
    late = code(info, qs, 2, nominal + TIME_TOLERANCE_MS * MS)                # every frame 2 ms late
    assert [m.coded for m in late.messages] == [m.coded for m in on_time.messages]
    times = [c.capture_ns for c in on_time.coded]      # nominal (the rounded period drifts < 1 ns a frame)
    assert [c.capture_ns for c in late.coded] == times and max(abs(times - nominal)) < 25
    later = code(info, qs, 2, nominal + TIME_TOLERANCE_MS * MS + 6 * MS // 10)   # 2.6 ms: the first says +3 ms
    assert later.messages[0].coded != on_time.messages[0].coded
    assert [c.capture_ns for c in later.coded] == [t + 3 * MS for t in times]   # then on time, relative to it


def test_a_capture_time_the_decoder_could_not_read_is_refused_at_the_encoder():
    info = make_info(first_capture_ns=0)
    enc = ParameterEncoder(info)
    q = np.zeros(12, np.int64)
    with pytest.raises(ValueError, match="first_capture_ns"):
        enc.add(q, T0)                                  # a Unix time against a first capture time of 0
    assert enc.flush() is None                          # nothing was coded
    limit = MAX_DEVIATION_MS * MS
    enc.add(q, limit)
    dec = ParameterDecoder(info)
    assert place_and_decode(dec, enc.flush())[0].capture_ns == limit


# ---- wrap, corruption, limits -------------------------------------------------------------------
def test_sequence_numbers_wrap():
    """Head, check, stated numbers and serial arithmetic across 2^32; capture times are defined modulo the
    wrap (frame 0 is nominally at info's first capture time again, README 'Capture time')."""
    info = make_info(period=6)
    enc = ParameterEncoder(info, 4)
    enc.seq = 2 ** 32 - 6
    qs = walk(np.random.default_rng(13), 14, info)
    stream = code(info, qs, encoder=enc, capture=[enc.nominal_ns((enc.seq + k) & 0xFFFFFFFF) for k in range(14)])
    assert [m.seq_low for m in stream.messages] == [26, 30, 2, 6]
    assert [c.seq for c in stream.coded][5:7] == [2 ** 32 - 1, 0]
    got = decode_all(ParameterDecoder(info), stream)
    assert [e.q.tolist() for e in got] == [q.tolist() for q in qs]


def test_a_corrupt_message_is_refused_and_the_next_intra_frame_decodes_exactly():
    info = make_info(period=5)
    stream = code(info, walk(np.random.default_rng(14), 10, info, scale=20), 1)
    dec = ParameterDecoder(info)
    for k in range(2):
        assert_exact(place_and_decode(dec, stream.messages[k])[0], stream, k)
    m = stream.messages[2]
    bad = FramesMessage.make(info.epoch, 2, 1, m.coded + b"\x01\x02\x03\x04\x05")     # the check holds
    with pytest.raises(ProtocolError, match="frames 2..2: coded payload has . unread trailing bytes"):
        place_and_decode(dec, bad)
    assert dec.waiting_for_intra
    assert [place_and_decode(dec, stream.messages[k])[0].kind for k in (3, 4)] == [None, None]
    for k in range(5, 10):
        assert_exact(place_and_decode(dec, stream.messages[k])[0], stream, k)
    damaged = FramesMessage(m.seq_low, 1, m.check, bytes([m.coded[0] ^ 0x10]) + m.coded[1:])
    assert ParameterDecoder(info).resolve(damaged) is None        # the check fails at every candidate


def test_out_of_range_inputs_and_decoded_values():
    info = make_info()
    enc = ParameterEncoder(info)
    with pytest.raises(ValueError, match="outside"):
        enc.add(np.full(12, 10 ** 7, np.int64), T0)
    with pytest.raises(ValueError, match="integers"):
        enc.add(np.zeros(12), T0)
    with pytest.raises(ValueError, match="bundle of 9"):
        ParameterEncoder(info, 9)
    full = ParameterEncoder(info, 8)
    for k in range(8):
        full.add(np.zeros(12, np.int64), T0 + k * FRAME_NS)
    assert full.full
    with pytest.raises(ValueError, match="at most 8 frames"):
        full.add(np.zeros(12, np.int64), T0)
    # an intra frame whose values pass the limits (coded with a wider table) is refused
    wide = make_info(quantiser=Quantiser([QuantiserEntry(e.step, 10 ** 6, e.predictor, e.intra_order)
                                          for e in info.quantiser.entries]))
    stream = code(wide, [np.full(12, 10 ** 5, np.int64)])
    with pytest.raises(ProtocolError, match="outside"):
        place_and_decode(ParameterDecoder(info), stream.messages[0])


def test_deadzone_quantisation_bounds_error_and_saves_bits():
    info = make_info(period=50)
    rng = np.random.default_rng(15)
    x = np.cumsum(rng.normal(size=(200, 12)) * 0.5, axis=0) * info.quantiser.steps \
        + rng.normal(size=(200, 12)) * 1.5 * info.quantiser.steps
    coded_bytes = {}
    for dz in (0.0, 0.5):
        enc, dec = ParameterEncoder(info), ParameterDecoder(info)
        total = 0
        for k, row in enumerate(x):
            q = enc.quantise(row, deadzone=dz)
            enc.add(q, T0 + k * FRAME_NS)
            msg = enc.flush()
            out = dec.dequantise(place_and_decode(dec, msg)[0])
            assert np.array_equal(out, info.quantiser.dequantise(q))
            assert np.all(np.abs(out - row) <= (0.5 + dz) * info.quantiser.steps * (1 + 1e-9))
            total += len(msg.coded)
        coded_bytes[dz] = total
    assert coded_bytes[0.5] < coded_bytes[0.0]


def test_a_still_face_on_time_costs_about_nothing():
    info = make_info(period=50)
    q = info.quantiser.quantise(np.zeros(12))
    single = code(info, [q] * 20, 1)
    assert len(single.messages[0].coded) <= 4 and [len(m.coded) for m in single.messages[1:]] == [0] * 19
    bundled = code(info, [q] * 20, 4)
    assert [len(m.coded) for m in bundled.messages[1:]] == [0] * 4     # 3 bytes on the wire for 4 frames


def test_a_foreign_message_passing_ahead_does_not_shut_out_the_real_stream():
    """A foreign message whose CRC-8 happens to hold at a candidate ahead (1/256 per candidate: random bytes
    on the frames key, seen in the garbage test) moves the newest end forward by up to 15 + 8 frames; the
    real stream's next messages, then more than 16 behind it, still resolve at their own numbers (near the
    ends of the last messages), and none is refused."""
    info = make_info(period=60)
    stream = code(info, walk(np.random.default_rng(11), 40, info), 1)
    dec = ParameterDecoder(info)
    for k in range(10):
        assert dec.resolve(stream.messages[k]) == k
    rng = np.random.default_rng(12)
    while True:                                         # random bytes that pass as a bundle of 8 at 10 + 15
        fake = FramesMessage(int((10 + 15) % 32), 8, int(rng.integers(256)), rng.bytes(int(rng.integers(1, 9))))
        if fake.matches(info.epoch, 25) and not any(fake.matches(info.epoch, s) for s in range(9, 25)):
            break
    assert dec.resolve(fake) == 25                     # taken, as the check cannot tell
    assert [dec.resolve(m) for m in stream.messages[10:40]] == list(range(10, 40))


# ---- the encoder's report in the stream ---------------------------------------------------------
EXTREME_REPORTS = [
    dict(frames=255, measured=0, lost=255, reinitialised=255, refreshed=255, psnr_mean_db=0.0, psnr_min_db=0.0,
         ssim_mean=-1.0, encoder_ms_p50=655.35, encoder_ms_max=655.35, iterations_mean=655.35, scene=65535,
         appearance=0),
    dict(frames=1, measured=1, psnr_mean_db=200.0, psnr_min_db=0.0, ssim_mean=1.0, encoder_ms_p50=0.0,
         encoder_ms_max=0.0, iterations_mean=0.0, scene=None, appearance=65535),
]


@pytest.mark.parametrize("bundle", [1, 4])
def test_a_report_rides_after_the_frames_and_leaves_them_as_they_were(bundle):
    info = make_info(period=12)
    qs = walk(np.random.default_rng(31), 48, info, scale=4)
    # frame k's message carries the report of the frames before it (what the encoder has analysed by then)
    reports = {11: a_report(10), 23: a_report(22, **EXTREME_REPORTS[0]), 35: a_report(31, **EXTREME_REPORTS[1])}
    plain, carrying = code(info, qs, bundle), code(info, qs, bundle, reports=reports)
    dec = ParameterDecoder(info)
    for i, m in enumerate(carrying.messages):
        entries = place_and_decode(dec, decode_message(encode_message(m)))
        for k, e in zip(carrying.frames_of(i), entries):
            assert_exact(e, plain, k)                              # the frames as they are without reports
        assert dec.report == carrying.reports[i]
        assert dec.report_bytes == carrying.report_bytes[i] and (dec.report_bytes > 0) == (dec.report is not None)
        assert (dec.report is None) == (m.coded == plain.messages[i].coded or len(m.coded) == len(
            plain.messages[i].coded) + 1)                          # no report: at most a byte of the flag's flush
    assert [r.seq for r in carrying.reports if r is not None] == [10, 22, 31]
    typical = [i for i, r in enumerate(carrying.reports) if r == reports[11]][0]
    assert 9 <= len(carrying.messages[typical].coded) - len(plain.messages[typical].coded) <= 13   # vs 24 + 8
    assert all(stats_fields(r) == stats_fields(reports[k]) for k, r in reports.items())


def test_the_encoder_reports_only_frames_it_has_coded():
    info = make_info()
    enc = ParameterEncoder(info)
    enc.add(np.zeros(12, np.int64), T0)
    with pytest.raises(ValueError, match="cannot ride in a message ending at frame 0"):
        enc.flush(a_report(1))


def test_a_report_after_a_frame_the_decoder_cannot_decode_is_not_read():
    info = make_info(period=12)
    stream = code(info, walk(np.random.default_rng(32), 6, info), 1, reports={3: a_report(2)})
    dec = ParameterDecoder(info)
    place_and_decode(dec, stream.messages[0])
    assert place_and_decode(dec, stream.messages[3])[0].kind is None and dec.report is None   # after a gap


@pytest.mark.parametrize("field, value, reason", [
    (1, 256, "a report of 256 frames"), (2, 26, "a report of 25 frames counting 26"),
    (3, 26, "counting 0, 26"), (6, 20001, "PSNR 20001"), (7, -100, "PSNR min -100"), (8, 32768, "SSIM 32768"),
    (9, 65536, "times 65536"), (10, 65536, "times 759, 65536"), (11, 65536, "iterations 65536")])
def test_a_report_no_encoder_sends_is_refused(monkeypatch, field, value, reason):
    info = make_info()
    report = a_report(0, encoder_ms_p50=7.59)
    fields = list(stats_fields(report))
    if field == 2:                                    # measured: sent as frames - measured
        value = fields[1] - value
    fields[field] = value
    monkeypatch.setattr(parameter_coder, "stats_fields", lambda m: tuple(fields))
    enc = ParameterEncoder(info)
    enc.add(np.zeros(12, np.int64), T0)
    msg = enc.flush(report)
    with pytest.raises(ProtocolError, match=reason):
        place_and_decode(ParameterDecoder(info), msg)
