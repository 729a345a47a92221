"""The controller's brain (skills, planning, IK, expert policy) in a tiny
kinematic world in-process: real OMPL and a real PyBullet kinematic copy, no
simulator process and no network.

The fake world integrates the commanded base velocities, moves the arm joints
toward their targets at the URDF's speed, and grasps / releases by the
interfaces.md rule (gripper below 0.3 with the ball within 4 cm of
gripper_center; above 0.5 releases; a release above a bin sorts the ball).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from protocols import task
from protocols.mdp import debris_mdp, expert_policy
from protocols.messages import Box, DebrisInfo, RobotInfo, RobotState, World, WorldInfo
from robots.arm import ArmModel
from robots.base_planner import MapPlanner, PlannerConfig, quiet_ompl, seed_ompl
from robots.brain import Brain, ExpertBehaviour, LearnerBehaviour
from robots.geometry import static_map
from robots.pursuit import Localiser, NoiseConfig
from robots.skills import Cmd, RobotContext, to_robot_frame

ROOT = Path(__file__).resolve().parents[1]
URDF = ROOT / "sim_host" / "assets" / "robot.urdf"
pytestmark = pytest.mark.skipif(not URDF.exists(), reason="sim_host/assets/robot.urdf not built yet")


def world_info() -> WorldInfo:
    """WorldInfo of sim_host's default layout (tests may import sim_host; robots/ may not)."""
    from sim_host import layout as L

    lay = L.DEFAULT_LAYOUT
    boxes = tuple(Box(name=b.name, x=b.x, y=b.y, z=b.z, hx=b.hx, hy=b.hy, hz=b.hz, yaw=b.yaw) for b in lay.obstacles())
    robots = tuple(
        RobotInfo(name=n, lane=lane, radius=L.BASE_RADIUS, urdf=URDF.read_text(), arm_mount=L.ARM_MOUNT)
        for n, lane in (("expert", 3), ("learner", 2))
    )
    g = lay.grid
    return WorldInfo(
        lane_x=g.lane_x,
        row_y0=g.row_y0,
        row_spacing=g.row_spacing,
        station_x=g.station_x,
        obstacles=boxes,
        robots=robots,
        control_dt=0.1,
        physics_dt=1 / 240,
        table_z=L.TABLE_TOP,
        bin_rim_z=L.BIN_RIM,
        bounds=lay.bounds,
    )


@dataclass
class Ball:
    id: int
    colour: str
    pos: np.ndarray
    where: str = "table"


