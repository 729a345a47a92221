"""Frozen dataclass messages, their msgpack codec and their JSON Schemas.

A message type is a frozen dataclass decorated with :func:`message`, which
gives it a schema name and version and registers it. On the wire a message is
one msgpack map: the header keys ``_schema``, ``_v``, ``_seq``, ``_stamp``
(sender's wall clock, ns) and ``_src`` (publisher id), then one entry per
field. Field types are ``int``, ``float``, ``bool``, ``str``, ``bytes``,
``tuple[T, ...]`` of those or of nested messages, a nested message, and
``dict[str, float]``. Constraints come from :func:`F` metadata (``lo``/``hi``
ranges, ``max_len`` for strings, bytes and tuples, ``choices``,
``nan`` to allow non-finite floats).

:func:`decode` validates every field and raises exactly one
:class:`~protocols.errors.ProtocolError` naming key, type and field.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Annotated, Any, TypeVar, dataclass_transform

import msgpack
import msgspec

from .errors import ProtocolError

MAX_PAYLOAD = 8 * 1024 * 1024
"""Largest payload accepted by :func:`decode` (bytes)."""
DEFAULT_MAX_LEN = 4096
"""Largest tuple, string or bytes length when a field states none."""

HEADER_KEYS = ("_schema", "_v", "_seq", "_stamp", "_src")

T = TypeVar("T")
Checker = Callable[[Any], Any]


class _Bad(Exception):
    """Internal: a field failed validation (reason, dotted sub-field)."""

    def __init__(self, reason: str, sub: str = "") -> None:
        super().__init__(reason)
        self.reason = reason
        self.sub = sub


def F(
    *,
    default: Any = dataclasses.MISSING,
    lo: float | None = None,
    hi: float | None = None,
    max_len: int | None = None,
    choices: Iterable[Any] | None = None,
    nan: bool = False,
    doc: str = "",
) -> Any:
    """A dataclass field with wire constraints (see module docstring)."""
    meta = {
        "lo": lo,
        "hi": hi,
        "max_len": max_len,
        "choices": tuple(choices) if choices is not None else None,
        "nan": nan,
        "doc": doc,
    }
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=meta)
    if isinstance(default, (list, dict, set)):
        raise TypeError("mutable defaults are not allowed; use a tuple")
    return dataclasses.field(default=default, metadata=meta)


_HEADER_WIRE = {"schema": "_schema", "version": "_v", "seq": "_seq", "stamp_ns": "_stamp", "src": "_src"}


class Header(msgspec.Struct, frozen=True, gc=False, rename=_HEADER_WIRE):
    """What travels with every message: schema, version, sequence, stamp, source.

    A frozen msgspec Struct rather than a dataclass: one is built per message
    received, and the fast path decodes it straight from the payload (the
    ``rename`` maps each field to its wire key) in a tenth of the time a
    frozen dataclass takes to build.
    """

    schema: str
    version: int
    seq: Annotated[int, msgspec.Meta(ge=0)]
    stamp_ns: Annotated[int, msgspec.Meta(ge=0)]
    src: str


@dataclass(frozen=True, slots=True)
class Spec:
    """Compiled wire description of one message type."""

    cls: type
    schema: str
    version: int
    names: tuple[str, ...]
    checkers: tuple[Checker, ...]
    required: frozenset[str]
    json_schema: dict[str, Any]


REGISTRY: dict[str, dict[int, Spec]] = {}
_SPECS: dict[type, Spec] = {}


@dataclass_transform(frozen_default=True, field_specifiers=(dataclasses.field, F))
def message(schema: str, version: int = 1) -> Callable[[type[T]], type[T]]:
    """Class decorator: a frozen, slotted dataclass registered under ``schema``/``version``."""

    def wrap(cls: type[T]) -> type[T]:
        dc = dataclass(frozen=True, slots=True)(cls)
        spec = _compile(dc, schema, version)
        REGISTRY.setdefault(schema, {})[version] = spec
        _SPECS[dc] = spec
        dc.SCHEMA = schema  # type: ignore[attr-defined]
        dc.VERSION = version  # type: ignore[attr-defined]
        return dc

    return wrap


def spec_of(cls: type) -> Spec:
    try:
        return _SPECS[cls]
    except KeyError:
        raise TypeError(f"{cls.__name__} is not a registered message type") from None


# ---------------------------------------------------------------- compiling


def _compile(cls: type, schema: str, version: int) -> Spec:
    hints = typing.get_type_hints(cls)
    names: list[str] = []
    checkers: list[Checker] = []
    required: set[str] = set()
    props: dict[str, Any] = {
        "_schema": {"const": schema},
        "_v": {"const": version},
        "_seq": {"type": "integer", "minimum": 0},
        "_stamp": {"type": "integer", "minimum": 0},
        "_src": {"type": "string"},
    }
    for f in dataclasses.fields(cls):
        if f.name.startswith("_"):
            raise TypeError(f"{cls.__name__}.{f.name}: field names may not start with '_'")
        meta = dict(f.metadata) if f.metadata else {}
        tp = hints[f.name]
        names.append(f.name)
        checkers.append(_checker(tp, meta))
        props[f.name] = _json_type(tp, meta)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            required.add(f.name)
    js = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": schema,
        "description": (cls.__doc__ or "").strip().split("\n\n")[0],
        "type": "object",
        "properties": props,
        "required": list(HEADER_KEYS) + [n for n in names if n in required],
    }
    return Spec(cls, schema, version, tuple(names), tuple(checkers), frozenset(required), js)


def _checker(tp: Any, meta: dict[str, Any]) -> Checker:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    lo, hi = meta.get("lo"), meta.get("hi")
    choices = meta.get("choices")
    max_len = meta.get("max_len") or DEFAULT_MAX_LEN

    if tp is bool:

        def check_bool(v: Any) -> Any:
            if v is True or v is False:
                return v
            raise _Bad(f"expected bool, got {type(v).__name__}")

        return check_bool
    if tp is int:

        def check_int(v: Any) -> Any:
            if type(v) is not int:
                raise _Bad(f"expected int, got {type(v).__name__}")
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                raise _Bad(f"{v} out of range [{lo}, {hi}]")
            if choices is not None and v not in choices:
                raise _Bad(f"{v!r} not one of {list(choices)}")
            return v

        return check_int
    if tp is float:
        allow_nan = bool(meta.get("nan"))

        def check_float(v: Any) -> Any:
            t = type(v)
            if t is float:
                pass
            elif t is int:
                v = float(v)
            else:
                raise _Bad(f"expected float, got {t.__name__}")
            if not allow_nan and not math.isfinite(v):
                raise _Bad(f"{v} is not finite")
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                raise _Bad(f"{v} out of range [{lo}, {hi}]")
            return v

        return check_float
    if tp is str:

        def check_str(v: Any) -> Any:
            if type(v) is not str:
                raise _Bad(f"expected str, got {type(v).__name__}")
            if len(v) > max_len:
                raise _Bad(f"string of {len(v)} chars exceeds {max_len}")
            if choices is not None and v not in choices:
                raise _Bad(f"{v!r} not one of {list(choices)}")
            return v

        return check_str
    if tp is bytes:

        def check_bytes(v: Any) -> Any:
            if type(v) is not bytes:
                raise _Bad(f"expected bytes, got {type(v).__name__}")
            if len(v) > max_len:
                raise _Bad(f"{len(v)} bytes exceed {max_len}")
            return v

        return check_bytes
    if origin is tuple:
        if len(args) != 2 or args[1] is not Ellipsis:
            raise TypeError(f"only tuple[T, ...] is supported, not {tp}")
        inner = _checker(args[0], {k: v for k, v in meta.items() if k != "max_len"})

        def check_tuple(v: Any) -> Any:
            if type(v) is not list and type(v) is not tuple:
                raise _Bad(f"expected array, got {type(v).__name__}")
            if len(v) > max_len:
                raise _Bad(f"array of {len(v)} items exceeds {max_len}")
            out = []
            for i, item in enumerate(v):
                try:
                    out.append(inner(item))
                except _Bad as e:
                    raise _Bad(e.reason, f"[{i}]{e.sub}") from None
            return tuple(out)

        return check_tuple
    if origin is dict:
        if args[0] is not str:
            raise TypeError("only dict[str, V] is supported")
        inner = _checker(args[1], {k: v for k, v in meta.items() if k != "max_len"})

        def check_dict(v: Any) -> Any:
            if type(v) is not dict:
                raise _Bad(f"expected map, got {type(v).__name__}")
            if len(v) > max_len:
                raise _Bad(f"map of {len(v)} entries exceeds {max_len}")
            out = {}
            for k, item in v.items():
                if type(k) is not str:
                    raise _Bad(f"map key {k!r} is not a string")
                try:
                    out[k] = inner(item)
                except _Bad as e:
                    raise _Bad(e.reason, f"[{k!r}]{e.sub}") from None
            return out

        return check_dict
    if isinstance(tp, type) and tp in _SPECS:
        sub = _SPECS[tp]

        def check_nested(v: Any) -> Any:
            if type(v) is not dict:
                raise _Bad(f"expected map ({sub.schema}), got {type(v).__name__}")
            try:
                return _build(sub, v)
            except _Bad as e:
                raise _Bad(e.reason, f".{e.sub}" if e.sub else "") from None

        return check_nested
    raise TypeError(f"unsupported field type {tp!r}")


def _json_type(tp: Any, meta: dict[str, Any]) -> dict[str, Any]:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    out: dict[str, Any]
    if tp is bool:
        out = {"type": "boolean"}
    elif tp is int:
        out = {"type": "integer"}
    elif tp is float:
        out = {"type": "number"}
    elif tp is str:
        out = {"type": "string", "maxLength": meta.get("max_len") or DEFAULT_MAX_LEN}
    elif tp is bytes:
        out = {
            "type": "string",
            "contentEncoding": "binary",
            "maxLength": meta.get("max_len") or DEFAULT_MAX_LEN,
        }
    elif origin is tuple:
        inner_meta = {k: v for k, v in meta.items() if k not in ("max_len", "doc")}
        out = {
            "type": "array",
            "items": _json_type(args[0], inner_meta),
            "maxItems": meta.get("max_len") or DEFAULT_MAX_LEN,
        }
        meta = {"doc": meta.get("doc")}
    elif origin is dict:
        out = {"type": "object", "additionalProperties": _json_type(args[1], {})}
    elif isinstance(tp, type) and tp in _SPECS:
        sub = _SPECS[tp].json_schema
        props = {k: v for k, v in sub["properties"].items() if not k.startswith("_")}
        req = [r for r in sub["required"] if not r.startswith("_")]
        out = {"type": "object", "title": sub["title"], "properties": props, "required": req}
    else:  # pragma: no cover - _checker already refused it
        raise TypeError(f"unsupported field type {tp!r}")
    if meta.get("lo") is not None:
        out["minimum"] = meta["lo"]
    if meta.get("hi") is not None:
        out["maximum"] = meta["hi"]
    if meta.get("choices") is not None:
        out["enum"] = list(meta["choices"])
    if meta.get("doc"):
        out["description"] = meta["doc"]
    return out


# ---------------------------------------------------------------- encode / decode


def _to_wire(value: Any) -> Any:
    spec = _SPECS.get(type(value))
    if spec is not None:
        return {n: _to_wire(getattr(value, n)) for n in spec.names}
    if isinstance(value, (tuple, list)):
        return [_to_wire(v) for v in value]
    return value


def _default(obj: Any) -> Any:
    spec = _SPECS.get(type(obj))
    if spec is not None:
        return {n: getattr(obj, n) for n in spec.names}
    raise TypeError(f"cannot encode {type(obj).__name__}")


_packer_default = _default


def encode(msg: Any, *, seq: int = 0, stamp_ns: int = 0, src: str = "") -> bytes:
    """One msgpack map: header keys, then the message's fields."""
    spec = _SPECS.get(type(msg))
    if spec is None:
        raise TypeError(f"{type(msg).__name__} is not a registered message type")
    if _fast is not None:
        fast = _fast.encode(msg, spec, seq, stamp_ns, src)
        if fast is not None:
            return fast
    d: dict[str, Any] = {
        "_schema": spec.schema,
        "_v": spec.version,
        "_seq": seq,
        "_stamp": stamp_ns,
        "_src": src,
    }
    for n in spec.names:
        d[n] = getattr(msg, n)
    return msgpack.packb(d, default=_packer_default, use_bin_type=True)


