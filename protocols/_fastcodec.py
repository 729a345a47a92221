"""The codec's fast path: msgspec (C) encoding, decoding and validation.

:mod:`protocols.codec` tries these first and falls back to its own Python
path whenever they decline (return None) or msgspec refuses a payload, so
that every error is still raised - with the same wording - by the Python
path, and the fast path only ever has to *accept* exactly what the Python
path accepts and build the same message.

Decoding a payload takes two msgspec passes, both in C: one into
:class:`~protocols.codec.Header` (a Struct whose fields are renamed to the
wire's header keys), one straight into the message dataclass. For the second
to validate as well as build, the first use of a type rewrites its
``__annotations__`` to ``Annotated[T, msgspec.Meta(...)]`` forms that carry
the F() constraints (ranges, choices, max_len, finiteness); the dataclass's
fields, ``typing.get_type_hints`` without extras and the type checker see the
plain types as before. Encoding lets msgspec write the
dataclass's fields and splices the five header entries in front, which gives
the same bytes as the Python path.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Callable
from typing import Annotated, Any, Literal

import msgspec

from . import codec

FMAX = 1.7976931348623157e308
"""Largest finite float: bounds of ±FMAX refuse inf and NaN, as the Python path does."""

_ONE: dict[type, msgspec.msgpack.Decoder[Any]] = {}
_CONSTRAINED: set[type] = set()
_PYTHON_ONLY: set[type] = set()
_PREFIX: dict[type, tuple[bytes, int]] = {}
_ENC = msgspec.msgpack.Encoder()
_STAMP_KEY = b"\xa6_stamp"  # msgpack fixstr keys
_SRC_KEY = b"\xa4_src"
_encode = _ENC.encode


_HEADER = msgspec.msgpack.Decoder(codec.Header)


def _annotation(tp: Any, meta: dict[str, Any]) -> Any:
    """The msgspec type of one field: the Python path's checker, as a type."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    lo, hi, choices = meta.get("lo"), meta.get("hi"), meta.get("choices")
    max_len = meta.get("max_len") or codec.DEFAULT_MAX_LEN
    if tp is bool:
        return bool
    if tp is int:
        if choices is not None:
            return Literal[tuple(choices)]  # the range check cannot widen a choice
        kw: dict[str, Any] = {}
        if lo is not None:
            kw["ge"] = math.ceil(lo)
        if hi is not None:
            kw["le"] = math.floor(hi)
        return Annotated[int, msgspec.Meta(**kw)] if kw else int
    if tp is float:
        if meta.get("nan"):  # NaN is allowed: a range would refuse it, so the Python path decides
            kw = {}
            if lo is not None:
                kw["ge"] = lo
            if hi is not None:
                kw["le"] = hi
            return Annotated[float, msgspec.Meta(**kw)] if kw else float
        return Annotated[
            float,
            msgspec.Meta(ge=-FMAX if lo is None else max(lo, -FMAX), le=FMAX if hi is None else min(hi, FMAX)),
        ]
    if tp is str:
        if choices is not None:
            return Literal[tuple(choices)]
        return Annotated[str, msgspec.Meta(max_length=max_len)]
    if tp is bytes:
        return Annotated[bytes, msgspec.Meta(max_length=max_len)]
    inner_meta = {k: v for k, v in meta.items() if k != "max_len"}
    if origin is tuple:
        return Annotated[tuple[_annotation(args[0], inner_meta), ...], msgspec.Meta(max_length=max_len)]  # type: ignore[misc]
    if origin is dict:
        return Annotated[dict[str, _annotation(args[1], inner_meta)], msgspec.Meta(max_length=max_len)]  # type: ignore[misc]
    if isinstance(tp, type) and tp in codec._SPECS:
        _constrain(tp)
        return tp
    raise TypeError(f"no fast path for {tp!r}")


def _constrain(cls: type) -> None:
    """Give a message type's annotations the msgspec form of its F() constraints (once)."""
    if cls in _CONSTRAINED:
        return
    hints = typing.get_type_hints(cls)
    new = {f.name: _annotation(hints[f.name], dict(f.metadata) if f.metadata else {}) for f in dataclasses.fields(cls)}
    cls.__annotations__.update(new)  # all or nothing: _annotation raised before any change
    _CONSTRAINED.add(cls)


def _decoder(cls: type) -> msgspec.msgpack.Decoder[Any] | None:
    """The validating decoder of a type, or None if it always takes the Python path."""
    dec = _ONE.get(cls)
    if dec is not None:
        return dec
    if cls in _PYTHON_ONLY:
        return None
    spec = codec._SPECS[cls]
    try:
        if len(codec.REGISTRY.get(spec.schema, {})) != 1:
            raise TypeError("several versions of one schema: the Python path tells them apart")
        _constrain(cls)
        dec = msgspec.msgpack.Decoder(cls)
    except Exception:  # e.g. a field type msgspec cannot express
        _PYTHON_ONLY.add(cls)
        return None
    _ONE[cls] = dec
    return dec


def decode_header(payload: Any) -> codec.Header | None:
    """The header, or None to let the Python path decide (and raise)."""
    try:
        h = _HEADER.decode(payload)
    except Exception:
        return None
    versions = codec.REGISTRY.get(h.schema)
    if versions is None or h.version not in versions:
        return None
    return h


def decode(payload: Any, expected: type | None) -> tuple[codec.Header, Any] | None:
    """(header, message), or None to let the Python path decide (and raise)."""
    h = decode_header(payload)
    if h is None:
        return None
    cls = codec.REGISTRY[h.schema][h.version].cls
    if expected is not None and cls is not expected:
        return None
    dec = _decoder(cls)
    if dec is None:
        return None
    try:
        return h, dec.decode(payload)
    except Exception:
        return None


def typed_decoder(cls: type) -> Callable[[bytes], tuple[codec.Header, Any] | None] | None:
    """:func:`decode` for one expected type with its lookups done once, or None if the type
    always takes the Python path. The returned function gives None when the payload is of
    another schema or version, and raises (msgspec's errors) when it does not validate."""
    dec = _decoder(cls)
    if dec is None:
        return None
    spec = codec._SPECS[cls]
    schema, version = spec.schema, spec.version
    header, body = _HEADER.decode, dec.decode

    def fast(payload: bytes) -> tuple[codec.Header, Any] | None:
        h = header(payload)
        if h.schema == schema and h.version == version:  # registered, and the only version: _decoder
            return h, body(payload)
        return None

    return fast


def encode(msg: Any, spec: codec.Spec, seq: int, stamp_ns: int, src: str) -> bytes | None:
    """The same bytes as the Python path, or None if msgspec cannot write a value.

    The map's header (entry count, ``_schema``, ``_v`` and the ``_seq`` key)
    is made once per type; the three varying header values are written
    between fixed key bytes, and the message's own entries (msgspec's map of
    the dataclass, less its map header) follow.
    """
    cls = spec.cls
    pre = _PREFIX.get(cls)
    if pre is None:
        n = len(spec.names) + 5
        head = bytes([0x80 | n]) if n <= 15 else b"\xde" + n.to_bytes(2, "big")
        body_skip = 1 if n - 5 <= 15 else 3
        pre = (head + _encode({"_schema": spec.schema, "_v": spec.version, "_seq": 0})[1:-1], body_skip)
        _PREFIX[cls] = pre
    try:
        body = _encode(msg)
        return b"".join((pre[0], _encode(seq), _STAMP_KEY, _encode(stamp_ns), _SRC_KEY, _encode(src), body[pre[1] :]))
    except Exception:
        return None
