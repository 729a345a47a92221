"""Each MDP action as a motion: a small state machine stepped once per tick.

A skill is made once per action (that is where planning and IK happen) and
then stepped each tick with an :class:`Obs`; every step returns a
:class:`Cmd` and a status, ``running`` until it ends ``succeeded`` or
``failed`` (always within its sim-time limit). Skills never talk to the
network: :mod:`robots.brain` feeds them and :mod:`robots.controller` wires
the brain to Zenoh.

Semantics follow the MDP (protocols.task.transitions): a goto moves one row
toward its station and does nothing with the arm extended; extend / close set
the arm; pickup needs the pickup row, an extended arm, an empty hand and a
ball on the table; drop needs an extended arm and a held ball; noop waits.
An action whose precondition fails ends ``failed`` at once, without motion.

A drop at a bin station row opens the gripper where the arm is (above the
bin). A drop anywhere else *discards* the ball, as the MDP says (the debris
leaves the task): the arm first swings to a discard pose over the floor
beside the robot's own lane, on the side away from the station islands, so
the ball lands on the floor clear of the table, the islands and the lanes. A
base facing the islands (the pickup row) turns in place to face along its
lane for it and back after it (:class:`Discard`).

Why one module, over 600 lines: it is the list of the MDP's actions as motions, one small class
and factory each, over the shared :class:`Obs`, :class:`Cmd`, :class:`SkillConfig` and
:class:`RobotContext`, with :func:`make_skill` the one dispatch. The preconditions above are
stated once for all of them; a module per action would scatter them. Planning, pursuit and IK,
which the skills call, are modules of their own (:mod:`robots.base_planner`,
:mod:`robots.pursuit`, :mod:`robots.arm`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from protocols import task
from protocols.messages import DebrisInfo, WorldInfo

from .arm import ArmModel, IkResult, JointTrajectory
from .base_planner import PlanResult
from .geometry import wrap_angle
from .pursuit import AlignConfig, Aligner, PurePursuit, PursuitConfig

Pose = tuple[float, float, float]
Planner = Callable[[Pose, Pose], PlanResult]

RUNNING, SUCCEEDED, FAILED = "running", "succeeded", "failed"

REST_POSE = (0.0, -0.3, 2.5, 1.2)
"""Fallback 'closed' arm (folded over the base) when the episode's first state
does not show the simulator's own rest pose."""
EXTENDED_POSE = (0.0, 0.9, 1.1, 1.1)
"""An extended arm pointing forward, for an extend away from any station."""


@dataclass(frozen=True, slots=True)
class Obs:
    """What a skill sees at one tick: sim time, the pose estimate and the robot's own state."""

    tick: int
    t: float
    pose: Pose
    joints: tuple[float, ...]
    gripper: float
    held: int
    fault: str
    debris: tuple[DebrisInfo, ...]


@dataclass(frozen=True, slots=True)
class Cmd:
    """One tick's command (fields of protocols.messages.RobotCmd)."""

    v: float = 0.0
    w: float = 0.0
    arm: tuple[float, ...] = ()
    gripper: float = -1.0
    hold: bool = False


HOLD = Cmd(hold=True)
STOP = Cmd()


@dataclass(frozen=True, slots=True)
class SkillConfig:
    """Speeds, heights and time limits of the skills (sim seconds, metres, rad/s)."""

    joint_speed: float = 1.2
    joint_tolerance: float = 0.06
    hover: float = 0.06
    """Pre-grasp height of gripper_center above the ball's centre."""
    drop_height: float = 0.10
    """gripper_center above the bin rim when dropping."""
    bin_side: float = 0.06
    """Drop over the robot's own half of the bin, this far from its centre line (m), so two robots
    dropping into the shared bin at once do not reach into each other's arms."""
    goto_limit: float = 30.0
    arm_limit: float = 6.0
    pickup_limit: float = 14.0
    drop_limit: float = 4.0
    grasp_wait: float = 1.5
    release_wait: float = 2.0
    drop_settle: float = 0.3
    discard_height: float = 0.44
    """gripper_center above the floor when discarding (near the shoulder's height: the arm's longest
    reach)."""
    discard_gap: float = 0.10
    """A discarded ball's centre lands at least robot radius + this from the lane's centre line (m)."""
    discard_reach: float = 0.20
    """Widest gap tried (m): the discard point is the farthest from the lane the arm reaches, in 1 cm
    steps down to ``discard_gap``."""
    discard_spacing: float = 0.08
    """Centre distance kept from every ball already on the floor (m), so that a discarded ball
    never lands on another and rolls off it."""
    discard_turn: float = 0.35
    """A robot heading more than this (rad) off its lane first turns in place to face along the lane
    (at a station row it faces the islands, and the pan joint cannot point the arm behind it)."""
    noop_s: float = 0.5
    retry_s: float = 1.0
    """Wait before deciding again after an action failed at once (a precondition)."""
    max_replans: int = 4
    max_cross_track: float = 0.15
    stall_s: float = 3.0
    """Replan when the remaining distance has not shrunk by ``progress_eps`` for this long."""
    progress_eps: float = 0.02
    pursuit: PursuitConfig = field(default_factory=PursuitConfig)
    align: AlignConfig = field(default_factory=AlignConfig)


