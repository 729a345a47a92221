"""The exact team MDP: the reference the decomposed best response is measured against.

The whole team's MDP - every robot's lane-local part (:mod:`services.nodes.planner.decompose`),
the team's table, the experts on their policies, the learners choosing a joint action (``8^L``) -
with each adjacent pair in S_I colliding independently under the abstract model (a collided pair
is frozen for the step, both robots; the others move). It fits in memory on small worlds (fewer
rows, :func:`services.nodes.planner.team_sim.small_world`) and, for three robots, on the real
6-row world. :func:`value_loss` evaluates a decomposed joint policy exactly in it.

Pure numpy/scipy, no I/O.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from protocols import task

from . import joint, solve
from .best_response import BestResponse, JointMDP, best_response
from .decompose import G, LocalModel, TeamProblem, TeamResponse, action_collision


@dataclass(frozen=True, eq=False)
class TeamMDP:
    """The whole team's MDP: state ``t = ((part_0 * P + part_1) * P + ...) * 2 + empty`` (robots in
    lane order), joint learner action ``b`` (first learner slowest), ``T`` (NT * A^L, NT), ``R``."""

    T: sp.csr_matrix
    R: np.ndarray
    gamma: float
    n_parts: int
    n_robots: int
    learners: tuple[int, ...]
    build_s: float

    @property
    def n_states(self) -> int:
        return int(self.R.shape[0])

    def parts(self) -> tuple[dict[int, np.ndarray], np.ndarray]:
        """``parts[r][t]``, ``g[t]`` of every team state."""
        rest, g = np.divmod(np.arange(self.n_states), G)
        out: dict[int, np.ndarray] = {}
        for r in reversed(range(self.n_robots)):
            rest, out[r] = np.divmod(rest, self.n_parts)
        return out, g

    def state(self, parts: Sequence[int], g: int) -> int:
        t = 0
        for p in parts:
            t = t * self.n_parts + int(p)
        return t * G + int(g)


@dataclass(frozen=True, eq=False)
class _Team:
    """Per team state: each robot's part and single-robot state, the table, each pair's S_I."""

    P: int
    N: int
    g: np.ndarray
    part: dict[int, np.ndarray]
    s: dict[int, np.ndarray]
    in_I: dict[tuple[int, int], np.ndarray]


def _team_states(prob: TeamProblem) -> _Team:
    P, N = prob.loc.n_parts, prob.team.n
    rest, g = np.divmod(np.arange(P**N * G), G)
    part: dict[int, np.ndarray] = {}
    for r in reversed(range(N)):
        rest, part[r] = np.divmod(rest, P)
    at = prob.loc.at_pickup
    in_I = {pq: at[part[pq[0]]] & at[part[pq[1]]] for pq in prob.team.pairs()}
    return _Team(P, N, g, part, {r: part[r] * G + g for r in range(N)}, in_I)


def _step_reward(
    prob: TeamProblem, ts: _Team, act: dict[int, np.ndarray], rewards: dict[int, np.ndarray], p_act: np.ndarray
) -> tuple[np.ndarray, dict[tuple[int, int], np.ndarray]]:
    """``R[t]`` of one joint action and each pair's P(collision)[t]: every robot's own reward, the
    expected collision cost of each pair in S_I, a learner's pickup penalty inside any interaction."""
    team, cfg = prob.team, prob.config
    rb = np.zeros(ts.g.size)
    for r in range(ts.N):
        rb += rewards[r][ts.s[r], act[r]]
    cprob: dict[tuple[int, int], np.ndarray] = {}
    for pq, inside in ts.in_I.items():
        i, k = pq
        li, lk = team.robots[i].is_learner, team.robots[k].is_learner
        c = np.zeros(ts.g.size)
        if li and lk:
            c = np.maximum(p_act[act[i]], p_act[act[k]])
        elif li or lk:
            c = p_act[act[i] if li else act[k]]
        cprob[pq] = np.where(inside, c, 0.0)
        rb += cfg.collision_penalty * cprob[pq]
    for r in team.learners:
        inter = np.zeros(ts.g.size, dtype=bool)
        for pq, inside in ts.in_I.items():
            if r in pq:
                inter |= inside
        rb += np.where(inter & (act[r] == task.PICKUP), cfg.pickup_penalty, 0.0)
    return rb, cprob


