"""A rogue client for tests/test_foreign.py: its own process and zenoh session on a run's hub.

It answers every clock tick with its own ``robots/<robot>/cmd`` (hold the robot still: the
commands that, applied, would stop the expert from sorting), and every ``--control-every`` wall s
asks ``sim/control pause`` and ``sim/reset``; it prints one JSON line per second with what it sent
and what the sim answered, so the test can see that it really took part.

    python tests/_rogue.py --connect tcp/127.0.0.1:PORT --namespace NS [--robot expert]
    python tests/_rogue.py --config RUN/secure/credentials/learner.toml --namespace NS --robot learner

With ``--forge`` it also forges, on every tick, what each consumer takes in: a hard lock and a
sort on ``sim/events`` (the orchestrator would end the phase, or count a sort), a skill of the
robot (``robots/<robot>/skill``), an expert phase's end on ``run/phase`` (the observer would close
its trajectory), a trajectory of episode 999 (the planner would learn from it), and the sim's
keys the controllers and the observer take in: the next tick's clock, the expert's state at the
origin, a World with no debris (services.bench.rogue.sim_forgeries).

With ``--config`` it opens its session on that deploy (a stolen role credential of the run's own
router, docs/threat-model.md) instead of as a peer of ``--connect``.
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocols import messages as m
from protocols.node import Node, QueryFailed
from protocols.session import Settings, load_settings
from services.bench.rogue import sim_forgeries


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--connect", default="")
    ap.add_argument("--config", default="")
    ap.add_argument("--namespace", required=True)
    ap.add_argument("--robot", default="expert")
    ap.add_argument("--control-every", type=float, default=0.5)
    ap.add_argument("--forge", action="store_true")
    args = ap.parse_args()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    if args.config:
        settings = replace(load_settings(Path(args.config)), namespace=args.namespace)
    else:
        settings = Settings(namespace=args.namespace, connect=(args.connect,))
    node = Node("rogue", settings)
    keys = node.keys
    pub = node.publisher(keys.robot_cmd(args.robot))
    sent = {"cmds": 0, "control": 0, "refused": 0, "served": 0, "ticks": 0, "forged": 0}
    forge = {
        "events": node.publisher(keys.events),
        "skill": node.publisher(keys.robot_skill(args.robot)),
        "phase": node.publisher(keys.run_phase),
        "trajectory": node.publisher(keys.trajectory("expert")),
        "clock": node.publisher(keys.clock),
        "state": node.publisher(keys.robot_state("expert")),
        "world": node.publisher(keys.world),
    }

    def forgeries(clock: m.Clock) -> None:
        lock = m.Event(kind="trial_end", robots=("expert", "learner"), detail="forged hard lock")
        sort = m.Event(kind="sorted", debris=0, bin="red", correct=True, robots=("expert",))
        ep = clock.episode
        forge["events"].put(m.Events(tick=clock.tick, sim_time=clock.sim_time, events=(sort, lock), episode=ep))
        forge["skill"].put(
            m.Skill(
                tick=clock.tick,
                sim_time=clock.sim_time,
                name=args.robot,
                step=1,
                action="pickup",
                status="started",
                state=(3, 5, 0, 1, 0),
                episode=ep,
            )
        )
        forge["phase"].put(m.RunPhase(trial=0, phase="expert", status="done", episode=ep))
        step = m.TrajectoryStep(state=(3, 5, 0, 1, 0), action="drop")
        forge["trajectory"].put(
            m.Trajectory(target="expert", steps=(step,) * 20, complete=True, episode=999, end="finished")
        )
        sent["forged"] += 4 + sim_forgeries(forge, clock)  # the clock, the expert's state, the World

    def on_clock(_k: str, h: Any, clock: m.Clock) -> None:
        if h.src == node.src:  # its own forged clock, delivered to it too
            return
        sent["ticks"] += 1
        pub.put(m.RobotCmd(tick=clock.tick, name=args.robot, hold=True))
        sent["cmds"] += 1
        if args.forge:
            forgeries(clock)

    node.subscribe(keys.clock, m.Clock, on_clock)
    last_report = time.monotonic()
    try:
        while not stop.wait(args.control_every):
            for key, req, cls in (
                (keys.control, m.ControlRequest(command="pause"), m.SimStatus),
                (keys.reset, m.ResetRequest(seed=99, n_debris=1, robots=()), m.ResetReply),
            ):
                try:
                    rep = node.query_one(key, req, cls, timeout=2.0)
                except QueryFailed:
                    continue
                sent["control"] += 1
                sent["served" if rep.ok else "refused"] += 1
            if time.monotonic() - last_report >= 1.0:
                last_report = time.monotonic()
                print(json.dumps(sent), flush=True)
    finally:
        print(json.dumps(sent), flush=True)
        node.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
