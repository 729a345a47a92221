"""Bayes-adaptive transition learning in the interaction space (the thesis's 3.2
and 4.3.3): Dirichlet counts, samplers, random and active sampling, L∞.

**Cells.** S_I is the set of joint states with both robots at the pickup row,
with each robot in its configured lane (``params.expert_lane``,
``params.learner_lane``): 6 (hand, arm) x 6 x 2 (empty) = 72 states. A_I =
``task.INTERACTION_ACTIONS`` (the learner's extend, close, pickup, drop, noop).
A cell is ``(s, a)`` in S_I x A_I: ``cell = position of s in space.states * 5 +
position of a in A_I`` (360 cells). The expert's action in a cell is not a free
variable: it is ``pi_E[s_E]``, its (IRL-derived) policy.

**Outcomes.** A step from a cell ends in a collision or not; without a
collision the next joint state follows the known factorised designer model
(:mod:`services.nodes.planner.joint`), with one the designer's collision successor. So
each cell's count vector is over the two outcomes ``(collision, no_collision)``
and the learned model is ``T_phi(o | s, a) = alpha_o / (alpha_c + alpha_n)``,
the posterior mean of a Dirichlet (here Beta) with prior ``phi_0`` (uniform:
(1, 1) by default).

**Tying** (parameter sharing, an explicit option): ``tie="none"`` - one Dirichlet
per cell (the thesis's literal model; ~3 transitions per cell after 1000
episodes, so per-cell errors stay near 0.1); ``"expert_action"`` - one per
(expert action, learner action) pair; ``"action"`` - one per learner action;
``"all"`` - one for the whole of S_I x A_I, which is what the thesis's true
model states (``Pr(collision | S_I, A_I) = 0.95``). A group's posterior is its
prior (counted once) plus the counts of all its cells. Counts are always kept
per cell; tying only pools them when the posterior is formed, and every
measure is still evaluated at every cell against that cell's own true value.

**L∞** (:func:`linf`): ``max |T_phi - T|`` over every cell and both outcomes -
the comparison of the count vectors with the true collision probability
(thesis table 4.2). :func:`linf_next_state` is the same over the joint
successor states S′ (the mixture of the collision successor and the factorised
no-collision successors); it never exceeds :func:`linf`.

**Samplers** implement :class:`Sampler` (no zenoh here: the physics sampler is a
client of sim_host's sandbox written against this interface). An episode starts
in S_I, plays the given learner actions (d = 3) with the expert on its policy,
and ends at a collision, after the last action, or when the state leaves S_I.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, NamedTuple, Protocol

import numpy as np

from protocols import task

from . import joint

Tie = Literal["none", "expert_action", "action", "all"]
TIES: tuple[Tie, ...] = ("none", "expert_action", "action", "all")
INTERACTION_ACTION_INDICES = tuple(task.action_index(a) for a in task.INTERACTION_ACTIONS)
COLLISION, NO_COLLISION = 0, 1


class Step(NamedTuple):
    """One sampled transition: joint states as 9-tuples, actions as indices into task.ACTIONS."""

    state: tuple[int, ...]
    expert_action: int
    learner_action: int
    next_state: tuple[int, ...]
    collision: bool


class Sampler(Protocol):
    """Runs one episode from ``start_joint_state``: the expert plays ``expert_policy[s_E]`` (216
    action indices), the learner ``learner_actions`` in order; returns the steps taken."""

    def sample_episode(
        self,
        start_joint_state: Sequence[int],
        expert_policy: np.ndarray,
        learner_actions: Sequence[int],
        rng: np.random.Generator,
    ) -> list[Step]: ...


# ---------------------------------------------------------------- the interaction space


@dataclass(frozen=True, eq=False)
class InteractionSpace:
    """S_I (the robots in their configured lanes) x A_I, and the cell indexing."""

    params: task.TaskParams = task.DEFAULT_PARAMS
    actions: tuple[int, ...] = INTERACTION_ACTION_INDICES
    states: np.ndarray = field(init=False, repr=False)
    """``states[i]``: joint index of the i-th S_I state (sorted)."""
    _pos: dict[int, int] = field(init=False, repr=False)
    _apos: dict[int, int] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        p = self.params
        js = sorted(
            task.joint_index((p.expert_lane, p.pickup_row, he, ae, p.learner_lane, p.pickup_row, hl, al, em))
            for he in range(len(task.HAND))
            for ae in range(len(task.ARM))
            for hl in range(len(task.HAND))
            for al in range(len(task.ARM))
            for em in range(len(task.EMPTY))
        )
        object.__setattr__(self, "states", np.array(js, dtype=np.int64))
        object.__setattr__(self, "_pos", {j: i for i, j in enumerate(js)})
        object.__setattr__(self, "_apos", {a: i for i, a in enumerate(self.actions)})

    @property
    def n_states(self) -> int:
        return int(self.states.size)

    @property
    def n_actions(self) -> int:
        return len(self.actions)

    @property
    def n_cells(self) -> int:
        return self.n_states * self.n_actions

    def contains(self, j: Sequence[int]) -> bool:
        return task.joint_index(j) in self._pos

    def cell(self, j: Sequence[int], learner_action: int) -> int | None:
        """The cell of (joint state, learner action), or None outside S_I x A_I."""
        i = self._pos.get(task.joint_index(j))
        k = self._apos.get(int(learner_action))
        return None if i is None or k is None else i * self.n_actions + k

    def cell_state(self, cell: int) -> tuple[int, ...]:
        return task.joint_of(int(self.states[cell // self.n_actions]))

    def cell_action(self, cell: int) -> int:
        return self.actions[cell % self.n_actions]

    def expert_actions(self, expert_policy: np.ndarray) -> np.ndarray:
        """``a_E[cell] = pi_E[s_E]`` of each cell's state."""
        pol = np.asarray(expert_policy, dtype=np.int64)
        a_e = np.array([pol[task.state_index(task.split_joint(task.joint_of(int(j)))[0])] for j in self.states])
        out: np.ndarray = np.repeat(a_e, self.n_actions)
        return out

    def lane_free_key(self, j: Sequence[int]) -> tuple[int, int, int, int, int] | None:
        """(handE, armE, handL, armL, empty) of an S_I state in any lanes (None outside S_I)."""
        if not task.is_interaction(j, self.params):
            return None
        return (int(j[2]), int(j[3]), int(j[6]), int(j[7]), int(j[8]))


