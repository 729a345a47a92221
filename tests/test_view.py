"""``apprentice view`` against a running lockstep sim: sim_host, the expert's controller and the
viewer as separate processes over real Zenoh; a WebSocket client speaking the Foxglove protocol
(``foxglove.websocket.v1``) subscribes to the top view and to a JSON channel and receives them
while the expert works. The viewer publishes nothing: no payload of the run comes from it, and
its own node info lists no publisher."""

from __future__ import annotations

import base64
import json
import re
import struct
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from websockets.sync.client import connect

from protocols.codec import decode_header
from protocols.messages import ControlRequest, NodeInfo, ResetReply, ResetRequest, RobotStart, SimStatus
from protocols.node import Node
from protocols.session import Settings
from services.run import procs
from tests.conftest import child_env, free_port, wait_for

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.integration
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
"""foxglove-sdk 0.30's server speaks the Foxglove WebSocket protocol under the name
``foxglove.sdk.v1`` (and refuses ``foxglove.websocket.v1`` alone); the messages are the same."""


def _protobuf_class(name: str, b64: str) -> Any:
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(b64))
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def _tick(scene: Any) -> int:
    status = next(e for e in scene.entities if e.id == "status")
    m = re.search(r"tick (\d+)", status.texts[0].text)
    assert m, status.texts[0].text
    return int(m[1])


def test_a_foxglove_client_sees_the_top_view_while_the_sim_runs(
    hub: Settings, spawn: Callable[..., subprocess.Popen[bytes]], tmp_path: Path
) -> None:
    node = Node("test_view", hub)
    k = node.keys
    sources: set[str] = set()
    lock = threading.Lock()

    def on_any(sample: Any) -> None:
        try:
            src = decode_header(sample.payload.to_bytes()).src
        except Exception:
            return
        with lock:
            sources.add(src.split(":", 1)[0])

    node.subscribe_raw(k.all, on_any)
    env = child_env(hub)
    port = free_port()
    try:
        spawn(procs.python_module("sim_host", "--robots", "expert", "--n-debris", "2"), env=env, log="sim.log")
        spawn(
            procs.python_module("robots.controller", "--robot", "expert", "--role", "expert", "--seed", "1"),
            env=env,
            log="controller.log",
        )
        spawn(
            procs.python_module("services.tools.foxglove", "--port", str(port), "--rate", "50"), env=env, log="view.log"
        )

        def logs() -> str:
            return "\n".join((tmp_path / n).read_text()[-1500:] for n in ("sim.log", "controller.log", "view.log"))

        assert wait_for(lambda: bool(node.alive(k.alive_controller("expert"), timeout=0.5)), 60), logs()
        assert wait_for(lambda: bool(node.alive(k.alive_service("viewer"), timeout=0.5)), 30), logs()
        reset = ResetRequest(seed=5, n_debris=2, robots=(RobotStart(name="expert", lane=3, row=6),))
        assert node.query_one(k.reset, reset, ResetReply, timeout=30).ok
        with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:  # type: ignore[list-item]
            assert ws.subprotocol in SUBPROTOCOLS
            channels: dict[str, dict[str, Any]] = {}
            info: dict[str, Any] = {}
            deadline = time.monotonic() + 20
            while "/scene" not in channels and time.monotonic() < deadline:
                msg = json.loads(ws.recv(timeout=10))
                if msg["op"] == "serverInfo":
                    info = msg
                elif msg["op"] == "advertise":
                    channels.update({c["topic"]: c for c in msg["channels"]})
            assert info, "no serverInfo"
            scene_ch = channels["/scene"]
            assert scene_ch["encoding"] == "protobuf" and scene_ch["schemaName"] == "foxglove.SceneUpdate"
            SceneUpdate = _protobuf_class("foxglove.SceneUpdate", scene_ch["schema"])
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": scene_ch["id"]}]}))
            assert node.query_one(k.control, ControlRequest(command="start"), SimStatus, timeout=10).ok
            scenes: list[Any] = []
            clocks: list[dict[str, Any]] = []
            clock_key = k.clock
            deadline = time.monotonic() + 60
            while (len(scenes) < 10 or len(clocks) < 5) and time.monotonic() < deadline:
                frame = ws.recv(timeout=20)
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg["op"] == "advertise":
                        channels.update({c["topic"]: c for c in msg["channels"]})
                        if clock_key in channels and not clocks:  # the JSON channel of a run key
                            clock_ch = channels[clock_key]
                            assert clock_ch["encoding"] == "json" and clock_ch["schemaEncoding"] == "jsonschema"
                            sub = [{"id": 2, "channelId": clock_ch["id"]}]
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": sub}))
                            clocks.append({})  # subscribed; real ones follow
                    continue
                op, sub_id, _log_time = struct.unpack_from("<BIQ", frame)
                assert op == 1  # MessageData
                if sub_id == 1:
                    scenes.append(SceneUpdate.FromString(frame[13:]))
                elif sub_id == 2:
                    clocks.append(json.loads(frame[13:]))
        assert len(scenes) >= 10, logs()
        ticks = [_tick(s) for s in scenes]
        assert ticks == sorted(ticks) and ticks[-1] > ticks[0], ticks  # the sim runs on under the view
        last = {e.id: e for e in scenes[-1].entities}
        assert {"floor", "table", "red_bin", "green_bin", "debris", "robot/expert", "status"} <= set(last)
        assert len(last["debris"].spheres) == 2
        real = [c for c in clocks if c]
        assert len(real) >= 4 and all(c["_schema"] == "apprentice.Clock" for c in real), clocks
        assert [c["tick"] for c in real] == sorted(c["tick"] for c in real)
        # read-only: nothing of the run came from the viewer, and it declares no publisher
        with lock:
            assert sources and "viewer" not in sources, sources
        viewer = node.query_one(k.node_info("viewer"), None, NodeInfo, timeout=5)
        assert viewer.role == "viewer" and viewer.publishes == (), viewer
    finally:
        node.close()


