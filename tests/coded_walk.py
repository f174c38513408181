"""Shared test material: a coded parameter stream of a smooth random walk, one frame per frames message, made
with the real protocol coder (for the decoder's receiving tests; no network)."""
import numpy as np

from protocol.messages import InfoMessage, encode_message
from protocol.parameter_coder import ParameterEncoder

T0 = 1_000_000_000                     # frame 0's capture time (ns); frames 40 ms apart


def coded_walk(aus, n, period, seed=0, sigma=0.01, epoch=None):
    """(info, info bytes, [(frames message bytes, dequantised parameters)] for n frames): a random walk of
    `sigma` per frame in every parameter, 64x48 at 25 fps, intra every `period` frames, no texture."""
    info = InfoMessage.create(tuple(aus), (64, 48), 25.0, intra_period=period, texture_size=(0, 0), epoch=epoch,
                              first_capture_ns=T0)
    enc = ParameterEncoder(info)
    rng = np.random.default_rng(seed)
    x = np.zeros(info.n_params)
    frames = []
    for i in range(n):
        x = x + rng.normal(0, sigma, x.shape)
        q = info.quantiser.quantise(x)
        enc.add(q, T0 + 40_000_000 * i)
        frames.append((encode_message(enc.flush()), info.quantiser.dequantise(q)))
    return info, encode_message(info), frames
