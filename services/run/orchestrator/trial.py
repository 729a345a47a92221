"""Driving the trials of a run through a launched stack (:class:`Experiment`), over Zenoh only:
reset, the expert's phase, IRL, sampling, the best response, the team's phase; and when a phase ends
(:func:`phase_end`)."""

from __future__ import annotations

import logging
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any, Protocol, TypeVar

from tqdm import tqdm

from protocols import messages as m
from protocols.auth import Signer
from protocols.node import Node, QueryFailed
from protocols.task import TaskParams
from services.nodes.planner import measures
from services.nodes.planner.mdp import MDP, debris_mdp

from .config import EXPERT, LEARNER, RunConfig, reset_request
from .errors import ExperimentError, RunAborted
from .metrics import TrialRecord, trial_summary
from .monitor import PhaseMonitor, PhaseResult
from .scoring import score_irl
from .stoprules import sim_end, start_rules


class _Answer(Protocol):
    """A typed reply: whether the request was served and, if not, why."""

    @property
    def ok(self) -> bool: ...
    @property
    def detail(self) -> str: ...


R = TypeVar("R", bound=_Answer)

log = logging.getLogger("apprentice.run")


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
        team = cfg.team_spec
        self.monitor = PhaseMonitor(node, (EXPERT, LEARNER) if cfg.is_default_team else team.names)
        self.experts = tuple(team.names[i] for i in team.experts)
        """The team's experts (today: ``expert``); the first is the one the observer's match is measured on."""
        self.signer = Signer(cfg.orchestrator_secret)
        """Signs sim/control and sim/reset with the run's secret (protocols.auth)."""
        self.pub_phase = node.publisher(self.keys.run_phase)
        self.pub_result = node.publisher(self.keys.run_result)
        self.params = TaskParams(true_weights=cfg.expert_weights)
        self._truth: tuple[MDP, measures.Truth] | None = None
        self.last_episode = 0
        """The newest sim episode of this run (a restarted sim is asked to continue after it)."""
        self.episodes: list[tuple[str, int]] = []
        """The phases' episodes of the trial under way: (``expert`` or ``team``, episode)."""
        self.on_episode: Callable[[int], None] = lambda _ep: None
        """Called with every new episode (``progress.json`` keeps the newest)."""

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
        # start: the sim's stop rules (until, settle, idle_end: stoprules.start_rules)
        req = self.signer.sign(
            m.ControlRequest(
                command=command,
                until=rules.get("until", 0.0),
                settle=rules.get("settle", -1.0),
                idle_end=rules.get("idle_end", 0.0),
            )
        )
        rep: m.SimStatus = self._query(self.keys.control, req, m.SimStatus, timeout=10.0)
        self.sim_status = rep
        if not rep.ok:
            raise ExperimentError(f"{self.keys.control} {command}: {rep.detail}")
        return rep

    def reset(self, seed: int, *, learner_active: bool) -> int:
        req = self.signer.sign(
            reset_request(
                self.params,
                seed,
                self.cfg.n_debris,
                learner_active=learner_active,
                team=self.cfg.team_spec,
                first_episode=self.last_episode + 1,
            )
        )
        rep: m.ResetReply = self._query(self.keys.reset, req, m.ResetReply, timeout=30.0)
        if not rep.ok:
            raise ExperimentError(f"{self.keys.reset}: {rep.detail}")
        self.last_episode = max(self.last_episode, rep.episode)
        self.episodes.append(("team" if learner_active else "expert", rep.episode))
        self.on_episode(rep.episode)
        return rep.episode

    def planner(self, command: str, reply_cls: type[R], **kw: Any) -> R:
        """The planner's typed answer to ``command``; a refusal (``ok`` false) is an ExperimentError."""
        rep: R = self._query(
            self.keys.planner_request, m.PlannerRequest(command=command, **kw), reply_cls, timeout=600.0
        )
        if not rep.ok:
            raise ExperimentError(f"planner {command}: {rep.detail}")
        return rep

    def irl(self, episode: int, max_debris: int = 0, target: str = "") -> m.IrlReply:
        """The planner's IRL on ``episode``'s trajectory (cut to ``max_debris`` sorts if > 0), unscored.
        A reply for any other episode (a forged trajectory, a stale one) is refused: ExperimentError.
        ``target``: which expert of a team ('': the planner's first)."""
        rep: m.IrlReply = self._query(
            self.keys.planner_request,
            m.PlannerRequest(command="irl", max_debris=max_debris, episode=episode, target=target),
            m.IrlReply,
            timeout=600.0,
        )
        if not rep.ok:
            raise ExperimentError(f"planner irl: {rep.detail}")
        if rep.episode != episode:
            raise ExperimentError(f"planner irl: answered for episode {rep.episode}, asked for episode {episode}")
        return rep

    def score(self, rep: m.IrlReply, weights: tuple[float, ...] | None = None) -> dict[str, Any]:
        """What the planner learned, scored against the run's expert weights (the evaluation), or
        against ``weights`` (a team's expert with weights of its own)."""
        if weights is not None and tuple(weights) != tuple(self.params.true_weights):
            p = replace(self.params, true_weights=tuple(weights))
            mdp = debris_mdp(p, lane=p.expert_lane)
            return score_irl(mdp, measures.truth(mdp), rep)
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
        # the phase ends at a tick, not a wall time (stoprules.py)
        self.control("start", **start_rules(limit_s, self.cfg.settle_s, self.cfg.idle_end_s))
        deadline = time.monotonic() + self.cfg.wall_limit_s
        last = 0
        seen_clock = -1.0

        idle_s = math.inf  # an idle end is the sim's idle_end rule, at a tick: not read from skill reports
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
            if r.clock_s == seen_clock:  # the clock stood still for a while: did a stop rule pause it?
                end = sim_end(self.control("status"))
                if end:
                    r = self.monitor.snapshot()
                    why[0] = phase_end(r, n, idle_s, limit_s) or end  # (a lock or done seen meanwhile: that)
                    finished = True
                    break
            seen_clock = r.clock_s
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
        first = self.experts[0]
        log = [a for a in expert.succeeded_actions.get(first, []) if a != "noop"]
        if not log:
            return float("nan")
        deadline = time.monotonic() + timeout
        while True:
            try:
                traj: m.Trajectory = self._query(self.keys.trajectory(first), None, m.Trajectory, timeout=5.0)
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
        self.episodes = []
        ep = self.reset(seed, learner_active=False)
        expert = self.run_phase(trial, "expert", ep, self.cfg.expert_limit_s)
        rec = TrialRecord(trial, seed, expert, expert_weights=self.cfg.expert_weights)
        if self.cfg.observer or self.cfg.team:
            rec.observer_match_pct = self.observer_match(expert)
        if self.cfg.team:
            self.phase(trial, "irl", "started")
            self.wait_trajectory(expert.episode)
            rec.irl = self.score(self.irl(expert.episode))  # the estimate the learner uses
            rec.irl5 = self.score(self.irl(expert.episode, max_debris=5))  # measured only; the planner keeps all
            if len(self.experts) > 1:  # a team's planner learns every expert's reward
                rec.irl_by_expert = {
                    e: self.score(self.irl(expert.episode, target=e), self.cfg.weights_of(e)) for e in self.experts
                }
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
