"""The task vocabulary: the debris-sorting MDP's variables, actions, features,
state indexing, the designer transition model, and the grid that maps MDP
cells to metres.

Everything here is pure Python (no numpy) so that every process - the
expert's controller, the observer, the planner, the simulator - discretises
and indexes states the same way. Every number is a parameter with
DESIGN.md's default.

Single-robot state ``(x, y, hand, arm, empty)``:

* ``x`` lane 1..W (``W = lanes``, default :data:`LANES` = 3: today's world), ``y`` row 1..6;
* ``hand`` index into :data:`HAND` (none, red, green);
* ``arm`` index into :data:`ARM` (closed, extended);
* ``empty`` index into :data:`EMPTY` (no, yes) - whether the table is empty.

:func:`state_index` is row-major in that order, so
``index = ((((x-1)*6 + (y-1))*3 + hand)*2 + arm)*2 + empty``.

The lane count W is a parameter (``lanes=``) of the indexing and of the MDP
(:func:`protocols.mdp.debris_mdp`): lanes are the slowest index, so a world of
W lanes numbers its first three lanes exactly as today's, and no action
changes a robot's lane - the model of W = 3 is today's, state for state.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

LANES = 3
ROWS = 6
HAND = ("none", "red", "green")
ARM = ("closed", "extended")
EMPTY = ("no", "yes")
ACTIONS = ("goto_pickup", "goto_red", "goto_green", "extend", "close", "pickup", "drop", "noop")
FEATURES = ("red_in_red", "green_in_green", "red_in_green", "green_in_red", "action_penalty")
INTERACTION_ACTIONS = ("extend", "close", "pickup", "drop", "noop")
COLOURS = ("red", "green")

A = {name: i for i, name in enumerate(ACTIONS)}
"""Action name -> index."""
GOTO_PICKUP, GOTO_RED, GOTO_GREEN, EXTEND, CLOSE, PICKUP, DROP, NOOP = range(8)
H_NONE, H_RED, H_GREEN = range(3)
ARM_CLOSED, ARM_EXTENDED = range(2)
NOT_EMPTY, IS_EMPTY = range(2)

N_STATES = LANES * ROWS * len(HAND) * len(ARM) * len(EMPTY)  # 216
N_ACTIONS = len(ACTIONS)
N_FEATURES = len(FEATURES)
N_ROBOT_PART = LANES * ROWS * len(HAND) * len(ARM)  # 108: a robot's part of the joint state
N_JOINT_STATES = N_ROBOT_PART * N_ROBOT_PART * len(EMPTY)  # 23,328
N_LANE_PART = ROWS * len(HAND) * len(ARM)  # 36: a robot's (y, hand, arm) within its lane


def n_states(lanes: int = LANES) -> int:
    """Single-robot states of a world of ``lanes`` lanes (216 for today's 3)."""
    _check_lanes(lanes)
    return lanes * ROWS * len(HAND) * len(ARM) * len(EMPTY)


def n_robot_parts(lanes: int = LANES) -> int:
    """A robot's (x, y, hand, arm) parts in a world of ``lanes`` lanes (108 for today's 3)."""
    _check_lanes(lanes)
    return lanes * N_LANE_PART


def _check_lanes(lanes: int) -> None:
    if int(lanes) != lanes or lanes < 1:
        raise ValueError(f"lanes={lanes} must be a whole number >= 1")


TRUE_WEIGHTS = (10.0, 10.0, -10.0, -10.0, -0.5)
"""DESIGN.md's default expert: the weights of its reward over :data:`FEATURES`. A run's expert may
have others (``apprentice run --expert-weights``); only the expert and the evaluation know them."""
GAMMA = 0.99

END_FINISHED, END_WINDOW, END_IDLE = "finished", "window", "idle"
TRAJECTORY_ENDS = (END_FINISHED, END_WINDOW, END_IDLE)
"""How an observed demonstration ended: the task was finished (table empty, nothing held); the
observation window closed while the expert went on (a cut after N sorts, or the phase ended
first) - the only end that makes it a *prefix*; or the expert went idle (no action for a stated
sim time) with debris left - it stopped, and that is evidence about its reward."""

State = tuple[int, int, int, int, int]
JointState = tuple[int, int, int, int, int, int, int, int, int]


@dataclass(frozen=True, slots=True)
class TaskParams:
    """The designer model's numbers (DESIGN.md defaults)."""

    p_move: float = 0.9
    p_pick: float = 0.9
    p_red: float = 0.5
    n_debris: int = 12
    pickup_row: int = 5
    green_row: int = 3
    red_row: int = 1
    gamma: float = GAMMA
    true_weights: tuple[float, ...] = TRUE_WEIGHTS
    start_row: int = 6
    expert_lane: int = 3
    learner_lane: int = 2

    def __post_init__(self) -> None:
        for name in ("p_move", "p_pick", "p_red"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name}={v} is not a probability")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma={self.gamma} is not in [0, 1]")
        if self.n_debris < 1:
            raise ValueError(f"n_debris={self.n_debris} must be >= 1")
        for name in ("pickup_row", "green_row", "red_row", "start_row"):
            v = getattr(self, name)
            if not 1 <= v <= ROWS:
                raise ValueError(f"{name}={v} is not a row in 1..{ROWS}")
        for name in ("expert_lane", "learner_lane"):
            v = getattr(self, name)
            if not 1 <= v <= LANES:
                raise ValueError(f"{name}={v} is not a lane in 1..{LANES}")
        if len(self.true_weights) != N_FEATURES:
            raise ValueError(f"true_weights needs {N_FEATURES} entries, got {len(self.true_weights)}")

    def station_row(self, action: int) -> int:
        """The row a goto action heads for."""
        if action == GOTO_PICKUP:
            return self.pickup_row
        if action == GOTO_RED:
            return self.red_row
        if action == GOTO_GREEN:
            return self.green_row
        raise ValueError(f"{ACTIONS[action]} is not a goto")