def _build(spec: Spec, d: dict[str, Any]) -> Any:
    kwargs = {}
    for name, check in zip(spec.names, spec.checkers, strict=True):
        if name in d:
            try:
                kwargs[name] = check(d[name])
            except _Bad as e:
                raise _Bad(e.reason, name + e.sub) from None
        elif name in spec.required:
            raise _Bad("missing required field", name)
    return spec.cls(**kwargs)


def _unpack(payload: Any, key: str, schema_hint: str) -> dict[str, Any]:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"payload is {type(payload).__name__}, not bytes", key=key, schema=schema_hint)
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}", key=key, schema=schema_hint)
    try:
        # non-string keys are let through: the checkers refuse them where a field is a map, and an
        # unknown field is ignored whatever it holds (as the fast path does)
        d = msgpack.unpackb(payload, raw=False, strict_map_key=False, use_list=True)
    except Exception as e:  # msgpack raises several unrelated types on garbage
        raise ProtocolError(f"not msgpack ({type(e).__name__})", key=key, schema=schema_hint) from None
    if type(d) is not dict:
        raise ProtocolError(f"payload is a msgpack {type(d).__name__}, not a map", key=key, schema=schema_hint)
    return d


def _header(d: dict[str, Any], key: str, schema_hint: str) -> tuple[Header, Spec]:
    schema = d.get("_schema")
    if type(schema) is not str:
        raise ProtocolError("missing or non-string _schema", key=key, schema=schema_hint, field="_schema")
    versions = REGISTRY.get(schema)
    if versions is None:
        raise ProtocolError("unknown schema", key=key, schema=schema[:80], field="_schema")
    v = d.get("_v")
    if type(v) is not int or v not in versions:
        raise ProtocolError(
            f"unknown schema version {v!r} (supported: {sorted(versions)})",
            key=key,
            schema=schema,
            field="_v",
        )
    seq, stamp, src = d.get("_seq"), d.get("_stamp"), d.get("_src")
    for fname, val in (("_seq", seq), ("_stamp", stamp)):
        if type(val) is not int or val < 0:
            raise ProtocolError(f"bad header value {val!r}", key=key, schema=schema, field=fname)
    if type(src) is not str:
        raise ProtocolError(f"bad header value {src!r}", key=key, schema=schema, field="_src")
    return Header(schema, v, seq, stamp, src), versions[v]  # type: ignore[arg-type]


