"""``apprentice bench sim``: the expert over seeds, and the stack's speed against bare physics.

In one run:

* **full stack**: sim_host, the expert's and the (idle) learner's
  controllers and the recorder, each its own process under the launcher; the
  expert sorts 12 debris for each of ``--seeds`` seeds. RTF is total sim time
  over total wall time of the expert phases;
* **bare physics of the same world**: the commands the expert's controller
  sent in the first ``--replay-seeds`` episodes are taken from the stack's
  recording and stepped by ``python -m sim_host.bare --replay`` into the same
  world (same bodies, resets, physics and control periods, the learner
  parked), one process, no Zenoh: the very physics of the run, contacts and
  grasps included, less the middleware. ``rtf_ratio_vs_bare_physics`` = stack
  RTF / that RTF. The replay must sort the same debris at the same sim times
  as the stack did (``replay_reproduces_stack``): the physics is a function
  of the commands alone;
* **canned pattern** (for reference): ``python -m sim_host.bare --active
  expert`` drives the expert back and forth along its lane with its arm
  swinging, a lighter load than the real task (no grasps, no carried
  debris); ``canned_physics_rtf`` and ``rtf_ratio_vs_canned_physics``;
* **team phase**: ``--team-trials`` whole trials (``apprentice run``: the observer, the
  planner with the abstract sampler, the learner) from the same first seed; ``team_rtf`` is
  total sim time over total wall time of their team phases, ``expert_rtf_with_observer`` the
  same of their expert phases, with the observer in the lockstep;
* **through the secure router**: ``--secure-trials`` expert phases (with the observer), each on
  the embedded default and the same seed through the shipped secure router (mutual TLS,
  per-role credentials, the generated ACL), interleaved: ``secure_rtf_ratio`` (target >= 0.7)
  and ``secure_results_equal`` (services/bench/secure.py);
* **bare physics of the team phase**: likewise the commands of both robots in the team phases of
  those whole trials, replayed with the learner active: ``team_bare_physics_rtf``,
  ``team_rtf_ratio_vs_bare_physics`` (team RTF / that) and ``team_replay_reproduces_stack``;
* **profile** (``--profile``, services/bench/profile.py): a tick's wall time by part from the
  sim's own counters - ``tick_ms_physics``, ``tick_ms_wait`` (and per participant),
  ``tick_ms_publish``, ``tick_ms_apply``, ``physics_share_of_tick`` - for the expert alone and,
  prefixed ``team_``, for the team phase; and every service's CPU ms per tick, the recorder's
  share among them;
* **determinism**: a second stack, launched anew, repeats the first two seeds; the
  debris order, the sorted count and the sim times of the sorts must be equal.

``--json`` prints ``rtf``, ``bare_physics_rtf``, ``rtf_ratio_vs_bare_physics``, ``team_rtf``,
``expert_success_rate`` (fraction of seeds with every debris sorted
correctly), ``seeds``, ``deterministic`` and more.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

from protocols.codec import decode, encode
from protocols.keys import Keys
from protocols.messages import RobotCmd
from protocols.service import UsageError
from protocols.task import TaskParams
from services.nodes.planner.pipeline import default_tie
from services.nodes.recorder.reader import iter_messages
from services.run.orchestrator.config import EXPERT, LEARNER, RunConfig, reset_request
from services.run.orchestrator.experiment import run_experiment

from . import profile as prof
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
    p.add_argument(
        "--replay-seeds", type=int, default=5, help="episodes of the stack replayed as bare physics (default 5)"
    )
    p.add_argument(
        "--team-trials", type=int, default=3, help="whole trials run for the team phase's RTF (default 3; 0: none)"
    )
    p.add_argument(
        "--profile",
        action="store_true",
        help="add a tick's time by part (physics, the wait for each participant, publishing) for both phases, "
        "and every service's CPU per tick (the recorder's share)",
    )
    p.add_argument(
        "--secure-trials",
        type=int,
        default=2,
        help="expert phases run both on the embedded default and through the secure router, for "
        "secure_rtf_ratio (default 2; 0: none; needs openssl)",
    )


def _bare(args: argparse.Namespace, *extra: str) -> dict[str, Any]:
    argv = [sys.executable, "-m", "sim_host.bare", "--json", "--physics-dt", repr(args.physics_dt)]
    argv += ["--control-dt", repr(args.control_dt), *extra]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=1800)
    if r.returncode != 0:
        raise RuntimeError(f"sim_host.bare failed: {r.stderr.strip()[-500:]}")
    out: dict[str, Any] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


def bare_rtf(args: argparse.Namespace) -> dict[str, Any]:
    """The canned pattern (module docstring)."""
    return _bare(args, "--seconds", repr(args.bare_seconds), "--active", "expert")


def command_script(
    recording: Path, namespace: str, n_debris: int, seeds: list[int], script: Path, *, team: bool = False
) -> int:
    """Write the first episodes' commands from ``recording`` as a sim_host.bare command script.

    An episode's commands start at the expert's answer to tick 0. With ``team``, the recording is
    of whole trials (an expert phase, then a team phase, per seed) and only the team phases are
    written, with the learner active. Returns the number of episodes written.
    """
    keys = Keys(namespace)
    cmd_keys = {keys.robot_cmd(EXPERT): EXPERT, keys.robot_cmd(LEARNER): LEARNER}
    episodes: list[tuple[bytes, list[bytes]]] = []
    seen = 0
    keep = False
    for msg in iter_messages(recording):
        robot = cmd_keys.get(msg.key)
        if robot is None:
            continue
        _, cmd = decode(msg.data, RobotCmd, key=msg.key)
        if robot == EXPERT and cmd.tick == 0:
            trial, keep = (seen // 2, seen % 2 == 1) if team else (seen, True)
            seen += 1
            if trial == len(seeds):
                break
            if keep:
                req = reset_request(TaskParams(), seeds[trial], n_debris, learner_active=team)
                episodes.append((encode(req), []))
        if episodes and keep:
            episodes[-1][1].append(msg.data)
    with open(script, "wb") as f:  # the format sim_host.bare --replay reads: length-prefixed payloads
        for reset, cmds in episodes:
            for payload in (reset, *cmds):
                f.write(len(payload).to_bytes(4, "big"))
                f.write(payload)
    return len(episodes)


def stack_config(args: argparse.Namespace, out: Path, seed: int, trials: int) -> RunConfig:
    return RunConfig(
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


def team_rtf(args: argparse.Namespace, out: Path) -> dict[str, Any]:
    """The team phase's speed: ``--team-trials`` whole trials, and the bare physics of their
    team phases' commands (module docstring)."""
    cfg = replace(
        stack_config(args, out, args.seed, args.team_trials),
        phase="all",
        observer=True,
        tie=default_tie("abstract"),  # as apprentice run does
        table42_seeds=1,
    )
    with prof.CpuSampler(cfg.out / cfg.logs) as cpu:
        m = run_experiment(cfg)
    team, exp = m["team"], m["expert"]
    rtf = sum(team["sim_time_s"]) / max(sum(team["wall_s"]), 1e-9)
    seeds = [args.seed + i for i in range(args.team_trials)]
    script = out / "team_commands.bin"
    command_script(cfg.out / cfg.recording, cfg.settings.namespace, cfg.n_debris, seeds, script, team=True)
    rep = _bare(args, "--replay", str(script))
    same = _reproduces(rep["episodes"], team)
    figures: dict[str, Any] = {
        "team_rtf": rtf,
        "team_rtf_min": min(team["rtf"]),
        "team_trials": args.team_trials,
        "team_sorted_correct_mean": sum(team["sorted_correct"]) / len(team["sorted_correct"]),
        "expert_rtf_with_observer": sum(exp["sim_time_s"]) / max(sum(exp["wall_s"]), 1e-9),
        "team_bare_physics_rtf": rep["replay_physics_rtf"],
        "team_rtf_ratio_vs_bare_physics": rtf / rep["replay_physics_rtf"],
        "team_replay_reproduces_stack": len(same) == args.team_trials and all(same),
    }
    if args.profile:
        sim_log = cfg.out / cfg.logs / "sim.log"
        tp = prof.tick_profile(sim_log, team=True)
        figures.update(prof.figures(tp, "team_"))
        figures.update(prof.figures(prof.tick_profile(sim_log, team=False), "team_run_expert_"))
        ticks = sum(p.get("ticks", 0) for p in (tp, prof.tick_profile(sim_log, team=False)))
        figures.update(prof.cpu_figures(cpu.cpu_s(), ticks, "team_run_"))
        if tp:
            figures["team_bare_tick_ms"] = rep["ms_per_tick"]
    return figures


