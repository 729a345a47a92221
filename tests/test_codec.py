"""Property tests of the wire codec (protocols.codec) over every message type.

Strategies are built from each type's msgspec declarations (ranges, lengths, choices, NaN), read
back with msgspec.inspect, so a new message type is covered as soon as it is in ALL_TYPES. There
is one codec, so these tests do not compare two halves: they check that what is valid round-trips
to the same bytes, that what is not raises one ProtocolError naming the field that is wrong, that
the subscribers' per-type decoder says exactly what decode() says, and that payloads written by the
codec of before (tests/data/wire_v1.msgpack-list) still decode to the same fields.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any

import msgpack
import msgspec
import msgspec.inspect as mi
import numpy as np
import pytest
from conftest import wait_for
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocols import codec
from protocols.codec import (
    FMAX,
    MAX_PAYLOAD,
    Header,
    Message,
    PendingHeader,
    Real,
    decode,
    decode_header,
    decoder,
    encode,
    encoder,
    json_schema,
    message,
    spec_of,
    to_dict,
)
from protocols.errors import ProtocolError
from protocols.messages import ALL_TYPES, Clock, Event, Events, RobotState, Telemetry, TrialResult, World
from protocols.node import Node
from protocols.session import Settings

INT_MIN, INT_MAX = -(2**63), 2**64 - 1
TEXT = st.text(st.characters(codec="utf-8"), max_size=24)
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
HEADER_KEYS = {"_schema", "_v", "_seq", "_stamp", "_src"}


def strategy_for(t: Any, nan: bool = False) -> st.SearchStrategy[Any]:
    """Values of the msgspec type ``t`` (from msgspec.inspect) that satisfy its constraints."""
    if isinstance(t, mi.Metadata):
        return strategy_for(t.type, nan or bool((t.extra or {}).get("nan")))
    if isinstance(t, mi.LiteralType):
        return st.sampled_from(t.values)
    if isinstance(t, mi.BoolType):
        return st.booleans()
    if isinstance(t, mi.IntType):
        return st.integers(INT_MIN if t.ge is None else t.ge, INT_MAX if t.le is None else t.le)
    if isinstance(t, mi.FloatType):
        return st.floats(min_value=t.ge, max_value=t.le, allow_nan=nan, allow_infinity=nan)
    if isinstance(t, mi.StrType):
        return st.text(st.characters(codec="utf-8"), max_size=min(t.max_length, 24))
    if isinstance(t, mi.BytesType):
        return st.binary(max_size=min(t.max_length, 48))
    if isinstance(t, mi.VarTupleType):
        return st.lists(strategy_for(t.item_type, nan), max_size=min(t.max_length, 4)).map(tuple)
    if isinstance(t, mi.DictType):
        return st.dictionaries(strategy_for(t.key_type), strategy_for(t.value_type, nan), max_size=min(t.max_length, 4))
    assert isinstance(t, mi.StructType), t
    return message_strategy(t.cls)


def fields_of(cls: type) -> tuple[Any, ...]:
    info = mi.type_info(cls)
    assert isinstance(info, mi.StructType)
    return info.fields


def message_strategy(cls: type) -> st.SearchStrategy[Any]:
    """Messages of ``cls``; fields with defaults are sometimes left out (they take the default)."""
    required = {f.name: strategy_for(f.type) for f in fields_of(cls) if f.required}
    optional = {f.name: strategy_for(f.type) for f in fields_of(cls) if not f.required}
    return st.fixed_dictionaries(required, optional=optional).map(lambda kw: cls(**kw))


def plain(a: Any) -> Any:
    """A message as plain data with NaN made comparable (NaN != NaN) and types kept apart."""
    if isinstance(a, Message):
        return (type(a).__name__, plain(to_dict(a)))
    if isinstance(a, float):
        return ("float", "NaN" if math.isnan(a) else a)
    if isinstance(a, (list, tuple)):
        return [plain(x) for x in a]
    if isinstance(a, dict):
        return {k: plain(v) for k, v in a.items()}
    return (type(a).__name__, a)


def same(a: Any, b: Any) -> bool:
    return type(a) is type(b) and plain(a) == plain(b)


def values(h: Header) -> tuple[str, int, int, int, str]:
    """A header's five values (a subscription's PendingHeader reads, and validates, them here)."""
    return (h.schema, h.version, h.seq, h.stamp_ns, h.src)


def result(payload: Any, cls: type | None, how: str = "decode") -> tuple[Any, Any] | ProtocolError:
    try:
        h, msg = decode(payload, cls, key="k") if how == "decode" else decoder(cls)(payload, "k")
        return values(h), msg
    except ProtocolError as e:
        return e


def assert_decoder_agrees(payload: Any, cls: type | None) -> None:
    """The subscribers' ``decoder(cls)`` gives exactly what ``decode`` gives: the same header and
    message, or a ProtocolError with the same words - raised when its header is read, if the
    message itself is valid and only the header's sequence, stamp or source is not."""
    ref, typed = result(payload, cls), result(payload, cls, "decoder")
    if isinstance(ref, ProtocolError):
        assert isinstance(typed, ProtocolError) and str(typed) == str(ref), (typed, ref)
    else:
        assert not isinstance(typed, ProtocolError), typed
        assert typed[0] == ref[0] and same(typed[1], ref[1]), (typed, ref)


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
    # the subscribers' decoder and a publisher's encoder say the same
    assert_decoder_agrees(payload, cls)
    assert isinstance(decoder(cls)(payload, "k")[0], PendingHeader)  # what this codec writes: one pass
    assert encoder(src)(msg, seq, stamp) == payload
    # encoding is a function of the message: re-encoding what came back gives the same bytes
    assert encode(back, seq=seq, stamp_ns=stamp, src=src) == payload
    # the wire is a plain msgpack map: header keys first, then every field
    d = msgpack.unpackb(payload, raw=False)
    assert list(d)[:5] == ["_schema", "_v", "_seq", "_stamp", "_src"]
    assert list(d)[5:] == list(cls.__struct_fields__)  # type: ignore[attr-defined]