def decode_header(payload: Any, *, key: str = "") -> Header:
    """Only the header (schema, version, seq, stamp, src), validated."""
    if _fast is not None and type(payload) is bytes and len(payload) <= MAX_PAYLOAD:
        h = _fast.decode_header(payload)
        if h is not None:
            return h
    d = _unpack(payload, key, "")
    return _header(d, key, "")[0]


def decode(payload: Any, expected: type[T] | None = None, *, key: str = "") -> tuple[Header, T]:
    """Validate ``payload`` and return (header, message).

    With ``expected``, a payload of another type is refused. Raises
    :class:`ProtocolError` and nothing else.
    """
    if _fast is not None and type(payload) is bytes and len(payload) <= MAX_PAYLOAD:
        got = _fast.decode(payload, expected)
        if got is not None:
            return got  # type: ignore[return-value]
    hint = _SPECS[expected].schema if expected is not None and expected in _SPECS else ""
    d = _unpack(payload, key, hint)
    header, spec = _header(d, key, hint)
    if expected is not None and spec.cls is not expected:
        raise ProtocolError(f"expected {hint}, got {spec.schema}", key=key, schema=spec.schema, field="_schema")
    try:
        msg = _build(spec, d)
    except _Bad as e:
        raise ProtocolError(e.reason, key=key, schema=spec.schema, field=e.sub) from None
    except Exception as e:  # a dataclass __post_init__ or similar refused it
        raise ProtocolError(f"{type(e).__name__}: {e}", key=key, schema=spec.schema) from None
    return header, msg


