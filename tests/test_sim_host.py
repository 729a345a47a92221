"""Multi-process tests of the simulator process and the sandbox worker over real Zenoh.

sim_host runs as a child process; the test plays a tiny scripted controller
(a Node that declares the controller token and answers ticks by hand).
"""

from __future__ import annotations

import queue
import sys
import threading
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from conftest import child_env, wait_for

from protocols.codec import encode
from protocols.messages import (
    Clock,
    ControlRequest,
    Events,
    MdpState,
    ResetReply,
    ResetRequest,
    RobotCmd,
    RobotStart,
    RobotState,
    SandboxReply,
    SandboxRequest,
    SimStatus,
    World,
    WorldInfo,
)
from protocols.node import Node, QueryFailed
from protocols.session import Settings
from protocols.task import ARM_JOINTS, A, state_of

pytestmark = pytest.mark.integration


class Tap:
    """Collects one message type from a key into a queue."""

    def __init__(self, node: Node, key: str, cls: type) -> None:
        self.q: queue.Queue[Any] = queue.Queue()
        self.all: list[Any] = []
        self._lock = threading.Lock()
        node.subscribe(key, cls, self._on)

    def _on(self, _k: str, _h: object, msg: Any) -> None:
        with self._lock:
            self.all.append(msg)
        self.q.put(msg)

    def next(self, pred: Callable[[Any], bool] = lambda m: True, timeout: float = 20.0) -> Any:
        import time

        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError("no matching message in time")
            try:
                m = self.q.get(timeout=left)
            except queue.Empty:
                raise AssertionError("no matching message in time") from None
            if pred(m):
                return m

    def drain(self) -> None:
        while not self.q.empty():
            self.q.get_nowait()

    def snapshot(self) -> list[Any]:
        with self._lock:
            return list(self.all)


@pytest.fixture
def node(hub: Settings) -> Iterator[Node]:
    n = Node("expert", hub)  # it declares the expert's controller token: the sim binds it by nodes/expert
    yield n
    n.close()


def start_sim(spawn: Callable[..., Any], hub: Settings, node: Node, *extra: str) -> Any:
    proc = spawn(
        [sys.executable, "-m", "sim_host", "--robots", "expert,learner", "--tick-timeout", "0.5", *extra],
        env=child_env(hub),
        log="sim_host.log",
    )
    assert wait_for(lambda: bool(node.alive(node.keys.alive_service("sim_host"), timeout=0.5)), timeout=30), (
        "sim_host did not become ready"
    )
    return proc


def control(node: Node, command: str) -> SimStatus:
    r = node.query_one(node.keys.control, ControlRequest(command=command), SimStatus, timeout=10)
    assert r.ok
    return r


def test_info_describes_the_world_for_a_controller(spawn: Callable[..., Any], hub: Settings, node: Node) -> None:
    start_sim(spawn, hub, node)
    info = node.query_one(node.keys.info, None, WorldInfo, timeout=10)
    assert info.lane_x == (0.0, 0.9, 1.8) and info.station_x == 1.35
    assert {r.name: r.lane for r in info.robots} == {"expert": 3, "learner": 2}
    for j in ARM_JOINTS:
        assert f'<joint name="{j}"' in info.robots[0].urdf
    assert 'link name="gripper_center"' in info.robots[0].urdf
    assert {"table", "red_bin", "green_bin"} <= {b.name for b in info.obstacles}
    assert info.table_z > info.bin_rim_z > 0