def _step_transitions(
    ts: _Team,
    act: dict[int, np.ndarray],
    cprob: dict[tuple[int, int], np.ndarray],
    succ: np.ndarray,
    probs: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t, t', p)`` of one joint action: every subset of the pairs collides (independently),
    the robots of a collided pair stay as they are, the others move by the designer model."""
    A = task.N_ACTIONS
    pairs = list(cprob)
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []
    for hit in itertools.product((False, True), repeat=len(pairs)):
        w = np.ones(ts.g.size)
        frozen = np.zeros((ts.N, ts.g.size), dtype=bool)
        for pq, h in zip(pairs, hit, strict=True):
            w = w * (cprob[pq] if h else 1.0 - cprob[pq])
            if h:
                frozen[list(pq)] = True
        e_row = np.flatnonzero(w > 0.0)
        if e_row.size == 0:
            continue
        e_nxt = np.zeros(e_row.size, dtype=np.int64)
        e_g = ts.g[e_row].copy()
        e_p = w[e_row]
        for r in range(ts.N):
            fr = frozen[r, e_row]
            row = ts.s[r][e_row] * A + act[r][e_row]
            sn = np.where(fr[:, None], ts.s[r][e_row][:, None], succ[row])
            pn = probs[row].copy()
            pn[fr] = 0.0
            pn[fr, 0] = 1.0
            pn = pn * e_p[:, None]
            keep = pn > 0.0
            src = np.broadcast_to(np.arange(e_row.size)[:, None], pn.shape)[keep]
            np_, ng = np.divmod(sn[keep], G)
            e_row = e_row[src]
            e_nxt = e_nxt[src] + np_ * ts.P ** (ts.N - 1 - r)
            e_g = np.maximum(e_g[src], ng)
            e_p = pn[keep]
        rows.append(e_row)
        cols.append(e_nxt * G + e_g)
        vals.append(e_p)
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)


def team_mdp(prob: TeamProblem, *, max_states: int = 2_000_000) -> TeamMDP:
    """The exact team MDP of ``prob`` (module docstring); ValueError when ``NT * A^L`` rows exceed
    ``max_states`` (it does not fit: use a world of fewer rows)."""
    t0 = time.perf_counter()
    team, loc = prob.team, prob.loc
    P, A, N = loc.n_parts, task.N_ACTIONS, team.n
    learners = team.learners
    AL = A ** len(learners)
    NT = P**N * G
    if NT * AL > max_states:
        raise ValueError(f"the exact team model: {NT} states x {AL} joint actions is too large (max {max_states} rows)")
    p_act = action_collision(prob.p_collision)
    succ, probs = joint.padded_outcomes(loc.mdp.T)
    ts = _team_states(prob)
    rewards = {r: prob.reward(r) for r in range(N)}
    rows_all: list[np.ndarray] = []
    cols_all: list[np.ndarray] = []
    vals_all: list[np.ndarray] = []
    R = np.zeros((NT, AL))
    for b, combo in enumerate(itertools.product(range(A), repeat=len(learners))):
        act = {r: np.asarray(prob.expert_policies[r])[ts.s[r]] for r in team.experts}
        for r, a in zip(learners, combo, strict=True):
            act[r] = np.full(NT, a, dtype=np.int64)
        R[:, b], cprob = _step_reward(prob, ts, act, rewards, p_act)
        rr, cc, vv = _step_transitions(ts, act, cprob, succ, probs)
        rows_all.append(rr * AL + b)
        cols_all.append(cc)
        vals_all.append(vv)
    T = sp.csr_matrix(
        (np.concatenate(vals_all), (np.concatenate(rows_all), np.concatenate(cols_all))), shape=(NT * AL, NT)
    )
    T.sum_duplicates()
    return TeamMDP(T, R, loc.mdp.gamma, P, N, learners, time.perf_counter() - t0)


def exact_best_response(tm: TeamMDP, *, warmup_tol: float = 100.0) -> BestResponse:
    """The team-optimal joint learner policy of the exact team model (the reference)."""
    jm = JointMDP(tm.T, tm.R, tm.gamma, np.zeros(tm.n_states, dtype=bool), tm.build_s)
    return best_response(jm, warmup_tol=warmup_tol)


def joint_policy(resp: TeamResponse, tm: TeamMDP) -> np.ndarray:
    """The decomposed learners' joint action index at every state of the exact team model."""
    parts, g = tm.parts()
    b = np.zeros(tm.n_states, dtype=np.int64)
    for i in tm.learners:
        b = b * task.N_ACTIONS + resp.actions(i, parts, g)
    return b


def start_state(tm: TeamMDP, loc: LocalModel) -> int:
    """Every robot at its start, the table full."""
    return tm.state([loc.start // G] * tm.n_robots, task.NOT_EMPTY)


@dataclass(frozen=True)
class ValueLoss:
    """The decomposition against the exact solve at the team's start state: the exact optimum,
    the decomposed policy's value in the exact model, the loss in percent of ``|V*|``, and over all
    states the largest loss relative to ``max |V*|``."""

    exact: float
    decomposed: float
    loss_pct: float
    max_loss_pct: float
    exact_s: float


def value_loss(resp: TeamResponse, tm: TeamMDP, exact: BestResponse | None = None) -> ValueLoss:
    """How much value the decomposition loses against the exact team solve (``exact`` if solved)."""
    t0 = time.perf_counter()
    ex = exact_best_response(tm) if exact is None else exact
    exact_s = time.perf_counter() - t0 + tm.build_s if exact is None else ex.solve_s + tm.build_s
    pol = joint_policy(resp, tm)
    V = solve.policy_evaluation(tm.T, tm.R, tm.gamma, pol)
    s0 = start_state(tm, resp.problem.loc)
    v_star, v_d = float(ex.V[s0]), float(V[s0])
    scale = float(np.max(np.abs(ex.V))) or 1.0
    return ValueLoss(
        exact=v_star,
        decomposed=v_d,
        loss_pct=100.0 * (v_star - v_d) / max(abs(v_star), 1e-12),
        max_loss_pct=100.0 * float(np.max(ex.V - V)) / scale,
        exact_s=exact_s,
    )
