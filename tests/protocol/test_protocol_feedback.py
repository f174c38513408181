"""The back channel's message (protocol/README.md "Back channel"): its 7 bytes, its check keyed by the epoch,
strict decoding (ProtocolError only), and the encoder's history of frames messages to send again."""
import random
import struct

import numpy as np
import pytest

from protocol.feedback import HISTORY_FRAMES, RESEND_GAP_S, SIZE, Feedback, FeedbackKind, FrameHistory
from protocol.messages import InfoMessage, ProtocolError, crc8, decode_message, encode_message
from protocol.parameter_coder import ParameterEncoder

EPOCH = 0x12345678


def test_the_bytes_are_the_documented_ones():
    fb = Feedback(FeedbackKind.RESEND, 0x01020304, 3)
    data = fb.encode(EPOCH)
    assert len(data) == SIZE == 7
    body = bytes([0xE1]) + struct.pack("<I", 0x01020304) + bytes([3])
    assert data[:6] == body and data[6] == crc8(struct.pack("<I", EPOCH) + body)
    assert data.hex() == "e10403020103" + f"{data[6]:02x}"
    assert Feedback(FeedbackKind.INTRA, 7).encode(EPOCH)[:6].hex() == "e20700000000"
    setup = Feedback(FeedbackKind.SETUP).encode(EPOCH)
    assert setup == Feedback(FeedbackKind.SETUP).encode(0)             # keyed by 0 whatever the epoch
    assert setup[6] == crc8(bytes(4) + bytes.fromhex("e30000000000"))


@pytest.mark.parametrize("fb", [Feedback(FeedbackKind.RESEND, 0, 1), Feedback(FeedbackKind.RESEND, 2**32 - 1, 255),
                                Feedback(FeedbackKind.INTRA, 123456), Feedback(FeedbackKind.SETUP)])
def test_round_trip_for_its_epoch_only(fb):
    data = fb.encode(EPOCH)
    assert Feedback.decode(data, EPOCH) == fb
    if fb.kind is FeedbackKind.SETUP:
        assert Feedback.decode(data, 99) == fb
    else:
        with pytest.raises(ProtocolError, match="check fails"):
            Feedback.decode(data, EPOCH + 1)


@pytest.mark.parametrize("kind, seq, count", [(FeedbackKind.RESEND, 0, 0), (FeedbackKind.RESEND, 0, 256),
                                              (FeedbackKind.INTRA, 0, 1), (FeedbackKind.SETUP, -1, 0),
                                              (FeedbackKind.INTRA, 2**32, 0), ("resend", 0, 1)])
def test_bad_fields_are_refused(kind, seq, count):
    with pytest.raises(ProtocolError):
        Feedback(kind, seq, count)


def test_random_and_damaged_input_gives_protocol_errors_only():
    rng = random.Random(5)
    good = Feedback(FeedbackKind.RESEND, 1000, 2).encode(EPOCH)
    passed = 0
    for i in range(20000):
        if i % 2:
            data = bytes(rng.randrange(256) for _ in range(rng.choice([0, 1, 6, 7, 7, 7, 8])))
        else:
            damaged = bytearray(good)
            damaged[rng.randrange(SIZE)] ^= 1 << rng.randrange(8)
            data = bytes(damaged)
        try:
            fb = Feedback.decode(data, EPOCH)
        except ProtocolError:
            continue
        passed += 1
        assert isinstance(fb, Feedback)
    assert passed < 20000 * 0.5 / 256 * 3          # a random 7-byte input passes the CRC-8 about once in 256
    with pytest.raises(ProtocolError):
        decode_message(good)                        # never taken for one of the four session messages


def coded_messages(n, bundle=1):
    info = InfoMessage.create(("jaw_drop",), (64, 48), 25.0, texture_size=(0, 0))
    enc = ParameterEncoder(info, bundle)
    out = []
    for i in range(n):
        enc.add(info.quantiser.quantise(np.full(info.n_params, 0.01 * i)), 10**9 + 40_000_000 * i)
        if enc.full:
            out.append(encode_message(enc.flush()))
    return info, out


@pytest.mark.parametrize("bundle", [1, 3])
def test_history_hands_back_the_messages_holding_the_frames_asked_for(bundle):
    info, messages = coded_messages(90, bundle)
    history = FrameHistory()
    for data in messages:
        history.add(data)
    last = 90 // bundle * bundle - 1
    got = history.take(last - 1, 2, now=10.0)
    firsts = sorted({(last - 1) // bundle * bundle, last // bundle * bundle})
    assert [decode_message(x).matches(info.epoch, s) for x, s in zip(got, firsts)] == [True] * len(firsts)
    assert history.take(last - 1, 2, now=10.0 + RESEND_GAP_S / 2) == []       # not twice in a row
    assert len(history.take(last - 1, 2, now=10.0 + RESEND_GAP_S)) == len(firsts)
    assert history.take(last - HISTORY_FRAMES - bundle, 1, now=20.0) == []   # older than the history
    history.reset()
    assert history.take(last, 1, now=30.0) == []
