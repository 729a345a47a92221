"""What Foxglove is sent, for a file and for the live view alike: :class:`Bridge`.

A :class:`Bridge` owns channels in one ``foxglove.Context`` (an MCAP writer or the WebSocket
server is that context's sink) and takes a run's payloads as they were published
(:meth:`Bridge.payload`):

* every key becomes a ``json`` channel of that key, its JSON Schema the message's own (from the
  msgspec declarations, :func:`json_schema`): bytes as base64 (``contentEncoding: base64``) and
  a float that may be NaN as ``null``, which is what ``msgspec.json`` writes;
* ``/scene``: one ``foxglove.SceneUpdate`` per clock tick (:mod:`services.tools.foxglove.scene`);
* ``/tf``: ``foxglove.FrameTransforms``, world -> each robot's base;
* ``/inference``: ``foxglove.Log`` lines of what the observer infers the expert did and what
  the learner's policy chose, as they happen;
* ``/log``: ``foxglove.Log``, each service's log lines (:meth:`Bridge.log_line`).

The Foxglove channels use the SDK's own schemas (protobuf), so they are not written by hand here.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import foxglove
import msgspec
import msgspec.inspect as mi
from foxglove import channels as fch
from foxglove import messages as fm

from protocols import codec
from protocols import messages as m
from protocols.errors import ProtocolError
from protocols.keys import robot_kind

from .scene import WORLD_FRAME, Scene, SceneState, Shape, hand_text

SCENE_TOPIC = "/scene"
TF_TOPIC = "/tf"
LOG_TOPIC = "/log"
INFERENCE_TOPIC = "/inference"
SCENE_TYPES = (m.Clock, m.World, m.RobotState, m.Skill, m.MdpState, m.Trajectory)
"""What the top view and the inference log read."""
LATEST_ONLY = (m.World, m.RobotState, m.MdpState)
"""Of these the top view draws only the newest (a live view need not decode the others)."""
LEVELS = {
    "DEBUG": fm.LogLevel.Debug,
    "INFO": fm.LogLevel.Info,
    "WARNING": fm.LogLevel.Warning,
    "ERROR": fm.LogLevel.Error,
    "CRITICAL": fm.LogLevel.Fatal,
}

# ---------------------------------------------------------------- JSON channels


def _adjust(js: dict[str, Any], t: Any, nan: bool = False) -> None:
    """Make ``js`` (the codec's schema of type ``t``) say what the JSON carries: base64 bytes and
    ``null`` for a float that may be NaN (JSON has no NaN; msgspec writes null)."""
    if isinstance(t, mi.Metadata):
        return _adjust(js, t.type, nan or bool((t.extra or {}).get("nan")))
    if isinstance(t, mi.BytesType):
        js["contentEncoding"] = "base64"
        if t.max_length is not None:  # the bound is on the bytes; their base64 is 4 chars per 3
            js["maxLength"] = 4 * -(-t.max_length // 3)
    elif isinstance(t, mi.FloatType) and nan:
        js["type"] = ["number", "null"]
        js["description"] = (js.get("description", "") + " (null: NaN, not known)").strip()
    elif isinstance(t, mi.VarTupleType):
        _adjust(js["items"], t.item_type, nan)
    elif isinstance(t, mi.DictType):
        _adjust(js["additionalProperties"], t.value_type, nan)
    elif isinstance(t, mi.StructType):
        _adjust_fields(js, t.fields)


def _adjust_fields(js: dict[str, Any], fields: tuple[Any, ...]) -> None:
    for f in fields:
        _adjust(js["properties"][f.encode_name], f.type)


def json_schema(cls: type) -> dict[str, Any]:
    """The JSON Schema of a message type as its ``json`` channel carries it."""
    js = copy.deepcopy(codec.json_schema(cls))
    _adjust_fields(js, mi.type_info(cls).fields)  # type: ignore[attr-defined]
    return js


_JSON = msgspec.json.Encoder()


def json_payload(header: codec.Header, msg: Any) -> bytes:
    """The message as one JSON object: header keys first, as on the wire, then its fields."""
    head = _JSON.encode(
        {
            "_schema": header.schema,
            "_v": header.version,
            "_seq": header.seq,
            "_stamp": header.stamp_ns,
            "_src": header.src,
        }
    )
    body = _JSON.encode(msg)
    return head[:-1] + (b"," + body[1:] if len(body) > 2 else b"}")


# ---------------------------------------------------------------- Foxglove messages


def _ts(ns: int) -> fm.Timestamp:
    return fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _quat(yaw: float) -> fm.Quaternion:
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def _pose(s: Shape) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=s.x, y=s.y, z=s.z), orientation=_quat(s.yaw))


def _colour(s: Shape) -> fm.Color:
    r, g, b, a = s.rgba
    return fm.Color(r=r, g=g, b=b, a=a)


def scene_update(scene: Scene, stamp_ns: int) -> fm.SceneUpdate:
    """A :class:`Scene` as a ``foxglove.SceneUpdate`` in the world frame (entities replace
    themselves by id, so a viewer that joins late or seeks sees the whole picture)."""
    ts = _ts(stamp_ns)
    entities = []
    for ent in scene.entities:
        prims: dict[str, list[Any]] = {
            "cubes": [],
            "spheres": [],
            "cylinders": [],
            "lines": [],
            "texts": [],
            "arrows": [],
        }
        for s in ent.shapes:
            size = fm.Vector3(x=s.sx, y=s.sy, z=s.sz)
            if s.kind == "cube":
                prims["cubes"].append(fm.CubePrimitive(pose=_pose(s), size=size, color=_colour(s)))
            elif s.kind == "sphere":
                prims["spheres"].append(fm.SpherePrimitive(pose=_pose(s), size=size, color=_colour(s)))
            elif s.kind == "cylinder":
                prims["cylinders"].append(
                    fm.CylinderPrimitive(pose=_pose(s), size=size, bottom_scale=1.0, top_scale=1.0, color=_colour(s))
                )
            elif s.kind == "line":
                kind = fm.LinePrimitiveLineType.LineList if s.pairs else fm.LinePrimitiveLineType.LineStrip
                pts = [fm.Point3(x=x, y=y, z=z) for x, y, z in s.points]
                prims["lines"].append(fm.LinePrimitive(type=kind, thickness=s.sx, points=pts, color=_colour(s)))
            elif s.kind == "arrow":
                prims["arrows"].append(
                    fm.ArrowPrimitive(
                        pose=_pose(s),
                        shaft_length=0.7 * s.sx,
                        shaft_diameter=0.03,
                        head_length=0.3 * s.sx,
                        head_diameter=0.08,
                        color=_colour(s),
                    )
                )
            elif s.kind == "text":
                prims["texts"].append(
                    fm.TextPrimitive(pose=_pose(s), billboard=True, font_size=s.sz, color=_colour(s), text=s.text)
                )
            else:
                raise ValueError(f"unknown shape kind {s.kind!r}")
        entities.append(
            fm.SceneEntity(
                timestamp=ts,
                frame_id=WORLD_FRAME,
                id=ent.id,
                cubes=prims["cubes"],
                spheres=prims["spheres"],
                cylinders=prims["cylinders"],
                lines=prims["lines"],
                texts=prims["texts"],
                arrows=prims["arrows"],
            )
        )
    return fm.SceneUpdate(entities=entities)


def frame_transforms(scene: Scene, stamp_ns: int) -> fm.FrameTransforms:
    ts = _ts(stamp_ns)
    return fm.FrameTransforms(
        transforms=[
            fm.FrameTransform(
                timestamp=ts,
                parent_frame_id=WORLD_FRAME,
                child_frame_id=p.name,
                translation=fm.Vector3(x=p.x, y=p.y, z=0.0),
                rotation=_quat(p.yaw),
            )
            for p in scene.poses
        ]
    )


def log_message(stamp_ns: int, level: str, name: str, text: str) -> fm.Log:
    return fm.Log(timestamp=_ts(stamp_ns), level=LEVELS.get(level, fm.LogLevel.Unknown), message=text, name=name)


# ---------------------------------------------------------------- the bridge


@dataclass
class Counts:
    """What a bridge has sent and what it could not read."""

    messages: int = 0
    channels: int = 0
    scenes: int = 0
    logs: int = 0
    inferences: int = 0
    refused: dict[str, int] = field(default_factory=dict)


class Bridge:
    """Channels of one run in one Foxglove context; feed it payloads (and log lines).

    ``scene_every_s`` > 0 sends at most one scene per that many seconds of ``log_ns`` (the live
    view's rate limit); 0 sends one per tick (the export). ``want_json(channel)``: send a key's
    JSON only when it returns True (the live view: only while a client is subscribed).
    ``on_scene(scene, log_ns)`` sees every scene sent. ``lazy`` (the live view): while no one
    subscribes to a key's JSON channel its payloads are decoded only as far as the top view
    needs - not at all for what it never reads (commands, planner output), only the newest when a
    scene is due for poses, the world and the estimate (each key's channel is made from its first
    payload, so that it is advertised).
    """

    def __init__(
        self,
        context: foxglove.Context,
        *,
        scene_every_s: float = 0.0,
        want_json: Callable[[foxglove.Channel], bool] | None = None,
        on_scene: Callable[[Scene, int], None] | None = None,
        lazy: bool = False,
    ) -> None:
        self.context = context
        self.on_scene = on_scene
        self.lazy = lazy
        self._seen: dict[str, tuple[type, foxglove.Channel]] = {}
        """lazy: each key's message type and JSON channel, from its first payload"""
        self._latest: dict[str, tuple[bytes, int]] = {}
        """lazy: the newest undecoded payload of each key of a LATEST_ONLY type"""
        self.state = SceneState()
        self.counts = Counts()
        self.scene_every_ns = int(scene_every_s * 1e9)
        self.want_json = want_json
        self._last_scene_ns = -(2**62)
        self.scene_ch = fch.SceneUpdateChannel(SCENE_TOPIC, context=context)
        self.tf_ch = fch.FrameTransformsChannel(TF_TOPIC, context=context)
        self.log_ch = fch.LogChannel(LOG_TOPIC, context=context)
        self.inference_ch = fch.LogChannel(INFERENCE_TOPIC, context=context)
        self._json: dict[tuple[str, str, int], foxglove.Channel] = {}
        self._last_step: dict[str, int] = {}
        self._last_skill: dict[str, int] = {}

    def _json_channel(self, key: str, spec: codec.Spec) -> foxglove.Channel:
        ch = self._json.get((key, spec.schema, spec.version))
        if ch is None:
            js = json_schema(spec.cls)
            schema = foxglove.Schema(name=spec.schema, encoding="jsonschema", data=_JSON.encode(js))
            meta = {"schema_version": str(spec.version), "source": "apprentice msgpack, as JSON"}
            ch = foxglove.Channel(key, schema=schema, message_encoding="json", context=self.context, metadata=meta)
            self._json[(key, spec.schema, spec.version)] = ch
            self.counts.channels += 1
        return ch

    def payload(self, key: str, payload: bytes, log_ns: int) -> None:
        """One recorded or received payload: its JSON on its key's channel, and whatever of it
        the top view and the inference log need. A payload that does not decode is counted."""
        seen = self._seen.get(key)
        if seen is not None and not (self.want_json is not None and self.want_json(seen[1])):
            if self._skip(key, seen[0], payload, log_ns):
                return
        msg: Any
        try:
            header, msg = codec.decode(payload, None, key=key)
        except ProtocolError:
            self.counts.refused[key] = self.counts.refused.get(key, 0) + 1
            return
        self.message(key, header, msg, log_ns)

    def message(self, key: str, header: codec.Header, msg: Any, log_ns: int) -> None:
        spec = codec.spec_of(type(msg))
        ch = self._json_channel(key, spec)
        if self.lazy:
            self._seen[key] = (type(msg), ch)
            self._latest.pop(key, None)  # decoded here: what the scene has is newer
        if self.want_json is None or self.want_json(ch):
            ch.log(json_payload(header, msg), log_time=log_ns)
        self.counts.messages += 1
        self._infer(msg, log_ns)
        if self.state.feed(msg) and log_ns - self._last_scene_ns >= self.scene_every_ns:
            self._last_scene_ns = log_ns
            scene = self.state.scene()
            self.scene_ch.log(scene_update(scene, log_ns), log_time=log_ns)
            self.tf_ch.log(frame_transforms(scene, log_ns), log_time=log_ns)
            self.counts.scenes += 1
            if self.on_scene is not None:
                self.on_scene(scene, log_ns)

    def _skip(self, key: str, kind: type, payload: bytes, log_ns: int) -> bool:
        """lazy, and no one wants the key's JSON: True when ``payload`` need not be decoded now.
        A pose, a world or an estimate is kept undecoded until a scene is due (only the newest
        is drawn); a clock tick before then is dropped; what the scene never reads is dropped."""
        if kind in LATEST_ONLY:
            self._latest[key] = (payload, log_ns)
            self.counts.messages += 1
            return True
        if kind is m.Clock:
            if log_ns - self._last_scene_ns < self.scene_every_ns:
                self.counts.messages += 1
                return True
            for k, (data, _t) in self._latest.items():  # a scene is due: the newest of each
                try:
                    self.state.feed(codec.decode(data, None, key=k)[1])
                except ProtocolError:
                    self.counts.refused[k] = self.counts.refused.get(k, 0) + 1
            self._latest.clear()
            return False
        return not issubclass(kind, SCENE_TYPES)

    def _infer(self, msg: Any, log_ns: int) -> None:
        """The observer's newest inferred step and the learner's choices, as log lines."""
        text = ""
        if isinstance(msg, m.Trajectory) and msg.steps:
            n = len(msg.steps)
            if n != self._last_step.get(msg.target):
                self._last_step[msg.target] = n
                s = msg.steps[-1]
                text, name = f"{msg.target} did {s.action} in {hand_text(tuple(s.state))} (step {n})", "observer"
        elif isinstance(msg, m.MdpState):
            return
        elif isinstance(msg, m.Skill) and robot_kind(msg.name) == "learner" and msg.status == "started":
            if msg.step != self._last_skill.get(msg.name):  # every learner of a team (today: learner)
                self._last_skill[msg.name] = msg.step
                text, name = f"policy chose {msg.action} in {hand_text(tuple(msg.state))}", msg.name
        if text:
            self.inference_ch.log(log_message(log_ns, "INFO", name, text), log_time=log_ns)
            self.counts.inferences += 1

    def log_line(self, stamp_ns: int, level: str, name: str, text: str) -> None:
        self.log_ch.log(log_message(stamp_ns, level, name, text), log_time=stamp_ns)
        self.counts.logs += 1


__all__ = ["Bridge", "frame_transforms", "json_payload", "json_schema", "scene_update"]
