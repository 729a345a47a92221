"""The expert's planning on the debris MDP: arrays from protocols.task and
value iteration. Pure functions on numpy arrays, no I/O.

Arrays are indexed by single-robot state index ``s`` (protocols.task.state_index,
0..215), action index ``a`` (protocols.task.ACTIONS, 0..7) and feature ``f``
(protocols.task.FEATURES).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocols import task


def transition_matrix(params: task.TaskParams = task.DEFAULT_PARAMS) -> np.ndarray:
    """T[s, a, s'] of the designer model; every row T[s, a, :] sums to 1."""
    T = np.zeros((task.N_STATES, task.N_ACTIONS, task.N_STATES))
    for s in range(task.N_STATES):
        st = task.state_of(s)
        for a in range(task.N_ACTIONS):
            for p, ns in task.transitions(st, a, params):
                T[s, a, task.state_index(ns)] += p
    return T


def feature_matrix(params: task.TaskParams = task.DEFAULT_PARAMS) -> np.ndarray:
    """phi[s, a, f], binary features of protocols.task.features."""
    phi = np.zeros((task.N_STATES, task.N_ACTIONS, task.N_FEATURES))
    for s in range(task.N_STATES):
        st = task.state_of(s)
        for a in range(task.N_ACTIONS):
            phi[s, a] = task.features(st, a, params)
    return phi


@dataclass(frozen=True)
class Solution:
    """V[s], Q[s, a], the greedy policy[s] (action index) and the sweeps it took."""

    V: np.ndarray
    Q: np.ndarray
    policy: np.ndarray
    iterations: int


def value_iteration(
    T: np.ndarray,
    R: np.ndarray,
    *,
    gamma: float,
    tol: float = 1e-9,
    max_iter: int = 100_000,
    tie_tol: float = 1e-9,
    preference: np.ndarray | None = None,
) -> Solution:
    """Optimal values for reward R[s, a] under T[s, a, s'] and discount ``gamma``.

    Iterates the Bellman optimality backup until the largest change is below
    ``tol * (1 - gamma) / gamma`` (so V is within ``tol`` of V*), or
    ``max_iter`` sweeps (for gamma = 1 on a model without proper termination).
    The greedy policy takes, among the actions within ``tie_tol`` of the best
    Q, the first in ``preference[s]`` (a permutation of the actions per state),
    or the lowest index without one - a deterministic tie-break.
    """
    if T.ndim != 3 or T.shape[0] != T.shape[2] or T.shape[:2] != R.shape:
        raise ValueError(f"T {T.shape} and R {R.shape} do not fit T[s, a, s'], R[s, a]")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma={gamma} is not in [0, 1]")
    n_s, n_a, _ = T.shape
    flat = T.reshape(n_s * n_a, n_s)
    V = np.zeros(n_s)
    stop = tol * (1.0 - gamma) / gamma if 0.0 < gamma < 1.0 else tol
    it = 0
    Q = R.copy()
    for it in range(1, max_iter + 1):  # noqa: B007
        Q = R + gamma * (flat @ V).reshape(n_s, n_a)
        V_new = Q.max(axis=1)
        delta = float(np.max(np.abs(V_new - V)))
        V = V_new
        if delta <= stop:
            break
    best = Q.max(axis=1, keepdims=True)
    ties = Q >= best - tie_tol
    if preference is not None:
        first = np.argmax(np.take_along_axis(ties, preference, axis=1), axis=1)
        policy = preference[np.arange(n_s), first].astype(np.int64)
    else:
        policy = np.argmax(ties, axis=1).astype(np.int64)
    return Solution(V, Q, policy, it)


def expert_policy(params: task.TaskParams = task.DEFAULT_PARAMS) -> Solution:
    """The expert's optimal policy under the true weights (protocols.task.TaskParams)."""
    T = transition_matrix(params)
    R = feature_matrix(params) @ np.asarray(params.true_weights, dtype=float)
    # among equally good gotos, head for the station where the motion will stop (task.preference)
    order = np.array([task.preference(task.state_of(s)) for s in range(task.N_STATES)])
    return value_iteration(T, R, gamma=params.gamma, preference=order)