@dataclass
class RobotContext:
    """What every skill of one robot needs: its lane, the map's planner, its arm model."""

    name: str
    lane: int
    info: WorldInfo
    grid: task.Grid
    params: task.TaskParams
    arm: ArmModel
    planner: Planner
    config: SkillConfig = field(default_factory=SkillConfig)
    rest_pose: tuple[float, ...] = REST_POSE
    chosen_ball: int = -1
    """The ball the last extend at the table aimed at (pickup takes it if it is still there)."""

    def station_xy(self, row: int) -> tuple[float, float]:
        """The station of ``row`` on the robot's home island (its bins are always there)."""
        return (self.grid.home_island(self.lane), self.grid.row_y0 + (row - 1) * self.grid.row_spacing)

    def island_for(self, row: int, debris: Sequence[DebrisInfo]) -> float:
        """X of the island a robot at station ``row`` faces: its home island, but at the pickup
        row of a lane between two islands (a team's middle robot) the first island it reaches whose
        table still holds debris - so it picks from both tables it shares and drops at home."""
        reach = self.grid.islands_of(self.lane)
        if len(reach) < 2 or row != self.params.pickup_row:
            return self.grid.home_island(self.lane)
        for x in reach:
            if any(d.where == "table" and abs(d.x - x) <= task.TABLE_HALF[0] + 0.05 for d in debris):
                return x
        return reach[0]


class Skill:
    """Base of every skill: ``step`` returns (command, status)."""

    action: str = ""

    def __init__(self, ctx: RobotContext, obs: Obs) -> None:
        self.ctx = ctx
        self.t0 = obs.t
        self.detail = ""
        self.replans = 0

    def step(self, obs: Obs) -> tuple[Cmd, str]:
        raise NotImplementedError

    def _fail(self, why: str) -> tuple[Cmd, str]:
        self.detail = why
        return (STOP, FAILED)


class Failed(Skill):
    """An action whose MDP precondition does not hold: ends failed at once."""

    def __init__(self, ctx: RobotContext, obs: Obs, action: str, why: str) -> None:
        super().__init__(ctx, obs)
        self.action = action
        self.detail = why

    def step(self, obs: Obs) -> tuple[Cmd, str]:
        return (STOP, FAILED)


class Noop(Skill):
    action = "noop"

    def step(self, obs: Obs) -> tuple[Cmd, str]:
        if obs.t - self.t0 >= self.ctx.config.noop_s:
            return (STOP, SUCCEEDED)
        return (STOP, RUNNING)


# ---------------------------------------------------------------- base


