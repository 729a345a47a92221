"""The experiment: per trial, the expert alone, IRL, sampling, best response, the team.

:func:`run_experiment` launches the services of the run (sim_host, the two
controllers, the observer, the planner, the recorder, and sandbox workers
for the physics sampler) once, as separate processes under the launcher, and
drives every trial over Zenoh only:

1. reset (seed + trial) with the expert active and the learner parked; the
   expert sorts while the observer watches; the phase ends when every debris
   is accounted for (bin or floor) with table and hands clear (``done``), when
   no robot has started a non-noop skill for ``idle_end_s`` sim s with debris
   left (``idle``: an expert that stops early; the observer, idle after 20 s,
   has ended its trajectory ``idle`` by then), at a hard lock, or at the
   sim-time limit;
2. IRL on the observer's trajectory (and again cut to 5 debris, for table 4.1),
   by the planner, which never knows the expert's weights; the orchestrator
   scores what it learned against them (:meth:`Experiment.score`);
3. Bayes-adaptive sampling with the expert on its IRL-derived policy;
4. reset with both robots; the best response, published for that episode;
5. expert (unchanged, unaware) and learner together, ended as in 1;
6. metrics.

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
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, Protocol, TypeVar

import numpy as np
from tqdm import tqdm

from protocols import messages as m
from protocols.errors import Failure
from protocols.node import Node, QueryFailed
from protocols.session import Settings
from protocols.task import FEATURES, N_STATES, TRUE_WEIGHTS, TaskParams, format_weights
from services.nodes.planner import measures
from services.nodes.planner.bayes import Tie
from services.nodes.planner.mdp import MDP, debris_mdp
from services.run.launcher import Launcher, LaunchFailed, manifest_from_dict
from services.tools.jsonout import finite

from .monitor import PhaseMonitor, PhaseResult, Sort
from .topology import DEFAULT_MANIFEST, place, read_manifest, run_manifest


class _Answer(Protocol):
    """A typed reply: whether the request was served and, if not, why."""

    @property
    def ok(self) -> bool: ...
    @property
    def detail(self) -> str: ...


R = TypeVar("R", bound=_Answer)

log = logging.getLogger("apprentice.run")

EXPERT, LEARNER = "expert", "learner"


class ExperimentError(Failure, RuntimeError):
    """The run cannot go on (a service failed, a query got no answer); the message says which."""


EXIT_FOREIGN = 3
"""``apprentice run``'s status when every trial ran but the sim refused foreign commands or control requests."""
EXIT_INTERRUPTED = 128 + signal.SIGINT
"""``apprentice run``'s status after a Ctrl-C (SIGINT): 128 + the signal's number, as a shell says
(143 after a SIGTERM)."""


class RunAborted(ExperimentError):
    """The run ended before its trials did: a required service failed, or a Ctrl-C.

    ``failed_service`` names the service (None for a Ctrl-C), ``trial`` the trial it cut short
    (None between trials); metrics.json says both (``failed_service``, ``interrupted``)."""

    def __init__(self, message: str, *, failed_service: str | None = None, signum: int = 0) -> None:
        super().__init__(message)
        self.failed_service = failed_service
        self.signalled = bool(signum)
        self.trial: int | None = None
        self.exit_code = 128 + signum if signum else Failure.exit_code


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


def reset_request(p: TaskParams, seed: int, n_debris: int, *, learner_active: bool) -> m.ResetRequest:
    """The sim/reset a trial starts with: both robots at their lanes' start row, the learner parked unless active."""
    robots = (
        m.RobotStart(name=EXPERT, lane=p.expert_lane, row=p.start_row, active=True),
        m.RobotStart(name=LEARNER, lane=p.learner_lane, row=p.start_row, active=learner_active),
    )
    return m.ResetRequest(seed=seed, n_debris=n_debris, robots=robots)