def _reproduces(episodes: list[dict[str, Any]], phase: dict[str, Any]) -> list[bool]:
    """Per replayed episode: the same debris sorted, in the same order, at the same sim times as the stack's."""
    return [
        e["sorted_order"] == phase["sorted_order"][i]
        and _close(e["sim_time_at_sort_s"], phase["sim_time_at_sort_s"][i])
        for i, e in enumerate(episodes)
    ]


def run(args: argparse.Namespace) -> int:
    if args.seeds < 1:
        raise UsageError("--seeds must be >= 1")
    if args.replay_seeds < 1:
        raise UsageError("--replay-seeds must be >= 1 (the bare reference replays that many episodes)")
    if args.team_trials < 0:
        raise UsageError("--team-trials must be >= 0")
    if args.secure_trials < 0:
        raise UsageError("--secure-trials must be >= 0")
    with tempfile.TemporaryDirectory(prefix="apprentice-bench-sim-") as tmp:
        base = args.out or Path(tmp)
        canned = bare_rtf(args)
        cfg = stack_config(args, base / "seeds", args.seed, args.seeds)
        with prof.CpuSampler(cfg.out / cfg.logs) as cpu:
            m = run_experiment(cfg)
        exp = m["expert"]
        n = m["n_debris"]
        ok = [c == n and w == 0 for c, w in zip(exp["sorted_correct"], exp["sorted_wrong"], strict=True)]
        sim_total = sum(exp["sim_time_s"])
        wall_total = sum(exp["wall_s"])
        rtf = sim_total / wall_total if wall_total > 0 else 0.0
        n_replay = min(args.replay_seeds, args.seeds)
        script = base / "commands.bin"
        seeds = [args.seed + i for i in range(n_replay)]
        command_script(cfg.out / cfg.recording, cfg.settings.namespace, cfg.n_debris, seeds, script)
        rep = _bare(args, "--replay", str(script))
        replay_same = _reproduces(rep["episodes"], exp)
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
            "bare_physics_rtf": rep["replay_physics_rtf"],
            "rtf_ratio_vs_bare_physics": rtf / rep["replay_physics_rtf"],
            "bare_physics": "the stack's own commands of its first "
            f"{len(rep['episodes'])} episode(s), replayed into the same world by sim_host.bare --replay",
            "replay_reproduces_stack": len(replay_same) == n_replay and all(replay_same),
            "canned_physics_rtf": canned["bare_physics_rtf"],
            "rtf_ratio_vs_canned_physics": rtf / canned["bare_physics_rtf"],
            "control_dt": args.control_dt,
            "physics_dt": args.physics_dt,
            "stack": "sim_host + expert + learner (idle) controllers + recorder, one process each",
            "failed_seeds": [args.seed + i for i, good in enumerate(ok) if not good],
        }
        if args.profile:
            tp = prof.tick_profile(cfg.out / cfg.logs / "sim.log", team=False)
            figures.update(prof.figures(tp))
            figures.update(prof.cpu_figures(cpu.cpu_s(), tp.get("ticks", 0)))
            figures["bare_tick_ms"] = rep["ms_per_tick"]
        if args.team_trials > 0:
            figures.update(team_rtf(args, base / "team"))
        if args.secure_trials > 0:
            from .secure import compare

            figures.update(compare(stack_config(args, base, args.seed, 1), base / "secure", args.secure_trials))
        if args.determinism:
            # the first two seeds again in a fresh launch: the second episode also checks that
            # nothing of the first one's tail (ticks run while the phase was being stopped) leaks in
            n_rep = min(2, args.seeds)
            again = run_experiment(stack_config(args, base / "repeat", args.seed, n_rep))["expert"]
            keys = ("sorted_order", "sorted_correct", "sim_time_at_sort_s", "sim_time_s")
            same = all(again[k][i] == exp[k][i] for k in keys for i in range(n_rep))
            figures["deterministic"] = same
            figures["determinism_detail"] = [
                {
                    "seed": args.seed + i,
                    "first": {"order": exp["sorted_order"][i], "times": exp["sim_time_at_sort_s"][i]},
                    "repeat": {"order": again["sorted_order"][i], "times": again["sim_time_at_sort_s"][i]},
                }
                for i in range(n_rep)
            ]
    emit(figures, as_json=args.json, title=f"bench sim: the expert over {args.seeds} seed(s)")
    return 0


def _close(a: list[float], b: list[float], tol: float = 1e-6) -> bool:
    return len(a) == len(b) and all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))