@pytest.mark.parametrize("cls", ALL_TYPES, ids=lambda c: c.__name__)
def test_json_schema_names_every_field(cls: type) -> None:
    js = json_schema(cls)
    json.dumps(js)  # serialisable as the recorder stores it
    names = {f.name for f in fields_of(cls)}
    assert set(js["properties"]) == names | HEADER_KEYS
    required = {f.name for f in fields_of(cls) if f.required}
    assert set(js["required"]) == required | HEADER_KEYS
    assert js["title"] == cls.SCHEMA  # type: ignore[attr-defined]
    assert js["properties"]["_schema"] == {"const": cls.SCHEMA}  # type: ignore[attr-defined]


def test_json_schema_carries_the_declared_constraints() -> None:
    props = json_schema(RobotState)["properties"]
    assert props["gripper"] == {
        "type": "number", "minimum": 0.0, "maximum": 1.0, "description": "gripper opening, 0 closed .. 1 open"
    }  # fmt: skip
    assert props["x"] == {"type": "number"}  # finite, as every JSON number is
    assert props["name"] == {"type": "string", "maxLength": 64}
    assert props["fault"] == {"enum": ["", "jammed", "locked"]}
    assert props["joints"]["maxItems"] == 16 and props["joints"]["items"] == {"type": "number"}
    debris = json_schema(World)["properties"]["debris"]["items"]
    assert debris["title"] == "apprentice.DebrisInfo" and debris["required"] == ["id", "colour", "x", "y", "z", "where"]
    assert json_schema(TrialResult)["properties"]["metrics"]["maxProperties"] == 256


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=600))
def test_arbitrary_bytes_raise_only_protocol_error(payload: bytes) -> None:
    for expected in (None, Telemetry, World):
        assert_decoder_agrees(payload, expected)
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
    assert_decoder_agrees(payload, None)
    assert_decoder_agrees(payload, World)
    try:
        decode(payload, key="map/key")
    except ProtocolError as e:
        assert e.key == "map/key"