@dataclass(frozen=True)
class RunConfig:
    """What ``apprentice run`` was asked to do."""

    out: Path
    trials: int = 3
    seed: int = 0
    phase: Literal["all", "expert"] = "all"
    sampler: Literal["abstract", "physics"] = "abstract"
    n_debris: int = 12
    episodes: int = 1000
    tie: Tie = "action"
    active: bool = False
    workers: int = 2
    record: bool = True
    view: bool = False
    """Run the live Foxglove view (``apprentice run --view``) as a service of the run."""
    view_port: int = 8765
    expert_limit_s: float = 1200.0
    team_limit_s: float = 900.0
    wall_limit_s: float = 600.0
    settle_s: float = 1.0
    """Sim seconds the clock runs on after the last sort, so that the skill in hand ends (a drop
    reports success 0.3 s after the release) and the skill log and the observer both see it;
    the phase's sim time is still that of the last sort."""
    table42_seeds: int = 5
    hub: str | None = "tcp/127.0.0.1:7447"
    """Where the run's sessions meet (the launcher listens there); None: no hub, every session
    connects as ``settings`` say (a router, e.g. deploy/secure/run.toml)."""
    settings: Settings = field(default_factory=Settings)
    manifest: Path | None = None
    """The run's launch manifest (None: ``deploy/run.toml``)."""
    hosts: dict[str, str] = field(default_factory=dict)
    """Service -> the host that runs it (its own ``apprentice launch``); the rest run here."""
    remote_stacks: bool = False
    """Farm the trials to the stacks that join under ``<ns>/stacks/`` (:mod:`.remote`), launch none."""
    progress: bool = True
    control_dt: float = 0.2
    physics_dt: float = 1.0 / 240.0
    stacks: int = 1
    observer: bool = True
    recording: str = "recording.mcap"
    logs: str = "logs"
    phase_bars: bool = True
    expert_weights: tuple[float, ...] = TRUE_WEIGHTS
    """The expert's reward weights over protocols.task.FEATURES (only the expert and the evaluation know them)."""
    idle_end_s: float = 30.0
    """A phase ends ``idle`` when no robot has started a non-noop skill for this many sim s with debris
    left. Must exceed the observer's ``--idle-after`` (20 s), so that the observer ends the expert's
    trajectory ``idle`` (a whole demonstration) before the phase's end would close it as a window."""

    @property
    def team(self) -> bool:
        return self.phase == "all"


def build_manifest(cfg: RunConfig) -> dict[str, Any]:
    """The services of a run, as a launcher manifest dict: ``cfg.manifest`` (``deploy/run.toml``)
    filled in for this run (:mod:`.topology`).

    The expert's weights go to the expert controller (``--weights``) and to the recorder (the
    recording's ``apprentice.run`` metadata), to no other service."""
    p = TaskParams(true_weights=cfg.expert_weights)
    path = cfg.manifest or DEFAULT_MANIFEST
    variables = {
        "recording": str(cfg.out / cfg.recording),
        "run_metadata": run_metadata(cfg),
        "robots": f"{EXPERT}:{p.expert_lane},{LEARNER}:{p.learner_lane}",
        "seed": str(cfg.seed),
        "n_debris": str(cfg.n_debris),
        "control_dt": repr(cfg.control_dt),
        "physics_dt": repr(cfg.physics_dt),
        "expert_weights": format_weights(cfg.expert_weights),
        "learner_behaviour": "learner" if cfg.team else "idle",
        "sampler": cfg.sampler,
        "episodes": str(cfg.episodes),
        "tie": cfg.tie,
        "active": "--active" if cfg.active else "",
        "view_port": str(cfg.view_port),
    }
    conditions = {
        "record": cfg.record,
        "observer": cfg.observer or cfg.team,
        "team": cfg.team,
        "physics": cfg.sampler == "physics",
        "view": cfg.view,
    }
    filled = run_manifest(read_manifest(path), variables, conditions, {"workers": cfg.workers}, source=str(path))
    return place(filled, cfg.hosts) if cfg.hosts else filled


def run_metadata(cfg: RunConfig) -> str:
    """The recording's ``apprentice.run`` metadata record, as the recorder's ``--metadata`` JSON."""
    return json.dumps(
        {
            "expert_weights": list(cfg.expert_weights),
            "features": list(FEATURES),
            "seed": cfg.seed,
            "trials": cfg.trials,
            "n_debris": cfg.n_debris,
            "phase": cfg.phase,
            "namespace": cfg.settings.namespace,
        }
    )