DEFAULT_PARAMS = TaskParams()


def parse_weights(text: str | Sequence[float], *, what: str = "weights") -> tuple[float, ...]:
    """Reward weights over :data:`FEATURES` from ``"RR,GG,RG,GR,AP"`` (or a sequence): exactly
    ``N_FEATURES`` finite numbers, else one ValueError that names ``what`` and says how to fix it."""
    order = ",".join(FEATURES)
    if isinstance(text, str):
        parts = [p.strip() for p in text.split(",")]
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise ValueError(f"{what} {text!r}: expected {N_FEATURES} comma-separated numbers ({order})") from None
    else:
        try:
            values = [float(v) for v in text]
        except (TypeError, ValueError):
            raise ValueError(f"{what} {text!r}: expected {N_FEATURES} numbers ({order})") from None
    if len(values) != N_FEATURES:
        raise ValueError(f"{what}: got {len(values)} value(s), need {N_FEATURES} ({order})")
    bad = [FEATURES[i] for i, v in enumerate(values) if not math.isfinite(v)]
    if bad:
        raise ValueError(f"{what}: {', '.join(bad)} is not a finite number")
    big = [FEATURES[i] for i, v in enumerate(values) if abs(v) > WEIGHT_MAX]
    if big:
        raise ValueError(f"{what}: {', '.join(big)} is outside -{WEIGHT_MAX:g}..{WEIGHT_MAX:g}")
    return tuple(values)


WEIGHT_MAX = 1e6
"""The largest magnitude of a reward weight: a finite float is not enough (1e308 overflows the value
iteration's sums to inf), and an optimal policy does not change with the weights' scale."""
SEED_MAX = 2**63 - 1
"""The largest seed: what the wire's integers hold (msgpack, signed 64 bits) and what every seed
consumer takes; ``apprentice run`` checks ``--seed`` + trials - 1 against it."""


def substeps(control_dt: float, physics_dt: float) -> int:
    """Physics steps per control period; ValueError unless a whole number >= 1."""
    if not (physics_dt > 0 and control_dt > 0):
        raise ValueError("physics_dt and control_dt must be > 0")
    n = control_dt / physics_dt
    if abs(n - round(n)) > 1e-6 or round(n) < 1:
        raise ValueError(f"control_dt={control_dt:g} must be a whole multiple of physics_dt={physics_dt:g}")
    return round(n)


def common_scale(weights: Sequence[float]) -> list[float]:
    """``weights`` divided by their largest magnitude, so every entry is in -1..1 (all zeros stay zeros).
    MaxEnt IRL's weights carry a scale of their own (the fit's temperature): only their direction can be
    compared with the expert's, so learned and true weights are shown side by side on this scale."""
    m = max((abs(float(w)) for w in weights), default=0.0)
    return [float(w) / m if m else 0.0 for w in weights]


