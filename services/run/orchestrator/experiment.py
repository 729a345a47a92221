"""The experiment: per trial, the expert alone, IRL, sampling, best response, the team.

:func:`run_experiment` launches the services of the run (sim_host, the two
controllers, the observer, the planner, the recorder, and sandbox workers
for the physics sampler) once, as separate processes under the launcher, and
drives every trial over Zenoh only:

1. reset (seed + trial) with the expert active and the learner parked; the
   expert sorts while the observer watches; the phase ends when every debris
   is accounted for (bin or floor) with table and hands clear (``done``), when
   no robot has moved and no debris has changed for ``idle_end_s`` sim s (``idle``, the sim's
   stop rule, at a tick: stoprules.py: an expert that stops early; the observer, idle after 20 s,
   has ended its trajectory ``idle`` by then), at a hard lock, or at the
   sim-time limit;
2. IRL on the observer's trajectory (and again cut to 5 debris, for table 4.1),
   by the planner, which never knows the expert's weights; the orchestrator
   scores what it learned against them (:meth:`Experiment.score`);
3. Bayes-adaptive sampling with the expert on its IRL-derived policy;
4. reset with both robots; the best response, published for that episode;
5. expert (unchanged, unaware) and learner together, ended as in 1;
6. metrics.

The run is split by concern: :mod:`.config` (what was asked), :mod:`.manifest` (the services),
:mod:`.trial` (driving a trial), :mod:`.scoring` and :mod:`.metrics`; this module launches the stacks,
runs the trials on them and writes the outputs.

It writes ``metrics.json`` (DESIGN.md's fields and more), ``report.md`` with
the figures, and ``recording.mcap`` in the output directory.

Each phase is also measured in the expert's own terms (:func:`expert_terms`): every sort and
floor drop is attributed to the robot that released it and valued by the run's expert weights,
so that an expert that discards a colour, or stops early, is judged by what it wants, not by
``sorted_correct``.

The expert's reward weights (``RunConfig.expert_weights``) are an input of the
run, private to the expert: they reach the expert controller on its command
line and the recorder (which writes them into the recording's ``apprentice.run``
metadata for later evaluation), and no Zenoh key; the observer, the planner and
the learner never see them.
"""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from protocols import messages as m
from protocols.sources import ROUTER, refused_by_services, router_denials
from services.run.files import OutputError, write_atomic
from services.run.launcher import Launcher, LaunchFailed, manifest_from_dict
from services.tools.jsonout import finite

from .config import EXPERT, LEARNER, RunConfig, reset_request, stack_config
from .errors import EXIT_FOREIGN, EXIT_INTERRUPTED, ExperimentError, RunAborted
from .manifest import build_manifest, run_metadata
from .metrics import TrialRecord, metrics_of, trial_summary
from .scoring import expert_terms, score_irl, sort_value, table_4_2
from .survive import (
    Guard,
    Progress,
    Redo,
    TrialAbandoned,
    check_resume,
    clear_recordings,
    clear_run_files,
    leased,
    load_trials,
    mark_cut_short,
    note_redo,
    read_episode,
    read_progress,
    read_redone,
    recording_repairs,
    recover,
    repair_recordings,
    save_trial,
    write_run_file,
)
from .topology import DEFAULT_MANIFEST
from .trial import Experiment, phase_end

log = logging.getLogger("apprentice.run")

__all__ = [  # the run's public names, importable from here as before the split
    "EXIT_FOREIGN",
    "EXIT_INTERRUPTED",
    "EXPERT",
    "LEARNER",
    "Experiment",
    "ExperimentError",
    "RunAborted",
    "RunConfig",
    "RunState",
    "TrialRecord",
    "build_manifest",
    "expert_terms",
    "metrics_of",
    "phase_end",
    "reset_request",
    "run_experiment",
    "run_metadata",
    "run_outcome",
    "score_irl",
    "sort_value",
    "stack_config",
    "table_4_2",
    "trial_summary",
]


