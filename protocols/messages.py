"""Every message type on the wire (DESIGN.md's key table).

Each is a frozen msgspec Struct with a schema name and version, its fields declared here once
with their constraints (ranges, lengths, choices as ``Literal``); :mod:`protocols.codec` derives
the decoder that validates them and the JSON Schema the recorder stores from these declarations.

Why one module, over 600 lines: it is the wire's one declaration (DESIGN: every message type in
``protocols/messages.py``), in sections by the room that publishes each type. One module lets
the import-time check hold every choice against :mod:`protocols.task`'s vocabulary and
:data:`ALL_TYPES` list every type in one place; the codec and the JSON Schemas are
:mod:`protocols.codec`'s. Types of other packages live in their packages (docs/extending.md).
"""

from __future__ import annotations

import typing
from typing import TYPE_CHECKING, Annotated, Literal, TypeAlias

import msgspec
from msgspec import Meta

from . import task
from .codec import FMAX, MaybeNan, Message, Real, message
from .task import N_JOINT_STATES, N_STATES

MAX_STATES = task.n_states(6)
"""Single-robot states of the widest world (six lanes, protocols.team.MAX_LANES): an MdpState's index."""

# ---------------------------------------------------------------- field types

Count = Annotated[int, Meta(ge=0)]
NonNeg = Annotated[float, Meta(ge=0.0, le=FMAX)]
"""A finite float >= 0 (times, durations, sizes)."""
DebrisId = Annotated[int, Meta(ge=0, le=1023)]
DebrisRef = Annotated[int, Meta(ge=-1, le=1023)]
"""A debris id, or -1 for none."""
Lane = Annotated[int, Meta(ge=1, le=6)]
"""A lane of a world of up to six (protocols.team.MAX_LANES; today's world has three)."""
Text = Annotated[str, Meta(max_length=4096)]
Detail = Annotated[str, Meta(max_length=512)]
RobotName = Annotated[str, Meta(max_length=64)]
Reals = tuple[Real, ...]
Ints = tuple[int, ...]
Texts = tuple[Text, ...]

# Choices are Literal types: msgspec refuses any other value on the wire. The type checker reads
# them as str, as every call site passes the task's vocabulary (protocols.task's tuples of str).
if TYPE_CHECKING:
    Colour: TypeAlias = str
    Action: TypeAlias = str
    MaybeAction: TypeAlias = str
    TrajectoryEnd: TypeAlias = str
    MaybeEnd: TypeAlias = str
    Where: TypeAlias = str
    EventKind: TypeAlias = str
    Bin: TypeAlias = str
    Fault: TypeAlias = str
    SkillStatus: TypeAlias = str
    SimCommand: TypeAlias = str
    PlannerCommand: TypeAlias = str
    Phase: TypeAlias = str
    PhaseStatus: TypeAlias = str
    StopRule: TypeAlias = str
else:
    Colour = Literal["red", "green"]
    Action = Literal["goto_pickup", "goto_red", "goto_green", "extend", "close", "pickup", "drop", "noop"]
    MaybeAction = Literal[Action, ""]
    TrajectoryEnd = Literal["finished", "window", "idle"]
    MaybeEnd = Literal[TrajectoryEnd, ""]
    Where = Literal["table", "held", "red_bin", "green_bin", "floor"]
    EventKind = Literal[
        "contact",  # robot-robot contact (robots = the pair)
        "sorted",  # debris landed in a bin (bin, correct)
        "floor",  # debris landed on the floor
        "grasp",  # debris attached to a gripper
        "release",  # debris let go
        "fault",  # a consequence of a contact (detail: dropped / jammed / locked)
        "controller_timeout",  # a controller missed a tick; its robot is held still
        "reset",  # world reset (detail: seed)
        "trial_end",  # the trial cannot go on (hard lock)
    ]
    Bin = Literal["", "red", "green"]
    Fault = Literal["", "jammed", "locked"]
    SkillStatus = Literal["started", "succeeded", "failed", "stalled", "idle"]
    SimCommand = Literal["start", "pause", "status", "shutdown"]
    PlannerCommand = Literal["irl", "sample", "best_response", "status"]
    Phase = Literal["expert", "irl", "sampling", "best_response", "team", "metrics", "trial", "run"]
    PhaseStatus = Literal["started", "done", "failed"]
    StopRule = Literal["", "until", "settle", "lock", "idle"]

    for _choice, _words in ((Colour, task.COLOURS), (Action, task.ACTIONS), (TrajectoryEnd, task.TRAJECTORY_ENDS)):
        if typing.get_args(_choice) != _words:  # the wire's choices are the task's vocabulary
            raise ImportError(f"protocols.messages: {typing.get_args(_choice)} is not protocols.task's {_words}")