def format_weights(weights: Sequence[float]) -> str:
    """``"RR,GG,RG,GR,AP"`` as :func:`parse_weights` reads it back exactly (``repr`` of each float)."""
    return ",".join(repr(float(w)) for w in weights)


# ---------------------------------------------------------------- indexing


def check_state(s: Sequence[int], lanes: int = LANES) -> State:
    """``s`` as a validated state tuple (``x`` in 1..``lanes``), or ValueError naming the variable."""
    if len(s) != 5:
        raise ValueError(f"state needs 5 variables (x, y, hand, arm, empty), got {len(s)}")
    x, y, hand, arm, empty = (int(v) for v in s)
    for name, v, lo, hi in (
        ("x", x, 1, lanes),
        ("y", y, 1, ROWS),
        ("hand", hand, 0, len(HAND) - 1),
        ("arm", arm, 0, len(ARM) - 1),
        ("empty", empty, 0, len(EMPTY) - 1),
    ):
        if not lo <= v <= hi:
            raise ValueError(f"state variable {name}={v} is out of range {lo}..{hi}")
    return (x, y, hand, arm, empty)


def state_index(s: Sequence[int], lanes: int = LANES) -> int:
    x, y, hand, arm, empty = check_state(s, lanes)
    return ((((x - 1) * ROWS + (y - 1)) * len(HAND) + hand) * len(ARM) + arm) * len(EMPTY) + empty


def state_of(index: int, lanes: int = LANES) -> State:
    n = N_STATES if lanes == LANES else n_states(lanes)
    if not 0 <= index < n:
        raise ValueError(f"state index {index} is out of range 0..{n - 1}")
    index, empty = divmod(index, len(EMPTY))
    index, arm = divmod(index, len(ARM))
    index, hand = divmod(index, len(HAND))
    x0, y0 = divmod(index, ROWS)
    return (x0 + 1, y0 + 1, hand, arm, empty)


def all_states(lanes: int = LANES) -> Iterator[State]:
    for i in range(n_states(lanes)):
        yield state_of(i, lanes)


def robot_part_index(x: int, y: int, hand: int, arm: int, lanes: int = LANES) -> int:
    """Index 0..107 (0..W*36-1) of one robot's (x, y, hand, arm)."""
    return state_index((x, y, hand, arm, 0), lanes) // len(EMPTY)


def robot_part_of(index: int, lanes: int = LANES) -> tuple[int, int, int, int]:
    x, y, hand, arm, _ = state_of(index * len(EMPTY), lanes)
    return (x, y, hand, arm)


def joint_index(j: Sequence[int]) -> int:
    """Index 0..23,327 of (xE, yE, handE, armE, xL, yL, handL, armL, empty):
    ``(expert_part * 108 + learner_part) * 2 + empty``."""
    if len(j) != 9:
        raise ValueError(f"joint state needs 9 variables, got {len(j)}")
    e = robot_part_index(j[0], j[1], j[2], j[3])
    lr = robot_part_index(j[4], j[5], j[6], j[7])
    empty = int(j[8])
    if empty not in (0, 1):
        raise ValueError(f"joint state variable empty={empty} is out of range 0..1")
    return (e * N_ROBOT_PART + lr) * len(EMPTY) + empty


def joint_of(index: int) -> JointState:
    if not 0 <= index < N_JOINT_STATES:
        raise ValueError(f"joint state index {index} is out of range 0..{N_JOINT_STATES - 1}")
    rest, empty = divmod(index, len(EMPTY))
    e, lr = divmod(rest, N_ROBOT_PART)
    return (*robot_part_of(e), *robot_part_of(lr), empty)


def split_joint(j: Sequence[int]) -> tuple[State, State]:
    """The expert's and the learner's single-robot states of a joint state."""
    return (
        (int(j[0]), int(j[1]), int(j[2]), int(j[3]), int(j[8])),
        (int(j[4]), int(j[5]), int(j[6]), int(j[7]), int(j[8])),
    )


def is_interaction(j: Sequence[int], params: TaskParams = DEFAULT_PARAMS) -> bool:
    """S_I: both robots at the pickup row."""
    return int(j[1]) == params.pickup_row and int(j[5]) == params.pickup_row


def action_index(name: str) -> int:
    try:
        return A[name]
    except KeyError:
        raise ValueError(f"unknown action {name!r}; expected one of {list(ACTIONS)}") from None


