"""metrics.json: what one trial measured (:class:`TrialRecord`), its summary on ``run/result``, and
the run's metrics (DESIGN.md's 'Machine-readable outputs', plus what else helps)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from protocols import messages as m
from protocols.task import FEATURES, TRUE_WEIGHTS

from .config import RunConfig
from .monitor import PhaseResult
from .scoring import expert_terms, sort_value


@dataclass
class TrialRecord:
    """Everything measured in one trial."""

    trial: int
    seed: int
    expert: PhaseResult
    irl: dict[str, Any] = field(default_factory=dict)
    irl5: dict[str, Any] = field(default_factory=dict)
    sampling: m.SampleReply | None = None
    best_response: m.BestResponseReply | None = None
    team: PhaseResult | None = None
    wall_s: float = 0.0
    observer_match_pct: float = float("nan")
    """How many of the expert's succeeded skills (its own log) the observer inferred, in order (%)."""
    expert_weights: tuple[float, ...] = TRUE_WEIGHTS
    """The run's expert weights, which the trial's phases are valued by (the evaluation)."""
    irl_by_expert: dict[str, dict[str, Any]] = field(default_factory=dict)
    """A team of several experts: each expert's IRL, scored (the first's is also ``irl``)."""


def trial_summary(rec: TrialRecord) -> dict[str, float]:
    w = rec.expert_weights
    out = {
        "expert_sorted_correct": float(rec.expert.sorted_correct),
        "expert_return": expert_terms(rec.expert, w)["return"],
        "expert_sim_time_s": rec.expert.sim_time_s,
        "expert_rtf": rec.expert.rtf,
        "wall_s": rec.wall_s,
    }
    for k in ("policy_divergence_pct", "ile", "wall_s"):
        v = rec.irl.get(k)
        if isinstance(v, (int, float)):
            out[f"irl_{k}"] = float(v)
    if rec.team is not None:
        out.update(
            team_sorted_correct=float(rec.team.sorted_correct),
            team_sim_time_s=rec.team.sim_time_s,
            team_collisions=float(rec.team.contacts),
            team_rtf=rec.team.rtf,
            team_return=expert_terms(rec.team, w)["return"],
            team_penalised_by_learner=float(expert_terms(rec.team, w)["penalised_by_learner"]),
        )
    return {k: v for k, v in out.items() if math.isfinite(v)}


def returns_by_expert(r: PhaseResult, weights: dict[str, tuple[float, ...]]) -> dict[str, float]:
    """Each expert's undiscounted return in its own terms (``weights[expert]``, its own): every sort
    valued by its weights (whoever sorted, the debris is sorted) plus its action penalty times the
    non-noop skills *it* ran."""
    out = {}
    for e, w in weights.items():
        values = sum(sort_value(s, w) for s in r.sorts)
        out[e] = values + float(w[FEATURES.index("action_penalty")]) * r.actions.get(e, 0)
    return out


def _phase_json(results: list[PhaseResult], weights: tuple[float, ...] = TRUE_WEIGHTS) -> dict[str, Any]:
    terms = [expert_terms(r, weights) for r in results]
    return {
        "ended": [r.ended for r in results],
        "ended_at_s": [r.clock_s for r in results],
        **{k: [t[k] for t in terms] for k in expert_terms(PhaseResult(0), weights)},
        "sorts": [[s._asdict() for s in r.sorts] for r in results],
        "sorted_correct": [r.sorted_correct for r in results],
        "sorted_wrong": [r.sorted_wrong for r in results],
        "on_floor": [r.on_floor for r in results],
        "sim_time_s": [r.sim_time_s for r in results],
        "sim_time_at_sort_s": [r.sim_time_at_sort_s for r in results],
        "sorted_order": [r.sorted_order for r in results],
        "rtf": [r.rtf for r in results],
        "wall_s": [r.wall_s for r in results],
        "failed_skills": [sum(r.failed_skills.values()) for r in results],
        "skills": [sum(r.skills.values()) for r in results],
        "replans": [sum(r.replans.values()) for r in results],
        "contacts": [r.contacts for r in results],
        "timed_out": [r.timed_out for r in results],
    }


