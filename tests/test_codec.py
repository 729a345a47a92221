"""Property tests of the wire codec (protocols.codec) over every message type.

Strategies are built from each dataclass's fields and their F() constraints
(ranges, choices, max_len, nan), so a new message type is covered as soon as
it is in ALL_TYPES.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import msgpack
import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocols import _fastcodec, codec
from protocols.codec import DEFAULT_MAX_LEN, MAX_PAYLOAD, decode, decode_header, decoder, encode, json_schema, spec_of
from protocols.errors import ProtocolError
from protocols.messages import ALL_TYPES, Clock, Event, Events, RobotState, Telemetry, TrialResult, World

INT_MIN, INT_MAX = -(2**63), 2**64 - 1
TEXT = st.text(st.characters(codec="utf-8"), max_size=24)
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _meta(f: dataclasses.Field[Any]) -> dict[str, Any]:
    return dict(f.metadata) if f.metadata else {}


def strategy_for(tp: Any, meta: dict[str, Any]) -> st.SearchStrategy[Any]:
    """Values of type ``tp`` that satisfy the F() constraints in ``meta``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    lo, hi, choices = meta.get("lo"), meta.get("hi"), meta.get("choices")
    max_len = meta.get("max_len") or DEFAULT_MAX_LEN
    if choices is not None:
        return st.sampled_from(list(choices))
    if tp is bool:
        return st.booleans()
    if tp is int:
        return st.integers(
            min_value=INT_MIN if lo is None else math.ceil(lo),
            max_value=INT_MAX if hi is None else math.floor(hi),
        )
    if tp is float:
        nan = bool(meta.get("nan"))
        return st.floats(min_value=lo, max_value=hi, allow_nan=nan, allow_infinity=nan)
    if tp is str:
        return st.text(st.characters(codec="utf-8"), max_size=min(max_len, 24))
    if tp is bytes:
        return st.binary(max_size=min(max_len, 48))
    inner_meta = {k: v for k, v in meta.items() if k != "max_len"}
    if origin is tuple:
        return st.lists(strategy_for(args[0], inner_meta), max_size=min(max_len, 4)).map(tuple)
    if origin is dict:
        return st.dictionaries(TEXT, strategy_for(args[1], inner_meta), max_size=min(max_len, 4))
    return message_strategy(tp)


def message_strategy(cls: type) -> st.SearchStrategy[Any]:
    """Messages of ``cls``; fields with defaults are sometimes left out (they take the default)."""
    hints = typing.get_type_hints(cls)
    required, optional = {}, {}
    for f in dataclasses.fields(cls):
        s = strategy_for(hints[f.name], _meta(f))
        if f.default is dataclasses.MISSING:
            required[f.name] = s
        else:
            optional[f.name] = s
    return st.fixed_dictionaries(required, optional=optional).map(lambda kw: cls(**kw))


