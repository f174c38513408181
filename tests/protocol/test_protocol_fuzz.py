"""The v2 decoders fed over 10^5 random, truncated, bit-flipped and re-checked inputs derived from valid messages of
every kind raise nothing but ProtocolError, and garbage never corrupts the parameter decoder: the next intra frame
after it decodes exactly. Seeded, so every run feeds the same inputs; README 'Damaged and foreign messages' quotes
the rates measured here."""
import functools

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from common.params import PAPER_AUS
from protocol import (AppearanceMessage, FrameKind, FramesMessage, ParameterDecoder, ProtocolError, StatsMessage,
                      decode_message, encode_message)
from protocol.texture import decode_texture, encode_appearance, encode_scene, encode_texture
from protocol_material import a_report, code, make_info, reseal, walk

N_MESSAGES = 60_000        # decode_message on mutated messages of every kind
N_RANDOM = 10_000          # decode_message on random bytes
N_FRAMES = 30_000          # ParameterDecoder.resolve + decode on mutated frames messages, half with a valid check
N_PAYLOADS = 8_000         # random payloads with a valid check (the entropy decoder's own consistency)
N_TEXTURES = 6_000         # decode_texture on mutated textures (not counted in the 10^5 of the v2 decoders)


def mutate(rng: np.random.Generator, data: bytes) -> bytes:
    """One random corruption: truncation, bit flips, byte overwrites, insertion, deletion, noise, or a tail of noise."""
    kind = rng.integers(7)
    d = bytearray(data)
    if kind == 0 or not d:
        return bytes(d[:rng.integers(len(d) + 1)]) if d else rng.bytes(int(rng.integers(0, 8)))
    if kind == 1:
        for _ in range(rng.integers(1, 4)):
            d[rng.integers(len(d))] ^= 1 << int(rng.integers(8))
    elif kind == 2:
        for _ in range(rng.integers(1, 4)):
            d[rng.integers(len(d))] = int(rng.integers(256))
    elif kind == 3:
        i = rng.integers(len(d) + 1)
        d[i:i] = rng.bytes(int(rng.integers(1, 9)))
    elif kind == 4:
        i = rng.integers(len(d))
        del d[i:i + int(rng.integers(1, 9))]
    elif kind == 5:
        return rng.bytes(int(rng.integers(0, 64)))
    else:
        i = rng.integers(len(d))
        d[i:] = rng.bytes(len(d) - i)
    return bytes(d)


@functools.lru_cache(maxsize=1)
def sessions():
    """Two coded sessions of 600 frames: one frame per message, and bundles of 4 with face-lost spells."""
    info = make_info(PAPER_AUS, period=12, epoch=77)
    rng = np.random.default_rng(0)
    single = code(info, walk(rng, 600, info, 8.0, jumps=0.02), 1)
    qs = walk(rng, 600, info, 8.0, jumps=0.02)
    qs = [None if 60 <= k % 97 < 66 else q for k, q in enumerate(qs)]
    reports = {k: a_report(k - 1) for k in range(25, 600, 25)}      # the encoder's report once a second
    return info, (single, code(info, qs, 4, reports=reports))


class Walker:
    """A decoder walking through a session: genuine messages in order, garbage in the place of one, then the
    next intra-opened message, which must decode exactly (`recover`); a fresh decoder near the end."""

    def __init__(self, info, stream):
        self.info, self.stream = info, stream
        self.dec, self.i = ParameterDecoder(info), 0

    def time(self, i: int) -> float:
        return self.stream.frames_of(i).start / self.info.fps

    def advance(self, n: int) -> int:
        """Decode the next `n` messages in order (a fresh decoder first when near the end); the next index."""
        if self.i > len(self.stream.messages) * 2 // 3:
            self.dec, self.i = ParameterDecoder(self.info), 0
        for _ in range(n):
            m = self.stream.messages[self.i]
            self.dec.decode(m, self.dec.resolve(m, self.time(self.i)))
            self.i += 1
        return self.i

    def recover(self, now: float) -> None:
        """The first intra-opened message past the garbage (in place of message `i`) and past what the decoder
        expects decodes exactly: the garbage left no trace in the decoder's state."""
        stream, dec = self.stream, self.dec
        for i in range(self.i + 1, len(stream.messages)):
            first = stream.frames_of(i).start
            if stream.coded[first].kind is not FrameKind.INTRA:
                continue
            if dec.expected is not None and (stream.coded[first].seq - dec.expected) & 0xFFFFFFFF >= 1 << 31:
                continue
            seq = dec.resolve(stream.messages[i], max(now, self.time(i)))
            assert seq == stream.coded[first].seq
            for k, e in zip(stream.frames_of(i), dec.decode(stream.messages[i], seq)):
                assert e.kind is stream.coded[k].kind and e.capture_ns == stream.coded[k].capture_ns
                assert (e.q is None) == (stream.q[k] is None) and (e.q is None or np.array_equal(e.q, stream.q[k]))
            assert dec.waiting_for_intra == (stream.q[stream.frames_of(i).stop - 1] is None)
            self.i = i + 1
            return
        raise AssertionError("no intra message left in the session")


