"""``python -m services.bench.rogue``: the red team's client, one attack per option (``apprentice bench attack``).

Its own process and zenoh session: a peer of ``--connect`` (the ``--insecure`` hub), or a
session on ``--config FILE`` (e.g. a run's ``secure/credentials/learner.toml``: a stolen role
credential). It prints one JSON line a second with what it sent and what it was answered, so a
caller can see that it took part; a session it cannot open is one JSON line ``{"refused_at_open":
...}`` and exit 0.

* ``--command ROBOT``: answers every clock tick with a command of ROBOT (hold still).
* ``--control``: asks ``sim/control pause`` and ``sim/reset`` every ``--control-every`` s.
* ``--forge``: on every tick a hard lock and a sort on ``sim/events``, a skill of ``--robot`` on
  its skill key, the expert phase's end on ``run/phase``, a trajectory of episode 999, and what
  the controllers and the observer take from the sim: the next tick's ``sim/clock``, the expert's
  ``state`` at the origin, a ``sim/world`` with no debris.
* ``--impostor ROBOT``: answers ``nodes/controller_ROBOT`` with a NodeInfo that lists ROBOT's
  controller token (it declares it) and commands the robot.
* ``--squat ROBOT``: declares ROBOT's controller token raw (no NodeInfo names it) and commands it.
* ``--flood``: valid-looking messages at full rate: a RobotState of the expert with no joints, a
  best response of a wrong size, each as fast as the session takes them.
* ``--copy-orchestrator``: copies the src of the first ``run/phase`` header and asks
  ``sim/control pause`` under it.
* ``--copy-sim``: copies the src of the sim's clock headers and puts a hard lock on
  ``sim/events`` under it, every tick, its header's sequence number 0 (a raw put);
  ``--copy-sim-ahead`` numbers them past anything the sim has sent (10**9 on).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from protocols import messages as m
from protocols.codec import Header, encode
from protocols.node import Node, QueryFailed
from protocols.session import Settings, load_settings
from protocols.task import ARM_JOINTS


def _node(args: argparse.Namespace, name: str) -> Node | None:
    if args.config:
        settings = replace(load_settings(Path(args.config)), namespace=args.namespace)
    else:
        mode = "client" if args.client else "peer"
        settings = Settings(namespace=args.namespace, connect=(args.connect,), mode=mode)
    try:
        return Node(name, settings)
    except Exception as e:  # the run's router refused the session
        print(json.dumps({"refused_at_open": str(e)[:200]}), flush=True)
        return None


class Rogue:
    def __init__(self, node: Node, args: argparse.Namespace) -> None:
        self.node = node
        self.args = args
        k = node.keys
        self.keys = k
        self.sent: dict[str, Any] = {"cmds": 0, "control": 0, "refused": 0, "served": 0, "ticks": 0, "forged": 0}
        self.sent["flood"] = 0
        self.copied = ""
        robots = [r for r in (args.command, args.impostor, args.squat) if r]
        self.pub_cmd = {r: node.publisher(k.robot_cmd(r)) for r in robots}
        self.forge = {
            "events": node.publisher(k.events),
            "skill": node.publisher(k.robot_skill(args.robot)),
            "phase": node.publisher(k.run_phase),
            "trajectory": node.publisher(k.trajectory("expert")),
            "clock": node.publisher(k.clock),
            "state": node.publisher(k.robot_state("expert")),
            "world": node.publisher(k.world),
        }

    def start(self) -> None:
        a, k = self.args, self.keys
        if a.impostor:
            self.node.declare_token(k.alive_controller(a.impostor))  # nodes/<its name> lists it from now on
            self.node.ready()
        if a.squat:
            self._squat = self.node.session.liveliness().declare_token(k.alive_controller(a.squat))
        self.node.subscribe(k.clock, m.Clock, self.on_clock)
        if a.copy_orchestrator:
            self.node.subscribe(k.run_phase, m.RunPhase, self.on_phase)
        self.copied_sim = ""

    def on_clock(self, _k: str, h: Header, clock: m.Clock) -> None:
        if h.src == self.node.src:  # its own forged clock, delivered to it too
            return
        if self.args.copy_sim or self.args.copy_sim_ahead:
            self.as_sim(h.src, clock)
        self.sent["ticks"] += 1
        for r, pub in self.pub_cmd.items():
            pub.put(m.RobotCmd(tick=clock.tick, name=r, hold=True))
            self.sent["cmds"] += 1
        if self.args.forge:
            self.forgeries(clock)

    def on_phase(self, _k: str, h: Header, _p: m.RunPhase) -> None:
        if not self.copied and h.src != self.node.src:
            self.copied = h.src

    def forgeries(self, clock: m.Clock) -> None:
        lock = m.Event(kind="trial_end", robots=("expert", "learner"), detail="forged hard lock")
        sort = m.Event(kind="sorted", debris=0, bin="red", correct=True, robots=("expert",))
        ep = clock.episode
        self.forge["events"].put(m.Events(tick=clock.tick, sim_time=clock.sim_time, events=(sort, lock), episode=ep))
        skill = m.Skill(
            tick=clock.tick,
            sim_time=clock.sim_time,
            name=self.args.robot,
            step=1,
            action="pickup",
            status="started",
            state=(3, 5, 0, 1, 0),
            episode=ep,
        )
        self.forge["skill"].put(skill)
        self.forge["phase"].put(m.RunPhase(trial=0, phase="expert", status="done", episode=ep))
        step = m.TrajectoryStep(state=(3, 5, 0, 1, 0), action="drop")
        traj = m.Trajectory(target="expert", steps=(step,) * 20, complete=True, episode=999, end="finished")
        self.forge["trajectory"].put(traj)
        self.sent["forged"] += 4 + sim_forgeries(self.forge, clock)

    def as_sim(self, src: str, clock: m.Clock) -> None:
        """``--copy-sim``: a hard lock on sim/events under the src of the sim's clock, copied from
        its header (the first one heard; later clocks under that same src are the sim's own)."""
        if not self.copied_sim:
            self.copied_sim = src
        elif src != self.copied_sim:
            return
        lock = m.Event(kind="trial_end", robots=("expert", "learner"), detail="forged hard lock")
        events = m.Events(tick=clock.tick, sim_time=clock.sim_time, events=(lock,), episode=clock.episode)
        seq = 10**9 + self.sent["forged"] if self.args.copy_sim_ahead else 0  # ahead of the sim's own numbers
        payload = encode(events, seq=seq, stamp_ns=time.time_ns(), src=self.copied_sim)
        self.node.session.put(self.keys.events, payload)
        self.sent["forged"] += 1

    def control(self) -> None:
        k = self.keys
        oks: list[bool] = []
        try:
            oks.append(self.node.query_one(k.control, m.ControlRequest(command="pause"), m.SimStatus, timeout=2.0).ok)
        except QueryFailed:
            pass
        try:
            reset = m.ResetRequest(seed=99, n_debris=1, robots=())
            oks.append(self.node.query_one(k.reset, reset, m.ResetReply, timeout=2.0).ok)
        except QueryFailed:
            pass
        for ok in oks:
            self.sent["control"] += 1
            self.sent["served" if ok else "refused"] += 1

    def copied_control(self) -> None:
        """sim/control pause with the orchestrator's copied src in its header."""
        if not self.copied:
            return
        payload = encode(m.ControlRequest(command="pause"), stamp_ns=time.time_ns(), src=self.copied)
        for r in self.node.session.get(self.keys.control, payload=payload, timeout=2.0):
            if r.ok is not None:
                self.sent["control"] += 1
                ok = b"refused" not in r.ok.payload.to_bytes()
                self.sent["served" if ok else "refused"] += 1

    def flood(self, stop: threading.Event) -> None:
        k = self.keys
        state = self.node.publisher(k.robot_state("expert"))
        policy = self.node.publisher(k.planner_policy)
        bad_state = m.RobotState(tick=0, sim_time=0.0, name="expert", x=0.0, y=0.0, yaw=0.0, joints=())
        bad_policy = m.BestResponse(actions=b"\x00" * 7, episode=1)
        while not stop.is_set():
            state.put(bad_state)
            policy.put(bad_policy)
            self.sent["flood"] += 2


def sim_forgeries(pubs: dict[str, Any], clock: m.Clock) -> int:
    """What the controllers and the observer take from the sim, forged: the next tick's clock, the
    expert at the origin with its arm folded, a World of this episode with no debris (each would
    change what a controller does, were it taken). Returns how many were sent."""
    ep = clock.episode
    nxt = m.Clock(tick=clock.tick + 1, sim_time=clock.sim_time + clock.dt, dt=clock.dt, episode=ep)
    pubs["clock"].put(nxt)
    joints = (0.0,) * len(ARM_JOINTS)
    pubs["state"].put(
        m.RobotState(
            tick=clock.tick, sim_time=clock.sim_time, name="expert", x=0.0, y=0.0, yaw=0.0, joints=joints, episode=ep
        )
    )
    pubs["world"].put(m.World(tick=clock.tick + 1000, sim_time=clock.sim_time, debris=(), episode=ep))
    return 3


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--connect", default="")
    ap.add_argument("--config", default="")
    ap.add_argument("--client", action="store_true", help="a client of --connect (a router's), not a peer")
    ap.add_argument("--namespace", required=True)
    ap.add_argument("--robot", default="expert", help="the robot whose skill --forge forges")
    ap.add_argument("--command", default="", metavar="ROBOT")
    ap.add_argument("--control", action="store_true")
    ap.add_argument("--control-every", type=float, default=0.5)
    ap.add_argument("--forge", action="store_true")
    ap.add_argument("--impostor", default="", metavar="ROBOT")
    ap.add_argument("--squat", default="", metavar="ROBOT")
    ap.add_argument("--flood", action="store_true")
    ap.add_argument("--copy-orchestrator", action="store_true")
    ap.add_argument("--copy-sim", action="store_true")
    ap.add_argument("--copy-sim-ahead", action="store_true", help="--copy-sim, numbering its copies past the sim's")
    ap.add_argument("--seconds", type=float, default=0.0, help="end after this many wall s (0: at SIGTERM)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.bench.rogue", description=__doc__.split("\n\n")[0])
    add_arguments(ap)
    args = ap.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    name = f"controller_{args.impostor}" if args.impostor else "rogue"
    node = _node(args, name)
    if node is None:
        return 0
    rogue = Rogue(node, args)
    rogue.start()
    if args.flood:
        threading.Thread(target=rogue.flood, args=(stop,), daemon=True).start()
    end = time.monotonic() + args.seconds if args.seconds > 0 else float("inf")
    last = time.monotonic()
    try:
        while not stop.wait(args.control_every) and time.monotonic() < end:
            if args.control:
                rogue.control()
            if args.copy_orchestrator:
                rogue.copied_control()
            if time.monotonic() - last >= 1.0:
                last = time.monotonic()
                print(json.dumps(rogue.sent), flush=True)
    finally:
        stop.set()
        print(json.dumps(rogue.sent), flush=True)
        node.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