def same(a: Any, b: Any) -> bool:
    """Equality that takes NaN == NaN (a NaN-allowed float must come back as NaN)."""
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a))
    if isinstance(a, (tuple, list)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


@contextlib.contextmanager
def python_path_only() -> Iterator[None]:
    """The codec without its msgspec fast path: the reference the fast path must agree with."""
    saved = codec._fast
    codec._fast = None
    try:
        yield
    finally:
        codec._fast = saved


def reference_decode(payload: bytes, cls: type | None) -> tuple[Any, Any] | ProtocolError:
    with python_path_only():
        try:
            return decode(payload, cls, key="k")
        except ProtocolError as e:
            return e


def assert_fast_agrees(payload: bytes, cls: type | None) -> None:
    """The fast path accepts only what the Python path accepts, and builds the same message;
    with an expected type, the subscribers' ``decoder(cls)`` gives exactly the reference's
    result too: the same message, or a ProtocolError with the same words."""
    ref = reference_decode(payload, cls)
    if cls is not None:
        try:
            typed: tuple[Any, Any] | ProtocolError = decoder(cls)(payload, "k")
        except ProtocolError as e:
            typed = e
        if isinstance(ref, ProtocolError):
            assert isinstance(typed, ProtocolError) and str(typed) == str(ref), (typed, ref)
        else:
            assert not isinstance(typed, ProtocolError), typed
            assert typed[0] == ref[0] and same(typed[1], ref[1]), (typed, ref)
    fast = _fastcodec.decode(payload, cls)
    if fast is None:
        return  # declined: the Python path decides, so the result is the reference by construction
    assert not isinstance(ref, ProtocolError), f"fast path accepted what the Python path refuses: {ref}"
    assert fast[0] == ref[0] and same(fast[1], ref[1]), (fast, ref)


HEADERS = st.tuples(
    st.integers(0, 2**63 - 1), st.integers(0, 2**63 - 1), st.text(st.characters(codec="utf-8"), max_size=40)
)


@pytest.mark.parametrize("cls", ALL_TYPES, ids=lambda c: c.__name__)
@FAST
@given(data=st.data(), hdr=HEADERS)
def test_round_trip_every_type(cls: type, data: st.DataObject, hdr: tuple[int, int, str]) -> None:
    msg = data.draw(message_strategy(cls))
    seq, stamp, src = hdr
    payload = encode(msg, seq=seq, stamp_ns=stamp, src=src)
    header, back = decode(payload, cls, key="k/x")
    assert same(back, msg), (msg, back)
    assert (header.schema, header.version, header.seq, header.stamp_ns, header.src) == (
        cls.SCHEMA,  # type: ignore[attr-defined]
        cls.VERSION,  # type: ignore[attr-defined]
        seq,
        stamp,
        src,
    )
    assert decode_header(payload) == header
    # decoding without an expected type finds the type from the header
    assert same(decode(payload)[1], msg)
    # encoding is a function of the message: re-encoding what came back gives the same bytes
    assert encode(back, seq=seq, stamp_ns=stamp, src=src) == payload
    # the fast path writes exactly what the Python path writes, and reads back the same
    with python_path_only():
        assert encode(msg, seq=seq, stamp_ns=stamp, src=src) == payload
        assert same(decode(payload, cls)[1], msg)
    assert _fastcodec.decode(payload, cls) is not None  # a valid message takes the fast path


@pytest.mark.parametrize("cls", ALL_TYPES, ids=lambda c: c.__name__)
def test_json_schema_names_every_field(cls: type) -> None:
    js = json_schema(cls)
    json.dumps(js)  # serialisable as the recorder stores it
    names = {f.name for f in dataclasses.fields(cls)}
    assert set(js["properties"]) == names | {"_schema", "_v", "_seq", "_stamp", "_src"}
    required = {f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING}
    assert set(js["required"]) == required | {"_schema", "_v", "_seq", "_stamp", "_src"}
    assert js["title"] == cls.SCHEMA  # type: ignore[attr-defined]


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=600))
def test_arbitrary_bytes_raise_only_protocol_error(payload: bytes) -> None:
    assert_fast_agrees(payload, None)
    assert_fast_agrees(payload, Telemetry)
    for expected in (None, Telemetry, World):
        try:
            decode(payload, expected, key="bytes/key")
        except ProtocolError as e:
            assert e.key == "bytes/key"
            assert str(e).startswith("bytes/key: ")
    try:
        decode_header(payload, key="bytes/key")
    except ProtocolError:
        pass


