"""The one-time face texture: cut from a frame at the model's vertices into standard texture space, compressed
into the texture message, and decoded again - exactly what the decoder will draw with (Sec. II, Fig. 1;
texture space of Sec. VI.A). The session's first texture and every refresh go through here.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.texture_space import CURRENT_CONVENTION
from common.warp import extract_texture
from protocol.messages import Packet, TextureMessage, encode_packet
from protocol.texture import decode_texture, encode_texture

TEXTURE_SIZE = (256, 256)


@dataclass(frozen=True)
class CapturedTexture:
    """A texture ready to send: the message, its packet, and its decoded image (the decoder's copy)."""

    message: TextureMessage
    packet: Packet
    decoded: np.ndarray


def capture_texture(frame: np.ndarray, vertices: np.ndarray, epoch: int, size=TEXTURE_SIZE,
                    codec: str | None = None) -> CapturedTexture:
    """The face of `frame` at projected `vertices` (113, 2) as the texture message of encoder `epoch`, in the
    current texture convention (common.texture_space; the analysis-by-synthesis renders with the same) and
    picture `codec` (None: protocol.texture.picture_codec)."""
    message = encode_texture(extract_texture(frame, vertices, size, CURRENT_CONVENTION)[0], epoch, codec,
                             convention=CURRENT_CONVENTION)
    return CapturedTexture(message, encode_packet(message), decode_texture(message))
