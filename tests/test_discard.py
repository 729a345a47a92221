"""A drop away from a bin discards the debris onto the floor (the MDP: the hand empties, the
debris leaves the task), clear of the table, the islands and the lanes.

In-process: the PyBullet world of sim_host and the real skills of a controller's brain (real
OMPL, real IK), played tick by tick with no network; a scripted behaviour picks at the pickup
row and drops there, twice (the second pickup straight from the discard pose, as an expert
that discards does), then closes and drives its lane to the bins. Over Zenoh: sim_host and an
expert controller whose reward discards green debris.
"""

from __future__ import annotations

import math
import subprocess
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pybullet as p
import pytest

from protocols import task
from protocols.codec import Header
from protocols.messages import (
    ControlRequest,
    Event,
    Events,
    ResetReply,
    ResetRequest,
    RobotStart,
    SimStatus,
    Skill,
    World,
)
from protocols.node import Node
from protocols.session import Settings
from robots.brain import Behaviour, Report
from robots.controller import build_parser
from services.run import procs
from sim_host import layout as L
from sim_host.world import RobotSpec, SimWorld, Start
from tests.conftest import child_env, wait_for
from tests.test_robots_brain import URDF, make_brain, world_info

pytestmark = pytest.mark.skipif(not URDF.exists(), reason="sim_host/assets/robot.urdf not built yet")

A = task
PICKUP = task.DEFAULT_PARAMS.pickup_row
RED_ROW = task.DEFAULT_PARAMS.red_row
SEED = 11
"""World seed of the Zenoh test: of its two debris the expert picks the green one first."""


class Script(Behaviour):
    """Asks for the given actions in order, then holds still."""

    role = "script"

    def __init__(self, actions: list[int]) -> None:
        self.actions = list(actions)
        self.i = 0

    def choose(self, own: task.State) -> int | None:
        if self.i >= len(self.actions):
            return None
        self.i += 1
        return self.actions[self.i - 1]


@dataclass
class Run:
    reports: list[tuple[float, Report]] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    drop_arm: list[int] = field(default_factory=list)
    """arm_state of every tick a drop ran or its arm stayed out, until the close started."""
    releases: list[tuple[int, int]] = field(default_factory=list)
    """(held before, arm_state) at every tick the hand emptied."""
    at_close: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    """Every ball's position when the close started (the discards over and settled)."""
    contacts: int = 0
    clearance: float = math.inf
    """Smallest distance between the robot and a ball on the floor (m)."""


def play(world: SimWorld, name: str, actions: list[int], max_ticks: int = 1500) -> Run:
    info = world_info()
    script = Script(actions)
    brain, arm = make_brain(info, name, script)
    robot = world.robots[name]
    run = Run()
    held = -1
    out = False
    try:
        for tick in range(max_ticks):
            state = world.robot_state(name, tick, 0)
            w = World(tick=tick, sim_time=world.sim_time, debris=world.debris_infos(), episode=0)
            cmd, reps = brain.tick(state, w, world.control_dt)
            run.reports += [(world.sim_time, r) for r in reps]
            for r in reps:
                if r.action == "drop" and r.status == "started":
                    out = True
                if r.action == "close" and r.status == "started":
                    out = False
                    run.at_close = {d.id: d.pos for d in world.debris}
            if out:
                run.drop_arm.append(task.arm_state(state.joints))
            if held >= 0 and state.held < 0:
                run.releases.append((held, task.arm_state(state.joints)))
            held = state.held
            world.command(name, cmd.v, cmd.w, cmd.arm, cmd.gripper, cmd.hold)
            run.events += world.step()
            for d in world.debris:
                if d.where != "floor":
                    continue
                run.contacts += len(p.getContactPoints(robot.body, d.body, physicsClientId=world.cid))
                near = p.getClosestPoints(robot.body, d.body, 0.5, physicsClientId=world.cid)
                run.clearance = min([run.clearance, *(c[8] for c in near)])
            if script.i >= len(actions) and brain.skill is None:
                break
    finally:
        arm.close()
    return run