def tie_groups(space: InteractionSpace, tie: Tie, expert_policy: np.ndarray | None = None) -> np.ndarray:
    """``group[cell]``: cells that share one Dirichlet (module docstring)."""
    n = space.n_cells
    if tie == "none":
        return np.arange(n)
    if tie == "all":
        return np.zeros(n, dtype=np.int64)
    k = np.arange(n) % space.n_actions
    if tie == "action":
        return k
    if tie == "expert_action":
        if expert_policy is None:
            raise ValueError("tie='expert_action' needs the expert's policy")
        a_e = space.expert_actions(expert_policy)
        _, g = np.unique(a_e * space.n_actions + k, return_inverse=True)
        return np.asarray(g, dtype=np.int64)
    raise ValueError(f"tie={tie!r}: expected one of {TIES}")


class DirichletCounts:
    """Per-cell outcome counts ``counts[cell, o]`` (o = collision, no collision), a prior
    ``phi_0`` per tie group, and the posterior they give."""

    def __init__(
        self,
        space: InteractionSpace,
        *,
        tie: Tie = "none",
        prior: Sequence[float] = (1.0, 1.0),
        expert_policy: np.ndarray | None = None,
    ) -> None:
        pr = np.asarray(prior, dtype=float)
        if pr.shape != (2,) or pr.min() <= 0.0:
            raise ValueError(f"prior must be 2 positive pseudo-counts (collision, no collision), got {prior!r}")
        self.space = space
        self.tie: Tie = tie
        self.prior = pr
        self.groups = tie_groups(space, tie, expert_policy)
        self.n_groups = int(self.groups.max()) + 1
        self.counts = np.zeros((space.n_cells, 2))
        self.transitions = 0

    def update(self, step: Step) -> bool:
        """``phi' = phi + delta``: count one transition; False (ignored) outside S_I x A_I."""
        c = self.space.cell(step.state, step.learner_action)
        if c is None:
            return False
        self.counts[c, COLLISION if step.collision else NO_COLLISION] += 1.0
        self.transitions += 1
        return True

    def update_many(self, steps: Sequence[Step]) -> int:
        return sum(self.update(s) for s in steps)

    def posterior(self) -> np.ndarray:
        """``alpha[cell, o]``: the prior plus the counts pooled over the cell's tie group."""
        pooled = np.zeros((self.n_groups, 2))
        np.add.at(pooled, self.groups, self.counts)
        out: np.ndarray = pooled[self.groups] + self.prior
        return out

    def mean(self) -> np.ndarray:
        """``T_phi(o | cell)`` (n_cells, 2): the posterior mean."""
        a = self.posterior()
        out: np.ndarray = a / a.sum(axis=1, keepdims=True)
        return out

    def collision_mean(self) -> np.ndarray:
        """Posterior mean P(collision) per cell."""
        out: np.ndarray = self.mean()[:, COLLISION]
        return out

    def variance(self) -> np.ndarray:
        """Posterior variance of P(collision) per cell: ``a b / ((a + b)^2 (a + b + 1))``."""
        a = self.posterior()
        n = a.sum(axis=1)
        out: np.ndarray = a[:, 0] * a[:, 1] / (n * n * (n + 1.0))
        return out


