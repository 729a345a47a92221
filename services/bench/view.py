"""``apprentice bench view``: what the live Foxglove view costs a run's RTF.

``--mode run`` (the default) runs ``apprentice run --phase expert --trials 1`` of the same seeds
twice each, interleaved: once as it is, once with ``--view`` and a Foxglove WebSocket client
subscribed to the view's top view and to the expert's state (what a person watching the run has
open); the RTF is the run's own (metrics.json ``expert.rtf``: the observer in the lockstep, the
recorder, both controllers).

``--mode episodes``: one stack - sim_host (lockstep), the expert's controller and the recorder
(nice 10, as in a run), each its own process on a hub of this benchmark's own - runs the
expert's episode of the same seeds twice each, interleaved, alone and beside ``apprentice view``
and the same client. RTF is sim time over wall time between the episode's first and last clock
tick, as this process receives them; ``viewer_cpu_s_per_wall_s`` is what the viewer process
itself used (1.0 = one core).

``rtf_ratio_with_view`` is the total RTF with the viewer over that without (issue 13's target:
>= 0.9), ``rtf_ratio_median_of_pairs`` the median of the same seed's ratios (less swayed by one
run that the machine's other load slowed). Interleaving puts that load on both sides alike.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from protocols.codec import Header
from protocols.messages import Clock, ControlRequest, ResetReply, ResetRequest, RobotStart, SimStatus
from protocols.node import Node
from protocols.service import UsageError
from protocols.session import Settings
from services.run import procs

from .common import emit

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--mode",
        choices=("run", "episodes"),
        default="run",
        help="run: whole 'apprentice run --phase expert' runs with and without --view; episodes: expert episodes "
        "on one stack of sim, controller and recorder, with and without the viewer (default run)",
    )
    p.add_argument("--pairs", type=int, default=3, help="runs (episodes) per side, seeds SEED.. (default 3)")
    p.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    p.add_argument("--n-debris", type=int, default=6, help="debris per episode (default 6)")
    p.add_argument("--port", type=int, default=18765, help="the viewer's WebSocket port (default 18765)")
    p.add_argument("--hub", default="tcp/127.0.0.1:7477", help="endpoint the benchmark's services meet at")
    p.add_argument(
        "--no-client", dest="client", action="store_false", help="run the viewer with no WebSocket client connected"
    )


class _Client(threading.Thread):
    """A Foxglove WebSocket client: subscribes to /scene and the robots' state, counts frames."""

    def __init__(self, port: int, topics: tuple[str, ...]) -> None:
        super().__init__(name="bench-client", daemon=True)
        self.port, self.topics = port, topics
        self.frames = 0
        self.done = threading.Event()
        self.error = ""

    def run(self) -> None:
        try:
            from websockets.exceptions import ConnectionClosed
            from websockets.sync.client import connect
        except ImportError:
            self.error = "websockets is not installed (pip install -e '.[dev]')"
            return
        ws = None
        while ws is None and not self.done.is_set():  # the viewer may not listen yet
            try:
                ws = connect(f"ws://127.0.0.1:{self.port}", subprotocols=SUBPROTOCOLS, open_timeout=2)  # type: ignore[arg-type]
            except OSError:
                time.sleep(0.1)
        if ws is None:
            return
        try:
            with ws:
                self._receive(ws)
        except ConnectionClosed:
            pass  # the run ended and its viewer with it
        except Exception as e:
            self.error = f"{type(e).__name__}: {e}"

    def _receive(self, ws: Any) -> None:
        subscribed: set[int] = set()
        while not self.done.is_set():
            try:
                frame = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            if isinstance(frame, bytes):
                self.frames += frame[:1] == b"\x01"  # MessageData
                continue
            msg = json.loads(frame)
            if msg.get("op") != "advertise":
                continue
            subs = [
                {"id": c["id"], "channelId": c["id"]}
                for c in msg["channels"]
                if c["topic"] in self.topics and c["id"] not in subscribed
            ]
            subscribed |= {sub["id"] for sub in subs}
            if subs:
                ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))


