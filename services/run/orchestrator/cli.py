"""``apprentice run``: the whole pipeline, trial after trial, on the embedded default.

Launches sim_host, the expert's and the learner's controllers, the observer,
the planner and the recorder as separate processes (plus sandbox workers for
``--sampler physics``), runs ``--trials`` trials and writes ``metrics.json``,
``report.md``, PNG figures and ``recording.mcap`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

from protocols.camera import CameraError, add_camera_arguments, spec_from_args, spec_to_json
from protocols.errors import exit_status
from protocols.keys import ROBOTS
from protocols.service import UsageError
from protocols.session import DEFAULT_HUB, Settings, settings_from_args
from protocols.session import add_arguments as add_zenoh_arguments
from protocols.task import (
    FEATURES,
    MAX_DEBRIS,
    SEED_MAX,
    TRUE_WEIGHTS,
    common_scale,
    format_weights,
    parse_weights,
    substeps,
)
from protocols.team import DEFAULT as DEFAULT_TEAM
from protocols.team import DEFAULT_TEAM as DEFAULT_TEAM_TEXT
from protocols.team import TeamError, TeamSpec, expert_weights, parse_team
from services.nodes.observer.watch import IDLE_AFTER
from services.nodes.planner.pipeline import default_tie

from .config import RunConfig, stack_config
from .errors import EXIT_FOREIGN, ExperimentError, RunAborted
from .experiment import run_experiment
from .manifest import build_manifest
from .own_router import RouterFailed, own_router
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
        action="append",
        default=None,
        metavar="RR,GG,RG,GR,AP",
        help="the expert's reward weights over " + ",".join(FEATURES) + " (write --expert-weights=W when the "
        "first is negative); only the expert and the evaluation know them, the learner must learn them. A team: "
        "once for every expert, once per expert in lane order, or NAME=W for one expert "
        f"(default: {format_weights(TRUE_WEIGHTS)})",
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
    p.add_argument(
        "--wall-limit",
        type=float,
        default=None,
        help="wall-s limit of any phase (default 600; with --realtime the larger sim limit + 120)",
    )
    p.add_argument(
        "--realtime",
        action="store_true",
        help="pace the simulation to the wall clock (1 sim s per wall s) to watch it with --view; sampling "
        "and IRL still run at full speed, and a controller late for a tick keeps its last command, so the "
        "trajectories may differ from a lockstep run's",
    )
    p.add_argument(
        "--idle-end",
        type=float,
        default=30.0,
        metavar="S",
        help="a phase ends 'idle' when no robot has moved and no debris has changed for S sim s (an expert "
        "that stops early): the sim pauses at that tick by itself, so the end is the same on every run of the "
        "seed; metrics.json says how each phase ended. Must exceed the observer's "
        f"idle time ({IDLE_AFTER:g} s), so the observer ends the expert's trajectory 'idle' (a whole "
        "demonstration) before the phase ends, and be at most a day",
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
    p.add_argument(
        "--insecure",
        action="store_true",
        help="today's embedded hub instead of the run's own router: no credentials, no ACL, so any process that "
        "reaches the hub may publish and query any key; only the sim's in-band checks (commands, control) remain "
        "(docs/threat-model.md)",
    )
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bars")
    p.add_argument("--json", action="store_true", help="print metrics.json to stdout at the end")
    p.add_argument(
        "--observer-source",
        choices=("state", "camera"),
        default="state",
        help="what the observer sees: the simulator's state keys, or a rendered camera's frames (docs/camera.md)",
    )
    add_camera_arguments(p, "camera-")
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
    p.add_argument(
        "--team",
        default=DEFAULT_TEAM_TEXT,
        metavar="ROLES",
        help="the robots' roles in lane order from the top lane down, e.g. expert,learner,learner or "
        "expert,learner,expert (protocols.team; docs/teams.md); default %(default)s, today's run",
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


def _camera_options(args: argparse.Namespace) -> str:
    """The camera's options as JSON for the run's manifest ('' without --observer-source camera);
    a bad one is one UsageError naming the run's option."""
    try:
        camera = spec_to_json(spec_from_args(args, "camera-", seed=args.seed))
    except CameraError as e:  # its message names the camera's own option: say the run's
        raise UsageError(str(e).replace("--", "--camera-", 1)) from None
    return camera if args.observer_source == "camera" else ""