class Goto(Skill):
    """One row toward the action's station: OMPL plan, pure pursuit, fine alignment.

    Replans when the cross-track error exceeds ``max_cross_track`` or the
    remaining distance stalls for ``stall_s``; fails after ``max_replans``
    replans or ``goto_limit`` seconds. A goto that reaches its station ends
    with the fine alignment (rotate to face the station, creep onto the
    approach pose); one that stops short of it ends at the row's centre.
    """

    def __init__(self, ctx: RobotContext, obs: Obs, action: int) -> None:
        super().__init__(ctx, obs)
        self.action = task.ACTIONS[action]
        station = ctx.params.station_row(action)
        y = obs.pose[1]
        row = ctx.grid.row_of(y)
        self.station = station
        target = row if row == station else row + (1 if station > row else -1)
        gx, gy = ctx.grid.center(ctx.lane, target)
        at_station = target == station
        if at_station:
            heading = ctx.grid.facing_station(ctx.lane, ctx.island_for(station, obs.debris))
        else:
            heading = math.pi / 2 if gy > y else -math.pi / 2
        self.goal: Pose = (gx, gy, heading)
        self.align_at_end = at_station
        self.phase = "plan"
        self.pursuit: PurePursuit | None = None
        self.aligner = Aligner(self.goal, ctx.config.align)
        self._best = math.inf
        self._best_t = obs.t
        self.plan_s = 0.0
        if task.arm_state(obs.joints) == task.ARM_EXTENDED:
            self.phase = "refused"
            self.detail = "arm extended: a goto does nothing (MDP)"
        elif row == station:
            self.phase = "align"
            self.detail = "already at the station row"

    def _plan(self, obs: Obs) -> bool:
        res = self.ctx.planner(obs.pose, self.goal)
        self.plan_s += res.plan_s
        if not res.ok:
            self.detail = f"plan failed: {res.status} {res.detail}"
            return False
        self.pursuit = PurePursuit(res.path, self.ctx.config.pursuit)
        self._best = math.inf
        self._best_t = obs.t
        return True

    def _follow(self, obs: Obs) -> tuple[Cmd, str] | None:
        """Pure pursuit along the plan; a replan when it strays or stalls; None once at the end
        and aligning (the phase is then ``align``)."""
        c = self.ctx.config
        assert self.pursuit is not None
        ps = self.pursuit.step(*obs.pose)
        if ps.done:
            if not self.align_at_end:
                return (STOP, SUCCEEDED)
            self.phase = "align"
            return None
        if ps.remaining < self._best - c.progress_eps:
            self._best, self._best_t = ps.remaining, obs.t
        why = ""
        if ps.cross_track > c.max_cross_track:
            why = f"cross-track error {ps.cross_track:.2f} m"
        elif obs.t - self._best_t > c.stall_s:
            why = f"no progress for {c.stall_s:g} s"
        if why:
            self.replans += 1
            self.detail = f"replan: {why}"
            if self.replans > c.max_replans:
                return self._fail(f"gave up after {c.max_replans} replans ({why})")
            self.phase = "plan"
            return (STOP, RUNNING)
        return (Cmd(v=ps.v, w=ps.w), RUNNING)

    def step(self, obs: Obs) -> tuple[Cmd, str]:
        c = self.ctx.config
        if self.phase == "refused":
            return (STOP, FAILED)
        if obs.t - self.t0 > c.goto_limit:
            return self._fail(f"time limit {c.goto_limit:g} s ({self.phase})")
        x, y, yaw = obs.pose
        if self.phase == "plan":
            if not self._plan(obs):
                self.replans += 1
                if self.replans > c.max_replans:
                    return (STOP, FAILED)
                return (STOP, RUNNING)
            self.phase = "follow"
        if self.phase == "follow":
            out = self._follow(obs)
            if out is not None:
                return out
        # fine alignment at the station
        v, w, done = self.aligner.step(x, y, yaw)
        if done:
            return (STOP, SUCCEEDED)
        return (Cmd(v=v, w=w), RUNNING)


# ---------------------------------------------------------------- arm


def to_robot_frame(pose: Pose, p: Sequence[float]) -> tuple[float, float, float]:
    """World point ``p`` (x, y, z) in the frame of a base at ``pose`` (z unchanged)."""
    x, y, yaw = pose
    dx, dy = float(p[0]) - x, float(p[1]) - y
    c, s = math.cos(yaw), math.sin(yaw)
    return (c * dx + s * dy, -s * dx + c * dy, float(p[2]))


