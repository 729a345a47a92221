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
up to the tail term ``gamma^T V(s_T)`` (the sum telescopes). A *complete*
demonstration is taken to continue after its last step with zero features - for
the debris task, the expert idles (``noop``, whose features are all 0) once the
table and its hand are empty.

A *truncated* demonstration (``truncated=True``: the observer stopped watching,
e.g. after the first 5 of 12 debris; the expert went on) must not be read that
way: "the expert stopped with debris left" is evidence that working does not
pay, and it lowers the learned reward-to-penalty ratio until the policy drops a
red debris at the table to gamble on a green. A prefix enters the objective by
its own likelihood only, the unobserved rest marginalised under the model::

    NLL_prefix(theta) = - sum_t gamma^t (Q_theta[s_t, a_t] - V_theta[s_t])
    grad              = F . nu_prefix - sum_t gamma^t phi[s_t, a_t]

with ``F[s, k]`` the soft policy's discounted feature counts from ``s`` (the
derivative of ``V[s]``) and ``nu_prefix = sum_t gamma^t (e_{s_t} - gamma
T[s_t, a_t, .])`` a signed start measure - so complete and truncated
demonstrations share one forward pass from ``nu = p0 + sum nu_prefix``
(:class:`Demonstrations`). This term is not convex in general; L-BFGS-B starts
from zero. Inside a prefix the expert never idles, so the data cannot tell a
cost of moving from a reward for it: the debris MDP supplies the designer's
sign prior ``action_penalty <= 0`` (``MDP.weight_bounds``), the likelihood then
pushes the penalty to that bound, and the learned reward is indifferent between
idling and any move that gains nothing; among such tied optimal actions the
greedy policy takes the MDP's ``idle_action``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.optimize as so

from protocols.errors import UsageError

from . import posterior, solve
from .mdp import MDP


class TrajectoryError(UsageError, ValueError):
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


@dataclass(frozen=True)
class Demonstrations:
    """The sufficient statistics of the demonstrations for :class:`Objective`, each a mean over
    the ``n`` trajectories.

    * ``f_emp[k]``: discounted feature counts ``sum_t gamma^t phi[s_t, a_t]`` (all trajectories);
    * ``f_complete[k]``, ``p0[s]``: the same counts and the start distribution of the
      complete trajectories only (they enter as ``V(s_0) - theta . f``);
    * ``prefix``: the (state, action) steps of the truncated trajectories, concatenated, and
      ``prefix_w`` their weights ``gamma^t / n`` (they enter as ``-sum_t gamma^t log pi(a_t|s_t)``);
    * ``nu[s]``: the signed start measure of the expected counts: ``p0`` plus, per truncated
      step, ``w (e_{s_t} - gamma T[s_t, a_t, .])``, so that the gradient is one forward pass.
    """

    f_emp: np.ndarray
    f_complete: np.ndarray
    p0: np.ndarray
    prefix: np.ndarray
    prefix_w: np.ndarray
    nu: np.ndarray


def _discounts(gamma: float, n: int) -> np.ndarray:
    out: np.ndarray = gamma ** np.arange(n) if gamma > 0 else (np.arange(n) == 0).astype(float)
    return out


def empirical_statistics(
    mdp: MDP, trajectories: Sequence[np.ndarray], truncated: Sequence[bool] | None = None
) -> Demonstrations:
    """The statistics of validated ``trajectories``; ``truncated[i]`` marks a prefix (default: none)."""
    n = len(trajectories)
    cut = [False] * n if truncated is None else [bool(x) for x in truncated]
    if len(cut) != n:
        raise ValueError(f"truncated has {len(cut)} flags for {n} trajectories")
    S, A, K = mdp.n_states, mdp.n_actions, mdp.n_features
    f = np.zeros(K)
    fc = np.zeros(K)
    p0 = np.zeros(S)
    steps: list[np.ndarray] = []
    weights: list[np.ndarray] = []
    for tr, is_cut in zip(trajectories, cut, strict=True):
        disc = _discounts(mdp.gamma, len(tr))
        counts = disc @ mdp.phi[tr[:, 0], tr[:, 1]]
        f += counts
        if is_cut:
            steps.append(tr)
            weights.append(disc / n)
        else:
            fc += counts
            p0[tr[0, 0]] += 1.0
    prefix = np.concatenate(steps) if steps else np.empty((0, 2), dtype=np.int64)
    w = np.concatenate(weights) if weights else np.empty(0)
    nu = p0 / n
    if len(w):
        np.add.at(nu, prefix[:, 0], w)
        nu -= mdp.gamma * np.asarray(mdp.T[prefix[:, 0] * A + prefix[:, 1]].T @ w).ravel()
    return Demonstrations(f / n, fc / n, p0 / n, prefix, w, nu)