@dataclass
class RunState:
    """What the stacks of one run share with the run: the Ctrl-C, their launchers, what the sim said."""

    interrupt: threading.Event = field(default_factory=threading.Event)
    signum: int = signal.SIGINT
    """The signal that set ``interrupt``."""
    ended: threading.Event = field(default_factory=threading.Event)
    """A stack ended on an error: the others stop too (a run's metrics are of one outcome)."""
    launchers: list[Launcher] = field(default_factory=list)
    sim_status: dict[int, m.SimStatus] = field(default_factory=dict)
    """Per stack, the sim's last status (its foreign counters are cumulative)."""
    incomplete: list[str] = field(default_factory=list)
    """Phases that ended at the wall-time limit, not at a stop rule of the simulation: a failure."""
    redone: list[Redo] = field(default_factory=list)
    """Trials abandoned after a service failed, and redone (metrics.json's ``redone``)."""
    progress: Progress | None = None
    """``progress.json`` (the trials under way, the newest episode); None: not kept."""
    cut_short: list[int] = field(default_factory=list)
    """A resumed run: the trials its dead orchestrator cut short (marked abandoned, then redone)."""
    foreign_inputs: dict[int, dict[str, int]] = field(default_factory=dict)
    """Per stack, messages the orchestrator refused per key: not from their owner's session."""
    refused_by: dict[int, dict[str, dict[str, int]]] = field(default_factory=dict)
    """Per stack, what each service reported it refused (``NodeInfo.refused``; the run's router: what its
    ACL denied), by service name, asked at the end of the stack's last trial."""


def _run_stack(
    cfg: RunConfig,
    trials: list[int],
    records: dict[int, TrialRecord],
    bar: Any,
    lock: threading.Lock,
    state: RunState | None = None,
    k: int = 0,
) -> None:
    """Launch one stack and run ``trials`` on it in order.

    A service that fails mid-trial is restarted by the launcher (a steady launch, under the manifest's
    restart policy); the trial is abandoned and, once the stack is whole again, redone from its seed
    (:func:`.survive.recover`). A required service past its restart limit (the launcher stops the rest)
    or a Ctrl-C (``state.interrupt``) raises :class:`RunAborted` from whatever the stack waits for,
    naming the service and the trial. Each finished trial's record is written at once (``--resume``)."""
    state = state or RunState()
    log_dir = cfg.out / cfg.logs
    manifest = manifest_from_dict(build_manifest(cfg), source=str(cfg.manifest or DEFAULT_MANIFEST))
    launcher = Launcher(manifest, leased(cfg.settings), log_dir=log_dir, hub=cfg.hub, skip_remote=bool(cfg.hosts))
    launcher.steady = True
    guard = Guard(launcher)
    exp: Experiment | None = None
    with lock:
        state.launchers.append(launcher)

    check_run = _run_check(state, launcher, log_dir)

    def check() -> None:  # and a new failure of a service abandons the trial
        check_run()
        r = exp.monitor.snapshot() if exp is not None else None
        guard.check(list(r.stalled) if r else None, r.episode if r else -1)

    current: int | None = None
    try:
        launcher.start()
        # a router shared by several runs (a secure deploy's) counts since it started: this run's share
        router_before = router_denials(launcher.node)
        _wait_ready(launcher, check_run, log_dir)
        guard.settle()
        exp = Experiment(cfg, launcher.node, check)
        progress = state.progress
        if progress is not None:
            exp.last_episode = progress.episode
            exp.on_episode = progress.saw_episode
        mark_cut_short(exp, [t for t in state.cut_short if t in trials])
        for t in trials:
            current = t
            if progress is not None:
                progress.start(t)
            rec = _trial_redone(exp, t, guard, lambda: _wait_ready(launcher, check_run, log_dir), state, lock)
            current = None
            save_trial(cfg.out, rec)  # before progress.json forgets the trial: a crash between redoes nothing
            if progress is not None:
                progress.end(t)
            with lock:
                records[t] = rec
                _count(bar, rec, cfg.n_debris)
            check_run()
        launcher.ending()  # the sim's shutdown below, and the ends that follow, are no failures
        state.refused_by[k] = _refusals(launcher.node, router_before)
        try:
            exp.control("status")  # the foreign counters after the last phase
            exp.control("shutdown")
        except ExperimentError:
            pass
    except RunAborted as e:
        e.trial = current
        raise
    finally:
        if exp is not None:
            with lock:
                if exp.sim_status is not None:
                    state.sim_status[k] = exp.sim_status
                state.incomplete.extend(exp.incomplete)
                state.foreign_inputs[k] = exp.monitor.foreign_inputs()
        launcher.stop(timeout=60.0)