def _names(cls: type) -> list[str]:
    return [f.name for f in fields_of(cls)]


def _assert_names_a_field(e: ProtocolError, cls: type) -> None:
    assert e.key == "f/key"
    if e.field:
        assert e.field.split("[")[0].split(".")[0] in _names(cls) or e.field in HEADER_KEYS, e


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    cls=st.sampled_from(ALL_TYPES),
    fields=st.data(),
    hdr=HEADERS,
)
def test_valid_header_with_arbitrary_fields(cls: type, fields: st.DataObject, hdr: tuple[int, int, str]) -> None:
    """The hard case: a header that passes, then field values of any shape."""
    names = _names(cls)
    body = fields.draw(st.dictionaries(st.sampled_from(names) | TEXT, MSGPACK_VALUES, max_size=len(names) + 2))
    seq, stamp, src = hdr
    d = {"_schema": cls.SCHEMA, "_v": cls.VERSION, "_seq": seq, "_stamp": stamp, "_src": src, **body}  # type: ignore[attr-defined]
    payload = msgpack.packb(d, use_bin_type=True)
    assert_decoder_agrees(payload, cls)
    assert_decoder_agrees(payload, None)
    try:
        header, msg = decode(payload, cls, key="f/key")
    except ProtocolError as e:
        assert e.schema == cls.SCHEMA  # type: ignore[attr-defined]
        _assert_names_a_field(e, cls)
    else:
        assert type(msg) is cls and header.seq == seq
        assert same(decode(encode(msg), cls)[1], msg)  # what was accepted is a valid message


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cls=st.sampled_from(ALL_TYPES), data=st.data(), hdr=HEADERS)
def test_near_valid_messages_name_the_field_they_break(
    cls: type, data: st.DataObject, hdr: tuple[int, int, str]
) -> None:
    """Valid messages with one field replaced by an arbitrary value or removed: the payload is
    accepted as a valid message, or refused naming that field (or the header key)."""
    msg = data.draw(message_strategy(cls))
    d = msgpack.unpackb(encode(msg, seq=hdr[0], stamp_ns=hdr[1], src=hdr[2]))
    name = data.draw(st.sampled_from([*_names(cls), *sorted(HEADER_KEYS)]))
    if data.draw(st.booleans()):
        d[name] = data.draw(MSGPACK_VALUES)
    else:
        d.pop(name, None)
    payload = msgpack.packb(d, use_bin_type=True)
    assert_decoder_agrees(payload, cls)
    assert_decoder_agrees(payload, None)
    try:
        _, back = decode(payload, cls, key="f/key")
    except ProtocolError as e:
        assert e.field.split("[")[0].split(".")[0] == name or (name == "_schema" and e.field == ""), (name, e)
    else:
        assert same(decode(encode(back), cls)[1], back)


# ------------------------------------------------------------------ named failures


def _raw(cls: type, **fields: Any) -> bytes:
    d = {"_schema": cls.SCHEMA, "_v": cls.VERSION, "_seq": 0, "_stamp": 0, "_src": "t"}  # type: ignore[attr-defined]
    d.update(fields)
    return msgpack.packb(d, use_bin_type=True)


def _error(payload: bytes, cls: type | None = None) -> ProtocolError:
    with pytest.raises(ProtocolError) as ei:
        decode(payload, cls, key="robots/a/state")
    assert_decoder_agrees(payload, cls)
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
    assert e.field == "yaw" and e.reason == "missing required field"
    e = _error(msgpack.packb({"_schema": "apprentice.Clock", "_v": 1, "_stamp": 0, "_src": ""}))
    assert e.field == "_seq" and e.reason == "missing required field"