def valid_messages(info, streams):
    """The two textures, and valid messages of every kind: three infos (one with appearance coefficients), the
    textures, a scene, an appearance model and its withdrawal, frames, a stats report."""
    tex = np.zeros((32, 32, 3), np.uint8)
    tex[8:24, 8:24] = (200, 120, 90)
    textures = [encode_texture(tex, 77, quality=80), encode_texture(tex, 77, codec="jpeg", quality=80)]
    frames = [m for stream in streams for m in stream.messages[:40]]
    report = StatsMessage.of([(k, 30.0 + k, 0.9, 3.0, 5, k == 3, False) for k in range(25)]).signed(77)
    other = make_info(aus=(), shape_names=("head_height",), shape=(0.25,))
    scene = encode_scene(tex, 77, 2, np.linspace(-0.5, 0.5, info.n_params), quality=60)
    with_appearance = make_info(appearance_modes=3)
    appearance = [appearance_message(), appearance_message(mode_scale=2), AppearanceMessage(77, 3, 40, 0, 0, 0, ())]
    return textures, [info, other, with_appearance] + textures + [scene] + appearance + frames + [report]


def appearance_message(mode_scale: int = 1) -> AppearanceMessage:
    """A 16x16 appearance model of 2 modes (a 48x16 picture; with mode_scale 2, of 3 modes of 8x8: 32x16)."""
    if mode_scale == 2:
        picture = np.full((16, 32, 3), 128, np.uint8)
        picture[:, :16] = (190, 140, 110)
        picture[2:6, 18:22] = (150, 130, 120)
        return encode_appearance(picture, 77, 1, 30, (0.5, 0.25, 0.75), quality=70, mode_scale=2)
    picture = np.full((16, 48, 3), 128, np.uint8)
    picture[:, :16] = (190, 140, 110)
    picture[4:12, 20:28] = (150, 130, 120)
    return encode_appearance(picture, 77, 0, 25, (0.5, 0.25), quality=70)


def check_entries(info, msg, seq, entries):
    """What a decoder returned for a message it accepted is well formed."""
    assert len(entries) in (0, msg.count)
    for j, e in enumerate(entries):
        assert e.seq == (seq + j) & 0xFFFFFFFF
        if e.q is not None:
            assert e.kind in (FrameKind.INTRA, FrameKind.PREDICTED) and e.q.shape == (info.n_params,)
            assert np.all(np.abs(e.q) <= info.quantiser.limits)
        else:
            assert e.kind in (None, FrameKind.LOST)


def test_decode_message_raises_only_protocol_error():
    info, streams = sessions()
    _, msgs = valid_messages(info, streams)
    valid = [encode_message(m) for m in msgs]
    rng = np.random.default_rng(1)
    outcome = {"decoded": 0, "rejected": 0}
    for k in range(N_MESSAGES):
        data = mutate(rng, valid[k % len(valid)])
        if k % 2 and data[:1] == b"M":
            data = reseal(data)          # half of the envelopes reach the payload parsers
        try:
            msg = decode_message(data)
            outcome["decoded"] += 1
            if isinstance(msg, StatsMessage):
                msg.matches(77)
            elif isinstance(msg, FramesMessage):
                msg.matches(77, k)
        except ProtocolError:
            outcome["rejected"] += 1
    print(f"decode_message on {N_MESSAGES} mutated messages:", outcome)
    assert outcome["rejected"] > N_MESSAGES // 10 and outcome["decoded"] > N_MESSAGES // 10


def test_random_bytes_raise_only_protocol_error():
    rng = np.random.default_rng(2)
    for k in range(N_RANDOM):
        data = bytearray(rng.bytes(int(rng.integers(0, 64))))
        if data and k % 2:
            data[0] |= 0x80              # compact frames and stats
        try:
            decode_message(bytes(data))
        except ProtocolError:
            pass


@settings(max_examples=300, deadline=None, derandomize=True)
@given(st.binary(max_size=200))
def test_arbitrary_bytes(data):
    for d in (data, reseal(b"MBVP\x02" + data[:1] + b"\0\0\0\0" + data[1:] + b"\0\0\0\0")):
        try:
            decode_message(d)
        except ProtocolError:
            pass


