"""The learner's three planning steps composed (pure; no I/O).

1. :func:`learn_reward` - MaxEnt IRL on the observed trajectories, measured
   (ILE, policy divergence) against the true weights when they are known;
2. :func:`learn_interactions` - Bayes-adaptive sampling of the interaction
   space with the expert on its IRL-derived policy;
3. :func:`respond` - the best response on the joint space.

The planner process (:mod:`services.nodes.planner.__main__`), offline IRL
(:mod:`services.nodes.planner.offline`) and the benchmarks call these, so every
path measures the same thing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from protocols import task

from . import bayes, best_response, measures, posterior
from .irl import maxent_irl
from .mdp import MDP, cut_with_end, end_of, is_prefix


@dataclass(frozen=True)
class RewardReport:
    """Learned ``weights[k]``, greedy ``policy[s]``, and - with true weights - ILE and divergence."""

    weights: np.ndarray
    policy: np.ndarray
    iterations: int
    converged: bool
    wall_s: float
    n_steps: int
    n_truncated: int = 0
    """How many trajectories entered IRL as prefixes (their observation window closed first)."""
    ile: float = float("nan")
    ile_per_state: np.ndarray | None = None
    divergence_pct: float = float("nan")
    divergence_visited_pct: float = float("nan")
    strict_divergence_pct: float = float("nan")

    def figures(self) -> dict[str, float | list[float]]:
        return {
            "weights": [float(w) for w in self.weights],
            "ile": self.ile,
            "policy_divergence_pct": self.divergence_pct,
            "policy_divergence_visited_pct": self.divergence_visited_pct,
            "strict_divergence_pct": self.strict_divergence_pct,
            "ile_per_state_mean": float(np.mean(self.ile_per_state))
            if self.ile_per_state is not None
            else float("nan"),
            "wall_s": self.wall_s,
            "iterations": float(self.iterations),
            "n_steps": float(self.n_steps),
        }


def learn_reward(
    mdp: MDP,
    trajectories: Sequence[Sequence[tuple[int, int]]],
    *,
    ends: Sequence[str] | None = None,
    max_debris: int = 0,
    true_weights: Sequence[float] | np.ndarray | None = None,
    truncation: Literal["prefix", "stopped"] = "prefix",
    vote: bool = True,
    committee: posterior.Committee | None = None,
) -> RewardReport:
    """MaxEnt IRL on ``trajectories`` (each cut to its first ``max_debris`` sorts if > 0), and with
    ``vote`` the committee's posterior-predictive policy where the demonstrations leave the
    expert's action open (:mod:`services.nodes.planner.posterior`; its committee is built once per
    process and MDP, about a second, and not counted in ``wall_s``; ``committee`` gives another).

    ``ends[i]`` says how trajectory ``i`` ended (``protocols.task.TRAJECTORY_ENDS``, as the
    observer recorded it; default: guessed by :func:`services.nodes.planner.mdp.end_of`). A cut that
    shortens a trajectory closes its observation window. Only a closed window makes a
    *prefix* of the expert's episode: with ``truncation="prefix"`` it enters IRL as one
    (:mod:`services.nodes.planner.irl`); ``"stopped"`` reads it as if the expert had stopped there
    (the reading before prefixes were modelled, kept for comparison). A finished task and an
    expert that went idle with debris left are whole demonstrations.

    With ``true_weights`` (or ``mdp.true_weights``) the result is measured:
    ILE over all states and tie-aware policy divergence over all and over
    visited states. Raises :class:`services.nodes.planner.irl.TrajectoryError` on a
    bad trajectory.
    """
    if truncation not in ("prefix", "stopped"):
        raise ValueError(f"truncation={truncation!r}: expected 'prefix' or 'stopped'")
    given = [end_of(mdp, t) for t in trajectories] if ends is None else list(ends)
    if len(given) != len(trajectories):
        raise ValueError(f"ends has {len(given)} entries for {len(trajectories)} trajectories")
    pairs = [cut_with_end(mdp, t, e, max_debris) for t, e in zip(trajectories, given, strict=True)]
    trajs = [t for t, _ in pairs]
    cut = [truncation == "prefix" and is_prefix(e) for _, e in pairs]
    res = maxent_irl(mdp, trajs, truncated=cut, committee=(committee or posterior.committee_for(mdp)) if vote else None)
    n_steps = sum(len(t) for t in trajs)
    w = true_weights if true_weights is not None else mdp.true_weights
    if w is None:
        return RewardReport(
            res.weights, res.greedy_policy, res.iterations, res.converged, res.wall_s, n_steps, sum(cut)
        )
    tr = measures.truth(mdp, w)
    ile, per_state = measures.ile(mdp, tr, res.greedy_policy)
    div = measures.policy_divergence(tr, res.greedy_policy, measures.visited_states(trajs))
    return RewardReport(
        res.weights,
        res.greedy_policy,
        res.iterations,
        res.converged,
        res.wall_s,
        n_steps,
        sum(cut),
        ile=ile,
        ile_per_state=per_state,
        divergence_pct=div.pct,
        divergence_visited_pct=div.visited_pct,
        strict_divergence_pct=div.strict_pct,
    )


def default_tie(sampler: str) -> bayes.Tie:
    """The thesis's abstract model has one P(collision) for all of S_I x A_I, so its cells are
    exchangeable; in physics a collision depends on what both arms do."""
    return "all" if sampler == "abstract" else "expert_action"


LEARNER_SAMPLING = bayes.SamplingConfig(tie="action")
"""The learner's default: counts pooled per learner action."""


def learn_interactions(
    sampler: bayes.Sampler,
    expert_policy: np.ndarray,
    *,
    seed: int,
    true_collision: np.ndarray | float,
    params: task.TaskParams = task.DEFAULT_PARAMS,
    config: bayes.SamplingConfig = LEARNER_SAMPLING,
) -> bayes.SamplingResult:
    """Bayes-adaptive counts over S_I x A_I from ``config.episodes`` sampled episodes (seeded);
    ``config.batch`` episodes at a time for samplers that run them in parallel."""
    space = bayes.InteractionSpace(params)
    return bayes.run_sampling(
        space, sampler, expert_policy, np.random.default_rng(seed), true_collision=true_collision, config=config
    )


def respond(
    mdp: MDP,
    expert_policy: np.ndarray,
    weights: np.ndarray,
    counts: bayes.DirichletCounts,
    *,
    config: best_response.InteractionConfig | None = None,
    params: task.TaskParams = task.DEFAULT_PARAMS,
) -> best_response.BestResponse:
    """π_L on the joint space: expert on ``expert_policy``, learned reward, learned collisions."""
    cp = bayes.collision_table(counts, params)
    jm = best_response.debris_joint_mdp(
        mdp, expert_policy, weights, cp, config=config or best_response.InteractionConfig(), params=params
    )
    return best_response.best_response(jm)
