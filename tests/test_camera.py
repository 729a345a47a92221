"""The rendered camera and the observer's ``--source camera`` (docs/camera.md).

* perception on recorded frames of a real run (tests/data/camera_run.msgpack-list, made by
  tests/data/make_camera_run.py): the base within 6 cm of the sim's pose, the arm, the hand and
  the table read right wherever perception says it saw them;
* a frame in which the learner hides the expert (a side camera; and the default camera with the
  learner's colour painted over the expert, as a same-height learner cannot come between them
  from 6 m up): not visible, the belief's confidence falls and no action is inferred or changed;
* the filter on a hand-built sequence with a dropped frame;
* the Foxglove export of the recorded camera frames: foxglove.CompressedImage and
  foxglove.CameraCalibration, decoded with the SDK's own schemas;
* bad camera options: one line, exit 2 (the camera process and ``apprentice run``).
"""

from __future__ import annotations

import io
import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from foxglove import messages as fm
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from PIL import Image

from protocols import codec
from protocols import messages as m
from protocols.camera import CameraSpec
from protocols.task import ARM_EXTENDED_LIFT, EXTEND, GOTO_PICKUP, arm_state
from services.nodes.observer.belief import Belief
from services.nodes.observer.camera_source import CameraTracker
from services.nodes.observer.perception import LEARNER_RGB, Percept, Scene, decode_image, perceive
from services.nodes.observer.watch import Watcher

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "camera_run.msgpack-list"
POSE_TOLERANCE_M = 0.06


def _recorded() -> list[tuple[str, bytes, Any]]:
    return [(k, p, codec.decode(p, None, key=k)[1]) for k, p in msgpack.unpackb(DATA.read_bytes())]


def _world_at(worlds: list[m.World], tick: int) -> m.World:
    return max((w for w in worlds if w.tick <= tick), key=lambda w: w.tick)


@pytest.fixture(scope="module")
def scene() -> Scene:
    from sim_host.host import world_info
    from sim_host.world import RobotSpec, SimWorld

    with SimWorld([RobotSpec("expert", 3), RobotSpec("learner", 2)]) as w:
        return Scene.of(world_info(w), "expert")


def test_perception_on_recorded_frames_of_a_real_run(scene: Scene) -> None:
    rows = _recorded()
    frames = [x for _, _, x in rows if isinstance(x, m.CameraFrame)]
    states = {x.tick: x for _, _, x in rows if isinstance(x, m.RobotState)}
    worlds = [x for _, _, x in rows if isinstance(x, m.World)]
    assert len(frames) > 40 and all(f.data and f.encoding == "png" for f in frames)
    arm_checked = hand_seen = held_closed = table_seen = 0
    worst = 0.0
    for f in frames:
        s, w = states[f.tick], _world_at(worlds, f.tick)
        img = decode_image(f)
        assert img is not None and img.shape == (f.height, f.width, 3)
        pc = perceive(img, f, scene)
        assert pc.visible, f.tick
        err = math.hypot(pc.x - s.x, pc.y - s.y)
        worst = max(worst, err)
        assert err <= POSE_TOLERANCE_M, (f.tick, err)
        lift = s.joints[1]
        if abs(lift - ARM_EXTENDED_LIFT) > 0.2:  # not in mid-move across the threshold
            arm_checked += 1
            assert (pc.reach > scene.extended_reach) == (arm_state(s.joints) == 1), (f.tick, pc.reach, lift)
        held = next((d.colour for d in w.debris if d.id == s.held), None) if s.held >= 0 else None
        if pc.hand in ("red", "green"):
            hand_seen += 1
            assert pc.hand == held, (f.tick, pc.hand, held)  # a ball seen in the gripper is the held one
        if held is not None and arm_state(s.joints) == 0:
            held_closed += 1
        if pc.table_balls >= 0:
            table_seen += 1
            on_table = sum(1 for d in w.debris if d.where == "table")
            assert (pc.table_balls == 0) == (on_table == 0), (f.tick, pc.table_balls, on_table)
    assert arm_checked > 30 and table_seen > 30
    # a carried ball is 2 pixels at 240 x 180, often behind the fingers: seen in 11 of 25 frames
    # of this run (docs/camera.md); the belief keeps it, as the model lets no ball leave a closed hand
    assert hand_seen >= held_closed / 3 > 0, (hand_seen, held_closed)
    assert worst < POSE_TOLERANCE_M


