"""The services of a run as a launcher manifest, filled in from ``deploy/run.toml`` (:mod:`.topology`),
and the recording's ``apprentice.run`` metadata."""

from __future__ import annotations

import json
from typing import Any

from protocols.task import FEATURES, TaskParams, format_weights

from .config import EXPERT, LEARNER, RunConfig
from .topology import DEFAULT_MANIFEST, place, read_manifest, run_manifest


def build_manifest(cfg: RunConfig) -> dict[str, Any]:
    """The services of a run, as a launcher manifest dict: ``cfg.manifest`` (``deploy/run.toml``)
    filled in for this run (:mod:`.topology`).

    The expert's weights go to the expert controller (``--weights``) and to the recorder (the
    recording's ``apprentice.run`` metadata), to no other service."""
    p = TaskParams(true_weights=cfg.expert_weights)
    path = cfg.manifest or DEFAULT_MANIFEST
    variables = {
        "recording": str(cfg.out / cfg.recording),
        "run_metadata": run_metadata(cfg),
        "robots": f"{EXPERT}:{p.expert_lane},{LEARNER}:{p.learner_lane}",
        "seed": str(cfg.seed),
        "n_debris": str(cfg.n_debris),
        "control_dt": repr(cfg.control_dt),
        "physics_dt": repr(cfg.physics_dt),
        "expert_weights": format_weights(cfg.expert_weights),
        "learner_behaviour": "learner" if cfg.team else "idle",
        "sampler": cfg.sampler,
        "episodes": str(cfg.episodes),
        "tie": cfg.tie,
        "active": "--active" if cfg.active else "",
        "view_port": str(cfg.view_port),
    }
    conditions = {
        "record": cfg.record,
        "observer": cfg.observer or cfg.team,
        "team": cfg.team,
        "physics": cfg.sampler == "physics",
        "view": cfg.view,
    }
    filled = run_manifest(read_manifest(path), variables, conditions, {"workers": cfg.workers}, source=str(path))
    if cfg.restarts is not None:  # --restarts N: every service's restart limit
        for body in filled["services"].values():
            body["respawn_max_retries"] = cfg.restarts
    return place(filled, cfg.hosts) if cfg.hosts else filled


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
        }
    )