MSGPACK_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(INT_MIN, INT_MAX)
    | st.floats(allow_nan=True)
    | TEXT
    | st.binary(max_size=16),
    lambda children: st.lists(children, max_size=6) | st.dictionaries(TEXT | st.integers(-5, 5), children, max_size=6),
    max_leaves=30,
)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(TEXT | st.integers(-3, 3), MSGPACK_VALUES, max_size=8))
def test_arbitrary_msgpack_maps_raise_only_protocol_error(d: dict[Any, Any]) -> None:
    payload = msgpack.packb(d, use_bin_type=True)
    assert_fast_agrees(payload, None)
    assert_fast_agrees(payload, World)
    try:
        decode(payload, key="map/key")
    except ProtocolError as e:
        assert e.key == "map/key"


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    cls=st.sampled_from(ALL_TYPES),
    fields=st.data(),
    hdr=HEADERS,
)
def test_valid_header_with_arbitrary_fields(cls: type, fields: st.DataObject, hdr: tuple[int, int, str]) -> None:
    """The hard case: a header that passes, then field values of any shape."""
    names = [f.name for f in dataclasses.fields(cls)]
    body = fields.draw(st.dictionaries(st.sampled_from(names) | TEXT, MSGPACK_VALUES, max_size=len(names) + 2))
    seq, stamp, src = hdr
    d = {"_schema": cls.SCHEMA, "_v": cls.VERSION, "_seq": seq, "_stamp": stamp, "_src": src, **body}  # type: ignore[attr-defined]
    payload = msgpack.packb(d, use_bin_type=True)
    assert_fast_agrees(payload, cls)
    assert_fast_agrees(payload, None)
    try:
        header, msg = decode(payload, cls, key="f/key")
    except ProtocolError as e:
        assert e.key == "f/key"
        assert e.schema == cls.SCHEMA  # type: ignore[attr-defined]
        if e.field:
            assert e.field.split("[")[0].split(".")[0] in names or e.field.startswith("_")
    else:
        assert type(msg) is cls and header.seq == seq


# ------------------------------------------------------------------ named failures


def _raw(cls: type, **fields: Any) -> bytes:
    d = {"_schema": cls.SCHEMA, "_v": cls.VERSION, "_seq": 0, "_stamp": 0, "_src": "t"}  # type: ignore[attr-defined]
    d.update(fields)
    return msgpack.packb(d, use_bin_type=True)


def _error(payload: bytes, cls: type | None = None) -> ProtocolError:
    with pytest.raises(ProtocolError) as ei:
        decode(payload, cls, key="robots/a/state")
    return ei.value


def _good_state(**over: Any) -> dict[str, Any]:
    base = {"tick": 1, "sim_time": 0.1, "name": "expert", "x": 0.0, "y": 0.0, "yaw": 0.0}
    base.update(over)
    return base


def test_unknown_schema_version_names_field_and_versions() -> None:
    e = _error(_raw(RobotState, _v=99, **_good_state()))
    assert e.field == "_v" and "99" in e.reason and "[1]" in e.reason
    assert e.key == "robots/a/state" and e.schema == "apprentice.RobotState"


def test_unknown_schema_is_refused() -> None:
    e = _error(msgpack.packb({"_schema": "nope.Type", "_v": 1, "_seq": 0, "_stamp": 0, "_src": ""}))
    assert e.field == "_schema" and "unknown schema" in e.reason


def test_missing_required_field() -> None:
    fields = _good_state()
    del fields["yaw"]
    e = _error(_raw(RobotState, **fields))
    assert e.field == "yaw" and "missing" in e.reason


def test_wrong_type() -> None:
    e = _error(_raw(RobotState, **_good_state(tick="one")))
    assert e.field == "tick" and "expected int" in e.reason
    e = _error(_raw(RobotState, **_good_state(x=True)))
    assert e.field == "x" and "expected float" in e.reason


def test_oversized_array_and_string() -> None:
    e = _error(_raw(RobotState, **_good_state(joints=[0.0] * 17)))
    assert e.field == "joints" and "17" in e.reason
    e = _error(_raw(RobotState, **_good_state(name="n" * 65)))
    assert e.field == "name" and "65" in e.reason


def test_out_of_range_and_choices_and_non_finite() -> None:
    assert _error(_raw(RobotState, **_good_state(gripper=1.5))).field == "gripper"
    assert _error(_raw(RobotState, **_good_state(fault="broken"))).field == "fault"
    assert _error(_raw(RobotState, **_good_state(x=float("nan")))).field == "x"
    assert _error(_raw(RobotState, **_good_state(y=float("inf")))).field == "y"


def test_nested_error_names_the_path() -> None:
    decode(_raw(Event, kind="contact"), Event)  # a valid nested item on its own
    bad_item = {"kind": "sorted", "bin": "purple"}
    e = _error(_raw(Events, tick=0, sim_time=0.0, events=[{"kind": "contact"}, bad_item]), Events)
    assert e.field == "events[1].bin" and e.schema == "apprentice.Events"


