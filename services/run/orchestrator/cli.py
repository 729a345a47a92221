"""``apprentice run``: the whole pipeline, trial after trial, on the embedded default.

Launches sim_host, the expert's and the learner's controllers, the observer,
the planner and the recorder as separate processes (plus sandbox workers for
``--sampler physics``), runs ``--trials`` trials and writes ``metrics.json``,
``report.md``, PNG figures and ``recording.mcap`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from protocols.errors import exit_status
from protocols.service import UsageError
from protocols.session import DEFAULT_HUB, Settings, settings_from_args
from protocols.session import add_arguments as add_zenoh_arguments
from protocols.task import FEATURES, TRUE_WEIGHTS, format_weights, parse_weights
from services.nodes.observer.watch import IDLE_AFTER
from services.nodes.planner.pipeline import default_tie

from .config import RunConfig
from .errors import EXIT_FOREIGN, ExperimentError, RunAborted
from .experiment import run_experiment
from .manifest import build_manifest
from .survive import check_resume
from .topology import manifest_toml, place, read_hosts


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends ``(default: X)`` only where it says what happens: not to on/off flags (their help says
    what turning them on does), not where there is no default value, and not where the help
    already names its default."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if action.nargs == 0 or action.default in (None, argparse.SUPPRESS) or "default" in text:
            return text
        return super()._get_help_string(action)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = DefaultsHelpFormatter
    p.epilog = (
        "Each trial: (1) the expert sorts alone while the observer watches, (2) MaxEnt IRL, "
        "(3) Bayes-adaptive sampling, (4) best response, (5) expert and learner together, (6) metrics. "
        "'--phase expert' runs only (1), for recordings that 'apprentice irl --from' learns from. "
        "Exit status: 0 done; 1 failed (a service died - named, with its exit status -, a query got no answer, "
        "or a phase reached --wall-limit); 2 bad input; 3 every trial ran but the sim refused foreign commands "
        "or control requests; 130 Ctrl-C (143 SIGTERM). A dead service or a Ctrl-C ends the run within 2 s; "
        "metrics.json of the finished trials is written whatever the end (interrupted, failed_service)."
    )
    p.add_argument("--trials", type=int, default=3, help="number of trials")
    p.add_argument("--seed", type=int, default=0, help="seed of trial 0 (trial t uses seed + t)")
    p.add_argument("--out", type=Path, default=Path("runs/latest"), help="output directory")
    p.add_argument("--phase", choices=("all", "expert"), default="all", help="the whole pipeline or the expert only")
    p.add_argument(
        "--sampler",
        choices=("abstract", "physics"),
        default="abstract",
        help="Bayes-adaptive sampler: the thesis's abstract model or PyBullet sandbox workers",
    )
    p.add_argument("--workers", type=int, default=2, help="sandbox workers for --sampler physics")
    p.add_argument("--episodes", type=int, default=1000, help="sampled episodes per trial")
    p.add_argument(
        "--tie",
        choices=("none", "expert_action", "action", "all"),
        default=None,
        help="which interaction cells share a Dirichlet (services/nodes/planner/bayes.py); default 'all' with the "
        "abstract sampler, 'expert_action' with physics",
    )
    p.add_argument("--active", action="store_true", help="active sampling for the learner's counts")
    p.add_argument("--n-debris", type=int, default=12, help="debris on the table")
    p.add_argument(
        "--expert-weights",
        default=format_weights(TRUE_WEIGHTS),
        metavar="RR,GG,RG,GR,AP",
        help="the expert's reward weights over " + ",".join(FEATURES) + " (write --expert-weights=W when the "
        "first is negative); only the expert and the evaluation know them, the learner must learn them",
    )
    p.add_argument(
        "--stacks",
        type=_stacks,
        default=1,
        help="independent service stacks run side by side (trial t on stack t %% stacks); 2 uses both cores. "
        "'remote': launch none, farm the trials to the stacks that join under <ns>/stacks/ through the router "
        "(--print-manifest stack gives a stack's manifest; services/run/orchestrator/remote.py)",
    )
    p.add_argument("--control-dt", type=float, default=0.2, help="control period of the lockstep clock (sim s)")
    p.add_argument("--physics-dt", type=float, default=1.0 / 240.0, help="physics step (sim s; default 1/240)")
    p.add_argument("--no-record", dest="record", action="store_false", help="do not write recording.mcap")
    p.add_argument(
        "--view",
        action="store_true",
        help="also serve the run live to Foxglove (apprentice view, a service of the run) on --view-port",
    )
    p.add_argument(
        "--view-port",
        type=_view_port,
        default=8765,
        metavar="PORT",
        help="the live view's WebSocket port (default 8765; stack k of --stacks uses PORT+k)",
    )
    p.add_argument("--expert-limit", type=float, default=1200.0, help="sim-s limit of an expert phase")
    p.add_argument("--team-limit", type=float, default=900.0, help="sim-s limit of a team phase")
    p.add_argument("--wall-limit", type=float, default=600.0, help="wall-s limit of any phase")
    p.add_argument(
        "--idle-end",
        type=float,
        default=30.0,
        metavar="S",
        help="a phase ends 'idle' when no robot has started a non-noop skill for S sim s while debris are left "
        "(an expert that stops early); metrics.json says how each phase ended. Must exceed the observer's "
        f"idle time ({IDLE_AFTER:g} s), so the observer ends the expert's trajectory 'idle' (a whole "
        "demonstration) before the phase ends",
    )
    p.add_argument(
        "--hub",
        default=None,
        help="endpoint the run's services meet at (the launcher listens there), or 'none': every session "
        "connects as the deploy says (a router). Default tcp/127.0.0.1:7447 for a peer deploy, none for a "
        "client deploy (e.g. deploy/secure/run.toml)",
    )
    p.add_argument(
        "--manifest",
        type=Path,
        default=None,
        metavar="FILE",
        help="the run's services as a launch manifest (default deploy/run.toml)",
    )
    p.add_argument(
        "--hosts",
        type=Path,
        default=None,
        metavar="FILE",
        help='which host runs which services: [hosts] NAME = ["sim", "expert"], ... (default: all here); '
        "the run starts only the rest and waits for the others' readiness tokens (deploy/hosts.example.toml)",
    )
    p.add_argument(
        "--print-manifest",
        metavar="HOST",
        default=None,
        help="print the run's manifest for HOST's launcher (apprentice launch FILE --skip-remote there; the same "
        "run options) and exit; 'orchestrator': this host's; 'stack': a whole stack for --stacks remote",
    )
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bars")
    p.add_argument("--json", action="store_true", help="print metrics.json to stdout at the end")
    p.add_argument(
        "--resume",
        type=Path,
        default=None,
        metavar="DIR",
        help="continue the run in DIR (its --out) whose orchestrator died: its finished trials are read back, "
        "the rest run; give the run's options (docs/resilience.md)",
    )
    p.add_argument(
        "--restarts",
        type=int,
        default=None,
        metavar="N",
        help="each service's restart limit for the run (default: the manifest's, 3 in deploy/run.toml); a service "
        "that fails more often ends the run; 0: the first failure ends it",
    )
    add_zenoh_arguments(p)


REMOTE = "remote"


def _stacks(text: str) -> int | str:
    """--stacks: a number, or 'remote' (argparse makes the error one line, exit 2)."""
    if text == REMOTE:
        return REMOTE
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of stacks or 'remote', got {text!r}") from None


def _view_port(text: str) -> int:
    """--view-port: a TCP port (argparse turns the ValueError into one error line, exit 2)."""
    port = int(text)
    if not 1 <= port <= 65535:
        raise ValueError(text)
    return port


def run(args: argparse.Namespace) -> int:
    if args.trials < 1:
        raise UsageError("--trials must be >= 1")
    if not 1 <= args.n_debris <= 64:
        raise UsageError("--n-debris must be in 1..64")
    if args.episodes < 100:
        raise UsageError("--episodes must be >= 100 (L∞ is measured every 100 episodes)")
    if not 0.0 < args.physics_dt <= args.control_dt:
        raise UsageError("--physics-dt must be > 0 and <= --control-dt")
    if args.stacks != REMOTE and not 1 <= args.stacks <= 8:
        raise UsageError("--stacks must be in 1..8")
    if args.workers < 1:
        raise UsageError("--workers must be >= 1")
    if not args.idle_end > IDLE_AFTER:
        raise UsageError(f"--idle-end must exceed the observer's idle time ({IDLE_AFTER:g} s), got {args.idle_end:g}")
    _survival_args(args)
    if args.out.exists() and not args.out.is_dir():
        raise UsageError(f"--out {args.out}: exists and is not a directory")
    try:
        expert_weights = parse_weights(args.expert_weights, what="--expert-weights")
    except ValueError as e:
        raise UsageError(str(e)) from None
    settings = settings_from_args(args)
    hub = run_hub(args.hub, settings)
    cfg = RunConfig(
        out=args.out,
        trials=args.trials,
        seed=args.seed,
        phase=args.phase,
        sampler=args.sampler,
        n_debris=args.n_debris,
        episodes=args.episodes,
        tie=args.tie or default_tie(args.sampler),
        active=args.active,
        workers=args.workers,
        record=args.record,
        view=args.view,
        view_port=args.view_port,
        expert_limit_s=args.expert_limit,
        team_limit_s=args.team_limit,
        wall_limit_s=args.wall_limit,
        idle_end_s=args.idle_end,
        control_dt=args.control_dt,
        physics_dt=args.physics_dt,
        stacks=1 if args.stacks == REMOTE else args.stacks,
        remote_stacks=args.stacks == REMOTE,
        hub=hub,
        settings=settings,
        manifest=args.manifest,
        hosts=read_hosts(args.hosts) if args.hosts else {},
        progress=args.progress,
        expert_weights=expert_weights,
        resume=args.resume is not None,
        restarts=args.restarts,
    )
    check_resume(cfg.out, cfg)  # a resume of another run: one line, exit 2, before anything is launched
    if args.print_manifest:
        hosts = cfg.hosts
        if args.print_manifest == "stack":  # a whole stack on its own launcher: every service there
            hosts = {name: "stack" for name in build_manifest(replace(cfg, hosts={}))["services"]}
        print(manifest_toml(place(build_manifest(replace(cfg, hosts={})), hosts, here=args.print_manifest)), end="")
        return 0
    return run_and_report(cfg, as_json=args.json)


def _survival_args(args: argparse.Namespace) -> None:
    """--resume DIR (it is --out DIR) and --restarts N."""
    if args.resume is not None:
        if not args.resume.is_dir():
            raise UsageError(f"--resume {args.resume}: not a directory")
        args.out = args.resume
    if args.restarts is not None and args.restarts < 0:
        raise UsageError("--restarts must be >= 0")


def run_and_report(cfg: RunConfig, *, as_json: bool) -> int:
    """Run, print the summary (or metrics.json with ``as_json``) and return the exit status: 0 done,
    1 failed (a service died, a phase did not complete), 3 foreign input refused, 130 Ctrl-C."""
    try:
        metrics = run_experiment(cfg)
    except RunAborted as e:
        where = f" in trial {e.trial}" if e.trial is not None else ""
        what = f"{e}{where}" if e.signalled else f"failed{where}: {e}"  # "interrupted (SIGINT) in trial 1"
        print(f"apprentice run: {what}; metrics.json of the finished trials in {cfg.out}/", file=sys.stderr)
        return e.exit_code
    except ExperimentError as e:
        return exit_status("apprentice run", e)
    if as_json:
        print(json.dumps(metrics))
    else:
        summarise(metrics, cfg.out)
    return outcome_status(metrics)


def outcome_status(metrics: dict[str, Any]) -> int:
    """The exit status of a run whose trials all ran: 1 when a phase did not complete (e.g. the sim was
    paused until the wall-time limit), 3 when the sim refused foreign commands or control requests
    (none was applied, but someone tried), else 0; one line on stderr says why."""
    if metrics.get("incomplete_phases"):
        print(f"apprentice run: failed: {'; '.join(metrics['incomplete_phases'])}", file=sys.stderr)
        return 1
    foreign = {r: n for r, n in metrics.get("foreign_commands", {}).items() if n}
    applied = sum(metrics.get("foreign_commands_applied", {}).values())
    control = metrics.get("foreign_control_requests", 0)
    if foreign or control or applied:
        print(
            f"apprentice run: foreign input: the sim refused {sum(foreign.values())} command(s) not from the "
            f"robot's controller ({', '.join(f'{r}: {n}' for r, n in foreign.items()) or 'none'}) and {control} "
            "sim/control or sim/reset request(s) not from this run; "
            + (f"{applied} were applied before the controller was known" if applied else "none was applied")
            + " (exit status 3)",
            file=sys.stderr,
        )
        return EXIT_FOREIGN
    return 0


def run_hub(choice: str | None, settings: Settings) -> str | None:
    """The run's hub: ``--hub`` as given ('none': None), else the embedded default's for a peer
    deploy and none for a client deploy, whose sessions reach a router (a client cannot be a hub)."""
    if choice is not None and choice.lower() == "none":
        return None
    if settings.mode == "client":
        if choice is not None:
            raise UsageError(f"--hub {choice}: {settings.source} is a client deploy (it reaches a router); give none")
        return None
    if settings.roles is not None:
        raise UsageError(f"{settings.source}: roles (per-role credentials) need a client deploy (mode = \"client\")")
    return choice or DEFAULT_HUB


def summarise(metrics: dict, out: Path) -> None:  # type: ignore[type-arg]
    exp = metrics["expert"]
    n = metrics["n_debris"]
    print(f"{metrics['trials']} trial(s) in {metrics['wall_s']:.1f} s wall; outputs in {out}/")
    print(f"  expert's weights: {format_weights(metrics['expert_weights'])} ({','.join(FEATURES)})")
    print(
        f"  expert alone: sorted {exp['sorted_correct']} of {n}; sim time {[round(t) for t in exp['sim_time_s']]} s;"
        f" RTF {[round(r, 1) for r in exp['rtf']]}; ended {exp.get('ended', [])}"
    )
    if "team" in metrics:
        team, irl = metrics["team"], metrics["irl"]
        print(f"  IRL: divergence {irl['policy_divergence_pct']} %, ILE {irl['ile']}")
        print(
            f"  team: sorted {team['sorted_correct']} of {n}; sim time {[round(t) for t in team['sim_time_s']]} s;"
            f" collisions {team['collisions']}; disasters {team['disasters']}; ended {team.get('ended', [])}"
        )
        if "return" in team and "return" in exp:
            print(
                f"  by the expert's reward: return alone {[round(x, 1) for x in exp['return']]}, in the team "
                f"{[round(x, 1) for x in team['return']]}; valued/penalised sorts alone "
                f"{exp['valued_sorts']}/{exp['penalised_sorts']}, team {team['valued_sorts']}/"
                f"{team['penalised_sorts']}; penalised by the learner {team['penalised_by_learner']}"
            )
    print(f"  report: {out / 'report.md'}")