def _wait_ready(launcher: Launcher, check: Callable[[], None], log_dir: Path, timeout: float = 180.0) -> None:
    """``launcher.wait_ready`` in slices, so that a Ctrl-C while the services start ends the run too."""
    ready_by = time.monotonic() + timeout
    while True:
        check()
        try:
            launcher.wait_ready(timeout=0.2)
            remote = [s.name for s in launcher.manifest.remote()]  # other hosts' services: their tokens
            if remote:
                launcher.wait_ready(timeout=0.2, names=remote)
            return
        except TimeoutError:
            if time.monotonic() > ready_by:
                raise ExperimentError(f"the services did not start within {timeout:g} s (logs in {log_dir})") from None
        except LaunchFailed as e:
            raise RunAborted(
                f"the services did not start: {e} (logs in {log_dir})", failed_service=launcher.failed_service or None
            ) from None


def _run_check(state: RunState, launcher: Launcher, log_dir: Path) -> Callable[[], None]:
    """What ends a stack's run now: a Ctrl-C, a service past its restart limit, another stack's end."""

    def check_run() -> None:
        if state.interrupt.is_set():
            name = signal.Signals(state.signum).name
            raise RunAborted(f"interrupted ({name})", signum=state.signum)
        if launcher.failure:
            raise RunAborted(f"{launcher.failure} (logs in {log_dir})", failed_service=launcher.failed_service or None)
        if state.ended.is_set():
            raise RunAborted("stopped: another stack of the run failed")

    return check_run


def _count(bar: Any, rec: TrialRecord, n_debris: int) -> None:
    post = {"expert": f"{rec.expert.sorted_correct}/{n_debris}"}
    if rec.team is not None:
        post["team"] = f"{rec.team.sorted_correct}/{n_debris}"
    bar.set_postfix(post, refresh=False)
    bar.update(1)


def _refusals(node: Any, router_before: dict[str, int]) -> dict[str, dict[str, int]]:
    """What each service reports it refused, and what the router denied since the run's start (a
    shared router counts since its own start: ``router_before`` is subtracted)."""
    refused = refused_by_services(node)  # the consumers' and the router's own checks
    if ROUTER not in refused:  # not among the services found in time (a loaded machine): ask it by name
        late = router_denials(node, timeout=10.0)
        if late:
            refused[ROUTER] = late
    if ROUTER in refused:
        since = {w: n - router_before.get(w, 0) for w, n in refused[ROUTER].items()}
        refused[ROUTER] = {w: n for w, n in since.items() if n > 0}
    return refused


def _repairs(cfg: RunConfig) -> list[dict[str, Any]]:
    """Every recording part of the run that a killed recorder left without its MCAP footer, repaired
    now if no restarted recorder did it (every recorder has stopped by the time this runs), and what
    each part's ``apprentice.repair`` record says (metrics.json's ``recording_repairs``)."""
    names = [cfg.recording] if cfg.stacks <= 1 else [stack_config(cfg, k).recording for k in range(cfg.stacks)]
    out: list[dict[str, Any]] = []
    for name in names:
        try:
            repair_recordings(cfg.out, name)
            out.extend(recording_repairs(cfg.out, name))
        except OSError as e:  # a recording that cannot be read is named, and the run's metrics still written
            log.warning("recording %s: could not check its parts for repair: %s", cfg.out / name, e)
    return out


def _trial_redone(
    exp: Experiment, t: int, guard: Guard, wait_whole: Callable[[], None], state: RunState, lock: threading.Lock
) -> TrialRecord:
    """Trial ``t``, redone from its seed as often as a service fails during it (each failure restarts that
    service, up to its restart limit; past it the run ends with :class:`RunAborted`)."""
    while True:
        try:
            return guard.accept(_trial(exp, t))  # a hang in a phase's last ticks, seen only in its result
        except TrialAbandoned as e:
            redo = recover(exp, guard, t, exp.episodes, e, wait_whole, exp.cfg.out)
            with lock:
                state.redone.append(redo)


def _trial(exp: Experiment, t: int) -> TrialRecord:
    """``exp.trial(t)``; an error that a dead service caused (a query or a put on a closed session)
    becomes that service's :class:`RunAborted`."""
    try:
        return exp.trial(t)
    except (RunAborted, TrialAbandoned):
        raise
    except Exception as e:
        exp._settle_check()  # raises RunAborted when a service failed past its limit, TrialAbandoned before
        if isinstance(e, ExperimentError):
            raise
        raise ExperimentError(f"trial {t}: {type(e).__name__}: {e}") from None


