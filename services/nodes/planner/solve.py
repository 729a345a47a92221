"""Soft (maximum-entropy) value iteration and state-action occupancy, for IRL; the exact dynamic
programming (value and policy iteration, policy evaluation, optimal-action masks) is the shared
one of :mod:`protocols.mdp`, re-exported here. Pure numpy/scipy, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocols.mdp import (
    DEFAULT_MAX_ITER,
    DEFAULT_TOL,
    Transition,
    VIResult,
    check_arrays,
    expected_next,
    greedy_policy,
    horizon_steps,
    optimal_action_mask,
    optimal_solution,
    policy_evaluation,
    policy_iteration,
    policy_matrix,
    policy_reward,
    q_values,
    solve_linear,
    value_iteration,
)

__all__ = [
    "DEFAULT_MAX_ITER",
    "DEFAULT_TOL",
    "SoftResult",
    "Transition",
    "VIResult",
    "expected_next",
    "greedy_policy",
    "logsumexp_rows",
    "optimal_action_mask",
    "optimal_solution",
    "policy_evaluation",
    "policy_iteration",
    "policy_matrix",
    "policy_reward",
    "q_values",
    "soft_value_iteration",
    "state_action_occupancy",
    "state_occupancy",
    "value_iteration",
]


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
    S, A = check_arrays(T, R, gamma)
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
            V1 = solve_linear(policy_matrix(T, pi), r_soft, gamma)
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
    for it in range(1, horizon_steps(gamma, horizon, max_iter) + 1):  # noqa: B007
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
        return solve_linear(P, p0, gamma, transpose=True)
    if method != "sweep":
        raise ValueError(f"method={method!r}: expected 'auto', 'solve' or 'sweep'")
    PT = P.T.copy() if isinstance(P, np.ndarray) else P.T.tocsr()
    d = np.zeros(S)
    mass = p0.copy()
    n = horizon_steps(gamma, horizon, max_iter) if gamma >= 1.0 else max_iter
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