@dataclass
class FakeWorld:
    """One robot in a kinematic world (see the module docstring)."""

    info: WorldInfo
    name: str
    pose: list[float]
    balls: list[Ball]
    arm: ArmModel
    joints: np.ndarray = field(default_factory=lambda: np.array([0.0, -0.3, 2.5, 1.2]))
    gripper: float = 1.0
    arm_target: np.ndarray | None = None
    grip_target: float = 1.0
    held: int = -1
    tick: int = 0
    sorted: list[tuple[int, str, bool]] = field(default_factory=list)
    v: float = 0.0
    w: float = 0.0
    blocked_until: int = -1
    """Until this tick the base does not move whatever it is told (an obstacle)."""

    def grasp_point(self) -> np.ndarray:
        local = self.arm.fk(self.joints)
        x, y, yaw = self.pose
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([x + c * local[0] - s * local[1], y + s * local[0] + c * local[1], local[2]])

    def state(self) -> RobotState:
        return RobotState(
            tick=self.tick,
            sim_time=self.tick * self.info.control_dt,
            name=self.name,
            x=self.pose[0],
            y=self.pose[1],
            yaw=self.pose[2],
            v=self.v,
            w=self.w,
            joints=tuple(float(q) for q in self.joints),
            gripper=self.gripper,
            held=self.held,
        )

    def world(self) -> World:
        deb = tuple(
            DebrisInfo(id=b.id, colour=b.colour, x=float(b.pos[0]), y=float(b.pos[1]), z=float(b.pos[2]), where=b.where)
            for b in self.balls
        )
        return World(tick=self.tick, sim_time=self.tick * self.info.control_dt, debris=deb)

    def apply(self, cmd: Cmd) -> None:
        dt = self.info.control_dt
        self.v, self.w = (0.0, 0.0) if cmd.hold or self.tick < self.blocked_until else (cmd.v, cmd.w)
        x, y, yaw = self.pose
        mid = yaw + 0.5 * self.w * dt
        self.pose = [x + self.v * dt * math.cos(mid), y + self.v * dt * math.sin(mid), yaw + self.w * dt]
        if cmd.arm and not cmd.hold:
            self.arm_target = np.array(cmd.arm)
        if cmd.gripper >= 0 and not cmd.hold:
            self.grip_target = cmd.gripper
        if self.arm_target is not None:
            step = 1.5 * dt
            self.joints = self.joints + np.clip(self.arm_target - self.joints, -step, step)
        self.gripper += float(np.clip(self.grip_target - self.gripper, -0.35, 0.35))
        gp = self.grasp_point()
        if self.held < 0 and self.gripper < 0.3:
            for b in self.balls:
                if b.where == "table" and np.linalg.norm(b.pos - gp) <= 0.04:
                    self.held, b.where = b.id, "held"
                    break
        elif self.held >= 0:
            b = next(b for b in self.balls if b.id == self.held)
            b.pos = gp
            if self.gripper > 0.5:
                self.held = -1
                b.where = self._landing(gp)
                if b.where.endswith("_bin"):
                    self.sorted.append((b.id, b.where, b.where == f"{b.colour}_bin"))
        self.tick += 1

    def _landing(self, p: np.ndarray) -> str:
        for o in self.info.obstacles:
            if o.name.endswith("_bin") and abs(p[0] - o.x) <= o.hx and abs(p[1] - o.y) <= o.hy:
                return o.name
        return "floor"


def make_brain(info: WorldInfo, name: str, behaviour, seed: int = 7) -> tuple[Brain, ArmModel]:
    quiet_ompl()
    seed_ompl(seed)
    rinfo = next(r for r in info.robots if r.name == name)
    smap = static_map(info.obstacles, info.bounds)
    planner = MapPlanner(
        smap.checker(rinfo.radius + 0.02), smap.checker(rinfo.radius * 0.8), smap.bounds, PlannerConfig()
    )
    arm = ArmModel(rinfo.urdf)
    grid = task.Grid(tuple(info.lane_x), info.row_y0, info.row_spacing, info.station_x)
    ctx = RobotContext(name, rinfo.lane, info, grid, task.DEFAULT_PARAMS, arm, planner)
    return Brain(ctx, behaviour, Localiser(NoiseConfig(), np.random.default_rng(seed))), arm


def run_episode(brain: Brain, fw: FakeWorld, max_ticks: int) -> list:
    reports = []
    for _ in range(max_ticks):
        cmd, reps = brain.tick(fw.state(), fw.world(), fw.info.control_dt)
        reports += reps
        if any(r.status == "idle" for r in reps):
            break
        fw.apply(cmd)
    return reports


@pytest.fixture(scope="module")
def info() -> WorldInfo:
    return world_info()


def two_balls(info: WorldInfo) -> list[Ball]:
    tx, ty = info.station_x, info.row_y0 + 4 * info.row_spacing
    z = info.table_z + 0.02
    return [Ball(0, "red", np.array([tx + 0.04, ty - 0.05, z])), Ball(1, "green", np.array([tx - 0.04, ty + 0.1, z]))]