@pytest.fixture(scope="module")
def world() -> Iterator[SimWorld]:
    w = SimWorld([RobotSpec("expert", 3), RobotSpec("learner", 2)])
    yield w
    w.close()


@pytest.mark.parametrize(("name", "lane"), [("expert", 3), ("learner", 2)])
def test_a_drop_at_the_pickup_row_discards_onto_the_floor_beside_the_lane(
    world: SimWorld, name: str, lane: int
) -> None:
    n = 4
    world.reset(7, n_debris=n, starts=[Start(name, lane, 6)])
    ids = [d.id for d in world.debris]
    slots = {d.id: d.pos for d in world.debris}
    seq = [A.GOTO_PICKUP, A.EXTEND, A.PICKUP, A.DROP, A.PICKUP, A.DROP, A.CLOSE]
    seq += [A.GOTO_GREEN, A.GOTO_GREEN, A.GOTO_RED, A.GOTO_RED]
    run = play(world, name, seq)
    statuses = [(r.action, r.status) for _, r in run.reports if r.status != "started"]
    assert statuses == [(task.ACTIONS[a], "succeeded") for a in seq], [r for _, r in run.reports]

    # the two grasped balls reach the floor, once each; nothing is sorted, nothing else moves
    grasped = [e.debris for e in run.events if e.kind == "grasp"]
    assert len(grasped) == 2
    assert sorted(e.debris for e in run.events if e.kind == "floor") == sorted(grasped)
    assert not [e for e in run.events if e.kind in ("sorted", "contact", "fault")]
    infos = {d.id: d for d in world.debris_infos()}
    assert [i for i in ids if infos[i].where == "floor"] == sorted(grasped)
    assert sum(d.where == "table" for d in infos.values()) == n - 2, "the table holds the others"
    for i in ids:
        if i not in grasped:
            assert math.dist(world.debris[i].pos, slots[i]) < 0.002, f"ball {i} was knocked on the table"

    # beside the lane on the side away from the islands, clear of the base's corridor and apart
    lane_x = L.DEFAULT_LAYOUT.grid.lane_x[lane - 1]
    away = 1.0 if lane_x > L.DEFAULT_LAYOUT.grid.station_x else -1.0
    spots = [infos[i] for i in grasped]
    for d in spots:
        assert away * (d.x - lane_x) > L.BASE_RADIUS + L.BALL_RADIUS + 0.05, (d.x, d.y)
        assert L.WALL_X[0] + L.BALL_RADIUS <= d.x <= L.WALL_X[1] - L.BALL_RADIUS
        assert abs(d.y - L.DEFAULT_LAYOUT.station_xy(PICKUP)[1]) < 0.5
    assert math.dist((spots[0].x, spots[0].y), (spots[1].x, spots[1].y)) > 2 * L.BALL_RADIUS + 0.02

    # what the observer sees: the hand empties with the arm extended, and the arm stays out
    # (extended, MDP-wise) from the drop until the close
    assert run.releases == [(grasped[0], task.ARM_EXTENDED), (grasped[1], task.ARM_EXTENDED)]
    assert run.drop_arm and set(run.drop_arm) == {task.ARM_EXTENDED}

    # it then drove its lane to the red bin's row without touching either ball
    r = world.robots[name]
    assert L.DEFAULT_LAYOUT.grid.row_of(r.y) == task.DEFAULT_PARAMS.red_row and abs(r.x - lane_x) < 0.05
    assert run.contacts == 0
    assert run.clearance > 0.1, f"the robot came within {run.clearance:.3f} m of a discarded ball"
    for d in spots:
        assert math.dist(run.at_close[d.id][:2], (d.x, d.y)) < 0.002, f"ball {d.id} moved on the floor"


