"""A real controller process (real Zenoh, real PyBullet kinematic copy, real OMPL)
fed by a scripted simulator in the test: sim/info queryable, per-tick
RobotState / World / Clock, and the controller's answers read back.
"""

from __future__ import annotations

import json
import logging
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable

import pytest

from protocols import task
from protocols.codec import Header
from protocols.messages import BestResponse, Clock, DebrisInfo, MdpState, RobotCmd, RobotState, Skill, World
from protocols.node import Node
from protocols.session import Settings
from services.run import procs
from tests.conftest import child_env, wait_for
from tests.test_robots_brain import URDF, world_info

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(not URDF.exists(), reason="sim_host/assets/robot.urdf not built yet"),
]


class ScriptedSim:
    """Plays sim_host's part of the lockstep protocol for one robot that never moves."""

    def __init__(self, settings: Settings, robot: str = "expert", lane: int = 3) -> None:
        self.node = Node("sim", settings)  # a controller takes clock, state and World from nodes/sim's session
        self.keys = self.node.keys
        self.robot = robot
        self.info = world_info()
        self.node.queryable(self.keys.info, None, lambda _k, _r: self.info)
        self.cmds: list[RobotCmd] = []
        self.skills: list[Skill] = []
        self._lock = threading.Lock()
        self.node.subscribe(self.keys.robot_cmd(robot), RobotCmd, self._on_cmd)
        self.node.subscribe(self.keys.robot_skill(robot), Skill, self._on_skill)
        self.state_pub = self.node.publisher(self.keys.robot_state(robot))
        self.world_pub = self.node.publisher(self.keys.world)
        self.clock_pub = self.node.publisher(self.keys.clock)
        self.node.ready()  # answers nodes/sim from now on
        g = self.info
        self.x, self.y = g.lane_x[lane - 1], g.row_y0 + 5 * g.row_spacing  # row 6
        z = g.table_z + 0.02
        ty = g.row_y0 + 4 * g.row_spacing
        self.debris = (
            DebrisInfo(id=0, colour="red", x=g.station_x + 0.04, y=ty, z=z, where="table"),
            DebrisInfo(id=1, colour="green", x=g.station_x - 0.04, y=ty, z=z, where="table"),
        )

    def _on_cmd(self, _k: str, _h: Header, msg: RobotCmd) -> None:
        with self._lock:
            self.cmds.append(msg)

    def _on_skill(self, _k: str, _h: Header, msg: Skill) -> None:
        with self._lock:
            self.skills.append(msg)

    def cmds_for(self, tick: int) -> list[RobotCmd]:
        with self._lock:
            return [c for c in self.cmds if c.tick == tick]

    def skill_list(self) -> list[Skill]:
        with self._lock:
            return list(self.skills)

    def publish_state(self, tick: int, episode: int = 0) -> None:
        t = tick * 0.1
        self.state_pub.put(
            RobotState(
                tick=tick,
                sim_time=t,
                name=self.robot,
                x=self.x,
                y=self.y,
                yaw=math.pi / 2,
                joints=(0.0, -0.3, 2.5, 1.2),
                gripper=1.0,
                episode=episode,
            )
        )
        self.world_pub.put(World(tick=tick, sim_time=t, debris=self.debris, episode=episode))

    def publish_clock(self, tick: int, episode: int = 0) -> None:
        self.clock_pub.put(Clock(tick=tick, sim_time=tick * 0.1, dt=0.1, episode=episode))

    def step(self, tick: int, episode: int = 0, timeout: float = 10.0) -> RobotCmd:
        self.publish_state(tick, episode)
        self.publish_clock(tick, episode)
        assert wait_for(lambda: len(self.cmds_for(tick)) >= 1, timeout), f"no answer to tick {tick}"
        return self.cmds_for(tick)[0]

    def close(self) -> None:
        self.node.close()


def start_controller(
    spawn: Callable[..., subprocess.Popen[bytes]], hub: Settings, *extra: str, log: str = "controller.log"
) -> subprocess.Popen[bytes]:
    argv = procs.python_module("robots.controller", "--robot", "expert", *extra)
    return spawn(argv, env=child_env(hub), log=log)