@dataclass(frozen=True)
class IRLResult:
    """Learned ``weights[k]``; the MaxEnt ``soft_policy[s, a]``; the ``greedy_policy[s]`` of the
    learned reward (exact optimal policy; among tied optimal actions the MDP's idle action if it
    has one, else the lowest index) with its ``Q[s, a]``; optimiser iterations / function
    evaluations, convergence flag and message, the final objective and gradient norm, wall time (s)."""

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
    maxent_weights: np.ndarray | None = None
    """The MaxEnt fit's weights when a committee vote chose the policy (``weights`` is then the
    committee member that agrees most with the vote, at the fit's scale)."""
    maxent_policy: np.ndarray | None = None
    """The MaxEnt fit's greedy policy when a committee vote chose ``greedy_policy``."""
    support: np.ndarray | None = None
    """Per state, the share of the kept committee members for which the chosen action is optimal."""
    committee_kept: int = 0
    unexplained: int = 0
    """Demonstrated steps that no kept committee member explains (0: every step is explained)."""


class Objective:
    """``NLL(theta)`` and its gradient for fixed demonstrations (warm-starts the soft values)."""

    def __init__(self, mdp: MDP, demos: Demonstrations, *, l2: float = 0.0, tol: float = 1e-10):
        self.mdp = mdp
        self.demos = demos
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
        d = self.demos
        res = self.soft(theta)
        D = solve.state_action_occupancy(self.T, res.policy, d.nu, self.mdp.gamma)
        f_exp = np.einsum("sa,sak->k", D, self.mdp.phi)
        value = float(d.p0 @ res.V - theta @ d.f_complete + 0.5 * self.l2 * theta @ theta)
        if len(d.prefix_w):
            s, a = d.prefix[:, 0], d.prefix[:, 1]
            value -= float(d.prefix_w @ (res.Q[s, a] - res.V[s]))
        grad = f_exp - d.f_emp + self.l2 * theta
        return value, grad


def _prefer_idle(mdp: MDP, best: solve.VIResult) -> np.ndarray:
    if mdp.idle_action is None:
        return best.policy
    tied = solve.optimal_action_mask(best.Q)[:, mdp.idle_action]
    return np.where(tied, mdp.idle_action, best.policy).astype(np.int64)


@dataclass(frozen=True)
class FitConfig:
    """The MaxEnt objective's regulariser and L-BFGS-B's stopping rules (:func:`maxent_irl`).

    ``l2`` weighs |theta|^2 (keeps the weights of never-demonstrated features finite);
    the optimiser stops at projected gradient ``<= gtol``, a relative reduction of the
    objective ``<= ftol`` or ``max_iter`` iterations; ``soft_tol`` ends the soft-value
    backward pass."""

    l2: float = 1e-3
    gtol: float = 1e-6
    ftol: float = 1e-13
    max_iter: int = 200
    soft_tol: float = 1e-10
    restart_above: float = 1e-3
    """A fit that stopped on ``ftol`` with a projected gradient above this is restarted from where it
    stopped (a fresh curvature estimate), while each restart still lowers the objective."""
    max_restarts: int = 5


DEFAULT_FIT = FitConfig()


