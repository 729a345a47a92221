"""Message types, their MessagePack wire and their JSON Schemas.

A message type is a frozen msgspec Struct (a :class:`Message`: built with keywords, read by
attribute, compared by value), declared once in :mod:`protocols.messages` with its constraints as
msgspec annotations - ``Annotated[int, Meta(ge=0)]``, ``Meta(max_length=...)``, ``Literal[...]`` for
a choice, ``Meta(description=...)`` for the docs - and registered under a schema name and version
by :func:`message`, which refuses a declaration that leaves a string, bytes, array or map without
a largest length, or a float that may be NaN or infinite without saying so (:data:`Real` and
ranges are finite, :data:`MaybeNan` is not).

On the wire a message is one msgpack map: the header keys ``_schema``, ``_v``, ``_seq``,
``_stamp`` (sender's wall clock, ns) and ``_src`` (publisher id), then one entry per field;
nested messages are maps of their fields. Decoding is one msgspec pass (C) per type that
validates every field; whatever it refuses becomes exactly one
:class:`~protocols.errors.ProtocolError` naming key, type, field and reason. :func:`decode`
validates the header too; a subscription (:func:`decoder`) reads the message alone and hands
over a :class:`PendingHeader`, decoded when read. The JSON Schemas the recorder stores are
generated from the same declarations. Types of other packages are registered the same way, from
a module named in entry-point group ``apprentice.messages``, imported the first time a process
meets a schema it does not know (:func:`load_message_extensions`; docs/extending.md).
"""

from __future__ import annotations

import functools
import numbers
import sys
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Annotated, Any, ClassVar, Protocol, TypeVar, dataclass_transform

import msgspec
import msgspec.inspect as mi

from .errors import ProtocolError, UsageError

MAX_PAYLOAD = 8 * 1024 * 1024
"""Largest payload accepted by :func:`decode` (bytes)."""
FMAX = sys.float_info.max
Real = Annotated[float, msgspec.Meta(ge=-FMAX, le=FMAX)]
"""A finite float (NaN and ±inf refused): the float of a field that states no range."""
MaybeNan = Annotated[float, msgspec.Meta(extra={"nan": True})]
"""A float that may be NaN or ±inf (a measure that is not known)."""

HEADER_KEYS = ("_schema", "_v", "_seq", "_stamp", "_src")
T = TypeVar("T")
M = TypeVar("M", bound="Message")


class _MessageMeta(msgspec.StructMeta):
    """Every message type is keyword-only (msgspec applies ``kw_only`` to the class that says it)."""

    def __new__(mcls, name: str, bases: tuple[type, ...], ns: dict[str, Any], **kw: Any) -> Any:
        return super().__new__(mcls, name, bases, ns, **{"kw_only": True, **kw})


@dataclass_transform(frozen_default=True, kw_only_default=True, field_specifiers=(msgspec.field,))
class Message(msgspec.Struct, metaclass=_MessageMeta, frozen=True, gc=False):
    """A message type: frozen, built with keywords, compared by value; :func:`message` names it.
    ``gc=False``: a message holds numbers, strings, bytes and tuples of messages, never a cycle."""

    SCHEMA: ClassVar[str]
    VERSION: ClassVar[int]


_HEADER_WIRE = dict(zip(("schema", "version", "seq", "stamp_ns", "src"), HEADER_KEYS, strict=True))


class Header(Protocol):
    """What travels with every message: schema, version, sequence, stamp, source."""

    @property
    def schema(self) -> str: ...
    @property
    def version(self) -> int: ...
    @property
    def seq(self) -> int: ...
    @property
    def stamp_ns(self) -> int: ...
    @property
    def src(self) -> str: ...


class DecodedHeader(msgspec.Struct, frozen=True, gc=False, rename=_HEADER_WIRE):
    """A header decoded and validated (:func:`decode`, :func:`decode_header`)."""

    schema: str
    version: int
    seq: Annotated[int, msgspec.Meta(ge=0)]
    stamp_ns: Annotated[int, msgspec.Meta(ge=0)]
    src: str


class PendingHeader(msgspec.Struct, frozen=True, gc=False):
    """The header a subscription hands over: schema and version checked with the message, the
    rest read from ``payload`` - and validated, raising :class:`ProtocolError` - when asked for,
    so that a subscriber that never reads them does not decode them."""

    payload: bytes
    key: str
    schema: str
    version: int

    @property
    def seq(self) -> int:
        return self.read().seq

    @property
    def stamp_ns(self) -> int:
        return self.read().stamp_ns

    @property
    def src(self) -> str:
        return self.read().src

    def read(self) -> DecodedHeader:
        return _header(self.payload, self.key, self.schema)[0]