@dataclass
class TrialRecord:
    """Everything measured in one trial."""

    trial: int
    seed: int
    expert: PhaseResult
    irl: dict[str, Any] = field(default_factory=dict)
    irl5: dict[str, Any] = field(default_factory=dict)
    sampling: m.SampleReply | None = None
    best_response: m.BestResponseReply | None = None
    team: PhaseResult | None = None
    wall_s: float = 0.0
    observer_match_pct: float = float("nan")
    """How many of the expert's succeeded skills (its own log) the observer inferred, in order (%)."""
    expert_weights: tuple[float, ...] = TRUE_WEIGHTS
    """The run's expert weights, which the trial's phases are valued by (the evaluation)."""


class Experiment:
    """Drives the trials of a run through a launched stack."""

    def __init__(self, cfg: RunConfig, node: Node, check: Callable[[], None] | None = None) -> None:
        self.cfg = cfg
        self.node = node
        self.check = check or (lambda: None)
        """Raises :class:`RunAborted` when the run must end now (a service failed, a Ctrl-C); every wait
        calls it at least every 0.2 s, so that a run ends within 2 s of either."""
        self.sim_status: m.SimStatus | None = None
        """The sim's answer to the last sim/control request (its foreign counters)."""
        self.incomplete: list[str] = []
        self.keys = node.keys
        self.monitor = PhaseMonitor(node, (EXPERT, LEARNER))
        self.pub_phase = node.publisher(self.keys.run_phase)
        self.pub_result = node.publisher(self.keys.run_result)
        self.params = TaskParams(true_weights=cfg.expert_weights)
        self._truth: tuple[MDP, measures.Truth] | None = None

    # ------------------------------------------------------------ zenoh helpers

    def _query(self, key: str, req: Any, reply_cls: type, *, timeout: float = 60.0) -> Any:
        """``node.query_one`` in a helper thread, while this one calls :attr:`check`: a query to a
        service that died, or one in flight at a Ctrl-C, must not hold the run for its timeout."""
        box: dict[str, Any] = {}
        done = threading.Event()

        def ask() -> None:
            try:
                box["reply"] = self.node.query_one(key, req, reply_cls, timeout=timeout)
            except BaseException as e:  # handed to the caller's thread
                box["error"] = e
            finally:
                done.set()

        threading.Thread(target=ask, name="query", daemon=True).start()
        while not done.wait(0.1):
            self.check()
        if "error" in box:
            self._settle_check()  # a failed query is often a dead service: name it, not the query
            e = box["error"]
            if isinstance(e, QueryFailed):
                raise ExperimentError(str(e)) from None
            raise ExperimentError(f"query {key}: {type(e).__name__}: {e}") from None
        return box["reply"]

    def _settle_check(self, s: float = 0.5) -> None:
        """:attr:`check` for ``s`` wall s: the launcher hears of a child's exit a moment after its peers."""
        deadline = time.monotonic() + s
        while time.monotonic() < deadline:
            self.check()
            time.sleep(0.05)

    def _wait(self, predicate: Callable[[PhaseResult], bool], timeout: float) -> bool:
        """``monitor.wait`` in 0.2 s slices with :attr:`check` between them."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if self.monitor.wait(predicate, timeout=max(0.0, min(0.2, left))):
                return True
            self.check()
            if left <= 0:
                return False

    def control(self, command: str, **rules: float) -> m.SimStatus:
        req = m.ControlRequest(command=command, **rules)  # start: the sim's stop rules (until, settle)
        rep: m.SimStatus = self._query(self.keys.control, req, m.SimStatus, timeout=10.0)
        self.sim_status = rep
        if not rep.ok:
            raise ExperimentError(f"{self.keys.control} {command}: {rep.detail}")
        return rep

    def reset(self, seed: int, *, learner_active: bool) -> int:
        req = reset_request(self.params, seed, self.cfg.n_debris, learner_active=learner_active)
        rep: m.ResetReply = self._query(self.keys.reset, req, m.ResetReply, timeout=30.0)
        if not rep.ok:
            raise ExperimentError(f"{self.keys.reset}: {rep.detail}")
        return rep.episode

    def planner(self, command: str, reply_cls: type[R], **kw: int) -> R:
        """The planner's typed answer to ``command``; a refusal (``ok`` false) is an ExperimentError."""
        rep: R = self._query(
            self.keys.planner_request, m.PlannerRequest(command=command, **kw), reply_cls, timeout=600.0
        )
        if not rep.ok:
            raise ExperimentError(f"planner {command}: {rep.detail}")
        return rep

    def irl(self, max_debris: int = 0) -> m.IrlReply:
        """The planner's IRL on the latest trajectory (cut to ``max_debris`` sorts if > 0), unscored."""
        rep: m.IrlReply = self._query(
            self.keys.planner_request,
            m.PlannerRequest(command="irl", max_debris=max_debris),
            m.IrlReply,
            timeout=600.0,
        )
        if not rep.ok:
            raise ExperimentError(f"planner irl: {rep.detail}")
        return rep

    def score(self, rep: m.IrlReply) -> dict[str, Any]:
        """What the planner learned, scored against the run's expert weights (the evaluation)."""
        if self._truth is None:
            mdp = debris_mdp(self.params, lane=self.params.expert_lane)
            self._truth = (mdp, measures.truth(mdp))
        mdp, tr = self._truth
        return score_irl(mdp, tr, rep)

    def phase(self, trial: int, phase: str, status: str, episode: int = 0, detail: str = "") -> None:
        self.pub_phase.put(m.RunPhase(trial=trial, phase=phase, status=status, episode=episode, detail=detail))

    # ------------------------------------------------------------ phases

    def run_phase(self, trial: int, name: str, episode: int, limit_s: float) -> PhaseResult:
        """Run the clock until every debris is accounted for, the robots idle with debris left, a
        hard lock, or the limits; ``ended`` says which."""
        n = self.cfg.n_debris
        self.monitor.begin(episode)
        self.phase(trial, name, "started", episode)
        bar = tqdm(
            total=n,
            desc=f"  trial {trial} {name}",
            unit="debris",
            leave=False,
            disable=not (self.cfg.progress and self.cfg.phase_bars),
            file=sys.stderr,
        )
        self.control("start", until=limit_s, settle=self.cfg.settle_s)  # the phase ends at a tick, not a wall time
        deadline = time.monotonic() + self.cfg.wall_limit_s
        last = 0

        idle_s = self.cfg.idle_end_s
        why = [""]

        def done(r: PhaseResult) -> bool:  # under the monitor's lock: why it ended is what held then
            why[0] = phase_end(r, n, idle_s, limit_s)
            return bool(why[0])

        while True:
            finished = self._wait(done, timeout=0.5)
            r = self.monitor.snapshot()
            if r.accounted > last:
                bar.update(r.accounted - last)
                last = r.accounted
            bar.set_postfix(sim_s=f"{r.clock_s:.0f}", rtf=f"{r.rtf:.1f}", refresh=False)
            if finished:
                break
            if time.monotonic() > deadline:
                r.timed_out = True
                log.warning("trial %d %s: wall-time limit %.0f s reached", trial, name, self.cfg.wall_limit_s)
                st = self.control("status")
                self.incomplete.append(
                    f"trial {trial} {name}: did not complete: wall-time limit {self.cfg.wall_limit_s:g} s reached at "
                    f"sim time {st.sim_time:.1f} s"
                    + ("" if st.running else " with the sim paused (a sim/control pause this run did not send?)")
                )
                break
        ended = why[0] if finished else "limit"
        if ended == "done" and self.cfg.settle_s > 0:
            settle_until = r.last_accounted_s + self.cfg.settle_s
            self._wait(lambda x: x.clock_s >= settle_until or x.hard_lock, timeout=10.0)
        self.control("pause")
        bar.close()
        r = self.monitor.snapshot()
        r.ended = "hard_lock" if r.hard_lock else ended
        if r.ended == "idle":  # when the robots last worked: the idle wait itself is no part of it
            r.sim_time_s = max(r.last_accounted_s, r.last_active_s)
        else:
            r.sim_time_s = r.last_accounted_s if r.accounted >= n else r.clock_s
        if r.clock_s >= limit_s:
            r.timed_out = True
        self.phase(trial, name, "done", episode)
        return r

    def observer_match(self, expert: PhaseResult, timeout: float = 10.0) -> float:
        """% of the expert's skill log (succeeded actions) that the observer's trajectory names, step by step.

        Both without noops: the controller logs a noop skill every 0.5 s of waiting, the observer a
        noop step per stretch of standing still, so noops would count waiting time, not actions.
        The observer never reads the skill key; the orchestrator does, only to measure it.
        """
        log = [a for a in expert.succeeded_actions.get(EXPERT, []) if a != "noop"]
        if not log:
            return float("nan")
        deadline = time.monotonic() + timeout
        while True:
            try:
                traj: m.Trajectory = self._query(self.keys.trajectory(EXPERT), None, m.Trajectory, timeout=5.0)
            except RunAborted:
                raise
            except ExperimentError:
                return float("nan")
            if (traj.complete and traj.episode == expert.episode) or time.monotonic() > deadline:
                break
            self.check()
            time.sleep(0.1)
        inferred = [st.action for st in traj.steps if st.action != "noop"]
        same = sum(a == b for a, b in zip(inferred, log, strict=False))
        return 100.0 * same / max(len(log), len(inferred))

    def wait_trajectory(self, episode: int, timeout: float = 30.0) -> None:
        """Until the planner has the expert phase's own trajectory (IRL learns from the newest it has:
        an earlier phase's must not stand in for it)."""
        deadline = time.monotonic() + timeout
        while True:
            st = self.planner("status", m.PlannerStatus)
            if episode in st.trajectories:
                return
            if time.monotonic() > deadline:
                raise ExperimentError(f"the trajectory of episode {episode} did not reach the planner in {timeout:g} s")
            time.sleep(0.1)

    def trial(self, trial: int) -> TrialRecord:
        t0 = time.monotonic()
        seed = self.cfg.seed + trial
        ep = self.reset(seed, learner_active=False)
        expert = self.run_phase(trial, "expert", ep, self.cfg.expert_limit_s)
        rec = TrialRecord(trial, seed, expert, expert_weights=self.cfg.expert_weights)
        if self.cfg.observer or self.cfg.team:
            rec.observer_match_pct = self.observer_match(expert)
        if self.cfg.team:
            self.phase(trial, "irl", "started")
            self.wait_trajectory(expert.episode)
            rec.irl = self.score(self.irl())  # the estimate the learner uses
            rec.irl5 = self.score(self.irl(max_debris=5))  # measured only: the planner keeps the full one
            self.phase(trial, "irl", "done")
            self.phase(trial, "sampling", "started")
            rec.sampling = self.planner("sample", m.SampleReply, seed=seed)
            self.phase(trial, "sampling", "done")
            ep_team = self.reset(seed, learner_active=True)
            self.phase(trial, "best_response", "started", ep_team)
            rec.best_response = self.planner("best_response", m.BestResponseReply, episode=ep_team)
            self.phase(trial, "best_response", "done", ep_team)
            rec.team = self.run_phase(trial, "team", ep_team, self.cfg.team_limit_s)
        rec.wall_s = time.monotonic() - t0
        self.pub_result.put(m.TrialResult(trial=trial, metrics=trial_summary(rec)))
        return rec