def _overhead_and_side(scene: Scene) -> tuple[list[m.CameraFrame], list[m.CameraFrame]]:
    """Frames of the expert standing at the pickup station with its arm out: from above, and from
    a camera low at the west wall with the learner in line between it and the expert."""
    from sim_host import layout as L
    from sim_host.camera import Renderer, Snapshot
    from sim_host.world import RobotSpec, SimWorld, Start

    robots = [RobotSpec("expert", 3), RobotSpec("learner", 2)]
    side = CameraSpec(eye=(-0.45, 3.2, 0.55), target=(1.8, 3.2, 0.35), up=(0.0, 0.0, 1.0), fov=30.0)
    out: tuple[list[m.CameraFrame], list[m.CameraFrame]] = ([], [])
    with SimWorld(robots) as w:
        w.reset(1, 4, [Start("expert", 3, 5), Start("learner", 2, 5)])
        w.teleport("learner", L.DEFAULT_LAYOUT.station_pose(2, 5), L.REST_POSE, 1.0)
        world = m.World(tick=0, sim_time=0.0, debris=w.debris_infos(), episode=1)
        poses = [L.REST_POSE] * 6 + [(0.0, 0.9, 1.1, 1.1)] * 12  # arm closed (the hand seen empty), then out
        for i, spec in enumerate((CameraSpec(), side)):
            r = Renderer(spec, robots)
            try:
                for tick, arm in enumerate(poses if i == 0 else poses[-12:]):
                    w.teleport("expert", L.DEFAULT_LAYOUT.station_pose(3, 5), arm, 1.0)
                    snap = Snapshot(tick, {n: w.robot_state(n, tick, 1) for n in ("expert", "learner")}, world)
                    out[i].append(r.frame(tick, snap, 1, 1, 0.2 * tick))
            finally:
                r.close()
    return out


def _occluded(tr: CameraTracker, seen: list[m.CameraFrame], hidden: list[m.CameraFrame]) -> list[float]:
    """Feed ``seen`` then ``hidden`` (restamped to follow it) and flush; the live confidences of the hidden ticks."""
    for f in seen:
        tr.tick(1, f.tick, f.sim_time, f)
    confs = []
    for i, f in enumerate(hidden):
        tick = len(seen) + i
        _, p = tr.tick(1, tick, 0.2 * tick, m.CameraFrame(**{**_fields(f), "tick": tick, "sim_time": 0.2 * tick}))
        confs.append(p)
    tr.flush()
    return confs


def _reference(scene: Scene, seen: list[m.CameraFrame]) -> tuple[list[tuple[int, tuple[int, ...]]], float]:
    """The steps (action, state) the frames ``seen`` alone give, and the live confidence at the last."""
    tr = CameraTracker(Watcher("expert"), scene, Belief())
    p = 0.0
    for f in seen:
        _, p = tr.tick(1, f.tick, f.sim_time, f)
    tr.flush()
    ep = tr.watcher.current
    assert ep is not None and ep.inferrer.current == (3, 5, 0, 1, 0), ep
    return [(s.action, s.state) for s in ep.steps], p


def _check_hidden(tr: CameraTracker, confs: list[float], seen_p: float, ref: list[tuple[int, tuple[int, ...]]]) -> None:
    assert seen_p > 0.8, seen_p
    assert all(b < a for a, b in zip([seen_p, *confs], confs, strict=False)), confs  # falls every tick
    assert confs[-1] < tr.min_confidence  # so low that the estimate is no longer used
    ep = tr.watcher.current
    assert ep is not None
    assert [(s.action, s.state) for s in ep.steps] == ref  # no action invented, none changed
    assert ep.inferrer.current == (3, 5, 0, 1, 0)  # the last accepted state holds


def test_a_frame_where_the_learner_hides_the_expert_lowers_confidence_and_infers_nothing(scene: Scene) -> None:
    """From a camera low at the west wall, the learner at its pickup station hides the expert."""
    above, side = _overhead_and_side(scene)
    hidden = perceive(decode_image(side[0]), side[0], scene)  # type: ignore[arg-type]
    assert not hidden.visible, hidden
    ref, seen_p = _reference(scene, above)
    tr = CameraTracker(Watcher("expert"), scene, Belief())
    confs = _occluded(tr, above, side + [side[-1]] * 28)  # the learner stays in the way for 8 sim s
    assert tr.unseen == len(confs)
    _check_hidden(tr, confs, seen_p, ref)


