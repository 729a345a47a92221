"""The two-robot joint model: factorised transitions, the shared table, the
collision successor, and the joint MDP as sparse arrays.

Joint state ``(xE, yE, handE, armE, xL, yL, handL, armL, empty)`` indexed by
``protocols.task.joint_index``: ``j = (e * 108 + l) * 2 + empty`` with ``e``/``l``
the robots' (x, y, hand, arm) parts (0..107). A robot's single-robot state is
``part * 2 + empty`` (``task.state_index`` has ``empty`` as its last bit), so
``s_E(j) = e * 2 + empty`` and ``s_L(j) = l * 2 + empty``.

Factorised model (outside the interaction, and for the learner's goto actions
inside it): the expert plays ``a_E = pi_E[s_E]``, the learner ``a_L``; each robot
moves by the single-robot designer model ``task.transitions`` on its own state
(its part plus the shared ``empty``); the outcomes are independent, and the
**table is shared**: ``empty' = empty'_E OR empty'_L`` - either robot's pickup
of the last debris empties the table for both, and an empty table stays empty
(a pickup from it does nothing for either robot).

Collision (inside S_I, for the learner's interaction actions, with the
probability the Bayes-adaptive counts estimate): the designer's successor is
the unchanged joint state - both arms jam for the step, nothing moves, nothing
is picked or dropped - and the reward carries the collision penalty
(``best_response.InteractionConfig``).

Pure numpy/scipy; the per-state functions here are for samplers and checks,
the array builder for the best response.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TypeAlias

import numpy as np
import scipy.sparse as sp

from protocols import task

JointState: TypeAlias = tuple[int, int, int, int, int, int, int, int, int]
N_SHARED = len(task.EMPTY)


def _joint(e_part: Sequence[int], l_part: Sequence[int], empty: int) -> JointState:
    return (
        int(e_part[0]),
        int(e_part[1]),
        int(e_part[2]),
        int(e_part[3]),
        int(l_part[0]),
        int(l_part[1]),
        int(l_part[2]),
        int(l_part[3]),
        int(empty),
    )


def factorised_successors(
    j: Sequence[int],
    expert_action: int,
    learner_action: int,
    params: task.TaskParams = task.DEFAULT_PARAMS,
) -> list[tuple[float, JointState]]:
    """``T_E(s_E' | s_E, a_E) x T_L(s_L' | s_L, a_L)`` with the shared table, as (p, joint state)
    pairs (outcomes with the same joint successor merged)."""
    s_e, s_l = task.split_joint(j)
    out: dict[JointState, float] = {}
    for pe, ne in task.transitions(s_e, expert_action, params):
        for pl, nl in task.transitions(s_l, learner_action, params):
            nj = _joint(ne[:4], nl[:4], max(ne[4], nl[4]))
            out[nj] = out.get(nj, 0.0) + pe * pl
    return [(p, s) for s, p in out.items()]


def collision_successor(j: Sequence[int]) -> JointState:
    """The designer's collision outcome: the joint state unchanged (both arms jammed)."""
    return _joint(j[:4], j[4:8], j[8])


def sample_factorised(
    j: Sequence[int],
    expert_action: int,
    learner_action: int,
    rng: np.random.Generator,
    params: task.TaskParams = task.DEFAULT_PARAMS,
) -> JointState:
    """One draw from :func:`factorised_successors`."""
    outcomes = factorised_successors(j, expert_action, learner_action, params)
    p = np.array([q for q, _ in outcomes])
    return outcomes[int(rng.choice(len(outcomes), p=p / p.sum()))][1]


# ---------------------------------------------------------------- arrays


def padded_outcomes(T: sp.csr_matrix) -> tuple[np.ndarray, np.ndarray]:
    """A single-robot ``T`` (S*A, S) as padded outcome lists ``succ[row, k]``, ``prob[row, k]``
    (K = the most successors of any row; padding has prob 0 and succ 0)."""
    T = sp.csr_matrix(T)
    T.sort_indices()
    counts = np.diff(T.indptr)
    K = int(counts.max(initial=1))
    n = T.shape[0]
    succ = np.zeros((n, K), dtype=np.int64)
    prob = np.zeros((n, K))
    rows = np.repeat(np.arange(n), counts)
    pos = np.arange(T.nnz) - np.repeat(T.indptr[:-1], counts)
    succ[rows, pos] = T.indices
    prob[rows, pos] = T.data
    return succ, prob


