"""The best response of N robots by decomposition: pair models, a factored value, iterated best response.

**Lane-local states.** No action changes a robot's lane, so a robot's state in a team is its
lane-local single-robot state ``(y, hand, arm, empty)``: ``s = part * 2 + empty`` with ``part =
((y-1)*3 + hand)*2 + arm`` (36 parts, 72 states: the first lane's block of the 216-state model, the
same model in every lane). A world of fewer rows (``rows``, every station row and the start row
within it) is the prefix ``y <= rows`` of that block, closed under every action
(:func:`local_model`).

**Pairs.** Robots in adjacent lanes share stations (:meth:`protocols.team.TeamSpec.pairs`). For a
learner ``i`` and a neighbour ``k`` the *pair model* is today's joint model on lane-local parts:
state ``j = (k_part * P + i_part) * 2 + empty`` (P = 36 parts: 2,592 states), the neighbour on a
fixed policy - an expert's ``pi_k[s_k]``, a learner's current pair policy ``pi_{k|i}[j]`` - and
``i`` choosing; the team's one table (``empty``), the designer interaction penalties and the
expected collision cost in S_I (both at the pickup row), as in
:mod:`services.nodes.planner.best_response`. An expert + learner team's pair model *is* today's
23,328-state joint model restricted to the lanes the robots are in (the other eight lane pairs
never occur): same values, same policy (tests/test_decompose.py).

**Decomposition.** Each learner's policy ranges over its own state and its neighbours'. It is
built from its pair models: ``Q_i(s_i, s_nbrs, a) = Q_solo(s_i, a) + sum_k [Q_{i|k}(s_k, s_i, a) -
Q_solo(s_i, a)]`` - what working alone is worth plus what each neighbour adds or costs (a factored
value function over the interaction graph's edges; with one neighbour it is that pair's best
response, exactly). Learners next to each other coordinate by **iterated best response**
(Gauss-Seidel): learners in order of their distance to the nearest expert each solve their pairs
against their neighbours' current pair policies (an expert's fixed policy; a learner's solo policy
before its first solve), until no pair policy changes or ``max_rounds``. A learner with two
neighbours then **looks ahead**: ``lookahead`` (3) Bellman backups of its factored value in its
neighbourhood model (:func:`.neighbourhood.backups`: the three robots moving independently, as
per-robot 36 x 36 moves along the axes of the value tensor - no transition matrix), its table the
greedy policy of the result. The assumption: interactions are pairwise (each pair collides
independently; a learner neighbour plays its pair policy), a few backups of the factored value fix
what the sum gets wrong, and the table's ``empty`` flag - the team's one coupling beyond pairs - is
modelled in each pair as if only that pair picked. Each learner also gets **fallback tables**
(:meth:`TeamResponse.fallbacks`): its policy without a neighbour that has run out of debris.
docs/decomposition.md has the measurements.

**Exact reference**: :mod:`services.nodes.planner.team_exact` (the whole team's MDP, where it fits).

Pure numpy/scipy, no I/O.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import scipy.sparse as sp

from protocols import task
from protocols.mdp import MDP, VIResult, debris_mdp, expert_policy
from protocols.team import TeamSpec, fallback_layout

from . import bayes, joint, neighbourhood, solve
from .best_response import BestResponse, InteractionConfig, JointMDP, best_response

G = len(task.EMPTY)
DEFAULT_INTERACTION = InteractionConfig()
LANE_STATES = task.N_LANE_PART * G  # 72
LOOKAHEAD = 3
"""Bellman backups of a learner's factored value in its neighbourhood model (docs/decomposition.md)."""


# ---------------------------------------------------------------- the lane-local model


