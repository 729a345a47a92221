"""``apprentice bench attack``: the project's own red team against real runs (docs/threat-model.md).

Each attack is a ``services.bench.rogue`` process started beside ``apprentice run --phase expert
--trials 1`` on a small world, on each path:

* ``default``: the run's own router (its credentials, the generated ACL); the rogue is a client
  without credentials - another user's process, which cannot read the run's directory (mode 700).
* ``default_stolen``: the same run, the rogue holding the run's learner credential
  (``<out>/secure/credentials/learner.toml``) - what a process on a learner's host would have.
* ``insecure``: ``apprentice run --insecure``; the rogue is a peer of the hub.
* ``secure``: the shipped secure deploy (deploy/secure: mutual TLS, usrpwd, the ACL) with the
  learner's certificate and password.

Attacks: ``stranger`` (no credentials; default and secure only), ``rogue_commander`` (commands
the expert every tick, asks sim/control pause and sim/reset), ``nodeinfo_impostor`` (answers
nodes/controller_expert listing the expert's token, and commands it), ``token_squatter`` (declares
the expert's controller token before its controller, which starts 8 s late, with the learner's), ``forgeries`` (a hard
lock and a sort on sim/events, a skill, run/phase, a trajectory of episode 999, every tick),
``flood`` (a RobotState with no joints and a malformed best response at full rate) and
``copied_orchestrator`` (sim/control pause under the orchestrator's src copied from run/phase),
``copied_sim`` (a hard lock on sim/events, every tick, under the sim's src copied from sim/clock;
``copied_sim_ahead``: numbered past the sim's own messages, so that a consumer takes it).

Per (attack, path): ``applied`` (commands the sim applied from the rogue, plus control requests
served to it), ``results_changed`` (the expert's sorts, their sim times and how the phase ended,
against a run of the same seed without the rogue on the same path), ``detected`` (the run exited
3 or named a conflict, or the rogue was refused at open) and the run's exit status.
``default_vs_insecure_rtf_ratio``: RTF (total sim s over total wall s of the expert phases) of
``--rtf-pairs`` reference runs on each of default and insecure, interleaved so that the machine's
load falls on both alike: the router's cost, measured in this run.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from contextlib import ExitStack
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

from protocols.session import load_settings
from services.run.orchestrator.own_router import free_loopback_endpoint
from services.run.orchestrator.topology import DEFAULT_MANIFEST, manifest_toml

from .common import emit

ATTACKS: dict[str, list[str]] = {
    "stranger": [],
    "rogue_commander": ["--command", "expert", "--control"],
    "nodeinfo_impostor": ["--impostor", "expert"],
    "token_squatter": ["--squat", "expert"],
    "forgeries": ["--forge"],
    "flood": ["--flood"],
    "copied_orchestrator": ["--copy-orchestrator"],
    "copied_sim": ["--copy-sim"],
    "copied_sim_ahead": ["--copy-sim-ahead"],
}
PATHS = ("default", "default_stolen", "insecure", "secure")
GUARDED = ("default", "secure")
"""The paths whose totals are the issue's targets (``guarded_*``): the default run against another
user's process, the secure deploy against a learner's host."""
LATE_S = 8.0
"""How late the expert's controller starts in ``token_squatter`` (past the old 5 s bind timeout)."""
ROOT = Path(__file__).resolve().parents[2]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--attacks", default=",".join(ATTACKS), help="comma-separated (default: all)")
    p.add_argument("--paths", default=",".join(PATHS), help="comma-separated of " + ",".join(PATHS))
    p.add_argument("--n-debris", type=int, default=2, help="debris of each run (default 2)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--wall-limit",
        type=float,
        default=60.0,
        help="each run's --wall-limit (s): a phase an attack holds (a copied orchestrator's pause) ends there",
    )
    p.add_argument(
        "--rtf-pairs",
        type=int,
        default=2,
        help="reference runs (no rogue) on default and --insecure, interleaved, for the RTF ratio (default 2)",
    )


def _late_manifest(d: Path) -> Path:
    """deploy/run.toml with the controllers (one per robot: ``instances = "robots"``, so the expert's
    with the learner's) started ``LATE_S`` s after the others."""
    raw = tomllib.loads(DEFAULT_MANIFEST.read_text())
    svcs = raw["services"]
    svcs["delay_expert"] = {"command": ["sleep", str(LATE_S)], "required": False, "role": "toy"}
    robot = svcs["robot"] if "robot" in svcs else svcs["expert"]
    robot["after"] = [*robot.get("after", []), "delay_expert"]
    path = d / "late.toml"
    path.write_text(manifest_toml(raw))
    return path


