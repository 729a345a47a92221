"""Maximum Entropy IRL (Ziebart et al. 2008, in its discounted causal form) with
state-action features: ``R[s, a] = theta . phi[s, a]``.

Objective (minimised with scipy's L-BFGS-B, value and gradient together)::

    NLL(theta) = sum_s p0[s] V_theta[s] - theta . f_emp + (l2 / 2) |theta|^2
    grad       = f_exp(theta) - f_emp + l2 * theta

* ``V_theta`` are the soft values (:func:`solve.soft_value_iteration`, the backward pass);
* ``f_exp = sum_{s,a} D[s, a] phi[s, a]`` with ``D`` the discounted state-action
  occupancy of the MaxEnt policy ``exp(Q - V)`` from ``p0`` (the forward pass);
* ``p0`` is the empirical start distribution of the trajectories and
  ``f_emp = mean_i sum_t gamma^t phi[s_t^i, a_t^i]`` - both sides are discounted
  sums from t = 0 per trajectory, averaged over trajectories, so they are on the
  same scale (each sums occupancy to 1 / (1 - gamma)).

``NLL`` is the dual of the maximum-causal-entropy feature-matching problem; it
is convex in ``theta`` and its gradient is exactly "expected minus empirical
feature counts". For deterministic dynamics it equals minus the discounted
log-likelihood ``sum_t gamma^t log pi_theta(a_t | s_t)`` of the demonstrations
up to the tail term ``gamma^T V(s_T)`` (the sum telescopes). A demonstration is taken to continue after its last step
with zero features - for the debris task, the expert idles (``noop``, whose
features are all 0) once the table and its hand are empty.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.optimize as so

from . import solve
from .mdp import MDP


class TrajectoryError(ValueError):
    """A demonstration that cannot be used: names the trajectory and the step."""

    def __init__(self, trajectory: int, step: int | None, reason: str) -> None:
        self.trajectory = trajectory
        self.step = step
        where = f"trajectory {trajectory}" + ("" if step is None else f" step {step}")
        super().__init__(f"{where}: {reason}")


def validate_trajectories(mdp: MDP, trajectories: Sequence[Sequence[tuple[object, object]]]) -> list[np.ndarray]:
    """Each trajectory as an (n, 2) int array of (state, action), or :class:`TrajectoryError`.

    Accepts action indices or action names (when the MDP has names)."""
    if len(trajectories) == 0:
        raise TrajectoryError(0, None, "no trajectories given")
    names = {n: i for i, n in enumerate(mdp.action_names)}
    S, A = mdp.n_states, mdp.n_actions
    out: list[np.ndarray] = []
    for i, traj in enumerate(trajectories):
        if len(traj) == 0:
            raise TrajectoryError(i, None, "is empty")
        arr = np.empty((len(traj), 2), dtype=np.int64)
        for t, pair in enumerate(traj):
            try:
                s, a = pair
            except (TypeError, ValueError):
                raise TrajectoryError(i, t, f"expected a (state, action) pair, got {pair!r}") from None
            if isinstance(a, str):
                if a not in names:
                    raise TrajectoryError(i, t, f"unknown action {a!r}; expected one of {list(mdp.action_names)}")
                a = names[a]
            if isinstance(s, bool) or not isinstance(s, int | np.integer):
                raise TrajectoryError(i, t, f"state {s!r} is not an integer state index")
            if isinstance(a, bool) or not isinstance(a, int | np.integer):
                raise TrajectoryError(i, t, f"action {a!r} is not an action index")
            if not 0 <= s < S:
                raise TrajectoryError(i, t, f"state {s} is out of range 0..{S - 1}")
            if not 0 <= a < A:
                raise TrajectoryError(i, t, f"unknown action {a}; action indices are 0..{A - 1}")
            arr[t] = (s, a)
        out.append(arr)
    return out


def empirical_statistics(mdp: MDP, trajectories: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """``(f_emp[k], p0[s])``: mean discounted feature counts and the start distribution."""
    f = np.zeros(mdp.n_features)
    p0 = np.zeros(mdp.n_states)
    for tr in trajectories:
        disc = mdp.gamma ** np.arange(len(tr)) if mdp.gamma > 0 else (np.arange(len(tr)) == 0).astype(float)
        f += disc @ mdp.phi[tr[:, 0], tr[:, 1]]
        p0[tr[0, 0]] += 1.0
    n = len(trajectories)
    return f / n, p0 / n


@dataclass(frozen=True)
class IRLResult:
    """Learned ``weights[k]``; the MaxEnt ``soft_policy[s, a]``; the ``greedy_policy[s]`` of the
    learned reward (exact optimal policy, lowest index among ties) with its ``Q[s, a]``;
    optimiser iterations / function evaluations, convergence flag and message, the final
    objective and gradient norm, wall time (s)."""

    weights: np.ndarray
    soft_policy: np.ndarray
    greedy_policy: np.ndarray
    Q: np.ndarray
    iterations: int
    evaluations: int
    converged: bool
    message: str
    nll: float
    grad_norm: float
    wall_s: float


class Objective:
    """``NLL(theta)`` and its gradient for fixed demonstrations (warm-starts the soft values)."""

    def __init__(self, mdp: MDP, f_emp: np.ndarray, p0: np.ndarray, *, l2: float = 0.0, tol: float = 1e-10):
        self.mdp = mdp
        self.f_emp = np.asarray(f_emp, dtype=float)
        self.p0 = np.asarray(p0, dtype=float)
        self.l2 = float(l2)
        self.tol = tol
        self._V: np.ndarray | None = None
        self.evaluations = 0
        self.T: solve.Transition = mdp.T

    def soft(self, theta: np.ndarray) -> solve.SoftResult:
        R = self.mdp.reward(theta)
        res = solve.soft_value_iteration(self.T, R, self.mdp.gamma, tol=self.tol, V0=self._V)
        self._V = res.V
        return res

    def __call__(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        self.evaluations += 1
        theta = np.asarray(theta, dtype=float)
        res = self.soft(theta)
        D = solve.state_action_occupancy(self.T, res.policy, self.p0, self.mdp.gamma)
        f_exp = np.einsum("sa,sak->k", D, self.mdp.phi)
        value = float(self.p0 @ res.V - theta @ self.f_emp + 0.5 * self.l2 * theta @ theta)
        grad = f_exp - self.f_emp + self.l2 * theta
        return value, grad


def maxent_irl(
    mdp: MDP,
    trajectories: Sequence[Sequence[tuple[object, object]]],
    *,
    l2: float = 1e-3,
    theta0: np.ndarray | None = None,
    gtol: float = 1e-6,
    max_iter: int = 200,
    soft_tol: float = 1e-10,
) -> IRLResult:
    """MaxEnt IRL on ``mdp`` from ``trajectories`` (lists of (state_index, action_index)).

    ``l2`` is the L2 weight on theta (keeps the weights of never-demonstrated
    features, e.g. wrong-bin drops, finite); ``theta0`` defaults to zeros;
    L-BFGS-B stops at projected gradient ``<= gtol`` or ``max_iter`` iterations.
    Raises :class:`TrajectoryError` for a bad demonstration.
    """
    t0 = time.perf_counter()
    trajs = validate_trajectories(mdp, trajectories)
    f_emp, p0 = empirical_statistics(mdp, trajs)
    obj = Objective(mdp, f_emp, p0, l2=l2, tol=soft_tol)
    x0 = np.zeros(mdp.n_features) if theta0 is None else np.asarray(theta0, dtype=float)
    opt = so.minimize(obj, x0, jac=True, method="L-BFGS-B", options={"gtol": gtol, "maxiter": max_iter})
    theta = np.asarray(opt.x, dtype=float)
    soft = obj.soft(theta)
    _, grad = obj(theta)
    # the MaxEnt policy's mode is (nearly) optimal for the learned reward: polish it exactly
    best = solve.optimal_solution(mdp.T, mdp.reward(theta), mdp.gamma, policy0=solve.greedy_policy(soft.Q))
    return IRLResult(
        weights=theta,
        soft_policy=soft.policy,
        greedy_policy=best.policy,
        Q=best.Q,
        iterations=int(opt.nit),
        evaluations=obj.evaluations,
        converged=bool(opt.success),
        message=str(opt.message),
        nll=float(opt.fun),
        grad_norm=float(np.max(np.abs(grad))),
        wall_s=time.perf_counter() - t0,
    )