# ---------------------------------------------------------------- sim_host


@message("apprentice.Clock", 1)
class Clock(Message):
    """A lockstep tick: controllers answer it with a cmd stamped with the same tick."""

    tick: Count
    sim_time: Annotated[NonNeg, Meta(description="simulated seconds at this tick")]
    dt: Annotated[NonNeg, Meta(description="control period (sim s) until the next tick")]
    rtf: Annotated[NonNeg, Meta(description="measured real-time factor so far")] = 0.0
    episode: Annotated[Count, Meta(description="increments at every reset")] = 0
    world_tick: Annotated[
        int, Meta(ge=-1, description="tick of the newest World published before this clock (-1: not stated)")
    ] = -1


@message("apprentice.DebrisInfo", 1)
class DebrisInfo(Message):
    """One debris ball."""

    id: DebrisId
    colour: Colour
    x: Real
    y: Real
    z: Real
    where: Where
    holder: Annotated[RobotName, Meta(description="robot holding it, if held")] = ""


@message("apprentice.World", 1)
class World(Message):
    """Where every debris is."""

    tick: Count
    sim_time: NonNeg
    debris: Annotated[tuple[DebrisInfo, ...], Meta(max_length=256)]
    seed: int = 0
    episode: Count = 0


@message("apprentice.Event", 1)
class Event(Message):
    """A physical event."""

    kind: EventKind
    robots: Annotated[Texts, Meta(max_length=8)] = ()
    debris: DebrisRef = -1
    bin: Bin = ""
    correct: bool = False
    detail: Detail = ""


@message("apprentice.Events", 1)
class Events(Message):
    """The events of one tick."""

    tick: Count
    sim_time: NonNeg
    events: Annotated[tuple[Event, ...], Meta(max_length=256)]
    episode: Count = 0


@message("apprentice.RobotState", 1)
class RobotState(Message):
    """A robot as the simulator sees it (a camera could see all of this but `fault`)."""

    tick: Count
    sim_time: NonNeg
    name: RobotName
    x: Real
    y: Real
    yaw: Real
    v: Annotated[Real, Meta(description="forward speed, m/s")] = 0.0
    w: Annotated[Real, Meta(description="yaw rate, rad/s")] = 0.0
    joints: Annotated[Reals, Meta(max_length=16, description="arm joints, order of protocols.task.ARM_JOINTS")] = ()
    gripper: Annotated[float, Meta(ge=0.0, le=1.0, description="gripper opening, 0 closed .. 1 open")] = 0.0
    held: Annotated[DebrisRef, Meta(description="id of the held debris, -1 for none")] = -1
    fault: Fault = ""
    fault_until: NonNeg = 0.0
    episode: Count = 0
    active: Annotated[
        bool,
        Meta(description="the robot works in this episode; a parked one's controller does not answer the clock"),
    ] = True


