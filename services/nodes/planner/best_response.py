"""The learner's best response to the expert's fixed (IRL-derived) policy on the
23,328-state joint space (the thesis's 3.3).

* Transitions: :func:`joint.factored_joint` - factorised outside S_I (and for
  the learner's gotos inside it) with the shared table; inside S_I, for the
  learner's interaction actions, the Bayes-adaptive expected model: collision
  with the posterior-mean probability ``P_hat[j, a_L]`` (to the unchanged joint
  state), else factorised.
* Reward: ``R_E(s_E, pi_E(s_E)) + R_L(s_L, a_L)``, each ``theta . phi`` with the
  learned weights (rescaled, :class:`InteractionConfig`), everywhere; inside S_I plus the designer's interaction
  penalties (:class:`InteractionConfig`): ``pickup_penalty`` for a learner
  pickup (the thesis's "very high negative reward" for picking in an
  interaction state) and ``collision_penalty * P_hat[j, a_L]`` (the expected
  cost of a collision).
* Solve: exact policy iteration (sparse LU per evaluation) started from the
  greedy policy of a short value iteration; no Python loop over states.

Output: ``policy[j]`` (uint8 learner action per joint index) and ``V[j]``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from protocols import task
from protocols.mdp import check_arrays

from . import joint, solve
from .mdp import MDP


@dataclass(frozen=True)
class InteractionConfig:
    """Designer rewards inside S_I (added to the learned reward), and the scale they are stated in.

    MaxEnt IRL identifies the reward's direction, not its scale (the scale is the
    inverse temperature of the soft policy: learned sort weights run into the
    hundreds), and the greedy policy does not depend on it. So the learned weights
    are rescaled to ``max_k |w_k| = weight_scale`` (DESIGN's correct-sort reward, 10)
    before the penalties are added; ``weight_scale=None`` uses them as given.
    """

    pickup_penalty: float = -50.0
    collision_penalty: float = -20.0
    weight_scale: float | None = 10.0

    def scaled(self, weights: np.ndarray) -> np.ndarray:
        w = np.asarray(weights, dtype=float)
        top = float(np.max(np.abs(w))) if w.size else 0.0
        if self.weight_scale is None or top == 0.0:
            return w
        out: np.ndarray = w * (self.weight_scale / top)
        return out


@dataclass(frozen=True)
class JointMDP:
    """``T`` (S_J*A_L, S_J) CSR, ``R[j, a_L]``, ``gamma``, the S_I mask."""

    T: sp.csr_matrix
    R: np.ndarray
    gamma: float
    interaction: np.ndarray
    build_s: float


def debris_joint_mdp(
    mdp: MDP,
    expert_policy: np.ndarray,
    weights: np.ndarray,
    collision_prob: np.ndarray,
    *,
    config: InteractionConfig = InteractionConfig(),
    params: task.TaskParams = task.DEFAULT_PARAMS,
    learner_weights: np.ndarray | None = None,
) -> JointMDP:
    """The debris joint MDP (module docstring). ``mdp`` is the single-robot debris MDP (both
    robots share its dynamics), ``weights`` the learned reward weights (the learner's too unless
    ``learner_weights``), ``collision_prob[j, a_L]`` from :func:`bayes.collision_table`
    (zero outside S_I x A_I)."""
    t0 = time.perf_counter()
    cp = np.asarray(collision_prob, dtype=float)
    NJ, A = task.N_JOINT_STATES, task.N_ACTIONS
    if cp.shape != (NJ, A):
        raise ValueError(f"collision_prob must be ({NJ}, {A}), got {cp.shape}")
    mask = joint.interaction_mask(params)
    if np.any(cp[~mask] != 0.0):
        raise ValueError("collision_prob must be 0 outside S_I")
    T = joint.factored_joint(mdp.T, expert_policy, mdp.T, collision_prob=cp)
    R_e = mdp.reward(config.scaled(weights))
    R_l = R_e if learner_weights is None else mdp.reward(config.scaled(learner_weights))
    R = joint.joint_reward(R_e, expert_policy, R_l, n_expert_parts=task.N_ROBOT_PART, n_learner_parts=task.N_ROBOT_PART)
    R[mask, task.PICKUP] += config.pickup_penalty
    R[mask] += config.collision_penalty * cp[mask]
    return JointMDP(T, R, mdp.gamma, mask, time.perf_counter() - t0)


@dataclass(frozen=True)
class BestResponse:
    """``policy[j]`` uint8 learner action, ``V[j]``, ``Q[j, a]``; policy-iteration steps,
    value-iteration warm-up sweeps, build and solve wall times (s)."""

    policy: np.ndarray
    V: np.ndarray
    Q: np.ndarray
    iterations: int
    warmup_sweeps: int
    converged: bool
    build_s: float
    solve_s: float


def best_response(jm: JointMDP | MDP, *, warmup_tol: float = 100.0, R: np.ndarray | None = None) -> BestResponse:
    """Solve a joint MDP exactly: a few value-iteration sweeps (to ``warmup_tol``, the
    stopping rule of :func:`solve.value_iteration`; ~30 sweeps on the debris joint MDP) give
    a start policy, then policy iteration (~3 sparse solves) makes it exact. Also accepts
    any :class:`MDP` with reward ``R`` (tiny test models)."""
    if isinstance(jm, MDP):
        if R is None:
            raise ValueError("an MDP needs its reward R[s, a]")
        T, Rm, gamma, build_s = jm.T, R, jm.gamma, 0.0
    else:
        T, Rm, gamma, build_s = jm.T, jm.R, jm.gamma, jm.build_s
    t0 = time.perf_counter()
    if gamma >= 1.0 or gamma == 0.0:
        res = solve.value_iteration(T, Rm, gamma)
        sweeps = res.iterations
    else:
        vi = value_iteration(T, Rm, gamma, tol=warmup_tol)
        sweeps = vi.iterations
        res = solve.policy_iteration(T, Rm, gamma, policy0=vi.policy)
    return BestResponse(
        policy=res.policy.astype(np.uint8),
        V=res.V,
        Q=res.Q,
        iterations=res.iterations,
        warmup_sweeps=sweeps,
        converged=res.converged,
        build_s=build_s,
        solve_s=time.perf_counter() - t0,
    )


def value_iteration(T: sp.csr_matrix | np.ndarray, R: np.ndarray, gamma: float, *, tol: float) -> solve.VIResult:
    """:func:`solve.value_iteration` (0 < gamma < 1, from V = 0), the same arithmetic with a faster
    maximum: ``Q.max(axis=1)`` over 8 actions is a strided reduction numpy does slowly (~1 ms on
    the 23,328-state joint model, 6x a column-by-column ``np.maximum``). The maximum is exact, so
    every sweep's values, the sweep count and the greedy policy are bit for bit those of
    :func:`solve.value_iteration` (tests/test_best_response.py)."""
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"gamma={gamma}: the warm-up needs 0 < gamma < 1")
    S, A = check_arrays(T, R, gamma)
    threshold = tol * (1.0 - gamma) / (2.0 * gamma)
    V = np.zeros(S)
    Q = R.copy()
    residual = np.inf
    it = 0
    for it in range(1, solve.DEFAULT_MAX_ITER + 1):  # noqa: B007
        Q = R + gamma * solve.expected_next(T, V, A)
        V1 = Q[:, 0].copy()
        for a in range(1, A):
            np.maximum(V1, Q[:, a], out=V1)
        residual = float(np.max(np.abs(V1 - V))) if S else 0.0
        V = V1
        if residual <= threshold:
            break
    return solve.VIResult(V, Q, solve.greedy_policy(Q), it, residual, residual <= threshold)