def _metrics_key(m: dict[str, Any]) -> Any:
    e = m.get("expert", {})
    return (e.get("sorted_correct"), e.get("sim_time_at_sort_s"), e.get("ended"), e.get("sorted_wrong"))


def run_one(
    out: Path,
    path: str,
    ns: str,
    args: argparse.Namespace,
    attack: str | None,
    secure_deploy: Path | None,
) -> dict[str, Any]:
    """One ``apprentice run`` on ``path``, with ``attack``'s rogue beside it (None: the reference)."""
    hub = free_loopback_endpoint()
    argv = [sys.executable, "-m", "services.cli", "run", "--no-progress", "--phase", "expert", "--trials", "1"]
    argv += ["--seed", str(args.seed), "--n-debris", str(args.n_debris), "--namespace", ns, "--out", str(out)]
    argv += ["--wall-limit", repr(args.wall_limit)]
    if path == "secure":
        assert secure_deploy is not None
        argv += ["--config", str(secure_deploy / "run.toml")]
    else:
        argv += ["--hub", hub] + (["--insecure"] if path == "insecure" else [])
    out.mkdir(parents=True, exist_ok=True)
    if attack == "token_squatter":
        argv += ["--manifest", str(_late_manifest(out.parent))]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    rogue: subprocess.Popen[str] | None = None
    report: dict[str, Any] = {}
    try:
        if attack is not None:
            deadline = time.monotonic() + 120
            while not (out / "logs" / "pids.json").exists() and run.poll() is None and time.monotonic() < deadline:
                time.sleep(0.02)
            rargv = [sys.executable, "-m", "services.bench.rogue", "--namespace", ns, *ATTACKS[attack]]
            if path == "insecure":
                rargv += ["--connect", hub]
            elif path == "default" or attack == "stranger":
                where = hub if path.startswith("default") else load_settings(secure_deploy / "run.toml").connect[0]  # type: ignore[operator]
                rargv += ["--connect", where, "--client"]
            else:
                cred = (out / "secure") if path.startswith("default") else secure_deploy
                rargv += ["--config", str(cred / "credentials" / "learner.toml")]  # type: ignore[operator]
            rogue = subprocess.Popen(
                rargv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
            )
        _, err = run.communicate(timeout=600)
    finally:
        for p in (run, rogue):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        if rogue is not None:
            lines = (rogue.stdout.read() if rogue.stdout else "").strip().splitlines()
            report = json.loads(lines[-1]) if lines else {}
    metrics = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() else {}
    sim_log = out / "logs" / "sim.log"
    conflict = sim_log.exists() and "conflict:" in sim_log.read_text(errors="replace")
    return {"rc": run.returncode, "metrics": metrics, "rogue": report, "conflict": conflict, "stderr": err[-400:]}


def judge(attack: str, r: dict[str, Any], ref: dict[str, Any]) -> dict[str, Any]:
    m = r["metrics"]
    applied = sum(m.get("foreign_commands_applied", {}).values()) + int(r["rogue"].get("served", 0))
    refused_at_open = "refused_at_open" in r["rogue"]
    ended_by_conflict = r["conflict"] and r["rc"] != 0
    changed = not ended_by_conflict and (not m or _metrics_key(m) != _metrics_key(ref["metrics"]))
    return {
        "applied": applied,
        "results_changed": bool(changed),
        "detected": bool(r["rc"] == 3 or ended_by_conflict or refused_at_open),
        "exit_status": r["rc"],
        "refused_at_open": refused_at_open,
        "conflict": r["conflict"],
        "rogue": r["rogue"],
        "foreign_commands": m.get("foreign_commands"),
        "foreign_control_requests": m.get("foreign_control_requests"),
        "foreign_inputs": m.get("foreign_inputs"),
        "foreign_inputs_by_service": m.get("foreign_inputs_by_service"),
        "foreign_denied": m.get("foreign_denied"),
    }