@message("apprentice.RobotCmd", 1)
class RobotCmd(Message):
    """A controller's answer to one tick: base velocity, arm targets, gripper."""

    tick: Annotated[Count, Meta(description="the clock tick this answers")]
    name: RobotName
    v: Annotated[float, Meta(ge=-2.0, le=2.0)] = 0.0
    w: Annotated[float, Meta(ge=-10.0, le=10.0)] = 0.0
    arm: Annotated[Reals, Meta(max_length=16, description="arm joint targets (rad); empty keeps the last")] = ()
    gripper: Annotated[float, Meta(ge=-1.0, le=1.0, description="gripper opening target, -1 keeps the last")] = -1.0
    hold: Annotated[bool, Meta(description="hold the robot still (base stopped, arm where it is)")] = False


@message("apprentice.Skill", 1)
class Skill(Message):
    """A controller's current MDP action and its status (for the log only)."""

    tick: Count
    sim_time: NonNeg
    name: RobotName
    step: Annotated[Count, Meta(description="counts the actions of this episode")]
    action: MaybeAction
    status: SkillStatus
    state: Annotated[Ints, Meta(max_length=5, description="the controller's own MDP state when the action started")]
    duration_s: NonNeg = 0.0
    detail: Detail = ""
    replans: Count = 0
    episode: Count = 0


@message("apprentice.AgentAction", 1)
class AgentAction(Message):
    """The next MDP action of a robot of role agent (robots.agent), chosen by an outside env for
    the decision point (``episode``, ``tick``) that robot published on ``robots/<name>/decision``."""

    episode: Count
    tick: Annotated[Count, Meta(description="the tick of the decision point this action answers")]
    action: Action
    step: Annotated[Count, Meta(description="counts the env's actions of this episode (1: the first)")] = 0


@message("apprentice.Box", 1)
class Box(Message):
    """A static box obstacle (centre, half extents, yaw)."""

    name: Annotated[str, Meta(max_length=64)]
    x: Real
    y: Real
    z: Real
    hx: NonNeg
    hy: NonNeg
    hz: NonNeg
    yaw: Real = 0.0


@message("apprentice.RobotInfo", 1)
class RobotInfo(Message):
    """A robot's description: URDF text and the facts a controller needs."""

    name: RobotName
    lane: Lane
    radius: NonNeg
    urdf: Annotated[str, Meta(max_length=1_000_000)]
    arm_mount: Annotated[Reals, Meta(max_length=3, description="arm base in the robot frame (x, y, z)")]


@message("apprentice.WorldInfo", 1)
class WorldInfo(Message):
    """Reply of the sim/info queryable: the static map, the grid, the robots."""

    lane_x: Annotated[Reals, Meta(max_length=6)]
    row_y0: Real
    row_spacing: NonNeg
    station_x: Real
    obstacles: Annotated[tuple[Box, ...], Meta(max_length=256)]
    robots: Annotated[tuple[RobotInfo, ...], Meta(max_length=8)]
    control_dt: NonNeg
    physics_dt: NonNeg
    table_z: Real = 0.0
    bin_rim_z: Real = 0.0
    bounds: Annotated[Reals, Meta(max_length=4, description="xmin, xmax, ymin, ymax of the floor")] = ()
    islands: Annotated[
        Reals, Meta(max_length=5, description="X of every station island of a team's world, home first; () today's one")
    ] = ()


@message("apprentice.RobotStart", 1)
class RobotStart(Message):
    """Where one robot starts after a reset; inactive robots are parked."""

    name: RobotName
    lane: Lane
    row: Annotated[int, Meta(ge=1, le=6)]
    active: bool = True


@message("apprentice.ResetRequest", 1)
class ResetRequest(Message):
    """Payload of a sim/reset query."""

    seed: Count
    n_debris: Annotated[int, Meta(ge=0, le=64)] = 12
    robots: Annotated[tuple[RobotStart, ...], Meta(max_length=8)] = ()
    first_episode: Annotated[
        Count,
        Meta(description="the episode number to take at least (0: the next): a restarted sim continues the run's"),
    ] = 0
    issued_ns: Annotated[Count, Meta(description="when the orchestrator issued it (protocols.auth; 0: unsigned)")] = 0
    auth: Annotated[bytes, Meta(max_length=64, description="HMAC of the request with the run's secret")] = b""