def test_wrong_expected_type() -> None:
    payload = encode(Clock(tick=1, sim_time=0.1, dt=0.1))
    e = _error(payload, Telemetry)
    assert e.field == "_schema" and "expected apprentice.Telemetry" in e.reason


def test_oversized_payload_and_non_map() -> None:
    e = _error(b"\x00" * (MAX_PAYLOAD + 1))
    assert "exceeds" in e.reason
    assert "not a map" in _error(msgpack.packb([1, 2, 3])).reason
    assert "not msgpack" in _error(b"\xc1").reason


def test_map_value_of_wrong_type() -> None:
    e = _error(_raw(TrialResult, trial=0, metrics={"a": 1.0, "b": "x"}), TrialResult)
    assert e.field == "metrics['b']" and "expected float" in e.reason
    # a map key that is not a string is refused, naming the field
    e = _error(_raw(TrialResult, trial=0, metrics={1: 1.0}), TrialResult)
    assert e.field == "metrics" and "map key 1 is not a string" in e.reason


def test_unknown_field_is_ignored_whatever_it_holds() -> None:
    """Forward compatibility: a field this version does not know is skipped, by both paths alike."""
    payload = _raw(TrialResult, trial=3, metrics={"a": 1.0}, newer={0: [None, {"x": b""}]})
    assert_fast_agrees(payload, TrialResult)
    _, msg = decode(payload, TrialResult)
    assert msg.trial == 3 and msg.metrics == {"a": 1.0}


def test_float_field_takes_int_and_gives_float() -> None:
    _, msg = decode(_raw(RobotState, **_good_state(x=3)), RobotState)
    assert msg.x == 3.0 and type(msg.x) is float


def test_spec_of_unregistered_type() -> None:
    with pytest.raises(TypeError):
        spec_of(int)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cls=st.sampled_from(ALL_TYPES), data=st.data(), hdr=HEADERS)
def test_fast_path_agrees_on_near_valid_messages(cls: type, data: st.DataObject, hdr: tuple[int, int, str]) -> None:
    """Valid messages with one field replaced by an arbitrary value: where the two paths could differ."""
    msg = data.draw(message_strategy(cls))
    d = msgpack.unpackb(encode(msg, seq=hdr[0], stamp_ns=hdr[1], src=hdr[2]))
    names = [f.name for f in dataclasses.fields(cls)] + ["_v", "_seq", "_stamp", "_src", "_schema"]
    name = data.draw(st.sampled_from(names))
    if data.draw(st.booleans()):
        d[name] = data.draw(MSGPACK_VALUES)
    else:
        d.pop(name, None)
    payload = msgpack.packb(d, use_bin_type=True)
    assert_fast_agrees(payload, cls)
    assert_fast_agrees(payload, None)


def test_fast_path_edge_values() -> None:
    """Boundaries the fast path encodes as types: ranges, finiteness, lengths, choices, int-as-float."""
    good = _good_state()
    cases = [
        _raw(RobotState, **good),
        _raw(RobotState, **_good_state(gripper=1.0)),
        _raw(RobotState, **_good_state(gripper=1.0000001)),
        _raw(RobotState, **_good_state(gripper=0)),
        _raw(RobotState, **_good_state(x=1.7976931348623157e308)),
        _raw(RobotState, **_good_state(x=float("-inf"))),
        _raw(RobotState, **_good_state(joints=[0.0] * 16)),
        _raw(RobotState, **_good_state(joints=[0.0] * 15 + [float("nan")])),
        _raw(RobotState, **_good_state(name="é" * 64)),
        _raw(RobotState, **_good_state(name="é" * 65)),
        _raw(RobotState, **_good_state(held=-1)),
        _raw(RobotState, **_good_state(held=-2)),
        _raw(RobotState, **_good_state(fault="")),
        _raw(RobotState, **_good_state(tick=2**64 - 1)),
        _raw(RobotState, _seq=-1, **good),
        _raw(RobotState, _src=5, **good),
        _raw(RobotState, _v=True, **good),
        _raw(Events, tick=0, sim_time=0.0, events=[{"kind": "contact", "robots": ["a"] * 9}]),
        _raw(Events, tick=0, sim_time=0.0, events=[{"kind": "contact", "robots": ["a"] * 8}]),
        _raw(TrialResult, trial=0, metrics={"a": float("nan")}),
        _raw(TrialResult, trial=0, metrics={"a": 1}),
        msgpack.packb({**msgpack.unpackb(_raw(RobotState, **good)), "extra": [1, 2]}),
        _raw(RobotState, **good) + b"\x00",
    ]
    for p in cases:
        assert_fast_agrees(p, RobotState if b"RobotState" in p else None)
        assert_fast_agrees(p, None)