def metrics_of(cfg: RunConfig, records: list[TrialRecord], wall_s: float, table42: dict[str, Any]) -> dict[str, Any]:
    """DESIGN.md's 'Machine-readable outputs', plus what else helps."""

    def irl_list(name: str, src: str = "irl") -> list[Any]:
        return [getattr(r, src).get(name) for r in records]

    out: dict[str, Any] = {
        "trials": len(records),
        "seed": cfg.seed,
        "wall_s": wall_s,
        "expert_weights": [float(w) for w in cfg.expert_weights],
        "features": list(FEATURES),
        "n_debris": cfg.n_debris,
        "phase": cfg.phase,
        "team_spec": cfg.team_spec.text(),
        "robots": [{"name": r.name, "role": r.role, "lane": r.lane} for r in cfg.team_spec.robots],
        "stacks": cfg.stacks,
        "control_dt": cfg.control_dt,
        "physics_dt": cfg.physics_dt,
        "seeds": [r.seed for r in records],
        "trial_wall_s": [r.wall_s for r in records],
        "expert": _phase_json([r.expert for r in records], cfg.expert_weights),
        "observer_match_pct": [r.observer_match_pct for r in records],
    }
    if cfg.team:
        teams = [r.team for r in records if r.team is not None]
        out["irl"] = {
            "policy_divergence_pct": irl_list("policy_divergence_pct"),
            "policy_divergence_5_debris_pct": irl_list("policy_divergence_pct", "irl5"),
            "policy_divergence_visited_pct": irl_list("policy_divergence_visited_pct"),
            "strict_divergence_pct": irl_list("strict_divergence_pct"),
            "ile": irl_list("ile"),
            "ile_5_debris": irl_list("ile", "irl5"),
            "ile_per_state": irl_list("ile_per_state_mean"),
            "weights": irl_list("weights"),
            "wall_s": irl_list("wall_s"),
            "n_steps": irl_list("n_steps"),
            "n_truncated": irl_list("n_truncated"),
            "converged": irl_list("converged"),
        }
        if any(r.irl_by_expert for r in records):
            out["irl"]["by_expert"] = [
                {
                    e: {k: s.get(k) for k in ("policy_divergence_pct", "ile", "weights")}
                    for e, s in r.irl_by_expert.items()
                }
                for r in records
            ]
        out["bayes_adaptive"] = {
            "sampler": cfg.sampler,
            "tie": cfg.tie,
            "per_trial_linf_final": [r.sampling.linf[-1] if r.sampling and r.sampling.linf else None for r in records],
            "per_trial_wall_s": [r.sampling.wall_s if r.sampling else None for r in records],
            **table42,
        }
        team = _phase_json(teams, cfg.expert_weights)
        team["collisions"] = team.pop("contacts")
        team["disasters"] = sum(1 for t in teams if t.hard_lock)
        team["best_response_s"] = [
            r.best_response.build_s + r.best_response.solve_s if r.best_response else 0.0 for r in records
        ]
        out["team"] = team
    if not cfg.is_default_team:  # each expert's own return (its weights, its own actions), alone and in the team
        own = {cfg.team_spec.names[i]: cfg.weights_of(cfg.team_spec.names[i]) for i in cfg.team_spec.experts}
        if not cfg.uniform_weights:
            out["expert_weights_by"] = {e: [float(x) for x in w] for e, w in own.items()}
        out["expert"]["return_by_expert"] = [returns_by_expert(r.expert, own) for r in records]
        if "team" in out:
            out["team"]["return_by_expert"] = [returns_by_expert(r.team, own) for r in records if r.team is not None]
    return out