def test_lockstep_waits_for_the_controller_and_holds_a_silent_one(
    spawn: Callable[..., Any], hub: Settings, node: Node
) -> None:
    start_sim(spawn, hub, node)
    clocks = Tap(node, node.keys.clock, Clock)
    states = Tap(node, node.keys.robot_state("expert"), RobotState)
    events = Tap(node, node.keys.events, Events)
    cmd = node.publisher(node.keys.robot_cmd("expert"))
    node.declare_token(node.keys.alive_controller("expert"))
    assert wait_for(lambda: "expert" in control(node, "status").live_controllers, timeout=10)
    control(node, "start")

    # the clock advances only when the controller answers
    for k in range(4):
        c = clocks.next(lambda m, k=k: m.tick == k)
        assert c.episode == 0 and abs(c.sim_time - 0.1 * k) < 1e-9
        st = states.next(lambda m, k=k: m.tick == k)
        assert st.name == "expert" and len(st.joints) == 4
        with pytest.raises(AssertionError):
            clocks.next(timeout=0.2)  # nothing while we think
        cmd.put(RobotCmd(tick=k, name="expert", v=-0.3, w=0.0))
    moving = states.next(lambda m: m.tick == 4)
    assert moving.v < -0.2, "the commanded speed was applied"

    # silence: after the tick timeout the robot is held still and one timeout event is published
    ev = events.next(lambda m: any(e.kind == "controller_timeout" for e in m.events), timeout=10)
    t = next(e for e in ev.events if e.kind == "controller_timeout")
    assert t.robots == ("expert",)
    held = states.next(lambda m: m.tick >= ev.tick + 2, timeout=10)
    assert abs(held.v) < 0.02 and abs(held.w) < 0.05
    later = states.next(lambda m: m.tick >= held.tick + 10, timeout=10)
    assert abs(later.y - held.y) < 0.005, "a held robot stays put"
    n_timeouts = sum(e.kind == "controller_timeout" for m in events.snapshot() for e in m.events)
    assert n_timeouts == 1, "one event per outage"

    # answering again, even late, ends the outage: the clock waits for the controller again
    late = clocks.next(lambda m: m.tick > later.tick)
    cmd.put(RobotCmd(tick=late.tick, name="expert", v=0.3, w=0.0))
    assert wait_for(lambda: control(node, "status").outage == (), timeout=10)
    waiting = None
    while True:
        try:
            waiting = clocks.next(timeout=0.3)
        except AssertionError:
            break  # no tick for 0.3 s: the simulator waits for us
    assert waiting is not None
    cmd.put(RobotCmd(tick=waiting.tick, name="expert", v=0.3, w=0.0))
    assert states.next(lambda m: m.tick == waiting.tick + 1).v > 0.2
    control(node, "pause")


def test_a_parked_robot_is_no_participant(spawn: Callable[..., Any], hub: Settings, node: Node) -> None:
    """A parked robot's live controller is not waited for and never reported silent; once the robot
    works again (a reset with it active) the tick waits for it (sim_host rule 2, issue 22)."""
    start_sim(spawn, hub, node)
    learner = Node("learner", hub)
    try:
        clocks = Tap(node, node.keys.clock, Clock)
        parked = Tap(node, node.keys.robot_state("learner"), RobotState)
        events = Tap(node, node.keys.events, Events)
        cmd = node.publisher(node.keys.robot_cmd("expert"))
        node.declare_token(node.keys.alive_controller("expert"))
        learner.declare_token(learner.keys.alive_controller("learner"))
        assert wait_for(lambda: {"expert", "learner"} <= set(control(node, "status").live_controllers), timeout=10)
        starts = (RobotStart(name="expert", lane=3, row=6), RobotStart(name="learner", lane=2, row=6, active=False))
        r = node.query_one(node.keys.reset, ResetRequest(seed=1, n_debris=2, robots=starts), ResetReply, timeout=20)
        assert r.ok
        control(node, "start")
        for k in range(6):  # only the expert answers: the clock advances on its answer alone
            clocks.next(lambda m, k=k: m.tick == k and m.episode == r.episode)
            cmd.put(RobotCmd(tick=k, name="expert", v=0.0, w=0.0))
        clocks.next(lambda m: m.tick == 6 and m.episode == r.episode)
        st = parked.next(lambda m: m.episode == r.episode)
        assert st.active is False
        assert not any(e.kind == "controller_timeout" for m in events.snapshot() for e in m.events)
        assert control(node, "status").outage == ()

        # both at work: now the learner's silence holds the tick until the timeout
        control(node, "pause")
        both = tuple(RobotStart(name=s.name, lane=s.lane, row=s.row) for s in starts)
        r2 = node.query_one(node.keys.reset, ResetRequest(seed=1, n_debris=2, robots=both), ResetReply, timeout=20)
        control(node, "start")
        clocks.next(lambda m: m.tick == 0 and m.episode == r2.episode)
        cmd.put(RobotCmd(tick=0, name="expert", v=0.0, w=0.0))
        ev = events.next(lambda m: any(e.kind == "controller_timeout" for e in m.events), timeout=10)
        assert next(e for e in ev.events if e.kind == "controller_timeout").robots == ("learner",)
        assert parked.next(lambda m: m.episode == r2.episode).active is True
        control(node, "pause")
    finally:
        learner.close()