@dataclass(frozen=True, slots=True)
class Spec:
    """The wire of one message type: its decoder, its header bytes, its JSON Schema."""

    cls: type
    schema: str
    version: int
    decode: Callable[[Any], Any]
    """The type's msgspec decoder: builds the message and validates every field, one pass."""
    prefix: bytes
    """Encoded map header, ``_schema``, ``_v`` and the ``_seq`` key: what starts every payload."""
    skip: int
    """Bytes of the map header msgspec writes in front of the fields alone."""
    json_schema: dict[str, Any]


REGISTRY: dict[str, dict[int, Spec]] = {}
_SPECS: dict[type, Spec] = {}


def _enc_hook(obj: Any) -> Any:
    """Numbers of other types (numpy scalars): as the float or int they are."""
    if isinstance(obj, numbers.Integral):
        return int(obj)
    if isinstance(obj, numbers.Real):
        return float(obj)
    raise TypeError(f"cannot encode {type(obj).__name__}")


_enc = msgspec.msgpack.Encoder(enc_hook=_enc_hook).encode
_HEADER = msgspec.msgpack.Decoder(DecodedHeader).decode
_STAMP_KEY, _SRC_KEY = _enc("_stamp"), _enc("_src")


def _map_header(n: int) -> bytes:
    return bytes([0x80 | n]) if n < 16 else b"\xde" + n.to_bytes(2, "big")


def message(schema: str, version: int = 1) -> Callable[[type[M]], type[M]]:
    """Class decorator: register a :class:`Message` type under ``schema``/``version``."""

    def register(cls: type[M]) -> type[M]:
        if not issubclass(cls, Message):
            raise TypeError(f"{cls.__name__} is not a protocols.codec.Message")
        if version in REGISTRY.get(schema, {}):
            raise TypeError(f"{schema} version {version} is registered twice")
        fields = mi.type_info(cls).fields  # type: ignore[attr-defined]
        for f in fields:
            if f.name.startswith("_"):
                raise TypeError(f"{cls.__name__}.{f.name}: field names may not start with '_'")
            _check(f.type, f"{cls.__name__}.{f.name}")
        cls.SCHEMA, cls.VERSION = schema, version
        n = len(fields)
        prefix = _map_header(n + 5) + b"".join(_enc(v) for v in ("_schema", schema, "_v", version, "_seq"))
        js = _object_schema(fields)
        js = {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": schema,
            "description": (cls.__doc__ or "").strip().split("\n\n")[0],
            "type": "object",
            "properties": {
                "_schema": {"const": schema},
                "_v": {"const": version},
                "_seq": {"type": "integer", "minimum": 0},
                "_stamp": {"type": "integer", "minimum": 0},
                "_src": {"type": "string"},
                **js["properties"],
            },
            "required": [*HEADER_KEYS, *js["required"]],
        }
        spec = Spec(cls, schema, version, msgspec.msgpack.Decoder(cls).decode, prefix, len(_map_header(n)), js)
        REGISTRY.setdefault(schema, {})[version] = spec
        _SPECS[cls] = spec
        return cls

    return register


def _check(t: Any, where: str, nan: bool = False) -> None:
    """Refuse what the wire must not carry unbounded: a length, or a float that is not finite."""
    if isinstance(t, mi.Metadata):
        return _check(t.type, where, nan or bool((t.extra or {}).get("nan")))
    if isinstance(t, mi.FloatType):
        if not nan and ((t.ge is None and t.gt is None) or (t.le is None and t.lt is None)):
            raise TypeError(f"{where}: a float is finite (Real, or a range on both sides) or MaybeNan")
    elif isinstance(t, (mi.StrType, mi.BytesType, mi.VarTupleType, mi.DictType)):
        if t.max_length is None:
            raise TypeError(f"{where}: states no max_length")
        for inner in (getattr(t, "item_type", None), getattr(t, "key_type", None), getattr(t, "value_type", None)):
            if inner is not None:
                _check(inner, f"{where}[]", nan)
    elif isinstance(t, mi.StructType):
        if t.cls not in _SPECS:
            raise TypeError(f"{where}: {t.cls.__name__} is not a registered message type")
    elif not isinstance(t, (mi.IntType, mi.BoolType, mi.LiteralType)):
        raise TypeError(f"{where}: unsupported field type {t!r}")


