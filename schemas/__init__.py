"""Message schemas and key expressions: the one definition of every stream.

    from schemas import keys, messages, encode, decode
    payload = encode(messages.Imu(...))
    msg = decode(keys.IMU.key(), payload)   # raises SchemaError naming key and field
"""

from schemas.codec import Header, Message, SchemaError, decode_as, encode, peek_header, to_plain
from schemas.keys import type_for


def decode(key: str, payload: bytes) -> Message:
    """Decode a payload received on ``key``; SchemaError for an unknown key or a malformed payload."""
    cls = type_for(key)
    if cls is None:
        raise SchemaError(key, "<key>", "no message type is defined for this key expression")
    return decode_as(cls, payload, key)


__all__ = ["Header", "Message", "SchemaError", "decode", "decode_as", "encode", "peek_header", "to_plain"]