def _cover_expert(f: m.CameraFrame, scene: Scene, part: float) -> m.CameraFrame:
    """The frame with the learner's orange over the expert's blue pixels (all of them, or the
    fraction ``part`` of them nearest the learner's lane): the learner between camera and expert."""
    from sim_host.camera import encode

    img = decode_image(f)
    assert img is not None
    img = img.copy()
    chroma = img.astype(float) / np.maximum(img.astype(float).sum(axis=2, keepdims=True), 1.0)
    want = np.asarray(scene.target_rgb) / sum(scene.target_rgb)
    blue = (np.abs(chroma - want).max(axis=2) < 0.07) & (img.astype(float).sum(axis=2) > 60)
    vs, us = np.nonzero(blue)
    order = np.argsort(vs)  # image up is world -X: the learner's lane (x 1.0) is above the expert's (1.8)
    k = round(part * len(order))
    orange = (np.asarray(LEARNER_RGB) * 255).astype(np.uint8)
    img[vs[order[:k]], us[order[:k]]] = orange
    return m.CameraFrame(**{**_fields(f), "data": encode(img, f.encoding)})


def test_the_default_camera_with_the_learner_over_the_expert_lowers_confidence_and_infers_nothing(
    scene: Scene,
) -> None:
    """The default camera is 6 m up: a learner of the expert's height cannot come between them
    (next to the expert, the ray to its plate passes 1.5 m above the learner). So the learner's
    colour is painted over the expert's pixels, as if it stood between: wholly, then for all but
    a sliver (a fifth of the base left). Either way: not visible, the confidence falls, and no
    action is invented."""
    above, _ = _overhead_and_side(scene)
    ref, seen_p = _reference(scene, above)
    for part in (1.0, 0.8):
        cover = _cover_expert(above[-1], scene, part)
        pc = perceive(decode_image(cover), cover, scene)  # type: ignore[arg-type]
        assert not pc.visible, (part, pc)
        assert perceive(decode_image(above[-1]), above[-1], scene).visible  # type: ignore[arg-type]
        tr = CameraTracker(Watcher("expert"), scene, Belief())
        confs = _occluded(tr, above, [cover] * 30)
        assert tr.unseen == 30
        _check_hidden(tr, confs, seen_p, ref)


def _fields(f: m.CameraFrame) -> dict[str, Any]:
    return {k: getattr(f, k) for k in f.__struct_fields__}


def _pc(y: float, reach: float) -> Percept:
    return Percept(visible=True, x=1.8, y=y, yaw=math.nan, reach=reach, hand="none", table_balls=8)


def test_the_filter_on_a_hand_built_sequence_with_a_dropped_frame() -> None:
    """Row 6 -> row 5 (the pickup row) with a dropped frame on the way, then the arm out: one goto
    and an extend; the dropped frame lowers the confidence and moves nothing."""
    tr = CameraTracker(Watcher("expert"), Scene(), Belief(), min_confidence=0.6)
    seq: list[Percept | None] = [_pc(4.0, 0.18)] * 10
    seq += [_pc(4.0 - 0.1 * i, 0.18) for i in range(1, 9)]  # 3.9 .. 3.2, crossing into row 5 at 3.6
    seq[5] = None  # dropped while standing
    seq[14] = None  # and right at the border of the rows
    seq += [_pc(3.2, 0.18)] * 8 + [_pc(3.2, 0.18 + 0.04 * i) for i in range(1, 7)] + [_pc(3.2, 0.42)] * 10
    confs = []
    for tick, pc in enumerate(seq):
        _, p = tr.percept(1, tick, 0.2 * tick, pc)
        confs.append(p)
    assert confs[5] < confs[4], (confs[4], confs[5])
    assert confs[6] > confs[5]  # the next frame brings it back
    tr.flush()  # the last lag ticks
    ep = tr.watcher.current
    assert ep is not None
    steps = [(s.action, s.state) for s in ep.steps]
    assert steps == [(GOTO_PICKUP, (3, 6, 0, 0, 0)), (EXTEND, (3, 5, 0, 0, 0))], steps
    probs = tr.trajectory(ep).probabilities
    assert len(probs) == 2 and all(0.6 <= p <= 1.0 for p in probs)