def choose_ball(ctx: RobotContext, obs: Obs, prefer: int = -1) -> tuple[DebrisInfo, IkResult, IkResult] | None:
    """The nearest reachable ball on the table (by distance from the arm's pan axis):
    the ball, its pre-grasp IK and its grasp IK; ``prefer`` is tried first."""
    mount: tuple[float, ...] = (0.0, 0.0, 0.0)
    for r in ctx.info.robots:
        if r.name == ctx.name:
            mount = (*r.arm_mount, 0.0, 0.0, 0.0)
    mx, my = float(mount[0]), float(mount[1])
    on_table = [d for d in obs.debris if d.where == "table"]

    def dist(d: DebrisInfo) -> float:
        rx, ry, _ = to_robot_frame(obs.pose, (d.x, d.y, d.z))
        return math.hypot(rx - mx, ry - my)

    on_table.sort(key=lambda d: (d.id != prefer, dist(d), d.id))
    min_lift = task.ARM_EXTENDED_LIFT + 0.05
    hover = ctx.config.hover
    for d in on_table:
        grasp = ctx.arm.ik(to_robot_frame(obs.pose, (d.x, d.y, d.z)), min_lift=min_lift)
        if not grasp.ok:
            continue
        pre = ctx.arm.ik(to_robot_frame(obs.pose, (d.x, d.y, d.z + hover)), min_lift=min_lift, seeds=[grasp.q])
        if pre.ok:
            return (d, pre, grasp)
    return None


class ArmMove(Skill):
    """Joint-space interpolation to one target; ends when the joints are there."""

    def __init__(
        self,
        ctx: RobotContext,
        obs: Obs,
        action: str,
        target: Sequence[float],
        *,
        gripper: float = -1.0,
        want: int | None = None,
        detail: str = "",
    ) -> None:
        super().__init__(ctx, obs)
        self.action = action
        self.target = tuple(float(v) for v in target)
        self.gripper = gripper
        self.want = want
        self.detail = detail
        self.traj = JointTrajectory.between(obs.joints[:4], self.target, obs.t, ctx.config.joint_speed)

    def step(self, obs: Obs) -> tuple[Cmd, str]:
        c = self.ctx.config
        lead = obs.t + self.ctx.info.control_dt
        cmd = Cmd(arm=self.traj.at(lead), gripper=self.gripper)
        if self.traj.finished(obs.t) and _near(obs.joints, self.target, c.joint_tolerance):
            if self.want is not None and task.arm_state(obs.joints) != self.want:
                return self._fail(f"arm reached its target but reads {task.ARM[task.arm_state(obs.joints)]}")
            return (cmd, SUCCEEDED)
        if obs.t - self.t0 > self.traj.duration + c.arm_limit:
            return self._fail(f"arm did not reach its target within {self.traj.duration + c.arm_limit:.1f} s")
        return (cmd, RUNNING)


def _near(q: Sequence[float], target: Sequence[float], tol: float) -> bool:
    return len(q) >= len(target) and all(abs(float(a) - b) <= tol for a, b in zip(q, target, strict=False))


class AlignThen(Skill):
    """Fine alignment onto a station pose first, then the skill ``then(obs)`` builds
    from the aligned pose (an extend at a station row the robot reached heading
    elsewhere, e.g. a green bin passed on the way to the red one)."""

    def __init__(self, ctx: RobotContext, obs: Obs, action: str, goal: Pose, then: Callable[[Obs], Skill]) -> None:
        super().__init__(ctx, obs)
        self.action = action
        self.aligner = Aligner(goal, ctx.config.align)
        self.then = then
        self.inner: Skill | None = None
        self.detail = "aligning to the station"

    def step(self, obs: Obs) -> tuple[Cmd, str]:
        if self.inner is None:
            if obs.t - self.t0 > self.ctx.config.arm_limit:
                return self._fail(f"no fine alignment within {self.ctx.config.arm_limit:g} s")
            v, w, done = self.aligner.step(*obs.pose)
            if not done:
                return (Cmd(v=v, w=w), RUNNING)
            self.inner = self.then(obs)
        cmd, status = self.inner.step(obs)
        self.detail = self.inner.detail
        return (cmd, status)


def station_goal(ctx: RobotContext, row: int, debris: Sequence[DebrisInfo] = ()) -> Pose:
    """The pose at station ``row``: the lane's cell, facing the island it works there
    (:meth:`RobotContext.island_for`)."""
    x, y = ctx.grid.center(ctx.lane, row)
    return (x, y, ctx.grid.facing_station(ctx.lane, ctx.island_for(row, debris)))


