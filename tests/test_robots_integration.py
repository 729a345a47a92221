"""sim_host and the expert's controller as separate processes over real Zenoh:
the expert sorts 2 debris in PyBullet (planned by OMPL, grasped by IK)."""

from __future__ import annotations

import subprocess
import threading
from collections.abc import Callable
from pathlib import Path

import pytest

from protocols.codec import Header
from protocols.messages import ControlRequest, Events, ResetReply, ResetRequest, RobotStart, SimStatus, Skill
from protocols.node import Node
from protocols.session import Settings
from services.run import procs
from tests.conftest import child_env, wait_for

ROOT = Path(__file__).resolve().parents[1]
pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(not (ROOT / "sim_host" / "__main__.py").exists(), reason="sim_host process not built yet"),
]


def test_expert_sorts_two_debris_in_the_simulator(
    hub: Settings, spawn: Callable[..., subprocess.Popen[bytes]], tmp_path: Path
) -> None:
    node = Node("test_watch", hub)
    k = node.keys
    lock = threading.Lock()
    skills: list[Skill] = []
    events: list = []

    def on_skill(_k: str, _h: Header, m: Skill) -> None:
        with lock:
            skills.append(m)

    def on_events(_k: str, _h: Header, m: Events) -> None:
        with lock:
            events.extend((m.episode, e) for e in m.events)

    node.subscribe(k.robot_skill("expert"), Skill, on_skill)
    node.subscribe(k.events, Events, on_events)
    env = child_env(hub)
    try:
        spawn(procs.python_module("sim_host", "--robots", "expert", "--n-debris", "2"), env=env, log="sim.log")
        spawn(
            procs.python_module("robots.controller", "--robot", "expert", "--role", "expert", "--seed", "1"),
            env=env,
            log="controller.log",
        )
        logs = lambda: "\n".join((tmp_path / n).read_text()[-1500:] for n in ("sim.log", "controller.log"))  # noqa: E731
        assert wait_for(lambda: bool(node.alive(k.alive_controller("expert"), timeout=0.5)), 60), logs()
        reply = node.query_one(
            k.reset,
            ResetRequest(seed=5, n_debris=2, robots=(RobotStart(name="expert", lane=3, row=6),)),
            ResetReply,
            timeout=30,
        )
        assert reply.ok, reply.detail
        episode = reply.episode
        assert node.query_one(k.control, ControlRequest(command="start"), SimStatus, timeout=10).ok

        def idle() -> bool:
            with lock:
                return any(s.status == "idle" and s.episode == episode for s in skills)

        assert wait_for(idle, 90), logs()
        with lock:
            mine = [e for ep, e in events if ep == episode]
            ran = [s for s in skills if s.episode == episode]
        sorted_ = [e for e in mine if e.kind == "sorted"]
        assert len(sorted_) == 2 and all(e.correct for e in sorted_), sorted_
        assert {e.bin for e in sorted_} == {"red", "green"}  # seeded colours: one of each
        assert not [e for e in mine if e.kind in ("floor", "controller_timeout", "contact")]
        assert not [s for s in ran if s.status == "failed"], [s.detail for s in ran if s.status == "failed"]
        # every action both started and ended; the last report is the idle one
        starts = [s.step for s in ran if s.status == "started"]
        ends = [s.step for s in ran if s.status in ("succeeded", "failed")]
        assert starts == ends == list(range(1, len(starts) + 1))
        assert ran[-1].status == "idle" and tuple(ran[-1].state)[2:] == (0, 1, 1)
    finally:
        node.close()
