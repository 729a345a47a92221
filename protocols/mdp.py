"""The debris-sorting MDP as arrays, and the exact dynamic programming every room shares.

One model for everyone: the expert's controller solves its policy here, the planner learns and
plans on the same arrays, and the benchmarks and table 4.2 sample the policy the expert plays
(:func:`expert_policy`: exact optimal values, ties broken by :func:`protocols.task.preference`).
Pure numpy/scipy, no I/O.

Array conventions:

* ``T`` is a ``scipy.sparse.csr_matrix`` of shape ``(S * A, S)`` (or the same dense, for small
  MDPs); row ``s * A + a`` is the distribution of the next state, so ``T[s * A + a, s'] =
  T[s, a, s']`` and ``(T @ V).reshape(S, A)[s, a] = E[V(s') | s, a]``.
* ``phi[s, a, k]`` dense float: feature ``k`` of taking action ``a`` in state ``s``.
* ``R[s, a]`` dense float: reward (``phi @ theta``).
* ``p0[s]``: start distribution.
* a deterministic policy is an int array ``pi[s]``; a stochastic one a float array ``pi[s, a]``
  whose rows sum to 1.

The debris MDP is built from :mod:`protocols.task` (the designer transition model
``transitions(s, a, params)``, ``features(s, a, params)`` and the state indexing); nothing here
re-states those rules.

Discounting and horizons of the solvers:

* ``0 <= gamma < 1``: infinite-horizon discounted values. Value iteration stops when the Bellman
  residual ``||V_{k+1} - V_k||_inf <= tol * (1 - gamma) / (2 * gamma)`` (then the greedy policy is
  ``tol``-optimal and ``||V_{k+1} - V*||_inf <= tol / 2``) or after ``max_iter`` sweeps.
  ``gamma = 0`` needs exactly one sweep (``V = max_a R``). Policy iteration is exact.
* ``gamma = 1``: undiscounted values only exist for a finite horizon: the ``horizon``-step
  quantity (default ``max_iter`` steps), stopping early only when a sweep changes nothing by
  more than ``tol``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, TypeAlias

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import task

DEFAULT_TOL = 1e-8
DEFAULT_MAX_ITER = 100_000

Transition: TypeAlias = sp.csr_matrix | np.ndarray
"""``T`` (S*A, S): CSR, or a dense array for small MDPs (faster policy matrices and solves)."""


def check_arrays(T: Transition, R: np.ndarray, gamma: float) -> tuple[int, int]:
    if R.ndim != 2:
        raise ValueError(f"R must be (S, A), got shape {R.shape}")
    S, A = R.shape
    if T.shape != (S * A, S):
        raise ValueError(f"T must be (S*A, S) = ({S * A}, {S}), got {T.shape}")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma={gamma} is not in [0, 1]")
    return S, A


def expected_next(T: Transition, V: np.ndarray, n_actions: int) -> np.ndarray:
    """``E[V(s') | s, a]`` as an (S, A) array."""
    out: np.ndarray = (T @ V).reshape(-1, n_actions)
    return out


def q_values(T: Transition, R: np.ndarray, gamma: float, V: np.ndarray) -> np.ndarray:
    """``Q[s, a] = R[s, a] + gamma * E[V(s') | s, a]``."""
    check_arrays(T, R, gamma)
    if gamma == 0.0:
        return R.copy()
    Q: np.ndarray = R + gamma * expected_next(T, V, R.shape[1])
    return Q


def greedy_policy(Q: np.ndarray) -> np.ndarray:
    """``pi[s] = argmax_a Q[s, a]`` (lowest action index among exact ties), int64."""
    pi: np.ndarray = np.argmax(Q, axis=1).astype(np.int64)
    return pi


def optimal_action_mask(Q: np.ndarray, *, rtol: float = 1e-6, atol: float = 1e-9) -> np.ndarray:
    """``mask[s, a]``: ``a`` is optimal in ``s``, i.e. ``Q[s, a] >= max_a' Q[s, a'] - (atol + rtol * |max|)``.

    Use an exactly solved ``Q`` (:func:`policy_iteration`); the tolerance only
    absorbs floating-point noise between actions that tie in exact arithmetic.
    """
    qmax = Q.max(axis=1, keepdims=True)
    mask: np.ndarray = Q >= qmax - (atol + rtol * np.abs(qmax))
    return mask


@dataclass(frozen=True)
class VIResult:
    """``V[s]``, ``Q[s, a]``, greedy ``policy[s]``; the sweeps run, the last residual, and
    whether the stopping rule was met (for gamma = 1: the values stopped changing)."""

    V: np.ndarray
    Q: np.ndarray
    policy: np.ndarray
    iterations: int
    residual: float
    converged: bool


def horizon_steps(gamma: float, horizon: int | None, max_iter: int) -> int:
    if gamma < 1.0:
        return max_iter
    return max_iter if horizon is None else int(horizon)


def value_iteration(
    T: Transition,
    R: np.ndarray,
    gamma: float,
    *,
    tol: float = DEFAULT_TOL,
    max_iter: int = DEFAULT_MAX_ITER,
    horizon: int | None = None,
    V0: np.ndarray | None = None,
) -> VIResult:
    """Vectorised value iteration (one sparse mat-vec per sweep); see the module docstring
    for the stopping rule and gamma = 0 / gamma = 1. ``V0`` warm-starts (default 0)."""
    S, A = check_arrays(T, R, gamma)
    V = np.zeros(S) if V0 is None else np.asarray(V0, dtype=float).copy()
    if gamma == 0.0:
        Q = R.copy()
        V1 = Q.max(axis=1)
        return VIResult(V1, Q, greedy_policy(Q), 1, float(np.max(np.abs(V1 - V))) if S else 0.0, True)
    threshold = tol * (1.0 - gamma) / (2.0 * gamma) if gamma < 1.0 else tol
    n = horizon_steps(gamma, horizon, max_iter)
    residual = np.inf
    Q = R.copy()
    it = 0
    for it in range(1, n + 1):  # noqa: B007
        Q = R + gamma * expected_next(T, V, A)
        V1 = Q.max(axis=1)
        residual = float(np.max(np.abs(V1 - V))) if S else 0.0
        V = V1
        if residual <= threshold:
            break
    return VIResult(V, Q, greedy_policy(Q), it, residual, residual <= threshold)


def policy_matrix(T: Transition, policy: np.ndarray) -> Transition:
    """``P[s, s'] = sum_a pi(a|s) T[s, a, s']`` for ``policy[s]`` (int) or ``policy[s, a]`` (float);
    CSR for a CSR ``T``, dense for a dense one."""
    S = T.shape[1]
    A = T.shape[0] // S
    pol = np.asarray(policy)
    if pol.ndim == 1:
        if pol.shape != (S,) or pol.min(initial=0) < 0 or pol.max(initial=0) >= A:
            raise ValueError(f"policy must give one action in 0..{A - 1} for each of {S} states")
        P: Transition = T[np.arange(S) * A + pol.astype(np.int64)]
        return P
    if pol.shape != (S, A):
        raise ValueError(f"stochastic policy must be (S, A) = ({S}, {A}), got {pol.shape}")
    if isinstance(T, np.ndarray):
        Pd: np.ndarray = np.einsum("sa,sat->st", pol, T.reshape(S, A, S))
        return Pd
    Pi = sp.csr_matrix(
        (pol.ravel(), np.arange(S * A), np.arange(0, S * A + 1, A)),
        shape=(S, S * A),
    )
    out: sp.csr_matrix = (Pi @ T).tocsr()
    return out


def policy_reward(R: np.ndarray, policy: np.ndarray) -> np.ndarray:
    """``r_pi[s] = sum_a pi(a|s) R[s, a]``."""
    pol = np.asarray(policy)
    if pol.ndim == 1:
        r: np.ndarray = R[np.arange(R.shape[0]), pol.astype(np.int64)]
        return r
    out: np.ndarray = (pol * R).sum(axis=1)
    return out


def solve_linear(P: Transition, b: np.ndarray, gamma: float, *, transpose: bool = False) -> np.ndarray:
    """``(I - gamma P) x = b`` (or the transposed system): SuperLU for a CSR ``P`` (policy matrices
    are sparse, so this beats dense LU even at S = 216), LAPACK for a dense one."""
    S = P.shape[0]
    if isinstance(P, np.ndarray):
        M = -gamma * P
        M[np.diag_indices(S)] += 1.0
        x: np.ndarray = np.linalg.solve(M.T if transpose else M, b)
        return x
    M2 = sp.identity(S, format="csc") - gamma * (P.T if transpose else P).tocsc()
    x = spla.spsolve(M2, b)
    return np.asarray(x)


def policy_evaluation(
    T: Transition,
    R: np.ndarray,
    gamma: float,
    policy: np.ndarray,
    *,
    horizon: int | None = None,
    tol: float = DEFAULT_TOL,
    max_iter: int = DEFAULT_MAX_ITER,
) -> np.ndarray:
    """``V^pi[s]``: an exact linear solve ``(I - gamma P_pi) V = r_pi`` for gamma < 1; for
    gamma = 1 the ``horizon``-step sum (module docstring)."""
    S, _ = check_arrays(T, R, gamma)
    P = policy_matrix(T, policy)
    r = policy_reward(R, policy)
    if gamma == 0.0:
        return r.copy()
    if gamma < 1.0:
        return solve_linear(P, r, gamma)
    V = np.zeros(S)
    for _ in range(horizon_steps(gamma, horizon, max_iter)):
        V1 = r + P @ V
        done = float(np.max(np.abs(V1 - V))) <= tol if S else True
        V = V1
        if done:
            break
    return V


def policy_iteration(
    T: Transition,
    R: np.ndarray,
    gamma: float,
    *,
    policy0: np.ndarray | None = None,
    max_iter: int = 1_000,
) -> VIResult:
    """Howard's policy iteration with exact evaluation (gamma < 1): ``V``, ``Q`` exact to
    floating point, so optimal-action ties can be detected. Starts from ``policy0``
    (default: greedy for R); keeps the incumbent action unless another is strictly
    better (by more than 1e-12 relative), which guarantees termination."""
    S, _ = check_arrays(T, R, gamma)
    if gamma >= 1.0:
        raise ValueError("policy_iteration needs gamma < 1; use value_iteration with a horizon")
    pol = greedy_policy(R) if policy0 is None else np.asarray(policy0, dtype=np.int64).copy()
    rows = np.arange(S)
    V = np.zeros(S)
    Q = R.copy()
    for it in range(1, max_iter + 1):
        V = policy_evaluation(T, R, gamma, pol)
        Q = q_values(T, R, gamma, V)
        best = greedy_policy(Q)
        qmax = Q[rows, best]
        improve = qmax > Q[rows, pol] + 1e-12 * np.maximum(1.0, np.abs(qmax))
        if not improve.any():
            return VIResult(V, Q, pol, it, 0.0, True)
        pol = np.where(improve, best, pol)
    return VIResult(V, Q, pol, max_iter, float("nan"), False)


def optimal_solution(
    T: Transition,
    R: np.ndarray,
    gamma: float,
    *,
    tol: float = 1e-6,
    policy0: np.ndarray | None = None,
) -> VIResult:
    """Exact optimal ``V*``, ``Q*`` for 0 < gamma < 1: policy iteration from ``policy0`` or, by
    default, from the greedy policy of value iteration to ``tol``. gamma = 0 or 1: value
    iteration (module docstring)."""
    if gamma >= 1.0 or gamma == 0.0:
        return value_iteration(T, R, gamma, tol=tol)
    if policy0 is None:
        policy0 = value_iteration(T, R, gamma, tol=tol).policy
    return policy_iteration(T, R, gamma, policy0=policy0)



# ---------------------------------------------------------------- the MDP


def _checked_transitions(T: object, S: int, A: int) -> sp.csr_matrix:
    """``T`` as a CSR matrix (S*A, S) whose rows are distributions; a ValueError names a row that is not."""
    M = sp.csr_matrix(T, dtype=float)
    if M.shape != (S * A, S):
        raise ValueError(f"T must be (S*A, S) = ({S * A}, {S}), got {M.shape}")
    if M.nnz and M.data.min() < 0.0:
        raise ValueError("T has negative probabilities")
    rows = np.asarray(M.sum(axis=1)).ravel()
    bad = np.flatnonzero(np.abs(rows - 1.0) > 1e-9)
    if bad.size:
        s, a = divmod(int(bad[0]), A)
        raise ValueError(f"T[s={s}, a={a}, :] sums to {rows[bad[0]]:.6g}, not 1")
    return M


def _check_bounds(bounds: tuple[tuple[float | None, float | None], ...], K: int) -> None:
    """Empty, or one (low, high) pair per feature with low <= high where both are given."""
    if not bounds:
        return
    if len(bounds) != K:
        raise ValueError(f"weight_bounds must have {K} (low, high) pairs")
    for k, (lo, hi) in enumerate(bounds):
        if lo is not None and hi is not None and lo > hi:
            raise ValueError(f"weight_bounds[{k}] = ({lo}, {hi}): low is above high")


@dataclass(frozen=True, eq=False)
class MDP:
    """A finite discounted MDP with state-action features.

    ``T`` (S*A, S) CSR with row ``s*A + a`` = T[s, a, .]; ``phi[s, a, k]``;
    ``p0[s]``; ``gamma`` in [0, 1]. Names are optional labels for actions and
    features. Validated on construction (shapes, row sums, probabilities).
    """

    T: sp.csr_matrix
    phi: np.ndarray
    p0: np.ndarray
    gamma: float
    action_names: tuple[str, ...] = ()
    feature_names: tuple[str, ...] = ()
    true_weights: np.ndarray | None = None
    states: np.ndarray | None = field(default=None, repr=False)
    """Optional decoding table ``states[s] = state variables of s`` (S, n_vars) int."""
    weight_bounds: tuple[tuple[float | None, float | None], ...] = ()
    """Optional prior knowledge for IRL: ``(low, high)`` per feature weight (None: unbounded);
    empty means every weight is free."""
    idle_action: int | None = None
    """Optional action that does nothing and has no features: among optimal actions a
    learned policy prefers it (a learner indifferent between moving and not stays put)."""

    def __post_init__(self) -> None:
        phi = np.asarray(self.phi, dtype=float)
        if phi.ndim != 3:
            raise ValueError(f"phi must be (S, A, K), got shape {phi.shape}")
        S, A, K = phi.shape
        T = _checked_transitions(self.T, S, A)
        p0 = np.asarray(self.p0, dtype=float)
        if p0.shape != (S,) or p0.min() < 0.0 or abs(p0.sum() - 1.0) > 1e-9:
            raise ValueError(f"p0 must be a distribution over {S} states")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma={self.gamma} is not in [0, 1]")
        object.__setattr__(self, "T", T)
        object.__setattr__(self, "phi", phi)
        object.__setattr__(self, "p0", p0)
        if self.true_weights is not None:
            w = np.asarray(self.true_weights, dtype=float)
            if w.shape != (K,):
                raise ValueError(f"true_weights must have {K} entries")
            object.__setattr__(self, "true_weights", w)
        _check_bounds(self.weight_bounds, K)
        if self.idle_action is not None:
            if not 0 <= self.idle_action < A:
                raise ValueError(f"idle_action {self.idle_action} is not an action 0..{A - 1}")
            if phi[:, self.idle_action].any():
                raise ValueError(f"idle_action {self.idle_action} has non-zero features")

    @property
    def n_states(self) -> int:
        return int(self.phi.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.phi.shape[1])

    @property
    def n_features(self) -> int:
        return int(self.phi.shape[2])

    def reward(self, theta: Sequence[float] | np.ndarray) -> np.ndarray:
        """``R[s, a] = theta . phi[s, a]``."""
        th = np.asarray(theta, dtype=float)
        if th.shape != (self.n_features,):
            raise ValueError(f"theta needs {self.n_features} entries, got shape {th.shape}")
        r: np.ndarray = self.phi @ th
        return r

    def dense_T(self) -> np.ndarray:
        """``T[s, a, s']`` as a dense (S, A, S) array (small MDPs only)."""
        return np.asarray(self.T.toarray()).reshape(self.n_states, self.n_actions, self.n_states)

    def with_start(self, p0: np.ndarray) -> MDP:
        return dataclasses.replace(self, p0=p0)


def from_dense(
    T: np.ndarray,
    phi: np.ndarray,
    gamma: float,
    p0: np.ndarray | None = None,
    **kw: object,
) -> MDP:
    """An MDP from a dense ``T[s, a, s']`` (hand-built test MDPs); ``p0`` uniform by default."""
    T = np.asarray(T, dtype=float)
    S, A, S2 = T.shape
    if S != S2:
        raise ValueError(f"T must be (S, A, S), got {T.shape}")
    if p0 is None:
        p0 = np.full(S, 1.0 / S)
    return MDP(sp.csr_matrix(T.reshape(S * A, S)), phi, p0, gamma, **kw)  # type: ignore[arg-type]


# ---------------------------------------------------------------- the debris MDP


def state_table(lanes: int = task.LANES) -> np.ndarray:
    """``states[s] = (x, y, hand, arm, empty)`` for every single-robot state index, (216, 5) int
    (``W * 72`` rows for a world of ``lanes = W``)."""
    return np.array([task.state_of(i, lanes) for i in range(task.n_states(lanes))], dtype=np.int64)


def transition_matrix(params: task.TaskParams = task.DEFAULT_PARAMS, lanes: int = task.LANES) -> sp.csr_matrix:
    """The designer model as CSR (S*A, S): row ``s*A + a`` = ``task.transitions(s, a)``; ``S = W * 72``."""
    S, A = task.n_states(lanes), task.N_ACTIONS
    rows: list[int] = []
    cols: list[int] = []
    vals: list[float] = []
    for s in range(S):
        st = task.state_of(s, lanes)
        for a in range(A):
            for p, ns in task.transitions(st, a, params, lanes):
                rows.append(s * A + a)
                cols.append(task.state_index(ns, lanes))
                vals.append(p)
    return sp.csr_matrix((vals, (rows, cols)), shape=(S * A, S))


def feature_array(params: task.TaskParams = task.DEFAULT_PARAMS, lanes: int = task.LANES) -> np.ndarray:
    """``phi[s, a, k] = task.features(state_of(s), a)[k]``, (216, 8, 5) float (``W * 72`` states)."""
    return np.array(
        [
            [task.features(task.state_of(s, lanes), a, params, lanes) for a in range(task.N_ACTIONS)]
            for s in range(task.n_states(lanes))
        ],
        dtype=float,
    )


def start_distribution(
    params: task.TaskParams = task.DEFAULT_PARAMS,
    *,
    start: Literal["robot", "uniform"] = "robot",
    lane: int | None = None,
    lanes: int = task.LANES,
) -> np.ndarray:
    """``p0[s]``: a point mass on ``task.start_state(lane)`` (lane default: the expert's), or uniform."""
    n = task.n_states(lanes)
    if start == "uniform":
        return np.full(n, 1.0 / n)
    if start != "robot":
        raise ValueError(f"start={start!r}: expected 'robot' or 'uniform'")
    p0 = np.zeros(n)
    p0[task.state_index(task.start_state(params.expert_lane if lane is None else lane, params), lanes)] = 1.0
    return p0


SIGN_PRIOR: tuple[tuple[float | None, float | None], ...] = tuple(
    (0.0, None) if name in ("red_in_red", "green_in_green") else (None, 0.0) for name in task.FEATURES
)
"""Weight bounds of the debris task's sign prior, what the designer knows of the features' meaning:
a debris sorted into the bin of its colour is worth something (``red_in_red``, ``green_in_green``
at least 0), into the other bin it is not (``red_in_green``, ``green_in_red`` at most 0), and every
action but noop costs effort (``action_penalty`` at most 0). Magnitudes and ratios are left to the
data. A demonstration cut before the expert finishes never shows it idling, so without the
penalty's bound the data cannot tell a cost of moving from a reward for it (see
:mod:`services.nodes.planner.irl`); the committee of :mod:`services.nodes.planner.posterior` draws its reward
directions inside these signs."""

def debris_mdp(
    params: task.TaskParams = task.DEFAULT_PARAMS,
    *,
    start: Literal["robot", "uniform"] = "robot",
    lane: int | None = None,
    sign_prior: bool = True,
    lanes: int = task.LANES,
) -> MDP:
    """The single-robot debris MDP of DESIGN.md (216 states, 8 actions, 5 features) on a world of
    ``lanes`` lanes (``W * 72`` states; W = 3 is today's model exactly).

    ``sign_prior``: IRL may assume what the designer knows of the reward's signs
    (:data:`SIGN_PRIOR`); noop is the idle action."""
    return MDP(
        T=transition_matrix(params, lanes),
        phi=feature_array(params, lanes),
        p0=start_distribution(params, start=start, lane=lane, lanes=lanes),
        gamma=params.gamma,
        action_names=task.ACTIONS,
        feature_names=task.FEATURES,
        true_weights=np.asarray(params.true_weights, dtype=float),
        states=state_table(lanes),
        weight_bounds=SIGN_PRIOR if sign_prior else (),
        idle_action=task.NOOP,
    )


# ---------------------------------------------------------------- the expert's policy


def expert_policy(mdp: MDP, weights: Sequence[float] | np.ndarray | None = None) -> VIResult:
    """The optimal policy of the expert whose reward is ``weights . phi`` (default
    ``mdp.true_weights``): exact ``V*``, ``Q*`` (:func:`optimal_solution`), and among the actions
    optimal in a state (:func:`optimal_action_mask`) the first of :func:`protocols.task.preference`
    - the choice the expert robot plays and an observer can recover. For an MDP without the debris
    task's state table (``mdp.states`` None) ties go to the lowest index."""
    w = mdp.true_weights if weights is None else np.asarray(weights, dtype=float)
    if w is None:
        raise ValueError("no weights: pass them or build the MDP with true weights")
    best = optimal_solution(mdp.T, mdp.reward(w), mdp.gamma)
    if mdp.states is None or mdp.n_actions != task.N_ACTIONS:
        return best
    ties = optimal_action_mask(best.Q)
    order = np.array([task.preference(tuple(int(v) for v in st)) for st in mdp.states], dtype=np.int64)
    first = np.argmax(np.take_along_axis(ties, order, axis=1), axis=1)
    policy = order[np.arange(mdp.n_states), first].astype(np.int64)
    return dataclasses.replace(best, policy=policy)