def make_extend(ctx: RobotContext, obs: Obs) -> Skill:
    """Extend: above the nearest reachable ball at the table, above the bin at a
    bin station, straight forward elsewhere; the gripper opens at the table. At
    a station row the base first aligns to face the station if it does not."""
    row = ctx.grid.row_of(obs.pose[1])
    p = ctx.params
    if row in (p.pickup_row, p.red_row, p.green_row):
        goal = station_goal(ctx, row, obs.debris)
        along, _, eyaw = Aligner(goal, ctx.config.align).errors(*obs.pose)
        if abs(eyaw) > 2 * ctx.config.align.yaw_tolerance or abs(along) > 2 * ctx.config.align.position_tolerance:
            return AlignThen(ctx, obs, "extend", goal, lambda o: _extend_here(ctx, o))
    return _extend_here(ctx, obs)


def _extend_here(ctx: RobotContext, obs: Obs) -> Skill:
    row = ctx.grid.row_of(obs.pose[1])
    p = ctx.params
    min_lift = task.ARM_EXTENDED_LIFT + 0.05
    if row == p.pickup_row and obs.held < 0:
        pick = choose_ball(ctx, obs, ctx.chosen_ball)
        if pick is not None:
            ball, pre, _ = pick
            ctx.chosen_ball = ball.id
            return ArmMove(
                ctx, obs, "extend", pre.q, gripper=1.0, want=task.ARM_EXTENDED, detail=f"above ball {ball.id}"
            )
    if row in (p.red_row, p.green_row):
        bx, by = ctx.station_xy(row)
        bx += ctx.config.bin_side if ctx.info.lane_x[ctx.lane - 1] > bx else -ctx.config.bin_side
        tgt = to_robot_frame(obs.pose, (bx, by, ctx.info.bin_rim_z + ctx.config.drop_height))
        ik = ctx.arm.ik(tgt, min_lift=min_lift)
        if ik.ok:
            return ArmMove(ctx, obs, "extend", ik.q, want=task.ARM_EXTENDED, detail="above the bin")
    return ArmMove(ctx, obs, "extend", EXTENDED_POSE, want=task.ARM_EXTENDED, detail="forward")


def make_close(ctx: RobotContext, obs: Obs) -> Skill:
    return ArmMove(ctx, obs, "close", ctx.rest_pose, want=task.ARM_CLOSED, detail="rest pose")


class Pickup(Skill):
    """Open, go above the ball, descend, close, wait for ``held``, lift back."""

    action = "pickup"

    def __init__(self, ctx: RobotContext, obs: Obs, ball: DebrisInfo, pre: IkResult, grasp: IkResult) -> None:
        super().__init__(ctx, obs)
        self.ball = ball
        self.pre = pre.q
        self.grasp = grasp.q
        self.detail = f"ball {ball.id}"
        self.phase = "approach"
        self.traj = JointTrajectory.between(obs.joints[:4], self.pre, obs.t, ctx.config.joint_speed)
        self.gripper = 1.0
        self._t_phase = obs.t

    def _go(self, obs: Obs, phase: str, target: tuple[float, ...]) -> None:
        self.phase = phase
        self._t_phase = obs.t
        self.traj = JointTrajectory.between(obs.joints[:4], target, obs.t, self.ctx.config.joint_speed * 0.6)

    def step(self, obs: Obs) -> tuple[Cmd, str]:
        c = self.ctx.config
        if obs.t - self.t0 > c.pickup_limit:
            return self._fail(f"time limit {c.pickup_limit:g} s ({self.phase}, ball {self.ball.id})")
        lead = obs.t + self.ctx.info.control_dt
        arrived = self.traj.finished(obs.t) and _near(obs.joints, self.traj.q1, c.joint_tolerance)
        if self.phase == "approach":
            if arrived and obs.gripper > 0.7:
                self._go(obs, "descend", self.grasp)
        elif self.phase == "descend":
            if arrived:
                self.phase, self._t_phase, self.gripper = "close", obs.t, 0.0
        elif self.phase == "close":
            if obs.held >= 0:
                self._go(obs, "lift", self.pre)
            elif obs.t - self._t_phase > c.grasp_wait:
                self.gripper = 1.0
                self.detail = f"no grasp of ball {self.ball.id}"
                self._go(obs, "retreat", self.pre)
        elif self.phase in ("lift", "retreat") and arrived:
            if self.phase == "lift" and obs.held >= 0:
                return (Cmd(arm=self.traj.at(lead), gripper=self.gripper), SUCCEEDED)
            if self.phase == "lift":
                self.detail = f"ball {self.ball.id} lost while lifting"
            return (Cmd(arm=self.traj.at(lead), gripper=self.gripper), FAILED)
        return (Cmd(arm=self.traj.at(lead), gripper=self.gripper), RUNNING)