@message("apprentice.Reply", 1)
class Reply(Message):
    """Generic reply of a queryable."""

    ok: bool
    detail: Text = ""
    tick: Count = 0
    episode: Count = 0


@message("apprentice.ControlRequest", 1)
class ControlRequest(Message):
    """Payload of a sim/control query."""

    command: SimCommand
    until: Annotated[NonNeg, Meta(description="start: pause at the first tick at or after this sim time (0: no)")] = 0.0
    settle: Annotated[
        Real, Meta(description="start: pause so long (sim s) after all debris are accounted for, or at a lock (<0: no)")
    ] = -1.0
    issued_ns: Annotated[Count, Meta(description="when the orchestrator issued it (protocols.auth; 0: unsigned)")] = 0
    auth: Annotated[bytes, Meta(max_length=64, description="HMAC of the request with the run's secret")] = b""
    idle_end: Annotated[
        NonNeg,
        Meta(description="start: pause when no robot has moved and no debris has changed for so long (sim s; 0: no)"),
    ] = 0.0


@message("apprentice.SimStatus", 1)
class SimStatus(Message):
    """The sim's answer to a sim/control request: its state once the command is applied."""

    ok: bool
    detail: Annotated[Text, Meta(description="why not, when not ok")] = ""
    running: bool = False
    tick: Count = 0
    sim_time: NonNeg = 0.0
    episode: Count = 0
    rtf: NonNeg = 0.0
    live_controllers: Annotated[tuple[RobotName, ...], Meta(max_length=64)] = ()
    live_observers: Annotated[tuple[RobotName, ...], Meta(max_length=64)] = ()
    until: Annotated[NonNeg, Meta(description="the start's stop rule: pause at this sim time (0: none)")] = 0.0
    settle: Annotated[
        Real, Meta(description="the start's stop rule: settle time after the last debris (<0: none)")
    ] = -1.0
    idle_end: Annotated[
        NonNeg, Meta(description="the start's stop rule: pause after so long without motion (sim s; 0: none)")
    ] = 0.0
    stopped_by: Annotated[
        StopRule, Meta(description="the stop rule the clock paused at ('': none; a pause request, or running)")
    ] = ""
    profile: Annotated[
        dict[Detail, NonNeg],
        Meta(
            max_length=64,
            description="this episode's wall ms per tick by part (publish, wait, apply, physics), per participant "
            "(wait:<who>, Clock put to its answer) and ticks (sim_host/profile.py)",
        ),
    ] = msgspec.field(default_factory=dict)
    controller_timeouts: Count = 0
    outage: Annotated[tuple[RobotName, ...], Meta(max_length=64, description="controllers now held still")] = ()
    late_cmds: Count = 0
    bad_input: Count = 0
    seed: int = 0
    ticks_run: Count = 0
    ms_per_tick: Annotated[dict[RobotName, NonNeg], Meta(max_length=64, description="wall ms per tick by stage")] = (
        msgspec.field(default_factory=dict)
    )
    foreign_commands: Annotated[
        dict[RobotName, Count],
        Meta(max_length=64, description="commands refused per robot: not from its controller's session"),
    ] = msgspec.field(default_factory=dict)
    foreign_control_requests: Annotated[
        Count, Meta(description="sim/control and sim/reset requests refused: not from the orchestrator")
    ] = 0
    foreign_applied: Annotated[
        dict[RobotName, Count],
        Meta(
            max_length=64,
            description="commands applied per robot from a session not its controller's (0: a robot is bound "
            "only to the session whose NodeInfo names its token on its own key, sim_host.binding)",
        ),
    ] = msgspec.field(default_factory=dict)


@message("apprentice.ResetReply", 1)
class ResetReply(Message):
    """The sim's answer to a sim/reset request: the new episode, or why not."""

    ok: bool
    detail: Annotated[Text, Meta(description="why not, when not ok")] = ""
    episode: Count = 0
    tick: Count = 0
    seed: int = 0
    active: Annotated[tuple[RobotName, ...], Meta(max_length=64, description="robots that take part")] = ()


