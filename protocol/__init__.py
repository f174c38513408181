"""The wire protocol between encoder and decoder: messages, quantisation, entropy coding, MPEG-4 FAPs.

Paper Sec. II (model-based coding transmits animation parameters) and the MPEG-4 FAP link of Sec. IV;
the byte-level specification is protocol/README.md. Zenoh sessions live in protocol/session.py.
"""
from protocol.keys import MessageKind, SessionKeys, session_keys
from protocol.messages import (MAGIC, MAX_BUNDLE, VERSION, AppearanceMessage, FramesMessage, InfoMessage, Packet, ProtocolError,
                               SceneMessage, StatsMessage, TextureMessage, check_info, decode_message, encode_message,
                               encode_packet, message_type, new_epoch)
from protocol.parameter_coder import FrameKind, ParameterDecoder, ParameterEncoder
from protocol.quantiser import Quantiser, QuantiserEntry

__all__ = [
    "decode_message", "encode_message", "encode_packet", "ProtocolError", "check_info", "message_type", "new_epoch",
    "InfoMessage", "TextureMessage", "SceneMessage", "AppearanceMessage", "FramesMessage", "StatsMessage", "Packet", "MessageKind", "MAGIC", "VERSION",
    "MAX_BUNDLE", "FrameKind", "ParameterEncoder", "ParameterDecoder", "Quantiser", "QuantiserEntry", "SessionKeys",
    "session_keys",
]
