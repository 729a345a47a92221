"""``apprentice bench sim``: the expert over seeds, and the stack's speed against bare physics.

In one run:

* **bare physics**: ``python -m sim_host.bare --active expert`` steps the same
  world as the stack's expert phase (same bodies, the learner parked, same
  physics and control periods, no Zenoh) and reports its RTF;
* **full stack**: sim_host, the expert's and the (idle) learner's
  controllers, the observer and the recorder, each its own process under the
  launcher; the expert sorts 12 debris for each of ``--seeds`` seeds. RTF is
  total sim time over total wall time of the expert phases;
  ``rtf_ratio_vs_bare_physics`` = stack RTF / bare RTF;
* **determinism**: a second stack, launched anew, repeats the first seed; the
  debris order, the sorted count and the sim times of the sorts must be equal.

``--json`` prints ``rtf``, ``bare_physics_rtf``, ``rtf_ratio_vs_bare_physics``,
``expert_success_rate`` (fraction of seeds with every debris sorted
correctly), ``seeds``, ``deterministic`` and more.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from protocols.service import UsageError

from ..orchestrator.experiment import RunConfig, run_experiment
from .common import emit


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", type=int, default=20, help="expert trials, seeds 0..N-1 (issue target: 100)")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--control-dt", type=float, default=0.2, help="control period (sim s)")
    p.add_argument("--physics-dt", type=float, default=1.0 / 240.0, help="physics step (sim s)")
    p.add_argument("--bare-seconds", type=float, default=120.0, help="sim seconds of bare stepping")
    p.add_argument("--hub", default="tcp/127.0.0.1:7467", help="endpoint the benchmark's services meet at")
    p.add_argument("--out", type=Path, default=None, help="keep the runs' outputs here (default: a temp dir)")
    p.add_argument("--no-determinism", dest="determinism", action="store_false", help="skip the repeat run")


def bare_rtf(args: argparse.Namespace) -> dict[str, Any]:
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "sim_host.bare",
            "--seconds",
            repr(args.bare_seconds),
            "--json",
            "--physics-dt",
            repr(args.physics_dt),
            "--control-dt",
            repr(args.control_dt),
            "--active",
            "expert",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if r.returncode != 0:
        raise RuntimeError(f"sim_host.bare failed: {r.stderr.strip()[-500:]}")
    out: dict[str, Any] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


def stack(args: argparse.Namespace, out: Path, seed: int, trials: int) -> dict[str, Any]:
    cfg = RunConfig(
        out=out,
        trials=trials,
        seed=seed,
        phase="expert",
        hub=args.hub,
        progress=not args.json,
        control_dt=args.control_dt,
        physics_dt=args.physics_dt,
        observer=False,
    )
    return run_experiment(cfg)


def run(args: argparse.Namespace) -> int:
    if args.seeds < 1:
        raise UsageError("--seeds must be >= 1")
    with tempfile.TemporaryDirectory(prefix="apprentice-bench-sim-") as tmp:
        base = args.out or Path(tmp)
        bare = bare_rtf(args)
        m = stack(args, base / "seeds", args.seed, args.seeds)
        exp = m["expert"]
        n = m["n_debris"]
        ok = [c == n and w == 0 for c, w in zip(exp["sorted_correct"], exp["sorted_wrong"], strict=True)]
        sim_total = sum(exp["sim_time_s"])
        wall_total = sum(exp["wall_s"])
        rtf = sim_total / wall_total if wall_total > 0 else 0.0
        figures: dict[str, Any] = {
            "seeds": args.seeds,
            "first_seed": args.seed,
            "expert_success_rate": sum(ok) / len(ok),
            "expert_sorted_correct_mean": sum(exp["sorted_correct"]) / len(ok),
            "expert_sim_time_s_mean": sim_total / len(ok),
            "failed_skills_total": sum(exp["failed_skills"]),
            "replans_total": sum(exp["replans"]),
            "rtf": rtf,
            "rtf_min": min(exp["rtf"]),
            "bare_physics_rtf": bare["bare_physics_rtf"],
            "rtf_ratio_vs_bare_physics": rtf / bare["bare_physics_rtf"],
            "control_dt": args.control_dt,
            "physics_dt": args.physics_dt,
            "stack": "sim_host + expert + learner (idle) controllers + recorder, one process each",
            "failed_seeds": [args.seed + i for i, good in enumerate(ok) if not good],
        }
        if args.determinism:
            again = stack(args, base / "repeat", args.seed, 1)["expert"]
            same = all(
                again[k][0] == exp[k][0] for k in ("sorted_order", "sorted_correct", "sim_time_at_sort_s", "sim_time_s")
            )
            figures["deterministic"] = same
            figures["determinism_detail"] = {
                "first": {"order": exp["sorted_order"][0], "times": exp["sim_time_at_sort_s"][0]},
                "repeat": {"order": again["sorted_order"][0], "times": again["sim_time_at_sort_s"][0]},
            }
    emit(figures, as_json=args.json, title=f"bench sim: the expert over {args.seeds} seed(s)")
    return 0
