"""The physics sampler's true model, estimated once from a large sample and cached.

In PyBullet nobody knows P(collision | s, a) in closed form, so the "true"
model that L∞ compares against is a large-sample estimate: for every
(expert action, learner action) pair that occurs in S_I x A_I, ``per_group``
one-step episodes from cells of that pair, run by sandbox workers; every cell
gets its pair's collision frequency (cells of a pair are taken as
exchangeable - the same assumption as ``tie="expert_action"``). The estimate
is cached under ``$APPRENTICE_CACHE`` (default ``~/.cache/apprentice``),
keyed by the world description (``sim/info`` if a simulator is up, else the
installed version), the expert policy and the sample size, so it is paid once
per world; ``refresh`` re-estimates it.
"""

from __future__ import annotations

import hashlib
import os
from importlib import metadata
from pathlib import Path

import numpy as np

from protocols import messages as m
from protocols.codec import encode
from protocols.node import Node, QueryFailed

from . import bayes
from .sandbox_client import PhysicsSampler


def cache_dir() -> Path:
    return Path(os.environ.get("APPRENTICE_CACHE", Path.home() / ".cache" / "apprentice"))


def world_key(node: Node, expert_policy: np.ndarray, per_group: int) -> str:
    """A digest of what the estimate depends on: the world (``sim/info`` when a simulator serves
    it, else the installed apprentice version), the expert's policy and the sample size."""
    h = hashlib.sha256()
    try:
        h.update(encode(node.query_one(node.keys.info, None, m.WorldInfo, timeout=2.0)))
    except QueryFailed:
        try:
            h.update(metadata.version("apprentice").encode())
        except metadata.PackageNotFoundError:
            h.update(b"dev")
    h.update(bytes(np.asarray(expert_policy, dtype=np.uint8)))
    h.update(str(per_group).encode())
    return h.hexdigest()[:16]


def estimate(
    sampler: bayes.Sampler,
    space: bayes.InteractionSpace,
    expert_policy: np.ndarray,
    *,
    per_group: int = 40,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """``(p_true[cell], samples[group])``: collision frequency of each cell's (a_E, a_L) pair."""
    rng = np.random.default_rng(seed)
    groups = bayes.tie_groups(space, "expert_action", expert_policy)
    n_groups = int(groups.max()) + 1
    plans: list[tuple[tuple[int, ...], list[int]]] = []
    owner: list[int] = []
    for g in range(n_groups):
        cells = np.flatnonzero(groups == g)
        for c in rng.choice(cells, size=per_group, replace=True):
            plans.append((tuple(space.cell_state(int(c))), [space.cell_action(int(c))]))
            owner.append(g)
    batch_fn = getattr(sampler, "sample_batch", None)
    results = (
        batch_fn(plans, expert_policy, rng)
        if batch_fn is not None
        else [sampler.sample_episode(s, expert_policy, a, rng) for s, a in plans]
    )
    hits = np.zeros(n_groups)
    seen = np.zeros(n_groups)
    for g, steps in zip(owner, results, strict=True):
        if steps:
            seen[g] += 1
            hits[g] += float(steps[0].collision)
    p_group = np.divide(hits, seen, out=np.zeros(n_groups), where=seen > 0)
    return p_group[groups], seen


def cached_truth(
    node: Node,
    sampler: PhysicsSampler,
    space: bayes.InteractionSpace,
    expert_policy: np.ndarray,
    *,
    per_group: int = 40,
    refresh: bool = False,
) -> tuple[np.ndarray, Path, bool]:
    """``(p_true[cell], cache file, was_cached)``; ``refresh`` re-estimates (after a world change)."""
    path = cache_dir() / f"physics_truth_{world_key(node, expert_policy, per_group)}.npz"
    if path.exists() and not refresh:
        with np.load(path) as z:
            return np.asarray(z["p_true"]), path, True
    p_true, seen = estimate(sampler, space, expert_policy, per_group=per_group)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, p_true=p_true, seen=seen)
    tmp.replace(path)
    return p_true, path, False