def test_wrong_type() -> None:
    e = _error(_raw(RobotState, **_good_state(tick="one")))
    assert e.field == "tick" and e.reason == "expected int, got str"
    e = _error(_raw(RobotState, **_good_state(x=True)))
    assert e.field == "x" and e.reason == "expected float, got bool"
    assert str(e) == "robots/a/state: apprentice.RobotState.x: expected float, got bool"


def test_oversized_array_and_string() -> None:
    e = _error(_raw(RobotState, **_good_state(joints=[0.0] * 17)))
    assert e.field == "joints" and "length <= 16" in e.reason
    e = _error(_raw(RobotState, **_good_state(name="n" * 65)))
    assert e.field == "name" and "length <= 64" in e.reason


def test_out_of_range_and_choices_and_non_finite() -> None:
    assert _error(_raw(RobotState, **_good_state(gripper=1.5))).reason == "expected float <= 1.0"
    assert _error(_raw(RobotState, **_good_state(fault="broken"))).reason == "invalid enum value 'broken'"
    for bad in (float("nan"), float("inf"), -float("inf")):
        assert _error(_raw(RobotState, **_good_state(x=bad))).field == "x"
        assert _error(_raw(RobotState, **_good_state(joints=[0.0, bad]))).field == "joints[1]"
        assert _error(_raw(RobotState, **_good_state(gripper=bad))).field == "gripper"
    assert _error(_raw(RobotState, **_good_state(held=-2))).reason == "expected int >= -1"
    # NaN where it is declared allowed
    from protocols.messages import RewardEstimate, TransitionCounts

    _, r = decode(_raw(RewardEstimate, weights=[], features=[], ile=float("inf")), RewardEstimate)
    assert r.ile == float("inf") and math.isnan(r.policy_divergence_pct)
    _, t = decode(_raw(TransitionCounts, sampler="p", episodes=[1], linf=[float("nan")]), TransitionCounts)
    assert math.isnan(t.linf[0])


def test_nested_error_names_the_path() -> None:
    decode(_raw(Event, kind="contact"), Event)  # a valid nested item on its own
    bad_item = {"kind": "sorted", "bin": "purple"}
    e = _error(_raw(Events, tick=0, sim_time=0.0, events=[{"kind": "contact"}, bad_item]), Events)
    assert e.field == "events[1].bin" and e.schema == "apprentice.Events"
    e = _error(_raw(Events, tick=0, sim_time=0.0, events=[{"kind": "contact"}, {"bin": "red"}]), Events)
    assert e.field == "events[1].kind" and e.reason == "missing required field"


def test_wrong_expected_type() -> None:
    payload = encode(Clock(tick=1, sim_time=0.1, dt=0.1))
    e = _error(payload, Telemetry)
    assert e.field == "_schema" and "expected apprentice.Telemetry" in e.reason


def test_oversized_payload_and_non_map() -> None:
    e = _error(b"\x00" * (MAX_PAYLOAD + 1))
    assert "exceeds" in e.reason
    assert "not a map" in _error(msgpack.packb([1, 2, 3])).reason
    assert "not msgpack" in _error(b"\xc1").reason
    assert "not msgpack" in _error(encode(Clock(tick=1, sim_time=0.1, dt=0.1)) + b"\x00").reason
    assert "not bytes" in _error(None).reason  # type: ignore[arg-type]


def test_map_value_of_wrong_type() -> None:
    e = _error(_raw(TrialResult, trial=0, metrics={"a": 1.0, "b": "x"}), TrialResult)
    assert e.field == "metrics[...]" and e.reason == "expected float, got str"
    # a map key that is not a string is refused, naming the field
    e = _error(_raw(TrialResult, trial=0, metrics={1: 1.0}), TrialResult)
    assert e.field == "metrics" and e.reason == "map key: expected str, got int"


