"""The PyBullet world: building it, driving the robots, grasps, debris and contacts.

:class:`SimWorld` owns one PyBullet client of its own (DIRECT by default,
GUI on request; no module-level client) and everything in it. It knows
nothing of Zenoh: the simulator process (:mod:`sim_host.__main__`), the bare
benchmark (:mod:`sim_host.bare`) and the sandbox worker
(:mod:`sim_host.sandbox`) all drive the same class.

Robots are loaded from ``robot_planar.urdf``: the robot of ``robot.urdf`` on
a planar joint chain (prismatic X, prismatic Y, yaw) from a fixed anchor at
the world origin, so a robot's pose *is* three joint positions. The
differential drive is realised by velocity motors on that chain (max force
:data:`sim_host.layout.BASE_MAX_FORCE`): each control period the commanded
forward speed ``v`` is resolved along the heading at the middle of the period
(the chord of the arc the robot drives; 0.4 mm off the arc at 0.3 m/s and
1 rad/s) and the yaw rate ``w`` goes to the yaw joint. The base never touches
the floor and cannot tip; it collides with walls, stations, balls and the
other robot.

One control period is :meth:`SimWorld.step`: ``control_dt / physics_dt``
physics steps, reading robot-robot contact points for the one pair of active
robots after each step. After the steps come the grasp rules, the debris
bookkeeping and the fault timers (docs/interfaces.md, :mod:`sim_host.faults`).
Inactive (parked) robots and debris at rest sleep (Bullet deactivation), so
they cost almost nothing.

Debris ``where``: ``held`` while attached; otherwise by position - inside a
bin's footprint it is that bin (also while falling into it); a ball whose
centre is within 3 cm of the floor outside the bins is ``floor``; anything
else (on the table, in the air above it) is ``table``. A ``sorted`` event is
given once, when the ball is inside the bin below its rim; a ``floor`` event
once, when it reaches the floor.

Collision groups: static bodies, robot bodies and arms, grippers (wrist and
fingers) and balls. Grippers never collide with balls (a grasp is a fixed
constraint, not finger friction) and a held ball collides with no robot.

Why one module, over 600 lines: :class:`SimWorld` is one PyBullet client and the state that only
makes sense against it - body and constraint ids, the active robot pair, grasps, the debris
bookkeeping, the fault timers - read and written by nearly every method, on one thread. Split
across modules, that state would travel as a shared handle between them. What stands on its
own is elsewhere already: the geometry (:mod:`sim_host.layout`), the fault model
(:mod:`sim_host.faults`), the arm's kinematics (:mod:`sim_host.kinematics`) and the URDFs
(:mod:`sim_host.urdfgen`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from protocols.errors import UsageError
from protocols.keys import robot_kind
from protocols.messages import DebrisInfo, Event, RobotState
from protocols.task import ARM_JOINTS

from . import layout as L
from .faults import FaultModel, contact_class, worst_class
from .urdfgen import arena_path, asset_path

G_STATIC, G_ROBOT, G_GRIPPER, G_BALL, G_FLOOR = 1, 2, 4, 8, 16
MASK_STATIC = G_ROBOT | G_GRIPPER | G_BALL
MASK_FLOOR = G_BALL
MASK_ROBOT = G_STATIC | G_ROBOT | G_GRIPPER | G_BALL
MASK_GRIPPER = G_STATIC | G_ROBOT | G_GRIPPER
MASK_BALL_FREE = G_STATIC | G_FLOOR | G_ROBOT | G_BALL
MASK_BALL_HELD = G_STATIC | G_FLOOR | G_BALL

GRASP_CLOSE = 0.3
"""A grasp can happen when the measured opening falls below this."""
GRASP_OPEN = 0.5
"""A held ball is released when the measured opening rises above this."""
GRASP_TOLERANCE = 0.04
"""Ball centre to gripper_center distance for a grasp (m)."""
FLOOR_Z = L.BALL_RADIUS + 0.03
CONTACT_GAP_S = 0.25
"""A contact ends after this long without contact points (debounce)."""
GRASP_FORCE = 40.0

Pose = tuple[float, float, float]


class WorldError(UsageError, ValueError):
    """A request the world cannot carry out (unknown robot, too many debris...)."""


@dataclass(frozen=True, slots=True)
class RobotSpec:
    """A robot of the world and its working lane."""

    name: str
    lane: int


@dataclass(frozen=True, slots=True)
class Start:
    """Where a robot starts after a reset (``active=False``: parked outside the walls)."""

    name: str
    lane: int
    row: int
    active: bool = True


@dataclass
class _Robot:
    spec: RobotSpec
    body: int
    planar: list[int]
    arm: list[int]
    fingers: list[int]
    gc: int
    base_links: frozenset[int]
    measured: list[int]
    active: bool = True
    v: float = 0.0
    w: float = 0.0
    arm_target: list[float] = field(default_factory=lambda: list(L.REST_POSE))
    grip_target: float = 1.0
    applied_arm: list[float] = field(default_factory=list)
    applied_grip: float = -1.0
    applied_base: tuple[float, float, float] = (float("nan"), 0.0, 0.0)
    slide: tuple[float, float] | None = None
    held: int = -1
    constraint: int = -1
    jam_until: float = 0.0
    locked: bool = False
    # measured at the end of the last step
    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0
    mv: float = 0.0
    mw: float = 0.0
    q: list[float] = field(default_factory=list)
    opening: float = 1.0


@dataclass
class _Debris:
    id: int
    colour: str
    body: int
    where: str = "table"
    holder: str = ""
    reported: bool = False
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)


def wrap_angle(a: float) -> float:
    """``a`` in [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


class SimWorld:
    """The simulated world of one process (see the module docstring).

    ``robots`` are loaded in this order (body ids and therefore the physics
    are the same for the same sequence of calls).
    """

    def __init__(
        self,
        robots: Sequence[RobotSpec],
        *,
        physics_dt: float = 1.0 / 240.0,
        control_dt: float = 0.1,
        gui: bool = False,
        layout: L.Layout = L.DEFAULT_LAYOUT,
        faults: FaultModel | None = None,
        solver_iterations: int = 20,
    ) -> None:
        if not robots:
            raise WorldError("a world needs at least one robot")
        names = [r.name for r in robots]
        if len(set(names)) != len(names):
            raise WorldError(f"robot names must be unique, got {names}")
        w = len(layout.grid.lane_x)
        bad = [r for r in robots if not 1 <= r.lane <= w]
        if bad:
            raise WorldError(f"robot {bad[0].name!r} is in lane {bad[0].lane}; the world has lanes 1..{w}")
        try:
            n = L.substeps(control_dt, physics_dt)
        except ValueError as e:
            raise WorldError(str(e)) from None
        self.specs = tuple(robots)
        self.physics_dt = physics_dt
        self.control_dt = control_dt
        self.substeps = n
        self.layout = layout
        self.faults = faults or FaultModel()
        self.solver_iterations = solver_iterations
        self.gui = gui
        self.cid = p.connect(p.GUI if gui else p.DIRECT)
        if self.cid < 0:
            raise RuntimeError("cannot connect to PyBullet")
        self.robots: dict[str, _Robot] = {}
        self.debris: list[_Debris] = []
        self.sim_time = 0.0
        self._steps = 0
        self.seed = 0
        self._rng = np.random.default_rng(0)
        self._pairs: list[tuple[_Robot, _Robot]] = []
        """Every pair of active robots (one for today's two): their contacts are read each substep."""
        self._contact_since: list[float] = []
        self._contact_last: list[float] = []
        self._events: list[Event] = []
        self._slots = layout.debris_slots()
        self._island_slots = [layout.debris_slots(i) for i in range(layout.n_islands)]
        self._active = {s.name: True for s in self.specs}
        self._build()
        self._place([Start(s.name, s.lane, layout.params.start_row) for s in self.specs])

    # ------------------------------------------------------------ building

    def _build(self) -> None:
        """Empty the physics world and load the static world and the robots (same order every time)."""
        cid = self.cid
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.physics_dt,
            numSolverIterations=self.solver_iterations,
            deterministicOverlappingPairs=1,
            physicsClientId=cid,
        )
        if self.gui:
            p.configureDebugVisualizer(p.COV_ENABLE_GUI, 0, physicsClientId=cid)
        floor = p.loadURDF(str(asset_path("floor.urdf")), useFixedBase=True, physicsClientId=cid)
        p.setCollisionFilterGroupMask(floor, -1, G_FLOOR, MASK_FLOOR, physicsClientId=cid)
        arena = p.loadURDF(str(arena_path(self.layout)), useFixedBase=True, physicsClientId=cid)
        self.floor = floor
        self.static_bodies = [arena]
        self.bins: dict[str, int] = {}
        for i in range(self.layout.n_islands):  # today's world: one island, loaded as it always was
            tx, ty = self.layout.table_xy_of(i)
            table = p.loadURDF(str(asset_path("table.urdf")), [tx, ty, 0], useFixedBase=True, physicsClientId=cid)
            self.static_bodies.append(table)
            for colour in ("red", "green"):
                bx, by = self.layout.bin_xy(colour, i)
                b = p.loadURDF(str(asset_path("bin.urdf")), [bx, by, 0], useFixedBase=True, physicsClientId=cid)
                p.changeVisualShape(b, -1, rgbaColor=L.COLOURS_RGBA[colour], physicsClientId=cid)
                self.bins[f"{colour}{L.Layout.island_suffix(i)}"] = b
                self.static_bodies.append(b)
        for b in self.static_bodies:
            p.setCollisionFilterGroupMask(b, -1, G_STATIC, MASK_STATIC, physicsClientId=cid)
        for b in (floor, *self.static_bodies):
            p.changeDynamics(b, -1, lateralFriction=0.8, restitution=0.0, physicsClientId=cid)
        self.robots = {spec.name: self._load_robot(spec) for spec in self.specs}
        self.debris = []
        self._ball_urdf = str(asset_path("ball.urdf"))

    def _load_robot(self, spec: RobotSpec) -> _Robot:
        cid = self.cid
        body = p.loadURDF(
            str(asset_path("robot_planar.urdf")),
            [0.0, 0.0, 0.0],
            useFixedBase=True,
            flags=p.URDF_USE_INERTIA_FROM_FILE,
            physicsClientId=cid,
        )
        joints: dict[str, int] = {}
        links: dict[str, int] = {}
        for j in range(p.getNumJoints(body, physicsClientId=cid)):
            info = p.getJointInfo(body, j, physicsClientId=cid)
            joints[info[1].decode()] = j
            links[info[12].decode()] = j
        planar = [joints[n] for n in L.PLANAR_JOINTS]
        arm = [joints[n] for n in ARM_JOINTS]
        fingers = [joints[n] for n in L.FINGER_JOINTS]
        gripper_links = {links[n] for n in L.GRIPPER_LINKS}
        for j in range(-1, p.getNumJoints(body, physicsClientId=cid)):
            if j in gripper_links:
                p.setCollisionFilterGroupMask(body, j, G_GRIPPER, MASK_GRIPPER, physicsClientId=cid)
            else:
                p.setCollisionFilterGroupMask(body, j, G_ROBOT, MASK_ROBOT, physicsClientId=cid)
        rgba = L.ROBOT_RGBA.get(spec.name) or L.ROBOT_RGBA.get(robot_kind(spec.name) or "", L.DEFAULT_ROBOT_RGBA)
        p.changeVisualShape(body, links[L.BASE_LINK], rgbaColor=rgba, physicsClientId=cid)
        p.changeVisualShape(body, links["arm_shoulder_pan_link"], rgbaColor=rgba, physicsClientId=cid)
        return _Robot(
            spec=spec,
            body=body,
            planar=planar,
            arm=arm,
            fingers=fingers,
            gc=links[L.GRIPPER_CENTER],
            base_links=frozenset({links[L.BASE_LINK], -1, *planar}),
            measured=planar + arm + fingers,
        )

    def _place(self, starts: Sequence[Start]) -> None:
        """Put robots at their starts (arm closed, gripper open); park the others."""
        by_name = {s.name: s for s in starts}
        parked = 0
        for spec in self.specs:
            r = self.robots[spec.name]
            st = by_name.get(spec.name)
            r.active = st is not None and st.active
            self._active[spec.name] = r.active
            if st is not None and st.active:
                pose = self.layout.start_pose(st.lane, st.row)
            else:
                pose = self.layout.park_pose(parked)
                parked += 1
            self.teleport(spec.name, pose, L.REST_POSE, 1.0)
            p.changeDynamics(
                r.body,
                -1,
                activationState=(
                    p.ACTIVATION_STATE_DISABLE_SLEEPING if r.active else p.ACTIVATION_STATE_ENABLE_SLEEPING
                ),
                physicsClientId=self.cid,
            )
        act = [r for r in self.robots.values() if r.active]
        self._pairs = [(act[i], act[k]) for i in range(len(act)) for k in range(i + 1, len(act))]
        self._contact_since = [-1.0] * len(self._pairs)
        self._contact_last = [-1.0] * len(self._pairs)

    def teleport(self, name: str, pose: Pose, arm: Sequence[float], opening: float) -> None:
        """Put a robot at ``pose`` (x, y, yaw) with its arm at ``arm`` and the gripper at ``opening``,
        at rest, its motors holding there (resets and the sandbox; never during a run)."""
        r = self.robot(name)
        cid = self.cid
        for j, v in zip(r.planar, pose, strict=True):
            p.resetJointState(r.body, j, v, 0.0, physicsClientId=cid)
        for j, v in zip(r.arm, arm, strict=True):
            p.resetJointState(r.body, j, v, 0.0, physicsClientId=cid)
        f = opening * L.FINGER_TRAVEL
        for j in r.fingers:
            p.resetJointState(r.body, j, f, 0.0, physicsClientId=cid)
        r.v = r.w = 0.0
        r.arm_target = list(arm)
        r.grip_target = opening
        r.applied_arm = []
        r.applied_grip = -1.0
        r.applied_base = (float("nan"), 0.0, 0.0)
        r.slide = None
        self._apply_motors(r)
        self._measure(r)

    # ------------------------------------------------------------ reset

    def reset(self, seed: int, n_debris: int = L.MAX_DEBRIS, starts: Sequence[Start] | None = None) -> None:
        """Rebuild the world and place robots and debris by ``seed``.

        Rebuilding (rather than moving bodies back) means the same seed and the
        same commands always give the same physics. Debris ids 0..n-1 take
        the first ``n_debris`` slots of a seeded shuffle of the table's slots,
        colours alternating red, green, ... (the odd one red).
        """
        if not 0 <= n_debris <= len(self._slots) * self.layout.n_islands:
            raise WorldError(f"n_debris={n_debris}: the tables hold 0..{len(self._slots) * self.layout.n_islands}")
        if starts is None or len(starts) == 0:
            starts = [Start(s.name, s.lane, self.layout.params.start_row) for s in self.specs]
        seen = set()
        for s in starts:
            if s.name not in self.robots:
                raise WorldError(f"reset: unknown robot {s.name!r}; robots are {sorted(self.robots)}")
            if s.name in seen:
                raise WorldError(f"reset: robot {s.name!r} is listed twice")
            seen.add(s.name)
            self.layout.grid.center(s.lane, s.row)  # range check
        self._build()
        self._place(starts)
        self.seed = seed
        self._rng = np.random.default_rng([seed, 0xFA017])
        tables = self.active_islands()
        if n_debris > len(self._slots) * len(tables):
            raise WorldError(f"n_debris={n_debris}: the active robots' tables hold 0..{len(self._slots) * len(tables)}")
        order = np.random.default_rng(seed).permutation(len(self._slots))
        for i in range(n_debris):  # dealt round the tables: debris i to table i mod k, its (i div k)-th slot
            island, k = tables[i % len(tables)], i // len(tables)
            self.add_debris("red" if k % 2 == 0 else "green", self._island_slots[island][int(order[k])])
        self.sim_time = 0.0
        self._steps = 0
        self._events = []

    def active_islands(self) -> list[int]:
        """The islands an active robot reaches, in island order (where a reset deals the debris:
        today's one table; the expert's alone in a team's expert phase; every table of the team)."""
        reached = {i for r in self.robots.values() if r.active for i in self.layout.islands_of(r.spec.lane)}
        return sorted(reached) or [0]

    def add_debris(self, colour: str, pos: Sequence[float]) -> int:
        """Add a ball of ``colour`` at ``pos``; returns its id."""
        cid = self.cid
        body = p.loadURDF(self._ball_urdf, list(pos), flags=p.URDF_ENABLE_SLEEPING, physicsClientId=cid)
        p.changeVisualShape(body, -1, rgbaColor=L.COLOURS_RGBA[colour], physicsClientId=cid)
        p.setCollisionFilterGroupMask(body, -1, G_BALL, MASK_BALL_FREE, physicsClientId=cid)
        p.changeDynamics(
            body,
            -1,
            lateralFriction=0.8,
            rollingFriction=0.002,
            spinningFriction=0.002,
            restitution=0.0,
            physicsClientId=cid,
        )
        d = _Debris(id=len(self.debris), colour=colour, body=body, pos=(pos[0], pos[1], pos[2]))
        d.where = self._region(d.pos)
        self.debris.append(d)
        return d.id

    def remove_debris(self) -> None:
        """Remove every ball (the sandbox rebuilds the table per episode)."""
        for r in self.robots.values():
            if r.held >= 0:
                self._release(r, "silent")
        for d in self.debris:
            p.removeBody(d.body, physicsClientId=self.cid)
        self.debris = []

    # ------------------------------------------------------------ commands

    def robot(self, name: str) -> _Robot:
        try:
            return self.robots[name]
        except KeyError:
            raise WorldError(f"unknown robot {name!r}; robots are {sorted(self.robots)}") from None

    def command(
        self,
        name: str,
        v: float,
        w: float,
        arm: Sequence[float] = (),
        gripper: float = -1.0,
        hold: bool = False,
    ) -> None:
        """Set a robot's base velocity, arm targets (empty: keep) and gripper opening (-1: keep).

        Ignored for a parked or locked robot; arm and gripper are ignored while jammed.
        """
        r = self.robot(name)
        r.slide = None
        if hold or r.locked or not r.active:
            self.hold(name)
            return
        if arm and len(arm) != len(r.arm):
            raise WorldError(f"{name}: arm needs {len(r.arm)} joint targets, got {len(arm)}")
        r.v, r.w = float(v), float(w)
        if self.sim_time >= r.jam_until:
            if arm:
                r.arm_target = [min(max(float(a), lo), hi) for a, (lo, hi) in zip(arm, L.ARM_LIMITS, strict=True)]
            if gripper >= 0.0:
                r.grip_target = min(max(float(gripper), 0.0), 1.0)
        self._apply_motors(r)

    def hold(self, name: str) -> None:
        """Stop the base and freeze the arm where it is."""
        r = self.robot(name)
        r.v = r.w = 0.0
        r.slide = None
        if r.q:
            r.arm_target = list(r.q[3:7])
        self._apply_motors(r)

    def slide(self, name: str, vx: float, vy: float) -> None:
        """Move a robot's base at (vx, vy) m/s in the world frame without turning.

        A scripted shortcut for the sandbox's one-row gotos (the planar drive
        can do it; a differential drive would turn, drive and turn back).
        Cleared by the next :meth:`command` or :meth:`hold`.
        """
        r = self.robot(name)
        if r.locked or not r.active:
            return
        r.v = r.w = 0.0
        r.slide = (float(vx), float(vy))

    def _apply_motors(self, r: _Robot) -> None:
        cid = self.cid
        if r.arm_target != r.applied_arm:
            for j, target, force in zip(r.arm, r.arm_target, L.ARM_MAX_FORCE, strict=True):
                p.setJointMotorControl2(
                    r.body,
                    j,
                    p.POSITION_CONTROL,
                    targetPosition=target,
                    force=force,
                    maxVelocity=L.ARM_MAX_VELOCITY,
                    physicsClientId=cid,
                )
            r.applied_arm = list(r.arm_target)
        if r.grip_target != r.applied_grip:
            f = r.grip_target * L.FINGER_TRAVEL
            for j in r.fingers:
                p.setJointMotorControl2(
                    r.body,
                    j,
                    p.POSITION_CONTROL,
                    targetPosition=f,
                    force=L.FINGER_MAX_FORCE,
                    maxVelocity=L.FINGER_MAX_VELOCITY,
                    physicsClientId=cid,
                )
            r.applied_grip = r.grip_target

    def _drive(self, r: _Robot) -> None:
        """Base velocity motors for this control period (chord of the commanded arc)."""
        if r.slide is not None:
            want = (r.slide[0], r.slide[1], 0.0)
        else:
            heading = r.yaw + 0.5 * r.w * self.control_dt
            want = (r.v * math.cos(heading), r.v * math.sin(heading), r.w)
        if want == r.applied_base:
            return
        for j, vel, force in zip(r.planar, want, (L.BASE_MAX_FORCE, L.BASE_MAX_FORCE, L.BASE_MAX_TORQUE), strict=True):
            p.setJointMotorControl2(
                r.body, j, p.VELOCITY_CONTROL, targetVelocity=vel, force=force, physicsClientId=self.cid
            )
        r.applied_base = want

    # ------------------------------------------------------------ stepping

    def step(self) -> list[Event]:
        """One control period of physics; returns the events it produced."""
        cid = self.cid
        for r in self.robots.values():
            if r.active:
                if r.locked:
                    r.v = r.w = 0.0
                    r.slide = None
                self._drive(r)
        self._substeps(cid)
        self._steps += self.substeps
        self.sim_time = self._steps * self.physics_dt
        for r in self.robots.values():
            prev_opening = r.opening
            self._measure(r)
            if r.jam_until and self.sim_time >= r.jam_until:
                r.jam_until = 0.0
            if r.held >= 0 and r.opening > GRASP_OPEN:
                self._release(r, "release")
            elif r.held < 0 and r.active and r.opening < GRASP_CLOSE <= prev_opening:
                self._try_grasp(r)
        self._update_debris()
        events, self._events = self._events, []
        return events

    def _substeps(self, cid: int) -> None:
        """The physics steps of one control period; after each, the contacts of every pair of
        active robots (none for one robot, one pair for today's two)."""
        pairs = self._pairs
        step_sim = p.stepSimulation
        if not pairs:
            for _ in range(self.substeps):
                step_sim(physicsClientId=cid)
            return
        bodies = [(a.body, b.body) for a, b in pairs]
        contacts = p.getContactPoints
        dt = self.physics_dt
        since, last = self._contact_since, self._contact_last
        for k in range(self.substeps):
            step_sim(physicsClientId=cid)
            t = self.sim_time + (k + 1) * dt
            for j, (a, b) in enumerate(bodies):
                pts = contacts(a, b, physicsClientId=cid)
                if pts:
                    self._on_contact(j, pts, t)
                elif since[j] >= 0.0 and t - last[j] > CONTACT_GAP_S:
                    since[j] = -1.0

    def _measure(self, r: _Robot) -> None:
        states = p.getJointStates(r.body, r.measured, physicsClientId=self.cid)
        q = [s[0] for s in states]
        r.q = q
        r.x, r.y, r.yaw = q[0], q[1], wrap_angle(q[2])
        vx, vy, r.mw = states[0][1], states[1][1], states[2][1]
        r.mv = vx * math.cos(r.yaw) + vy * math.sin(r.yaw)
        r.opening = min(max((q[7] + q[8]) / (2 * L.FINGER_TRAVEL), 0.0), 1.0)

    # ------------------------------------------------------------ grasps

    def grasp_point(self, name: str) -> tuple[float, float, float]:
        """World position of a robot's ``gripper_center``."""
        r = self.robot(name)
        ls = p.getLinkState(r.body, r.gc, computeForwardKinematics=True, physicsClientId=self.cid)
        return (ls[4][0], ls[4][1], ls[4][2])

    def _try_grasp(self, r: _Robot) -> None:
        cid = self.cid
        ls = p.getLinkState(r.body, r.gc, computeForwardKinematics=True, physicsClientId=cid)
        gpos, gorn = ls[4], ls[5]
        best: _Debris | None = None
        best_d = GRASP_TOLERANCE
        for d in self.debris:
            if d.where != "table":
                continue
            dist = math.dist(d.pos, gpos)
            if dist <= best_d:
                best, best_d = d, dist
        if best is None:
            return
        self._attach(r, best, gpos, gorn)
        self._events.append(Event(kind="grasp", robots=(r.spec.name,), debris=best.id))

    def _attach(self, r: _Robot, d: _Debris, gpos: Sequence[float], gorn: Sequence[float]) -> None:
        """Fix ball ``d`` to the gripper where it is now (relative to gripper_center)."""
        cid = self.cid
        bpos, born = p.getBasePositionAndOrientation(d.body, physicsClientId=cid)
        inv_p, inv_o = p.invertTransform(gpos, gorn)
        rel_p, rel_o = p.multiplyTransforms(inv_p, inv_o, bpos, born)
        p.changeDynamics(d.body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP, physicsClientId=cid)
        r.constraint = p.createConstraint(
            r.body,
            r.gc,
            d.body,
            -1,
            p.JOINT_FIXED,
            [0, 0, 0],
            rel_p,
            [0, 0, 0],
            parentFrameOrientation=rel_o,
            physicsClientId=cid,
        )
        p.changeConstraint(r.constraint, maxForce=GRASP_FORCE, physicsClientId=cid)
        p.setCollisionFilterGroupMask(d.body, -1, G_BALL, MASK_BALL_HELD, physicsClientId=cid)
        r.held = d.id
        d.where, d.holder, d.reported = "held", r.spec.name, False

    def give_ball(self, name: str, colour: str) -> int:
        """Put a new ball of ``colour`` in a robot's closed gripper (sandbox set-up); returns its id."""
        r = self.robot(name)
        if r.held >= 0:
            raise WorldError(f"{name} already holds debris {r.held}")
        ls = p.getLinkState(r.body, r.gc, computeForwardKinematics=True, physicsClientId=self.cid)
        i = self.add_debris(colour, ls[4])
        self._attach(r, self.debris[i], ls[4], ls[5])
        return i

    def _release(self, r: _Robot, kind: str) -> None:
        """Let go of the held ball (``kind``: ``release``, a fault's ``dropped``, or ``silent``)."""
        if r.held < 0:
            return
        d = self.debris[r.held]
        cid = self.cid
        if r.constraint >= 0:
            p.removeConstraint(r.constraint, physicsClientId=cid)
        p.setCollisionFilterGroupMask(d.body, -1, G_BALL, MASK_BALL_FREE, physicsClientId=cid)
        p.changeDynamics(d.body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP, physicsClientId=cid)
        r.constraint = -1
        r.held = -1
        d.holder = ""
        d.where = self._region(d.pos)
        if kind == "release":
            self._events.append(Event(kind="release", robots=(r.spec.name,), debris=d.id))
        elif kind == "dropped":
            self._events.append(Event(kind="fault", robots=(r.spec.name,), debris=d.id, detail="dropped"))

    # ------------------------------------------------------------ debris

    def _region(self, pos: Sequence[float]) -> str:
        x, y, z = pos[0], pos[1], pos[2]
        for i in range(self.layout.n_islands):  # every island's bins are the colour's bin
            for colour in ("red", "green"):
                bx, by = self.layout.bin_xy(colour, i)
                if abs(x - bx) < L.BIN_HALF[0] - L.BIN_WALL and abs(y - by) < L.BIN_HALF[1] - L.BIN_WALL:
                    return f"{colour}_bin"
        if z < FLOOR_Z:
            return "floor"
        return "table"

    def _update_debris(self) -> None:
        cid = self.cid
        get = p.getBasePositionAndOrientation
        for d in self.debris:
            pos = get(d.body, physicsClientId=cid)[0]
            d.pos = pos
            if d.where == "held":
                continue
            d.where = self._region(pos)
            if d.reported:
                continue
            if d.where.endswith("_bin") and pos[2] < L.BIN_RIM:
                colour = d.where[: -len("_bin")]
                d.reported = True
                self._events.append(Event(kind="sorted", debris=d.id, bin=colour, correct=colour == d.colour))
            elif d.where == "floor":
                d.reported = True
                self._events.append(Event(kind="floor", debris=d.id))

    def table_empty(self) -> bool:
        return not any(d.where == "table" for d in self.debris)

    # ------------------------------------------------------------ contacts and faults

    def _on_contact(self, j: int, pts: Sequence[Sequence[object]], t_now: float) -> None:
        """A contact of pair ``j`` (debounced per pair): its event, and the fault model's consequence."""
        self._contact_last[j] = t_now
        if self._contact_since[j] >= 0.0:
            return
        pair = self._pairs[j]
        a, b = pair
        classes = {contact_class(pt[3] not in a.base_links, pt[4] not in b.base_links) for pt in pts}
        self._contact_since[j] = t_now
        kind = worst_class(classes)
        names = (a.spec.name, b.spec.name)
        self._events.append(Event(kind="contact", robots=names, detail=kind))
        decision = self.faults.decide(kind, self._rng)
        if decision.drop_held:
            for r in pair:
                self._release(r, "dropped")
        if decision.jam_s > 0.0:
            for r in pair:
                r.jam_until = max(r.jam_until, t_now + decision.jam_s)
                self._freeze_arm(r)
            self._events.append(Event(kind="fault", robots=names, detail=f"jammed {decision.jam_s:g} s ({kind})"))
        if decision.lock:
            for r in pair:
                r.locked = True
                r.v = r.w = 0.0
                self._drive(r)
                self._freeze_arm(r)
            self._events.append(Event(kind="fault", robots=names, detail=f"locked ({kind})"))
            self._events.append(Event(kind="trial_end", robots=names, detail=f"hard lock after {kind} contact"))

    def _freeze_arm(self, r: _Robot) -> None:
        states = p.getJointStates(r.body, r.arm, physicsClientId=self.cid)
        r.arm_target = [s[0] for s in states]
        self._apply_motors(r)

    @property
    def in_contact(self) -> bool:
        return any(t >= 0.0 for t in self._contact_since)

    def contact_now(self) -> bool:
        """Whether two active robots touch right now (contact points after the last step)."""
        return any(bool(p.getContactPoints(a.body, b.body, physicsClientId=self.cid)) for a, b in self._pairs)

    # ------------------------------------------------------------ messages

    def robot_state(self, name: str, tick: int, episode: int) -> RobotState:
        r = self.robot(name)
        fault = "locked" if r.locked else ("jammed" if r.jam_until > self.sim_time else "")
        return RobotState(
            tick=tick,
            sim_time=self.sim_time,
            name=name,
            x=r.x,
            y=r.y,
            yaw=r.yaw,
            v=r.mv,
            w=r.mw,
            joints=tuple(r.q[3:7]),
            gripper=r.opening,
            held=r.held,
            fault=fault,
            fault_until=r.jam_until if fault == "jammed" else 0.0,
            episode=episode,
            active=r.active,
        )

    def debris_infos(self) -> tuple[DebrisInfo, ...]:
        return tuple(
            DebrisInfo(id=d.id, colour=d.colour, x=d.pos[0], y=d.pos[1], z=d.pos[2], where=d.where, holder=d.holder)
            for d in self.debris
        )

    def debris_signature(self) -> tuple[tuple[int, int, int, int, str], ...]:
        """What counts as a change of World: where each ball is, and the positions of free
        balls to the millimetre. A held ball moves with its holder's gripper (its position
        is refreshed by the periodic World), so carrying does not republish World every tick."""
        return tuple(
            (d.id, 0, 0, 0, "held")
            if d.where == "held"
            else (d.id, round(d.pos[0] * 1000), round(d.pos[1] * 1000), round(d.pos[2] * 1000), d.where)
            for d in self.debris
        )

    # ------------------------------------------------------------ end

    def close(self) -> None:
        if self.cid >= 0:
            try:
                p.disconnect(physicsClientId=self.cid)
            except p.error:
                pass
            self.cid = -1

    def __enter__(self) -> SimWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