def make_pickup(ctx: RobotContext, obs: Obs) -> Skill:
    p = ctx.params
    row = ctx.grid.row_of(obs.pose[1])
    if row != p.pickup_row:
        return Failed(ctx, obs, "pickup", f"not at the pickup row (row {row})")
    if task.arm_state(obs.joints) != task.ARM_EXTENDED:
        return Failed(ctx, obs, "pickup", "arm not extended")
    if obs.held >= 0:
        return Failed(ctx, obs, "pickup", f"hand not empty (holds {obs.held})")
    if not any(d.where == "table" and ctx.grid.reaches_table(ctx.lane, d.x) for d in obs.debris):
        return Failed(ctx, obs, "pickup", "table empty")
    pick = choose_ball(ctx, obs, ctx.chosen_ball)
    if pick is None:
        return Failed(ctx, obs, "pickup", "no reachable ball on the table")
    ball, pre, grasp = pick
    ctx.chosen_ball = ball.id
    return Pickup(ctx, obs, ball, pre, grasp)


class Drop(Skill):
    """Open the gripper where the arm is and wait until the ball is released."""

    action = "drop"

    def __init__(self, ctx: RobotContext, obs: Obs) -> None:
        super().__init__(ctx, obs)
        self.ball = obs.held
        self.detail = f"ball {obs.held}"
        self._released_t: float | None = None

    def step(self, obs: Obs) -> tuple[Cmd, str]:
        c = self.ctx.config
        cmd = Cmd(gripper=1.0)
        if obs.held < 0 and self._released_t is None:
            self._released_t = obs.t
        if self._released_t is not None and obs.t - self._released_t >= c.drop_settle:
            return (cmd, SUCCEEDED)
        if self._released_t is None and obs.t - self.t0 > c.release_wait:
            return self._fail(f"ball {self.ball} not released within {c.release_wait:g} s")
        if obs.t - self.t0 > c.drop_limit:
            return self._fail(f"time limit {c.drop_limit:g} s")
        return (cmd, RUNNING)