def _protobuf_class(schema_name: str, data: bytes) -> Any:
    fds = descriptor_pb2.FileDescriptorSet.FromString(data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def test_foxglove_export_of_a_camera_run_passes_the_image_schemas(tmp_path: Path) -> None:
    from services.nodes.recorder.core import Ledger, McapSink

    rows = _recorded()
    sink = McapSink(tmp_path / "rec.mcap", metadata={"namespace": "apprentice"}, records={}, ledger=Ledger())
    t0 = time.time_ns()
    for i, (key, payload, _) in enumerate(rows):
        sink.write(key, payload, t0 + i * 1000, codec.decode_header(payload, key=key))
    sink.close()
    out = tmp_path / "out.mcap"
    r = subprocess.run(
        [sys.executable, "-m", "services.cli", "export", "foxglove", str(tmp_path / "rec.mcap"), "-o", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    frames = [x for _, _, x in rows if isinstance(x, m.CameraFrame)]
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        by_topic = {c.topic: c for c in summary.channels.values()}
        img_ch, cal_ch = by_topic["/camera/overhead/image"], by_topic["/camera/overhead/calibration"]
        img_schema, cal_schema = summary.schemas[img_ch.schema_id], summary.schemas[cal_ch.schema_id]
        assert img_schema.name == "foxglove.CompressedImage" and cal_schema.name == "foxglove.CameraCalibration"
        assert img_schema.data == fm.CompressedImage.get_schema().data, "not the SDK's own schema"
        assert cal_schema.data == fm.CameraCalibration.get_schema().data
        Img = _protobuf_class(img_schema.name, img_schema.data)
        Cal = _protobuf_class(cal_schema.name, cal_schema.data)
        images, cals = [], []
        for _, ch, msg in reader.iter_messages(topics=[img_ch.topic, cal_ch.topic]):
            (images if ch.id == img_ch.id else cals).append(msg.data)
    assert len(images) == len(cals) == len(frames)
    for data, cal_data, frame in zip(images, cals, frames, strict=True):
        img = Img.FromString(data)
        assert img.format == "png" and img.frame_id == "camera_overhead"
        assert Image.open(io.BytesIO(img.data)).size == (frame.width, frame.height)
        cal = Cal.FromString(cal_data)
        assert (cal.width, cal.height) == (frame.width, frame.height)
        assert list(cal.K) == pytest.approx(list(frame.K)) and cal.K[0] > 0


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--rate", "-1"], "--rate -1"),
        (["--width", "0"], "--width 0"),
        (["--height", "0"], "--height 0"),
        (["--eye", "50,0,6"], "--eye 50,0,6: outside the world"),
        (["--eye", "1,2,-1"], "outside the world"),
        (["--target", "9,9,0"], "--target 9,9,0"),
        (["--drop", "1.5"], "--drop 1.5"),
        (["--latency", "-2"], "--latency -2"),
        (["--options", '{"widht": 3}'], "unknown camera option(s) widht"),
    ],
)
def test_a_bad_camera_option_is_one_line_and_exit_2(argv: list[str], needle: str) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "sim_host.camera", *argv], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr, r.stderr


@pytest.mark.parametrize(
    ("argv", "needle"),
    [(["--camera-rate", "-1"], "--camera-rate -1"), (["--camera-width", "0"], "--camera-width 0")],
)
def test_a_bad_camera_option_of_a_run_is_one_line_and_exit_2(argv: list[str], needle: str, tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "services.cli", "run", "--observer-source", "camera", "--out", str(tmp_path), *argv],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr


@pytest.mark.expensive
def test_a_run_with_the_camera_watches_the_expert_through_pixels(tmp_path: Path) -> None:
    """``apprentice run --observer-source camera`` end to end: the camera and the observer in the
    lockstep, the camera's options in the run's metadata, frames in the recording, and the
    observer's actions against the expert's skill log (the last drop of an episode that ends at it
    is hidden in the bin: 21 of 22 on seed 0 with 2 debris)."""
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "services.cli", "run", "--phase", "expert", "--trials", "1", "--n-debris", "2"]
    argv += ["--observer-source", "camera", "--camera-pixel-noise", "2", "--out", str(out), "--json", "--no-progress"]
    argv += ["--hub", "tcp/127.0.0.1:7481", "--namespace", "camtest"]
    r = subprocess.run(
        argv,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    metrics = json.loads(r.stdout.strip().splitlines()[-1])
    assert metrics["observer_match_pct"][0] >= 90.0, metrics["observer_match_pct"]
    frames = 0
    meta: dict[str, Any] = {}
    with open(out / "recording.mcap", "rb") as f:
        reader = make_reader(f)
        for rec in reader.iter_metadata():
            if rec.name == "apprentice.run":
                meta = dict(rec.metadata)
        for _, ch, _msg in reader.iter_messages():
            frames += ch.topic.endswith("/sensors/overhead/image")
    assert frames > 100
    assert meta.get("observer_source") == "camera" and '"pixel_noise": 2.0' in meta.get("camera", ""), meta