@dataclass(frozen=True, eq=False)
class LocalModel:
    """One robot's lane-local MDP (``S = P * 2`` states, rows ``1..rows``) and what a team needs of it."""

    mdp: MDP
    rows: int
    params: task.TaskParams

    @property
    def n_parts(self) -> int:
        return self.rows * len(task.HAND) * len(task.ARM)

    @property
    def n_states(self) -> int:
        return self.mdp.n_states

    @property
    def at_pickup(self) -> np.ndarray:
        """``at_pickup[part]``: the part is at the pickup row."""
        y = np.arange(self.n_parts) // (len(task.HAND) * len(task.ARM)) + 1
        out: np.ndarray = y == self.params.pickup_row
        return out

    @property
    def start(self) -> int:
        """The lane-local start state (start row, empty hand, arm closed, table full)."""
        return task.state_index(task.start_state(1, self.params))


def local_model(params: task.TaskParams = task.DEFAULT_PARAMS, rows: int | None = None) -> LocalModel:
    """The lane-local model of ``params`` on rows ``1..rows`` (default all 6; fewer rows make a
    small world: every station row and the start row must lie within them)."""
    r = task.ROWS if rows is None else int(rows)
    need = max(params.pickup_row, params.green_row, params.red_row, params.start_row)
    if not need <= r <= task.ROWS:
        raise ValueError(f"rows={r}: a world needs rows {need}..{task.ROWS} for its stations and start row")
    full = debris_mdp(params, lane=1, lanes=1)
    S, A = r * len(task.HAND) * len(task.ARM) * G, task.N_ACTIONS
    T = sp.csr_matrix(full.T[: S * A, :S])
    p0 = np.zeros(S)
    p0[task.state_index(task.start_state(1, params))] = 1.0
    assert full.states is not None
    mdp = MDP(
        T=T,
        phi=full.phi[:S],
        p0=p0,
        gamma=full.gamma,
        action_names=full.action_names,
        feature_names=full.feature_names,
        true_weights=full.true_weights,
        states=full.states[:S],
        weight_bounds=full.weight_bounds,
        idle_action=full.idle_action,
    )
    return LocalModel(mdp, r, params)


def lane_block(policy: np.ndarray, lane: int, loc: LocalModel) -> np.ndarray:
    """A single-robot policy over a world's states (``W * 72``) as the lane-local policy of ``lane``."""
    pol = np.asarray(policy)
    lo = (lane - 1) * LANE_STATES
    out: np.ndarray = pol[lo : lo + loc.n_states].astype(np.int64)
    return out


def solo_policy(loc: LocalModel, weights: np.ndarray) -> np.ndarray:
    """The lane-local policy a robot plays alone under ``weights`` (an expert's: its tie-break)."""
    return solo(loc, weights).policy.astype(np.int64)


def solo(loc: LocalModel, weights: np.ndarray) -> VIResult:
    """:func:`protocols.mdp.expert_policy` of ``loc`` under ``weights``, cached: it does not depend on
    the learned counts, every learner of a team shares the experts' mean weights, and the trials of
    one world re-learn the same weights (a 72-state solve is ~25 ms of value iteration to 1e-8)."""
    return _solo(loc, np.asarray(weights, dtype=float).tobytes())


@functools.lru_cache(maxsize=64)
def _solo(loc: LocalModel, weights: bytes) -> VIResult:
    res = expert_policy(loc.mdp, np.frombuffer(weights, dtype=float))
    for a in (res.V, res.Q, res.policy):
        a.setflags(write=False)  # shared between callers
    return res


# ---------------------------------------------------------------- pairs


@functools.lru_cache(maxsize=8)
def pair_parts(loc: LocalModel) -> tuple[np.ndarray, ...]:
    """``(k_part, i_part, g, s_k, s_i)`` for every pair state ``j = (k_part * P + i_part) * 2 + g``."""
    return joint.joint_parts(loc.n_parts, loc.n_parts, G)


@functools.lru_cache(maxsize=8)
def pair_mask(loc: LocalModel) -> np.ndarray:
    """S_I of a pair: both at the pickup row."""
    k, i, _, _, _ = pair_parts(loc)
    at = loc.at_pickup
    out: np.ndarray = at[k] & at[i]
    return out