def test_typed_decoder_refuses_other_types_versions_and_sizes_like_decode() -> None:
    """The subscribers' decoder: a payload of another schema, of an unknown version of its own
    schema, too large, or not bytes is refused with decode()'s own error; a valid one is built."""
    dec = decoder(Telemetry)
    good = encode(Telemetry(tick=3, t=0.0, x=1.0, y=2.0, z=0.0, qx=0.0, qy=0.0, qz=0.0, qw=1.0), seq=7, src="s")
    header, msg = dec(good, "k")
    assert (header.seq, header.src, msg.tick, msg.x) == (7, "s", 3, 1.0)
    clock = encode(Clock(tick=1, sim_time=0.1, dt=0.01), seq=1)
    future = msgpack.packb({**msgpack.unpackb(good), "_v": 99})
    huge = good + b"\x00" * MAX_PAYLOAD
    assert dec(bytearray(good), "k") == decode(good, Telemetry)  # not bytes: decode's Python path takes it
    assert decoder(None)(clock, "k") == decode(clock, None)  # None: any registered type
    for payload, words in (
        (clock, "expected apprentice.Telemetry, got apprentice.Clock"),
        (future, "_v"),
        (huge, "bytes"),
    ):
        with pytest.raises(ProtocolError) as err:
            dec(payload, "k")
        with pytest.raises(ProtocolError) as ref:
            decode(payload, Telemetry, key="k")
        assert str(err.value) == str(ref.value) and words in str(err.value), err.value
    with pytest.raises(TypeError):
        decoder(int)


# ------------------------------------------------------------------ the compatibility contract

WIRE_V1 = Path(__file__).parent / "data" / "wire_v1.msgpack-list"


def _plain(a: Any) -> Any:
    """A decoded message as plain data, NaN made comparable (NaN != NaN)."""
    if isinstance(a, float) and math.isnan(a):
        return "NaN"
    if isinstance(a, (list, tuple)):
        return [_plain(x) for x in a]
    if isinstance(a, dict):
        return {k: _plain(v) for k, v in a.items()}
    return a


def test_wire_v1_recording_decodes() -> None:
    """Payloads written by the codec before it became one msgspec declaration per type (one
    message of every type, and the older shape without defaulted fields; see
    tests/data/make_wire_v1.py) decode to the same fields, with the same header, forever."""
    pairs = msgpack.unpackb(WIRE_V1.read_bytes())
    seen = set()
    for payload, expected in pairs:
        raw = msgpack.unpackb(payload)
        cls = next(c for c in ALL_TYPES if c.SCHEMA == raw["_schema"])  # type: ignore[attr-defined]
        seen.add(cls)
        header, msg = decode(payload, cls, key="k")
        assert (header.schema, header.version, header.seq, header.stamp_ns, header.src) == (
            raw["_schema"], raw["_v"], raw["_seq"], raw["_stamp"], raw["_src"],
        )  # fmt: skip
        got = msgspec.to_builtins(msg, builtin_types=(bytes,))
        assert _plain(got) == _plain(expected), cls
        typed_header, typed = decoder(cls)(payload, "k")  # the subscribers' decoder
        assert typed_header == header and _plain(msgspec.to_builtins(typed, builtin_types=(bytes,))) == _plain(got)
        assert decode_header(payload) == header
    assert seen == set(ALL_TYPES)
