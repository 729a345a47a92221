"""A team: which robots run, their roles and their lanes, and who interacts with whom.

A team is written in lane order, ``"expert,learner,learner"``, one role per robot. Robots take
consecutive lanes from the top: robot ``i`` (0-based) of ``N`` is in lane ``W - i`` of a world of
``W`` lanes, so the default ``"expert,learner"`` on ``W = 3`` puts the expert in lane 3 and the
learner in lane 2 - today's world (:data:`protocols.task.DEFAULT_PARAMS`). ``W`` defaults to
``max(3, N)``: the smallest world that holds the team, never fewer lanes than today's.

Interaction (the MDP's view; the world's geometry follows it): **robots in adjacent lanes share
the stations between them**, and that sharing is the only place they interact - the
Bayes-adaptive collision model is kept per adjacent pair (:meth:`TeamSpec.pairs`). Robots two or
more lanes apart never meet. The debris pool is the team's: one table flag ``empty`` for
everyone (any robot's pickup of the last debris empties it for all).

Validation (one :class:`TeamError` each, naming what is wrong):

* an unknown role (roles are :data:`ROLES`);
* an empty team, or more than :data:`MAX_ROBOTS` robots (the supported team size);
* more robots than lanes (``W < N``), or a world of more than :data:`MAX_LANES` lanes;
* **a learner with no expert to learn from**: a team with learners must have at least one
  expert *somewhere* - a learner learns the experts' rewards from the observer, which watches
  every expert, so it need not stand next to one (``expert,learner,learner`` is valid: the second
  learner works beside the first). A team of experts alone is valid (the baseline a learner
  joining them is measured against).

Pure Python, no numpy: every room parses the same spec.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from .errors import UsageError
from .task import ARM, HAND, LANES, N_LANE_PART, ROWS, State, parse_weights

Role = Literal["expert", "learner"]
EXPERT: Role = "expert"
LEARNER: Role = "learner"
ROLES: tuple[Role, ...] = (EXPERT, LEARNER)
MAX_ROBOTS = 6
"""The largest supported team: the decomposed best response grows linearly with it, the arena and
the run's processes are what bound it."""
MAX_LANES = 6
DEFAULT_TEAM = "expert,learner"


class TeamError(UsageError):
    """A team spec that cannot run: one line that says which robot or number is wrong (exit 2)."""


@dataclass(frozen=True, slots=True)
class TeamRobot:
    """One robot of a team: its name (a key chunk), role and lane (1..W)."""

    name: str
    role: Role
    lane: int

    @property
    def is_expert(self) -> bool:
        return self.role == EXPERT

    @property
    def is_learner(self) -> bool:
        return self.role == LEARNER


@dataclass(frozen=True, slots=True)
class TeamSpec:
    """The robots in lane order (lanes ``W, W-1, ...``) and the world's lane count ``W``.

    Build it with :func:`parse_team` (or :func:`team_of`), which validates it."""

    robots: tuple[TeamRobot, ...]
    lanes: int

    def __post_init__(self) -> None:
        _validate(self.robots, self.lanes)

    @property
    def n(self) -> int:
        return len(self.robots)

    @property
    def roles(self) -> tuple[Role, ...]:
        return tuple(r.role for r in self.robots)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.robots)

    @property
    def experts(self) -> tuple[int, ...]:
        """Indices (lane order) of the experts."""
        return tuple(i for i, r in enumerate(self.robots) if r.is_expert)

    @property
    def learners(self) -> tuple[int, ...]:
        """Indices (lane order) of the learners."""
        return tuple(i for i, r in enumerate(self.robots) if r.is_learner)

    def text(self) -> str:
        """The spec as :func:`parse_team` reads it back (``"expert,learner"``); metrics' ``team_spec``."""
        return ",".join(self.roles)

    def index(self, name: str) -> int:
        for i, r in enumerate(self.robots):
            if r.name == name:
                return i
        raise TeamError(f"team {self.text()!r} has no robot {name!r}; robots: {', '.join(self.names)}")

    def adjacent(self, i: int, k: int) -> bool:
        """Robots ``i`` and ``k`` share stations: their lanes differ by one."""
        return abs(self.robots[i].lane - self.robots[k].lane) == 1

    def pairs(self) -> tuple[tuple[int, int], ...]:
        """Every pair ``(i, k)``, ``i < k``, of robots that share stations (the interaction graph's edges)."""
        return tuple((i, k) for i in range(self.n) for k in range(i + 1, self.n) if self.adjacent(i, k))

    def neighbours(self, i: int) -> tuple[int, ...]:
        """The robots robot ``i`` can interact with, in lane order."""
        return tuple(k for k in range(self.n) if k != i and self.adjacent(i, k))

    def lane_of(self, name: str) -> int:
        return self.robots[self.index(name)].lane

    def neighbourhood(self, i: int) -> tuple[int, ...]:
        """What learner ``i``'s policy ranges over: its neighbours in lane order, then itself."""
        return (*self.neighbours(i), i)

    def policy_size(self, i: int) -> int:
        """Entries of robot ``i``'s neighbourhood policy table: ``36 ** len(neighbourhood) * 2``."""
        return int(N_LANE_PART ** len(self.neighbourhood(i)) * 2)

    def policy_index(self, i: int, states: Sequence[State]) -> int:
        """Where robot ``i``'s action is in its neighbourhood policy table (the planner's
        ``TeamResponse.table``), given every robot's single-robot state ``(x, y, hand, arm,
        empty)`` in lane order: ``((part_nb1 * 36 + part_nb2) * 36 + ... + part_i) * 2 + empty``
        with each ``part = lane_part(state)`` and ``empty`` robot ``i``'s (the team's table). With
        one neighbour, an expert, this is today's joint layout on lane-local parts."""
        if len(states) != self.n:
            raise ValueError(f"policy_index needs {self.n} robot states, got {len(states)}")
        idx = 0
        for r in self.neighbourhood(i):
            idx = idx * N_LANE_PART + lane_part(states[r])
        return idx * 2 + int(states[i][4])