def test_unknown_field_is_ignored_whatever_it_holds() -> None:
    """Forward compatibility: a field this version does not know is skipped."""
    payload = _raw(TrialResult, trial=3, metrics={"a": 1.0}, newer={0: [None, {"x": b""}]})
    assert_decoder_agrees(payload, TrialResult)
    _, msg = decode(payload, TrialResult)
    assert msg.trial == 3 and msg.metrics == {"a": 1.0}


def test_float_field_takes_int_and_gives_float() -> None:
    _, msg = decode(_raw(RobotState, **_good_state(x=3)), RobotState)
    assert msg.x == 3.0 and type(msg.x) is float


def test_numbers_of_other_types_encode_as_what_they_are() -> None:
    """numpy scalars in a field travel as the float or int they hold; other objects are refused."""
    msg = RobotState(tick=np.int64(4), sim_time=np.float64(0.5), name="e", x=np.float32(1.5), y=0.0, yaw=0.0)  # type: ignore[arg-type]
    _, back = decode(encode(msg), RobotState)
    assert (back.tick, back.sim_time, back.x) == (4, 0.5, 1.5)
    with pytest.raises(TypeError):
        encode(RobotState(tick=1, sim_time=0.0, name="e", x=object(), y=0.0, yaw=0.0))  # type: ignore[arg-type]


def test_messages_are_frozen_keyword_values() -> None:
    a = Clock(tick=1, sim_time=0.5, dt=0.2)
    assert a == Clock(tick=1, sim_time=0.5, dt=0.2) and hash(a) == hash(Clock(tick=1, sim_time=0.5, dt=0.2))
    with pytest.raises(AttributeError):
        a.tick = 2  # type: ignore[misc]
    with pytest.raises(TypeError):
        Clock(1, 0.5, 0.2)  # type: ignore[misc]


def test_spec_of_unregistered_type() -> None:
    with pytest.raises(TypeError):
        spec_of(int)
    with pytest.raises(TypeError):
        decoder(int)


def test_declarations_state_every_bound() -> None:
    """message() refuses a float that may be NaN without saying so, or a length left open."""

    class Open(Message):
        x: float

    class Long(Message):
        s: str

    class Fine(Message):
        x: Real
        s: Annotated[str, msgspec.Meta(max_length=8)]
        r: Annotated[float, msgspec.Meta(ge=0.0, le=FMAX)]

    for cls in (Open, Long):
        with pytest.raises(TypeError):
            message(f"test.{cls.__name__}")(cls)
    try:
        message("test.Fine")(Fine)
        assert decode(encode(Fine(x=1.0, s="ok", r=0.0)), Fine)[1] == Fine(x=1.0, s="ok", r=0.0)
        with pytest.raises(TypeError):
            message("test.Fine")(Fine)  # twice
    finally:
        codec.REGISTRY.pop("test.Fine", None)
        codec._SPECS.pop(Fine, None)
    with pytest.raises(TypeError):

        class Private(Message):
            _x: int

        message("test.Private")(Private)


def test_typed_decoder_refuses_other_types_versions_and_sizes_like_decode() -> None:
    """The subscribers' decoder: a payload of another schema, of an unknown version of its own
    schema, too large, or not bytes is refused with decode()'s own error; a valid one is built,
    and its header's sequence, stamp and source are read - and refused - when asked for."""
    dec = decoder(Telemetry)
    good = encode(Telemetry(tick=3, t=0.0, x=1.0, y=2.0, z=0.0, qx=0.0, qy=0.0, qz=0.0, qw=1.0), seq=7, src="s")
    header, msg = dec(good, "k")
    assert isinstance(header, PendingHeader) and (header.schema, header.version) == ("apprentice.Telemetry", 1)
    assert (header.seq, header.src, msg.tick, msg.x) == (7, "s", 3, 1.0)
    assert header.read() == decode_header(good)
    clock = encode(Clock(tick=1, sim_time=0.1, dt=0.01), seq=1)
    future = msgpack.packb({**msgpack.unpackb(good), "_v": 99})
    huge = good + b"\x00" * MAX_PAYLOAD
    assert dec(bytearray(good), "k") == decode(good, Telemetry)  # not bytes: decode takes it
    assert dec(memoryview(good), "k") == decode(good, Telemetry)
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
    for payload, words in (
        (msgpack.packb({**msgpack.unpackb(good), "_seq": -1}), "_seq"),
        (msgpack.packb({**msgpack.unpackb(good), "_src": 5}), "_src"),
    ):
        header, msg = dec(payload, "k")
        assert msg.tick == 3
        with pytest.raises(ProtocolError) as err:
            values(header)
        with pytest.raises(ProtocolError) as ref:
            decode(payload, Telemetry, key="k")
        assert str(err.value) == str(ref.value) and words in str(err.value), err.value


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