# Every numeric option's range, checked before anything starts (exit 2, one line naming the option and its
# range). Durations are at most a day: finite is not enough (a wait of 1e308 s overflows time_t).
DAY = 86400.0
INT_RANGES: dict[str, tuple[int, int]] = {
    "trials": (1, 100_000),
    "n_debris": (1, MAX_DEBRIS),  # what the simulator accepts (the table's slots)
    "episodes": (100, 10_000_000),  # L∞ is measured every 100 episodes
    "workers": (1, 64),
}
FLOAT_RANGES: dict[str, tuple[float, float]] = {  # open below (> lo), closed above (<= hi)
    "control_dt": (0.0, 10.0),
    "physics_dt": (0.0, 10.0),
    "expert_limit": (0.0, DAY),
    "team_limit": (0.0, DAY),
    "wall_limit": (0.0, DAY),
    "idle_end": (IDLE_AFTER, DAY),  # must exceed the observer's idle time
}


def _opt(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def check_options(args: argparse.Namespace) -> tuple[float, ...]:
    """Every option of ``apprentice run`` in its range, or a UsageError naming it and the range (before
    any service starts: a service's own check would cost a launch and hide the reason in its log).
    Returns the expert's weights."""
    _realtime(args)
    for dest, (lo, hi) in INT_RANGES.items():
        if not lo <= getattr(args, dest) <= hi:
            raise UsageError(f"{_opt(dest)} must be in {lo}..{hi}, got {getattr(args, dest)}")
    for dest, (flo, fhi) in FLOAT_RANGES.items():
        v = getattr(args, dest)
        if not (math.isfinite(v) and flo < v <= fhi):
            why = " (it must exceed the observer's idle time)" if dest == "idle_end" else ""
            raise UsageError(f"{_opt(dest)} must be > {flo:g} and <= {fhi:g}{why}, got {v:g}")
    if not 0 <= args.seed <= SEED_MAX - (args.trials - 1):
        raise UsageError(f"--seed must be in 0..{SEED_MAX - (args.trials - 1)} (seed + trials - 1 <= 2**63 - 1)")
    try:
        substeps(args.control_dt, args.physics_dt)
    except ValueError as e:
        raise UsageError(f"--control-dt/--physics-dt: {e}") from None
    if args.stacks != REMOTE and not 1 <= args.stacks <= 8:
        raise UsageError("--stacks must be in 1..8")
    if args.view and args.stacks != REMOTE and args.view_port + args.stacks - 1 > 65535:
        raise UsageError(f"--view-port: stack {args.stacks - 1} would use port {args.view_port + args.stacks - 1}")
    given = args.expert_weights or []
    if isinstance(given, str):  # set programmatically as one string
        given = args.expert_weights = [given]
    try:
        return parse_weights(given[0], what="--expert-weights") if given and "=" not in given[0] else TRUE_WEIGHTS
    except ValueError as e:
        raise UsageError(str(e)) from None


REALTIME_MARGIN_S = 120.0
"""--realtime: the wall-s limit's default beyond the larger sim-s limit (start-up, a late tick)."""


def _realtime(args: argparse.Namespace) -> None:
    """--realtime is one run watched at 1x: not with --stacks (several sims at once cannot all be
    followed, and stacks are for throughput); the wall limit follows the sim limits unless given."""
    if args.realtime and args.stacks != 1:
        raise UsageError(f"--realtime paces one run to be watched: give --stacks 1, not {args.stacks}")
    if args.wall_limit is None:
        paced = min(max(args.expert_limit, args.team_limit) + REALTIME_MARGIN_S, DAY)
        args.wall_limit = paced if args.realtime else 600.0


def check_out(out: Path) -> None:
    """``--out`` is a directory this process can write (made here if need be), not under /proc or /sys."""
    resolved = out.resolve()
    if resolved.parts[1:2] in (("proc",), ("sys",), ("dev",)):
        raise UsageError(f"--out {out}: under /{resolved.parts[1]}, a kernel file system, not a place for outputs")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-"):
            pass
    except OSError as e:
        raise UsageError(f"--out {out}: not writable ({e.strerror or e})") from None


def _team(args: argparse.Namespace) -> TeamSpec:
    """--team: a valid team (one line and exit 2 for a bad one)."""
    try:
        team = parse_team(args.team)
    except TeamError as e:
        raise UsageError(f"--team: {e}") from None
    if args.sampler != "abstract" and team != DEFAULT_TEAM:
        raise UsageError("--team: a team's pairs are sampled in the abstract model only; leave out --sampler physics")
    return team


def run(args: argparse.Namespace) -> int:
    _survival_args(args)
    expert_weights_ = check_options(args)
    camera = _camera_options(args)
    team = _team(args)
    try:  # each expert's weights: one set for all, one per expert, or NAME=W (protocols.team.expert_weights)
        by = expert_weights(team, args.expert_weights, TRUE_WEIGHTS)
    except TeamError as e:
        raise UsageError(str(e)) from None
    expert_weights_ = by[team.names[team.experts[0]]] if team.experts else expert_weights_
    if not args.print_manifest:
        check_out(args.out)
    settings = settings_from_args(args)
    hub = run_hub(args.hub, settings)
    cfg = RunConfig(
        team_spec=team,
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
        realtime=args.realtime,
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
        expert_weights=expert_weights_,
        expert_weights_by=() if len(set(by.values())) <= 1 else tuple(by.items()),
        observer_source=args.observer_source,
        camera=camera,
        resume=args.resume is not None,
        restarts=args.restarts,
    )
    check_resume(cfg.out, cfg)  # a resume of another run: one line, exit 2, before anything is launched
    if args.print_manifest:
        return print_manifest(cfg, args.print_manifest)
    if args.insecure or not own_router_applies(cfg, settings):
        return run_and_report(cfg, as_json=args.json)
    return run_with_own_router(cfg, as_json=args.json)


def print_manifest(cfg: RunConfig, here: str) -> int:
    """``--print-manifest HOST``: the run's manifest for HOST's launcher."""
    hosts = cfg.hosts
    if here == "stack":  # a whole stack on its own launcher: every service there
        hosts = {name: "stack" for name in build_manifest(replace(cfg, hosts={}))["services"]}
    print(manifest_toml(place(build_manifest(replace(cfg, hosts={})), hosts, here=here)), end="")
    return 0


def own_router_applies(cfg: RunConfig, settings: Settings) -> bool:
    """Whether the run starts its own router (services/run/orchestrator/own_router.py): a run on this
    machine alone on a peer deploy; a deploy of its own (a client of some router, per-role
    credentials), other hosts or remote stacks bring their own security."""
    return (
        cfg.hub is not None
        and settings.mode != "client"
        and settings.roles is None
        and not cfg.hosts
        and not (cfg.remote_stacks)
    )


def run_with_own_router(cfg: RunConfig, *, as_json: bool) -> int:
    """:func:`run_and_report` with every session a client of the run's own router on the hub's endpoint,
    each on its role's credentials made for this run, under the ACL generated from the key table."""
    assert cfg.hub is not None
    namespaces = [stack_config(cfg, k).settings.namespace for k in range(cfg.stacks)]
    try:
        robots = ROBOTS if cfg.is_default_team else cfg.team_spec.names
        with own_router(cfg.out, namespaces, cfg.hub, robots=robots) as secure:
            operator = cfg.out / "secure" / "credentials" / "operator.toml"
            print(  # the router refuses a stranger: the tools take the operator's credential (protocols.live_runs)
                "apprentice run: tools beside this run join it by themselves (apprentice topic echo sim/clock, "
                f"node list; with several runs: --run {cfg.out}); its operator credential: {operator}",
                file=sys.stderr,
            )
            settings = replace(secure, namespace=cfg.settings.namespace)
            return run_and_report(replace(cfg, hub=None, settings=settings), as_json=as_json)
    except RouterFailed as e:
        return exit_status("apprentice run", e)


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
    if cfg.view:  # where to point Foxglove, before the run starts (apprentice view listens on 127.0.0.1)
        to = sys.stderr if as_json else sys.stdout  # --json keeps stdout one JSON object
        for k in range(cfg.stacks):
            url = f"ws://127.0.0.1:{cfg.view_port + k}"
            print(f"live view: {url} (Foxglove: Open connection, Foxglove WebSocket)", file=to)
        to.flush()
    try:
        metrics = run_experiment(cfg)
    except RunAborted as e:
        where = f" in trial {e.trial}" if e.trial is not None else ""
        what = f"{e}{where}" if e.signalled else f"failed{where}: {e}"  # "interrupted (SIGINT) in trial 1"
        print(f"apprentice run: {what}; metrics.json of the finished trials in {cfg.out}/", file=sys.stderr)
        last = last_error(cfg.out / cfg.logs / f"{e.failed_service}.log") if e.failed_service else ""
        if last:
            print(f"apprentice run: {e.failed_service}'s last error: {last}", file=sys.stderr)
        return e.exit_code
    except ExperimentError as e:
        return exit_status("apprentice run", e)
    if as_json:
        print(json.dumps(metrics))
    else:
        summarise(metrics, cfg.out)
    return outcome_status(metrics)


def last_error(log: Path) -> str:
    """The last ERROR line of a service's log ('' if none): why it failed, e.g. the sim's conflict of two
    sessions claiming one robot (sim_host.binding), which names both."""
    try:
        lines = log.read_text(errors="replace").splitlines()[-200:]
    except OSError:
        return ""
    errors = [ln for ln in lines if " ERROR " in ln]
    return errors[-1].split(" ERROR ", 1)[1].strip()[:500] if errors else ""


def outcome_status(metrics: dict[str, Any]) -> int:
    """The exit status of a run whose trials all ran: 1 when a phase did not complete (e.g. the sim was
    paused until the wall-time limit), 3 when the sim refused foreign commands or control requests, a
    consumer refused a message not from its owner's session, or the run's router denied one (none was
    applied, but someone tried), else 0; one line on stderr says why."""
    if metrics.get("incomplete_phases"):
        print(f"apprentice run: failed: {'; '.join(metrics['incomplete_phases'])}", file=sys.stderr)
        return 1
    foreign = {r: n for r, n in metrics.get("foreign_commands", {}).items() if n}
    applied = sum(metrics.get("foreign_commands_applied", {}).values())
    control = metrics.get("foreign_control_requests", 0)
    inputs = {k: n for k, n in metrics.get("foreign_inputs", {}).items() if n}
    denied = {k: n for k, n in metrics.get("foreign_denied", {}).items() if n}
    if foreign or control or applied or inputs or denied:
        print(
            f"apprentice run: foreign input: the sim refused {sum(foreign.values())} command(s) not from the "
            f"robot's controller ({', '.join(f'{r}: {n}' for r, n in foreign.items()) or 'none'}) and {control} "
            "sim/control or sim/reset request(s) not from this run; "
            + (
                f"the orchestrator refused {sum(inputs.values())} message(s) not from their owner's session "
                f"({', '.join(f'{k}: {n}' for k, n in sorted(inputs.items()))}); "
                if inputs
                else ""
            )
            + (
                f"the run's router denied {sum(denied.values())} message(s) its ACL does not allow "
                f"({', '.join(f'{k}: {n}' for k, n in sorted(denied.items())[:8])}"
                f"{', ...' if len(denied) > 8 else ''}); "
                if denied
                else ""
            )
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
        raise UsageError(f'{settings.source}: roles (per-role credentials) need a client deploy (mode = "client")')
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
        truth = ", ".join(f"{x:+.2f}" for x in common_scale(metrics["expert_weights"]))
        print(f"  IRL: divergence {_rounded(irl['policy_divergence_pct'], 2)} %, ILE {_rounded(irl['ile'], 3)}")
        for i, w in enumerate(irl.get("weights", [])):
            if w:
                scaled = ", ".join(f"{x:+.2f}" for x in common_scale(w))
                print(f"  learned weights, trial {i}, ÷ their max |w| (the truth's: {truth}): {scaled}")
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


def _rounded(xs: list[Any], digits: int) -> list[Any]:
    """A per-trial list as a reader wants it: 8.33, not 8.333333333333332 (None stays None)."""
    return [round(x, digits) if isinstance(x, float) else x for x in xs]