def joint_parts(n_expert_parts: int, n_learner_parts: int, n_shared: int = N_SHARED) -> tuple[np.ndarray, ...]:
    """For every joint index ``j = (e * n_L + l) * G + g``: ``(e, l, g, s_E, s_L)`` arrays with
    ``s_E = e * G + g`` and ``s_L = l * G + g`` the single-robot state indices."""
    j = np.arange(n_expert_parts * n_learner_parts * n_shared)
    rest, g = np.divmod(j, n_shared)
    e, lp = np.divmod(rest, n_learner_parts)
    return e, lp, g, e * n_shared + g, lp * n_shared + g


def _checked_inputs(
    T_expert: sp.csr_matrix,
    T_learner: sp.csr_matrix,
    expert_policy: Sequence[int] | np.ndarray,
    n_shared: int,
    per_joint: bool,
    collision_prob: np.ndarray | None,
    collision_succ: Sequence[int] | np.ndarray | None,
) -> tuple[int, int, int, int, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """Both joint builders' argument checks and the sizes they derive (one place for both)."""
    S_E = T_expert.shape[1]
    A_E = T_expert.shape[0] // S_E
    S_L = T_learner.shape[1]
    A_L = T_learner.shape[0] // S_L
    G = n_shared
    if S_E % G or S_L % G:
        raise ValueError(f"state counts {S_E}, {S_L} are not multiples of n_shared={G}")
    P_E, P_L = S_E // G, S_L // G
    pol = np.asarray(expert_policy, dtype=np.int64)
    NJ = P_E * P_L * G
    n_pol = NJ if per_joint else S_E
    if pol.shape != (n_pol,) or pol.min(initial=0) < 0 or pol.max(initial=0) >= A_E:
        raise ValueError(f"expert_policy must give one action in 0..{A_E - 1} for each of {n_pol} states")
    _, _, _, s_e, s_l = joint_parts(P_E, P_L, G)
    if collision_prob is not None:
        collision_prob = np.asarray(collision_prob, dtype=float)
        if collision_prob.shape != (NJ, A_L):
            raise ValueError(f"collision_prob must be (S_joint, A_L) = ({NJ}, {A_L}), got {collision_prob.shape}")
        if collision_prob.min() < 0.0 or collision_prob.max() > 1.0:
            raise ValueError("collision_prob must hold probabilities")
    succ_c = np.arange(NJ) if collision_succ is None else np.asarray(collision_succ, dtype=np.int64)
    if succ_c.shape != (NJ,):
        raise ValueError(f"collision_succ must have {NJ} entries")
    return A_E, A_L, G, P_L, NJ, pol, s_e, s_l, collision_prob, succ_c


def factored_joint(
    T_expert: sp.csr_matrix,
    expert_policy: np.ndarray,
    T_learner: sp.csr_matrix,
    *,
    n_shared: int = N_SHARED,
    collision_prob: np.ndarray | None = None,
    collision_succ: np.ndarray | None = None,
    per_joint: bool = False,
) -> sp.csr_matrix:
    """The joint transition matrix ``T[j * A_L + a_L, j']`` (CSR) of an expert fixed to
    ``expert_policy[s_E]`` and a learner choosing ``a_L``; with ``per_joint`` the fixed robot's
    action is ``expert_policy[j]``, one per joint state (a neighbour whose policy sees both robots:
    the other learner of a pair of learners, :mod:`services.nodes.planner.decompose`).

    Single-robot states are ``part * G + g`` with ``g`` a shared variable of ``G =
    n_shared`` values (the table: G = 2); joint states ``(e * n_L + l) * G + g``. The
    robots move independently (``T_expert`` (S_E*A_E, S_E), ``T_learner`` (S_L*A_L,
    S_L)); the shared variable's successor is the larger of the two robots' successors
    (for the table: empty if either robot emptied it - it never refills).
    ``collision_prob[j, a_L]`` (default 0 everywhere) mixes in the collision outcome
    ``collision_succ[j]`` (default: j itself): ``(1 - p) * factorised + p * collision``.

    Built directly in CSR order from the two robots' outcome lists (each row the expert's
    outcomes x the learner's, no padding, no COO sort): the same matrix as
    :func:`factored_joint_reference`, entry for entry and bit for bit (the same products in the
    same order within every row, then the same duplicate summation), 5-10x faster.
    """
    A_E, A_L, G, P_L, NJ, pol, s_e, s_l, collision_prob, succ_c = _checked_inputs(
        T_expert, T_learner, expert_policy, n_shared, per_joint, collision_prob, collision_succ
    )

    Te, Tl = _outcomes(T_expert), _outcomes(T_learner)
    # every joint row r = j * A_L + a: the expert's outcome row and the learner's
    erow = np.repeat(s_e * A_E + (pol if per_joint else pol[s_e]), A_L)
    lrow = (s_l[:, None] * A_L + np.arange(A_L)[None, :]).ravel()
    ne, nl = Te.n[erow], Tl.n[lrow]
    cnt = ne * nl
    total = int(cnt.sum())
    row = np.repeat(np.arange(NJ * A_L), cnt)
    q = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)  # the entry's place in its row
    nl_r = nl[row]
    ke, kl = np.divmod(q, nl_r)  # expert outcome slowest, as the padded (K_E, K_L) layout
    ei = Te.start[erow][row] + ke
    li = Tl.start[lrow][row] + kl
    e_part_n, e_g_n = np.divmod(Te.succ[ei], G)
    l_part_n, l_g_n = np.divmod(Tl.succ[li], G)
    p = Te.prob[ei] * Tl.prob[li]
    nxt = (e_part_n * P_L + l_part_n) * G + np.maximum(e_g_n, l_g_n)
    if collision_prob is not None:
        pc = collision_prob.ravel()  # (NJ * A_L,): row r's probability
        p = p * (1.0 - pc)[row]
        keep = p > 0.0
        hit = pc > 0.0
        # per row: its kept factorised entries, then the collision entry
        n_f = np.bincount(row[keep], minlength=NJ * A_L)
        n_row = n_f + hit
        indptr = np.zeros(NJ * A_L + 1, dtype=np.int64)
        np.cumsum(n_row, out=indptr[1:])
        indices = np.empty(int(indptr[-1]), dtype=np.int64)
        data = np.empty(int(indptr[-1]))
        rk = row[keep]
        pos = indptr[rk] + (np.arange(rk.size) - np.repeat(np.cumsum(n_f) - n_f, n_f))
        indices[pos] = nxt[keep]
        data[pos] = p[keep]
        hr = np.flatnonzero(hit)
        indices[indptr[hr + 1] - 1] = succ_c[hr // A_L]
        data[indptr[hr + 1] - 1] = pc[hr]
    else:
        keep = p > 0.0
        n_row = np.bincount(row[keep], minlength=NJ * A_L)
        indptr = np.zeros(NJ * A_L + 1, dtype=np.int64)
        np.cumsum(n_row, out=indptr[1:])
        indices, data = nxt[keep], p[keep]
    T = sp.csr_matrix((data, indices, indptr), shape=(NJ * A_L, NJ))
    T.sum_duplicates()
    return T


@dataclass(frozen=True, eq=False)
class _Outcomes:
    """A single-robot ``T``'s rows as outcome lists: row ``r``'s ``n[r]`` outcomes start at ``start[r]``
    in ``succ``/``prob`` (explicit zeros dropped, as the padded layout's ``p > 0`` filter does)."""

    n: np.ndarray
    start: np.ndarray
    succ: np.ndarray
    prob: np.ndarray


_OUTCOMES: dict[int, tuple[sp.csr_matrix, _Outcomes]] = {}


def _outcomes(T: sp.csr_matrix) -> _Outcomes:
    """:class:`_Outcomes` of ``T``, cached by identity (the lane-local and single-robot models are
    built once and reused for every joint or pair model)."""
    hit = _OUTCOMES.get(id(T))
    if hit is not None and hit[0] is T:
        return hit[1]
    succ, prob = padded_outcomes(T)
    mask = prob > 0.0
    out = _Outcomes(mask.sum(axis=1), np.concatenate(([0], np.cumsum(mask.sum(axis=1))[:-1])), succ[mask], prob[mask])
    if len(_OUTCOMES) > 16:
        _OUTCOMES.clear()
    _OUTCOMES[id(T)] = (T, out)
    return out


def factored_joint_reference(
    T_expert: sp.csr_matrix,
    expert_policy: np.ndarray,
    T_learner: sp.csr_matrix,
    *,
    n_shared: int = N_SHARED,
    collision_prob: np.ndarray | None = None,
    collision_succ: np.ndarray | None = None,
    per_joint: bool = False,
) -> sp.csr_matrix:
    """The padded-array builder :func:`factored_joint` replaced, kept as its reference: the two give
    the same CSR matrix, entry for entry and bit for bit (tests/test_decompose.py).

    The joint transition matrix ``T[j * A_L + a_L, j']`` (CSR) of an expert fixed to
    ``expert_policy[s_E]`` and a learner choosing ``a_L``; with ``per_joint`` the fixed robot's
    action is ``expert_policy[j]``, one per joint state (a neighbour whose policy sees both robots:
    the other learner of a pair of learners, :mod:`services.nodes.planner.decompose`).

    Single-robot states are ``part * G + g`` with ``g`` a shared variable of ``G =
    n_shared`` values (the table: G = 2); joint states ``(e * n_L + l) * G + g``. The
    robots move independently (``T_expert`` (S_E*A_E, S_E), ``T_learner`` (S_L*A_L,
    S_L)); the shared variable's successor is the larger of the two robots' successors
    (for the table: empty if either robot emptied it - it never refills).
    ``collision_prob[j, a_L]`` (default 0 everywhere) mixes in the collision outcome
    ``collision_succ[j]`` (default: j itself): ``(1 - p) * factorised + p * collision``.
    Vectorised over all joint states (one pass per learner action).
    """
    A_E, A_L, G, P_L, NJ, pol, s_e, s_l, collision_prob, succ_c = _checked_inputs(
        T_expert, T_learner, expert_policy, n_shared, per_joint, collision_prob, collision_succ
    )

    e_succ, e_prob = padded_outcomes(T_expert)
    l_succ, l_prob = padded_outcomes(T_learner)
    erow = s_e * A_E + (pol if per_joint else pol[s_e])
    eN, eP = e_succ[erow], e_prob[erow]  # (NJ, K_E)
    e_part_n, e_g_n = np.divmod(eN, G)
    rows_all: list[np.ndarray] = []
    cols_all: list[np.ndarray] = []
    vals_all: list[np.ndarray] = []
    for a in range(A_L):
        lrow = s_l * A_L + a
        lN, lPr = l_succ[lrow], l_prob[lrow]  # (NJ, K_L)
        l_part_n, l_g_n = np.divmod(lN, G)
        p = eP[:, :, None] * lPr[:, None, :]
        nxt = (e_part_n[:, :, None] * P_L + l_part_n[:, None, :]) * G + np.maximum(e_g_n[:, :, None], l_g_n[:, None, :])
        if collision_prob is not None:
            pc = collision_prob[:, a]
            p = p * (1.0 - pc)[:, None, None]
        row = np.broadcast_to((np.arange(NJ) * A_L + a)[:, None, None], p.shape)
        keep = p > 0.0
        rows_all.append(row[keep])
        cols_all.append(nxt[keep])
        vals_all.append(p[keep])
        if collision_prob is not None:
            hit = np.flatnonzero(collision_prob[:, a] > 0.0)
            rows_all.append(hit * A_L + a)
            cols_all.append(succ_c[hit])
            vals_all.append(collision_prob[hit, a])
    T = sp.csr_matrix(
        (np.concatenate(vals_all), (np.concatenate(rows_all), np.concatenate(cols_all))),
        shape=(NJ * A_L, NJ),
    )
    T.sum_duplicates()
    return T


def joint_reward(
    R_expert: np.ndarray,
    expert_policy: np.ndarray,
    R_learner: np.ndarray,
    *,
    n_expert_parts: int,
    n_learner_parts: int,
    n_shared: int = N_SHARED,
) -> np.ndarray:
    """``R[j, a_L] = R_E[s_E, pi_E(s_E)] + R_L[s_L, a_L]`` (S_joint, A_L): the sum of both
    robots' (learned) single-robot rewards."""
    _, _, _, s_e, s_l = joint_parts(n_expert_parts, n_learner_parts, n_shared)
    pol = np.asarray(expert_policy, dtype=np.int64)
    r_e = R_expert[np.arange(R_expert.shape[0]), pol]
    out: np.ndarray = r_e[s_e][:, None] + R_learner[s_l]
    return out


def interaction_mask(params: task.TaskParams = task.DEFAULT_PARAMS) -> np.ndarray:
    """``mask[j]``: joint state ``j`` is in S_I (both robots at the pickup row), (23,328,) bool."""
    e, lp, _, _, _ = joint_parts(task.N_ROBOT_PART, task.N_ROBOT_PART)
    # part index = ((x-1)*6 + (y-1))*6 + hand*2 + arm  ->  y - 1 = (part // 6) % 6
    ye = (e // (len(task.HAND) * len(task.ARM))) % task.ROWS + 1
    yl = (lp // (len(task.HAND) * len(task.ARM))) % task.ROWS + 1
    mask: np.ndarray = (ye == params.pickup_row) & (yl == params.pickup_row)
    return mask