def maxent_irl(
    mdp: MDP,
    trajectories: Sequence[Sequence[tuple[object, object]]],
    *,
    truncated: bool | Sequence[bool] = False,
    theta0: np.ndarray | None = None,
    committee: posterior.Committee | None = None,
    fit: FitConfig = DEFAULT_FIT,
) -> IRLResult:
    """MaxEnt IRL on ``mdp`` from ``trajectories`` (lists of (state_index, action_index)).

    With a ``committee`` (:mod:`services.nodes.planner.posterior`), the greedy policy is the
    committee's posterior-predictive vote among the rewards that explain every demonstrated
    step, the MaxEnt fit's own greedy action deciding equal shares; ``weights`` is then the
    member that agrees most with the vote (scaled to the fit's largest weight) and the fit is
    kept in ``maxent_weights`` / ``maxent_policy``.

    ``truncated`` marks demonstrations that are prefixes of longer ones (one flag for
    all, or one per trajectory; module docstring). ``fit.l2`` is the L2 weight on theta
    (keeps the weights of never-demonstrated features, e.g. wrong-bin drops,
    finite); ``mdp.weight_bounds`` constrain the weights; ``theta0`` defaults to
    zeros (clipped into the bounds); L-BFGS-B stops at projected gradient
    ``<= fit.gtol``, a relative reduction of the objective ``<= fit.ftol`` or
    ``fit.max_iter`` iterations. ``ftol`` is far below scipy's default (2.2e-9): the objective is
    flat along the weights' scale (sort weights reach the hundreds), and the
    default stopped some recorded episodes early, at a reward-to-penalty ratio
    that drops a red debris at the table. Raises :class:`TrajectoryError` for a
    bad demonstration.
    """
    t0 = time.perf_counter()
    trajs = validate_trajectories(mdp, trajectories)
    flags = [truncated] * len(trajs) if isinstance(truncated, bool) else truncated
    obj = Objective(mdp, empirical_statistics(mdp, trajs, flags), l2=fit.l2, tol=fit.soft_tol)
    bounds = list(mdp.weight_bounds) or None
    x0 = np.zeros(mdp.n_features) if theta0 is None else np.asarray(theta0, dtype=float)
    if bounds is not None:
        lo = np.array([-np.inf if b[0] is None else b[0] for b in bounds])
        hi = np.array([np.inf if b[1] is None else b[1] for b in bounds])
        x0 = np.clip(x0, lo, hi)
    options = {"gtol": fit.gtol, "ftol": fit.ftol, "maxiter": fit.max_iter}

    def projected(theta: np.ndarray) -> np.ndarray:
        _, grad = obj(theta)
        if bounds is not None:  # a bound that holds a weight back is not a residual
            grad = np.where(((theta <= lo) & (grad > 0)) | ((theta >= hi) & (grad < 0)), 0.0, grad)
        return np.asarray(grad, dtype=float)

    opt = so.minimize(obj, x0, jac=True, method="L-BFGS-B", bounds=bounds, options=options)
    nit = int(opt.nit)
    # The objective is flat along the weights' scale, so where L-BFGS-B's relative-reduction stop
    # fires depends on the floating point of the machine's BLAS (one recorded episode stopped with a
    # gradient of 19.7 on one CPU and below 1e-3 on another): restart from there while that helps.
    for _ in range(fit.max_restarts):
        if float(np.max(np.abs(projected(np.asarray(opt.x, dtype=float))))) <= fit.restart_above:
            break
        nxt = so.minimize(obj, opt.x, jac=True, method="L-BFGS-B", bounds=bounds, options=options)
        nit += int(nxt.nit)
        if not nxt.fun < opt.fun:
            break
        opt = nxt
    theta = np.asarray(opt.x, dtype=float)
    soft = obj.soft(theta)
    grad = projected(theta)
    # the MaxEnt policy's mode is (nearly) optimal for the learned reward: polish it exactly
    best = solve.optimal_solution(mdp.T, mdp.reward(theta), mdp.gamma, policy0=solve.greedy_policy(soft.Q))
    greedy = _prefer_idle(mdp, best)
    extra: dict[str, object] = {}
    weights = theta
    if committee is not None:
        steps = np.concatenate(trajs)
        prefs = [greedy] if mdp.idle_action is None else [greedy, np.full(mdp.n_states, mdp.idle_action)]
        v = posterior.vote(committee, steps, prefs)
        k = posterior.representative(committee, v)
        u = committee.directions[k]
        weights = u * (float(np.max(np.abs(theta))) / float(np.max(np.abs(u)))) if np.any(theta) else u.copy()
        extra = {
            "maxent_weights": theta,
            "maxent_policy": greedy,
            "support": v.support,
            "committee_kept": int(v.kept.sum()),
            "unexplained": v.unexplained,
        }
        greedy = v.policy
    return IRLResult(
        weights=weights,
        soft_policy=soft.policy,
        greedy_policy=greedy,
        Q=best.Q,
        iterations=nit,
        evaluations=obj.evaluations,
        converged=bool(opt.success),
        message=str(opt.message),
        nll=float(opt.fun),
        grad_norm=float(np.max(np.abs(grad))),
        wall_s=time.perf_counter() - t0,
        **extra,  # type: ignore[arg-type]
    )