def _json_type(t: Any) -> dict[str, Any]:
    extra: dict[str, Any] = {}
    if isinstance(t, mi.Metadata):
        extra, t = dict(t.extra_json_schema or {}), t.type
    out: dict[str, Any]
    if isinstance(t, mi.BoolType):
        out = {"type": "boolean"}
    elif isinstance(t, (mi.IntType, mi.FloatType)):
        out = {"type": "integer" if isinstance(t, mi.IntType) else "number"}
        for word, bound in (("minimum", t.ge), ("maximum", t.le)):
            if bound is not None and abs(bound) < FMAX:  # ±FMAX only says finite, as JSON is
                out[word] = bound
    elif isinstance(t, mi.StrType):
        out = {"type": "string", "maxLength": t.max_length}
    elif isinstance(t, mi.BytesType):
        out = {"type": "string", "contentEncoding": "binary", "maxLength": t.max_length}
    elif isinstance(t, mi.VarTupleType):
        out = {"type": "array", "items": _json_type(t.item_type), "maxItems": t.max_length}
    elif isinstance(t, mi.DictType):
        out = {"type": "object", "additionalProperties": _json_type(t.value_type), "maxProperties": t.max_length}
    elif isinstance(t, mi.LiteralType):
        out = {"enum": list(t.values)}
    else:  # a nested message (_check let nothing else through)
        out = {"type": "object", "title": _SPECS[t.cls].schema, **_object_schema(t.fields)}
    return {**out, **extra}


def _object_schema(fields: tuple[Any, ...]) -> dict[str, Any]:
    return {
        "properties": {f.encode_name: _json_type(f.type) for f in fields},
        "required": [f.encode_name for f in fields if f.required],
    }


def spec_of(cls: type) -> Spec:
    try:
        return _SPECS[cls]
    except KeyError:
        raise TypeError(f"{cls.__name__} is not a registered message type") from None


def json_schema(cls: type) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of a message type, as the recorder stores it."""
    return spec_of(cls).json_schema


def to_dict(msg: Any) -> dict[str, Any]:
    """A message as plain data (nested messages as dicts, tuples as lists, bytes kept)."""
    out: dict[str, Any] = msgspec.to_builtins(msg, builtin_types=(bytes,))
    return out


# ---------------------------------------------------------------- encode


@functools.lru_cache(maxsize=256)
def encoder(src: str) -> Callable[[Any, int, int], bytes]:
    """``encode(msg, seq=seq, stamp_ns=stamp_ns, src=src)`` as a function of
    ``(msg, seq, stamp_ns)``, the source's bytes made once: what a publisher calls."""
    tail, specs, enc, join = _SRC_KEY + _enc(src), _SPECS, _enc, b"".join

    def encode_from(msg: Any, seq: int, stamp_ns: int) -> bytes:
        spec = specs.get(type(msg))
        if spec is None:
            raise TypeError(f"{type(msg).__name__} is not a registered message type")
        # msgspec writes the fields as one map; the header goes in front of its entries
        return join((spec.prefix, enc(seq), _STAMP_KEY, enc(stamp_ns), tail, enc(msg)[spec.skip :]))

    return encode_from


def encode(msg: Any, *, seq: int = 0, stamp_ns: int = 0, src: str = "") -> bytes:
    """One msgpack map: header keys, then the message's fields."""
    return encoder(src)(msg, seq, stamp_ns)


# ---------------------------------------------------------------- decode


def _refusal(e: msgspec.MsgspecError, key: str, schema: str) -> ProtocolError:
    """msgspec's words ("Expected `int`, got `str` - at `$.events[1].tick`") as a ProtocolError."""
    if not isinstance(e, msgspec.ValidationError):
        return ProtocolError(f"not msgpack: {e}", key=key, schema=schema)
    reason, _, at = str(e).partition(" - at `")
    map_key = at.startswith("key` in `$")  # "at `key` in `$.metrics`"
    field = at[len("key` in `$") if map_key else 1 : -1]
    missing = "Object missing required field `"
    if reason.startswith(missing):
        field, reason = f"{field}.{reason[len(missing) : -1]}", "missing required field"
    field, reason = field.lstrip("."), reason.replace("`", "")
    reason = ("map key: " if map_key else "") + reason[:1].lower() + reason[1:]
    if not field and reason.startswith("expected object, got "):
        reason = f"payload is a msgpack {reason[len('expected object, got ') :]}, not a map"
    return ProtocolError(reason, key=key, schema=schema, field=field)