def test_controller_lockstep_stall_and_reset(
    hub: Settings, spawn: Callable[..., subprocess.Popen[bytes]], tmp_path
) -> None:
    sim = ScriptedSim(hub)
    try:
        proc = start_controller(spawn, hub, "--role", "expert", "--clock-timeout", "0.6", "--seed", "3")
        assert wait_for(lambda: bool(sim.node.alive(sim.keys.alive_controller("expert"), timeout=0.5)), 30), (
            tmp_path / "controller.log"
        ).read_text()[-2000:]
        # ticks 0..9: exactly one answer each, stamped with its tick
        moving = False
        for k in range(10):
            cmd = sim.step(k)
            moving = moving or abs(cmd.v) > 1e-3 or abs(cmd.w) > 1e-3
        time.sleep(0.2)
        assert all(len(sim.cmds_for(k)) == 1 for k in range(10))
        assert moving, "the expert never commanded its base toward the table"
        first = next(s for s in sim.skill_list() if s.status == "started")
        assert first.action == "goto_pickup" and tuple(first.state) == (3, 6, 0, 0, 0) and first.step == 1

        # the clock comes before the state: the answer must wait for the state
        sim.publish_clock(10)
        time.sleep(0.3)
        assert sim.cmds_for(10) == [], "answered tick 10 before its RobotState arrived"
        sim.publish_state(10)
        assert wait_for(lambda: len(sim.cmds_for(10)) == 1, 10)

        # a malformed payload on its state key does not end it
        sim.node.session.put(sim.keys.robot_state("expert"), b"\x93not a message")

        # the clock stops: 'stalled' once, then the next answer holds the robot
        assert wait_for(lambda: any(s.status == "stalled" for s in sim.skill_list()), 10)
        time.sleep(0.8)
        assert sum(s.status == "stalled" for s in sim.skill_list()) == 1
        assert sim.step(11).hold is True
        resumed = sim.step(12)
        assert resumed.hold is False and proc.poll() is None

        # reset: a new episode restarts the state machine at step 1 from tick 0
        n_started = len([s for s in sim.skill_list() if s.status == "started"])
        sim.step(0, episode=1)
        assert wait_for(lambda: len([s for s in sim.skill_list() if s.status == "started"]) > n_started, 10)
        again = [s for s in sim.skill_list() if s.status == "started" and s.episode == 1]
        assert again and again[0].step == 1 and again[0].action == "goto_pickup"
        assert procs.stop(proc) == 0
    finally:
        sim.close()


def test_expert_subscribes_to_nothing_of_the_learner(
    hub: Settings, spawn: Callable[..., subprocess.Popen[bytes]], tmp_path
) -> None:
    """Checked on the wire: publishers on the learner's, observer's and planner's keys
    find no matching subscriber while the expert runs; the expert's own keys do
    (and a learner controller does match the keys it needs)."""
    sim = ScriptedSim(hub)
    k = sim.keys
    foreign = [
        k.robot_state("learner"),
        k.robot_cmd("learner"),
        k.robot_skill("learner"),
        k.mdp_state("expert"),
        k.mdp_state("learner"),
        k.trajectory("expert"),
        k.planner_policy,
        k.planner_reward,
        k.planner_counts,
        k.run_phase,
        k.events,
    ]
    own = [k.clock, k.robot_state("expert"), k.world]
    try:
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "robots.controller",
                "--robot",
                "expert",
                "--role",
                "expert",
                "--print-subscriptions",
            ],
            env={**os.environ, **child_env(hub)},
            capture_output=True,
            timeout=60,
        )
        assert out.returncode == 0, out.stderr.decode()[-500:]
        printed = json.loads(out.stdout.decode().strip().splitlines()[-1])
        assert printed == own

        start_controller(spawn, hub, "--role", "expert")
        assert wait_for(lambda: bool(sim.node.alive(k.alive_controller("expert"), timeout=0.5)), 30), (
            tmp_path / "controller.log"
        ).read_text()[-2000:]
        pubs = {key: sim.node.publisher(key) for key in foreign + own if key not in (k.clock, k.world)}
        pubs[k.robot_state("expert")] = sim.state_pub
        pubs[k.clock] = sim.clock_pub
        pubs[k.world] = sim.world_pub
        for key in own:
            assert wait_for(lambda key=key: pubs[key].matching, 10), f"expert does not hear {key}"
        time.sleep(0.5)  # declarations travel together; give stragglers time
        heard = [key for key in foreign if pubs[key].matching]
        assert heard == [], f"the expert subscribes to {heard}"
        log = (tmp_path / "controller.log").read_text()
        assert f"subscriptions: {json.dumps(own)}" in log

        # positive control: a learner controller matches the observer's and planner's keys
        learner = procs.python_module("robots.controller", "--robot", "learner", "--role", "learner")
        spawn(learner, env=child_env(hub), log="learner.log")
        for key in (k.mdp_state("expert"), k.planner_policy, k.robot_state("learner")):
            assert wait_for(lambda key=key: pubs[key].matching, 30), f"learner does not hear {key}"
    finally:
        sim.close()