def test_reset_is_deterministic_by_seed(spawn: Callable[..., Any], hub: Settings, node: Node) -> None:
    start_sim(spawn, hub, node)
    worlds = Tap(node, node.keys.world, World)

    def reset(seed: int, **kw: Any) -> tuple[ResetReply, World]:
        r = node.query_one(node.keys.reset, ResetRequest(seed=seed, **kw), ResetReply, timeout=20)
        w = worlds.next(lambda m: m.episode == r.episode) if r.ok else None
        return r, w  # type: ignore[return-value]

    r1, w1 = reset(3)
    r2, w2 = reset(3)
    r3, w3 = reset(4)
    assert r1.ok and r2.ok and r3.ok
    assert (r1.episode, r2.episode, r3.episode) == (1, 2, 3) and r1.tick == 0
    layout = [(d.id, d.colour, round(d.x, 4), round(d.y, 4)) for d in w1.debris]
    assert layout == [(d.id, d.colour, round(d.x, 4), round(d.y, 4)) for d in w2.debris]
    assert layout != [(d.id, d.colour, round(d.x, 4), round(d.y, 4)) for d in w3.debris]
    assert len(w1.debris) == 12 and w1.seed == 3

    states = Tap(node, node.keys.robot_state("learner"), RobotState)
    r, w = reset(5, n_debris=2, robots=(RobotStart(name="learner", lane=2, row=6),))
    assert r.ok and len(w.debris) == 2
    learner = states.next(lambda m: m.episode == r.episode)
    assert (round(learner.x, 3), round(learner.y, 3)) == (0.9, 4.0)
    bad, _ = reset(5, n_debris=13)
    assert not bad.ok and "n_debris" in bad.detail
    unknown, _ = reset(5, robots=(RobotStart(name="robot9", lane=1, row=1),))
    assert not unknown.ok and "robot9" in unknown.detail
    with pytest.raises(QueryFailed, match="ResetRequest"):
        node.query_one(node.keys.reset, Clock(tick=1, sim_time=0.0, dt=0.1), ResetReply, timeout=10)


def test_malformed_commands_are_dropped_and_counted(spawn: Callable[..., Any], hub: Settings, node: Node) -> None:
    start_sim(spawn, hub, node, "--autostart")
    clocks = Tap(node, node.keys.clock, Clock)
    key = node.keys.robot_cmd("expert")
    raw = node.session.declare_publisher(key)
    raw.put(b"\x00garbage")
    raw.put(encode(RobotState(tick=0, sim_time=0.0, name="expert", x=0.0, y=0.0, yaw=0.0)))
    raw.put(encode(RobotCmd(tick=0, name="learner")))  # the wrong robot for this key
    raw.put(encode(RobotCmd(tick=0, name="expert", arm=(0.1, 0.2, 0.3))))  # 3 of 4 joints
    node.session.declare_publisher(node.keys.robot_cmd("nobody")).put(encode(RobotCmd(tick=0, name="nobody")))
    assert wait_for(lambda: control(node, "status").bad_input >= 5, timeout=10)
    first = clocks.next().tick
    assert clocks.next(lambda m: m.tick > first + 5).tick > first, "the simulator keeps ticking"
    control(node, "shutdown")


def test_shutdown_ends_the_process_cleanly(spawn: Callable[..., Any], hub: Settings, node: Node) -> None:
    proc = start_sim(spawn, hub, node, "--autostart")
    control(node, "shutdown")
    assert proc.wait(timeout=15) == 0


def test_bad_arguments_exit_2_with_one_line(spawn: Callable[..., Any], hub: Settings, tmp_path: Any) -> None:
    for args, needle in (
        (["--robots", "expert,bob"], "bob"),
        (["--fault", "arm_arm.lock_p=2"], "lock_p"),
        (["--wait-for", "learner", "--robots", "expert"], "--wait-for"),
        (["--physics-dt", "0.03"], "whole multiple"),
    ):
        log = f"bad{len(args)}{needle}.log"
        proc = spawn([sys.executable, "-m", "sim_host", *args], env=child_env(hub), log=log)
        assert proc.wait(timeout=30) == 2
        out = (tmp_path / log).read_text().strip()
        assert needle in out and "Traceback" not in out
        assert len(out.splitlines()) == 1, out


def expert_policy() -> bytes:
    """Extend when closed and empty-handed, pick up when extended, close when holding."""
    pol = bytearray(216)
    for i in range(216):
        _, _, hand, arm, _ = state_of(i)
        pol[i] = A["close"] if hand else (A["pickup"] if arm else A["extend"])
    return bytes(pol)