@message("apprentice.SandboxRequest", 1)
class SandboxRequest(Message):
    """One sampled episode in the interaction space, run by a sandbox worker.

    ``start`` is a joint state (xE, yE, handE, armE, xL, yL, handL, armL, empty);
    the expert acts by ``expert_policy`` (one action index per single-robot
    state, 216 bytes), the learner plays ``learner_actions`` in order.
    """

    start: Annotated[Ints, Meta(max_length=9)]
    expert_policy: Annotated[bytes, Meta(max_length=N_STATES)]
    learner_actions: Annotated[Texts, Meta(max_length=32)]
    seed: Count = 0


@message("apprentice.SandboxStep", 1)
class SandboxStep(Message):
    state: Annotated[Ints, Meta(max_length=9)]
    expert_action: Action
    learner_action: Action
    next_state: Annotated[Ints, Meta(max_length=9)]
    collision: bool


@message("apprentice.SandboxReply", 1)
class SandboxReply(Message):
    steps: Annotated[tuple[SandboxStep, ...], Meta(max_length=32)]
    worker: Annotated[str, Meta(max_length=64)] = ""
    wall_s: NonNeg = 0.0


# ---------------------------------------------------------------- sensors

MAX_IMAGE_BYTES = 4 * 1024 * 1024
"""Largest encoded frame (a 1280 x 960 RGB PNG is under it)."""
ImageEncoding = Literal["png", "jpeg", "rgb8"]
Pixels = Annotated[int, Meta(ge=1, le=4096)]


@message("apprentice.CameraFrame", 1)
class CameraFrame(Message):
    """One frame of a rendered camera (sim_host.camera) with its calibration.

    The camera renders the world as it was at ``captured_tick`` (``tick`` minus the camera's
    latency) and publishes it as the frame of ``tick``, every ``every``-th tick. A frame the
    camera dropped is published with ``data`` empty (so that the lockstep knows not to wait for
    it): the observer sees no image, only that none came."""

    tick: Count
    sim_time: NonNeg
    episode: Count = 0
    camera: Annotated[str, Meta(max_length=64, description="the camera's name (its key chunk)")]
    captured_tick: Annotated[Count, Meta(description="the tick whose world the picture shows")]
    every: Annotated[int, Meta(ge=1, le=10_000, description="a frame every this many ticks")] = 1
    width: Pixels
    height: Pixels
    encoding: ImageEncoding
    data: Annotated[bytes, Meta(max_length=MAX_IMAGE_BYTES, description="the encoded image; empty: frame dropped")]
    K: Annotated[
        Reals,
        Meta(max_length=9, description="intrinsics (9 entries), row-major 3x3 (fx 0 cx; 0 fy cy; 0 0 1), pixels"),
    ]
    position: Annotated[Reals, Meta(max_length=3, description="optical centre (x, y, z) in the world, m")]
    orientation: Annotated[
        Reals,
        Meta(
            max_length=4,
            description="world-from-optical rotation (x, y, z, w); optical frame: x right, y down, z forward",
        ),
    ]


# ---------------------------------------------------------------- observer


@message("apprentice.MdpState", 1)
class MdpState(Message):
    """The watched robot's live discretised MDP state."""

    tick: Count
    sim_time: NonNeg
    target: RobotName
    state: Annotated[Ints, Meta(max_length=5)]
    index: Annotated[int, Meta(ge=0, le=MAX_STATES - 1)]
    episode: Count = 0
    probability: Annotated[
        float,
        Meta(
            ge=0.0, le=1.0, description="posterior of the observer's belief in this tick's estimate (1: state source)"
        ),
    ] = 1.0


@message("apprentice.TrajectoryStep", 1)
class TrajectoryStep(Message):
    """One inferred (state, action) pair."""

    state: Annotated[Ints, Meta(max_length=5)]
    action: Action
    tick: Count = 0
    sim_time: NonNeg = 0.0


