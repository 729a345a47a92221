"""Table 4.2's columns: L∞ of Bayes-adaptive counts over seeds, per tie and start rule.

The experiment and the benchmarks build their tables here; the algorithm they measure is
:func:`services.nodes.planner.bayes.run_sampling`, which knows nothing of tables.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from .bayes import (
    DEFAULT_SAMPLING,
    TIES,
    InteractionSpace,
    Sampler,
    SamplingConfig,
    Tie,
    no_collision_factor,
    run_sampling,
)

SamplerFactory = Callable[[int], Sampler]
"""``factory(seed) -> Sampler``: a fresh sampler for one seed of a table (e.g. a physics client)."""


@dataclass(frozen=True)
class TableColumn:
    """Mean (over seeds) L∞ at ``episodes``; per-seed rows in ``per_seed[seed][i]``."""

    name: str
    episodes: list[int]
    linf_mean: list[float]
    linf_next_state_mean: list[float]
    per_seed: list[list[float]]
    transitions_mean: float
    wall_s: float


def linf_table(
    name: str,
    factory: SamplerFactory,
    space: InteractionSpace,
    expert_policy: np.ndarray,
    true_collision: np.ndarray | float,
    *,
    seeds: Sequence[int] = (0, 1, 2, 3, 4),
    config: SamplingConfig = DEFAULT_SAMPLING,
    factor: np.ndarray | None = None,
) -> TableColumn:
    """One column of table 4.2: :func:`run_sampling` for each seed (``np.random.default_rng(seed)``
    and ``factory(seed)``), averaged."""
    t0 = time.perf_counter()
    runs = [
        run_sampling(
            space,
            factory(seed),
            expert_policy,
            np.random.default_rng(seed),
            true_collision=true_collision,
            config=config,
            factor=factor,
        )
        for seed in seeds
    ]
    per_seed = [r.linf for r in runs]
    return TableColumn(
        name=name,
        episodes=runs[0].episodes,
        linf_mean=np.mean(per_seed, axis=0).tolist(),
        linf_next_state_mean=np.mean([r.linf_next_state for r in runs], axis=0).tolist(),
        per_seed=per_seed,
        transitions_mean=float(np.mean([r.transitions for r in runs])),
        wall_s=time.perf_counter() - t0,
    )


def linf_columns(
    name: str,
    factory: SamplerFactory,
    true_collision: np.ndarray | float,
    *,
    expert_policy: np.ndarray,
    space: InteractionSpace | None = None,
    seeds: Sequence[int] = (0, 1, 2, 3, 4),
    config: SamplingConfig = DEFAULT_SAMPLING,
    ties: Sequence[Tie] = TIES,
) -> dict[str, Any]:
    """``{tie: {"linf_mean", "linf_active_mean", "linf_next_state_mean", "linf_active_next_state_mean",
    "linf_final_per_seed", "linf_active_final_per_seed", "transitions_mean", "wall_s"}}`` for one sampler:
    ``config`` with each of ``ties`` and both random and active starts."""
    space = InteractionSpace() if space is None else space
    factor = no_collision_factor(space, expert_policy)
    out: dict[str, Any] = {}
    for tie in ties:
        cols = {
            active: linf_table(
                f"{name}/{tie}/{'active' if active else 'random'}",
                factory,
                space,
                expert_policy,
                true_collision,
                seeds=seeds,
                config=replace(config, tie=tie, active=active),
                factor=factor,
            )
            for active in (False, True)
        }
        out[tie] = {
            "episodes": cols[False].episodes,
            "linf_mean": cols[False].linf_mean,
            "linf_active_mean": cols[True].linf_mean,
            "linf_next_state_mean": cols[False].linf_next_state_mean,
            "linf_active_next_state_mean": cols[True].linf_next_state_mean,
            "linf_final_per_seed": [row[-1] for row in cols[False].per_seed],
            "linf_active_final_per_seed": [row[-1] for row in cols[True].per_seed],
            "transitions_mean": cols[False].transitions_mean,
            "wall_s": cols[False].wall_s + cols[True].wall_s,
        }
    return out