def test_expert_sorts_two_balls_in_a_kinematic_world(info: WorldInfo) -> None:
    brain, arm = make_brain(info, "expert", ExpertBehaviour(expert_policy(debris_mdp()).policy))
    x, y = info.lane_x[2], info.row_y0 + 5 * info.row_spacing
    fw = FakeWorld(info, "expert", [x, y, math.pi / 2], two_balls(info), ArmModel(URDF.read_text()))
    reports = run_episode(brain, fw, 4000)
    failed = [r for r in reports if r.status == "failed"]
    assert sorted(fw.sorted) == [(0, "red_bin", True), (1, "green_bin", True)], (fw.sorted, failed[:5])
    assert reports[-1].status == "idle"
    assert not failed, failed[:5]
    # every started action reports its own MDP state; steps count up by one
    started = [r for r in reports if r.status == "started"]
    assert [r.step for r in started] == list(range(1, len(started) + 1))
    arm.close()
    fw.arm.close()


def test_goto_with_arm_extended_fails_without_moving(info: WorldInfo) -> None:
    # policy: always goto_red, so the first action shows the refusal
    pol = np.full(task.N_STATES, task.GOTO_RED)
    brain, arm = make_brain(info, "expert", ExpertBehaviour(pol))
    x, y = info.lane_x[2], info.row_y0 + 4 * info.row_spacing
    fw = FakeWorld(info, "expert", [x, y, math.pi], two_balls(info), ArmModel(URDF.read_text()))
    fw.joints = np.array([0.0, 0.9, 1.1, 1.1])  # extended
    start = list(fw.pose)
    reports = run_episode(brain, fw, 13)
    assert [r.status for r in reports[:2]] == ["started", "failed"]
    assert "arm extended" in reports[1].detail
    assert np.allclose(fw.pose[:2], start[:2])
    # the policy asks again, but only after a 1 s back-off, not every tick
    assert [r.status for r in reports] == ["started", "failed", "started", "failed"]
    arm.close()
    fw.arm.close()


def test_learner_holds_until_policy_and_expert_state_arrive(info: WorldInfo) -> None:
    beh = LearnerBehaviour()
    brain, arm = make_brain(info, "learner", beh)
    x, y = info.lane_x[1], info.row_y0 + 5 * info.row_spacing
    fw = FakeWorld(info, "learner", [x, y, math.pi / 2], two_balls(info), ArmModel(URDF.read_text()))
    for _ in range(5):
        cmd, reps = brain.tick(fw.state(), fw.world(), 0.1)
        assert cmd.hold and not reps
        fw.apply(cmd)
    beh.set_expert((3, 6, 0, 0, 0), episode=0)
    cmd, reps = brain.tick(fw.state(), fw.world(), 0.1)
    assert cmd.hold and not reps  # still no policy
    # a policy that says goto_pickup exactly in the joint state the learner is in now
    actions = bytearray([task.NOOP]) * task.N_JOINT_STATES
    j = (3, 6, 0, 0, 2, 6, 0, 0, 0)
    actions[task.joint_index(j)] = task.GOTO_PICKUP
    beh.set_policy(bytes(actions))
    beh.set_expert((3, 6, 0, 0, 0), episode=4)  # left over from another episode: not used
    cmd, reps = brain.tick(fw.state(), fw.world(), 0.1)
    assert cmd.hold and not reps
    beh.set_expert((3, 6, 0, 0, 0), episode=0)
    cmd, reps = brain.tick(fw.state(), fw.world(), 0.1)
    assert [r.action for r in reps] == ["goto_pickup"] and reps[0].state == (2, 6, 0, 0, 0)
    # the expert moved on: a joint state whose action is noop
    beh.set_expert((3, 5, 0, 0, 0))
    assert beh.choose((2, 6, 0, 0, 0)) == task.NOOP
    arm.close()
    fw.arm.close()


