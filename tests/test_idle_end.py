"""The ``idle_end`` stop rule (issue 22): the sim pauses when nothing moved for so long.

Unit tests of :mod:`sim_host.idle` on a real PyBullet world, and sim_host as a child process
over real Zenoh with a scripted controller: the clock pauses by itself at a tick the world's
state fixes, the same tick for the same seed and commands, and says which rule stopped it.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT, child_env, free_port, wait_for

from protocols.messages import (
    Clock,
    ControlRequest,
    ResetReply,
    ResetRequest,
    RobotCmd,
    RobotStart,
    SimStatus,
)
from protocols.node import Node
from protocols.session import Settings
from services.bench.repro import IDLE_EXPERT
from sim_host.idle import MOVE_TOL, IdleRule, moved, world_pose
from sim_host.world import RobotSpec, SimWorld, Start

DT = 0.1


@pytest.fixture
def world() -> Iterator[SimWorld]:
    with SimWorld([RobotSpec("expert", 3), RobotSpec("learner", 2)], control_dt=DT) as w:
        w.reset(5, 3, [Start("expert", 3, 6), Start("learner", 2, 6, active=False)])
        yield w


def _run(world: SimWorld, rule: IdleRule, ticks: int, v: float = 0.0, arm: tuple[float, ...] = ()) -> int | None:
    """Step ``ticks`` ticks (the rule observes each tick's state first); the first tick it holds at."""
    for _ in range(ticks):
        rule.observe(world)
        if rule.holds(world.sim_time):
            return round(world.sim_time / DT)
        world.command("expert", v, 0.0, arm)
        world.step()
    return None


def test_a_still_world_is_idle_after_idle_end_from_the_start(world: SimWorld) -> None:
    rule = IdleRule()
    rule.idle_end = 2.0
    # held still from the reset on (the arm's position control settles below the tolerance)
    assert _run(world, rule, 100) == 20
    rule.idle_end = 0.0  # off: never holds
    assert not rule.holds(1e6)


def test_motion_restarts_the_idle_time_and_a_slow_creep_adds_up(world: SimWorld) -> None:
    rule = IdleRule()
    rule.idle_end = 1.0
    assert _run(world, rule, 8, v=0.3) is None  # driving: never idle
    moving_until = rule.last_change
    assert moving_until == pytest.approx(0.7)  # the last tick observed moved
    end = _run(world, rule, 40)
    assert end is not None and 0.7 + 1.0 <= end * DT <= 0.7 + 1.0 + 0.5  # stopped, then idle_end later
    # a creep below the tolerance per tick still counts once it adds up, measured from the last change
    a = world_pose(world)[0]
    b = tuple(x + 0.4 * MOVE_TOL for x in a)
    c = tuple(x + 1.2 * MOVE_TOL for x in a)
    assert not moved(a, b) and not moved(b, c) and moved(a, c)


def test_a_debris_that_changes_region_is_a_change(world: SimWorld) -> None:
    rule = IdleRule()
    rule.idle_end = 1.0
    rule.observe(world)
    world.debris[0].where = "floor"  # what a fall reports (its position aside)
    world.sim_time += DT
    rule.observe(world)
    assert rule.last_change == pytest.approx(world.sim_time)


# ---------------------------------------------------------------- sim_host over Zenoh

pytest_integration = pytest.mark.integration


@pytest.fixture
def node(hub: Settings) -> Iterator[Node]:
    n = Node("expert", hub)  # it declares the expert's controller token: the sim binds it by nodes/expert
    yield n
    n.close()


@pytest_integration
def test_the_sim_pauses_idle_at_a_tick_of_the_world_the_same_twice(
    spawn: Callable[..., Any], hub: Settings, node: Node
) -> None:
    spawn(
        [sys.executable, "-m", "sim_host", "--robots", "expert,learner", "--tick-timeout", "10"],
        env=child_env(hub),
        log="sim_host.log",
    )
    assert wait_for(lambda: bool(node.alive(node.keys.alive_service("sim_host"), timeout=0.5)), timeout=30)
    ticks: list[Clock] = []
    ctl = Node("expert", hub)  # the controller's session: its NodeInfo, on nodes/expert, names its token
    cmd = ctl.publisher(ctl.keys.robot_cmd("expert"))

    def on_clock(_k: str, _h: object, c: Clock) -> None:
        ticks.append(c)
        # drive for the first 0.8 s, then stand still (the robot of an expert that stopped)
        cmd.put(RobotCmd(tick=c.tick, name="expert", v=0.3 if c.sim_time < 0.75 else 0.0))

    ctl.subscribe(ctl.keys.clock, Clock, on_clock)
    ctl.declare_token(ctl.keys.alive_controller("expert"))
    try:
        _idle_twice(node)
    finally:
        ctl.close()


def _idle_twice(node: Node) -> None:
    def status() -> SimStatus:
        return node.query_one(node.keys.control, ControlRequest(command="status"), SimStatus, timeout=10)

    assert wait_for(lambda: status().live_controllers == ("expert",), timeout=10)
    robots = (RobotStart(name="expert", lane=3, row=6), RobotStart(name="learner", lane=2, row=6, active=False))
    ends = []
    for _ in range(2):
        r = node.query_one(node.keys.reset, ResetRequest(seed=2, n_debris=3, robots=robots), ResetReply, timeout=20)
        assert r.ok
        st = node.query_one(
            node.keys.control, ControlRequest(command="start", idle_end=1.5, until=60.0), SimStatus, timeout=10
        )
        assert st.ok and st.idle_end == 1.5 and st.stopped_by == ""
        assert wait_for(lambda: not status().running, timeout=120), "the idle rule never paused the clock"
        st = status()
        assert st.stopped_by == "idle" and st.idle_end == 0.0  # spent, as until and settle are
        # stopped driving at 0.8 s (its last command moved it until then, and it coasts a little)
        assert 0.8 + 1.5 <= st.sim_time <= 0.8 + 1.5 + 1.0, st.sim_time
        assert st.profile["ticks"] == st.tick  # this episode's ticks, each stepped once
        assert st.profile["physics"] > 0 and st.profile["wait:expert"] > 0
        ends.append((st.tick, st.sim_time))
    assert ends[0] == ends[1]
    # a start without the rule runs on from the tick it paused at
    node.query_one(node.keys.control, ControlRequest(command="start"), SimStatus, timeout=10)
    assert wait_for(lambda: status().tick > ends[1][0] + 5, timeout=60)
    st = node.query_one(node.keys.control, ControlRequest(command="pause"), SimStatus, timeout=10)
    assert st.stopped_by == ""
    assert st.foreign_commands["expert"] == 0  # every command was the controller's, and applied


# ---------------------------------------------------------------- the whole run: bench repro --idle-expert


@pytest_integration
def test_an_expert_that_stops_early_repeats_its_run_to_the_tick(tmp_path: Path, namespace: str) -> None:
    """``bench repro --idle-expert`` in short: the stopping expert's phases end idle at a tick the
    sim's rule fixes, so two launches (the second beside a hog) and the trial alone are identical,
    recording and metrics, its end included."""
    out = tmp_path / "repro"
    argv = [
        *(sys.executable, "-m", "services.cli", "bench", "repro", "--json", "--idle-expert"),
        *("--trials", "1", "--n-debris", "2", "--episodes", "100", "--hog-limit", "300", "--no-progress"),
        *("--hub", f"tcp/127.0.0.1:{free_port()}", "--namespace", namespace, "--out", str(out)),
    ]
    r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["expert_weights"] == list(IDLE_EXPERT)
    for c in res["comparisons"]:
        assert c["identical"], c["first_difference"]
    assert res["identical"] is True
    ends = []
    for launch in ("first", "second", "alone"):
        exp = json.loads((out / launch / "metrics.json").read_text())["expert"]
        assert exp["ended"] == ["idle"] and exp["valued_sorts"] == [1], exp["ended"]  # one delivery, then still
        ends.append((exp["ended_at_s"], exp["sim_time_s"], exp["skills"]))
    assert ends[0] == ends[1] == ends[2]
    # the end is the sim's rule: idle_end (30 s) after the last motion, which follows the last skill
    (end,), (worked,) = ends[0][0], ends[0][1]
    assert worked + 30.0 <= end < worked + 35.0


# ---------------------------------------------------------------- the orchestrator's side, the profile


def test_a_phase_ends_as_the_rule_that_paused_the_sim_says() -> None:
    from services.run.orchestrator.stoprules import sim_end, start_rules

    assert start_rules(1200.0, 1.0, 30.0) == {"until": 1200.0, "settle": 1.0, "idle_end": 30.0}
    assert sim_end(SimStatus(ok=True, running=False, stopped_by="idle")) == "idle"
    assert sim_end(SimStatus(ok=True, running=False, stopped_by="until")) == "limit"
    assert sim_end(SimStatus(ok=True, running=False, stopped_by="lock")) == "hard_lock"
    assert sim_end(SimStatus(ok=True, running=False, stopped_by="settle")) == "done"
    assert sim_end(SimStatus(ok=True, running=False)) == ""  # paused by a request: not an end
    assert sim_end(SimStatus(ok=True, running=True, stopped_by="idle")) == ""  # started again since


def test_the_bench_reads_each_phases_profile_back_from_the_sim_log(tmp_path: Path) -> None:
    from services.bench import profile as bp
    from sim_host.profile import TickProfile

    tp = TickProfile()
    lines = ["12:00:00 sim[1] INFO reset: seed 0, 12 debris, active ['expert'], episode 1"]
    for episode, active, physics, n in ((1, ["expert"], 0.003, 10), (2, ["expert", "learner"], 0.005, 30)):
        for _ in range(n):
            tp.tick(0.0001, 0.001, 0.00001, physics)
            tp.answer("expert", 0.0008)
        if "learner" in active:
            tp.answer("learner", 0.0009)
        lines.append(f"12:00:01 sim[1] INFO {tp.log_line(episode, active)}")
        tp.reset()
    (tmp_path / "sim.log").write_text("\n".join(lines) + "\n")
    alone = bp.tick_profile(tmp_path / "sim.log", team=False)
    team = bp.tick_profile(tmp_path / "sim.log", team=True)
    assert alone["ticks"] == 10 and team["ticks"] == 30
    assert alone["physics"] == pytest.approx(3.0) and team["physics"] == pytest.approx(5.0)
    assert alone["wait_by_participant"] == {"expert": pytest.approx(0.8)}
    assert set(team["wait_by_participant"]) == {"expert", "learner"}
    assert alone["physics_share_of_tick"] == pytest.approx(3.0 / (3.0 + 0.1 + 1.0 + 0.01))
    fig = bp.figures(alone)
    assert {"tick_ms_physics", "tick_ms_wait", "tick_ms_publish"} <= set(fig)
    (tmp_path / "empty.log").write_text("no profile lines\n")
    assert bp.tick_profile(tmp_path / "empty.log", team=True) == {}
