"""Dynamic programming on array MDPs: value iteration, policy evaluation and
iteration, soft (maximum-entropy) value iteration, state-action occupancy.

Every function takes the arrays of :mod:`services.planner.mdp`: ``T`` CSR
(S*A, S) with row ``s*A + a`` = T[s, a, .] (or the same as a dense array, for
small MDPs), ``R[s, a]``, ``gamma``. Pure numpy/scipy, no I/O.

Discounting and horizons:

* ``0 <= gamma < 1``: infinite-horizon discounted values. Value iteration
  stops when the Bellman residual ``||V_{k+1} - V_k||_inf <= tol * (1 - gamma)
  / (2 * gamma)`` (then the greedy policy is ``tol``-optimal and
  ``||V_{k+1} - V*||_inf <= tol / 2``) or after ``max_iter`` sweeps.
  ``gamma = 0`` needs exactly one sweep (``V = max_a R``).
* ``gamma = 1``: undiscounted values only exist for a finite horizon. The
  functions then compute the ``horizon``-step finite-horizon quantity (default
  ``max_iter`` steps) and stop early only when a sweep changes nothing by more
  than ``tol`` (a proper MDP whose values have converged, e.g. absorbing
  zero-reward terminals). Occupancy then sums to the horizon.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeAlias

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

DEFAULT_TOL = 1e-8
DEFAULT_MAX_ITER = 100_000

Transition: TypeAlias = sp.csr_matrix | np.ndarray
"""``T`` (S*A, S): CSR, or a dense array for small MDPs (faster policy matrices and solves)."""


def _check(T: Transition, R: np.ndarray, gamma: float) -> tuple[int, int]:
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
    _check(T, R, gamma)
    if gamma == 0.0:
        return R.copy()
    return R + gamma * expected_next(T, V, R.shape[1])


def greedy_policy(Q: np.ndarray) -> np.ndarray:
    """``pi[s] = argmax_a Q[s, a]`` (lowest action index among exact ties), int64."""
    return np.argmax(Q, axis=1).astype(np.int64)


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


def _horizon(gamma: float, horizon: int | None, max_iter: int) -> int:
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
    S, A = _check(T, R, gamma)
    V = np.zeros(S) if V0 is None else np.asarray(V0, dtype=float).copy()
    if gamma == 0.0:
        Q = R.copy()
        V1 = Q.max(axis=1)
        return VIResult(V1, Q, greedy_policy(Q), 1, float(np.max(np.abs(V1 - V))) if S else 0.0, True)
    threshold = tol * (1.0 - gamma) / (2.0 * gamma) if gamma < 1.0 else tol
    n = _horizon(gamma, horizon, max_iter)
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


def _solve(P: Transition, b: np.ndarray, gamma: float, *, transpose: bool = False) -> np.ndarray:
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
    S, _ = _check(T, R, gamma)
    P = policy_matrix(T, policy)
    r = policy_reward(R, policy)
    if gamma == 0.0:
        return r.copy()
    if gamma < 1.0:
        return _solve(P, r, gamma)
    V = np.zeros(S)
    for _ in range(_horizon(gamma, horizon, max_iter)):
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
    S, _ = _check(T, R, gamma)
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


# ---------------------------------------------------------------- soft (MaxEnt) values


def logsumexp_rows(Q: np.ndarray) -> np.ndarray:
    """``log sum_a exp Q[s, a]`` per row, stable (shift by the row max)."""
    m = Q.max(axis=1)
    out: np.ndarray = m + np.log(np.exp(Q - m[:, None]).sum(axis=1))
    return out


@dataclass(frozen=True)
class SoftResult:
    """Soft values ``V[s] = log sum_a exp Q[s, a]``, ``Q[s, a] = R + gamma E V(s')`` and the
    MaxEnt policy ``pi[s, a] = exp(Q[s, a] - V[s])``; sweeps (or Newton steps) and residual."""

    V: np.ndarray
    Q: np.ndarray
    policy: np.ndarray
    iterations: int
    residual: float
    converged: bool


def soft_value_iteration(
    T: Transition,
    R: np.ndarray,
    gamma: float,
    *,
    tol: float = DEFAULT_TOL,
    max_iter: int = DEFAULT_MAX_ITER,
    horizon: int | None = None,
    V0: np.ndarray | None = None,
    method: str = "auto",
) -> SoftResult:
    """Soft value iteration: ``V <- logsumexp_a (R + gamma E[V(s')])`` (log-sum-exp shifted by
    the row max, so any reward scale is safe).

    ``method="sweep"`` iterates the soft Bellman operator (a gamma-contraction;
    the same stopping rule as :func:`value_iteration`). ``method="newton"``
    solves the same fixed point by soft policy iteration - evaluate the current
    MaxEnt policy exactly, ``(I - gamma P_pi) V = sum_a pi (R - log pi)``, then
    ``pi <- softmax(Q)`` - which is Newton's method on the soft Bellman
    equation: a handful of linear solves instead of ~log(tol)/log(gamma)
    sweeps, stopping when an update moves ``V`` by at most ``tol * max(1, |V|_inf)``
    (relative, since large reward scales put ``|V|`` far above 1; also when the
    step stalls at floating-point resolution, below ``1e-9 * max(1, |V|_inf)``).
    ``"auto"``: newton for 0 < gamma < 1 and up to 5,000 states, else sweep.
    gamma = 1 is the ``horizon``-step finite-horizon soft value (sweeps).
    """
    S, A = _check(T, R, gamma)
    if method == "auto":
        method = "newton" if 0.0 < gamma < 1.0 and S <= 5000 else "sweep"
    if method not in ("sweep", "newton"):
        raise ValueError(f"method={method!r}: expected 'auto', 'sweep' or 'newton'")
    V = np.zeros(S) if V0 is None else np.asarray(V0, dtype=float).copy()
    if gamma == 0.0:
        Vs = logsumexp_rows(R)
        return SoftResult(Vs, R.copy(), np.exp(R - Vs[:, None]), 1, float(np.max(np.abs(Vs - V))), True)
    if method == "newton" and gamma < 1.0:
        residual = np.inf
        for it in range(1, 201):
            Q = R + gamma * expected_next(T, V, A)
            Vs = logsumexp_rows(Q)
            logpi = Q - Vs[:, None]
            pi = np.exp(logpi)
            r_soft = (pi * (R - logpi)).sum(axis=1)
            V1 = _solve(policy_matrix(T, pi), r_soft, gamma)
            previous, residual = residual, float(np.max(np.abs(V1 - V)))
            V = V1
            scale = max(1.0, float(np.max(np.abs(V))))
            # converged, or stalled at floating-point resolution after quadratic convergence
            if residual <= tol * scale or (residual <= 1e-9 * scale and residual >= previous):
                Q = R + gamma * expected_next(T, V, A)
                Vs = logsumexp_rows(Q)
                return SoftResult(Vs, Q, np.exp(Q - Vs[:, None]), it, residual, True)
        # Newton did not settle (should not happen): finish with sweeps from here
        method = "sweep"
    threshold = tol * (1.0 - gamma) / (2.0 * gamma) if gamma < 1.0 else tol
    residual = np.inf
    Q = R.copy()
    it = 0
    for it in range(1, _horizon(gamma, horizon, max_iter) + 1):  # noqa: B007
        Q = R + gamma * expected_next(T, V, A)
        V1 = logsumexp_rows(Q)
        residual = float(np.max(np.abs(V1 - V)))
        V = V1
        if residual <= threshold:
            break
    return SoftResult(V, Q, np.exp(Q - V[:, None]), it, residual, residual <= threshold)


# ---------------------------------------------------------------- occupancy


def state_occupancy(
    T: Transition,
    policy: np.ndarray,
    p0: np.ndarray,
    gamma: float,
    *,
    horizon: int | None = None,
    method: str = "auto",
    tol: float = 1e-12,
    max_iter: int = DEFAULT_MAX_ITER,
) -> np.ndarray:
    """Discounted state occupancy ``d[s] = sum_t gamma^t Pr(s_t = s)`` from ``p0`` under
    ``policy`` (int ``pi[s]`` or float ``pi[s, a]``): the forward pass
    ``d = p0 + gamma P_pi^T d``. Sums to ``1 / (1 - gamma)``; for gamma = 1 it is the
    ``horizon``-step visit count (sums to the horizon). ``method="solve"``: exact
    linear solve (gamma < 1); ``"sweep"``: the forward recursion until the change
    is below ``tol`` (or ``horizon`` steps); ``"auto"``: solve for gamma < 1."""
    S = T.shape[1]
    p0 = np.asarray(p0, dtype=float)
    if p0.shape != (S,):
        raise ValueError(f"p0 must have {S} entries, got shape {p0.shape}")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma={gamma} is not in [0, 1]")
    P = policy_matrix(T, policy)
    if gamma == 0.0:
        return p0.copy()
    if method == "auto":
        method = "solve" if gamma < 1.0 else "sweep"
    if method == "solve":
        if gamma >= 1.0:
            raise ValueError("method='solve' needs gamma < 1")
        return _solve(P, p0, gamma, transpose=True)
    if method != "sweep":
        raise ValueError(f"method={method!r}: expected 'auto', 'solve' or 'sweep'")
    PT = P.T.copy() if isinstance(P, np.ndarray) else P.T.tocsr()
    d = np.zeros(S)
    mass = p0.copy()
    n = _horizon(gamma, horizon, max_iter) if gamma >= 1.0 else max_iter
    for _ in range(n):
        d += mass
        mass = gamma * (PT @ mass)
        if gamma < 1.0 and mass.sum() <= tol:
            break
    return d


def state_action_occupancy(
    T: Transition,
    policy: np.ndarray,
    p0: np.ndarray,
    gamma: float,
    **kw: object,
) -> np.ndarray:
    """``D[s, a] = d[s] * pi(a|s)`` (see :func:`state_occupancy`); ``D.sum() = 1 / (1 - gamma)``."""
    d = state_occupancy(T, policy, p0, gamma, **kw)  # type: ignore[arg-type]
    S = T.shape[1]
    A = T.shape[0] // S
    pol = np.asarray(policy)
    if pol.ndim == 1:
        D = np.zeros((S, A))
        D[np.arange(S), pol.astype(np.int64)] = d
        return D
    out: np.ndarray = d[:, None] * pol
    return out