def _episode(node: Node, seed: int, n_debris: int, clocks: list[tuple[int, float, int]]) -> tuple[float, float]:
    """Run one expert episode; (sim s, wall s) between its first and last clock tick."""
    k = node.keys
    reset = ResetRequest(seed=seed, n_debris=n_debris, robots=(RobotStart(name="expert", lane=3, row=6),))
    rep = node.query_one(k.reset, reset, ResetReply, timeout=30)
    if not rep.ok:
        raise UsageError(f"reset failed: {rep.detail}")
    clocks.clear()
    status = node.query_one(k.control, ControlRequest(command="start", settle=1.0, until=600.0), SimStatus, timeout=10)
    if not status.ok:
        raise UsageError(f"start failed: {status.detail}")
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        time.sleep(0.1)
        st = node.query_one(k.control, ControlRequest(command="status"), SimStatus, timeout=10)
        if not st.running and st.episode == rep.episode:
            break
    mine = [c for c in clocks if c[2] == rep.episode]
    if len(mine) < 2:
        raise UsageError(f"episode {rep.episode}: the sim published {len(mine)} clock ticks")
    return mine[-1][1] - mine[0][1], (mine[-1][0] - mine[0][0]) / 1e9


class _Stack:
    """The benchmark's processes on its own hub and namespace; each is ended by :meth:`close`."""

    def __init__(self, hub: str) -> None:
        self.ns = f"benchview{os.getpid()}"
        try:
            self.node = Node("bench_view", Settings(namespace=self.ns, connect=(), listen=(hub,)))
        except Exception as e:
            raise UsageError(f"--hub {hub}: cannot listen there ({e})") from None
        root = str(Path(__file__).resolve().parents[2])
        self.env = {"APPRENTICE_CONNECT": hub, "APPRENTICE_NS": self.ns, "PYTHONPATH": root}
        self.tmp = Path(tempfile.mkdtemp(prefix="bench_view_"))
        self.started: list[subprocess.Popen[bytes]] = []
        self.clocks: list[tuple[int, float, int]] = []
        self.node.subscribe(self.node.keys.clock, Clock, self._on_clock)

    def _on_clock(self, _k: str, _h: Header, c: Clock) -> None:
        self.clocks.append((time.time_ns(), c.sim_time, c.episode))

    def start(self, name: str, argv: list[str], nice: int = 0) -> subprocess.Popen[bytes]:
        with open(self.tmp / f"{name}.log", "ab") as out:
            p = procs.spawn(argv, env=self.env, stdout=out, stderr=subprocess.STDOUT, nice=nice)
        self.started.append(p)
        return p

    def stop(self, p: subprocess.Popen[bytes]) -> None:
        procs.stop(p)
        self.started.remove(p)

    def wait_alive(self, key: str, what: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not self.node.alive(key, timeout=0.5):
            if time.monotonic() > deadline:
                raise UsageError(f"{what} did not come up; logs in {self.tmp}")

    def close(self) -> None:
        for p in reversed(self.started):
            procs.stop(p)
        self.node.close()


def _cpu_s(p: subprocess.Popen[bytes] | None) -> float:
    """CPU seconds (user + system) the process has used so far (Linux /proc; 0 elsewhere)."""
    if p is None:
        return 0.0
    try:
        fields = Path(f"/proc/{p.pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _measure(stack: _Stack, args: argparse.Namespace, seed: int, with_view: bool) -> dict[str, Any]:
    """One episode of ``seed``, with or without the viewer (and its client)."""
    k = stack.node.keys
    viewer, client = None, None
    if with_view:
        viewer = stack.start(
            "viewer", procs.python_module("services.tools.foxglove", "--port", str(args.port)), nice=10
        )
        stack.wait_alive(k.alive_service("viewer"), "the viewer", 30)
        if args.client:
            client = _Client(args.port, ("/scene", k.robot_state("expert")))
            client.start()
            time.sleep(0.5)
    cpu0 = _cpu_s(viewer)
    try:
        sim_s, wall_s = _episode(stack.node, seed, args.n_debris, stack.clocks)
        cpu = _cpu_s(viewer) - cpu0
    finally:
        if client is not None:
            client.done.set()
            client.join(timeout=5)
        if viewer is not None:
            stack.stop(viewer)
    row: dict[str, Any] = {"seed": seed, "view": with_view, "sim_s": round(sim_s, 3), "wall_s": round(wall_s, 3)}
    row["rtf"] = round(sim_s / wall_s, 2) if wall_s > 0 else 0.0
    if viewer is not None:
        row["viewer_cpu_s"] = round(cpu, 3)
    if client is not None:
        row["client_frames"] = client.frames
        if client.error:
            row["client_error"] = client.error
    return row


def _run_once(args: argparse.Namespace, seed: int, with_view: bool, tmp: Path) -> dict[str, Any]:
    """One ``apprentice run --phase expert --trials 1`` (with ``--view`` and a client, or not)."""
    ns = f"benchview{os.getpid()}"
    out = tmp / f"run_s{seed}_{'view' if with_view else 'alone'}"
    argv = [sys.executable, "-m", "services.cli", "run", "--phase", "expert", "--trials", "1", "--seed", str(seed)]
    argv += ["--n-debris", str(args.n_debris), "--out", str(out), "--json", "--no-progress"]
    argv += ["--hub", args.hub, "--namespace", ns]
    client = None
    if with_view:
        argv += ["--view", "--view-port", str(args.port)]
        if args.client:
            client = _Client(args.port, ("/scene", f"{ns}/robots/expert/state"))
            client.start()
    try:
        r = subprocess.run(argv, capture_output=True, text=True, timeout=900)
    finally:
        if client is not None:
            client.done.set()
            client.join(timeout=5)
    if r.returncode != 0:
        raise UsageError(f"apprentice run (seed {seed}, view {with_view}) failed: {r.stderr.strip()[-500:]}")
    expert = json.loads(r.stdout.strip().splitlines()[-1])["expert"]
    sim_s, rtf = float(expert["sim_time_s"][0]), float(expert["rtf"][0])
    row: dict[str, Any] = {"seed": seed, "view": with_view, "sim_s": sim_s, "wall_s": round(sim_s / rtf, 3)}
    row["rtf"] = round(rtf, 2)
    if client is not None:
        row["client_frames"] = client.frames
        if client.error:
            row["client_error"] = client.error
    return row


def _episodes(args: argparse.Namespace) -> list[dict[str, Any]]:
    stack = _Stack(args.hub)
    rows: list[dict[str, Any]] = []
    try:
        stack.start(
            "recorder", procs.python_module("services.nodes.recorder", "-o", str(stack.tmp / "rec.mcap")), nice=10
        )
        stack.start("sim", procs.python_module("sim_host", "--robots", "expert", "--n-debris", str(args.n_debris)))
        stack.start("expert", procs.python_module("robots.controller", "--robot", "expert", "--role", "expert"))
        stack.wait_alive(stack.node.keys.alive_controller("expert"), "the expert's controller", 90)
        for i in range(args.pairs):
            for with_view in (False, True):
                rows.append(_measure(stack, args, args.seed + i, with_view))
    finally:
        stack.close()
    shutil.rmtree(stack.tmp, ignore_errors=True)  # kept when something failed: the error names it
    return rows


def run(args: argparse.Namespace) -> int:
    if args.pairs < 1:
        raise UsageError("--pairs must be >= 1")
    if args.mode == "episodes":
        rows = _episodes(args)
    else:
        tmp = Path(tempfile.mkdtemp(prefix="bench_view_"))
        rows = [_run_once(args, args.seed + i, v, tmp) for i in range(args.pairs) for v in (False, True)]
        shutil.rmtree(tmp, ignore_errors=True)  # kept when a run failed: the error names it

    def total(view: bool) -> float:
        sim = sum(r["sim_s"] for r in rows if r["view"] == view)
        wall = sum(r["wall_s"] for r in rows if r["view"] == view)
        return sim / wall if wall > 0 else 0.0

    without, with_ = total(False), total(True)
    alone = {r["seed"]: r["rtf"] for r in rows if not r["view"]}
    pair_ratios = [r["rtf"] / alone[r["seed"]] for r in rows if r["view"] and alone.get(r["seed"])]
    res: dict[str, Any] = {
        "rtf_without_view": round(without, 2),
        "rtf_with_view": round(with_, 2),
        "rtf_ratio_with_view": round(with_ / without, 3) if without > 0 else 0.0,
        "rtf_ratio_median_of_pairs": round(statistics.median(pair_ratios), 3),
        "target_ratio": 0.9,
        "mode": args.mode,
        "client": args.client,
        "client_frames": sum(r.get("client_frames", 0) for r in rows),
        "viewer_cpu_s_per_wall_s": round(
            sum(r.get("viewer_cpu_s", 0.0) for r in rows) / max(1e-9, sum(r["wall_s"] for r in rows if r["view"])), 3
        ),
        "pairs": args.pairs,
        "n_debris": args.n_debris,
    }
    if args.json:
        res["episodes"] = rows
    title = f"live Foxglove view ({args.mode}): RTF alone and beside apprentice view (target ratio >= 0.9)"
    emit(res, as_json=args.json, title=title)
    return 0