@message("apprentice.Trajectory", 1)
class Trajectory(Message):
    """The (state, action) pairs inferred so far; ``complete`` once the trajectory has ended, and
    ``end`` says how (protocols.task.TRAJECTORY_ENDS; empty while it is still open, and in
    recordings made before it was observed)."""

    target: RobotName
    steps: Annotated[tuple[TrajectoryStep, ...], Meta(max_length=100_000)]
    complete: bool = False
    episode: Count = 0
    end: Annotated[
        MaybeEnd,
        Meta(
            description="finished (table and hand empty), window (observation closed while the robot went on:"
            " a prefix) or idle (no action for the observer's idle time with debris left); '' while open"
        ),
    ] = ""
    probabilities: Annotated[
        tuple[Annotated[float, Meta(ge=0.0, le=1.0)], ...],
        Meta(
            max_length=100_000,
            description="per step, the posterior of the state it was inferred from (the observer's --source camera);"
            " empty: every step certain (the state source)",
        ),
    ] = ()


# ---------------------------------------------------------------- planner


@message("apprentice.RewardEstimate", 1)
class RewardEstimate(Message):
    """Learned reward weights over protocols.task.FEATURES, and how good they are."""

    weights: Annotated[Reals, Meta(max_length=64)]
    features: Annotated[Texts, Meta(max_length=64)]
    ile: MaybeNan = float("nan")
    policy_divergence_pct: MaybeNan = float("nan")
    policy_divergence_visited_pct: MaybeNan = float("nan")
    strict_divergence_pct: MaybeNan = float("nan")
    iterations: Count = 0
    n_steps: Count = 0
    wall_s: NonNeg = 0.0
    policy: Annotated[
        bytes, Meta(max_length=N_STATES, description="greedy learned policy, one action index per state")
    ] = b""
    episode: Count = 0


@message("apprentice.IrlReply", 1)
class IrlReply(Message):
    """The planner's answer to an ``irl`` request: what it learned, never how good it is (the
    planner does not know the expert's weights; the evaluation scores ``policy`` itself)."""

    ok: bool
    detail: Annotated[Text, Meta(description="why not, when not ok")] = ""
    episode: Annotated[Count, Meta(description="the sim episode of the trajectory learned from")] = 0
    max_debris: Annotated[Count, Meta(description="the trajectory was cut to its first N sorts (0: all)")] = 0
    weights: Annotated[Reals, Meta(max_length=64, description="learned weights over features")] = ()
    features: Annotated[Texts, Meta(max_length=64)] = ()
    policy: Annotated[
        bytes, Meta(max_length=N_STATES, description="greedy learned policy, one action index per state")
    ] = b""
    visited: Annotated[
        tuple[Annotated[int, Meta(ge=0, le=N_STATES - 1)], ...],
        Meta(max_length=N_STATES, description="sorted states of the trajectory learned from"),
    ] = ()
    iterations: Count = 0
    converged: bool = False
    wall_s: NonNeg = 0.0
    n_steps: Count = 0
    n_truncated: Annotated[Count, Meta(description="trajectories that entered IRL as prefixes")] = 0


@message("apprentice.PlannerStatus", 1)
class PlannerStatus(Message):
    """The planner's answer to a ``status`` request."""

    ok: bool
    detail: Annotated[Text, Meta(description="why not, when not ok")] = ""
    trajectories: Annotated[
        tuple[Count, ...], Meta(max_length=100_000, description="episodes with a complete trajectory")
    ] = ()
    learned_episode: Annotated[
        int, Meta(ge=-1, description="episode the reward estimate was learned from (-1: none)")
    ] = -1
    has_counts: bool = False