def _validate(robots: Sequence[TeamRobot], lanes: int) -> None:
    n = len(robots)
    if n == 0:
        raise TeamError("team: no robots; name them in lane order, e.g. 'expert,learner'")
    if n > MAX_ROBOTS:
        raise TeamError(f"team: {n} robots, more than the supported team size {MAX_ROBOTS}")
    if not 1 <= lanes <= MAX_LANES:
        raise TeamError(f"team: a world of {lanes} lanes; lanes must be in 1..{MAX_LANES}")
    if n > lanes:
        raise TeamError(f"team: {n} robots do not fit in {lanes} lanes (one robot per lane)")
    for i, r in enumerate(robots):
        if r.role not in ROLES:
            raise TeamError(f"team: robot {i + 1} has unknown role {r.role!r}; roles are {', '.join(ROLES)}")
        if not 1 <= r.lane <= lanes:
            raise TeamError(f"team: robot {r.name!r} is in lane {r.lane}, outside 1..{lanes}")
    if len({r.name for r in robots}) != n:
        raise TeamError(f"team: robot names repeat: {', '.join(r.name for r in robots)}")
    if len({r.lane for r in robots}) != n:
        raise TeamError("team: two robots in one lane")
    if any(r.role == LEARNER for r in robots) and not any(r.role == EXPERT for r in robots):
        raise TeamError("team: a learner has no expert to learn from; add an expert (e.g. 'expert,learner')")


def lane_part(s: Sequence[int]) -> int:
    """A robot's ``(y, hand, arm)`` within its lane, 0..35 (:data:`protocols.task.N_LANE_PART`):
    ``((y-1)*3 + hand)*2 + arm``. No action changes a robot's lane, so this is all a team's policy
    needs of it."""
    y, hand, arm = int(s[1]), int(s[2]), int(s[3])
    if not (1 <= y <= ROWS and 0 <= hand < len(HAND) and 0 <= arm < len(ARM)):
        raise ValueError(f"state {tuple(s)} is not a robot state")
    return ((y - 1) * len(HAND) + hand) * len(ARM) + arm


def robot_names(roles: Sequence[str]) -> tuple[str, ...]:
    """A role that appears once is the robot's name (``expert``, ``learner``: today's names); a
    repeated one is numbered in lane order (``learner1``, ``learner2``)."""
    count = {r: sum(1 for q in roles if q == r) for r in roles}
    seen: dict[str, int] = {}
    out: list[str] = []
    for r in roles:
        seen[r] = seen.get(r, 0) + 1
        out.append(r if count[r] == 1 else f"{r}{seen[r]}")
    return tuple(out)


def team_of(roles: Sequence[str], lanes: int | None = None) -> TeamSpec:
    """The team of ``roles`` in lane order, robot ``i`` in lane ``W - i``; ``W`` default ``max(3, N)``."""
    roles = [str(r) for r in roles]
    for i, r in enumerate(roles):
        if r not in ROLES:
            raise TeamError(f"team: robot {i + 1} has unknown role {r!r}; roles are {', '.join(ROLES)}")
    w = max(LANES, len(roles)) if lanes is None else int(lanes)
    names = robot_names(roles)
    robots = tuple(TeamRobot(name=nm, role=r, lane=w - i) for i, (nm, r) in enumerate(zip(names, roles, strict=True)))  # type: ignore[arg-type]
    return TeamSpec(robots=robots, lanes=w)


def parse_team(text: str, lanes: int | None = None) -> TeamSpec:
    """``"expert,learner,learner"`` (roles in lane order, spaces ignored) as a validated team."""
    if not isinstance(text, str):
        raise TeamError(f"team: expected roles separated by commas, got {text!r}")
    parts = [p.strip().lower() for p in text.split(",")]
    if parts == [""]:
        parts = []
    if any(p == "" for p in parts):
        raise TeamError(f"team {text!r}: an empty role between commas")
    return team_of(parts, lanes)