@functools.lru_cache(maxsize=8)
def swap_pair(loc: LocalModel) -> np.ndarray:
    """``perm[j]``: the index of pair state ``j`` with the two robots' roles swapped."""
    P = loc.n_parts
    k, i, g, _, _ = pair_parts(loc)
    out: np.ndarray = (i * P + k) * G + g
    return out


def embed_pair(loc: LocalModel, lane_k: int, lane_i: int, lanes: int = task.LANES) -> np.ndarray:
    """``j_full[j]``: each pair state as today's joint index (``task.joint_index``, the first robot
    the expert) with the robots in lanes ``lane_k`` and ``lane_i`` of a ``lanes``-lane world."""
    k, i, g, _, _ = pair_parts(loc)
    n = task.n_robot_parts(lanes)
    out: np.ndarray = (((lane_k - 1) * task.N_LANE_PART + k) * n + (lane_i - 1) * task.N_LANE_PART + i) * G + g
    return out


def action_collision(p_collision: float | Sequence[float]) -> np.ndarray:
    """``p[a]``: the abstract model's P(collision) of a robot's action in S_I (0 for a goto)."""
    sampler = bayes.AbstractSampler(p_collision=p_collision if isinstance(p_collision, float) else tuple(p_collision))
    return np.array([sampler.collision_prob(a) for a in range(task.N_ACTIONS)])


def pair_collision(loc: LocalModel, p_action: np.ndarray, nb_actions: np.ndarray | None) -> np.ndarray:
    """``cp[j, a_i]`` of a pair in S_I under the abstract model: the learner's ``p[a_i]``; against
    a learner neighbour (``nb_actions[j]``, its action) either one's interaction action may
    collide: ``max(p[a_i], p[a_k])``. Experts never cause a collision themselves (they are
    unaware of everyone: the thesis's model)."""
    mask = pair_mask(loc)
    NJ = mask.size
    cp = np.zeros((NJ, task.N_ACTIONS))
    cp[mask] = p_action[None, :]
    if nb_actions is not None:
        cp[mask] = np.maximum(cp[mask], p_action[np.asarray(nb_actions)[mask]][:, None])
    return cp


def pair_mdp(
    loc: LocalModel,
    nb_actions: np.ndarray,
    R_nb: np.ndarray,
    R_i: np.ndarray,
    cp: np.ndarray,
    config: InteractionConfig,
) -> JointMDP:
    """The pair model (module docstring): neighbour on ``nb_actions[j]``, ``i`` choosing, ``cp[j, a_i]``."""
    t0 = time.perf_counter()
    mask = pair_mask(loc)
    if np.any(cp[~mask] != 0.0):
        raise ValueError("collision_prob must be 0 outside S_I")
    T = joint.factored_joint(loc.mdp.T, nb_actions, loc.mdp.T, collision_prob=cp, per_joint=True)
    _, _, _, s_k, s_i = pair_parts(loc)
    R = R_nb[s_k, nb_actions][:, None] + R_i[s_i]
    R[mask, task.PICKUP] += config.pickup_penalty
    R[mask] += config.collision_penalty * cp[mask]
    return JointMDP(T, R, loc.mdp.gamma, mask, time.perf_counter() - t0)


def lift(policy: np.ndarray, loc: LocalModel) -> np.ndarray:
    """A neighbour's single-robot policy as its action in every pair state (``policy[s_k]``)."""
    _, _, _, s_k, _ = pair_parts(loc)
    out: np.ndarray = np.asarray(policy, dtype=np.int64)[s_k]
    return out


# ---------------------------------------------------------------- the decomposition


