"""``apprentice irl --from RECORDING.mcap``: learn the expert's reward from a recording.

The recording (made by ``apprentice run --phase expert``, or any run) holds
the expert's states and the world; the observer's inference is replayed on
them (:mod:`services.planner.recording`), MaxEnt IRL runs on the trajectories
of every expert episode together, and the learned weights are printed with
ILE and policy divergence against DESIGN.md's true weights. ``--per-episode``
also learns from each episode alone. ``--save-trajectories FILE.npz`` writes
the inferred trajectories in the layout ``apprentice export-mdp
--trajectories`` reads.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from protocols.keys import DEFAULT_NS
from protocols.service import UsageError
from protocols.task import FEATURES, TaskParams, state_of

from .irl import TrajectoryError
from .mdp import debris_mdp, pack_trajectories
from .pipeline import learn_reward
from .recording import trajectories_from_recording


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--from",
        dest="recording",
        required=True,
        type=Path,
        metavar="RECORDING.mcap",
        help="a recording with the expert's states and the world",
    )
    p.add_argument("--target", default="expert", help="the robot whose reward to learn (default expert)")
    p.add_argument("--namespace", "--ns", default=DEFAULT_NS, help=f"key namespace of the recording ({DEFAULT_NS})")
    p.add_argument("--max-debris", type=int, default=0, help="cut each trajectory to its first N sorts (0: all)")
    p.add_argument(
        "--truncation",
        choices=("prefix", "stopped"),
        default="prefix",
        help="how a trajectory that ends with debris on the table (a --max-debris cut, an episode"
        " stopped early) is read: as a prefix of the expert's episode (default) or as if the expert"
        " had stopped there (the old reading, for comparison)",
    )
    p.add_argument("--per-episode", action="store_true", help="also learn from each episode alone")
    p.add_argument("--save-trajectories", type=Path, metavar="FILE.npz", help="write the inferred trajectories")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _num(x: float) -> float | None:
    return x if math.isfinite(x) else None


def run(args: argparse.Namespace) -> int:
    if args.max_debris < 0:
        raise UsageError("--max-debris must be >= 0")
    rec = trajectories_from_recording(args.recording, target=args.target, namespace=args.namespace)
    params = TaskParams()
    trajs = list(rec.episodes.values())
    mdp = debris_mdp(params, lane=state_of(trajs[0][0][0])[0])  # start distribution in the robot's own lane
    try:
        ends = [rec.ends[e] for e in rec.episodes]
        rep = learn_reward(mdp, trajs, ends=ends, max_debris=args.max_debris, truncation=args.truncation)
        per: dict[int, Any] = {}
        if args.per_episode:
            for ep, t in rec.episodes.items():
                r = learn_reward(mdp, [t], ends=[rec.ends[ep]], max_debris=args.max_debris, truncation=args.truncation)
                per[ep] = {"policy_divergence_pct": _num(r.divergence_pct), "ile": _num(r.ile), "wall_s": r.wall_s}
    except TrajectoryError as e:
        raise UsageError(f"{args.recording}: {e}") from None
    if args.save_trajectories is not None:
        np.savez_compressed(args.save_trajectories, **pack_trajectories(trajs))  # type: ignore[arg-type]
    out = {
        "recording": str(args.recording),
        "episodes": sorted(rec.episodes),
        "steps": rep.n_steps,
        "truncated_trajectories": rep.n_truncated,
        "truncated": rec.truncated,
        "features": list(FEATURES),
        "weights": [float(w) for w in rep.weights],
        "policy_divergence_pct": _num(rep.divergence_pct),
        "policy_divergence_visited_pct": _num(rep.divergence_visited_pct),
        "strict_divergence_pct": _num(rep.strict_divergence_pct),
        "ile": _num(rep.ile),
        "wall_s": rep.wall_s,
        "iterations": rep.iterations,
        "converged": rep.converged,
    }
    if per:
        out["per_episode"] = per
    if args.json:
        print(json.dumps(out))
        return 0
    note = " (recording truncated: read up to the last complete record)" if rec.truncated else ""
    print(f"{args.recording}: {len(rec.episodes)} expert episode(s), {rep.n_steps} inferred steps{note}")
    if rep.n_truncated:
        print(f"  {rep.n_truncated} trajectory(ies) end before the task is done: learned from as prefixes")
    width = max(len(f) for f in FEATURES)
    for f, w in zip(FEATURES, rep.weights, strict=True):
        print(f"  {f:<{width}}  {w:+.4f}")
    print(
        f"  policy divergence  {rep.divergence_pct:.2f} % of states ({rep.divergence_visited_pct:.2f} % of visited;"
        f" strict argmax {rep.strict_divergence_pct:.2f} %)"
    )
    print(f"  ILE                {rep.ile:.4f}")
    print(f"  wall time          {rep.wall_s:.3f} s ({rep.iterations} L-BFGS iterations)")
    for ep, d in per.items():
        print(f"  episode {ep}: divergence {d['policy_divergence_pct']} %, ILE {d['ile']}")
    return 0