DEFAULT = parse_team(DEFAULT_TEAM)
"""Today's team: the expert in lane 3, the learner in lane 2, on 3 lanes."""


def expert_weights(
    team: TeamSpec, given: Sequence[str] | None, default: Sequence[float]
) -> dict[str, tuple[float, ...]]:
    """Each expert's reward weights (by name, lane order) from ``--expert-weights`` given zero or more
    times (:func:`protocols.task.parse_weights` checks each set):

    * not given: every expert has ``default``;
    * given once as ``W``: every expert has ``W`` (today's one option for all);
    * given once per expert as ``W``: the experts' weights in lane order;
    * ``NAME=W`` (any number of times, each expert at most once): that expert's weights, the others'
      ``default``.

    Anything else - another count of ``W``, ``NAME=W`` mixed with ``W``, a name that is not an expert
    of the team, an expert named twice - is one :class:`TeamError`."""
    experts = [team.names[i] for i in team.experts]
    base = tuple(float(v) for v in default)
    out = {e: base for e in experts}
    items = list(given or [])
    if not items:
        return out

    def weights(text: str, what: str) -> tuple[float, ...]:
        try:
            return parse_weights(text, what=what)
        except ValueError as e:
            raise TeamError(str(e)) from None

    named = [s for s in items if "=" in s]
    if named and len(named) != len(items):
        raise TeamError("--expert-weights: give every set as NAME=W or none of them (mixed)")
    if named:
        seen: set[str] = set()
        for s in named:
            name, _, text = s.partition("=")
            name = name.strip()
            if name not in experts:
                raise TeamError(
                    f"--expert-weights {name}=...: {name!r} is not an expert of team {team.text()!r} "
                    f"(its experts: {', '.join(experts) or 'none'})"
                )
            if name in seen:
                raise TeamError(f"--expert-weights: {name} is given twice")
            seen.add(name)
            out[name] = weights(text, f"--expert-weights {name}")
        return out
    if len(items) == 1:
        w = weights(items[0], "--expert-weights")
        return {e: w for e in experts}
    if len(items) != len(experts):
        raise TeamError(
            f"--expert-weights given {len(items)} times, but team {team.text()!r} has {len(experts)} "
            f"expert(s) ({', '.join(experts)}): give it once for all, once per expert in lane order, or as NAME=W"
        )
    return {e: weights(s, f"--expert-weights ({e})") for e, s in zip(experts, items, strict=True)}


def fallback_layout(n_neighbours: int, parts: int) -> list[tuple[int, int, int]]:
    """A team learner's fallback tables (``TeamPolicy.fallbacks``), as ``(done, offset, size)``:
    ``done`` a bit mask of the neighbours (bit ``k``: the ``k``-th in lane order) that have no
    debris left to pick (their own ``empty`` is 1 while the learner's is 0 - in a world of several
    tables a neighbour can run out before the learner does), the table's place and its entries. The
    table of mask ``done`` ranges over the *other* neighbours, then the learner:
    ``((part of each working neighbour, in lane order) ..., part_own) * 2 + empty`` - the learner's
    policy as if the done neighbours were gone. Masks 1 .. 2^n - 1 in order; mask 0 is the main table."""
    out = []
    offset = 0
    for done in range(1, 2**n_neighbours):
        working = n_neighbours - bin(done).count("1")
        size = parts ** (working + 1) * 2
        out.append((done, offset, size))
        offset += size
    return out


def fallback_size(n_neighbours: int, parts: int) -> int:
    """Entries of all of a learner's fallback tables (:func:`fallback_layout`)."""
    return sum(size for _, _, size in fallback_layout(n_neighbours, parts))


def neighbourhood_entry(
    neighbours: Sequence[Sequence[int]], own: Sequence[int], parts: int, fallbacks: bool = False
) -> tuple[int, int]:
    """Where a team learner's action is: ``(table, index)`` with ``table`` 0 the main table and
    ``d`` > 0 the fallback of done-mask ``d`` (:func:`fallback_layout`; only with ``fallbacks``),
    ``index`` into that table (``-1``: a part beyond ``parts``, a world of fewer rows). A neighbour is
    done when its own ``empty`` is 1 and the learner's 0."""
    done = 0
    if fallbacks and int(own[4]) == 0:
        for k, s in enumerate(neighbours):
            if int(s[4]) == 1:
                done |= 1 << k
    idx = 0
    for k, s in enumerate(neighbours):
        if done >> k & 1:
            continue
        p = lane_part(s)
        if p >= parts:
            return done, -1
        idx = idx * parts + p
    p = lane_part(own)
    if p >= parts:
        return done, -1
    return done, (idx * parts + p) * 2 + int(own[4])