def phase_end(r: PhaseResult, n_debris: int, idle_s: float, limit_s: float) -> str:
    """Whether a phase ends now, and why (:data:`services.run.orchestrator.monitor.ENDS`); ``""`` while
    it goes on."""
    if r.hard_lock:
        return "hard_lock"
    if r.all_done(n_debris):
        return "done"
    if r.idle_for(idle_s, n_debris):
        return "idle"
    if r.clock_s >= limit_s:
        return "limit"
    return ""


SORT_FEATURE = {
    ("red", "red"): "red_in_red",
    ("green", "green"): "green_in_green",
    ("red", "green"): "red_in_green",
    ("green", "red"): "green_in_red",
}
"""(debris colour, bin) -> the feature a drop there fires (protocols.task.FEATURES)."""


def sort_value(sort: Sort, weights: tuple[float, ...]) -> float:
    """What ``sort`` is worth to an expert of ``weights``: the weight of the feature it fires; a
    drop on the floor (a discard) fires none and is worth 0."""
    feature = SORT_FEATURE.get((sort.colour, sort.where))
    return float(weights[FEATURES.index(feature)]) if feature is not None else 0.0


def expert_terms(r: PhaseResult, weights: tuple[float, ...]) -> dict[str, Any]:
    """A phase measured by the expert's own reward ``weights``: sorts it values (> 0) and penalises
    (< 0), in total and by the learner, floor drops by the learner, and its undiscounted return,
    Σ sort values + action_penalty × the non-noop skills the expert ran (the learner's actions
    cost the expert nothing; whoever sorted, the debris is sorted). For DESIGN.md's default weights
    ``valued_sorts`` is ``sorted_correct`` and ``penalised_sorts`` ``sorted_wrong``."""
    values = [sort_value(s, weights) for s in r.sorts]
    by_learner = [(s, v) for s, v in zip(r.sorts, values, strict=True) if s.robot == LEARNER]
    penalty = float(weights[FEATURES.index("action_penalty")])
    expert_actions = r.actions.get(EXPERT, 0)
    return {
        "return": sum(values) + penalty * expert_actions,
        "sort_value": sum(values),
        "valued_sorts": sum(1 for v in values if v > 0),
        "penalised_sorts": sum(1 for v in values if v < 0),
        "neutral_sorts": sum(1 for v in values if v == 0),
        "valued_by_learner": sum(1 for _, v in by_learner if v > 0),
        "penalised_by_learner": sum(1 for _, v in by_learner if v < 0),
        "floor_by_learner": sum(1 for s, _ in by_learner if s.where == "floor"),
        "sorts_by_learner": len(by_learner),
        "expert_actions": expert_actions,
        "learner_actions": r.actions.get(LEARNER, 0),
    }