class CollisionCounts(Protocol):
    """Learned collision probabilities of a team's pairs (:class:`services.nodes.planner.team_bayes.TeamCounts`)."""

    def table(self, pair: tuple[int, int], nb_actions: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class TeamProblem:
    """What a team's best response needs: the team, the lane-local model, each robot's (scaled)
    reward weights, each expert's lane-local policy, and each adjacent pair's collision model.

    ``collision[(i, k)]`` (optional; ``i`` the learner, ``k`` its neighbour): a fixed ``cp[j, a_i]``
    (``j`` with ``k``'s part first), e.g. today's :func:`bayes.collision_table` for an expert
    neighbour. Else ``counts`` (:class:`services.nodes.planner.team_bayes.TeamCounts`, anything with
    ``table((i, k), nb_actions)``) gives it from the learned counts and the neighbour's current
    actions; else the abstract model of ``p_collision``."""

    team: TeamSpec
    loc: LocalModel
    weights: Mapping[int, np.ndarray]
    expert_policies: Mapping[int, np.ndarray]
    config: InteractionConfig = DEFAULT_INTERACTION
    p_collision: float | tuple[float, ...] = 0.95
    collision: Mapping[tuple[int, int], np.ndarray] = field(default_factory=dict)
    counts: CollisionCounts | None = None

    def collision_table(self, i: int, k: int, nb_actions: np.ndarray, p_act: np.ndarray) -> np.ndarray:
        """``cp[j, a_i]`` of learner ``i``'s pair with ``k`` playing ``nb_actions[j]`` (class docstring)."""
        fixed = self.collision.get((i, k))
        if fixed is not None:
            return np.asarray(fixed, dtype=float)
        if self.counts is not None:
            return self.counts.table((i, k), nb_actions)
        return pair_collision(self.loc, p_act, None if self.team.robots[k].is_expert else nb_actions)

    def reward(self, r: int) -> np.ndarray:
        out: np.ndarray = self.loc.mdp.reward(self.weights[r])
        return out


def problem(
    team: TeamSpec,
    expert_weights: Mapping[int, Sequence[float] | np.ndarray] | Sequence[float] | np.ndarray,
    *,
    loc: LocalModel | None = None,
    config: InteractionConfig = DEFAULT_INTERACTION,
    p_collision: float | tuple[float, ...] = 0.95,
    learner_weights: Mapping[int, Sequence[float] | np.ndarray] | None = None,
    expert_policies: Mapping[int, np.ndarray] | None = None,
    counts: CollisionCounts | None = None,
) -> TeamProblem:
    """A :class:`TeamProblem` from the experts' (learned) weights - one vector for every expert,
    or one per expert index. Weights are rescaled by ``config``. A learner's reward is, unless
    ``learner_weights`` says otherwise, the mean of the experts' scaled weights (it works for all
    of them); an expert's policy is, unless given, its solo policy under its weights. Fixed
    collision tables (:attr:`TeamProblem.collision`): ``dataclasses.replace(problem, collision=...)``."""
    loc = local_model() if loc is None else loc
    if isinstance(expert_weights, Mapping):
        ew = {int(i): config.scaled(np.asarray(w, dtype=float)) for i, w in expert_weights.items()}
    else:
        ew = {i: config.scaled(np.asarray(expert_weights, dtype=float)) for i in team.experts}
    missing = [team.names[i] for i in team.experts if i not in ew]
    if missing:
        raise ValueError(f"no weights for expert(s) {', '.join(missing)}")
    weights: dict[int, np.ndarray] = dict(ew)
    mean = np.mean([ew[i] for i in team.experts], axis=0) if team.experts else None
    for i in team.learners:
        if learner_weights is not None and i in learner_weights:
            weights[i] = config.scaled(np.asarray(learner_weights[i], dtype=float))
        else:
            assert mean is not None  # a TeamSpec with learners has an expert
            weights[i] = mean
    pols = {i: solo_policy(loc, weights[i]) for i in team.experts}
    if expert_policies is not None:
        pols.update({int(i): np.asarray(p, dtype=np.int64) for i, p in expert_policies.items()})
    return TeamProblem(team, loc, weights, pols, config, p_collision, {}, counts)


@dataclass(frozen=True, eq=False)
class PairSolution:
    """Learner ``i``'s best response in its pair with ``k``: ``policy[j]``, ``Q[j, a]`` (``j`` with
    ``k``'s part first), build and solve time."""

    i: int
    k: int
    br: BestResponse


@dataclass(frozen=True, eq=False)
class TeamResponse:
    """The decomposed best response: every learner's pair solutions, its solo Q, and the
    iterations it took. :meth:`table` gives a learner's policy over its neighbourhood."""

    problem: TeamProblem
    pairs: dict[tuple[int, int], PairSolution]
    solo_Q: dict[int, np.ndarray]
    rounds: int
    converged: bool
    build_s: float
    solve_s: float
    pair_solves: int
    tables: dict[int, np.ndarray] = field(default_factory=dict)
    """A learner with two neighbours: its policy after the lookahead in its neighbourhood model
    (:func:`.neighbourhood.backups`), over :meth:`table`'s index; others act by their pair models."""

    @property
    def per_learner_s(self) -> float:
        n = max(1, len(self.problem.team.learners))
        return (self.build_s + self.solve_s) / n

    def neighbourhood(self, i: int) -> tuple[int, ...]:
        """Learner ``i``'s neighbourhood in table order (:meth:`protocols.team.TeamSpec.neighbourhood`)."""
        return self.problem.team.neighbourhood(i)

    def actions(self, i: int, parts: Mapping[int, np.ndarray], g: np.ndarray) -> np.ndarray:
        """Learner ``i``'s action at many states: ``parts[r][n]`` the part of robot ``r`` (``i`` and
        each neighbour) and ``g[n]`` the table flag of state ``n``."""
        loc = self.problem.loc
        P = loc.n_parts
        nbrs = self.problem.team.neighbours(i)
        if i in self.tables:
            k1, k2 = nbrs
            t: np.ndarray = self.tables[i][((parts[k1] * P + parts[k2]) * P + parts[i]) * G + g].astype(np.int64)
            return t
        if len(nbrs) == 1:
            k = nbrs[0]
            j = (parts[k] * P + parts[i]) * G + g
            out: np.ndarray = self.pairs[(i, k)].br.policy[j].astype(np.int64)
            return out
        best: np.ndarray = np.argmax(self.factored_Q(i, parts, g), axis=1).astype(np.int64)
        return best

    def factored_Q(self, i: int, parts: Mapping[int, np.ndarray], g: np.ndarray) -> np.ndarray:
        """``Q_solo + sum_k (Q_{i|k} - Q_solo)`` of learner ``i`` at many states (:meth:`actions`)."""
        P = self.problem.loc.n_parts
        q_solo: np.ndarray = self.solo_Q[i][parts[i] * G + g]
        q: np.ndarray = q_solo.copy()
        for k in self.problem.team.neighbours(i):
            q += self.pairs[(i, k)].br.Q[(parts[k] * P + parts[i]) * G + g] - q_solo
        return q

    def fallbacks(self, i: int) -> np.ndarray:
        """Learner ``i``'s fallback tables (:func:`protocols.team.fallback_layout`), concatenated: for
        each set of neighbours with no debris left, its policy without them - its pair policy with
        the one still working, or its solo policy."""
        nbrs = self.problem.team.neighbours(i)
        out = []
        for done, _, size in fallback_layout(len(nbrs), self.problem.loc.n_parts):
            working = [k for b, k in enumerate(nbrs) if not done >> b & 1]
            if working:
                tab = self.pairs[(i, working[0])].br.policy
            else:
                tab = solo(self.problem.loc, self.problem.weights[i]).policy
            assert tab.size == size
            out.append(np.asarray(tab, dtype=np.uint8))
        return np.concatenate(out)

    def table(self, i: int) -> np.ndarray:
        """Learner ``i``'s policy as a uint8 table over its neighbourhood: index
        ``((part_nb1 * P + part_nb2) * P + ... + part_i) * 2 + empty`` (neighbours in lane order,
        then ``i``: :meth:`protocols.team.TeamSpec.policy_index` finds an entry from the robots'
        states). With one expert neighbour that is today's joint layout on lane-local parts."""
        P = self.problem.loc.n_parts
        hood = self.neighbourhood(i)
        n = P ** len(hood) * G
        idx = np.arange(n)
        rest, g = np.divmod(idx, G)
        parts: dict[int, np.ndarray] = {}
        for r in reversed(hood):
            rest, parts[r] = np.divmod(rest, P)
        return self.actions(i, parts, g).astype(np.uint8)


@functools.lru_cache(maxsize=8)
def dense_local(loc: LocalModel) -> np.ndarray:
    """``loc``'s transitions as a dense ``(S, A, S)`` array (72 x 8 x 72 on six rows), read-only."""
    S, A = loc.n_states, task.N_ACTIONS
    out: np.ndarray = loc.mdp.T.toarray().reshape(S, A, S)
    out.setflags(write=False)
    return out


def _warm(jm: JointMDP, prev: BestResponse) -> BestResponse:
    """Policy iteration from the pair's previous policy (an iterated best response changes it
    little between rounds: one or two sparse solves instead of the value-iteration warm-up)."""
    t0 = time.perf_counter()
    res = solve.policy_iteration(jm.T, jm.R, jm.gamma, policy0=prev.policy.astype(np.int64))
    return BestResponse(
        policy=res.policy.astype(np.uint8),
        V=res.V,
        Q=res.Q,
        iterations=res.iterations,
        warmup_sweeps=0,
        converged=res.converged,
        build_s=jm.build_s,
        solve_s=time.perf_counter() - t0,
    )


def _learner_order(team: TeamSpec) -> list[int]:
    """Learners by their lane distance to the nearest expert, then lane order."""

    def dist(i: int) -> int:
        return min(abs(team.robots[i].lane - team.robots[e].lane) for e in team.experts)

    return sorted(team.learners, key=lambda i: (dist(i), i))


def decomposed_best_response(
    prob: TeamProblem, *, max_rounds: int = 8, warmup_tol: float = 100.0, lookahead: int = LOOKAHEAD
) -> TeamResponse:
    """Every learner's best response by decomposition (module docstring): pair models solved
    exactly, learners next to each other by iterated best response to convergence."""
    team, loc, cfg = prob.team, prob.loc, prob.config
    t_build = t_solve = 0.0
    t0 = time.perf_counter()
    p_act = action_collision(prob.p_collision)
    rewards = {r: prob.reward(r) for r in range(team.n)}
    solo_Q: dict[int, np.ndarray] = {}
    current: dict[tuple[int, int], np.ndarray] = {}  # (i, k) -> i's action in pair states j (k first)
    for i in team.learners:
        best = solo(loc, prob.weights[i])
        solo_Q[i] = best.Q
        for k in team.neighbours(i):
            current[(i, k)] = lift(best.policy, loc).take(swap_pair(loc))  # i's solo action, k-first index
    t_build += time.perf_counter() - t0
    swap = swap_pair(loc)
    pairs: dict[tuple[int, int], PairSolution] = {}
    order = _learner_order(team)
    used: dict[tuple[int, int], np.ndarray] = {}  # the neighbour's actions each pair was last solved against
    cps: dict[tuple[int, int], np.ndarray] = {}  # and the collision table it was solved with
    rounds = 0
    converged = False
    n_solves = 0
    while rounds < max_rounds:
        rounds += 1
        changed = False
        for i in order:
            for k in team.neighbours(i):
                if team.robots[k].is_expert and (i, k) in pairs:
                    continue  # against a fixed expert a pair's response never changes
                t1 = time.perf_counter()
                if team.robots[k].is_expert:
                    nb = lift(prob.expert_policies[k], loc)
                else:
                    nb = current[(k, i)][swap]  # k's current action, re-indexed with k's part first
                    if (i, k) in pairs and np.array_equal(used[(i, k)], nb):
                        continue  # the neighbour has not changed: neither has the response
                cp = prob.collision_table(i, k, nb, p_act)
                used[(i, k)] = nb
                cps[(i, k)] = cp
                jm = pair_mdp(loc, nb, rewards[k], rewards[i], cp, cfg)
                t2 = time.perf_counter()
                prev = pairs.get((i, k))
                br = best_response(jm, warmup_tol=warmup_tol) if prev is None else _warm(jm, prev.br)
                t3 = time.perf_counter()
                t_build += t2 - t1
                t_solve += t3 - t2
                n_solves += 1
                new = br.policy.astype(np.int64)
                if (i, k) not in pairs or not np.array_equal(current[(i, k)], new):
                    changed = True
                current[(i, k)] = new
                pairs[(i, k)] = PairSolution(i, k, br)
        if not changed:
            converged = True
            break
    resp = TeamResponse(prob, pairs, solo_Q, rounds, converged, t_build, t_solve, n_solves)
    if lookahead <= 0:
        return resp
    t4 = time.perf_counter()
    tables = _lookahead(resp, current, cps, rewards, lookahead)
    return dataclasses.replace(resp, tables=tables, solve_s=t_solve + time.perf_counter() - t4)


def _lookahead(
    resp: TeamResponse,
    current: Mapping[tuple[int, int], np.ndarray],
    cps: Mapping[tuple[int, int], np.ndarray],
    rewards: Mapping[int, np.ndarray],
    n: int,
) -> dict[int, np.ndarray]:
    """Every learner with two neighbours, one of them an expert: ``n`` backups of its factored value
    in its neighbourhood model (:func:`.neighbourhood.backups`), an expert neighbour on its policy,
    a learner neighbour on its pair policy with this learner (``current``), the pairs' collision
    tables as last solved."""
    prob = resp.problem
    team, loc = prob.team, prob.loc
    P = loc.n_parts
    tables: dict[int, np.ndarray] = {}
    for i in team.learners:
        nbrs = team.neighbours(i)
        if len(nbrs) != 2:
            continue  # one neighbour: the pair model is the learner's whole neighbourhood
        if not any(team.robots[k].is_expert for k in nbrs):
            # two learner neighbours, both on pair policies that wait for this learner: three
            # backups of a bootstrapped value can make waiting look best for all three (a stack
            # trial of four robots livelocked so); such a learner keeps the factored sum
            continue
        movers = []
        for k in nbrs:
            if team.robots[k].is_expert:
                pol_k = np.asarray(prob.expert_policies[k], dtype=np.int64).reshape(P, G)
                act = np.broadcast_to(pol_k[None], (P, P, G))
            else:  # k's pair policy with i: index (part_i * P + part_k) * 2 + g
                act = current[(k, i)].reshape(P, P, G)
            movers.append(neighbourhood.mover(dense_local(loc), act, rewards[k], shared=team.robots[k].is_expert))
        rest, g = np.divmod(np.arange(P**3 * G), G)
        rest, p_i = np.divmod(rest, P)
        p_1, p_2 = np.divmod(rest, P)
        q0 = resp.factored_Q(i, {nbrs[0]: p_1, nbrs[1]: p_2, i: p_i}, g)
        Q = neighbourhood.backups(
            dense_local(loc),
            loc.at_pickup,
            loc.mdp.gamma,
            ((movers[0], cps[(i, nbrs[0])]), (movers[1], cps[(i, nbrs[1])])),
            rewards[i],
            q0,
            prob.config,
            n,
        )
        tables[i] = np.argmax(Q, axis=1).astype(np.uint8)
    return tables
