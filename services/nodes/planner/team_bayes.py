"""Bayes-adaptive interaction counts for a team: one set of Dirichlet counts per pair of robots
that share a station (:meth:`protocols.team.TeamSpec.pairs`), and what is tied across pairs.

**Cells.** Counts are kept per ordered pair ``(i, k)``: learner ``i`` and its neighbour ``k`` (two
learners next to each other are two ordered pairs, one for each one's view). A pair's
interaction space is its S_I (both robots at the pickup row: 6 x 6 (hand, arm) x 2 (empty) = 72
lane-local pair states, :func:`decompose.pair_mask`) x the learner's
interaction action ``a_i`` (A_I, 5) x the neighbour's action ``a_k`` (8: an expert's is its
policy's, a learner's its current pair policy's). The neighbour's action is part of the cell
because, unlike today's one expert, a team has neighbours of different policies - two experts of
other weights, a learner whose policy changes between rounds of the iterated best response - and
a count is evidence about what *both* arms did. Outcomes are (collision, no collision), as in
:mod:`services.nodes.planner.bayes`.

**Tying.** Within a pair (``tie``): ``"none"`` one Beta per cell; ``"actions"`` one per (a_i,
a_k) - the default, exact for the abstract model, whose collision probability depends only on
the actions; ``"action"`` one per a_i (today's learner default, exact for an expert-learner pair
of the abstract model, not for two learners); ``"all"`` one for the pair. **Across pairs**
(``pool_pairs``, default on): a cell's posterior pools that cell's counts from every pair. Every
adjacent pair is the same picture translated (equal lane spacing, an island between the lanes,
the same arms and table), so what one pair's episode says about a (state, a_i, a_k) cell is
evidence for every pair's; what differs between pairs - which cells get visited, which actions
the neighbour plays - is in the cell key, not tied. Counts are always kept per pair and cell;
pooling only happens when the posterior is formed.

**Samplers.** :class:`PairSampler` is the abstract model for a pair with a neighbour whose action
is a function of the pair state (a learner neighbour): ``p(a_i)`` against an expert,
``max(p(a_i), p(a_k))`` between learners. The physics path reuses today's sandbox request for an
expert-learner pair (:func:`from_interaction_counts` turns today's counts into a pair's: the
sandbox's expert lane and learner lane are one adjacent pair, any adjacent pair's physics); a
learner neighbour's pair-dependent policy cannot be sent in today's request (it carries a
216-state expert policy), so learner-learner pairs are sampled in the abstract model.

Pure numpy, no I/O.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from protocols import task

from . import bayes, joint
from .decompose import G, LocalModel, TeamProblem, action_collision, lift, pair_mask, pair_parts, solo_policy

PairTie = Literal["none", "actions", "action", "all"]
PAIR_TIES: tuple[PairTie, ...] = ("none", "actions", "action", "all")
A_I = bayes.INTERACTION_ACTION_INDICES
N_A = task.N_ACTIONS
GOTOS = (task.GOTO_PICKUP, task.GOTO_RED, task.GOTO_GREEN)


@dataclass(frozen=True, eq=False)
class PairSpace:
    """A pair's S_I x A_I x A (neighbour) cells: ``cell = (pos(j) * 5 + pos(a_i)) * 8 + a_k``."""

    loc: LocalModel

    @property
    def states(self) -> np.ndarray:
        """Pair indices of S_I, sorted."""
        out: np.ndarray = np.flatnonzero(pair_mask(self.loc))
        return out

    @property
    def n_cells(self) -> int:
        return int(self.states.size) * len(A_I) * N_A

    def cells(self, j: np.ndarray, a_i: np.ndarray, a_k: np.ndarray) -> np.ndarray:
        """The cells of pair states ``j`` (in S_I) and actions (``a_i`` in A_I); -1 where none."""
        pos = np.full(self.loc.n_parts**2 * G, -1, dtype=np.int64)
        pos[self.states] = np.arange(self.states.size)
        apos = np.full(N_A, -1, dtype=np.int64)
        apos[list(A_I)] = np.arange(len(A_I))
        p, q = pos[np.asarray(j)], apos[np.asarray(a_i)]
        out: np.ndarray = np.where((p >= 0) & (q >= 0), (p * len(A_I) + q) * N_A + np.asarray(a_k), -1)
        return out

    def groups(self, tie: PairTie) -> np.ndarray:
        n = self.n_cells
        a_k = np.arange(n) % N_A
        a_i = (np.arange(n) // N_A) % len(A_I)
        if tie == "none":
            return np.arange(n)
        if tie == "actions":
            return a_i * N_A + a_k
        if tie == "action":
            return a_i
        if tie == "all":
            return np.zeros(n, dtype=np.int64)
        raise ValueError(f"tie={tie!r}: expected one of {PAIR_TIES}")


class TeamCounts:
    """Counts ``counts[pair][cell, o]`` for every adjacent pair of a team, and their posterior."""

    def __init__(
        self,
        loc: LocalModel,
        pairs: Sequence[tuple[int, int]],
        *,
        tie: PairTie = "actions",
        pool_pairs: bool = True,
        prior: Sequence[float] = (1.0, 1.0),
    ) -> None:
        pr = np.asarray(prior, dtype=float)
        if pr.shape != (2,) or pr.min() <= 0.0:
            raise ValueError(f"prior must be 2 positive pseudo-counts (collision, no collision), got {prior!r}")
        self.space = PairSpace(loc)
        self.tie: PairTie = tie
        self.groups = self.space.groups(tie)
        self.pool_pairs = pool_pairs
        self.prior = pr
        self.counts: dict[tuple[int, int], np.ndarray] = {
            (int(i), int(k)): np.zeros((self.space.n_cells, 2)) for i, k in pairs
        }
        self.transitions = dict.fromkeys(self.counts, 0)

    def add(self, pair: tuple[int, int], j: int, a_i: int, a_k: int, collision: bool) -> bool:
        """Count one step of ``pair`` from pair state ``j``; False (ignored) outside S_I x A_I."""
        c = int(self.space.cells(np.array([j]), np.array([a_i]), np.array([a_k]))[0])
        if c < 0:
            return False
        self.counts[pair][c, bayes.COLLISION if collision else bayes.NO_COLLISION] += 1.0
        self.transitions[pair] += 1
        return True

    def posterior(self, pair: tuple[int, int]) -> np.ndarray:
        """``alpha[cell, o]`` of ``pair``: the prior plus the counts of the cell's tie group (of
        every pair with ``pool_pairs``)."""
        cnt = sum(self.counts.values()) if self.pool_pairs else self.counts[pair]
        pooled = np.zeros((int(self.groups.max()) + 1, 2))
        np.add.at(pooled, self.groups, cnt)
        out: np.ndarray = pooled[self.groups] + self.prior
        return out

    def collision_mean(self, pair: tuple[int, int]) -> np.ndarray:
        a = self.posterior(pair)
        out: np.ndarray = a[:, bayes.COLLISION] / a.sum(axis=1)
        return out

    def table(self, pair: tuple[int, int], nb_actions: np.ndarray) -> np.ndarray:
        """``cp[j, a_i]`` for the pair model: the posterior mean of cell ``(j, a_i, nb_actions[j])``
        in S_I x A_I, 0 elsewhere - except a goto with the learner's arm extended, which the
        designer model makes a noop and so gets the noop's probability (as today's
        :func:`bayes.collision_table`)."""
        loc = self.space.loc
        mean = self.collision_mean(pair)
        NJ = loc.n_parts**2 * G
        nb = np.asarray(nb_actions, dtype=np.int64)
        cp = np.zeros((NJ, N_A))
        js = self.space.states
        for a in A_I:
            cp[js, a] = mean[self.space.cells(js, np.full(js.size, a), nb[js])]
        _, i_part, _, _, _ = pair_parts(loc)
        ext = js[i_part[js] % len(task.ARM) == task.ARM_EXTENDED]
        for a in GOTOS:
            cp[ext, a] = cp[ext, task.NOOP]
        return cp


def from_interaction_counts(
    counts: bayes.DirichletCounts, loc: LocalModel, expert_policy: np.ndarray, team: TeamCounts, pair: tuple[int, int]
) -> int:
    """Add today's expert-learner counts (:mod:`services.nodes.planner.bayes`, e.g. from the
    physics sampler's sandbox episodes) to ``pair`` of ``team``: each of today's cells is a pair
    cell with the expert's action ``expert_policy[s_E]`` (216 states). Returns the transitions added."""
    space = counts.space
    added = 0
    for c in range(space.n_cells):
        n_c, n_n = counts.counts[c]
        if n_c == 0 and n_n == 0:
            continue
        js = space.cell_state(c)
        s_e, _ = task.split_joint(js)
        a_e = int(np.asarray(expert_policy)[task.state_index(s_e)])
        j = _pair_index(loc, js)
        cell = int(team.space.cells(np.array([j]), np.array([space.cell_action(c)]), np.array([a_e]))[0])
        team.counts[pair][cell] += (n_c, n_n)
        team.transitions[pair] += int(n_c + n_n)
        added += int(n_c + n_n)
    return added


def _pair_index(loc: LocalModel, js: Sequence[int]) -> int:
    """Today's joint state (9-tuple) as a lane-local pair index (expert first)."""
    e = task.robot_part_index(1, js[1], js[2], js[3])
    lr = task.robot_part_index(1, js[5], js[6], js[7])
    return (e * loc.n_parts + lr) * G + int(js[8])


@dataclass(frozen=True)
class PairSampler:
    """The abstract model for one pair (module docstring): ``nb_actions[j]`` the neighbour's
    action in pair state ``j`` (k first), ``learner_neighbour`` whether it may collide itself."""

    loc: LocalModel
    p_collision: float | tuple[float, ...] = 0.95
    learner_neighbour: bool = False

    def episode(
        self, j0: int, nb_actions: np.ndarray, learner_actions: Sequence[int], rng: np.random.Generator
    ) -> list[tuple[int, int, int, bool]]:
        """Steps ``(j, a_i, a_k, collision)`` from S_I state ``j0``: a collision ends the episode
        (both robots stay), so does leaving S_I or running out of actions."""
        p_act = action_collision(self.p_collision)
        mask = pair_mask(self.loc)
        if not mask[j0]:
            raise ValueError(f"pair state {j0} is not in S_I")
        P = self.loc.n_parts
        succ, prob = joint.padded_outcomes(self.loc.mdp.T)
        out: list[tuple[int, int, int, bool]] = []
        j = int(j0)
        for a_i in learner_actions:
            a_k = int(nb_actions[j])
            p = max(p_act[a_i], p_act[a_k]) if self.learner_neighbour else p_act[a_i]
            hit = bool(rng.random() < p)
            out.append((j, int(a_i), a_k, hit))
            if hit:
                break
            rest, g = divmod(j, G)
            kp, ip = divmod(rest, P)
            rk, ri = (kp * G + g) * N_A + a_k, (ip * G + g) * N_A + int(a_i)
            nk = int(rng.choice(succ[rk], p=prob[rk]))
            ni = int(rng.choice(succ[ri], p=prob[ri]))
            j = ((nk // G) * P + ni // G) * G + max(nk % G, ni % G)
            if not mask[j]:
                break
        return out


@dataclass(frozen=True)
class TeamSampling:
    """What :func:`sample_pairs` did: transitions per pair, wall time, and the L∞ error of every
    pair's posterior mean against the abstract truth (over its cells that a neighbour's policy can reach)."""

    transitions: dict[tuple[int, int], int]
    linf: dict[tuple[int, int], float]
    wall_s: float


def sample_pairs(
    counts: TeamCounts,
    neighbours: Mapping[tuple[int, int], tuple[np.ndarray, bool]],
    rng: np.random.Generator,
    *,
    episodes: int = 1000,
    depth: int = 3,
    p_collision: float | tuple[float, ...] = 0.95,
) -> TeamSampling:
    """Bayes-adaptive sampling of every pair in the abstract model: ``neighbours[pair] =
    (nb_actions[j], learner_neighbour)``; each episode starts at a uniformly drawn S_I state with
    ``depth`` learner actions drawn uniformly from A_I (as :func:`bayes.run_sampling`)."""
    t0 = time.perf_counter()
    states = counts.space.states
    acts = np.asarray(A_I, dtype=np.int64)
    p_act = action_collision(p_collision)
    linf: dict[tuple[int, int], float] = {}
    for pair, (nb, is_learner) in neighbours.items():
        sampler = PairSampler(counts.space.loc, p_collision, is_learner)
        for _ in range(episodes):
            j0 = int(states[rng.integers(states.size)])
            for j, a_i, a_k, hit in sampler.episode(j0, nb, acts[rng.integers(acts.size, size=depth)].tolist(), rng):
                counts.add(pair, j, a_i, a_k, hit)
    for pair, (nb, is_learner) in neighbours.items():
        js = counts.space.states
        nbj = np.asarray(nb)[js]
        mean = counts.collision_mean(pair)
        err = 0.0
        for a in A_I:
            c = counts.space.cells(js, np.full(js.size, a), nbj)
            true = np.maximum(p_act[a], p_act[nbj]) if is_learner else np.full(js.size, p_act[a])
            err = max(err, float(np.max(np.abs(mean[c] - true))))
        linf[pair] = err
    return TeamSampling(dict(counts.transitions), linf, time.perf_counter() - t0)


def neighbours_of(prob: TeamProblem) -> dict[tuple[int, int], tuple[np.ndarray, bool]]:
    """Every ordered pair (learner, neighbour) of ``prob``'s team with the neighbour's actions to
    sample against: an expert's policy, a learner's solo policy (its start in the iterated best
    response; with ``tie="actions"`` the evidence carries over to its later policies, since a
    cell's group is the two actions)."""
    team, loc = prob.team, prob.loc
    out: dict[tuple[int, int], tuple[np.ndarray, bool]] = {}
    for i in team.learners:
        for k in team.neighbours(i):
            pol = prob.expert_policies[k] if team.robots[k].is_expert else solo_policy(loc, prob.weights[k])
            out[(i, k)] = (lift(pol, loc), team.robots[k].is_learner)
    return out


def learn_team(
    prob: TeamProblem,
    *,
    seed: int,
    episodes: int = 1000,
    tie: PairTie = "actions",
    pool_pairs: bool = True,
) -> tuple[TeamCounts, TeamSampling]:
    """Counts for every ordered pair of ``prob``'s team from ``episodes`` abstract episodes each
    (seeded), ready for ``dataclasses.replace(prob, counts=...)``."""
    nbrs = neighbours_of(prob)
    counts = TeamCounts(prob.loc, list(nbrs), tie=tie, pool_pairs=pool_pairs)
    res = sample_pairs(counts, nbrs, np.random.default_rng(seed), episodes=episodes, p_collision=prob.p_collision)
    return counts, res
