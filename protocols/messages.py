"""Every message type on the wire (DESIGN.md's key table).

Each is a frozen dataclass with a schema name and version; see
:mod:`protocols.codec` for the encoding and the validation rules.
"""

from __future__ import annotations

from .codec import F, message
from .task import ACTIONS, COLOURS, N_JOINT_STATES, N_STATES, TRAJECTORY_ENDS

ROBOT_NAME = 64
WHERE = ("table", "held", "red_bin", "green_bin", "floor")
EVENT_KINDS = (
    "contact",  # robot-robot contact (robots = the pair)
    "sorted",  # debris landed in a bin (bin, correct)
    "floor",  # debris landed on the floor
    "grasp",  # debris attached to a gripper
    "release",  # debris let go
    "fault",  # a consequence of a contact (detail: dropped / jammed / locked)
    "controller_timeout",  # a controller missed a tick; its robot is held still
    "reset",  # world reset (detail: seed)
    "trial_end",  # the trial cannot go on (hard lock)
)
SKILL_STATUS = ("started", "succeeded", "failed", "stalled", "idle")
PHASES = ("expert", "irl", "sampling", "best_response", "team", "metrics", "trial", "run")
PHASE_STATUS = ("started", "done", "failed")


# ---------------------------------------------------------------- sim_host


@message("apprentice.Clock", 1)
class Clock:
    """A lockstep tick: controllers answer it with a cmd stamped with the same tick."""

    tick: int = F(lo=0)
    sim_time: float = F(lo=0.0, doc="simulated seconds at this tick")
    dt: float = F(lo=0.0, doc="control period (sim s) until the next tick")
    rtf: float = F(default=0.0, lo=0.0, doc="measured real-time factor so far")
    episode: int = F(default=0, lo=0, doc="increments at every reset")
    world_tick: int = F(default=-1, lo=-1, doc="tick of the newest World published before this clock (-1: not stated)")


@message("apprentice.DebrisInfo", 1)
class DebrisInfo:
    """One debris ball."""

    id: int = F(lo=0, hi=1023)
    colour: str = F(choices=COLOURS)
    x: float
    y: float
    z: float
    where: str = F(choices=WHERE)
    holder: str = F(default="", max_len=ROBOT_NAME, doc="robot holding it, if held")


@message("apprentice.World", 1)
class World:
    """Where every debris is."""

    tick: int = F(lo=0)
    sim_time: float = F(lo=0.0)
    debris: tuple[DebrisInfo, ...] = F(max_len=256)
    seed: int = F(default=0)
    episode: int = F(default=0, lo=0)


@message("apprentice.Event", 1)
class Event:
    """A physical event."""

    kind: str = F(choices=EVENT_KINDS)
    robots: tuple[str, ...] = F(default=(), max_len=8)
    debris: int = F(default=-1, lo=-1, hi=1023)
    bin: str = F(default="", choices=("", "red", "green"))
    correct: bool = False
    detail: str = F(default="", max_len=512)


@message("apprentice.Events", 1)
class Events:
    """The events of one tick."""

    tick: int = F(lo=0)
    sim_time: float = F(lo=0.0)
    events: tuple[Event, ...] = F(max_len=256)
    episode: int = F(default=0, lo=0)


@message("apprentice.RobotState", 1)
class RobotState:
    """A robot as the simulator sees it (a camera could see all of this but `fault`)."""

    tick: int = F(lo=0)
    sim_time: float = F(lo=0.0)
    name: str = F(max_len=ROBOT_NAME)
    x: float
    y: float
    yaw: float
    v: float = F(default=0.0, doc="forward speed, m/s")
    w: float = F(default=0.0, doc="yaw rate, rad/s")
    joints: tuple[float, ...] = F(default=(), max_len=16, doc="arm joints, order of protocols.task.ARM_JOINTS")
    gripper: float = F(default=0.0, lo=0.0, hi=1.0, doc="gripper opening, 0 closed .. 1 open")
    held: int = F(default=-1, lo=-1, hi=1023, doc="id of the held debris, -1 for none")
    fault: str = F(default="", choices=("", "jammed", "locked"))
    fault_until: float = F(default=0.0, lo=0.0)
    episode: int = F(default=0, lo=0)


