"""The codec's fast path: msgspec (C) encoding, decoding and validation.

:mod:`protocols.codec` tries these first and falls back to its own Python
path whenever they decline (return None) or msgspec refuses a payload, so
that every error is still raised - with the same wording - by the Python
path, and the fast path only ever has to *accept* exactly what the Python
path accepts and build the same message.

Decoding a payload takes two msgspec passes: one into a generated
``msgspec.Struct`` of the type (header fields included, ``_schema`` and
``_v`` as literals) whose annotations carry the F() constraints (ranges, choices,
max_len, finiteness), which validates; one into the dataclass itself, which
builds the message. Both run in C. Encoding lets msgspec write the
dataclass's fields and splices the five header entries in front, which gives
the same bytes as the Python path.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Annotated, Any, Literal

import msgspec

from . import codec

FMAX = 1.7976931348623157e308
"""Largest finite float: bounds of ±FMAX refuse inf and NaN, as the Python path does."""

_STRUCTS: dict[tuple[type, bool], Any] = {}
_CHECK: dict[type, msgspec.msgpack.Decoder[Any]] = {}
_BUILD: dict[type, msgspec.msgpack.Decoder[Any]] = {}
_PREFIX: dict[type, tuple[bytes, int]] = {}
_PYTHON_ONLY: set[type] = set()
_ENC = msgspec.msgpack.Encoder()
_encode = _ENC.encode


class _Hdr(msgspec.Struct):
    schema: str = msgspec.field(name="_schema")
    v: int = msgspec.field(name="_v")
    seq: Annotated[int, msgspec.Meta(ge=0)] = msgspec.field(name="_seq")
    stamp: Annotated[int, msgspec.Meta(ge=0)] = msgspec.field(name="_stamp")
    src: str = msgspec.field(name="_src")


_HDR = msgspec.msgpack.Decoder(_Hdr)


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
        return _struct(tp, header=False)
    raise TypeError(f"no fast path for {tp!r}")


def _struct(cls: type, *, header: bool) -> Any:
    """The validating Struct of a message type (with the header fields when ``header``)."""
    key = (cls, header)
    got = _STRUCTS.get(key)
    if got is not None:
        return got
    spec = codec._SPECS[cls]
    hints = typing.get_type_hints(cls)
    fields: list[Any] = []
    for f in dataclasses.fields(cls):
        meta = dict(f.metadata) if f.metadata else {}
        ann = _annotation(hints[f.name], meta)
        if f.default is dataclasses.MISSING:
            fields.append((f.name, ann))
        else:
            fields.append((f.name, ann, f.default))
    opts: dict[str, Any] = {"kw_only": True}
    if header:
        fields += [  # required, unlike a msgspec tag, which a single-type decoder lets go missing
            ("h_schema", Literal[spec.schema], msgspec.field(name="_schema")),
            ("h_v", Literal[spec.version], msgspec.field(name="_v")),
            ("h_seq", Annotated[int, msgspec.Meta(ge=0)], msgspec.field(name="_seq")),
            ("h_stamp", Annotated[int, msgspec.Meta(ge=0)], msgspec.field(name="_stamp")),
            ("h_src", str, msgspec.field(name="_src")),
        ]
    s = msgspec.defstruct(f"Wire{cls.__name__}", fields, **opts)
    _STRUCTS[key] = s
    return s


def _decoders(cls: type) -> tuple[msgspec.msgpack.Decoder[Any], msgspec.msgpack.Decoder[Any]] | None:
    """(validating decoder, building decoder) of a type, or None if it always takes the Python path."""
    check = _CHECK.get(cls)
    if check is not None:
        return check, _BUILD[cls]
    if cls in _PYTHON_ONLY:
        return None
    spec = codec._SPECS[cls]
    try:
        if len(codec.REGISTRY.get(spec.schema, {})) != 1:
            raise TypeError("several versions of one schema: the Python path tells them apart")
        check = msgspec.msgpack.Decoder(_struct(cls, header=True))
        build: msgspec.msgpack.Decoder[Any] = msgspec.msgpack.Decoder(cls)
    except Exception:  # e.g. a field type msgspec cannot express
        _PYTHON_ONLY.add(cls)
        return None
    _CHECK[cls] = check
    _BUILD[cls] = build
    return check, build


def decode_header(payload: Any) -> codec.Header | None:
    """The header, or None to let the Python path decide (and raise)."""
    try:
        h = _HDR.decode(payload)
    except Exception:
        return None
    versions = codec.REGISTRY.get(h.schema)
    if versions is None or h.v not in versions:
        return None
    return codec.Header(h.schema, h.v, h.seq, h.stamp, h.src)


def decode(payload: Any, expected: type | None) -> tuple[codec.Header, Any] | None:
    """(header, message), or None to let the Python path decide (and raise)."""
    if expected is not None:  # one pass validates the header too: the Struct holds it
        decs = _decoders(expected)
        if decs is None:
            return None
        try:
            s = decs[0].decode(payload)
            msg = decs[1].decode(payload)
        except Exception:
            return None
        spec = codec._SPECS[expected]
        return codec.Header(spec.schema, spec.version, s.h_seq, s.h_stamp, s.h_src), msg
    header = decode_header(payload)
    if header is None:
        return None
    cls = codec.REGISTRY[header.schema][header.version].cls
    if expected is not None and cls is not expected:
        return None
    decs = _decoders(cls)
    if decs is None:
        return None
    try:
        decs[0].decode(payload)
        msg = decs[1].decode(payload)
    except Exception:
        return None
    return header, msg


def encode(msg: Any, spec: codec.Spec, seq: int, stamp_ns: int, src: str) -> bytes | None:
    """The same bytes as the Python path, or None if msgspec cannot write a value."""
    cls = spec.cls
    pre = _PREFIX.get(cls)
    if pre is None:
        n = len(spec.names) + 5
        head = bytes([0x80 | n]) if n <= 15 else b"\xde" + n.to_bytes(2, "big")
        body_skip = 1 if n - 5 <= 15 else 3
        pre = (head + _encode({"_schema": spec.schema, "_v": spec.version})[1:], body_skip)
        _PREFIX[cls] = pre
    try:
        body = _encode(msg)
        tail = _encode({"_seq": seq, "_stamp": stamp_ns, "_src": src})
    except Exception:
        return None
    return pre[0] + tail[1:] + body[pre[1] :]
