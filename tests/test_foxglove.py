"""``apprentice export foxglove``: a real recording (the recorder's own MCAP writer, split in
parts, one payload malformed, a logs/ folder beside it) becomes a file whose every channel
Foxglove decodes: the output is read back with the mcap library, every JSON message is checked
against its channel's JSON Schema, and the top view, transforms and logs are decoded with the
foxglove-sdk's own protobuf schemas."""

from __future__ import annotations

import base64
import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from foxglove import messages as fm
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader

from protocols.codec import encode
from protocols.keys import Keys
from protocols.messages import (
    BestResponse,
    Clock,
    DebrisInfo,
    MdpState,
    RewardEstimate,
    RobotState,
    Skill,
    Trajectory,
    TrajectoryStep,
    World,
)
from services.nodes.recorder.core import Ledger, McapSink
from services.nodes.recorder.reader import recording_parts
from services.tools.foxglove.sdk import json_schema

ROOT = Path(__file__).resolve().parents[1]
APPRENTICE = [sys.executable, "-m", "services.cli"]
FOXGLOVE_ENCODINGS = {"json", "protobuf", "flatbuffer", "ros1", "cdr"}
SDK_TYPES = {
    "foxglove.SceneUpdate": fm.SceneUpdate,
    "foxglove.FrameTransforms": fm.FrameTransforms,
    "foxglove.Log": fm.Log,
}
NS = "fx"
TICKS = 40


def _protobuf_class(schema_name: str, data: bytes) -> Any:
    """The message class of a protobuf schema record (a FileDescriptorSet), as Foxglove reads it."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def _recording(tmp_path: Path, **sink_args: int) -> tuple[Path, int]:
    """A two-robot run of TICKS ticks, written by the recorder's MCAP sink (in parts of ~8 KiB)."""
    k = Keys(NS)
    sink_args = sink_args or {"split_bytes": 8_000}
    run = {"apprentice.run": {"seed": "0", "namespace": NS}}
    sink = McapSink(tmp_path / "rec.mcap", metadata={"namespace": NS}, records=run, ledger=Ledger(), **sink_args)
    t0 = time.time_ns()
    seq = 0

    def put(key: str, msg: Any, t: int) -> None:
        nonlocal seq
        seq += 1
        payload = encode(msg, seq=seq, stamp_ns=t, src="test")
        from protocols.codec import decode_header

        sink.write(key, payload, t, decode_header(payload, key=key))

    steps: list[TrajectoryStep] = []
    for tick in range(TICKS):
        t = t0 + tick * 20_000_000
        held = 3 if tick >= 20 else -1
        for name, x, lift in (("expert", 1.8, 0.9 if tick >= 10 else -0.8), ("learner", 0.9, -0.8)):
            s = RobotState(
                tick=tick,
                sim_time=tick * 0.2,
                name=name,
                x=x,
                y=3.2 - 0.01 * tick,
                yaw=math.pi,
                joints=(0.0, lift, 1.0, 0.5),
                gripper=0.2 if name == "expert" and held >= 0 else 1.0,
                held=held if name == "expert" else -1,
            )
            put(k.robot_state(name), s, t)
        debris = tuple(
            DebrisInfo(
                id=i,
                colour="red" if i % 2 else "green",
                x=1.35,
                y=3.0 + 0.05 * i,
                z=0.36,
                where="held" if (i == 3 and held >= 0) else "table",
                holder="expert" if (i == 3 and held >= 0) else "",
            )
            for i in range(6)
        )
        put(k.world, World(tick=tick, sim_time=tick * 0.2, debris=debris, episode=1), t + 1)
        put(
            k.mdp_state("expert"),
            MdpState(tick=tick, sim_time=tick * 0.2, target="expert", state=(3, 5, 0, 1, 0), index=7),
            t + 2,
        )
        if tick % 10 == 5:
            steps.append(TrajectoryStep(state=(3, 5, 0, 0, 0), action="extend", tick=tick))
            put(k.trajectory("expert"), Trajectory(target="expert", steps=tuple(steps), episode=1), t + 3)
            put(
                k.robot_skill("learner"),
                Skill(
                    tick=tick,
                    sim_time=0.2 * tick,
                    name="learner",
                    step=tick,
                    action="goto_red",
                    status="started",
                    state=(2, 5, 1, 0, 0),
                ),
                t + 4,
            )
        put(k.clock, Clock(tick=tick, sim_time=tick * 0.2, dt=0.2, rtf=20.0, episode=1), t + 5)
    # binary fields and a NaN, and one payload that does not decode
    put(k.planner_reward, RewardEstimate(weights=(1.0, 2.0), features=("a", "b"), policy=bytes(range(216))), t0 + 5)
    put(k.planner_policy, BestResponse(actions=b"\x00\x07" * 50), t0 + 6)
    sink.write(k.planner_counts, b"\xc1 not msgpack", t0 + 7, None)
    sink.close()
    logs = tmp_path / "logs"
    logs.mkdir()
    hms = time.strftime("%H:%M:%S", time.localtime(t0 / 1e9))
    (logs / "sim.log").write_text(
        f"[launcher] starting, pid 1\n{hms} sim[11] INFO sim_host ready\n{hms} sim[11] WARNING slow tick\n"
    )
    (logs / "observer.log").write_text(f"{hms} observer[12] ERROR lost the expert\n")
    return tmp_path / "rec.mcap", t0


