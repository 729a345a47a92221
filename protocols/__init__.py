"""The wire: key expressions, message types, msgpack codec, JSON Schemas, and
the task vocabulary shared by every process."""

from .codec import Header, decode, decode_header, encode, json_schema
from .errors import ProtocolError
from .keys import Keys

__all__ = ["Header", "Keys", "ProtocolError", "decode", "decode_header", "encode", "json_schema"]
