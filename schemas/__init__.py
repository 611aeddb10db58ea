"""The wire contract of Active AMPS: messages, key expressions, codec and protocol version.

Every service imports this package and no other service.
"""

from schemas.codec import DecodeError, ProtocolVersionError, decode, decode_any, encode
from schemas.keys import Keys, check_id
from schemas.messages import *  # noqa: F403
from schemas.messages import ALL_MESSAGES, Message
from schemas.version import PROTOCOL_VERSION

__all__ = [
    "ALL_MESSAGES",
    "PROTOCOL_VERSION",
    "DecodeError",
    "Keys",
    "Message",
    "ProtocolVersionError",
    "check_id",
    "decode",
    "decode_any",
    "encode",
]