def run_experiment(cfg: RunConfig) -> dict[str, Any]:
    """Launch ``cfg.stacks`` stacks, run every trial, write metrics.json and report.md; returns the metrics.

    Trial ``t`` runs on stack ``t % stacks`` (a fixed assignment, so a run is
    repeatable for a given number of stacks); each stack is a complete set of
    services with its own hub and namespace. With ``cfg.remote_stacks`` the trials go to the
    stacks that join through the router instead (:mod:`.remote`).
    """
    if cfg.remote_stacks:
        from .remote import run_remote_experiment

        return run_remote_experiment(cfg)
    from .report import render

    cfg.out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    lock = threading.Lock()
    errors: list[BaseException] = []
    state = RunState()
    records = _begin(cfg, state)
    bar = tqdm(total=cfg.trials, desc="trials", unit="trial", disable=not cfg.progress, file=sys.stderr)
    bar.update(len(records))

    def work(k: int) -> None:
        todo = [t for t in range(k, cfg.trials, cfg.stacks) if t not in records]
        if not todo:
            return
        try:
            _run_stack(stack_config(cfg, k), todo, records, bar, lock, state, k)
        except BaseException as e:  # reported below, after every stack has stopped
            errors.append(e)
            state.ended.set()

    threads = [threading.Thread(target=work, args=(k,), name=f"stack{k}") for k in range(min(cfg.stacks, cfg.trials))]
    with _interruptible(state):
        for th in threads:
            th.start()
        for th in threads:
            while th.is_alive():  # in slices: the main thread must run the SIGINT handler
                th.join(0.2)
    bar.close()
    ordered = [records[t] for t in sorted(records)]
    error = _first_error(errors)
    table42: dict[str, Any] = {}
    try:
        if cfg.team and ordered and error is None:  # seconds of compute: not on the way out of a failure
            table42 = table_4_2(cfg)
    except KeyboardInterrupt:  # the handlers are restored by now: a Ctrl-C here still keeps the trials
        error = RunAborted("interrupted (SIGINT) while computing table 4.2", signum=signal.SIGINT)
    metrics = metrics_of(cfg, ordered, time.monotonic() - t0, table42)
    metrics.update(run_outcome(cfg, state, error))
    metrics["redone"] = [r.as_json() for r in sorted(state.redone, key=lambda r: r.trial)]
    metrics["recording_repairs"] = _repairs(cfg)
    metrics = dict(finite(metrics))
    if ordered or error is not None:
        write_metrics(cfg.out / "metrics.json", metrics, error)
    if error is not None:
        raise error  # metrics.json of the finished trials is written; report.md is for complete runs
    render(metrics, cfg.out)
    return metrics


def _begin(cfg: RunConfig, state: RunState) -> dict[int, TrialRecord]:
    """A fresh run clears what an earlier run left in ``cfg.out`` (its trial records, redo notes and
    recordings) and writes ``run.json``; a resumed one (``cfg.resume``) checks its options against the
    run's, reads back the finished trials and the redo notes, and notes the trials the dead orchestrator
    cut short as redone. Returns the finished trials' records."""
    stacks = min(cfg.stacks, cfg.trials)
    if not cfg.resume:
        clear_run_files(cfg.out)
        for k in range(stacks):
            clear_recordings(cfg.out, stack_config(cfg, k).recording)
        write_run_file(cfg.out, cfg)
        state.progress = Progress(cfg.out)
        return {}
    check_resume(cfg.out, cfg)
    records: dict[int, TrialRecord] = load_trials(cfg.out, TrialRecord, cfg.trials)
    state.redone = read_redone(cfg.out)
    state.cut_short = [t for t in read_progress(cfg.out) if t not in records]
    for t in state.cut_short:
        redo = Redo(t, "orchestrator", "the orchestrator ended mid-trial; redone by apprentice run --resume")
        note_redo(cfg.out, redo)
        state.redone.append(redo)
    state.progress = Progress(cfg.out, read_episode(cfg.out))
    return records


def write_metrics(path: Path, metrics: dict[str, Any], error: BaseException | None) -> None:
    """metrics.json whole or not at all (a temp file, then rename); a full disk is one line naming the
    path. When the run failed already, that failure stays the one reported (the first), this one a line."""
    try:
        write_atomic(path, json.dumps(metrics, indent=1, allow_nan=False))
    except OutputError as e:
        if error is None:
            raise
        print(f"apprentice run: also: {e}", file=sys.stderr)


