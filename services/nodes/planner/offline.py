"""``apprentice irl --from RECORDING.mcap|FILE.npz``: learn the expert's reward offline.

A recording (made by ``apprentice run --phase expert``, or any run) holds the
expert's states and the world; the observer's inference is replayed on them
(:mod:`services.nodes.planner.recording`). An ``.npz`` is an ``apprentice export-mdp``
file (its own MDP, trajectories and ends) or any ``.npz`` with the ``traj_*``
arrays (learned on the debris MDP; :mod:`services.nodes.planner.export`). MaxEnt IRL
runs on every trajectory together and the learned weights are printed.

They are scored (ILE, policy divergence) only against a truth, the first of:
``--true-weights W`` ("argument"); the expert's weights the file carries (a
recording's ``apprentice.run`` metadata, "recording"; an ``.npz``'s
``true_weights``, "file"); else there is none and the scores are left out
(null in ``--json``; "truth": "none"). ``--per-episode`` also learns from each
episode alone. ``--save-trajectories FILE.npz`` writes the trajectories in the
layout ``apprentice export-mdp --trajectories`` reads.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocols.keys import DEFAULT_NS
from protocols.service import UsageError
from protocols.task import FEATURES, TaskParams, common_scale, format_weights, parse_weights, state_of
from services.nodes.recorder.reader import metadata

from . import export
from .irl import TrajectoryError
from .mdp import MDP, debris_mdp, is_prefix, pack_trajectories
from .pipeline import RewardReport, learn_reward
from .recording import trajectories_from_recording


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--from",
        dest="recording",
        required=True,
        type=Path,
        metavar="RECORDING.mcap|FILE.npz",
        help="a recording with the expert's states and the world, or an .npz of trajectories "
        "(apprentice export-mdp writes one)",
    )
    p.add_argument(
        "--true-weights",
        metavar="RR,GG,RG,GR,AP",
        help="score against these expert weights over " + ",".join(FEATURES) + " (default: those the file "
        "carries, else no scores; write --true-weights=W when the first is negative)",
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


RUN_METADATA = "apprentice.run"
"""The metadata record ``apprentice run`` has the recorder write: the expert's weights, seed, ..."""


@dataclass(frozen=True)
class Source:
    """What IRL learns from: an MDP without true weights, trajectories per episode and how each
    ended, and the truth the file carries (None: none) with where it came from."""

    mdp: MDP
    episodes: dict[int, list[tuple[int, int]]]
    ends: dict[int, str]
    truth: tuple[float, ...] | None
    truth_from: str
    truncated: bool = False
    """The recording was cut short (read up to its last complete record)."""
    kind: str = "recording"


def from_recording(args: argparse.Namespace) -> Source:
    """The observer's trajectories replayed on a recording; its truth is the ``apprentice.run`` metadata."""
    rec = trajectories_from_recording(args.recording, target=args.target, namespace=args.namespace)
    trajs = list(rec.episodes.values())
    # start distribution in the robot's own lane; the designer's model, no true weights
    mdp = debris_mdp(TaskParams(), lane=state_of(trajs[0][0][0])[0])
    truth = None
    meta = metadata(args.recording, RUN_METADATA)
    if meta is not None and "expert_weights" in meta:
        what = f"{args.recording}: metadata {RUN_METADATA} expert_weights"
        try:
            values = json.loads(meta["expert_weights"])
        except json.JSONDecodeError:
            raise UsageError(f"{what}: not JSON ({meta['expert_weights'][:80]!r})") from None
        try:
            truth = parse_weights(values, what=what)
        except ValueError as e:
            raise UsageError(str(e)) from None
    ends = {ep: rec.ends[ep] for ep in rec.episodes}
    return Source(dataclasses.replace(mdp, true_weights=None), rec.episodes, ends, truth, "recording", rec.truncated)


def from_npz(args: argparse.Namespace) -> Source:
    """An export-mdp file (its own MDP) or trajectories alone (the debris MDP); its truth is its ``true_weights``."""
    path: Path = args.recording
    if export.has_problem(path):
        mdp, d = export.load_demonstrations(path, what="--from")
    else:
        d = export.read_demonstrations(path, debris_mdp(), what="--from")
        if not d.trajectories or not d.trajectories[0]:
            raise UsageError(f"--from {path}: no trajectory steps")
        mdp = debris_mdp(TaskParams(), lane=state_of(d.trajectories[0][0][0])[0])
    episodes = dict(enumerate(d.trajectories))
    ends = dict(enumerate(d.ends))
    return Source(dataclasses.replace(mdp, true_weights=None), episodes, ends, d.true_weights, "file", kind="npz")


def _given_weights(args: argparse.Namespace) -> tuple[float, ...] | None:
    """``--true-weights``, checked before any file is read."""
    if args.true_weights is None:
        return None
    try:
        return parse_weights(args.true_weights, what="--true-weights")
    except ValueError as e:
        raise UsageError(str(e)) from None


def _truth(given: Sequence[float] | None, src: Source) -> tuple[Sequence[float] | None, str]:
    """The weights to score against and where they come from: the argument, the file, or none."""
    truth, truth_from = (given, "argument") if given is not None else (src.truth, src.truth_from)
    if truth is None:
        truth_from = "none"
    if len(truth or ()) not in (0, src.mdp.n_features):
        raise UsageError(f"the true weights have {len(truth or ())} entries; the MDP has {src.mdp.n_features} features")
    return truth, truth_from