def decoder(expected: type[T] | None) -> Callable[[Any, str], tuple[Header, T]]:
    """``decode(payload, expected, key=key)`` as a function of ``(payload, key)``, with the
    per-type work (the registry lookups, the choice of decoder) done here once rather than
    per message. It accepts and refuses exactly what :func:`decode` does, with the same
    errors; subscribers use it (``Node.subscribe``). ``None``: any registered type."""
    if expected is not None:
        spec_of(expected)
    fast = _fast.typed_decoder(expected) if _fast is not None and expected is not None else None

    if fast is None:

        def slow(payload: Any, key: str = "") -> tuple[Header, T]:
            return decode(payload, expected, key=key)

        return slow

    def typed(payload: Any, key: str = "") -> tuple[Header, T]:
        if type(payload) is bytes and len(payload) <= MAX_PAYLOAD:
            try:
                got = fast(payload)
            except Exception:  # refused by msgspec: decode() below says why, in its words
                got = None
            if got is not None:
                return got
        return decode(payload, expected, key=key)

    return typed


def json_schema(cls: type) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a message type, as the recorder stores it."""
    return spec_of(cls).json_schema


def to_dict(msg: Any) -> dict[str, Any]:
    """A message as plain data (nested messages as dicts, tuples as lists)."""
    out: dict[str, Any] = _to_wire(msg)
    return out


# The fast path (msgspec, in C) is tried first; whatever it declines or refuses
# comes back to the Python path above, which raises the errors. msgspec is a hard
# dependency (Header is a msgspec Struct); ``_fast = None`` (tests) forces the Python path.
from . import _fastcodec as _fast  # noqa: E402 - it imports this module
