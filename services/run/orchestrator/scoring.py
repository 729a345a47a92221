"""Scoring: a phase in the expert's own terms, what IRL learned against the expert's truth, and
the thesis's table 4.2 (L∞ of the Bayes-adaptive counts every 100 episodes).

The orchestrator alone knows the expert's weights (the evaluation); nothing here talks to a process."""

from __future__ import annotations

from typing import Any

import numpy as np

from protocols import messages as m
from protocols.keys import robot_kind
from protocols.task import FEATURES, N_STATES, TaskParams
from services.nodes.planner import measures
from services.nodes.planner.mdp import MDP

from .config import EXPERT, LEARNER, RunConfig
from .errors import ExperimentError
from .monitor import PhaseResult, Sort

SORT_FEATURE = {
    ("red", "red"): "red_in_red",
    ("green", "green"): "green_in_green",
    ("red", "green"): "red_in_green",
    ("green", "red"): "green_in_red",
}
"""(debris colour, bin) -> the feature a drop there fires (protocols.task.FEATURES)."""


def sort_value(sort: Sort, weights: tuple[float, ...]) -> float:
    """What ``sort`` is worth to an expert of ``weights``: the weight of the feature it fires; a
    drop on the floor (a discard) fires none and is worth 0."""
    feature = SORT_FEATURE.get((sort.colour, sort.where))
    return float(weights[FEATURES.index(feature)]) if feature is not None else 0.0


def expert_terms(r: PhaseResult, weights: tuple[float, ...]) -> dict[str, Any]:
    """A phase measured by the expert's own reward ``weights``: sorts it values (> 0) and penalises
    (< 0), in total and by the learner, floor drops by the learner, and its undiscounted return,
    Σ sort values + action_penalty × the non-noop skills the expert ran (the learner's actions
    cost the expert nothing; whoever sorted, the debris is sorted). For DESIGN.md's default weights
    ``valued_sorts`` is ``sorted_correct`` and ``penalised_sorts`` ``sorted_wrong``."""
    values = [sort_value(s, weights) for s in r.sorts]
    # a team's robots by kind (protocols.keys.robot_kind): today's names are their kinds
    by_learner = [(s, v) for s, v in zip(r.sorts, values, strict=True) if robot_kind(s.robot) == LEARNER]
    penalty = float(weights[FEATURES.index("action_penalty")])
    expert_actions = sum(n for who, n in r.actions.items() if robot_kind(who) == EXPERT)
    return {
        "return": sum(values) + penalty * expert_actions,
        "sort_value": sum(values),
        "valued_sorts": sum(1 for v in values if v > 0),
        "penalised_sorts": sum(1 for v in values if v < 0),
        "neutral_sorts": sum(1 for v in values if v == 0),
        "valued_by_learner": sum(1 for _, v in by_learner if v > 0),
        "penalised_by_learner": sum(1 for _, v in by_learner if v < 0),
        "floor_by_learner": sum(1 for s, _ in by_learner if s.where == "floor"),
        "sorts_by_learner": len(by_learner),
        "expert_actions": expert_actions,
        "learner_actions": sum(n for who, n in r.actions.items() if robot_kind(who) == LEARNER),
    }


def score_irl(mdp: MDP, tr: measures.Truth, rep: m.IrlReply) -> dict[str, Any]:
    """An unscored :class:`protocols.messages.IrlReply` measured on ``mdp`` against its truth ``tr``
    (:func:`services.nodes.planner.measures.truth`): the figures of
    :meth:`services.nodes.planner.pipeline.RewardReport.figures`, and what the reply says besides."""
    policy = np.frombuffer(rep.policy, dtype=np.uint8).astype(np.int64)
    if policy.shape != (N_STATES,):
        raise ExperimentError(f"planner irl: a policy of {policy.size} states, expected {N_STATES}")
    ile, per_state = measures.ile(mdp, tr, policy)
    div = measures.policy_divergence(tr, policy, rep.visited)
    return {
        "episode": rep.episode,
        "weights": list(rep.weights),
        "ile": ile,
        "ile_per_state_mean": float(np.mean(per_state)),
        "policy_divergence_pct": div.pct,
        "policy_divergence_visited_pct": div.visited_pct,
        "strict_divergence_pct": div.strict_pct,
        "wall_s": rep.wall_s,
        "iterations": float(rep.iterations),
        "converged": rep.converged,
        "n_steps": float(rep.n_steps),
        "n_truncated": rep.n_truncated,
        "n_visited": div.n_visited,
    }


def table_4_2(cfg: RunConfig) -> dict[str, Any]:
    """Mean L∞ every 100 episodes over seeds, random vs active, with the abstract sampler.

    Runs in this process (pure functions): it measures the sampling procedure
    itself, with the expert on its optimal policy.
    """
    from services.nodes.planner import bayes, tables
    from services.nodes.planner.mdp import debris_mdp
    from services.nodes.planner.measures import truth

    p = TaskParams(true_weights=cfg.expert_weights)
    space = bayes.InteractionSpace(p)
    pol = truth(debris_mdp(p, lane=p.expert_lane)).policy
    sampler = bayes.AbstractSampler(p)
    true = sampler.true_collision(space)
    seeds = tuple(range(cfg.table42_seeds))
    col = tables.linf_columns(
        "abstract",
        lambda _s: sampler,
        true,
        expert_policy=pol,
        space=space,
        seeds=seeds,
        config=bayes.SamplingConfig(episodes=max(cfg.episodes, 100)),
        ties=(cfg.tie,),
    )[cfg.tie]
    return {
        "episodes": col["episodes"],
        "linf_mean": col["linf_mean"],
        "linf_active_mean": col["linf_active_mean"],
        "table42_seeds": list(seeds),
        "table42_sampler": "abstract",
        "note": f"Counts tied by `{cfg.tie}` (see services/nodes/planner/bayes.py); L∞ over every (s, a) cell of "
        f"S_I × A_I; mean over {len(seeds)} seeds.",
    }