def test_run_with_view_serves_the_run_live(tmp_path: Path, namespace: str) -> None:
    """`apprentice run --view`: the viewer is a service of the run's manifest; a client that
    connects while the expert works receives its top view; the run's results are unchanged."""
    import sys

    port, out = free_port(), tmp_path / "run"
    argv = [sys.executable, "-m", "services.cli", "run", "--hub", f"tcp/127.0.0.1:{free_port()}"]
    argv += ["--namespace", namespace, "--no-progress", "--phase", "expert", "--trials", "1", "--n-debris", "12"]
    argv += ["--out", str(out), "--json", "--view", "--view-port", str(port)]
    run = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    scenes: list[Any] = []
    try:
        deadline = time.monotonic() + 120
        ws = None
        while ws is None and time.monotonic() < deadline and run.poll() is None:
            try:
                ws = connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=2)  # type: ignore[arg-type]
            except OSError:
                time.sleep(0.2)
        assert ws is not None, "the run's viewer never listened"
        with ws:
            while len(scenes) < 5 and time.monotonic() < deadline:
                frame = ws.recv(timeout=30)
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    for c in msg.get("channels", []) if msg["op"] == "advertise" else []:
                        if c["topic"] == "/scene":
                            scene_cls = _protobuf_class("foxglove.SceneUpdate", c["schema"])
                            sub = [{"id": 7, "channelId": c["id"]}]
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": sub}))
                elif struct.unpack_from("<BI", frame) == (1, 7):
                    scenes.append(scene_cls.FromString(frame[13:]))
        stdout, stderr = run.communicate(timeout=240)
    finally:
        procs.stop(run)  # type: ignore[arg-type]
    assert run.returncode == 0, stderr[-2000:]
    assert len(scenes) >= 5 and "robot/expert" in {e.id for e in scenes[-1].entities}
    assert json.loads(stdout.decode().strip().splitlines()[-1])["expert"]["sorted_correct"] == [12]
    assert "serving" in (out / "logs" / "viewer.log").read_text()
    assert f"live view: ws://127.0.0.1:{port} " in (stdout + stderr).decode()  # where to point Foxglove


def test_bad_input_is_one_line_and_exit_2(tmp_path: Path, namespace: str) -> None:
    import socket
    import sys

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        zenoh = ["--namespace", namespace, "--connect", f"tcp/127.0.0.1:{free_port()}", "--listen", "tcp/127.0.0.1:0"]
        for argv, words in (
            (["--port", str(port), *zenoh], f"--port {port}: cannot listen"),
            (["--port", "70000"], "--port: must be in 0..65535"),
            (["--logs", str(tmp_path / "none"), "--port", "0", *zenoh], "--logs"),
        ):
            r = subprocess.run(
                [sys.executable, "-m", "services.cli", "view", *argv],
                cwd=ROOT,
                capture_output=True,
                text=True,
                timeout=60,
            )
            assert r.returncode == 2, r.stderr
            assert words in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_the_log_follower_sends_lines_appended_after_it_started(tmp_path: Path) -> None:
    from services.tools.foxglove.view import _LogFollower

    (tmp_path / "sim.log").write_text("12:00:00 sim[1] INFO before the viewer\n")
    got: list[tuple[str, str, str]] = []
    stop = threading.Event()
    follower = _LogFollower(tmp_path, lambda _t, level, name, text: got.append((level, name, text)), stop)
    follower.start()
    try:
        with open(tmp_path / "sim.log", "a") as f:
            f.write("12:00:01 sim[1] WARNING slow tick\npybullet build time: today\n12:00:02 sim[1] INFO half a li")
        (tmp_path / "observer.log").write_text("12:00:03 observer[2] ERROR lost the expert\n")
        assert wait_for(lambda: len(got) >= 3, 10), got
        time.sleep(0.7)  # the torn last line stays out until it is whole
        assert sorted(got) == [
            ("ERROR", "observer", "lost the expert"),
            ("INFO", "sim", "pybullet build time: today"),
            ("WARNING", "sim", "slow tick"),
        ]
        with open(tmp_path / "sim.log", "a") as f:
            f.write("ne\n")
        assert wait_for(lambda: ("INFO", "sim", "half a line") in got, 10), got
    finally:
        stop.set()
        follower.join(timeout=5)