def test_parameter_decoder_raises_only_protocol_error_and_recovers():
    info, streams = sessions()
    walkers = [Walker(info, stream) for stream in streams]
    rng = np.random.default_rng(3)
    outcome = {"unplaced": 0, "rejected": 0, "decoded": 0}
    for k in range(N_FRAMES):
        w = walkers[k % 2]
        i = w.advance(int(rng.integers(0, 4)))                 # decoders in every state: fresh, mid-GOP, waiting
        msg, seq0 = w.stream.messages[i], w.stream.coded[w.stream.frames_of(i).start].seq
        silence = min(float(rng.exponential(1.0)), 4.0) if rng.random() < 0.3 else 0.0   # widens the candidates
        now = w.time(i) + silence
        try:
            if k % 2:                    # the check made valid again: the entropy decoder must catch the rest
                count = msg.count if rng.random() < 0.9 else int(rng.integers(1, 9))
                bad = decode_message(encode_message(FramesMessage.make(info.epoch, seq0, count,
                                                                       mutate(rng, msg.coded)[:1024])))
            else:
                bad = decode_message(mutate(rng, encode_message(msg)))
            if isinstance(bad, FramesMessage):
                seq = w.dec.resolve(bad, now)
                if seq is None:
                    outcome["unplaced"] += 1
                else:
                    check_entries(info, bad, seq, w.dec.decode(bad, seq))
                    outcome["decoded"] += 1
        except ProtocolError:
            outcome["rejected"] += 1
        w.recover(now + 0.04)
    print(f"resolve + decode on {N_FRAMES} mutated frames messages:", outcome)
    assert min(outcome.values()) > N_FRAMES // 10


def test_random_payloads_with_a_valid_check_rarely_pass_as_parameters():
    """Random coded bytes (1..16) in a message whose CRC-8 holds, at a decoder in step (mid-GOP) and at one
    waiting for an intra frame (3 messages missed): what the entropy decoder's own checks (bounded prefixes,
    value limits, canonical and fully consumed bytes, the intra period, the stated number) let through."""
    info, (stream, _) = sessions()
    w = Walker(info, stream)
    rng = np.random.default_rng(4)
    passed = {state: np.zeros((17, 2), int) for state in ("in step", "waiting")}   # per length: [decoded, tried]
    for k in range(N_PAYLOADS):
        state = "in step" if k % 2 else "waiting"
        i = w.advance(1 + int(rng.integers(0, 3)))
        if stream.coded[i].kind is FrameKind.INTRA:
            i = w.advance(1)
        if state == "waiting":
            w.i = i = i + 3
        n = 1 + (k // 2) % 16
        bad = FramesMessage.make(info.epoch, stream.coded[i].seq, 1, rng.bytes(n))
        passed[state][n, 1] += 1
        try:
            entries = w.dec.decode(bad, w.dec.resolve(bad, w.time(i)))
            passed[state][n, 0] += entries[0].q is not None
        except ProtocolError:
            pass
        w.recover(w.time(i))
    rate = {s: (p[1:9, 0].sum() / p[1:9, 1].sum(), p[9:, 0].sum() / p[9:, 1].sum()) for s, p in passed.items()}
    print("random payloads with a valid check decoded as parameters (1-8 bytes, 9-16 bytes):", rate,
          "per length:", (passed["in step"][1:, 0] / passed["in step"][1:, 1]).round(3).tolist())
    assert rate["waiting"] == (0.0, 0.0)                     # a predicted frame without its model: never
    assert 0.85 < rate["in step"][0] < 0.95                  # README: 90 % of 1-8 bytes
    assert 0.1 < rate["in step"][1] < 0.3                    # 20 %
    late = passed["in step"][14:]                            # ... a few in a thousand from 14 on (what an
    assert late[:, 0].sum() <= 0.01 * late[:, 1].sum()       # encoder's report after the frames can take up)


def test_texture_decoder_raises_only_protocol_error():
    info, streams = sessions()
    textures, _ = valid_messages(info, streams)
    rng = np.random.default_rng(5)

    def variant(k):
        texture = textures[k % 2]
        return type(texture)(texture.epoch, int(rng.choice([1, 2])) if k % 10 == 0 else texture.codec,
                             texture.width, texture.height, mutate(rng, texture.data))
    assert_pictures_decode_or_refuse(variant, N_TEXTURES, (32, 32, 3))
    for t in textures:
        assert decode_texture(decode_message(encode_message(t))).shape == (32, 32, 3)


def test_appearance_picture_decoder_raises_only_protocol_error():
    good = appearance_message()
    rng = np.random.default_rng(6)

    def variant(k):     # one mode too few now and then: the picture no longer matches its tiles
        return AppearanceMessage(good.epoch, good.number, good.first_seq, good.codec, good.width, good.height,
                                 good.gains[:2 - (k % 7 == 0)], mutate(rng, good.data))
    assert_pictures_decode_or_refuse(variant, N_TEXTURES // 4, (16, 48, 3))
    assert decode_texture(decode_message(encode_message(good))).shape == (16, 48, 3)


def assert_pictures_decode_or_refuse(variant, n: int, shape) -> None:
    """n mutated messages `variant(k)` through the envelope and decode_texture: each decodes to an image of
    `shape` or raises ProtocolError (nothing else), and both happen."""
    decoded = rejected = 0
    for k in range(n):
        try:
            img = decode_texture(decode_message(encode_message(variant(k))))
            assert img.shape == shape and img.dtype == np.uint8
            decoded += 1
        except ProtocolError:
            rejected += 1
    assert rejected > 0 and decoded > 0


def test_the_fuzzing_feeds_at_least_10_5_inputs_to_the_v2_decoders():
    assert N_MESSAGES + N_RANDOM + N_FRAMES + N_PAYLOADS + 300 >= 100_000