def test_learner_acts_by_the_published_best_response(
    hub: Settings, spawn: Callable[..., subprocess.Popen[bytes]], tmp_path
) -> None:
    """The learner holds still until pi_L and the expert's mdp_state arrive, then
    starts exactly the action pi_L gives for the joint state (expert's + its own)."""
    sim = ScriptedSim(hub, robot="learner", lane=2)
    planner = Node("planner", hub)  # the learner takes a best response from the planner's session only
    observer = Node("observer", hub)  # and the expert's estimate from the observer's
    k = sim.keys
    try:
        argv = procs.python_module("robots.controller", "--robot", "learner", "--role", "learner")
        spawn(argv, env=child_env(hub), log="learner.log")
        assert wait_for(lambda: bool(sim.node.alive(k.alive_controller("learner"), timeout=0.5)), 30), (
            tmp_path / "learner.log"
        ).read_text()[-2000:]
        planner.ready()
        observer.ready()
        policy_pub = planner.publisher(k.planner_policy)
        expert_pub = observer.publisher(k.mdp_state("expert"))
        assert wait_for(lambda: policy_pub.matching and expert_pub.matching, 10)
        for tick in range(3):
            assert sim.step(tick).hold is True
        # pi_L: noop everywhere but goto_pickup when the expert is at the green bin
        actions = bytearray([task.NOOP]) * task.N_JOINT_STATES
        actions[task.joint_index((3, 3, 0, 1, 2, 6, 0, 0, 0))] = task.GOTO_PICKUP
        policy_pub.put(BestResponse(actions=bytes(actions)))
        expert_pub.put(MdpState(tick=0, sim_time=0.0, target="expert", state=(3, 1, 0, 1, 0), index=0))
        time.sleep(0.3)
        sim.step(3)
        assert wait_for(lambda: bool(sim.skill_list()), 5)
        assert [(s.action, s.status) for s in sim.skill_list()][:1] == [("noop", "started")]
        expert_pub.put(MdpState(tick=4, sim_time=0.4, target="expert", state=(3, 3, 0, 1, 0), index=0))
        time.sleep(0.3)

        def started_goto() -> bool:
            return any(s.action == "goto_pickup" and s.status == "started" for s in sim.skill_list())

        tick = 4
        while not started_goto() and tick < 40:
            sim.step(tick)
            tick += 1
        assert started_goto(), [(s.action, s.status) for s in sim.skill_list()]
        goto = next(s for s in sim.skill_list() if s.action == "goto_pickup")
        assert tuple(goto.state) == (2, 6, 0, 0, 0)
    finally:
        observer.close()
        planner.close()
        sim.close()


class _Pub:
    def __init__(self) -> None:
        self.sent: list[object] = []

    def put(self, msg: object) -> None:
        self.sent.append(msg)


class _Node:
    """What a Controller uses of a Node, in-process: keys, publishers, a log."""

    def __init__(self) -> None:
        from protocols.keys import Keys

        self.keys = Keys("apprentice")
        self.pubs: dict[str, _Pub] = {}
        self.log = logging.getLogger("test.controller")

    def publisher(self, key: str) -> _Pub:
        return self.pubs.setdefault(key, _Pub())


class _Brain:
    """Records the expert state the learner's behaviour holds at each tick it is asked for."""

    def __init__(self) -> None:
        from robots.brain import LearnerBehaviour

        self.behaviour = LearnerBehaviour()
        self.waiting = ""
        self.step_no = 0
        self.skill = None
        self.own = None
        self.seen: list[tuple[int, tuple[int, ...] | None]] = []

    def tick(self, state: RobotState, world: World, dt: float) -> tuple[object, list[object]]:
        from robots.skills import HOLD

        self.seen.append((state.tick, self.behaviour.expert))
        return HOLD, []