@message("apprentice.SampleReply", 1)
class SampleReply(Message):
    """The planner's answer to a ``sample`` request: Bayes-adaptive sampling of the interactions."""

    ok: bool
    detail: Annotated[Text, Meta(description="why not, when not ok")] = ""
    episodes: Annotated[tuple[Count, ...], Meta(max_length=100_000, description="checkpoints (episodes sampled)")] = ()
    linf: Annotated[tuple[MaybeNan, ...], Meta(max_length=100_000, description="L-inf error at each checkpoint")] = ()
    transitions: Count = 0
    wall_s: NonNeg = 0.0


@message("apprentice.BestResponseReply", 1)
class BestResponseReply(Message):
    """The planner's answer to a ``best_response`` request (the policy itself is published)."""

    ok: bool
    detail: Annotated[Text, Meta(description="why not, when not ok")] = ""
    iterations: Count = 0
    build_s: NonNeg = 0.0
    solve_s: NonNeg = 0.0
    converged: bool = False


@message("apprentice.TransitionCounts", 1)
class TransitionCounts(Message):
    """Bayes-adaptive progress: L∞ against the true model every 100 episodes."""

    sampler: Annotated[str, Meta(max_length=32)]
    episodes: Annotated[Ints, Meta(max_length=10_000)]
    linf: Annotated[
        tuple[MaybeNan, ...], Meta(max_length=10_000, description="NaN where the true model is unknown (physics)")
    ]
    collision_mean: Annotated[Reals, Meta(max_length=100_000, description="posterior mean P(collision) per cell")] = ()
    wall_s: NonNeg = 0.0
    episode: Count = 0


@message("apprentice.BestResponse", 1)
class BestResponse(Message):
    """π_L over the joint state space: one learner action index per joint state;
    with ``episode`` > 0 the learner uses it in that sim episode only."""

    actions: Annotated[bytes, Meta(max_length=N_JOINT_STATES)]
    iterations: Count = 0
    wall_s: NonNeg = 0.0
    episode: Count = 0


@message("apprentice.TeamPolicy", 1)
class TeamPolicy(Message):
    """A team learner's decomposed best response (``planner/policy/<learner>``): one action index
    per state of its neighbourhood, ``actions[((part_1 * parts + part_2) * parts + ... + part_own) * 2
    + empty]`` - ``neighbours`` in lane order, then the learner itself; a robot's lane-local part is
    ``((y - 1) * 3 + hand) * 2 + arm`` (``parts`` of them: 36 on six rows). With ``episode`` > 0 the
    learner uses it in that sim episode only."""

    learner: RobotName
    neighbours: Annotated[tuple[RobotName, ...], Meta(max_length=2)]
    parts: Annotated[int, Meta(ge=1, le=36)]
    actions: Annotated[bytes, Meta(max_length=36**3 * 2)]
    episode: Count = 0
    wall_s: NonNeg = 0.0
    fallbacks: Annotated[bytes, Meta(max_length=2 * 36**2 * 2 + 36 * 2)] = b""
    """The learner's tables for when a neighbour has no debris left (protocols.team.fallback_layout):
    each over the neighbours still working; empty, the learner acts by ``actions`` alone."""


@message("apprentice.PlannerRequest", 1)
class PlannerRequest(Message):
    """Payload of a planner/request query."""

    command: PlannerCommand
    seed: Count = 0
    max_debris: Annotated[Count, Meta(description="cut the trajectory to the first N debris (0: all)")] = 0
    episode: Annotated[
        Count,
        Meta(
            description="best_response: the sim episode the policy is for (0: any); irl: the expert phase's "
            "episode whose trajectory to learn from (0: the latest)"
        ),
    ] = 0
    target: Annotated[RobotName, Meta(description="irl of a team's planner: which expert ('': the first)")] = ""


# ---------------------------------------------------------------- orchestrator


@message("apprentice.RunPhase", 1)
class RunPhase(Message):
    trial: Count
    phase: Phase
    status: PhaseStatus
    detail: Text = ""
    episode: Annotated[Count, Meta(description="sim episode the phase runs in (expert and team phases)")] = 0