def score_irl(mdp: MDP, tr: measures.Truth, rep: m.IrlReply) -> dict[str, Any]:
    """An unscored :class:`protocols.messages.IrlReply` measured on ``mdp`` against its truth ``tr``
    (:func:`services.nodes.planner.measures.truth`): the figures of
    :meth:`services.nodes.planner.pipeline.RewardReport.figures`, and what the reply says besides."""
    policy = np.frombuffer(rep.policy, dtype=np.uint8).astype(np.int64)
    if policy.shape != (N_STATES,):
        raise ExperimentError(f"planner irl: a policy of {policy.size} states, expected {N_STATES}")
    ile, per_state = measures.ile(mdp, tr, policy)
    div = measures.policy_divergence(tr, policy, rep.visited)
    return {
        "episode": rep.episode,
        "weights": list(rep.weights),
        "ile": ile,
        "ile_per_state_mean": float(np.mean(per_state)),
        "policy_divergence_pct": div.pct,
        "policy_divergence_visited_pct": div.visited_pct,
        "strict_divergence_pct": div.strict_pct,
        "wall_s": rep.wall_s,
        "iterations": float(rep.iterations),
        "converged": rep.converged,
        "n_steps": float(rep.n_steps),
        "n_truncated": rep.n_truncated,
        "n_visited": div.n_visited,
    }