class Discard(Skill):
    """A drop away from a bin: the ball goes onto the floor beside the robot's lane.

    Phases: ``clear`` (the arm, gripper shut, swings to the carry pose: the discard pose of the
    base's discard heading), ``turn`` (only when the base does not face along its lane - at a
    station row it faces the islands: it turns in place to ``heading``; the arm then points out of
    the lane), ``reach`` (IK of the discard point again from the pose the turn ended at),
    ``open`` (until the ball is released), ``settle``, and ``return`` (turn back to ``home``, so
    that a following pickup or extend starts from the pose it would have had). The arm stays
    extended throughout (every target has the shoulder lift past ``ARM_EXTENDED_LIFT``) and ends
    at the discard pose until a ``close``.
    """

    action = "drop"

    def __init__(
        self,
        ctx: RobotContext,
        obs: Obs,
        point: tuple[float, float, float],
        carry: IkResult,
        home: Pose,
        heading: float,
    ) -> None:
        super().__init__(ctx, obs)
        c = ctx.config
        self.ball = obs.held
        self.point = point
        """The release point (world frame)."""
        self.home = home
        self.turn = abs(wrap_angle(heading - obs.pose[2])) > c.discard_turn
        self.heading = heading
        self.detail = f"ball {obs.held}: discard at ({point[0]:.2f}, {point[1]:.2f})" + (
            f" after turning to {math.degrees(heading):.0f} deg" if self.turn else ""
        )
        self.phase = "clear"
        self.target = carry.q
        self.traj = JointTrajectory.between(obs.joints[:4], self.target, obs.t, c.joint_speed)
        self.aligner = Aligner((home[0], home[1], heading), c.align)
        self.limit = self.traj.duration + 3 * c.arm_limit + c.drop_limit
        self._t_phase = obs.t
        self._released_t: float | None = None

    def _arm(self, obs: Obs, target: tuple[float, ...]) -> None:
        self.target = target
        self.traj = JointTrajectory.between(obs.joints[:4], target, obs.t, self.ctx.config.joint_speed)

    def step(self, obs: Obs) -> tuple[Cmd, str]:
        c = self.ctx.config
        if obs.t - self.t0 > self.limit:
            return self._fail(f"time limit {self.limit:.1f} s ({self.phase}, ball {self.ball})")
        if obs.held < 0 and self._released_t is None:
            self._released_t = obs.t
            if self.phase != "open":
                self.detail = f"ball {self.ball} lost ({self.phase})"
            self.phase = "settle"
        arm = self.traj.at(obs.t + self.ctx.info.control_dt)
        arrived = self.traj.finished(obs.t) and _near(obs.joints, self.target, c.joint_tolerance)
        if self.phase == "clear" and arrived:
            self.phase = "turn" if self.turn else "reach"
        if self.phase == "turn":
            return self._turning(obs, arm)
        if self.phase == "reach" and arrived:
            self.phase, self._t_phase = "open", obs.t
        if self.phase in ("clear", "reach"):
            return (Cmd(arm=arm, gripper=0.0), RUNNING)
        return self._release(obs, arm)

    def _turning(self, obs: Obs, arm: tuple[float, ...]) -> tuple[Cmd, str]:
        """Turn in place to the discard heading, then aim the arm at the point again from there."""
        v, w, done = self.aligner.step(*obs.pose)
        if not done:
            return (Cmd(v=v, w=w, arm=arm, gripper=0.0), RUNNING)
        rx, ry, rz = to_robot_frame(obs.pose, self.point)
        ik = self.ctx.arm.ik((rx, ry, rz), min_lift=task.ARM_EXTENDED_LIFT + 0.05, seeds=[self.target])
        if ik.ok:
            self._arm(obs, ik.q)
            arm = self.traj.at(obs.t + self.ctx.info.control_dt)
        self.phase = "reach"
        return (Cmd(arm=arm, gripper=0.0), RUNNING)

    def _release(self, obs: Obs, arm: tuple[float, ...]) -> tuple[Cmd, str]:
        """``open`` until the ball is let go, ``settle``, then ``return`` to the home heading."""
        c = self.ctx.config
        if self.phase == "open":
            if obs.t - self._t_phase > c.release_wait:
                return self._fail(f"ball {self.ball} not released within {c.release_wait:g} s")
            return (Cmd(arm=arm, gripper=1.0), RUNNING)
        if self.phase == "settle":
            assert self._released_t is not None
            if obs.t - self._released_t < c.drop_settle:
                return (Cmd(arm=arm, gripper=1.0), RUNNING)
            if not self.turn:
                return (Cmd(arm=arm, gripper=1.0), SUCCEEDED)
            self.phase = "return"
            self.aligner = Aligner(self.home, c.align)
        v, w, done = self.aligner.step(*obs.pose)
        if done:
            return (Cmd(arm=arm, gripper=1.0), SUCCEEDED)
        return (Cmd(v=v, w=w, arm=arm, gripper=1.0), RUNNING)


def to_world_frame(pose: Pose, p: Sequence[float]) -> tuple[float, float, float]:
    """Point ``p`` of the frame of a base at ``pose`` in the world (z unchanged)."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    return (x + c * float(p[0]) - s * float(p[1]), y + s * float(p[0]) + c * float(p[1]), float(p[2]))


DISCARD_ALONG = tuple(sorted((0.02 * k for k in range(-20, 21)), key=lambda d: (abs(d), -d)))
"""Offsets along the lane (m) from the arm's pan axis tried for the discard point, nearest first."""


def _in_box(info: WorldInfo, x: float, y: float, margin: float) -> bool:
    for b in info.obstacles:
        c, s = math.cos(b.yaw), math.sin(b.yaw)
        dx, dy = x - b.x, y - b.y
        if abs(c * dx + s * dy) <= b.hx + margin and abs(-s * dx + c * dy) <= b.hy + margin:
            return True
    return False