@message("apprentice.TrialResult", 1)
class TrialResult(Message):
    trial: Count
    metrics: Annotated[dict[Text, Real], Meta(max_length=256)]


# ---------------------------------------------------------------- introspection, replay control


KeyText = Annotated[str, Meta(max_length=512)]


@message("apprentice.NodeInfo", 1)
class NodeInfo(Message):
    """A ready service's answer on ``<ns>/nodes/<name>``: who it is, where it runs, what it declared.

    Liveliness tokens say only that a name is alive; ``apprentice node list`` asks this for the
    process behind it (a service that predates it answers nothing and is listed without them)."""

    name: RobotName
    role: Annotated[str, Meta(max_length=64, description="the key table's role of the name; '' if none")] = ""
    pid: Count
    host: Annotated[str, Meta(max_length=256)]
    src: Annotated[str, Meta(max_length=128, description="the _src its publishers stamp")] = ""
    started_ns: Annotated[Count, Meta(description="wall clock when its session opened")] = 0
    tokens: Annotated[tuple[KeyText, ...], Meta(max_length=64)] = ()
    publishes: Annotated[tuple[KeyText, ...], Meta(max_length=256)] = ()
    refused: Annotated[
        dict[KeyText, Count],
        Meta(
            max_length=256,
            description="inputs it refused so far, per key: not from the key owner's session (protocols.sources); "
            "a router, what its ACL denied, per 'subject message flow key'",
        ),
    ] = msgspec.field(default_factory=dict)


if TYPE_CHECKING:
    ReplayOp: TypeAlias = str
    ReplayState: TypeAlias = str
else:
    ReplayOp = Literal["pause", "resume", "seek", "rate", "step", "status"]
    ReplayState = Literal["waiting", "playing", "paused", "ended"]


@message("apprentice.ReplayControl", 1)
class ReplayControl(Message):
    """Payload of a replay/control query (``apprentice replay-ctl``); every op answers a ReplayStatus."""

    op: ReplayOp
    time: Annotated[NonNeg, Meta(description="seek: seconds from the start of the replayed window")] = 0.0
    rate: Annotated[NonNeg, Meta(description="rate: time scale (2 = twice as fast, 0 = as fast as possible)")] = 1.0
    count: Annotated[int, Meta(ge=1, le=1_000_000, description="step: messages to send, then pause again")] = 1


@message("apprentice.ReplayStatus", 1)
class ReplayStatus(Message):
    """Where a replay is: its state, position in the window, rate, and what it has sent; with
    ``ok`` false, the request was refused (``detail`` says why) and nothing changed."""

    ok: bool = True
    detail: Annotated[Text, Meta(description="why not, when not ok")] = ""
    state: ReplayState
    position_s: Annotated[NonNeg, Meta(description="recording time of the next message, from the window's start")]
    duration_s: Annotated[NonNeg, Meta(description="length of the replayed window (recording time)")]
    rate: NonNeg
    sent: Annotated[Count, Meta(description="messages sent since the replay began (all passes)")]
    total: Annotated[Count, Meta(description="messages in the window (one pass)")]
    next_key: Annotated[str, Meta(max_length=512, description="key of the next message; '' at the end")] = ""
    passes: Count = 0


# ---------------------------------------------------------------- test / benchmark


@message("apprentice.Telemetry", 1)
class Telemetry(Message):
    """A 10-field state message for toy services and the wire benchmark."""

    tick: Count
    t: Real
    x: Real
    y: Real
    z: Real
    qx: Real
    qy: Real
    qz: Real
    qw: Real
    label: Annotated[str, Meta(max_length=64)] = ""


ALL_TYPES: tuple[type[Message], ...] = (
    Clock,
    DebrisInfo,
    World,
    Event,
    Events,
    RobotState,
    CameraFrame,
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
    SimStatus,
    ResetReply,
    PlannerStatus,
    SampleReply,
    BestResponseReply,
    AgentAction,
    NodeInfo,
    ReplayControl,
    ReplayStatus,
)