def trial_summary(rec: TrialRecord) -> dict[str, float]:
    w = rec.expert_weights
    out = {
        "expert_sorted_correct": float(rec.expert.sorted_correct),
        "expert_return": expert_terms(rec.expert, w)["return"],
        "expert_sim_time_s": rec.expert.sim_time_s,
        "expert_rtf": rec.expert.rtf,
        "wall_s": rec.wall_s,
    }
    for k in ("policy_divergence_pct", "ile", "wall_s"):
        v = rec.irl.get(k)
        if isinstance(v, (int, float)):
            out[f"irl_{k}"] = float(v)
    if rec.team is not None:
        out.update(
            team_sorted_correct=float(rec.team.sorted_correct),
            team_sim_time_s=rec.team.sim_time_s,
            team_collisions=float(rec.team.contacts),
            team_rtf=rec.team.rtf,
            team_return=expert_terms(rec.team, w)["return"],
            team_penalised_by_learner=float(expert_terms(rec.team, w)["penalised_by_learner"]),
        )
    return {k: v for k, v in out.items() if math.isfinite(v)}


def _phase_json(results: list[PhaseResult], weights: tuple[float, ...] = TRUE_WEIGHTS) -> dict[str, Any]:
    terms = [expert_terms(r, weights) for r in results]
    return {
        "ended": [r.ended for r in results],
        "ended_at_s": [r.clock_s for r in results],
        **{k: [t[k] for t in terms] for k in expert_terms(PhaseResult(0), weights)},
        "sorts": [[s._asdict() for s in r.sorts] for r in results],
        "sorted_correct": [r.sorted_correct for r in results],
        "sorted_wrong": [r.sorted_wrong for r in results],
        "on_floor": [r.on_floor for r in results],
        "sim_time_s": [r.sim_time_s for r in results],
        "sim_time_at_sort_s": [r.sim_time_at_sort_s for r in results],
        "sorted_order": [r.sorted_order for r in results],
        "rtf": [r.rtf for r in results],
        "wall_s": [r.wall_s for r in results],
        "failed_skills": [sum(r.failed_skills.values()) for r in results],
        "skills": [sum(r.skills.values()) for r in results],
        "replans": [sum(r.replans.values()) for r in results],
        "contacts": [r.contacts for r in results],
        "timed_out": [r.timed_out for r in results],
    }


