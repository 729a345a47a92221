"""``apprentice bench team --sizes 2,3,4 --trials T --seed S [--json]``: teams of N robots.

For each team size N (one expert and N - 1 learners, robots in lanes N .. 1) and the same seeds:

* **the stack** (``apprentice run --team``): per trial the expert alone, IRL, the pairs' counts,
  the decomposed best response, the team; from its metrics ``team_N_sorted_12_pct`` (% of trials
  with every debris sorted correctly - named for DESIGN's 12, it is of ``--n-debris``),
  ``team_N_time_ratio`` (the team's sim time over the expert's alone, per trial, mean),
  ``team_N_disasters`` (hard locks), ``team_N_collisions``, ``team_N_br_s`` (the decomposed best
  response's build + solve, per learner, mean), each expert's return in its own terms alone
  and in the team (``team_N_expert_return_alone`` / ``_team``) and ``team_N_rtf`` (the team phase's
  sim time over its wall time);
* **bare physics of the same world, the stack's own commands** (as ``bench sim`` does for two
  robots): the team phases' commands of every robot are taken from the run's recording and stepped
  by ``sim_host.bare --team --replay`` into the team's world (same bodies, resets, physics and
  control periods), one process, no Zenoh: ``team_N_replay_rtf``, ``team_N_rtf_ratio_vs_bare`` =
  the stack's team-phase RTF over it, and ``team_N_replay_reproduces`` (the replay sorts the same
  debris in the same order); beside it the canned pattern with every robot active
  (``team_N_canned_rtf``, ``team_N_rtf_ratio_vs_canned``), a lighter load;
* **the abstract reference** (:func:`services.nodes.planner.team_sim.reference`, the model the
  best response plans in, ``--abstract-trials`` episodes): ``abstract_team_N_*``, with
  ``team_N_br_value_loss_pct`` - the decomposition's value loss against the exact team solve on a
  world of three rows, where it fits (N <= 3).

A figure of sim time and best-response time against N goes to ``--out``/team.png.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from protocols.codec import decode, encode
from protocols.keys import Keys
from protocols.messages import RobotCmd
from protocols.service import UsageError
from protocols.session import Settings
from protocols.task import TaskParams
from protocols.team import MAX_ROBOTS, TeamSpec, parse_team
from services.nodes.planner.pipeline import default_tie
from services.nodes.recorder.reader import iter_messages
from services.run.orchestrator.config import RunConfig, reset_request
from services.run.orchestrator.experiment import run_experiment

from .common import emit


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sizes", default="2,3,4", help="team sizes N: one expert and N-1 learners (default 2,3,4)")
    p.add_argument("--trials", type=int, default=2, help="trials per team size (seeds seed..seed+T-1)")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--n-debris", type=int, default=12, help="debris per trial (default 12)")
    p.add_argument("--episodes", type=int, default=200, help="sampled episodes per trial (default 200)")
    p.add_argument("--abstract-trials", type=int, default=20, help="episodes of the abstract reference per size")
    p.add_argument("--bare-seconds", type=float, default=30.0, help="sim seconds of bare stepping per size")
    p.add_argument("--control-dt", type=float, default=0.2, help="control period (sim s)")
    p.add_argument("--hub", default="tcp/127.0.0.1:7477", help="endpoint the benchmark's services meet at")
    p.add_argument("--out", type=Path, default=None, help="keep the runs' outputs and team.png here")
    p.add_argument("--no-stack", dest="stack", action="store_false", help="the abstract reference only")


def sizes_of(text: str) -> list[int]:
    try:
        sizes = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise UsageError(f"--sizes {text!r}: expected team sizes like 2,3,4") from None
    if not sizes or any(not 1 <= n <= MAX_ROBOTS for n in sizes):
        raise UsageError(f"--sizes {text!r}: each size in 1..{MAX_ROBOTS}")
    return sizes


def roles(n: int) -> str:
    return ",".join(["expert"] + ["learner"] * (n - 1))


def bare_rtf(team: str, args: argparse.Namespace) -> float:
    argv = [sys.executable, "-m", "sim_host.bare", "--json", "--team", team, "--seconds", repr(args.bare_seconds)]
    argv += ["--control-dt", repr(args.control_dt)]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=1800)
    if r.returncode != 0:
        raise RuntimeError(f"sim_host.bare failed: {r.stderr.strip()[-500:]}")
    return float(json.loads(r.stdout.strip().splitlines()[-1])["bare_physics_rtf"])


def team_script(recording: Path, namespace: str, team: TeamSpec, seeds: list[int], n_debris: int, script: Path) -> int:
    """The team phases' commands of ``recording`` as a ``sim_host.bare --replay`` script; returns
    the episodes written. A trial's episodes alternate, the experts' then the team's: an episode
    starts at the first expert's answer to tick 0, and every second one is a team phase."""
    keys = Keys(namespace)
    names = {keys.robot_cmd(r): r for r in team.names}
    first = team.names[team.experts[0]]
    episodes: list[list[bytes]] = []
    starts = 0
    for msg in iter_messages(recording):
        robot = names.get(msg.key)
        if robot is None:
            continue
        _, cmd = decode(msg.data, RobotCmd, key=msg.key)
        if robot == first and cmd.tick == 0:
            starts += 1
            if starts % 2 == 0:
                episodes.append([])
        if starts % 2 == 0 and episodes:
            episodes[-1].append(msg.data)
    with open(script, "wb") as f:
        for seed, cmds in zip(seeds, episodes, strict=False):
            reset = encode(reset_request(TaskParams(), seed, n_debris, learner_active=True, team=team))
            for payload in (reset, *cmds):
                f.write(len(payload).to_bytes(4, "big"))
                f.write(payload)
    return min(len(episodes), len(seeds))