def linf(counts: DirichletCounts, true_collision: np.ndarray | float) -> float:
    """``max |T_phi(o | s, a) - T(o | s, a)|`` over every cell and both outcomes."""
    p = np.broadcast_to(np.asarray(true_collision, dtype=float), (counts.space.n_cells,))
    return float(np.max(np.abs(counts.collision_mean() - p)))


def no_collision_factor(
    space: InteractionSpace,
    expert_policy: np.ndarray,
    params: task.TaskParams | None = None,
) -> np.ndarray:
    """``m[cell] = max_{s'} |delta_c(s') - T_nc(s' | s, a)|``: how far the collision successor
    ``c`` is from the factorised no-collision successor distribution ``T_nc``."""
    params = space.params if params is None else params
    a_e = space.expert_actions(expert_policy)
    m = np.zeros(space.n_cells)
    for cell in range(space.n_cells):
        s = space.cell_state(cell)
        outcomes = joint.factorised_successors(s, int(a_e[cell]), space.cell_action(cell), params)
        succ = {ns: p for p, ns in outcomes}
        c = joint.collision_successor(s)
        others = [p for ns, p in succ.items() if ns != c]
        m[cell] = max(1.0 - succ.get(c, 0.0), max(others, default=0.0))
    return m


def linf_next_state(
    counts: DirichletCounts,
    true_collision: np.ndarray | float,
    factor: np.ndarray,
) -> float:
    """L∞ over S_I x A_I x S′ (joint successors): ``T_phi = p_hat delta_c + (1 - p_hat) T_nc``
    against the same mixture with the true p, so ``|T_phi - T| = |p_hat - p| |delta_c - T_nc|``;
    ``factor`` from :func:`no_collision_factor`."""
    p = np.broadcast_to(np.asarray(true_collision, dtype=float), (counts.space.n_cells,))
    return float(np.max(np.abs(counts.collision_mean() - p) * factor))


# ---------------------------------------------------------------- samplers