# ---------------------------------------------------------------- designer model


def _goto(s: State, row: int, p_move: float) -> list[tuple[float, State]]:
    """A goto toward ``row``: one row with ``p_move``, else stays; nothing with the arm extended."""
    x, y, hand, arm, empty = s
    if arm == ARM_EXTENDED or y == row:
        return [(1.0, s)]
    step = 1 if row > y else -1
    return [(p_move, (x, y + step, hand, arm, empty)), (1.0 - p_move, s)]


def _pickup(s: State, params: TaskParams) -> list[tuple[float, State]]:
    """A pickup: red or green with ``p_pick`` where it can pick (the last debris empties the table)."""
    x, y, hand, arm, empty = s
    if not (y == params.pickup_row and arm == ARM_EXTENDED and hand == H_NONE and empty == NOT_EMPTY):
        return [(1.0, s)]
    p_last = 1.0 / params.n_debris
    out: list[tuple[float, State]] = []
    for colour, pc in ((H_RED, params.p_red), (H_GREEN, 1.0 - params.p_red)):
        out.append((params.p_pick * pc * (1.0 - p_last), (x, y, colour, arm, NOT_EMPTY)))
        out.append((params.p_pick * pc * p_last, (x, y, colour, arm, IS_EMPTY)))
    out.append((1.0 - params.p_pick, s))
    return out


def transitions(
    s: Sequence[int], a: int, params: TaskParams = DEFAULT_PARAMS, lanes: int = LANES
) -> list[tuple[float, State]]:
    """The designer model T(s, a, .) as (probability, next state) pairs.

    A goto moves one row toward its station with ``p_move``, else stays, and
    does nothing with the arm extended; extend / close set the arm; pickup at
    the pickup row with the arm extended, an empty hand and a non-empty table
    yields red (``p_red``) or green with ``p_pick`` and then sets the table
    empty with probability ``1 / n_debris``; drop with the arm extended empties
    the hand; noop changes nothing. Outcomes with the same next state are merged.
    """
    x, y, hand, arm, empty = check_state(s, lanes)
    out: dict[State, float] = {}

    def add(p: float, ns: State) -> None:
        if p > 0.0:
            out[ns] = out.get(ns, 0.0) + p

    same: State = (x, y, hand, arm, empty)
    if a in (GOTO_PICKUP, GOTO_RED, GOTO_GREEN):
        for p, ns in _goto(same, params.station_row(a), params.p_move):
            add(p, ns)
    elif a == EXTEND:
        add(1.0, (x, y, hand, ARM_EXTENDED, empty))
    elif a == CLOSE:
        add(1.0, (x, y, hand, ARM_CLOSED, empty))
    elif a == PICKUP:
        for p, ns in _pickup(same, params):
            add(p, ns)
    elif a == DROP:
        if arm == ARM_EXTENDED and hand != H_NONE:
            add(1.0, (x, y, H_NONE, arm, empty))
        else:
            add(1.0, same)
    elif a == NOOP:
        add(1.0, same)
    else:
        raise ValueError(f"action index {a} is out of range 0..{N_ACTIONS - 1}")
    return [(p, ns) for ns, p in out.items()]


def features(s: Sequence[int], a: int, params: TaskParams = DEFAULT_PARAMS, lanes: int = LANES) -> tuple[float, ...]:
    """φ(s, a): binary (red_in_red, green_in_green, red_in_green, green_in_red, action_penalty)."""
    _, y, hand, arm, _ = check_state(s, lanes)
    rr = gg = rg = gr = 0.0
    if a == DROP and arm == ARM_EXTENDED and hand != H_NONE:
        if y == params.red_row:
            rr, gr = (1.0, 0.0) if hand == H_RED else (0.0, 1.0)
        elif y == params.green_row:
            gg, rg = (1.0, 0.0) if hand == H_GREEN else (0.0, 1.0)
    penalty = 0.0 if a == NOOP else 1.0
    return (rr, gg, rg, gr, penalty)


def preference(s: Sequence[int]) -> tuple[int, ...]:
    """Action indices in the order an agent prefers them among equally good ones.

    The designer model makes gotos interchangeable on the rows they share (from
    the table, goto_red and goto_green both move one row down), so a tie-break
    decides which one an optimal agent names. This one heads for where it will
    stop: the bin of the held colour, or the table with an empty hand - the
    choice an observer can recover from where the motion ends. Other actions
    follow in index order.
    """
    hand = int(s[2])
    first = GOTO_RED if hand == H_RED else GOTO_GREEN if hand == H_GREEN else GOTO_PICKUP
    return (first, *(a for a in range(N_ACTIONS) if a != first))