def _header(payload: Any, key: str, hint: str) -> tuple[DecodedHeader, Spec]:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"payload is {type(payload).__name__}, not bytes", key=key, schema=hint)
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}", key=key, schema=hint)
    try:
        h = _HEADER(payload)
    except msgspec.MsgspecError as e:
        raise _refusal(e, key, hint) from None
    versions = REGISTRY.get(h.schema)
    if versions is None:
        versions = _from_extensions(h.schema, key)
    spec = versions.get(h.version)
    if spec is None:
        why = f"unknown schema version {h.version} (supported: {sorted(versions)})"
        raise ProtocolError(why, key=key, schema=h.schema, field="_v")
    return h, spec


def decode_header(payload: Any, *, key: str = "") -> DecodedHeader:
    """Only the header (schema, version, seq, stamp, src), validated."""
    return _header(payload, key, "")[0]


def decode(payload: Any, expected: type[T] | None = None, *, key: str = "") -> tuple[DecodedHeader, T]:
    """Validate ``payload`` and return (header, message).

    With ``expected``, a payload of another type is refused. Raises
    :class:`ProtocolError` and nothing else.
    """
    hint = spec_of(expected).schema if expected is not None else ""
    header, spec = _header(payload, key, hint)
    if expected is not None and spec.cls is not expected:
        raise ProtocolError(f"expected {hint}, got {spec.schema}", key=key, schema=spec.schema, field="_schema")
    try:
        return header, spec.decode(payload)
    except msgspec.MsgspecError as e:
        raise _refusal(e, key, spec.schema) from None


def decoder(expected: type[T] | None) -> Callable[[Any, str], tuple[Header, T]]:
    """``decode(payload, expected, key=key)`` as a function of ``(payload, key)``: what
    subscribers call (``Node.subscribe``). A payload as this codec writes it - its header's
    schema and version those of ``expected`` in the first bytes - is decoded in one pass, into the
    message alone, and comes with a :class:`PendingHeader`; anything else goes through
    :func:`decode`, which also says why it is refused. So the message is refused exactly when
    :func:`decode` refuses it; a header's sequence, stamp and source are checked when read.
    ``None``: any registered type, through :func:`decode`."""
    if expected is None:

        def untyped(payload: Any, key: str = "") -> tuple[Header, Any]:
            return decode(payload, None, key=key)

        return untyped
    spec = spec_of(expected)
    prefix, body, schema, version = spec.prefix, spec.decode, spec.schema, spec.version

    def typed(payload: Any, key: str = "") -> tuple[Header, T]:
        if type(payload) is bytes and payload.startswith(prefix) and len(payload) <= MAX_PAYLOAD:
            try:
                return PendingHeader(payload, key, schema, version), body(payload)
            except msgspec.MsgspecError:
                pass
        return decode(payload, expected, key=key)

    return typed


# ---------------------------------------------------------------- message types of other packages

MESSAGES_GROUP = "apprentice.messages"
"""Entry-point group of outside message types: each entry names a module that declares its
types with :func:`message` when imported (docs/extending.md)."""


@dataclass(slots=True)
class _Extensions:
    loaded: bool = False
    error: str = ""
    modules: tuple[str, ...] = ()


_EXTENSIONS = _Extensions()


def load_message_extensions() -> tuple[str, ...]:
    """Import, once per process, every module named in entry-point group ``apprentice.messages``
    (:func:`importlib.metadata.entry_points`), so that their types are registered; returns the
    modules' names. A module that fails to import is a :class:`~protocols.errors.UsageError`
    naming the entry point (and stays one on every later call)."""
    ext = _EXTENSIONS
    if not ext.loaded:
        ext.loaded = True
        names: list[str] = []
        for ep in sorted(entry_points(group=MESSAGES_GROUP), key=lambda e: (e.name, e.value)):
            try:
                ep.load()
            except Exception as e:  # an outside module: any error it raises is its own
                ext.error = f"entry point {MESSAGES_GROUP} {ep.name} = {ep.value}: {type(e).__name__}: {e}"
                break
            names.append(ep.value)
        ext.modules = tuple(names)
    if ext.error:
        raise UsageError(ext.error)
    return ext.modules


def _from_extensions(schema: str, key: str) -> dict[int, Spec]:
    """The versions of ``schema`` once outside types are loaded (the first unknown schema loads
    them); a schema no package declares is refused as unknown."""
    try:
        load_message_extensions()
    except UsageError as e:
        raise ProtocolError(f"unknown schema ({e})", key=key, schema=schema[:80], field="_schema") from None
    versions = REGISTRY.get(schema)
    if versions is None:
        raise ProtocolError("unknown schema", key=key, schema=schema[:80], field="_schema")
    return versions