def metrics_of(cfg: RunConfig, records: list[TrialRecord], wall_s: float, table42: dict[str, Any]) -> dict[str, Any]:
    """DESIGN.md's 'Machine-readable outputs', plus what else helps."""

    def irl_list(name: str, src: str = "irl") -> list[Any]:
        return [getattr(r, src).get(name) for r in records]

    out: dict[str, Any] = {
        "trials": len(records),
        "seed": cfg.seed,
        "wall_s": wall_s,
        "expert_weights": [float(w) for w in cfg.expert_weights],
        "features": list(FEATURES),
        "n_debris": cfg.n_debris,
        "phase": cfg.phase,
        "stacks": cfg.stacks,
        "control_dt": cfg.control_dt,
        "physics_dt": cfg.physics_dt,
        "seeds": [r.seed for r in records],
        "trial_wall_s": [r.wall_s for r in records],
        "expert": _phase_json([r.expert for r in records], cfg.expert_weights),
        "observer_match_pct": [r.observer_match_pct for r in records],
    }
    if cfg.team:
        teams = [r.team for r in records if r.team is not None]
        out["irl"] = {
            "policy_divergence_pct": irl_list("policy_divergence_pct"),
            "policy_divergence_5_debris_pct": irl_list("policy_divergence_pct", "irl5"),
            "policy_divergence_visited_pct": irl_list("policy_divergence_visited_pct"),
            "strict_divergence_pct": irl_list("strict_divergence_pct"),
            "ile": irl_list("ile"),
            "ile_5_debris": irl_list("ile", "irl5"),
            "ile_per_state": irl_list("ile_per_state_mean"),
            "weights": irl_list("weights"),
            "wall_s": irl_list("wall_s"),
            "n_steps": irl_list("n_steps"),
            "n_truncated": irl_list("n_truncated"),
            "converged": irl_list("converged"),
        }
        out["bayes_adaptive"] = {
            "sampler": cfg.sampler,
            "tie": cfg.tie,
            "per_trial_linf_final": [r.sampling.linf[-1] if r.sampling and r.sampling.linf else None for r in records],
            "per_trial_wall_s": [r.sampling.wall_s if r.sampling else None for r in records],
            **table42,
        }
        team = _phase_json(teams, cfg.expert_weights)
        team["collisions"] = team.pop("contacts")
        team["disasters"] = sum(1 for t in teams if t.hard_lock)
        team["best_response_s"] = [
            r.best_response.build_s + r.best_response.solve_s if r.best_response else 0.0 for r in records
        ]
        out["team"] = team
    return out


def table_4_2(cfg: RunConfig) -> dict[str, Any]:
    """Mean L∞ every 100 episodes over seeds, random vs active, with the abstract sampler.

    Runs in this process (pure functions): it measures the sampling procedure
    itself, with the expert on its optimal policy.
    """
    from services.nodes.planner import bayes, tables
    from services.nodes.planner.mdp import debris_mdp
    from services.nodes.planner.measures import truth

    p = TaskParams(true_weights=cfg.expert_weights)
    space = bayes.InteractionSpace(p)
    pol = truth(debris_mdp(p, lane=p.expert_lane)).policy
    sampler = bayes.AbstractSampler(p)
    true = sampler.true_collision(space)
    seeds = tuple(range(cfg.table42_seeds))
    col = tables.linf_columns(
        "abstract",
        lambda _s: sampler,
        true,
        expert_policy=pol,
        space=space,
        seeds=seeds,
        config=bayes.SamplingConfig(episodes=max(cfg.episodes, 100)),
        ties=(cfg.tie,),
    )[cfg.tie]
    return {
        "episodes": col["episodes"],
        "linf_mean": col["linf_mean"],
        "linf_active_mean": col["linf_active_mean"],
        "table42_seeds": list(seeds),
        "table42_sampler": "abstract",
        "note": f"Counts tied by `{cfg.tie}` (see services/nodes/planner/bayes.py); L∞ over every (s, a) cell of "
        f"S_I × A_I; mean over {len(seeds)} seeds.",
    }


