"""``apprentice bench bayes``: Bayes-adaptive sampling, thesis table 4.2 style.

Mean (over seeds) L∞ every 100 episodes for random and active sampling and
for every tying option of the count model (``services.nodes.planner.bayes``), with the
abstract sampler (collision with p = 0.95, the thesis's true model), plus the
abstract sampler's episodes/s. The expert acts by the optimal policy of the
true reward.

The physics columns come from the same :func:`services.nodes.planner.tables.linf_columns`: give it a
``factory(seed) -> Sampler`` (e.g. a sandbox client) and that sampler's true
collision probabilities per cell (estimated once from a large sample), and it
returns the same columns as the abstract ones below.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from protocols import task
from protocols.service import UsageError
from services.bench.common import emit
from services.nodes.planner import bayes, measures, tables
from services.nodes.planner import mdp as mdp_mod

THESIS_LINF_MEAN = [0.112499, 0.070754, 0.046153, 0.035436, 0.031640, 0.025816, 0.024438, 0.024876, 0.019078, 0.017786]
"""Thesis table 4.2, column "Mean" (100..1000 episodes, 5 trials)."""
HEADLINE_TIE: bayes.Tie = "all"
"""The tie reported as ``linf_mean`` / ``linf_active_mean``: the abstract true model has one
collision probability for all of S_I x A_I (the other ties are reported beside it)."""


def episodes_per_second(
    sampler: bayes.Sampler, expert_policy: np.ndarray, space: bayes.InteractionSpace, n: int, seed: int = 0
) -> float:
    """Episodes/s of ``sampler`` alone (uniform S_I starts, 3 uniform A_I actions)."""
    rng = np.random.default_rng(seed)
    acts = list(space.actions)
    starts = [tuple(int(v) for v in task.joint_of(int(j))) for j in rng.choice(space.states, size=n)]
    learner = rng.choice(acts, size=(n, 3)).tolist()
    t0 = time.perf_counter()
    for s, a in zip(starts, learner, strict=True):
        sampler.sample_episode(s, expert_policy, a, rng)
    return n / (time.perf_counter() - t0)


def physics_figures(
    args: argparse.Namespace, expert_policy: np.ndarray, space: bayes.InteractionSpace
) -> dict[str, Any]:
    """Sandbox workers as separate processes on a loopback hub: episodes/s with 1 and 2 workers,
    the cached large-sample true model, and L∞ columns of the physics sampler."""
    import subprocess

    from protocols.node import Node
    from protocols.session import Settings
    from services.nodes.planner.physics_truth import cached_truth
    from services.nodes.planner.sandbox_client import PhysicsSampler
    from services.run import procs

    ns = f"benchbayes{int(time.time())}"
    hub = Node("bench-bayes", Settings(namespace=ns, connect=(), listen=(args.hub,)))
    env = {"APPRENTICE_CONNECT": args.hub, "APPRENTICE_NS": ns}
    workers: list[subprocess.Popen[bytes]] = []
    out: dict[str, Any] = {}
    try:
        rng = np.random.default_rng(0)
        acts = list(space.actions)
        plans = [
            (tuple(int(v) for v in task.joint_of(int(j))), [int(a) for a in rng.choice(acts, size=args.depth)])
            for j in rng.choice(space.states, size=args.physics_rate_episodes)
        ]
        for n in (1, 2):
            while len(workers) < n:
                workers.append(
                    procs.spawn(
                        procs.python_module("sim_host.sandbox", "--worker", f"w{len(workers) + 1}"),
                        env=env,
                        stdout=subprocess.DEVNULL,
                        stderr=subprocess.DEVNULL,
                    )
                )
            sampler = PhysicsSampler(hub, min_workers=n, wait_workers=120.0)
            sampler.sample_batch(plans[:n], expert_policy, rng)  # warm-up: worlds built
            t0 = time.perf_counter()
            sampler.sample_batch(plans, expert_policy, rng)
            out[f"physics_episodes_per_s_{n}_worker{'s' if n > 1 else ''}"] = len(plans) / (time.perf_counter() - t0)
        out["physics_speedup_2_vs_1_workers"] = (
            out["physics_episodes_per_s_2_workers"] / out["physics_episodes_per_s_1_worker"]
        )
        t0 = time.perf_counter()
        p_true, path, was_cached = cached_truth(
            hub, sampler, space, expert_policy, per_group=args.physics_truth_per_group, refresh=args.refresh_truth
        )
        out["physics_truth"] = {
            "cache": str(path),
            "cached": was_cached,
            "estimate_s": time.perf_counter() - t0,
            "per_group": args.physics_truth_per_group,
            "p_collision_mean": float(p_true.mean()),
            "p_collision_max": float(p_true.max()),
        }
        out["physics"] = tables.linf_columns(
            "physics",
            lambda _seed: sampler,
            p_true,
            expert_policy=expert_policy,
            space=space,
            seeds=range(args.physics_seeds),
            config=bayes.SamplingConfig(episodes=args.physics_episodes, every=100, depth=args.depth, batch=8),
            ties=("expert_action", "all"),
        )
    finally:
        for w in workers:
            procs.stop(w)
        hub.close()
    return out


def physics_summary(figures: dict[str, Any]) -> dict[str, str]:
    out = {}
    for t, col in figures.get("physics", {}).items():
        out[f"physics {t}: L∞ at {col['episodes'][-1]} (random / active)"] = (
            f"{col['linf_mean'][-1]:.4f} / {col['linf_active_mean'][-1]:.4f}"
        )
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", type=int, default=5, help="seeds per column (default 5)")
    p.add_argument("--episodes", type=int, default=1000, help="episodes per run (default 1000)")
    p.add_argument("--every", type=int, default=100, help="measure L∞ every N episodes (default 100)")
    p.add_argument("--depth", type=int, default=3, help="look-ahead depth d (default 3)")
    p.add_argument("--p-collision", type=float, default=0.95, help="abstract sampler's P(collision) (0.95)")
    g = p.add_argument_group("physics sampler (sim_host sandbox workers as separate processes)")
    g.add_argument("--physics", action="store_true", help="also measure the physics sampler (minutes)")
    g.add_argument("--physics-episodes", type=int, default=300, help="episodes per physics run (default 300)")
    g.add_argument("--physics-seeds", type=int, default=2, help="seeds per physics column (default 2)")
    g.add_argument("--physics-rate-episodes", type=int, default=60, help="episodes timed for episodes/s")
    g.add_argument(
        "--physics-truth-per-group",
        type=int,
        default=40,
        help="one-step samples per (expert action, learner action) pair for the cached true model",
    )
    g.add_argument("--refresh-truth", action="store_true", help="re-estimate the cached physics true model")
    g.add_argument("--hub", default="tcp/127.0.0.1:7477", help="loopback endpoint for the sandbox workers")


def run(args: argparse.Namespace) -> int:
    if args.seeds < 1:
        raise UsageError(f"--seeds {args.seeds}: need at least 1")
    if args.every < 1 or args.episodes < args.every:
        raise UsageError(f"--episodes {args.episodes} / --every {args.every}: need episodes >= every >= 1")
    if args.depth < 1:
        raise UsageError(f"--depth {args.depth}: need at least 1")
    if not 0.0 <= args.p_collision <= 1.0:
        raise UsageError(f"--p-collision {args.p_collision}: not a probability")
    t0 = time.perf_counter()
    expert_policy = measures.truth(mdp_mod.debris_mdp()).policy
    space = bayes.InteractionSpace()
    sampler = bayes.AbstractSampler(p_collision=args.p_collision)
    cols = tables.linf_columns(
        "abstract",
        lambda _seed: sampler,
        sampler.true_collision(space),
        expert_policy=expert_policy,
        space=space,
        seeds=range(args.seeds),
        config=bayes.SamplingConfig(episodes=args.episodes, every=args.every, depth=args.depth),
    )
    eps = episodes_per_second(sampler, expert_policy, space, 5000)
    head = cols[HEADLINE_TIE]
    figures: dict[str, Any] = {
        "sampler": "abstract",
        "p_collision": args.p_collision,
        "seeds": args.seeds,
        "episodes": head["episodes"],
        "tie": HEADLINE_TIE,
        "linf_mean": head["linf_mean"],
        "linf_active_mean": head["linf_active_mean"],
        "linf_mean_at_end": head["linf_mean"][-1],
        "linf_active_mean_at_end": head["linf_active_mean"][-1],
        "ties": cols,
        "thesis_linf_mean": THESIS_LINF_MEAN,
        "abstract_episodes_per_s": eps,
        "transitions_per_episode": head["transitions_mean"] / args.episodes,
        "wall_s": time.perf_counter() - t0,
    }
    if args.physics:
        figures.update(physics_figures(args, expert_policy, space))
        figures["wall_s"] = time.perf_counter() - t0
    if args.json:
        emit(figures, as_json=True, title="")
        return 0
    print(
        f"Bayes-adaptive sampling, abstract sampler (P(collision) = {args.p_collision}), "
        f"mean L∞ over {args.seeds} seeds; random / active sampling per tie"
    )
    names = [f"{t}/{m}" for t in cols for m in ("rnd", "act")]
    print("episodes " + " ".join(f"{n:>18}" for n in names) + f" {'thesis':>10}")
    for i, ep in enumerate(head["episodes"]):
        row = []
        for t in cols:
            row += [cols[t]["linf_mean"][i], cols[t]["linf_active_mean"][i]]
        k = ep // 100 - 1
        thesis = THESIS_LINF_MEAN[k] if ep % 100 == 0 and 0 <= k < len(THESIS_LINF_MEAN) else float("nan")
        print(f"{ep:>8} " + " ".join(f"{v:>18.4f}" for v in row) + f" {thesis:>10.4f}")
    emit(
        {
            "tie (headline)": HEADLINE_TIE,
            "linf_mean_at_end": head["linf_mean"][-1],
            "linf_active_mean_at_end": head["linf_active_mean"][-1],
            "abstract_episodes_per_s": eps,
            "transitions_per_episode": figures["transitions_per_episode"],
            **{k: v for k, v in figures.items() if k.startswith("physics_episodes") or k.startswith("physics_speedup")},
            **physics_summary(figures),
            "wall_s": figures["wall_s"],
        },
        as_json=False,
        title="summary",
    )
    return 0