@dataclass(frozen=True)
class AbstractSampler:
    """The thesis's true model: every learner interaction action in S_I collides with
    ``p_collision`` (a float, or one value per A_I action in INTERACTION_ACTIONS order); a
    collision ends the episode at :func:`joint.collision_successor`; otherwise both robots
    move by the factorised designer model. Learner actions outside A_I (gotos) never collide."""

    params: task.TaskParams = task.DEFAULT_PARAMS
    p_collision: float | tuple[float, ...] = 0.95

    def collision_prob(self, learner_action: int) -> float:
        if isinstance(self.p_collision, tuple):
            if learner_action not in INTERACTION_ACTION_INDICES:
                return 0.0
            return float(self.p_collision[INTERACTION_ACTION_INDICES.index(learner_action)])
        return float(self.p_collision) if learner_action in INTERACTION_ACTION_INDICES else 0.0

    def sample_episode(
        self,
        start_joint_state: Sequence[int],
        expert_policy: np.ndarray,
        learner_actions: Sequence[int],
        rng: np.random.Generator,
    ) -> list[Step]:
        state = joint.collision_successor(start_joint_state)  # validated copy as a 9-tuple
        task.joint_index(state)
        if not task.is_interaction(state, self.params):
            raise ValueError(f"start state {state} is not in S_I (both robots at row {self.params.pickup_row})")
        steps: list[Step] = []
        for a_l in learner_actions:
            a_e = int(expert_policy[task.state_index(task.split_joint(state)[0])])
            if rng.random() < self.collision_prob(int(a_l)):
                steps.append(Step(state, a_e, int(a_l), joint.collision_successor(state), True))
                break
            nxt = joint.sample_factorised(state, a_e, int(a_l), rng, self.params)
            steps.append(Step(state, a_e, int(a_l), nxt, False))
            state = nxt
            if not task.is_interaction(state, self.params):
                break
        return steps

    def true_collision(self, space: InteractionSpace) -> np.ndarray:
        """The true P(collision) of every cell."""
        return np.array([self.collision_prob(space.cell_action(c)) for c in range(space.n_cells)])


# ---------------------------------------------------------------- sampling loop


@dataclass(frozen=True)
class SamplingResult:
    """L∞ after each ``every`` episodes (``episodes[i]`` -> ``linf[i]``, ``linf_next_state[i]``),
    the final counts, transitions counted, wall time (s)."""

    episodes: list[int]
    linf: list[float]
    linf_next_state: list[float]
    counts: DirichletCounts
    transitions: int
    wall_s: float


def choose_active(counts: DirichletCounts, rng: np.random.Generator) -> int:
    """The cell of largest posterior variance, ties broken uniformly with ``rng``."""
    v = counts.variance()
    best = np.flatnonzero(v >= v.max() - 1e-15)
    return int(best[rng.integers(best.size)]) if best.size > 1 else int(best[0])


@dataclass(frozen=True)
class SamplingConfig:
    """How Bayes-adaptive sampling draws its episodes (the thesis's 3.2 and this code's options).

    ``episodes`` in all, each of ``depth`` learner actions; L∞ measured every ``every`` episodes;
    ``tie`` pools cells (:data:`TIES`); ``prior`` the Dirichlet prior (collision, none) per cell;
    ``active`` starts each episode at the cell of largest posterior variance; ``batch`` episodes
    at a time for a sampler that runs them in parallel."""

    episodes: int = 1000
    depth: int = 3
    every: int = 100
    tie: Tie = "none"
    prior: tuple[float, float] = (1.0, 1.0)
    active: bool = False
    batch: int = 1


DEFAULT_SAMPLING = SamplingConfig()