def test_learner_answers_tick_k_from_the_estimate_of_tick_k_minus_1() -> None:
    """With the observer in the lockstep the learner acts at tick k on the observer's estimate of
    tick k - 1 - neither an older one nor a newer one that happened to arrive first - and waits for
    it (issue 15.3)."""
    from robots.controller import Controller

    node, brain = _Node(), _Brain()
    ctl = Controller(node, "learner", "learner", brain, state_wait=0.3)  # type: ignore[arg-type]
    ctl._on_observer_token("apprentice/alive/observer/expert", True)
    cmds = node.pubs[node.keys.robot_cmd("learner")].sent
    h = None
    world = World(tick=0, sim_time=0.0, debris=(), episode=1)

    def est(tick: int, row: int) -> MdpState:
        return MdpState(tick=tick, sim_time=0.1 * tick, target="expert", state=(3, row, 0, 0, 0), index=0, episode=1)

    def inputs(tick: int) -> None:
        t = 0.1 * tick
        ctl._on_state("k", h, RobotState(tick=tick, sim_time=t, name="learner", x=0.9, y=4.0, yaw=0.0, episode=1))
        ctl._on_clock("k", h, Clock(tick=tick, sim_time=t, dt=0.1, episode=1, world_tick=0))

    ctl._on_world("k", h, world)
    inputs(0)  # tick 0: no estimate before it - answered at once
    assert [c.tick for c in cmds] == [0] and brain.seen == [(0, None)]
    ctl._on_expert_state("k", h, est(0, 6))
    ctl._on_expert_state("k", h, est(1, 5))  # the newer estimate arrives early
    inputs(1)
    assert brain.seen[-1] == (1, (3, 6, 0, 0, 0)), "tick 1 is answered from the estimate of tick 0"
    inputs(2)  # the estimate of tick 1 is here already
    assert brain.seen[-1] == (2, (3, 5, 0, 0, 0))
    inputs(3)  # the estimate of tick 2 is not: tick 3 waits for it
    assert [c.tick for c in cmds] == [0, 1, 2]
    ctl._on_expert_state("k", h, MdpState(tick=2, sim_time=0.2, target="expert", state=(), index=0, episode=1))
    assert [c.tick for c in cmds] == [0, 1, 2, 3] and brain.seen[-1] == (3, None), "an empty estimate: none"
    # without a live observer it takes the newest estimate it has
    ctl._on_observer_token("apprentice/alive/observer/expert", False)
    ctl._on_expert_state("k", h, est(7, 3))
    inputs(4)
    assert brain.seen[-1] == (4, (3, 3, 0, 0, 0))


def test_a_parked_learner_does_not_answer_and_waits_for_no_estimate() -> None:
    """A parked robot (RobotState.active false: the learner in the expert phase) is no participant:
    its controller sends nothing and its brain does not tick, even with the observer live and no
    estimate of the tick before; once the robot works it answers every tick again (issue 22)."""
    from robots.controller import Controller

    node, brain = _Node(), _Brain()
    ctl = Controller(node, "learner", "learner", brain, state_wait=0.3)  # type: ignore[arg-type]
    ctl._on_observer_token("apprentice/alive/observer/expert", True)
    cmds = node.pubs[node.keys.robot_cmd("learner")].sent
    h = None

    def tick(k: int, episode: int, active: bool) -> None:
        t = 0.1 * k
        ctl._on_world("k", h, World(tick=k, sim_time=t, debris=(), episode=episode))
        st = RobotState(tick=k, sim_time=t, name="learner", x=0.9, y=4.0, yaw=0.0, episode=episode, active=active)
        ctl._on_state("k", h, st)
        ctl._on_clock("k", h, Clock(tick=k, sim_time=t, dt=0.1, episode=episode, world_tick=k))

    t0 = time.monotonic()
    for k in range(5):
        tick(k, 1, active=False)
    assert time.monotonic() - t0 < 0.25, "a parked tick waited for an estimate it does not need"
    assert cmds == [] and brain.seen == [] and ctl.parked_ticks == 5
    tick(0, 2, active=True)  # the team phase: tick 0 needs no estimate
    assert [c.tick for c in cmds] == [0] and brain.seen == [(0, None)]
    ctl._on_expert_state(
        "k", h, MdpState(tick=0, sim_time=0.0, target="expert", state=(3, 6, 0, 0, 0), index=0, episode=2)
    )
    tick(1, 2, active=True)
    assert [c.tick for c in cmds] == [0, 1] and brain.seen[-1] == (1, (3, 6, 0, 0, 0))
