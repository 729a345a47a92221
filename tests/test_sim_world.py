"""Unit tests of the simulated world: assets, IK reach, grasps, bins, floor, contacts, faults, sandbox set-up."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pybullet as p
import pytest

from protocols.messages import Event, SandboxRequest
from protocols.task import ARM_EXTENDED_LIFT, ARM_JOINTS, arm_state
from sim_host import layout as L
from sim_host import urdfgen
from sim_host.faults import Consequence, FaultConfigError, FaultModel
from sim_host.kinematics import ArmIK, to_robot_frame
from sim_host.sandbox import Sandbox, SandboxError
from sim_host.world import RobotSpec, SimWorld, Start, WorldError

LAY = L.DEFAULT_LAYOUT
PICKUP = LAY.params.pickup_row


@pytest.fixture(scope="module")
def world() -> Iterator[SimWorld]:
    w = SimWorld([RobotSpec("expert", 3), RobotSpec("learner", 2)])
    yield w
    w.close()


@pytest.fixture(scope="module")
def ik() -> Iterator[ArmIK]:
    k = ArmIK()
    yield k
    k.close()


def run(world: SimWorld, ticks: int, cmds: dict[str, dict[str, object]] | None = None) -> list[Event]:
    events: list[Event] = []
    for _ in range(ticks):
        for name, kw in (cmds or {}).items():
            world.command(name, **kw)  # type: ignore[arg-type]
        events += world.step()
    return events


def kinds(events: list[Event]) -> list[str]:
    return [e.kind for e in events]


# ---------------------------------------------------------------- assets


def test_committed_assets_are_the_generators_output() -> None:
    assert urdfgen.stale() == [], "run python -m sim_host.urdfgen"


def test_robot_urdf_names_the_contract_joints_and_grasp_link() -> None:
    cid = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(urdfgen.asset_path("robot.urdf")), physicsClientId=cid)
        infos = [p.getJointInfo(body, j, physicsClientId=cid) for j in range(p.getNumJoints(body, physicsClientId=cid))]
        joints = {i[1].decode(): i[2] for i in infos}
        links = {i[12].decode() for i in infos}
    finally:
        p.disconnect(cid)
    for name in ARM_JOINTS:
        assert joints[name] == p.JOINT_REVOLUTE
    for name in L.FINGER_JOINTS:
        assert joints[name] == p.JOINT_PRISMATIC
    assert L.GRIPPER_CENTER in links
    assert "base_x" not in joints, "controllers get the free-floating robot, not the simulator's planar copy"


# ---------------------------------------------------------------- reach


@pytest.mark.parametrize("lane", [2, 3])
def test_ik_reaches_every_debris_slot_from_the_station_pose(ik: ArmIK, lane: int) -> None:
    pose = LAY.station_pose(lane, PICKUP)
    for slot in LAY.debris_slots():
        for dz in (0.0, 0.06):  # the ball and a pre-grasp point above it
            target = (slot[0], slot[1], slot[2] + dz)
            sol = ik.solve(to_robot_frame(pose, target))
            assert sol.error < 0.01, f"lane {lane}: {target} missed by {sol.error:.4f} m"
            assert sol.pointing[2] < -0.2, f"lane {lane}: gripper does not point down at {target}"
            assert sol.q[1] >= ARM_EXTENDED_LIFT, "a reach over the table must count as extended"


@pytest.mark.parametrize("lane", [2, 3])
@pytest.mark.parametrize("colour", ["red", "green"])
def test_ik_reaches_above_each_bin(ik: ArmIK, lane: int, colour: str) -> None:
    bx, by = LAY.bin_xy(colour)
    pose = LAY.station_pose(lane, LAY.grid.row_of(by))
    target = (bx, by, L.BIN_RIM + 0.12)
    sol = ik.solve(to_robot_frame(pose, target))
    assert sol.error < 0.01
    assert arm_state(sol.q) == 1


def test_rest_pose_is_closed_and_inside_the_footprint(ik: ArmIK) -> None:
    pos, _ = ik.fk(L.REST_POSE)
    assert arm_state(L.REST_POSE) == 0
    assert math.hypot(pos[0], pos[1]) < L.BASE_RADIUS
    assert pos[2] > L.BASE_HEIGHT + L.BALL_RADIUS  # a held ball clears the top plate


def test_islands_leave_clearance_beside_the_working_lanes() -> None:
    for box in LAY.obstacles():
        if box.name.startswith("wall"):
            continue
        for lane in (2, 3):
            gap = abs(LAY.grid.lane_x[lane - 1] - box.x) - box.hx - L.BASE_RADIUS
            assert gap > 0.1, f"{box.name}: only {gap:.3f} m beside lane {lane}"


# ---------------------------------------------------------------- grasps


def reach(world: SimWorld, ik: ArmIK, name: str, target: tuple[float, float, float], ticks: int = 15) -> None:
    r = world.robots[name]
    pose = (r.x, r.y, r.yaw)
    q = ik.solve(to_robot_frame(pose, target), r.q[3:7]).q
    run(world, ticks, {name: {"v": 0.0, "w": 0.0, "arm": q}})


def test_closing_at_a_ball_grasps_it_and_opening_lets_it_fall(world: SimWorld, ik: ArmIK) -> None:
    world.reset(11, starts=[Start("expert", 3, PICKUP)])
    world.teleport("expert", LAY.station_pose(3, PICKUP), L.REST_POSE, 1.0)
    ball = world.debris[4]
    bx, by, bz = ball.pos
    reach(world, ik, "expert", (bx, by, bz + 0.06))
    reach(world, ik, "expert", (bx, by, bz), ticks=10)
    ev = run(world, 6, {"expert": {"v": 0.0, "w": 0.0, "gripper": 0.0}})
    assert [(e.kind, e.debris) for e in ev] == [("grasp", 4)]
    assert world.robots["expert"].held == 4
    assert world.robot_state("expert", 0, 0).held == 4
    reach(world, ik, "expert", (bx, by, bz + 0.12))
    assert world.debris[4].pos[2] > bz + 0.09, "the held ball rises with the gripper"
    assert world.debris[4].where == "held"
    ev = run(world, 15, {"expert": {"v": 0.0, "w": 0.0, "gripper": 1.0}})
    assert ("release", 4) in [(e.kind, e.debris) for e in ev]
    assert world.robots["expert"].held == -1
    assert abs(world.debris[4].pos[2] - (L.TABLE_TOP + L.BALL_RADIUS)) < 0.01, "it fell back onto the table"
    assert world.debris[4].where == "table"


def test_closing_away_from_every_ball_grasps_nothing(world: SimWorld, ik: ArmIK) -> None:
    world.reset(11, starts=[Start("expert", 3, PICKUP)])
    world.teleport("expert", LAY.station_pose(3, PICKUP), L.REST_POSE, 1.0)
    tx, ty = LAY.table_xy
    reach(world, ik, "expert", (tx + 0.04, ty + L.TABLE_HALF[1] + 0.08, L.TABLE_TOP + 0.05))
    ev = run(world, 6, {"expert": {"v": 0.0, "w": 0.0, "gripper": 0.0}})
    assert "grasp" not in kinds(ev)
    assert world.robots["expert"].held == -1


@pytest.mark.parametrize(("colour", "bin_colour"), [("red", "red"), ("green", "red"), ("green", "green")])
def test_a_ball_dropped_over_a_bin_is_sorted(world: SimWorld, ik: ArmIK, colour: str, bin_colour: str) -> None:
    bx, by = LAY.bin_xy(bin_colour)
    row = LAY.grid.row_of(by)
    world.reset(1, n_debris=0, starts=[Start("learner", 2, row)])
    world.teleport("learner", LAY.station_pose(2, row), L.REST_POSE, 0.0)
    reach(world, ik, "learner", (bx, by, L.BIN_RIM + 0.12))
    i = world.give_ball("learner", colour)
    assert world.debris[i].where == "held"
    ev = run(world, 20, {"learner": {"v": 0.0, "w": 0.0, "gripper": 1.0}})
    sorted_ev = [e for e in ev if e.kind == "sorted"]
    assert len(sorted_ev) == 1
    assert (sorted_ev[0].debris, sorted_ev[0].bin, sorted_ev[0].correct) == (i, bin_colour, colour == bin_colour)
    assert world.debris[i].where == f"{bin_colour}_bin"
    assert world.table_empty()
    assert "sorted" not in kinds(run(world, 5)), "sorted is reported once"


def test_a_ball_dropped_beside_the_stations_lands_on_the_floor(world: SimWorld, ik: ArmIK) -> None:
    world.reset(1, n_debris=0, starts=[Start("learner", 1, 2)])
    world.teleport("learner", (0.0, 0.8, 0.0), L.REST_POSE, 0.0)
    reach(world, ik, "learner", (0.3, 0.8, 0.35))
    i = world.give_ball("learner", "green")
    ev = run(world, 20, {"learner": {"v": 0.0, "w": 0.0, "gripper": 1.0}})
    assert [(e.kind, e.debris) for e in ev if e.kind in ("floor", "sorted")] == [("floor", i)]
    assert world.debris[i].where == "floor"


# ---------------------------------------------------------------- drive


def test_base_follows_forward_speed_and_yaw_rate(world: SimWorld) -> None:
    world.reset(1, n_debris=0, starts=[Start("expert", 3, 6)])
    x0, y0 = world.robots["expert"].x, world.robots["expert"].y
    run(world, 20, {"expert": {"v": -0.3, "w": 0.0}})  # 2 s backwards along -Y (it faces +Y)
    r = world.robots["expert"]
    assert abs(r.x - x0) < 0.01
    assert abs((y0 - r.y) - 0.6) < 0.03
    run(world, 10, {"expert": {"v": 0.0, "w": 1.0}})
    assert abs(math.remainder(world.robots["expert"].yaw - (math.pi / 2 + 1.0), 2 * math.pi)) < 0.05
    run(world, 3, {"expert": {"v": 0.3, "w": 0.0, "hold": True}})
    s = world.robot_state("expert", 0, 0)
    assert abs(s.v) < 0.02 and abs(s.w) < 0.05, "hold stops the base"


# ---------------------------------------------------------------- contacts and faults


def cross_arms(world: SimWorld, ik: ArmIK, holder: str = "", ticks: int = 25) -> list[Event]:
    """Both robots at the pickup row reach for the same spot between the ball columns.

    With ``holder`` both grippers are closed (their fingers meet; an open and a
    closed gripper interleave) and ``holder`` first gets a red ball.
    """
    tx, ty = LAY.table_xy
    target = (tx, ty, L.TABLE_TOP + 0.08)
    cmds: dict[str, dict[str, object]] = {}
    for name, lane in (("expert", 3), ("learner", 2)):
        pose = LAY.station_pose(lane, PICKUP)
        world.teleport(name, pose, L.REST_POSE, 0.0 if holder else 1.0)
        cmds[name] = {"v": 0.0, "w": 0.0, "arm": ik.solve(to_robot_frame(pose, target)).q}
    if holder:
        world.give_ball(holder, "red")
    return run(world, ticks, cmds)


def test_default_fault_model_is_costly_but_rarely_disastrous() -> None:
    m = FaultModel()
    assert m.arm_arm == Consequence(drop_held=True, jam_s=3.0, lock_p=0.25)
    assert m.arm_base.lock_p == 0.0 and m.base_base == Consequence()
    draws = [m.decide("arm_arm", __import__("numpy").random.default_rng(s)).lock for s in range(400)]
    assert 0.18 < sum(draws) / len(draws) < 0.32


def test_arms_driven_into_each_other_give_one_contact_and_jam_both_arms(world: SimWorld, ik: ArmIK) -> None:
    world.faults = FaultModel(arm_arm=Consequence(drop_held=True, jam_s=3.0, lock_p=0.0))
    try:
        world.reset(2, n_debris=0, starts=[Start("expert", 3, PICKUP), Start("learner", 2, PICKUP)])
        ev = cross_arms(world, ik)
        contacts = [e for e in ev if e.kind == "contact"]
        assert len(contacts) == 1
        assert set(contacts[0].robots) == {"expert", "learner"} and contacts[0].detail == "arm_arm"
        assert [e.detail for e in ev if e.kind == "fault"] == ["jammed 3 s (arm_arm)"]
        assert "trial_end" not in kinds(ev)
        for name in ("expert", "learner"):
            s = world.robot_state(name, 0, 0)
            assert s.fault == "jammed" and s.fault_until > world.sim_time
        q_before = world.robots["learner"].q[3:7]
        run(world, 5, {"learner": {"v": 0.0, "w": 0.0, "arm": L.REST_POSE}})
        moved = max(abs(a - b) for a, b in zip(world.robots["learner"].q[3:7], q_before, strict=True))
        assert moved < 0.05, "a jammed arm ignores its commands"
        run(world, 30, {"learner": {"v": 0.0, "w": 0.0, "arm": L.REST_POSE}})
        assert world.robot_state("learner", 0, 0).fault == "", "the jam wears off after 3 s"
        assert arm_state(world.robots["learner"].q[3:7]) == 0, "and the arm obeys again"
    finally:
        world.faults = FaultModel()


def test_a_certain_lock_ends_the_trial_and_drops_held_debris(world: SimWorld, ik: ArmIK) -> None:
    world.faults = FaultModel(arm_arm=Consequence(drop_held=True, jam_s=0.0, lock_p=1.0))
    try:
        world.reset(2, n_debris=0, starts=[Start("expert", 3, PICKUP), Start("learner", 2, PICKUP)])
        ev = cross_arms(world, ik, holder="expert")
        held = 0
    finally:
        world.faults = FaultModel()
    assert kinds(ev).count("contact") == 1
    assert ("fault", held, "dropped") in [(e.kind, e.debris, e.detail) for e in ev]
    assert "trial_end" in kinds(ev)
    assert world.robots["expert"].held == -1
    for name in ("expert", "learner"):
        assert world.robot_state(name, 0, 0).fault == "locked"
    x0 = world.robots["learner"].x
    run(world, 10, {"learner": {"v": 0.3, "w": 0.0, "arm": L.REST_POSE}})
    assert abs(world.robots["learner"].x - x0) < 0.005, "a locked robot ignores its commands"


def test_bases_bumping_is_a_contact_without_consequences(world: SimWorld) -> None:
    world.faults = FaultModel()
    world.reset(2, n_debris=0, starts=[Start("expert", 1, 3), Start("learner", 1, 4)])
    # expert at row 3 faces +Y toward the learner; the learner backs into it
    ev = run(world, 25, {"expert": {"v": 0.3, "w": 0.0}, "learner": {"v": -0.3, "w": 0.0}})
    contacts = [e for e in ev if e.kind == "contact"]
    assert len(contacts) == 1 and contacts[0].detail == "base_base"
    assert "fault" not in kinds(ev)


def test_no_contact_when_the_robots_keep_apart(world: SimWorld, ik: ArmIK) -> None:
    world.reset(2, starts=[Start("expert", 3, PICKUP), Start("learner", 2, PICKUP)])
    cmds = {}
    # each reaches the ball column on its side, at the same Y (slots 0-5: X = 1.31, 6-11: X = 1.39)
    for name, lane, slot in (("expert", 3, 6), ("learner", 2, 0)):
        pose = LAY.station_pose(lane, PICKUP)
        world.teleport(name, pose, L.REST_POSE, 1.0)
        sx, sy, sz = LAY.debris_slots()[slot]
        cmds[name] = {"v": 0.0, "w": 0.0, "arm": ik.solve(to_robot_frame(pose, (sx, sy, sz + 0.06))).q}
    assert "contact" not in kinds(run(world, 20, cmds))


def test_fault_model_configuration_names_the_bad_key(tmp_path) -> None:  # type: ignore[no-untyped-def]
    m = FaultModel().with_overrides(["arm_arm.lock_p=0", "arm_base.jam_s=1.5", "base_base.drop_held=true"])
    assert m.arm_arm.lock_p == 0.0 and m.arm_base.jam_s == 1.5 and m.base_base.drop_held
    f = tmp_path / "faults.toml"
    f.write_text("enabled = true\n[arm_arm]\nlock_p = 0.5\njam_s = 2\n")
    assert FaultModel.from_toml(f).arm_arm == Consequence(drop_held=True, jam_s=2.0, lock_p=0.5)
    for bad, needle in (
        (["arm_arm.lock_p=1.5"], "lock_p"),
        (["arm_leg.jam_s=1"], "arm_leg"),
        (["arm_arm.speed=1"], "speed"),
        (["arm_arm.jam_s=soon"], "arm_arm.jam_s"),
        (["lock_p"], "CLASS.KEY=VALUE"),
    ):
        with pytest.raises(FaultConfigError, match=needle):
            FaultModel().with_overrides(bad)
    f.write_text("[arm_arm\n")
    with pytest.raises(FaultConfigError, match="not valid TOML"):
        FaultModel.from_toml(f)


# ---------------------------------------------------------------- reset


def test_reset_places_debris_by_seed(world: SimWorld) -> None:
    world.reset(5)
    a = world.debris_infos()
    world.reset(5)
    assert world.debris_infos() == a
    world.reset(6)
    assert world.debris_infos() != a
    assert [d.colour for d in a].count("red") == 6 and all(d.where == "table" for d in a)
    world.reset(5, n_debris=5)
    assert [d.colour for d in world.debris_infos()] == ["red", "green", "red", "green", "red"]
    with pytest.raises(WorldError, match="n_debris"):
        world.reset(5, n_debris=13)
    with pytest.raises(WorldError, match="unknown robot"):
        world.reset(5, starts=[Start("robot9", 1, 1)])


# ---------------------------------------------------------------- sandbox set-up


@pytest.fixture(scope="module")
def sandbox() -> Iterator[Sandbox]:
    s = Sandbox(name="unit")
    yield s
    s.close()


@pytest.mark.parametrize(
    "start",
    [
        (3, 5, 0, 0, 2, 5, 0, 0, 0),  # both at the table, arms closed
        (3, 5, 0, 1, 2, 5, 2, 1, 0),  # both extended, the learner holds green
        (3, 5, 1, 0, 2, 5, 0, 1, 1),  # expert holds red, table empty
        (3, 3, 2, 1, 2, 1, 1, 1, 0),  # at the bins with extended arms and debris
    ],
)
def test_sandbox_builds_the_joint_state_it_was_given(sandbox: Sandbox, start: tuple[int, ...]) -> None:
    import numpy as np

    sandbox._build(start, np.random.default_rng(0))
    assert sandbox.discretise() == start


def test_sandbox_refuses_bad_requests_by_field(sandbox: Sandbox) -> None:
    pol = bytes(216)
    with pytest.raises(SandboxError, match="start"):
        sandbox.run(SandboxRequest(start=(3, 5, 0, 0, 2, 5, 0, 0), expert_policy=pol, learner_actions=("noop",)))
    with pytest.raises(SandboxError, match=r"learner.*y=7"):
        sandbox.run(SandboxRequest(start=(3, 5, 0, 0, 2, 7, 0, 0, 0), expert_policy=pol, learner_actions=()))
    with pytest.raises(SandboxError, match="expert_policy"):
        sandbox.run(SandboxRequest(start=(3, 5, 0, 0, 2, 5, 0, 0, 0), expert_policy=bytes(10), learner_actions=()))
    with pytest.raises(SandboxError, match=r"learner_actions\[1\]"):
        sandbox.run(
            SandboxRequest(start=(3, 5, 0, 0, 2, 5, 0, 0, 0), expert_policy=pol, learner_actions=("noop", "fly"))
        )


def test_same_seed_and_commands_give_the_same_physics_bit_for_bit(world: SimWorld) -> None:
    from sim_host.bare import canned

    def episode(w: SimWorld) -> tuple[object, ...]:
        w.reset(3)
        for k in range(120):
            v, yaw_rate, arm, grip = canned(k, w.control_dt)
            w.command("expert", v, yaw_rate, arm, grip)
            w.command("learner", v, -yaw_rate, arm, grip)
            w.step()
        return (w.robot_state("expert", 0, 0), w.robot_state("learner", 0, 0), w.debris_infos())

    first = episode(world)
    assert first == episode(world), "a reset of a used world"
    fresh = SimWorld([RobotSpec("expert", 3), RobotSpec("learner", 2)])
    try:
        assert first == episode(fresh), "a fresh world in the same process"
    finally:
        fresh.close()
    assert first[0].y != LAY.start_pose(3, 6)[1], "the robots did move"  # type: ignore[attr-defined]