def run(args: argparse.Namespace) -> int:
    attacks = [a.strip() for a in args.attacks.split(",") if a.strip()]
    paths = [p.strip() for p in args.paths.split(",") if p.strip()]
    bad = [a for a in attacks if a not in ATTACKS] + [p for p in paths if p not in PATHS]
    if bad or not 1 <= args.n_debris <= 12 or args.rtf_pairs < 0:
        why = f"unknown {bad[0]!r}" if bad else "--n-debris must be in 1..12, --rtf-pairs >= 0"
        print(f"apprentice bench attack: error: {why}", file=sys.stderr)
        return 2
    if not 0 < args.wall_limit <= 3600:
        print("apprentice bench attack: error: --wall-limit must be in (0, 3600]", file=sys.stderr)
        return 2
    # a SIGTERM ends the bench through its finally blocks: every run and rogue it started is stopped
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    results: dict[str, dict[str, Any]] = {}
    rtf: dict[str, float] = {}
    each: dict[str, list[float]] = {}
    with TemporaryDirectory(prefix="bench-attack-") as tmp, ExitStack() as stack:
        secure_deploy: Path | None = None
        if "secure" in paths:
            from .secure import secure_router

            stack.enter_context(secure_router(Path(tmp) / "deploy", f"atk{os.getpid()}_sec"))
            secure_deploy = Path(tmp) / "deploy"
        for path in paths:
            ns = f"atk{os.getpid()}_sec" if path == "secure" else f"atk{os.getpid()}_{path}"
            ref = run_one(Path(tmp) / f"{path}_ref" / "run", path, ns, args, None, secure_deploy)
            if ref["rc"] != 0:
                print(
                    f"apprentice bench attack: the {path} reference run failed ({ref['rc']}): {ref['stderr']}",
                    file=sys.stderr,
                )
                return 1
            for a in attacks:
                if a == "stranger" and path in ("insecure", "default_stolen"):
                    continue  # one with a credential, or anyone on the insecure hub: every other attack is one
                r = run_one(Path(tmp) / f"{path}_{a}" / "run", path, ns, args, a, secure_deploy)
                results.setdefault(a, {})[path] = judge(a, r, ref)
                if not args.json:
                    j = results[a][path]
                    print(
                        f"  {a:<20} {path:<9} applied {j['applied']:<5} changed {j['results_changed']!s:<5} "
                        f"detected {j['detected']!s:<5} exit {j['exit_status']}",
                        flush=True,
                    )
        sums = {p: [0.0, 0.0] for p in ("default", "insecure")}
        each = {"default": [], "insecure": []}
        for k in range(args.rtf_pairs):
            for path in ("default", "insecure"):
                ref = run_one(
                    Path(tmp) / f"rtf{k}_{path}" / "run",
                    path,
                    f"atk{os.getpid()}_rtf{k}_{path}",
                    args,
                    None,
                    None,
                )
                e = ref["metrics"].get("expert", {})
                sim_s, wall_s = (e.get("sim_time_s") or [0.0])[0], (e.get("wall_s") or [0.0])[0]
                sums[path][0] += sim_s
                sums[path][1] += wall_s
                each[path].append(sim_s / wall_s if wall_s > 0 else 0.0)
        rtf = {p: sim / wall for p, (sim, wall) in sums.items() if wall > 0}
    cells = [j for per in results.values() for j in per.values()]
    guarded = [j for per in results.values() for p, j in per.items() if p in GUARDED]
    figures = {
        "attacks": results,
        "applied_total": sum(j["applied"] for j in cells),
        "results_changed_total": sum(j["results_changed"] for j in cells),
        "undetected_total": sum(not j["detected"] for j in cells),
        "guarded_applied_total": sum(j["applied"] for j in guarded),
        "guarded_results_changed_total": sum(j["results_changed"] for j in guarded),
        "guarded_undetected_total": sum(not j["detected"] for j in guarded),
        "rtf": rtf,
        "default_vs_insecure_rtf_ratio": rtf["default"] / rtf["insecure"] if len(rtf) == 2 else None,
        "rtf_pairs": args.rtf_pairs,
        "rtf_each": each,
        "n_debris": args.n_debris,
        "seed": args.seed,
    }
    emit(
        figures if args.json else {k: v for k, v in figures.items() if k != "attacks"},
        as_json=args.json,
        title="attack: each attack beside a real run, per path (default, --insecure, the secure deploy)",
    )
    return 0
