"""The services of a run as a launcher manifest, filled in from ``deploy/run.toml`` (:mod:`.topology`),
and the recording's ``apprentice.run`` metadata."""

from __future__ import annotations

import json
from typing import Any

from protocols.task import FEATURES, TaskParams, format_weights
from protocols.team import TeamSpec

from .config import EXPERT, LEARNER, RunConfig
from .topology import DEFAULT_MANIFEST, place, read_manifest, run_manifest


def build_manifest(cfg: RunConfig) -> dict[str, Any]:
    """The services of a run, as a launcher manifest dict: ``cfg.manifest`` (``deploy/run.toml``)
    filled in for this run (:mod:`.topology`).

    The expert's weights go to the expert controller (``--weights``) and to the recorder (the
    recording's ``apprentice.run`` metadata), to no other service."""
    p = TaskParams(true_weights=cfg.expert_weights)
    path = cfg.manifest or DEFAULT_MANIFEST
    team = cfg.team_spec
    variables = {
        "recording": str(cfg.out / cfg.recording),
        "run_metadata": run_metadata(cfg),
        "robots": f"{EXPERT}:{p.expert_lane},{LEARNER}:{p.learner_lane}"
        if cfg.is_default_team
        else ",".join(f"{r.name}:{r.lane}" for r in team.robots),
        "lanes": "" if cfg.is_default_team else f"--lanes={team.lanes}",
        "observed": ",".join(observed_robots(team)),
        "team_arg": "" if cfg.is_default_team else f"--team={team.text()}",
        "planner_blas_threads": "" if cfg.is_default_team else "1",
        "seed": str(cfg.seed),
        "n_debris": str(cfg.n_debris),
        "control_dt": repr(cfg.control_dt),
        "physics_dt": repr(cfg.physics_dt),
        "realtime": "--realtime" if cfg.realtime else "",
        "expert_weights": format_weights(cfg.expert_weights),
        "learner_behaviour": "learner" if cfg.team else "idle",
        "sampler": cfg.sampler,
        "episodes": str(cfg.episodes),
        "tie": cfg.tie,
        "active": "--active" if cfg.active else "",
        "view_port": str(cfg.view_port),
        "observer_source": "--source=camera" if cfg.observer_source == "camera" else "",  # today's args unchanged
        "camera_options": cfg.camera,
        "orchestrator_secret": cfg.orchestrator_secret,
    }
    conditions = {
        "record": cfg.record,
        "observer": cfg.observer or cfg.team,
        "team": cfg.team,
        "physics": cfg.sampler == "physics",
        "view": cfg.view,
        "camera": cfg.observer_source == "camera" and (cfg.observer or cfg.team),
    }
    members = {"robots": robot_members(cfg)}
    filled = run_manifest(
        read_manifest(path), variables, conditions, {"workers": cfg.workers}, source=str(path), members=members
    )
    planner = filled["services"].get("planner", {})
    if planner.get("env") == {"OPENBLAS_NUM_THREADS": ""}:  # today's run: the planner as it always was
        del planner["env"]
    if cfg.restarts is not None:  # --restarts N: every service's restart limit
        for body in filled["services"].values():
            body["respawn_max_retries"] = cfg.restarts
    return place(filled, cfg.hosts) if cfg.hosts else filled


def observed_robots(team: TeamSpec) -> tuple[str, ...]:
    """Whom the observer watches: every expert, and every learner that another learner acts on."""
    watched = {k for i in team.learners for k in team.neighbours(i)} | set(team.experts)
    return tuple(team.names[i] for i in range(team.n) if i in watched)


def robot_members(cfg: RunConfig) -> list[dict[str, str]]:
    """One controller per robot (``instances = "robots"`` of the manifest): its name (the service's
    and the role's), ``${robot_role}``, ``${robot_weights}`` (an expert's ``--weights``: its own,
    :meth:`.config.RunConfig.weights_of`), ``${robot_watch}`` (a team learner's ``--watch`` of its neighbours;
    today's learner reads its one expert without it)."""
    team = cfg.team_spec
    out = []
    for i, r in enumerate(team.robots):
        watch = ",".join(team.names[k] for k in team.neighbours(i))
        out.append(
            {
                "name": r.name,
                "robot": r.name,
                "robot_role": "expert" if r.is_expert else ("learner" if cfg.team else "idle"),
                "robot_weights": f"--weights={format_weights(cfg.weights_of(r.name))}" if r.is_expert else "",
                "robot_watch": f"--watch={watch}" if r.is_learner and cfg.team and not cfg.is_default_team else "",
            }
        )
    return out


def run_metadata(cfg: RunConfig) -> str:
    """The recording's ``apprentice.run`` metadata record, as the recorder's ``--metadata`` JSON."""
    return json.dumps(
        {
            "expert_weights": list(cfg.expert_weights),
            "features": list(FEATURES),
            "seed": cfg.seed,
            "trials": cfg.trials,
            "n_debris": cfg.n_debris,
            "phase": cfg.phase,
            "namespace": cfg.settings.namespace,
            "observer_source": cfg.observer_source,
            "camera": json.loads(cfg.camera) if cfg.camera else None,
            **({} if cfg.is_default_team else {"team_spec": cfg.team_spec.text()}),
            **({} if cfg.uniform_weights else {"expert_weights_by": {n: list(w) for n, w in cfg.expert_weights_by}}),
        }
    )