def start_state(lane: int, params: TaskParams = DEFAULT_PARAMS) -> State:
    """A robot's start: its lane, ``start_row``, empty hand, arm closed, table full."""
    return (lane, params.start_row, H_NONE, ARM_CLOSED, NOT_EMPTY)


# ---------------------------------------------------------------- metric grid


@dataclass(frozen=True, slots=True)
class Grid:
    """MDP cells in metres (world frame, z up).

    Lane ``x`` runs along +Y at X = ``lane_x[x-1]``; row ``y`` is centred at
    Y = ``row_y0 + (y-1) * row_spacing``. Stations (pickup table, green bin,
    red bin) are islands centred between the two working lanes at their rows,
    so a robot in either working lane reaches them from its side.
    """

    lane_x: tuple[float, ...] = (0.0, 0.9, 1.8)
    row_y0: float = 0.0
    row_spacing: float = 0.8
    station_x: float = 1.35
    islands: tuple[float, ...] = ()
    """X of every station island (a pickup table, a green and a red bin, at their rows) of a team's
    world (:func:`team_grid`), the home island of the top lanes first; empty: the one island at
    ``station_x`` (today's world)."""

    @property
    def island_x(self) -> tuple[float, ...]:
        """Every island's X (``islands``, or ``station_x`` alone)."""
        return self.islands or (self.station_x,)

    def islands_of(self, lane: int) -> tuple[float, ...]:
        """The islands a robot in ``lane`` reaches: those nearer its lane than any other lane is -
        the islands between it and its neighbours - home first (the order of :attr:`island_x`)."""
        x = self.lane_x[lane - 1]
        gap = min((abs(o - x) for i, o in enumerate(self.lane_x) if i != lane - 1), default=math.inf)
        return tuple(s for s in self.island_x if abs(s - x) < gap)

    def home_island(self, lane: int) -> float:
        """The island a robot in ``lane`` faces at a station unless it picks at another: the first
        it reaches (``station_x`` for a lane that reaches none)."""
        got = self.islands_of(lane)
        return got[0] if got else self.station_x

    def reaches_table(self, lane: int, x: float) -> bool:
        """Whether a ball at X = ``x`` on a table is on one a robot in ``lane`` reaches: always in
        a world of one island (today's); else on one of :meth:`islands_of` (a robot's table is
        empty, for its MDP state, when none of the tables it reaches holds debris)."""
        if len(self.island_x) == 1:
            return True
        return any(abs(x - s) <= TABLE_HALF[0] + 0.05 for s in self.islands_of(lane))

    @property
    def walls_x(self) -> tuple[float, float]:
        """Inner faces of the west and east walls: :data:`WALL_X` on today's lanes, else half a
        metre beyond the outer lanes."""
        if self.lane_x == DEFAULT_LANE_X:
            return WALL_X
        return (self.lane_x[0] - WALL_MARGIN, self.lane_x[-1] + WALL_MARGIN)

    def center(self, lane: int, row: int) -> tuple[float, float]:
        if not 1 <= lane <= len(self.lane_x):
            raise ValueError(f"lane {lane} is out of range 1..{len(self.lane_x)}")
        if not 1 <= row <= ROWS:
            raise ValueError(f"row {row} is out of range 1..{ROWS}")
        return (self.lane_x[lane - 1], self.row_y0 + (row - 1) * self.row_spacing)

    def lane_of(self, x: float) -> int:
        best = min(range(len(self.lane_x)), key=lambda i: abs(self.lane_x[i] - x))
        return best + 1

    def row_of(self, y: float) -> int:
        r = math.floor((y - self.row_y0) / self.row_spacing + 0.5) + 1
        return min(max(r, 1), ROWS)

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        return (self.lane_of(x), self.row_of(y))

    def facing_station(self, lane: int, island: float | None = None) -> float:
        """Yaw (rad) a robot in ``lane`` turns to face ``island`` (default its home island)."""
        s = self.home_island(lane) if island is None else island
        return math.pi if self.lane_x[lane - 1] > s else 0.0


