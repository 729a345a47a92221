"""How tests/data/wire_v1.msgpack-list was made (run once, with the codec of commit 0c2db6d,
before the codec became one msgspec declaration per type): one valid message of every type in
``protocols.messages.ALL_TYPES``, every field set to a non-default value that its constraints
allow, encoded by that day's ``protocols.codec.encode``; then, for every type with defaults, the
same message as an older writer would have sent it - only the required fields (plain
``msgpack.packb`` of the header and those fields, the shape of a recording made before a
defaulted field existed, e.g. ``Trajectory.end``); then a few edge cases: float fields that
travel as msgpack integers, integers at the ends of msgpack's range.

The file is one msgpack array of ``[payload, expected]`` pairs: ``payload`` the bytes as they
travel, ``expected`` the message's fields as plain data (nested messages as maps, tuples as
arrays) - what a decoder must give back, defaults included. It is the wire's compatibility
contract (tests/test_codec.py::test_wire_v1_recording_decodes); do not regenerate it.

    .venv/bin/python tests/data/make_wire_v1.py
"""

from __future__ import annotations

import dataclasses
import math
import typing
from pathlib import Path
from typing import Any

import msgpack

from protocols import messages as m
from protocols.codec import decode, encode, to_dict
from protocols.messages import ALL_TYPES

OUT = Path(__file__).with_name("wire_v1.msgpack-list")


def value(tp: Any, meta: dict[str, Any], salt: int) -> Any:
    """A valid value of ``tp`` under the F() constraints in ``meta``, chosen away from defaults."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    lo, hi, choices = meta.get("lo"), meta.get("hi"), meta.get("choices")
    max_len = meta.get("max_len") or 4096
    if choices is not None:
        return choices[-1 - salt % len(choices)]
    if tp is bool:
        return True
    if tp is int:
        if lo is not None and hi is not None:
            return int(hi) if salt % 2 else int(lo) + (int(hi) - int(lo)) // 3
        if lo is not None:
            return int(lo) + 1_000_003 * (salt + 1)
        return -(2**40) - salt
    if tp is float:
        if meta.get("nan"):
            return (float("nan"), 0.125, -3.5e-7)[salt % 3]
        if lo is not None and hi is not None:
            return lo + (hi - lo) * 0.375
        if lo is not None:
            return lo + 1234.5625 + salt
        return -0.1 * (salt + 1)
    if tp is str:
        s = f"é·{salt}-ünïcode-name"
        return s[:max_len]
    if tp is bytes:
        return bytes((7 * i + salt) % 8 for i in range(min(max_len, 12)))
    inner = {k: v for k, v in meta.items() if k != "max_len"}
    if origin is tuple:
        return tuple(value(args[0], inner, salt + i) for i in range(min(max_len, 3)))
    if origin is dict:
        return {"alpha": 1.5, "beta": -2.25, "ünï": 1e300}
    return build(tp, salt)


def build(cls: type, salt: int = 0) -> Any:
    hints = typing.get_type_hints(cls)
    kw = {}
    for i, f in enumerate(dataclasses.fields(cls)):
        kw[f.name] = value(hints[f.name], dict(f.metadata) if f.metadata else {}, salt + i)
    return cls(**kw)


def same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    return type(a) is type(b) and a == b


def main() -> None:
    pairs: list[list[Any]] = []
    for n, cls in enumerate(ALL_TYPES):
        msg = build(cls, n)
        payload = encode(msg, seq=1000 + n, stamp_ns=1_700_000_000_000_000_000 + n, src=f"maker:{n}:abcdef")
        pairs.append([payload, to_dict(msg)])
        required = [f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING]
        if len(required) < len(dataclasses.fields(cls)):
            head = {"_schema": cls.SCHEMA, "_v": cls.VERSION, "_seq": n, "_stamp": n, "_src": "older"}  # type: ignore[attr-defined]
            d = {**head, **{k: to_dict(msg)[k] for k in required}}
            old = msgpack.packb(d, use_bin_type=True)
            pairs.append([old, to_dict(decode(old, cls)[1])])
    # floats written as ints (a dataclass took ``x=3`` as it was and msgpack wrote an int), and
    # integers at the ends of msgpack's range
    extras = [
        m.RobotState(tick=2**64 - 1, sim_time=0, name="e", x=3, y=-2, yaw=0, gripper=1, joints=(0, 1.5)),  # type: ignore[arg-type]
        m.Telemetry(tick=0, t=0, x=1, y=2, z=3, qx=0, qy=0, qz=0, qw=1),  # type: ignore[arg-type]
        m.World(tick=0, sim_time=0.0, debris=(), seed=-(2**63)),
        m.TrialResult(trial=0, metrics={"n": 3}),  # type: ignore[dict-item]
    ]
    for i, msg in enumerate(extras):
        payload = encode(msg, seq=2**63 - 1 - i, stamp_ns=2**63 - 1, src="")
        pairs.append([payload, to_dict(decode(payload)[1])])
    for payload, expected in pairs:  # what today's decoder gives back is what the file expects
        assert same(to_dict(decode(payload)[1]), expected)
    OUT.write_bytes(msgpack.packb(pairs, use_bin_type=True))
    print(f"{OUT}: {len(pairs)} payloads of {len(ALL_TYPES)} types, {OUT.stat().st_size} bytes")


if __name__ == "__main__":
    main()