def run_sampling(
    space: InteractionSpace,
    sampler: Sampler,
    expert_policy: np.ndarray,
    rng: np.random.Generator,
    *,
    true_collision: np.ndarray | float,
    config: SamplingConfig = DEFAULT_SAMPLING,
    factor: np.ndarray | None = None,
) -> SamplingResult:
    """Bayes-adaptive sampling: each episode starts at a uniformly drawn S_I state with ``config.depth``
    learner actions drawn uniformly from A_I (``active``: the start state and first action are
    the cell of largest posterior variance, :func:`choose_active`); every step updates the
    counts; L∞ (and, with ``factor``, L∞ over S′) is measured every ``every`` episodes.

    ``batch`` > 1 with a sampler that has ``sample_batch(episodes, expert_policy, rng)`` (the
    physics sampler: one query in flight per sandbox worker) draws that many episodes at once
    and counts them in order; active choices within a batch see the posterior at its start."""
    cfg = config
    episodes, depth, every, active, batch = cfg.episodes, cfg.depth, cfg.every, cfg.active, cfg.batch
    t0 = time.perf_counter()
    counts = DirichletCounts(space, tie=cfg.tie, prior=cfg.prior, expert_policy=expert_policy)
    pol = np.asarray(expert_policy, dtype=np.int64)
    acts = np.asarray(space.actions, dtype=np.int64)
    marks: list[int] = []
    errs: list[float] = []
    errs_s: list[float] = []
    batch_fn = getattr(sampler, "sample_batch", None) if batch > 1 else None
    ep = 0
    while ep < episodes:
        n = min(batch if batch_fn is not None else 1, episodes - ep, every - ep % every)
        plans: list[tuple[tuple[int, ...], list[int]]] = []
        for _ in range(n):
            learner = acts[rng.integers(acts.size, size=depth)].tolist()
            if active:
                c = choose_active(counts, rng)
                start = space.cell_state(c)
                learner[0] = space.cell_action(c)
            else:
                start = task.joint_of(int(space.states[rng.integers(space.n_states)]))
            plans.append((tuple(start), learner))
        if batch_fn is not None:
            results = batch_fn(plans, pol, rng)
        else:
            results = [sampler.sample_episode(s, pol, a, rng) for s, a in plans]
        for steps in results:
            counts.update_many(steps)
        ep += n
        if ep % every == 0:
            marks.append(ep)
            errs.append(linf(counts, true_collision))
            errs_s.append(linf_next_state(counts, true_collision, factor) if factor is not None else float("nan"))
    return SamplingResult(marks, errs, errs_s, counts, counts.transitions, time.perf_counter() - t0)


def collision_table(
    counts: DirichletCounts,
    params: task.TaskParams | None = None,
) -> np.ndarray:
    """``P_hat(collision)[j, a_L]`` over the whole joint space (23,328, 8) for the best response:
    the posterior mean in S_I x A_I, 0 elsewhere - except a learner goto with its arm extended,
    which the designer model makes a noop and so gets the noop's probability. S_I states with the robots in other lanes
    (which a run never visits) take the cell with the same (handE, armE, handL, armL, empty)."""
    space = counts.space
    params = space.params if params is None else params
    mean = counts.collision_mean().reshape(space.n_states, space.n_actions)
    by_key = {space.lane_free_key(task.joint_of(int(j))): i for i, j in enumerate(space.states)}
    out = np.zeros((task.N_JOINT_STATES, task.N_ACTIONS))
    mask = joint.interaction_mask(params)
    gotos = [task.GOTO_PICKUP, task.GOTO_RED, task.GOTO_GREEN]
    noop = list(space.actions).index(task.NOOP) if task.NOOP in space.actions else None
    for j in np.flatnonzero(mask):
        js = task.joint_of(int(j))
        i = by_key[space.lane_free_key(js)]
        out[j, list(space.actions)] = mean[i]
        if noop is not None and js[7] == task.ARM_EXTENDED:
            # With the arm extended a goto does nothing (the designer model): it is a noop with
            # the arm over the table, and risks what a noop risks - not a collision-free wait.
            out[j, gotos] = mean[i, noop]
    return out