def _learn(args: argparse.Namespace, src: Source, truth: Sequence[float] | None) -> tuple[RewardReport, dict[int, Any]]:
    """The reward from every episode together, and (``--per-episode``) each episode's figures."""
    mdp, trajs = src.mdp, list(src.episodes.values())
    try:
        ends = [src.ends[e] for e in src.episodes]
        rep = learn_reward(
            mdp, trajs, ends=ends, max_debris=args.max_debris, truncation=args.truncation, true_weights=truth
        )
        per: dict[int, Any] = {}
        if args.per_episode:
            for ep, t in src.episodes.items():
                r = learn_reward(
                    mdp,
                    [t],
                    ends=[src.ends[ep]],
                    max_debris=args.max_debris,
                    truncation=args.truncation,
                    true_weights=truth,
                )
                per[ep] = {"policy_divergence_pct": _num(r.divergence_pct), "ile": _num(r.ile), "wall_s": r.wall_s}
    except (TrajectoryError, ValueError) as e:
        raise UsageError(f"{args.recording}: {e}") from None
    return rep, per


def _print_text(
    args: argparse.Namespace,
    src: Source,
    rep: RewardReport,
    truth: Sequence[float] | None,
    truth_from: str,
    per: dict[int, Any],
) -> None:
    note = " (recording truncated: read up to the last complete record)" if src.truncated else ""
    what = "expert episode(s)" if src.kind == "recording" else "trajectory(ies)"
    print(f"{args.recording}: {len(src.episodes)} {what}, {rep.n_steps} steps{note}")
    if rep.n_truncated:
        print(f"  {rep.n_truncated} trajectory(ies) end before the task is done: learned from as prefixes")
    names = list(src.mdp.feature_names or FEATURES)
    width = max(len(f) for f in names)
    scaled = common_scale([float(w) for w in rep.weights])
    true_scaled = common_scale(truth) if truth is not None else None
    print(
        f"  {'learned weights':<{width}}  {'raw':>10}  {'÷ max |w|':>9}"
        + (f"  {'truth ÷ max |w|':>15}" if true_scaled else "")
        + "   (MaxEnt IRL fixes a direction, not a scale: compare the scaled columns)"
    )
    for i, (f, w) in enumerate(zip(names, rep.weights, strict=True)):
        print(f"  {f:<{width}}  {w:+10.4f}  {scaled[i]:+9.3f}" + (f"  {true_scaled[i]:+15.3f}" if true_scaled else ""))
    if truth is None:
        print(
            "  no truth to score against: give --true-weights W (recordings of 'apprentice run' and"
            " export-mdp files carry the expert's)"
        )
    else:
        print(f"  scored against     {format_weights(truth)} (from the {truth_from})")
        print(
            f"  policy divergence  {rep.divergence_pct:.2f} % of states ({rep.divergence_visited_pct:.2f} % of"
            f" visited; strict argmax {rep.strict_divergence_pct:.2f} %)"
        )
        print(f"  ILE                {rep.ile:.4f}")
    print(f"  wall time          {rep.wall_s:.3f} s ({rep.iterations} L-BFGS iterations)")
    for ep, d in per.items():
        print(f"  episode {ep}: divergence {d['policy_divergence_pct']} %, ILE {d['ile']}")


def save_trajectories(path: Path, src: Source, truth: Sequence[float] | None) -> None:
    """The trajectories with what is known of them: how each ended (``traj_end``, which gives
    ``traj_truncated``) and the expert's weights when known (``true_weights``), so that ``export-mdp
    --trajectories`` and ``irl --from`` score against the right expert, not a default one."""
    trajs = [src.episodes[ep] for ep in sorted(src.episodes)]
    ends = [src.ends[ep] for ep in sorted(src.episodes)]
    arrays: dict[str, Any] = {
        **pack_trajectories(trajs),
        "traj_end": np.array(ends, dtype=str),
        "traj_truncated": np.array([is_prefix(e) for e in ends], dtype=bool),
    }
    if truth is not None:
        arrays["true_weights"] = np.asarray(truth, dtype=np.float64)
    try:
        with path.open("wb") as f:
            np.savez_compressed(f, **arrays)
    except OSError as e:
        raise UsageError(f"--save-trajectories {path}: cannot write ({e.strerror or e})") from None


def run(args: argparse.Namespace) -> int:
    if args.max_debris < 0:
        raise UsageError("--max-debris must be >= 0")
    given = _given_weights(args)
    src = from_npz(args) if args.recording.suffix == ".npz" else from_recording(args)
    truth, truth_from = _truth(given, src)
    rep, per = _learn(args, src, truth)
    if args.save_trajectories is not None:
        save_trajectories(args.save_trajectories, src, truth)
    out = {
        "recording": str(args.recording),
        "source": src.kind,
        "episodes": sorted(src.episodes),
        "steps": rep.n_steps,
        "truncated_trajectories": rep.n_truncated,
        "truncated": src.truncated,
        "features": list(src.mdp.feature_names or FEATURES),
        "weights": [float(w) for w in rep.weights],
        "truth": truth_from,
        "true_weights": None if truth is None else list(truth),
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
    else:
        _print_text(args, src, rep, truth, truth_from, per)
    return 0