@message("apprentice.RobotCmd", 1)
class RobotCmd:
    """A controller's answer to one tick: base velocity, arm targets, gripper."""

    tick: int = F(lo=0, doc="the clock tick this answers")
    name: str = F(max_len=ROBOT_NAME)
    v: float = F(default=0.0, lo=-2.0, hi=2.0)
    w: float = F(default=0.0, lo=-10.0, hi=10.0)
    arm: tuple[float, ...] = F(default=(), max_len=16, doc="arm joint targets (rad); empty keeps the last")
    gripper: float = F(default=-1.0, lo=-1.0, hi=1.0, doc="gripper opening target, -1 keeps the last")
    hold: bool = F(default=False, doc="hold the robot still (base stopped, arm where it is)")


@message("apprentice.Skill", 1)
class Skill:
    """A controller's current MDP action and its status (for the log only)."""

    tick: int = F(lo=0)
    sim_time: float = F(lo=0.0)
    name: str = F(max_len=ROBOT_NAME)
    step: int = F(lo=0, doc="counts the actions of this episode")
    action: str = F(choices=(*ACTIONS, ""))
    status: str = F(choices=SKILL_STATUS)
    state: tuple[int, ...] = F(max_len=5, doc="the controller's own MDP state when the action started")
    duration_s: float = F(default=0.0, lo=0.0)
    detail: str = F(default="", max_len=512)
    replans: int = F(default=0, lo=0)
    episode: int = F(default=0, lo=0)


@message("apprentice.Box", 1)
class Box:
    """A static box obstacle (centre, half extents, yaw)."""

    name: str = F(max_len=64)
    x: float
    y: float
    z: float
    hx: float = F(lo=0.0)
    hy: float = F(lo=0.0)
    hz: float = F(lo=0.0)
    yaw: float = 0.0


@message("apprentice.RobotInfo", 1)
class RobotInfo:
    """A robot's description: URDF text and the facts a controller needs."""

    name: str = F(max_len=ROBOT_NAME)
    lane: int = F(lo=1, hi=3)
    radius: float = F(lo=0.0)
    urdf: str = F(max_len=1_000_000)
    arm_mount: tuple[float, ...] = F(max_len=3, doc="arm base in the robot frame (x, y, z)")


@message("apprentice.WorldInfo", 1)
class WorldInfo:
    """Reply of the sim/info queryable: the static map, the grid, the robots."""

    lane_x: tuple[float, ...] = F(max_len=3)
    row_y0: float
    row_spacing: float = F(lo=0.0)
    station_x: float
    obstacles: tuple[Box, ...] = F(max_len=256)
    robots: tuple[RobotInfo, ...] = F(max_len=8)
    control_dt: float = F(lo=0.0)
    physics_dt: float = F(lo=0.0)
    table_z: float = F(default=0.0)
    bin_rim_z: float = F(default=0.0)
    bounds: tuple[float, ...] = F(default=(), max_len=4, doc="xmin, xmax, ymin, ymax of the floor")


@message("apprentice.RobotStart", 1)
class RobotStart:
    """Where one robot starts after a reset; inactive robots are parked."""

    name: str = F(max_len=ROBOT_NAME)
    lane: int = F(lo=1, hi=3)
    row: int = F(lo=1, hi=6)
    active: bool = True


@message("apprentice.ResetRequest", 1)
class ResetRequest:
    """Payload of a sim/reset query."""

    seed: int = F(lo=0)
    n_debris: int = F(default=12, lo=0, hi=64)
    robots: tuple[RobotStart, ...] = F(default=(), max_len=8)


@message("apprentice.Reply", 1)
class Reply:
    """Generic reply of a queryable."""

    ok: bool
    detail: str = F(default="", max_len=4096)
    tick: int = F(default=0, lo=0)
    episode: int = F(default=0, lo=0)