def _first_error(errors: list[BaseException]) -> BaseException | None:
    """The error a run reports: a failed service before a Ctrl-C before anything else."""
    for want in (lambda e: isinstance(e, RunAborted) and e.failed_service, lambda e: isinstance(e, RunAborted)):
        for e in errors:
            if want(e):
                return e
    return errors[0] if errors else None


def run_outcome(cfg: RunConfig, state: RunState, error: BaseException | None) -> dict[str, Any]:
    """metrics.json's fields on how the run ended: ``interrupted`` (the trial a Ctrl-C or a failure cut
    short, or null), ``failed_service`` (or null), ``failure`` (the message, or null), the phases that did
    not complete, what the sim refused as foreign (summed over stacks) and applied as foreign
    (``foreign_commands_applied``; 0: a robot is bound only to its controller's session), and what the
    orchestrator and every other consumer refused (``foreign_inputs``, per key: clock, world, events,
    skills, state, phases, policies not from their owner's session; ``foreign_inputs_by_service``: the
    other consumers' share, by service) and what the run's router's ACL denied (``foreign_denied``, per
    ``'<subject> <message> (<flow>) <key>'``: a session holding a role's credential that tried what the
    key table does not give that role)."""
    names = (EXPERT, LEARNER) if cfg.is_default_team else cfg.team_spec.names
    foreign: dict[str, int] = dict.fromkeys(names, 0)
    applied: dict[str, int] = dict.fromkeys(names, 0)
    control = 0
    for st in state.sim_status.values():
        for robot, n in st.foreign_commands.items():
            foreign[robot] = foreign.get(robot, 0) + n
        for robot, n in st.foreign_applied.items():
            applied[robot] = applied.get(robot, 0) + n
        control += st.foreign_control_requests
    inputs: dict[str, int] = {}
    for per_key in state.foreign_inputs.values():
        for key, n in per_key.items():
            inputs[key] = inputs.get(key, 0) + n
    by_service: dict[str, dict[str, int]] = {}
    denied: dict[str, int] = {}
    for per_service in state.refused_by.values():
        for service, per_key in per_service.items():
            if service == ROUTER:  # what the ACL denied, per 'subject message flow key'
                for what, n in per_key.items():
                    denied[what] = denied.get(what, 0) + n
                continue
            mine = by_service.setdefault(service, {})
            for key, n in per_key.items():
                mine[key] = mine.get(key, 0) + n
                inputs[key] = inputs.get(key, 0) + n
    aborted = error if isinstance(error, RunAborted) else None
    return {
        "trials_requested": cfg.trials,
        "interrupted": aborted.trial if aborted is not None else None,
        "failed_service": aborted.failed_service if aborted is not None else None,
        "failure": str(error) if error is not None else ("; ".join(state.incomplete) or None),
        "incomplete_phases": list(state.incomplete),
        "foreign_commands": foreign,
        "foreign_commands_applied": applied,
        "foreign_control_requests": control,
        "foreign_inputs": inputs,
        "foreign_inputs_by_service": by_service,
        "foreign_denied": denied,
    }


class _interruptible:
    """SIGINT and SIGTERM set ``state.interrupt`` (the stacks then end within 2 s); a repeated one
    also SIGKILLs every service. Neither raises KeyboardInterrupt, so neither prints a traceback.
    Only in the main thread (signal handlers can be set nowhere else)."""

    def __init__(self, state: RunState) -> None:
        self.state = state
        self.old: dict[int, Any] = {}

    def _handler(self, signum: int, _frame: object) -> None:
        name = signal.Signals(signum).name
        if not self.state.interrupt.is_set():
            self.state.signum = signum
            self.state.interrupt.set()
            print(f"apprentice run: {name}: stopping (metrics.json of the finished trials is kept)", file=sys.stderr)
            return
        print(f"apprentice run: {name} again: killing every service", file=sys.stderr)
        for la in list(self.state.launchers):
            la.kill()

    def __enter__(self) -> _interruptible:
        if threading.current_thread() is threading.main_thread():
            self.old = {s: signal.signal(s, self._handler) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc: object) -> None:
        for s, h in self.old.items():
            signal.signal(s, h)