def _read(path: Path) -> tuple[dict[int, Any], dict[int, Any], list[tuple[int, bytes, int]]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        msgs = [(c.id, m.data, m.log_time) for _, c, m in reader.iter_messages()]
        return dict(summary.channels), dict(summary.schemas), msgs


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, subprocess.CompletedProcess[str]]:
    tmp = tmp_path_factory.mktemp("fx")
    rec, _ = _recording(tmp)
    assert len(recording_parts(rec)) > 1, "the test recording should be a split set"
    out = tmp / "out.mcap"
    extra = ["--png", str(tmp / "top.png"), "--layout", str(tmp / "layout.json")]
    r = subprocess.run(
        [*APPRENTICE, "export", "foxglove", str(rec), "-o", str(out), "--json", *extra],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    return out, tmp, r


def test_every_channel_decodes_and_json_matches_its_schema(exported: Any) -> None:
    out, tmp, r = exported
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["refused"] == {f"{NS}/planner/counts": 1}
    assert res["logs"] == str(tmp / "logs") and res["log_lines"] == 4
    channels, schemas, msgs = _read(out)
    topics = {c.topic for c in channels.values()}
    assert {"/scene", "/tf", "/log", "/inference", f"{NS}/sim/clock", f"{NS}/planner/reward"} <= topics
    per_channel: dict[int, list[bytes]] = {}
    for cid, data, _ in msgs:
        per_channel.setdefault(cid, []).append(data)
    for ch in channels.values():
        assert ch.message_encoding in FOXGLOVE_ENCODINGS, ch.topic
        schema = schemas[ch.schema_id]
        if ch.message_encoding == "json":
            assert schema.encoding == "jsonschema"
            js = json.loads(schema.data)
            jsonschema.Draft202012Validator.check_schema(js)
            validator = jsonschema.Draft202012Validator(js)
            for data in per_channel[ch.id]:
                validator.validate(json.loads(data))  # raises with the field that does not fit
        else:
            assert ch.message_encoding == "protobuf" and schema.encoding == "protobuf"
            assert schema.data == SDK_TYPES[schema.name].get_schema().data, "not the SDK's own schema"
    # binary fields are base64 and say so; a NaN is null and the schema allows it
    reward = next(c for c in channels.values() if c.topic == f"{NS}/planner/reward")
    js = json.loads(schemas[reward.schema_id].data)
    assert js["properties"]["policy"]["contentEncoding"] == "base64"
    assert js["properties"]["ile"]["type"] == ["number", "null"]
    row = json.loads(per_channel[reward.id][0])
    assert base64.b64decode(row["policy"]) == bytes(range(216)) and row["ile"] is None
    assert row["_schema"] == "apprentice.RewardEstimate" and row["_seq"] > 0
    with open(out, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta["apprentice.run"] == {"seed": "0", "namespace": NS} and "apprentice.export" in meta


def test_scene_updates_validate_against_the_sdk_schema_and_show_the_run(exported: Any) -> None:
    out, tmp, _ = exported
    channels, schemas, msgs = _read(out)
    by_topic = {c.topic: c for c in channels.values()}
    classes = {
        t: _protobuf_class(schemas[by_topic[t].schema_id].name, schemas[by_topic[t].schema_id].data)
        for t in ("/scene", "/tf", "/log", "/inference")
    }
    scenes = [classes["/scene"].FromString(d) for cid, d, _ in msgs if cid == by_topic["/scene"].id]
    assert len(scenes) == TICKS  # one per tick
    for sc in (scenes[0], scenes[len(scenes) // 2], scenes[-1]):
        ents = {e.id: e for e in sc.entities}
        assert {"floor", "table", "red_bin", "green_bin", "debris", "robot/expert", "robot/learner", "status"} <= set(
            ents
        )
        assert all(e.frame_id == "world" for e in sc.entities)
        assert len(ents["debris"].spheres) == 6
        red = [s for s in ents["debris"].spheres if s.color.r > 0.5]
        assert len(red) == 3 and all(abs(s.pose.position.x - 1.35) < 1e-9 for s in red)
        assert len(ents["robot/expert"].cylinders) == 1 and len(ents["robot/expert"].lines) == 1
    # the expert's arm is extended from tick 10 (reaching the station), its gripper closes on #3 at 20
    arm = lambda sc: next(e for e in sc.entities if e.id == "robot/expert").lines[0].points  # noqa: E731
    reach = lambda sc: math.dist((arm(sc)[0].x, arm(sc)[0].y), (arm(sc)[1].x, arm(sc)[1].y))  # noqa: E731
    assert reach(scenes[5]) < 0.1 and abs(reach(scenes[15]) - 0.45) < 1e-9
    text = lambda sc: "\n".join(t.text for e in sc.entities if e.id == "robot/expert" for t in e.texts)  # noqa: E731
    assert "holds #3" in text(scenes[25]) and "observer: (3,5,none,extended" in text(scenes[25])
    tfs = [classes["/tf"].FromString(d) for cid, d, _ in msgs if cid == by_topic["/tf"].id]
    assert len(tfs) == TICKS and {t.child_frame_id for t in tfs[0].transforms} == {"expert", "learner"}
    assert abs(tfs[-1].transforms[0].translation.y - (3.2 - 0.01 * (TICKS - 1))) < 1e-9
    logs = [classes["/log"].FromString(d) for cid, d, _ in msgs if cid == by_topic["/log"].id]
    assert [(lg.name, lg.level, lg.message) for lg in logs if lg.name == "observer"] == [
        ("observer", 4, "lost the expert")
    ]
    assert {lg.message for lg in logs} >= {"[launcher] starting, pid 1", "sim_host ready", "slow tick"}
    inf = [classes["/inference"].FromString(d).message for cid, d, _ in msgs if cid == by_topic["/inference"].id]
    assert "expert did extend in (3,5,none,closed,debris left) (step 1)" in inf
    assert "policy chose goto_red in (2,5,red,closed,debris left)" in inf
    assert (tmp / "top.png").stat().st_size > 10_000
    panels = json.dumps(json.loads((tmp / "layout.json").read_text()))
    assert '"panelType": "ThreeDee"' in panels and '"topicToRender": "/inference"' in panels


def test_json_schema_of_every_message_type_is_valid() -> None:
    from protocols.messages import ALL_TYPES

    for cls in ALL_TYPES:
        jsonschema.Draft202012Validator.check_schema(json_schema(cls))


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["nope.mcap", "-o", "{tmp}/o.mcap"], "nope.mcap: no such file"),
        (["{tmp}/bad.mcap", "-o", "{tmp}/o.mcap"], "not an MCAP file"),
        (["{rec}", "-o", "{tmp}/missing/o.mcap"], "does not exist"),
        (["{rec}", "-o", "{tmp}/o.mcap", "--logs", "{tmp}/nologs"], "--logs"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(exported: Any, argv: list[str], words: str) -> None:
    _, tmp, _ = exported
    (tmp / "bad.mcap").write_bytes(b"not mcap at all")
    argv = [a.format(tmp=tmp, rec=tmp / "rec.mcap") for a in argv]
    r = subprocess.run([*APPRENTICE, "export", "foxglove", *argv], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert words in r.stderr and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def _export(argv: list[str]) -> dict[str, Any]:
    r = subprocess.run(
        [*APPRENTICE, "export", "foxglove", *argv, "--json", "--no-logs"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    out: dict[str, Any] = json.loads(r.stdout)
    return out


def test_a_truncated_recording_exports_up_to_its_last_complete_record(tmp_path: Path) -> None:
    first, _ = _recording(tmp_path, chunk_bytes=2_000)  # one file of many chunks
    whole = _export([str(first), "-o", str(tmp_path / "whole.mcap")])
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(first.read_bytes()[: first.stat().st_size // 2])  # the recorder was killed mid-file
    res = _export([str(cut), "-o", str(tmp_path / "out.mcap")])
    assert 0 < res["scenes"] < whole["scenes"] and res["log_lines"] == 0
    channels, _, msgs = _read(tmp_path / "out.mcap")
    scene_id = next(c.id for c in channels.values() if c.topic == "/scene")
    assert sum(1 for cid, _, _ in msgs if cid == scene_id) == res["scenes"]


@pytest.mark.parametrize("every_s", [0.0, 0.05])
def test_the_live_views_lazy_decoding_draws_the_same_scenes(tmp_path: Path, every_s: float) -> None:
    """The live view decodes a pose, the world or an estimate only when a scene is due, and a
    command never; the scenes must be those of decoding everything."""
    import foxglove

    from services.nodes.recorder.reader import iter_merged, recording_files
    from services.tools.foxglove.scene import Scene
    from services.tools.foxglove.sdk import Bridge

    rec, _ = _recording(tmp_path)
    drawn: dict[bool, list[tuple[int, Scene]]] = {False: [], True: []}
    for lazy in (False, True):
        bridge = Bridge(
            foxglove.Context(),
            scene_every_s=every_s,
            lazy=lazy,
            want_json=lambda _ch: False,
            on_scene=lambda sc, t, lazy=lazy: drawn[lazy].append((t, sc)),
        )
        for _, msg in iter_merged(recording_files([rec])):
            bridge.payload(msg.key, msg.data, msg.log_time)
    assert drawn[True] == drawn[False]
    assert len(drawn[True]) == (TICKS if every_s == 0 else -(-TICKS // 3))  # ticks 20 ms apart: every 3rd


def test_a_damaged_recording_is_one_error_line_and_leaves_no_output(tmp_path: Path) -> None:
    rec, _ = _recording(tmp_path, chunk_bytes=2_000)
    data = bytearray(rec.read_bytes())
    pos = 8  # after the magic: walk the records to one in the middle and give it opcode 0
    while pos < len(data) // 2:
        pos += 9 + int.from_bytes(data[pos + 1 : pos + 9], "little")
    data[pos] = 0x00
    rec.write_bytes(bytes(data))
    out = tmp_path / "out.mcap"
    r = subprocess.run(
        [*APPRENTICE, "export", "foxglove", str(rec), "-o", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stderr
    assert str(rec) in r.stderr and "corrupted" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not out.exists()
