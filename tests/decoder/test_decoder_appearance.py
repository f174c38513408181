"""The appearance message at the decoder (protocol/README.md, "appearance"): from its first frame on, each frame's
coefficients weigh the model's modes and the texture they make is drawn; a withdrawal brings the one-time texture
back; a model with more modes than the session declares, or older than the one held, is rejected with its reason
while the decoder carries on - real messages, real rendering, no network."""
import numpy as np

from common.appearance import AppearanceModel
from decoder.codec import AppearanceArrived, Decoder, RenderedFrame
from protocol.messages import AppearanceMessage, InfoMessage, encode_message
from protocol.parameter_coder import ParameterEncoder
from protocol.texture import encode_appearance, encode_texture

SIZE, T = 128, 16
GREY, BRIGHT = 100, 180


def messages():
    """info (1 appearance coefficient), a grey texture, a model (mean GREY, one mode adding 10 per unit) in force
    from frame 2, its withdrawal from frame 5, and frames 0..6 whose coefficient is 0, 0, 0, 8, 8, 8, 8."""
    info = InfoMessage.create(("jaw_drop",), (SIZE, SIZE), 25.0, texture_size=(T, T), appearance_modes=1, epoch=7)
    tex = encode_texture(np.full((T, T, 3), GREY, np.uint8), 7, codec="jpeg", quality=95)
    model = AppearanceModel(np.full((T, T, 3), GREY, np.float32), np.full((1, T, T, 3), 10.0, np.float32))
    appearance = encode_appearance(model.picture(), 7, 0, 2, model.gains(), codec="jpeg", quality=95)
    withdrawal = AppearanceMessage(7, 1, 5, 0, 0, 0, ())
    coder = ParameterEncoder(info)
    frames = []
    for i, c in enumerate((0, 0, 0, 8, 8, 8, 8)):
        coder.add(np.array([0, 0, 0, 0, 0, 0, 0, c]), 10**9 + 40_000_000 * i)
        frames.append(encode_message(coder.flush()))
    return info, [encode_message(info), encode_message(tex), encode_message(appearance)], frames, \
        encode_message(withdrawal)


def face_level(shown: RenderedFrame) -> float:
    return float(np.median(shown.rgb[shown.mask][:, 1]))


def test_the_model_draws_from_its_first_frame_and_its_withdrawal_brings_the_texture_back():
    info, setup, frames, withdrawal = messages()
    with Decoder() as dec:
        out = [x for m in setup + frames[:4] + [withdrawal] + frames[4:] for x in dec.decode(m)] + dec.flush()
        report = dec.report
    arrived = [x for x in out if isinstance(x, AppearanceArrived)]
    assert [(a.number, a.first_seq, a.model is None) for a in arrived] == [(0, 2, False), (1, 5, True)]
    shown = {x.frame.seq: x for x in out if isinstance(x, RenderedFrame)}
    assert sorted(shown) == list(range(7))
    levels = {s: face_level(r) for s, r in shown.items()}
    assert all(abs(levels[s] - GREY) <= 3 for s in (0, 1, 2, 5, 6)), levels      # texture, mean, texture again
    assert all(abs(levels[s] - BRIGHT) <= 4 for s in (3, 4)), levels             # mean + 8 x 10
    assert np.array_equal(shown[3].frame.appearance, [8.0]) and not report.rejected


def test_a_model_the_session_did_not_declare_or_an_older_one_is_rejected_and_decoding_goes_on():
    info, setup, frames, withdrawal = messages()
    model = AppearanceModel(np.full((T, T, 3), GREY, np.float32), np.full((2, T, T, 3), 10.0, np.float32))
    too_many = encode_message(encode_appearance(model.picture(), 7, 3, 2, model.gains(), codec="jpeg", quality=95))
    with Decoder() as dec:
        out = [x for m in setup + [withdrawal, setup[2], too_many] + frames for x in dec.decode(m)] + dec.flush()
        reasons = dict(dec.report.rejected)
    assert any("older than appearance 1" in r for r in reasons), reasons
    assert any("model of 2 modes for a session of 1" in r for r in reasons), reasons
    assert len([x for x in out if isinstance(x, RenderedFrame)]) == 7