def test_sandbox_worker_runs_episodes_and_reports_collisions(
    spawn: Callable[..., Any], hub: Settings, node: Node
) -> None:
    spawn(
        [sys.executable, "-m", "sim_host.sandbox", "--worker", "w1", "--name", "sandbox-w1"],
        env=child_env(hub),
        log="sandbox.log",
    )
    assert wait_for(lambda: bool(node.alive(node.keys.alive_sandbox("w1"), timeout=0.5)), timeout=30)
    assert node.alive(node.keys.alive_sandbox_all)
    key = node.keys.sandbox("w1")
    pol = expert_policy()

    # both at the table: three steps, collision flags, next states chain up
    req = SandboxRequest(
        start=(3, 5, 0, 0, 2, 5, 0, 0, 0), expert_policy=pol, learner_actions=("extend", "pickup", "close"), seed=1
    )
    rep = node.query_one(key, req, SandboxReply, timeout=60)
    assert rep.worker == "w1" and 1 <= len(rep.steps) <= 3
    assert rep.steps[0].state == req.start and rep.steps[0].expert_action == "extend"
    for a, b in zip(rep.steps, rep.steps[1:], strict=False):
        assert b.state == a.next_state and not a.collision
    if not rep.steps[-1].collision:
        assert len(rep.steps) == 3
        assert rep.steps[0].next_state[3] == 1 and rep.steps[0].next_state[7] == 1, "both arms extended"
    again = node.query_one(key, req, SandboxReply, timeout=60)
    assert again.steps == rep.steps, "same request, same episode"

    # two robots in one cell touch at once: the episode ends at the first step
    crash = SandboxRequest(
        start=(2, 5, 0, 0, 2, 5, 0, 0, 0), expert_policy=bytes([A["noop"]] * 216), learner_actions=("noop", "noop")
    )
    rep = node.query_one(key, crash, SandboxReply, timeout=60)
    assert len(rep.steps) == 1 and rep.steps[0].collision

    # far apart: never a collision, one step per learner action
    calm = SandboxRequest(
        start=(3, 1, 0, 0, 2, 6, 0, 0, 0), expert_policy=bytes([A["noop"]] * 216), learner_actions=("extend", "close")
    )
    rep = node.query_one(key, calm, SandboxReply, timeout=60)
    assert [s.collision for s in rep.steps] == [False, False]
    assert rep.steps[0].next_state == (3, 1, 0, 0, 2, 6, 0, 1, 0)

    with pytest.raises(QueryFailed, match="expert_policy"):
        node.query_one(
            key, SandboxRequest(start=req.start, expert_policy=b"\x09" * 216, learner_actions=()), SandboxReply
        )
    # the worker is still serving
    assert node.query_one(key, calm, SandboxReply, timeout=60).steps


def test_lockstep_waits_for_a_live_observer_and_a_stop_rule_pauses_at_a_tick(
    spawn: Callable[..., Any], hub: Settings, node: Node
) -> None:
    """The observer takes part in lockstep like a controller (issue 15.3), and a start's ``until``
    pauses the clock at a tick of the simulation, not whenever a pause request arrives."""
    start_sim(spawn, hub, node, "--tick-timeout", "5")
    clocks = Tap(node, node.keys.clock, Clock)
    cmd = node.publisher(node.keys.robot_cmd("expert"))
    est = node.publisher(node.keys.mdp_state("expert"))
    node.declare_token(node.keys.alive_controller("expert"))
    node.declare_token(node.keys.alive_observer("expert"))
    assert wait_for(lambda: control(node, "status").live_observers == ("expert",), timeout=10)
    assert not node.alive(node.keys.alive_clock, timeout=0.5), "a paused clock declares no token"
    r = node.query_one(node.keys.control, ControlRequest(command="start", until=0.5), SimStatus, timeout=10)
    assert r.ok and r.until == 0.5

    def estimate(k: int) -> MdpState:
        return MdpState(tick=k, sim_time=0.1 * k, target="expert", state=(3, 6, 0, 0, 0), index=0, episode=0)

    for k in range(3):
        c = clocks.next(lambda m, k=k: m.tick == k)
        assert c.sim_time == pytest.approx(0.1 * k)
        cmd.put(RobotCmd(tick=k, name="expert"))
        with pytest.raises(AssertionError):
            clocks.next(timeout=0.3)  # the controller answered; the observer has not
        est.put(estimate(k + 1))  # an estimate of another tick does not count
        with pytest.raises(AssertionError):
            clocks.next(timeout=0.2)
        est.put(estimate(k))
    assert node.alive(node.keys.alive_clock, timeout=2.0), "a running clock declares its token"
    for k in range(3, 6):
        clocks.next(lambda m, k=k: m.tick == k)
        est.put(estimate(k))
        cmd.put(RobotCmd(tick=k, name="expert"))
    # tick 5 (sim time 0.5) is published and answered, then the clock stops there by itself
    with pytest.raises(AssertionError):
        clocks.next(timeout=0.5)
    st = control(node, "status")
    assert (st.running, st.tick, st.sim_time) == (False, 5, pytest.approx(0.5))
    assert wait_for(lambda: not node.alive(node.keys.alive_clock, timeout=0.5), timeout=5)
    # started again, it steps the tick it paused at (not published twice) and runs on without the rule
    node.undeclare_token(node.keys.alive_observer("expert"))  # and no longer waits for a gone observer
    assert wait_for(lambda: control(node, "status").live_observers == (), timeout=10)
    control(node, "start")
    c = clocks.next(lambda m: m.tick == 6)
    assert sum(m.tick == 5 for m in clocks.snapshot()) == 1
    cmd.put(RobotCmd(tick=6, name="expert"))
    clocks.next(lambda m: m.tick == 7)
    control(node, "pause")
