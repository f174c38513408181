"""The scenes as one AV1 chain (protocol.scene_video): the decoder's copy is the encoder's bit for bit, a refresh
pays only for what changed, scenes decode in the order they are predicted in whatever order they come, and
malformed ones raise ProtocolError only."""
import random

import numpy as np
import pytest

from common.quality import psnr
from protocol.messages import (CODEC_AV1, ProtocolError, SceneMessage, decode_message, encode_message)
from protocol.scene_video import SceneChainEncoder, SceneDecoder, av1_dimensions, available, start_chain
from protocol.session import _scene_chain
from protocol.texture import encode_scene

pytestmark = pytest.mark.skipif(not available(), reason="this PyAV has no SVT-AV1 encoder or dav1d decoder")

W, H = 96, 64
POSE = (0.0,) * 6


def room(shift=0, seed=0):
    """A smooth 'room' with a textured square (a body) moved `shift` pixels right."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:H, 0:W]
    img = np.stack([60 + x, 80 + y, 120 + (x + y) // 2], -1).astype(np.float64)
    patch = np.repeat(np.repeat(rng.integers(40, 215, (6, 6, 1)), 4, 0), 4, 1)    # 4 x 4 grey blocks
    img[20:44, 10 + shift:34 + shift] = patch
    return np.clip(img, 0, 255).astype(np.uint8)


def chain_messages(images, qp=30, epoch=1, first=0):
    chain = SceneChainEncoder(W, H, qp)
    out = []
    for k, img in enumerate(images):
        data, decoded = chain.encode(img)
        out.append((SceneMessage(epoch, (first + k) & 0xFFFF, CODEC_AV1, W, H, POSE, data, 10 * k, first), decoded))
    chain.close()
    return out


def test_the_decoder_has_the_encoders_copy_and_a_refresh_costs_what_changed():
    images = [room(0), room(4), room(8)]
    sent = chain_messages(images)
    scenes = SceneDecoder()
    for (msg, mine), img in zip(sent, images):
        ((back, theirs),) = scenes.offer(decode_message(encode_message(msg)))
        assert back == msg and np.array_equal(theirs, mine)            # bit for bit, through the envelope
        assert psnr(img, theirs) > 30
    key, refreshes = sent[0][0], [m for m, _ in sent[1:]]
    assert av1_dimensions(key.data) == (W, H) and all(av1_dimensions(m.data) is None for m in refreshes)
    still = encode_scene(images[1], 1, 1, POSE, "webp", target_psnr=psnr(images[1], sent[1][1]))
    assert all(len(m.data) < len(still.data) / 2 for m in refreshes)     # the room is not coded again


def test_the_key_reaches_its_target_with_the_fewest_bytes():
    img = room(0, seed=3)
    mask = np.ones((H, W), bool)
    chain, data, decoded = start_chain(img, mask, 36.0)
    coarser = SceneChainEncoder(W, H, chain.qp + 1)
    worse = psnr(img, coarser.encode(img)[1], mask)
    coarser.close()
    assert psnr(img, decoded, mask) >= 36.0 and (worse < 36.0 or chain.qp == 63)
    again, decoded2 = chain.encode(room(2, seed=3))                    # the chosen trial goes on as the chain
    assert av1_dimensions(again) is None and decoded2.shape == (H, W, 3)
    chain.close()


def test_scenes_decode_in_the_order_they_are_predicted_in():
    sent = chain_messages([room(s) for s in (0, 2, 4, 6)], first=65534)        # numbers wrap: 65534 .. 1
    m = [msg for msg, _ in sent]
    scenes = SceneDecoder()
    assert scenes.offer(m[2]) == [] and scenes.offer(m[1]) == [] and scenes.waiting    # the key not here yet
    got = scenes.offer(m[0])
    assert [x.number for x, _ in got] == [65534, 65535, 0] and not scenes.waiting
    for (x, image), (_, mine) in zip(got, sent):
        assert np.array_equal(image, mine)
    assert scenes.offer(m[1]) == [] and scenes.offer(m[0]) == []        # the chain again (a query's replies)
    assert [x.number for x, _ in scenes.offer(m[3])] == [1]
    later = chain_messages([room(10), room(12)], first=5)               # a newer key: the old chain is done
    assert scenes.offer(later[1][0]) == []
    assert [x.number for x, _ in scenes.offer(later[0][0])] == [5, 6]
    with pytest.raises(ProtocolError, match="scene 1 is older than scene 6"):
        scenes.offer(m[3])
    still = encode_scene(room(1), 1, 7, POSE, "webp", quality=80)        # a still picture stands alone
    assert [x.number for x, _ in scenes.offer(still)] == [7]
    assert scenes.offer(chain_messages([room(0), room(3)], first=6)[1][0]) == []     # older than 7: dropped


def test_a_scene_from_another_chain_or_with_a_false_size_is_refused():
    a = chain_messages([room(0), room(2)])
    b = chain_messages([room(5), room(7)])
    scenes = SceneDecoder()
    scenes.offer(a[0][0])
    impostor = SceneMessage(1, 1, CODEC_AV1, W, H, POSE, b[1][0].data, 0, key=0xFFFF)    # key 65535, not 0
    with pytest.raises(ProtocolError, match="does not continue the chain"):
        scenes.offer(impostor)
    liar = SceneMessage(1, 5, CODEC_AV1, W * 2, H, POSE, a[0][0].data, 0, 5)
    with pytest.raises(ProtocolError, match=r"AV1 key scene declares \(96, 64\), the message 192x64"):
        SceneDecoder().offer(liar)
    bare = SceneMessage(1, 5, CODEC_AV1, W, H, POSE, a[1][0].data, 0, 5)      # an inter frame posing as a key
    with pytest.raises(ProtocolError, match="without its sequence header"):
        SceneDecoder().offer(bare)


def test_mutated_av1_scenes_raise_protocol_error_only():
    """3000 mutated key frames and refreshes through the decoder: each gives images of the declared size or a
    ProtocolError, nothing else."""
    sent = chain_messages([room(0), room(3)])
    key, refresh = sent[0][0], sent[1][0]
    rng = random.Random(7)
    outcomes = {"decoded": 0, "refused": 0}
    for k in range(3000):
        target = key if k % 2 == 0 else refresh
        data = bytearray(target.data)
        for _ in range(rng.randint(1, 6)):
            op = rng.random()
            if op < 0.6:
                data[rng.randrange(len(data))] = rng.randrange(256)
            elif op < 0.8:
                del data[rng.randrange(len(data)):][:rng.randint(1, 16)]
            else:
                data[rng.randrange(len(data) + 1):0] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 8)))
        if not data:
            data = bytearray(b"\x00")
        scenes = SceneDecoder()
        try:
            if target is refresh:
                scenes.offer(key)
            msg = SceneMessage(1, target.number, CODEC_AV1, W, H, POSE, bytes(data), 0, 0)
            got = scenes.offer(msg)
            assert all(image.shape == (H, W, 3) and image.dtype == np.uint8 for _, image in got)
            outcomes["decoded"] += 1
        except ProtocolError:
            outcomes["refused"] += 1
    assert outcomes["refused"] > 100 and outcomes["decoded"] > 100      # both paths were exercised


def test_the_publisher_serves_the_chain_from_its_key():
    sent = [encode_message(m) for m, _ in chain_messages([room(0), room(2), room(4)])]
    chain = []
    for data in sent:
        chain = _scene_chain(chain, data)
    assert chain == sent
    new_key = encode_message(chain_messages([room(9)], first=3)[0][0])
    assert _scene_chain(chain, new_key) == [new_key]
    other_epoch = encode_message(chain_messages([room(0), room(1)], epoch=2)[1][0])
    assert _scene_chain(chain, other_epoch) == [other_epoch]
    still = encode_message(encode_scene(room(1), 1, 4, POSE, "webp", quality=80))
    assert _scene_chain(chain, still) == [still]


def test_a_coarse_rim_makes_the_key_alone_finer():
    """start_chain's rim (where the face fades into the scene): when its PSNR lies more than RIM_SLACK_DB below the
    target, the key alone gets a finer quantiser; the chain's QP, the refreshes', stays what the rest asked for."""
    from protocol.scene_video import KEY_QINDEX_OFFSET, MIN_KEY_QINDEX_OFFSET, RIM_SLACK_DB
    rng = np.random.default_rng(5)
    img = room(0)
    band = np.zeros((H, W), bool)
    band[:, 70:86] = True
    img[band] = rng.integers(0, 255, (H * 16, 3))                        # a hard edge of colour noise
    mask = ~band                                                         # the rest sets the chain's QP
    plain, _, plain_decoded = start_chain(img, mask, 33.0)
    careful, _, decoded = start_chain(img, mask, 33.0, rim=band)
    assert careful.qp == plain.qp and plain.key_offset == KEY_QINDEX_OFFSET
    assert psnr(img, plain_decoded, band) < 33.0 - RIM_SLACK_DB           # the case the rim is for
    assert careful.key_offset < KEY_QINDEX_OFFSET
    assert psnr(img, decoded, band) > psnr(img, plain_decoded, band)
    assert psnr(img, decoded, band) >= 33.0 - RIM_SLACK_DB or careful.key_offset == MIN_KEY_QINDEX_OFFSET
    plain.close()
    careful.close()