def discard_point(
    ctx: RobotContext, pose: Pose, debris: Sequence[DebrisInfo]
) -> tuple[tuple[float, float, float], IkResult] | None:
    """Where a base at ``pose`` discards a ball, and the IK of it; None if nowhere in reach.

    A point ``discard_height`` above the floor beside the robot's lane, on the side away from
    the station islands (the arena's outer side, where no robot drives: east of the expert's
    lane 3 the wall, west of the learner's lane 2 the unused lane 1), as far from the lane as
    the arm reaches - from ``discard_reach`` down to ``discard_gap`` beyond the robot's radius -,
    ``discard_spacing`` from every ball already on the floor and clear of every box of the map.
    """
    c = ctx.config
    lane_x = ctx.info.lane_x[ctx.lane - 1]
    away = 1.0 if lane_x > ctx.grid.home_island(ctx.lane) else -1.0
    radius = next((r.radius for r in ctx.info.robots if r.name == ctx.name), 0.0)
    pan_lo, pan_hi = (float(v) for v in ctx.arm.limits[0])
    # the pan axis (arm straight up) and the arm's horizontal reach from it (lifted level)
    axis = ctx.arm.fk((0.0, 0.0, 0.0, 0.0))
    level = ctx.arm.fk((0.0, math.pi / 2, 0.0, 0.0))
    reach = math.hypot(float(level[0] - axis[0]), float(level[1] - axis[1])) - 0.01
    ax, ay, _ = to_world_frame(pose, (float(axis[0]), float(axis[1]), 0.0))
    floor = [(d.x, d.y) for d in debris if d.where == "floor"]
    min_lift = task.ARM_EXTENDED_LIFT + 0.05
    z = c.discard_height
    n = max(round((c.discard_reach - c.discard_gap) / 0.01), 0)
    for k in range(n + 1):
        x = lane_x + away * (radius + max(c.discard_reach - 0.01 * k, c.discard_gap))
        for dy in DISCARD_ALONG:
            y = ay + dy
            if math.hypot(x - ax, y - ay) > reach or _in_box(ctx.info, x, y, 0.05):
                continue
            if any(math.hypot(x - fx, y - fy) < c.discard_spacing for fx, fy in floor):
                continue
            rx, ry, rz = to_robot_frame(pose, (x, y, z))
            pan = math.atan2(ry - float(axis[1]), rx - float(axis[0]))
            if not pan_lo + 0.02 <= pan <= pan_hi - 0.02:
                continue
            ik = ctx.arm.ik((rx, ry, rz), min_lift=min_lift, seeds=[(pan, 1.2, 0.3, 0.3)])
            if ik.ok:
                return ((x, y, z), ik)
    return None


def make_drop(ctx: RobotContext, obs: Obs) -> Skill:
    """Drop: at a bin station row open where the arm is (above the bin); elsewhere discard the
    ball onto the floor beside the lane (:class:`Discard`), or, should no discard point be in
    reach, open where the arm is."""
    if task.arm_state(obs.joints) != task.ARM_EXTENDED:
        return Failed(ctx, obs, "drop", "arm not extended")
    if obs.held < 0:
        return Failed(ctx, obs, "drop", "hand empty")
    row = ctx.grid.row_of(obs.pose[1])
    p = ctx.params
    if row in (p.red_row, p.green_row):
        return Drop(ctx, obs)
    yaw = obs.pose[2]
    home: Pose = station_goal(ctx, row, obs.debris) if row == p.pickup_row else obs.pose
    # face along the lane (the nearer way, north on a tie): the arm then reaches out of the lane
    headings = sorted((math.pi / 2, -math.pi / 2), key=lambda h: (round(abs(wrap_angle(h - yaw)), 6), -h))
    for h in headings:
        turn = abs(wrap_angle(h - yaw)) > ctx.config.discard_turn
        base: Pose = (home[0], home[1], h) if turn else obs.pose
        found = discard_point(ctx, base, obs.debris)
        if found is not None:
            return Discard(ctx, obs, found[0], found[1], home, h if turn else yaw)
    drop = Drop(ctx, obs)
    drop.detail += ": no discard point in reach, released where the arm is"
    return drop


def make_skill(ctx: RobotContext, obs: Obs, action: int) -> Skill:
    """The motion of MDP action ``action`` (index into protocols.task.ACTIONS) from ``obs``."""
    if action in (task.GOTO_PICKUP, task.GOTO_RED, task.GOTO_GREEN):
        return Goto(ctx, obs, action)
    if action == task.EXTEND:
        return make_extend(ctx, obs)
    if action == task.CLOSE:
        return make_close(ctx, obs)
    if action == task.PICKUP:
        return make_pickup(ctx, obs)
    if action == task.DROP:
        return make_drop(ctx, obs)
    if action == task.NOOP:
        return Noop(ctx, obs)
    raise ValueError(f"action index {action} is out of range 0..{task.N_ACTIONS - 1}")