@message("apprentice.ControlRequest", 1)
class ControlRequest:
    """Payload of a sim/control query."""

    command: str = F(choices=("start", "pause", "status", "shutdown"))


@message("apprentice.SandboxRequest", 1)
class SandboxRequest:
    """One sampled episode in the interaction space, run by a sandbox worker.

    ``start`` is a joint state (xE, yE, handE, armE, xL, yL, handL, armL, empty);
    the expert acts by ``expert_policy`` (one action index per single-robot
    state, 216 bytes), the learner plays ``learner_actions`` in order.
    """

    start: tuple[int, ...] = F(max_len=9)
    expert_policy: bytes = F(max_len=N_STATES)
    learner_actions: tuple[str, ...] = F(max_len=32)
    seed: int = F(default=0, lo=0)


@message("apprentice.SandboxStep", 1)
class SandboxStep:
    state: tuple[int, ...] = F(max_len=9)
    expert_action: str = F(choices=ACTIONS)
    learner_action: str = F(choices=ACTIONS)
    next_state: tuple[int, ...] = F(max_len=9)
    collision: bool


@message("apprentice.SandboxReply", 1)
class SandboxReply:
    steps: tuple[SandboxStep, ...] = F(max_len=32)
    worker: str = F(default="", max_len=64)
    wall_s: float = F(default=0.0, lo=0.0)


# ---------------------------------------------------------------- observer


@message("apprentice.MdpState", 1)
class MdpState:
    """The watched robot's live discretised MDP state."""

    tick: int = F(lo=0)
    sim_time: float = F(lo=0.0)
    target: str = F(max_len=ROBOT_NAME)
    state: tuple[int, ...] = F(max_len=5)
    index: int = F(lo=0, hi=N_STATES - 1)
    episode: int = F(default=0, lo=0)


@message("apprentice.TrajectoryStep", 1)
class TrajectoryStep:
    """One inferred (state, action) pair."""

    state: tuple[int, ...] = F(max_len=5)
    action: str = F(choices=ACTIONS)
    tick: int = F(default=0, lo=0)
    sim_time: float = F(default=0.0, lo=0.0)


@message("apprentice.Trajectory", 1)
class Trajectory:
    """The (state, action) pairs inferred so far; ``complete`` once the trajectory has ended, and
    ``end`` says how (protocols.task.TRAJECTORY_ENDS; empty while it is still open, and in
    recordings made before it was observed)."""

    target: str = F(max_len=ROBOT_NAME)
    steps: tuple[TrajectoryStep, ...] = F(max_len=100_000)
    complete: bool = False
    episode: int = F(default=0, lo=0)
    end: str = F(
        default="",
        choices=("", *TRAJECTORY_ENDS),
        doc="finished (table and hand empty), window (observation closed while the robot went on:"
        " a prefix) or idle (no action for the observer's idle time with debris left); '' while open",
    )


# ---------------------------------------------------------------- planner


@message("apprentice.RewardEstimate", 1)
class RewardEstimate:
    """Learned reward weights over protocols.task.FEATURES, and how good they are."""

    weights: tuple[float, ...] = F(max_len=64)
    features: tuple[str, ...] = F(max_len=64)
    ile: float = F(default=float("nan"), nan=True)
    policy_divergence_pct: float = F(default=float("nan"), nan=True)
    policy_divergence_visited_pct: float = F(default=float("nan"), nan=True)
    strict_divergence_pct: float = F(default=float("nan"), nan=True)
    iterations: int = F(default=0, lo=0)
    n_steps: int = F(default=0, lo=0)
    wall_s: float = F(default=0.0, lo=0.0)
    policy: bytes = F(default=b"", max_len=N_STATES, doc="greedy learned policy, one action index per state")
    episode: int = F(default=0, lo=0)