def replay_rtf(team: str, script: Path, args: argparse.Namespace) -> dict[str, Any]:
    argv = [sys.executable, "-m", "sim_host.bare", "--json", "--team", team, "--replay", str(script)]
    argv += ["--control-dt", repr(args.control_dt)]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=1800)
    if r.returncode != 0:
        raise RuntimeError(f"sim_host.bare --replay failed: {r.stderr.strip()[-500:]}")
    out: dict[str, Any] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


def stack(n: int, args: argparse.Namespace, out: Path) -> dict[str, float]:
    """One team size through ``apprentice run --team`` (module docstring)."""
    team = parse_team(roles(n))
    cfg = RunConfig(
        out=out / f"team_{n}",
        trials=args.trials,
        seed=args.seed,
        n_debris=args.n_debris,
        episodes=args.episodes,
        tie=default_tie("abstract"),
        hub=args.hub,
        progress=False,
        control_dt=args.control_dt,
        record=True,
        table42_seeds=1,
        team_spec=team,
        settings=Settings(namespace=f"benchteam{os.getpid()}_{n}"),
    )
    m = run_experiment(cfg)
    e, t = m["expert"], m["team"]
    nd = args.n_debris
    ok = [s == nd for s in t["sorted_correct"]]
    ratios = [ts / es for ts, es in zip(t["sim_time_s"], e["sim_time_s"], strict=True) if es > 0]
    learners = max(1, len(team.learners))
    k = f"team_{n}"
    out_figs = {
        f"{k}_sorted_12_pct": 100.0 * sum(ok) / len(ok),
        f"{k}_time_ratio": sum(ratios) / len(ratios) if ratios else float("nan"),
        f"{k}_disasters": float(t["disasters"]),
        f"{k}_collisions": float(sum(t["collisions"])),
        f"{k}_br_s": sum(t["best_response_s"]) / len(t["best_response_s"]) / learners,
        f"{k}_expert_sim_time_s": sum(e["sim_time_s"]) / len(e["sim_time_s"]),
        f"{k}_team_sim_time_s": sum(t["sim_time_s"]) / len(t["sim_time_s"]),
        f"{k}_expert_return_alone": sum(e["return"]) / len(e["return"]),
        f"{k}_expert_return_team": sum(t["return"]) / len(t["return"]),
        f"{k}_rtf": sum(t["sim_time_s"]) / max(sum(t["wall_s"]), 1e-9),
    }
    seeds = [args.seed + t for t in range(args.trials)]
    script = cfg.out / "team_commands.bin"
    wrote = team_script(cfg.out / cfg.recording, cfg.settings.namespace, team, seeds, nd, script)
    if wrote:
        rep = replay_rtf(team.text(), script, args)
        out_figs[f"{k}_replay_rtf"] = float(rep["replay_physics_rtf"])
        out_figs[f"{k}_rtf_ratio_vs_bare"] = out_figs[f"{k}_rtf"] / out_figs[f"{k}_replay_rtf"]
        orders = [ep["sorted_order"] for ep in rep["episodes"]]
        out_figs[f"{k}_replay_reproduces"] = float(orders == t["sorted_order"][: len(orders)])
    canned = bare_rtf(team.text(), args)
    out_figs[f"{k}_canned_rtf"] = canned
    out_figs[f"{k}_rtf_ratio_vs_canned"] = out_figs[f"{k}_rtf"] / canned
    return out_figs


def figure(sizes: list[int], figs: dict[str, float], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.5))
    for prefix, label in (("team", "physics stack"), ("abstract_team", "abstract model")):
        xs = [n for n in sizes if f"{prefix}_{n}_time_ratio" in figs]
        a.plot(xs, [figs[f"{prefix}_{n}_time_ratio"] for n in xs], "o-", label=label)
        xs = [n for n in sizes if f"{prefix}_{n}_br_s" in figs]
        b.plot(xs, [figs[f"{prefix}_{n}_br_s"] for n in xs], "o-", label=label)
    a.set(xlabel="team size N", ylabel="team sim time / expert alone", title="time")
    b.set(xlabel="team size N", ylabel="best response s per learner", title="cost")
    for ax in (a, b):
        ax.set_xticks(sizes)  # a team has a whole number of robots
        ax.legend()
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    sizes = sizes_of(args.sizes)
    if args.trials < 1 or args.abstract_trials < 1:
        raise UsageError("--trials and --abstract-trials must be >= 1")
    if not 1 <= args.n_debris <= 12:
        raise UsageError("--n-debris must be in 1..12")
    from services.nodes.planner import team_sim

    abstract_sizes = [n for n in sizes if n >= 2]
    ref, _ = (
        team_sim.reference(abstract_sizes, trials=args.abstract_trials, seed=args.seed) if abstract_sizes else ({}, {})
    )
    figs: dict[str, Any] = {}
    for key, v in ref.items():
        if key.endswith("_br_value_loss_pct"):
            figs[key] = v  # the value loss is the model's: no stack counterpart
        figs[f"abstract_{key}"] = v
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_team_"))
    out.mkdir(parents=True, exist_ok=True)
    if args.stack:
        for n in sizes:
            if n < 2:
                continue
            figs.update(stack(n, args, out))
    figs["sizes"] = sizes
    figs["trials"] = args.trials
    figs["n_debris"] = args.n_debris
    figure(sizes, figs, out / "team.png")
    figs["figure"] = str(out / "team.png")
    emit(figs, as_json=args.json, title="apprentice bench team: teams of N robots (docs/teams.md)")
    return 0
