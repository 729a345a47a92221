"""A team in the abstract model, quickly: episodes of N robots, the measures a bench and a report
need, and the abstract reference figures of ``apprentice bench team``.

**Episode** (:func:`simulate`). Every robot starts at its lane's start state; experts play their
lane-local policies, learners the decomposed best response's tables
(:meth:`services.nodes.planner.decompose.TeamResponse.table`). Each step, every adjacent pair in
S_I collides with the abstract model's probability (a learner's interaction action against an
expert; either one's between learners; never between experts) and a collided pair stays where it
is; every other robot moves by the designer model, except that the table holds exactly
``n_debris`` debris - a seeded shuffle of ``n_debris // 2`` green and the rest red, dealt one per
successful pickup in a random order among the robots picking that step, as the simulator and
:func:`services.nodes.planner.mdp.demonstration` do - and ``empty`` becomes yes with the last.
The episode ends when the table is empty and every hand is empty (finished), or after
``max_steps`` (a **disaster**: the team is stuck - a deadlock or a livelock of collisions - and
the task is not done).

**Measures** (:class:`Episode`, pure functions of a trajectory): sorts right and wrong, the
steps to finish, collisions, and each robot's discounted return under any weights
(:func:`discounted_return`): each expert's return in its own terms, alone and in the team.

Pure numpy, no I/O.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from protocols import task
from protocols.team import TeamSpec, parse_team

from . import bayes, joint
from . import decompose as D
from . import team_exact as X
from .best_response import InteractionConfig

COMPOSITIONS: dict[str, str] = {
    "team_2": "expert,learner",
    "team_3": "expert,learner,learner",
    "team_4": "expert,learner,learner,learner",
    "team_2e1l": "expert,learner,expert",
}
"""The compositions of the issue: one expert with 1, 2, 3 learners (keyed by team size, as
``apprentice bench team`` names its figures), and two experts with a learner between them."""


@dataclass(frozen=True)
class Episode:
    """One episode: per step each robot's lane-local state and action (``states[t, r]``,
    ``actions[t, r]``), collisions, sorts, and how it ended."""

    states: np.ndarray
    actions: np.ndarray
    collisions: int
    correct: int
    wrong: int
    lost: int
    finished: bool
    steps: int

    @property
    def disaster(self) -> bool:
        return not self.finished


def discounted_return(
    loc: D.LocalModel, weights: Sequence[float] | np.ndarray, states: np.ndarray, actions: np.ndarray
) -> float:
    """``sum_t gamma^t w . phi(s_t, a_t)`` of one robot's trajectory (lane-local state and action
    indices), under ``weights`` (an expert's own, unscaled)."""
    s = np.asarray(states, dtype=np.int64)
    a = np.asarray(actions, dtype=np.int64)
    r = loc.mdp.phi[s, a] @ np.asarray(weights, dtype=float)
    disc = loc.mdp.gamma ** np.arange(s.size)
    return float(np.sum(disc * r))


def team_return(loc: D.LocalModel, weights: Sequence[float] | np.ndarray, ep: Episode) -> float:
    """The whole team's discounted return under ``weights``: every robot's, summed."""
    return sum(discounted_return(loc, weights, ep.states[:, c], ep.actions[:, c]) for c in range(ep.states.shape[1]))


@dataclass(frozen=True, eq=False)
class TeamPolicies:
    """How every robot of a team acts: experts by lane-local policy, learners by table."""

    team: TeamSpec
    loc: D.LocalModel
    experts: Mapping[int, np.ndarray]
    learners: Mapping[int, np.ndarray] = field(default_factory=dict)

    @classmethod
    def of(cls, resp: D.TeamResponse) -> TeamPolicies:
        prob = resp.problem
        return cls(prob.team, prob.loc, dict(prob.expert_policies), {i: resp.table(i) for i in prob.team.learners})

    def act(self, r: int, parts: Sequence[int], g: int) -> int:
        if r in self.experts:
            return int(self.experts[r][parts[r] * 2 + g])
        P = self.loc.n_parts
        idx = 0
        for k in (*self.team.neighbours(r), r):
            idx = idx * P + int(parts[k])
        return int(self.learners[r][idx * 2 + g])


_HA = len(task.HAND) * len(task.ARM)


def _pair_collision(team: TeamSpec, i: int, k: int, acts: Mapping[int, int], p_act: np.ndarray) -> float:
    """The abstract model's P(collision) of an adjacent pair in S_I."""
    li, lk = team.robots[i].is_learner, team.robots[k].is_learner
    if li and lk:
        return float(max(p_act[acts[i]], p_act[acts[k]]))
    if li or lk:
        return float(p_act[acts[i] if li else acts[k]])
    return 0.0


@dataclass(frozen=True)
class StepResult:
    """What one step did: the pairs that collided, the robots that stayed (collided), each
    robot's sort (``"correct"``, ``"wrong"``, ``"lost"``) if it dropped a debris."""

    collided: tuple[tuple[int, int], ...]
    frozen: frozenset[int]
    sorts: dict[int, str]


class TeamWorld:
    """The abstract model of a team (module docstring) as a stepper: ``parts[r]`` each robot's
    lane-local (y, hand, arm), ``g`` the table, ``deck`` the debris left (colours, dealt from the
    end). ``robots`` the robots taking part (default all)."""

    def __init__(
        self,
        team: TeamSpec,
        loc: D.LocalModel,
        rng: np.random.Generator,
        *,
        robots: Sequence[int] | None = None,
        p_collision: float | tuple[float, ...] = 0.95,
    ) -> None:
        self.team, self.loc, self.params, self.rng = team, loc, loc.params, rng
        self.live = list(range(team.n)) if robots is None else sorted(int(r) for r in robots)
        self.p_act = D.action_collision(p_collision)
        self._succ, prob = joint.padded_outcomes(loc.mdp.T)
        self._cum = np.cumsum(prob, axis=1)
        self.pairs = [(i, k) for i, k in team.pairs() if i in self.live and k in self.live]
        n = self.params.n_debris
        self.deck = [task.H_GREEN] * (n // 2) + [task.H_RED] * (n - n // 2)
        rng.shuffle(self.deck)
        self.parts = [loc.start // 2] * team.n
        self.g = task.NOT_EMPTY

    def state(self, r: int) -> int:
        """Robot ``r``'s lane-local single-robot state index."""
        return self.parts[r] * 2 + self.g

    @property
    def finished(self) -> bool:
        """The table is empty and every hand is empty."""
        return self.g == task.IS_EMPTY and all((self.parts[r] // 2) % 3 == task.H_NONE for r in self.live)

    def in_interaction(self, i: int, k: int) -> bool:
        row = self.params.pickup_row
        return self.parts[i] // _HA + 1 == row and self.parts[k] // _HA + 1 == row

    def step(self, acts: Mapping[int, int]) -> StepResult:
        """Every live robot's action at once."""
        p, rng = self.params, self.rng
        collided = tuple(
            (i, k)
            for i, k in self.pairs
            if self.in_interaction(i, k) and rng.random() < _pair_collision(self.team, i, k, acts, self.p_act)
        )
        frozen = frozenset(r for pq in collided for r in pq)
        order = [r for r in self.live if r not in frozen]
        rng.shuffle(order)
        sorts: dict[int, str] = {}
        for r in order:
            a, part = int(acts[r]), self.parts[r]
            y, hand, arm = part // _HA + 1, (part // 2) % 3, part % 2
            if a == task.PICKUP:  # the table's exact deck instead of the designer model's coin
                can = y == p.pickup_row and arm == task.ARM_EXTENDED and hand == task.H_NONE and bool(self.deck)
                if can and rng.random() < p.p_pick:
                    self.parts[r] = task.robot_part_index(1, y, self.deck.pop(), arm)
                continue
            if a == task.DROP and arm == task.ARM_EXTENDED and hand != task.H_NONE:
                sorts[r] = _sort(y, hand, p)
            row = (part * 2 + self.g) * task.N_ACTIONS + a
            k = min(int(np.searchsorted(self._cum[row], rng.random(), side="right")), self._succ.shape[1] - 1)
            self.parts[r] = int(self._succ[row][k]) // 2
        if not self.deck:
            self.g = task.IS_EMPTY
        return StepResult(collided, frozen, sorts)


def _sort(y: int, hand: int, p: task.TaskParams) -> str:
    if y == p.red_row:
        return "correct" if hand == task.H_RED else "wrong"
    if y == p.green_row:
        return "correct" if hand == task.H_GREEN else "wrong"
    return "lost"


def simulate(
    pol: TeamPolicies,
    rng: np.random.Generator,
    *,
    robots: Sequence[int] | None = None,
    p_collision: float | tuple[float, ...] = 0.95,
    max_steps: int = 2000,
) -> Episode:
    """One episode of the team (module docstring); ``robots`` the robots taking part (default all:
    the experts alone are ``team.experts``, in their same lanes)."""
    world = TeamWorld(pol.team, pol.loc, rng, robots=robots, p_collision=p_collision)
    live = world.live
    if any(pol.team.robots[r].is_learner and r not in pol.learners for r in live):
        raise ValueError("a learner without a policy table")
    states: list[list[int]] = []
    actions: list[list[int]] = []
    collisions = 0
    tally = {"correct": 0, "wrong": 0, "lost": 0}
    finished = False
    for _ in range(max_steps):
        if world.finished:
            finished = True
            break
        acts = {r: pol.act(r, world.parts, world.g) for r in live}
        states.append([world.state(r) for r in live])
        actions.append([acts[r] for r in live])
        res = world.step(acts)
        collisions += len(res.collided)
        for kind in res.sorts.values():
            tally[kind] += 1
    st = np.array(states, dtype=np.int64).reshape(-1, len(live))
    ac = np.array(actions, dtype=np.int64).reshape(-1, len(live))
    return Episode(st, ac, collisions, tally["correct"], tally["wrong"], tally["lost"], finished, len(states))


# ---------------------------------------------------------------- the abstract reference


@dataclass(frozen=True)
class CompositionResult:
    """A composition over ``trials`` seeded episodes, against its experts alone on the same seeds."""

    spec: str
    sorted_all_pct: float
    time_ratio: float
    disasters: int
    collisions_mean: float
    expert_return_alone: list[float]
    """Each expert's own discounted return (its weights, its own states and actions), experts alone."""
    expert_return_team: list[float]
    """The same in the team (a learner that takes debris from it lowers this)."""
    team_return_by_expert: list[float]
    """The whole team's return in each expert's terms: every robot's sorts and effort under that
    expert's weights (alone: the experts' together), so ``team >= alone`` is "never worse by the
    expert's own reward"."""
    team_return_by_expert_alone: list[float]
    br_s: float
    br_per_learner_s: float
    br_rounds: int
    value_loss_pct: float | None

    def figures(self, key: str) -> dict[str, float]:
        out = {
            f"{key}_sorted_12_pct": self.sorted_all_pct,
            f"{key}_time_ratio": self.time_ratio,
            f"{key}_disasters": float(self.disasters),
            f"{key}_br_s": self.br_per_learner_s,
            f"{key}_br_total_s": self.br_s,
        }
        if self.value_loss_pct is not None:
            out[f"{key}_br_value_loss_pct"] = self.value_loss_pct
        return out


def evaluate(
    team: TeamSpec,
    *,
    trials: int,
    seed: int,
    weights: Sequence[float] = task.TRUE_WEIGHTS,
    loc: D.LocalModel | None = None,
    p_collision: float = 0.95,
    exact_rows: int | None = 4,
    repeats: int = 3,
) -> CompositionResult:
    """One composition in the abstract model: the decomposed best response (timed), ``trials``
    episodes of the team and of its experts alone on the same seeds, each expert's return in its
    own terms in both, and - where the exact team model fits on a world of ``exact_rows`` rows
    (None: skip) - the value the decomposition loses against it there. The best response's time is
    the fastest of ``repeats`` solves (they are identical)."""
    loc = D.local_model() if loc is None else loc
    w = np.asarray(weights, dtype=float)
    config = D.DEFAULT_INTERACTION
    prob = D.problem(team, w, loc=loc, config=config, p_collision=p_collision)
    br_s = float("inf")
    for _ in range(max(1, repeats)):  # deterministic: the fastest of a few is the least loaded
        t0 = time.perf_counter()
        resp = D.decomposed_best_response(prob)
        br_s = min(br_s, time.perf_counter() - t0)
    pol = TeamPolicies.of(resp)
    full = [simulate(pol, np.random.default_rng([seed, t]), p_collision=p_collision) for t in range(trials)]
    alone = [
        simulate(pol, np.random.default_rng([seed, t]), robots=team.experts, p_collision=p_collision)
        for t in range(trials)
    ]
    n = loc.params.n_debris
    ratios = [f.steps / a.steps for f, a in zip(full, alone, strict=True) if f.finished and a.finished and a.steps]
    e_idx = {r: team.experts.index(r) for r in team.experts}
    ret_team = [
        float(np.mean([discounted_return(loc, w, ep.states[:, r], ep.actions[:, r]) for ep in full]))
        for r in team.experts
    ]
    ret_alone = [
        float(np.mean([discounted_return(loc, w, ep.states[:, e_idx[r]], ep.actions[:, e_idx[r]]) for ep in alone]))
        for r in team.experts
    ]
    by_team = [float(np.mean([team_return(loc, w, ep) for ep in full])) for _ in team.experts]
    by_alone = [float(np.mean([team_return(loc, w, ep) for ep in alone])) for _ in team.experts]
    loss = None
    if exact_rows is not None and team.learners:
        loss = exact_value_loss(team, exact_rows, weights=w, config=config, p_collision=p_collision)
    return CompositionResult(
        spec=team.text(),
        sorted_all_pct=100.0 * float(np.mean([ep.finished and ep.correct == n for ep in full])),
        time_ratio=float(np.mean(ratios)) if ratios else float("nan"),
        disasters=sum(ep.disaster for ep in full),
        collisions_mean=float(np.mean([ep.collisions for ep in full])),
        expert_return_alone=ret_alone,
        expert_return_team=ret_team,
        team_return_by_expert=by_team,
        team_return_by_expert_alone=by_alone,
        br_s=br_s,
        br_per_learner_s=br_s / max(1, len(team.learners)),
        br_rounds=resp.rounds,
        value_loss_pct=loss,
    )


def small_world(rows: int) -> D.LocalModel:
    """A world of ``rows`` rows (>= 3): the pickup table on the top row, green bin on row 2, red on row 1."""
    return D.local_model(task.TaskParams(pickup_row=rows, green_row=2, red_row=1, start_row=rows), rows=rows)


def exact_value_loss(
    team: TeamSpec,
    rows: int,
    *,
    weights: Sequence[float] | np.ndarray = task.TRUE_WEIGHTS,
    config: InteractionConfig = D.DEFAULT_INTERACTION,
    p_collision: float = 0.95,
    max_states: int = 2_000_000,
) -> float | None:
    """The decomposition's value loss (%) against the exact team solve on a world of ``rows``
    rows, or None where the exact model does not fit in ``max_states`` rows."""
    loc = small_world(rows)
    prob = D.problem(team, np.asarray(weights, dtype=float), loc=loc, config=config, p_collision=p_collision)
    try:
        tm = X.team_mdp(prob, max_states=max_states)
    except ValueError:
        return None
    return X.value_loss(D.decomposed_best_response(prob), tm).loss_pct


def reference(
    sizes: Sequence[int] = (2, 3, 4),
    *,
    trials: int = 20,
    seed: int = 0,
    two_experts: bool = True,
    exact_rows: int | None = 4,
) -> tuple[dict[str, float], dict[str, CompositionResult]]:
    """The abstract reference of ``apprentice bench team``: for each team size N (one expert and
    N - 1 learners) and, with ``two_experts``, two experts with a learner between them, the figures
    ``team_N_sorted_12_pct``, ``team_N_time_ratio`` (the team's steps over its experts' alone,
    same seeds), ``team_N_disasters``, ``team_N_br_s`` (decomposed best response, build + solve
    per learner, on the full world) and ``team_N_br_value_loss_pct`` where the exact team solve
    fits (on a world of ``exact_rows`` rows: 4 by default, the largest on which the exact solve of
    1 expert + 2 learners stays near half a minute and a third of a GB; the 6-row world's, measured
    once in ~2 minutes and 1 GB, is in docs/decomposition.md). Also ``team_br_today_s``: today's 23,328-state joint
    best response timed in the same run, the reference the ``br_s`` figures are a ratio to."""
    results: dict[str, CompositionResult] = {}
    figures: dict[str, float] = {}
    keys = [(f"team_{n}", parse_team(",".join(["expert"] + ["learner"] * (n - 1)))) for n in sizes]
    if two_experts:
        keys.append(("team_2e1l", parse_team(COMPOSITIONS["team_2e1l"])))
    for key, team in keys:
        res = evaluate(team, trials=trials, seed=seed, exact_rows=exact_rows)
        results[key] = res
        figures.update(res.figures(key))
    today = min(today_br_s() for _ in range(3))
    figures["team_br_today_s"] = today
    for key, res in results.items():
        figures[f"{key}_br_ratio_vs_today"] = res.br_per_learner_s / today
    return figures, results


def today_br_s() -> float:
    """Build + solve time of today's two-robot joint best response (23,328 states, the abstract
    model's collisions), measured now."""
    from .best_response import best_response, debris_joint_mdp
    from .joint import interaction_mask
    from .mdp import debris_mdp
    from .measures import truth

    mdp = debris_mdp()
    w = np.asarray(task.TRUE_WEIGHTS)
    pol = truth(mdp, w).policy
    cp = np.zeros((task.N_JOINT_STATES, task.N_ACTIONS))
    mask = interaction_mask()
    cp[np.ix_(mask, np.asarray(bayes.INTERACTION_ACTION_INDICES))] = 0.95
    t0 = time.perf_counter()
    best_response(debris_joint_mdp(mdp, pol, w, cp))
    return time.perf_counter() - t0