DEFAULT_GRID = Grid()
DEFAULT_LANE_X = DEFAULT_GRID.lane_x
LANE_SPACING = 0.9
"""Metres between adjacent lanes of a team's world (today's)."""
WALL_MARGIN = 0.5
"""Metres from an outer lane's centre to its wall (today's)."""


def team_grid(lanes: int, occupied: Sequence[int]) -> Grid:
    """The grid of a world of ``lanes`` lanes, ``LANE_SPACING`` apart from X = 0, whose robots are
    in the lanes ``occupied``: an island midway between every two adjacent occupied lanes (robots in
    adjacent lanes share the stations between them), and for an occupied lane with no occupied
    neighbour the island toward the lane above it (below it, for the top lane), so that every robot
    reaches one. Islands are listed from the top lane down. Today's grid (:data:`DEFAULT_GRID`)
    for 3 lanes whose robots are in lanes 2 and 3, or in one of them."""
    _check_lanes(lanes)
    occ = sorted(set(int(v) for v in occupied))
    for v in occ:
        if not 1 <= v <= lanes:
            raise ValueError(f"lane {v} is out of range 1..{lanes}")
    if lanes == 1:
        raise ValueError("a world of 1 lane has no room for a station island; give it 2 lanes or more")
    pairs = {(a, a + 1) for a in occ if a + 1 in occ}
    for v in occ:
        if not any(v in pr for pr in pairs):
            pairs.add((v, v + 1) if v < lanes else (v - 1, v))
    if lanes == LANES and pairs == {(2, 3)}:
        return DEFAULT_GRID
    lane_x = tuple(round(LANE_SPACING * i, 9) for i in range(lanes))
    islands = tuple(round((lane_x[a - 1] + lane_x[a]) / 2, 9) for a, _ in sorted(pairs, reverse=True))
    return Grid(lane_x=lane_x, station_x=islands[0], islands=islands)


# ---------------------------------------------------------------- footprints
#
# What a picture of the world needs besides the grid, in one place: sim_host.layout builds the
# world from these numbers and services (the Foxglove top view) draw it from them, since
# services may not import sim_host. Metres, world frame, z up.

TABLE_HALF: tuple[float, float] = (0.10, 0.20)
"""Half extents (X, Y) of the pickup table, centred at the pickup row's station."""
TABLE_TOP = 0.34
"""Height of the table top."""
BIN_HALF: tuple[float, float] = (0.12, 0.16)
"""Half extents (X, Y) of each bin, centred at its row's station."""
BIN_RIM = 0.22
"""Height of a bin's rim."""
BASE_RADIUS = 0.177
"""Footprint radius of a robot base (Kobuki: 354 mm diameter)."""
BALL_RADIUS = 0.02
"""Radius of a debris ball."""
MAX_DEBRIS = 12
"""Table capacity: two columns of six slots (sim_host's layout places them; ``apprentice run
--n-debris`` is checked against it at the door, before any service starts)."""
WALL_X: tuple[float, float] = (-0.50, 2.30)
"""Inner faces of the arena's west and east walls."""
WALL_Y: tuple[float, float] = (-0.50, 4.50)
"""Inner faces of the arena's south and north walls."""


# ---------------------------------------------------------------- arm vocabulary

ARM_JOINTS = ("arm_shoulder_pan", "arm_shoulder_lift", "arm_elbow_flex", "arm_wrist_flex")
"""The 4 arm joints, in the order every message lists them."""
ARM_EXTENDED_LIFT = 0.35
"""The arm counts as extended when the shoulder lift leans forward past this (rad)."""


def arm_state(joints: Sequence[float]) -> int:
    """ARM_EXTENDED or ARM_CLOSED from the arm's joint positions (a camera can see this)."""
    if len(joints) < 2:
        raise ValueError("arm_state needs at least the pan and lift joints")
    return ARM_EXTENDED if joints[1] >= ARM_EXTENDED_LIFT else ARM_CLOSED


@dataclass(frozen=True, slots=True)
class Discretiser:
    """Continuous robot state + world -> MDP state, the same for every process."""

    grid: Grid = field(default_factory=Grid)

    def discretise(
        self,
        x: float,
        y: float,
        joints: Sequence[float],
        held_colour: str | None,
        table_empty: bool,
    ) -> State:
        lane, row = self.grid.cell_of(x, y)
        hand = H_NONE if not held_colour else (H_RED if held_colour == "red" else H_GREEN)
        return (lane, row, hand, arm_state(joints), IS_EMPTY if table_empty else NOT_EMPTY)