def test_ik_reaches_table_and_bin_targets(info: WorldInfo) -> None:
    """From each working lane's station pose: every ball slot and both bins are reachable
    with the shoulder lift past ARM_EXTENDED_LIFT, and FK confirms the IK answer."""
    from sim_host import layout as L

    arm = ArmModel(URDF.read_text())
    lay = L.DEFAULT_LAYOUT
    try:
        for lane in (2, 3):
            for slot in lay.debris_slots():
                pose = lay.station_pose(lane, task.DEFAULT_PARAMS.pickup_row)
                for dz in (0.0, 0.06):
                    tgt = to_robot_frame(pose, (slot[0], slot[1], slot[2] + dz))
                    r = arm.ik(tgt, min_lift=task.ARM_EXTENDED_LIFT + 0.05)
                    assert r.ok, (lane, slot, dz, r.error)
                    assert r.q[1] >= task.ARM_EXTENDED_LIFT
                    assert np.linalg.norm(arm.fk(r.q) - np.array(tgt)) < 0.005
            for colour in ("red", "green"):
                bx, by = lay.bin_xy(colour)
                row = task.DEFAULT_PARAMS.red_row if colour == "red" else task.DEFAULT_PARAMS.green_row
                pose = lay.station_pose(lane, row)
                r = arm.ik(to_robot_frame(pose, (bx, by, L.BIN_RIM + 0.10)), min_lift=task.ARM_EXTENDED_LIFT + 0.05)
                assert r.ok and r.q[1] >= task.ARM_EXTENDED_LIFT
        # beyond the arm's reach: a clear failure, not a wrong answer
        far = arm.ik((1.0, 0.0, 0.4))
        assert not far.ok and far.error > 0.3
    finally:
        arm.close()


def goto_run(info: WorldInfo, fw: FakeWorld, brain: Brain, action: int, disturb, max_ticks: int = 600):
    """Run one goto skill in the fake world; ``disturb(fw, tick)`` may push or block the base."""
    from robots.skills import Goto, Obs

    def obs() -> Obs:
        st = fw.state()
        pose = brain.localiser.update(brain.localiser.measure(st.x, st.y, st.yaw), st.v, st.w, 0.1)
        return Obs(st.tick, st.sim_time, pose, st.joints, st.gripper, st.held, "", ())

    sk = Goto(brain.ctx, obs(), action)
    for k in range(max_ticks):
        disturb(fw, k)
        cmd, status = sk.step(obs())
        if status != "running":
            return sk, status
        fw.apply(cmd)
    return sk, "running"


def test_goto_replans_when_pushed_off_its_path_or_blocked(info: WorldInfo) -> None:
    brain, arm = make_brain(info, "expert", ExpertBehaviour(expert_policy(debris_mdp()).policy))
    x, y3 = info.lane_x[2], info.row_y0 + 2 * info.row_spacing
    try:
        # pushed 0.25 m sideways halfway between rows 3 and 4
        fw = FakeWorld(info, "expert", [x, y3, math.pi / 2], [], ArmModel(URDF.read_text()))

        def push(fw: FakeWorld, k: int) -> None:
            if abs(fw.pose[1] - (y3 + 0.4)) < 0.03 and fw.pose[0] > x - 0.1:
                fw.pose[0] -= 0.25

        sk, status = goto_run(info, fw, brain, task.GOTO_PICKUP, push)
        assert status == "succeeded" and sk.replans >= 1 and "cross-track" in sk.detail, (status, sk.detail)
        assert abs(fw.pose[1] - (y3 + info.row_spacing)) < 0.05 and abs(fw.pose[0] - x) < 0.05
        fw.arm.close()
        # blocked for 5 s: no progress makes it replan, and it gets there once free
        fw = FakeWorld(info, "expert", [x, y3, math.pi / 2], [], ArmModel(URDF.read_text()))
        fw.blocked_until = 50
        sk, status = goto_run(info, fw, brain, task.GOTO_PICKUP, lambda fw, k: None)
        assert status == "succeeded" and sk.replans >= 1, (status, sk.detail)
        fw.arm.close()
        # blocked for good: a clear failure within the skill's limits
        fw = FakeWorld(info, "expert", [x, y3, math.pi / 2], [], ArmModel(URDF.read_text()))
        fw.blocked_until = 10**6
        sk, status = goto_run(info, fw, brain, task.GOTO_PICKUP, lambda fw, k: None)
        assert status == "failed" and ("replans" in sk.detail or "time limit" in sk.detail), sk.detail
        fw.arm.close()
    finally:
        arm.close()