WIRE_V1_TYPES = {
    *("BestResponse", "Box", "Clock", "ControlRequest", "DebrisInfo", "Event", "Events", "IrlReply", "MdpState"),
    *("PlannerRequest", "Reply", "ResetRequest", "RewardEstimate", "RobotCmd", "RobotInfo", "RobotStart"),
    *("RobotState", "RunPhase", "SandboxReply", "SandboxRequest", "SandboxStep", "Skill", "Telemetry"),
    *("Trajectory", "TrajectoryStep", "TransitionCounts", "TrialResult", "World", "WorldInfo"),
}
"""The message types of tests/data/wire_v1 (every type there was when it was made; a type declared
since is covered by the property tests over ALL_TYPES, not by the recording)."""


def test_wire_v1_recording_decodes() -> None:
    """Payloads written by the codec before it became one msgspec declaration per type (one
    message of every type, and the older shape without defaulted fields; see
    tests/data/make_wire_v1.py) decode to the same fields, with the same header, forever; a field
    declared since then is not in them and takes its default."""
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
        # a field declared since the recording was made takes its default
        defaults = to_dict(cls(**{k: getattr(msg, k) for k in expected}))
        assert set(expected) <= set(got) and _plain(got) == _plain({**defaults, **expected}), cls
        typed_header, typed = decoder(cls)(payload, "k")  # the subscribers' decoder
        assert values(typed_header) == values(header)
        assert _plain(msgspec.to_builtins(typed, builtin_types=(bytes,))) == _plain(got)
        assert decode_header(payload) == header
    assert {c.__name__ for c in seen} == WIRE_V1_TYPES  # every type there was then, each decoded above


def test_subscription_counts_a_header_that_does_not_validate_when_read(hub: Settings) -> None:
    """Node.subscribe: a valid message whose header's sequence is not is delivered to a handler
    that never reads it, and counted as malformed - not delivered - where the handler reads it."""
    good = encode(Telemetry(tick=3, t=0.0, x=1.0, y=2.0, z=0.0, qx=0.0, qy=0.0, qz=0.0, qw=1.0), seq=7, src="s")
    bad_seq = msgpack.packb({**msgpack.unpackb(good), "_seq": -1})
    with Node("test", hub) as node:
        key_a, key_b = node.keys.toy("a"), node.keys.toy("b")
        ticks: list[int] = []
        seqs: list[int] = []
        node.subscribe(key_a, Telemetry, lambda _k, _h, m: ticks.append(m.tick))
        node.subscribe(key_b, Telemetry, lambda _k, h, _m: seqs.append(h.seq))
        pubs = [node.session.declare_publisher(k) for k in (key_a, key_b)]
        for p in pubs:
            p.put(bad_seq)
            p.put(good)
        assert wait_for(lambda: len(ticks) == 2 and len(seqs) == 1 and node.bad.total == 1, timeout=10)
        assert seqs == [7] and ticks == [3, 3]
        assert list(node.bad.counts) == [(key_b, "apprentice.Telemetry._seq: expected int >= 0")]