def stack_config(cfg: RunConfig, k: int) -> RunConfig:
    """Stack ``k`` of a run with ``cfg.stacks`` stacks: its own hub port, namespace, recording, logs."""
    if cfg.stacks == 1:
        return cfg
    hub = None
    if cfg.hub is not None:
        host, _, port = cfg.hub.rpartition(":")
        hub = f"{host}:{int(port) + k}"
    return replace(
        cfg,
        hub=hub,
        settings=replace(cfg.settings, namespace=f"{cfg.settings.namespace}/s{k}"),
        recording=f"recording_s{k}.mcap",
        logs=f"logs/s{k}",
        view_port=cfg.view_port + k,  # each stack's live view on a port of its own
        phase_bars=False,
    )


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

    A required service that fails (the launcher stops the rest) or a Ctrl-C (``state.interrupt``)
    raises :class:`RunAborted` from whatever the stack waits for, naming the service and the trial."""
    state = state or RunState()
    log_dir = cfg.out / cfg.logs
    manifest = manifest_from_dict(build_manifest(cfg), source=str(cfg.manifest or DEFAULT_MANIFEST))
    launcher = Launcher(manifest, cfg.settings, log_dir=log_dir, hub=cfg.hub, skip_remote=bool(cfg.hosts))
    with lock:
        state.launchers.append(launcher)

    def check() -> None:
        if state.interrupt.is_set():
            name = signal.Signals(state.signum).name
            raise RunAborted(f"interrupted ({name})", signum=state.signum)
        if launcher.failure:
            raise RunAborted(
                f"{launcher.failure} (logs in {log_dir})", failed_service=launcher.failed_service or None
            )
        if state.ended.is_set():
            raise RunAborted("stopped: another stack of the run failed")

    current: int | None = None
    exp: Experiment | None = None
    try:
        launcher.start()
        _wait_ready(launcher, check, log_dir)
        exp = Experiment(cfg, launcher.node, check)
        for t in trials:
            current = t
            rec = _trial(exp, t)
            current = None
            with lock:
                records[t] = rec
                post = {"expert": f"{rec.expert.sorted_correct}/{cfg.n_debris}"}
                if rec.team is not None:
                    post["team"] = f"{rec.team.sorted_correct}/{cfg.n_debris}"
                bar.set_postfix(post, refresh=False)
                bar.update(1)
            check()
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


def _trial(exp: Experiment, t: int) -> TrialRecord:
    """``exp.trial(t)``; an error that a dead service caused (a query or a put on a closed session)
    becomes that service's :class:`RunAborted`."""
    try:
        return exp.trial(t)
    except RunAborted:
        raise
    except Exception as e:
        exp._settle_check()  # raises RunAborted when a service failed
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
    records: dict[int, TrialRecord] = {}
    lock = threading.Lock()
    errors: list[BaseException] = []
    state = RunState()
    bar = tqdm(total=cfg.trials, desc="trials", unit="trial", disable=not cfg.progress, file=sys.stderr)

    def work(k: int) -> None:
        try:
            _run_stack(stack_config(cfg, k), list(range(k, cfg.trials, cfg.stacks)), records, bar, lock, state, k)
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
    metrics = dict(finite(metrics))
    if ordered or error is not None:
        (cfg.out / "metrics.json").write_text(json.dumps(metrics, indent=1, allow_nan=False))
    if error is not None:
        raise error  # metrics.json of the finished trials is written; report.md is for complete runs
    render(metrics, cfg.out)
    return metrics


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
    not complete, and what the sim refused as foreign (summed over stacks) - and applied as foreign
    (``foreign_commands_applied``: a first commander its robot's NodeInfo later disowned; target 0)."""
    foreign: dict[str, int] = {EXPERT: 0, LEARNER: 0}
    applied: dict[str, int] = {EXPERT: 0, LEARNER: 0}
    control = 0
    for st in state.sim_status.values():
        for robot, n in st.foreign_commands.items():
            foreign[robot] = foreign.get(robot, 0) + n
        for robot, n in st.foreign_applied.items():
            applied[robot] = applied.get(robot, 0) + n
        control += st.foreign_control_requests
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