@message("apprentice.IrlReply", 1)
class IrlReply:
    """The planner's answer to an ``irl`` request: what it learned, never how good it is (the
    planner does not know the expert's weights; the evaluation scores ``policy`` itself)."""

    ok: bool
    detail: str = F(default="", max_len=4096, doc="why not, when not ok")
    episode: int = F(default=0, lo=0, doc="the sim episode of the trajectory learned from")
    max_debris: int = F(default=0, lo=0, doc="the trajectory was cut to its first N sorts (0: all)")
    weights: tuple[float, ...] = F(default=(), max_len=64, doc="learned weights over features")
    features: tuple[str, ...] = F(default=(), max_len=64)
    policy: bytes = F(default=b"", max_len=N_STATES, doc="greedy learned policy, one action index per state")
    visited: tuple[int, ...] = F(
        default=(), max_len=N_STATES, lo=0, hi=N_STATES - 1, doc="sorted states of the trajectory learned from"
    )
    iterations: int = F(default=0, lo=0)
    converged: bool = False
    wall_s: float = F(default=0.0, lo=0.0)
    n_steps: int = F(default=0, lo=0)
    n_truncated: int = F(default=0, lo=0, doc="trajectories that entered IRL as prefixes")


@message("apprentice.TransitionCounts", 1)
class TransitionCounts:
    """Bayes-adaptive progress: L∞ against the true model every 100 episodes."""

    sampler: str = F(max_len=32)
    episodes: tuple[int, ...] = F(max_len=10_000)
    linf: tuple[float, ...] = F(max_len=10_000, nan=True, doc="NaN where the true model is unknown (physics)")
    collision_mean: tuple[float, ...] = F(default=(), max_len=100_000, doc="posterior mean P(collision) per cell")
    wall_s: float = F(default=0.0, lo=0.0)
    episode: int = F(default=0, lo=0)


@message("apprentice.BestResponse", 1)
class BestResponse:
    """π_L over the joint state space: one learner action index per joint state;
    with ``episode`` > 0 the learner uses it in that sim episode only."""

    actions: bytes = F(max_len=N_JOINT_STATES)
    iterations: int = F(default=0, lo=0)
    wall_s: float = F(default=0.0, lo=0.0)
    episode: int = F(default=0, lo=0)


@message("apprentice.PlannerRequest", 1)
class PlannerRequest:
    """Payload of a planner/request query."""

    command: str = F(choices=("irl", "sample", "best_response", "status"))
    seed: int = F(default=0, lo=0)
    max_debris: int = F(default=0, lo=0, doc="cut the trajectory to the first N debris (0: all)")
    episode: int = F(default=0, lo=0, doc="best_response: the sim episode the policy is for (0: any)")


# ---------------------------------------------------------------- orchestrator


@message("apprentice.RunPhase", 1)
class RunPhase:
    trial: int = F(lo=0)
    phase: str = F(choices=PHASES)
    status: str = F(choices=PHASE_STATUS)
    detail: str = F(default="", max_len=4096)
    episode: int = F(default=0, lo=0, doc="sim episode the phase runs in (expert and team phases)")


@message("apprentice.TrialResult", 1)
class TrialResult:
    trial: int = F(lo=0)
    metrics: dict[str, float] = F(max_len=256)


# ---------------------------------------------------------------- test / benchmark


@message("apprentice.Telemetry", 1)
class Telemetry:
    """A 10-field state message for toy services and the wire benchmark."""

    tick: int = F(lo=0)
    t: float
    x: float
    y: float
    z: float
    qx: float
    qy: float
    qz: float
    qw: float
    label: str = F(default="", max_len=64)


ALL_TYPES: tuple[type, ...] = (
    Clock,
    DebrisInfo,
    World,
    Event,
    Events,
    RobotState,
    RobotCmd,
    Skill,
    Box,
    RobotInfo,
    WorldInfo,
    RobotStart,
    ResetRequest,
    Reply,
    ControlRequest,
    SandboxRequest,
    SandboxStep,
    SandboxReply,
    MdpState,
    TrajectoryStep,
    Trajectory,
    RewardEstimate,
    IrlReply,
    TransitionCounts,
    BestResponse,
    PlannerRequest,
    RunPhase,
    TrialResult,
    Telemetry,
)