# ---------------------------------------------------------------- over Zenoh

DISCARD_GREEN = "10,-10,-10,-10,-0.5"
"""An expert that sorts red and discards green (a drop at the pickup row costs only the action
penalty, and a green in a bin -10)."""


@pytest.mark.integration
@pytest.mark.skipif("--weights" not in build_parser().format_help(), reason="the controller has no --weights yet")
def test_an_expert_that_discards_green_leaves_it_on_the_floor(
    hub: Settings, spawn: Callable[..., subprocess.Popen[bytes]], tmp_path: Path
) -> None:
    node = Node("test_watch", hub)
    k = node.keys
    lock = threading.Lock()
    skills: list[Skill] = []
    events: list[tuple[int, int, Event]] = []
    worlds: list[World] = []

    def on_skill(_k: str, _h: Header, m: Skill) -> None:
        with lock:
            skills.append(m)

    def on_events(_k: str, _h: Header, m: Events) -> None:
        with lock:
            events.extend((m.episode, m.tick, e) for e in m.events)

    def on_world(_k: str, _h: Header, m: World) -> None:
        with lock:
            worlds.append(m)

    node.subscribe(k.robot_skill("expert"), Skill, on_skill)
    node.subscribe(k.events, Events, on_events)
    node.subscribe(k.world, World, on_world)
    env = child_env(hub)
    try:
        spawn(procs.python_module("sim_host", "--robots", "expert", "--n-debris", "2"), env=env, log="sim.log")
        argv = ["--robot", "expert", "--role", "expert", "--seed", "1", f"--weights={DISCARD_GREEN}"]
        spawn(procs.python_module("robots.controller", *argv), env=env, log="controller.log")
        logs = lambda: "\n".join((tmp_path / n).read_text()[-1500:] for n in ("sim.log", "controller.log"))  # noqa: E731
        assert wait_for(lambda: bool(node.alive(k.alive_controller("expert"), timeout=0.5)), 60), logs()
        reply = node.query_one(
            k.reset,
            ResetRequest(seed=SEED, n_debris=2, robots=(RobotStart(name="expert", lane=3, row=6),)),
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
            mine = [e for ep, _, e in events if ep == episode]
            grasps = [t for ep, t, e in events if ep == episode and e.kind == "grasp"]
            ran = [s for s in skills if s.episode == episode]
            last = [w for w in worlds if w.episode == episode][-1]
        assert not [s for s in ran if s.status == "failed"], [s.detail for s in ran if s.status == "failed"]
        floor = [e.debris for e in mine if e.kind == "floor"]
        sorted_ = [e for e in mine if e.kind == "sorted"]
        colours = {d.id: d.colour for d in last.debris}
        assert [colours[i] for i in floor] == ["green"], mine
        assert [(e.bin, e.correct) for e in sorted_] == [("red", True)], mine
        assert not [e for e in mine if e.kind in ("controller_timeout", "contact")]
        # the green was discarded at the pickup row before the red was picked and taken to its
        # bin, and the robot's drive past it to the red bin did not move it
        drops = [s for s in ran if s.action == "drop" and s.status == "succeeded"]
        assert [tuple(s.state)[1:3] for s in drops] == [(PICKUP, task.H_GREEN), (RED_ROW, task.H_RED)]
        green = next(d for d in last.debris if d.id == floor[0])
        assert (
            green.where == "floor" and green.x > L.DEFAULT_LAYOUT.grid.lane_x[2] + L.BASE_RADIUS + L.BALL_RADIUS + 0.05
        ), green
        assert len(grasps) == 2
        with lock:
            later = [
                next(d for d in w.debris if d.id == green.id)
                for w in worlds
                if w.episode == episode and w.tick >= grasps[1]
            ]
        assert later and max(math.dist((d.x, d.y), (green.x, green.y)) for d in later) < 0.002
    finally:
        node.close()
