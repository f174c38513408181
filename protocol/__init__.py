"""The wire protocol between encoder and decoder: messages, quantisation, entropy coding, MPEG-4 FAPs.

Paper Sec. II (model-based coding transmits animation parameters) and the MPEG-4 FAP link of Sec. IV;
the byte-level specification is protocol/README.md. Zenoh sessions live in protocol/session.py.
"""
from protocol.keys import SessionKeys, session_keys
from protocol.messages import (FLAG_FACE_LOST, FLAG_INTRA, FLAG_TEXTURE_REFRESH_PENDING, MAGIC, VERSION, FrameMessage,
                               InfoMessage, ProtocolError, StatsMessage, TextureMessage, check_info, decode_message,
                               encode_message, message_type, new_epoch)
from protocol.parameter_coder import ParameterDecoder, ParameterEncoder
from protocol.quantiser import Quantiser, QuantiserEntry

__all__ = [
    "decode_message", "encode_message", "ProtocolError", "check_info", "message_type", "new_epoch",
    "InfoMessage", "TextureMessage", "FrameMessage", "StatsMessage", "MAGIC", "VERSION",
    "FLAG_INTRA", "FLAG_FACE_LOST", "FLAG_TEXTURE_REFRESH_PENDING",
    "ParameterEncoder", "ParameterDecoder", "Quantiser", "QuantiserEntry", "SessionKeys", "session_keys",
]
