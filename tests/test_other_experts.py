"""The whole pipeline for experts other than DESIGN.md's default (issue 11, part 5).

An expert that stops early ends its phase ``idle`` (no robot started a non-noop skill for
``--idle-end`` sim s with debris left) instead of running to the limit; the observer's match
against the skill log ignores noops on both sides; and every phase is measured in the expert's
own terms: each sort and floor drop, attributed to the robot that released it, valued by the
run's expert weights, and the expert's undiscounted return.

Unit tests on fabricated phases and messages; one integration test runs ``apprentice run`` for
the stopping expert.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from conftest import ROOT, free_port

from protocols import messages as m
from protocols import task
from protocols.keys import Keys
from services import cli
from services.nodes.observer.watch import IDLE_AFTER
from services.nodes.planner import measures
from services.nodes.planner.mdp import debris_mdp, demonstration
from services.run.orchestrator import experiment, report
from services.run.orchestrator.monitor import ENDS, PhaseMonitor, PhaseResult, Sort
from services.tools.jsonout import finite

STOP = (5.0, 5.0, -5.0, -5.0, -0.5)
"""An expert that stops early: one delivery, then idle with debris left."""
STOP_ARG = "5,5,-5,-5,-0.5"
DISCARD = (8.0, 2.0, -9.6, -9.8, -0.41)
"""An expert that discards green at the pickup table and delivers every red."""


def _drops(w: tuple[float, ...], seed: int) -> tuple[str, list[tuple[int, int]]]:
    """How the expert of ``w`` ends a synthetic demonstration, and its drops as (row, hand)."""
    p = dataclasses.replace(task.DEFAULT_PARAMS, true_weights=w)
    steps, end = demonstration(measures.truth(debris_mdp(p)).policy, np.random.default_rng(seed), p)
    drops = [task.state_of(s)[1:3] for s, a in steps if a == task.DROP]
    return end, [(int(r), int(h)) for r, h in drops]


def test_the_two_other_experts_discard_and_stop() -> None:
    p = task.DEFAULT_PARAMS
    for seed in range(4):
        end, drops = _drops(STOP, seed)
        assert end == task.END_IDLE and len(drops) == 1 and drops[0][0] in (p.red_row, p.green_row), drops
        end, drops = _drops(DISCARD, seed)
        assert (p.pickup_row, task.H_GREEN) in drops  # green discarded at the table
        assert drops.count((p.red_row, task.H_RED)) == 6  # every red delivered
        assert all(d in ((p.pickup_row, task.H_GREEN), (p.red_row, task.H_RED)) for d in drops), drops


# ---------------------------------------------------------------- the expert's own terms


def fabricated() -> PhaseResult:
    """A team phase: the expert sorts one right and one wrong, the learner too, and each drops one on the floor."""
    r = PhaseResult(episode=3, sorted_correct=2, sorted_wrong=2, on_floor=2)
    r.sorts = [
        Sort(0, "red", "red", "expert", 10.0),
        Sort(1, "green", "red", "expert", 20.0),
        Sort(2, "green", "green", "learner", 25.0),
        Sort(3, "red", "green", "learner", 30.0),
        Sort(4, "green", "floor", "expert", 35.0),
        Sort(5, "red", "floor", "learner", 40.0),
    ]
    r.actions = {"expert": 20, "learner": 7}
    return r


def test_default_weights_value_what_sorted_correct_counts() -> None:
    r = fabricated()
    t = experiment.expert_terms(r, task.TRUE_WEIGHTS)
    assert t["valued_sorts"] == r.sorted_correct == 2
    assert t["penalised_sorts"] == r.sorted_wrong == 2
    assert t["neutral_sorts"] == r.on_floor == 2
    assert t["penalised_by_learner"] == 1 and t["valued_by_learner"] == 1 and t["floor_by_learner"] == 1
    assert t["sorts_by_learner"] == 3
    # 10 - 10 + 10 - 10 + 0 + 0, and only the expert's 20 actions cost it -0.5 each
    assert t["return"] == pytest.approx(-10.0) and t["expert_actions"] == 20 and t["learner_actions"] == 7


def test_other_weights_value_sorts_by_their_features() -> None:
    r = fabricated()
    w = (6.0, 1.0, -2.0, -3.0, -0.25)
    t = experiment.expert_terms(r, w)
    assert t["sort_value"] == pytest.approx(6.0 - 3.0 + 1.0 - 2.0)
    assert t["return"] == pytest.approx(2.0 - 0.25 * 20)
    assert t["valued_sorts"] == 2 and t["penalised_sorts"] == 2
    # an expert that likes green in the red bin: that sort is valued, the correct ones penalised
    odd = experiment.expert_terms(r, (-1.0, -1.0, 0.0, 4.0, 0.0))
    assert odd["valued_sorts"] == 1 and odd["penalised_sorts"] == 2 and odd["penalised_by_learner"] == 1
    assert experiment.sort_value(Sort(9, "green", "floor", "learner", 1.0), w) == 0.0
    assert experiment.sort_value(Sort(9, "", "floor", "", 1.0), w) == 0.0


def test_metrics_and_report_carry_the_expert_terms(tmp_path: Path) -> None:
    cfg = experiment.RunConfig(out=tmp_path, trials=2, expert_weights=task.TRUE_WEIGHTS)
    alone = PhaseResult(episode=1, sorted_correct=2)
    alone.sorts = [Sort(0, "red", "red", "expert", 10.0), Sort(1, "green", "green", "expert", 30.0)]
    alone.actions = {"expert": 16}
    alone.ended, alone.sim_time_s = "done", 30.0
    team = fabricated()
    team.ended, team.sim_time_s = "idle", 41.0
    good_team = PhaseResult(episode=2, sorted_correct=2)
    good_team.sorts = [Sort(0, "red", "red", "expert", 10.0), Sort(1, "green", "green", "learner", 12.0)]
    good_team.actions = {"expert": 8, "learner": 8}
    good_team.ended, good_team.sim_time_s = "done", 12.0
    records = [
        experiment.TrialRecord(0, 0, alone, team=team),
        experiment.TrialRecord(1, 1, alone, team=good_team),
    ]
    metrics = experiment.metrics_of(cfg, records, 1.0, {})
    exp, tm = metrics["expert"], metrics["team"]
    assert exp["ended"] == ["done", "done"] and tm["ended"] == ["idle", "done"]
    assert exp["return"] == [12.0, 12.0] and tm["return"] == [-10.0, 16.0]
    assert exp["valued_sorts"] == exp["sorted_correct"] and exp["penalised_sorts"] == exp["sorted_wrong"]
    assert tm["valued_sorts"] == tm["sorted_correct"] == [2, 2]
    assert tm["penalised_sorts"] == tm["sorted_wrong"] == [2, 0]
    assert tm["penalised_by_learner"] == [1, 0] and tm["floor_by_learner"] == [1, 0]
    assert tm["sorts"][1] == [
        {"debris": 0, "colour": "red", "where": "red", "robot": "expert", "sim_time": 10.0},
        {"debris": 1, "colour": "green", "where": "green", "robot": "learner", "sim_time": 12.0},
    ]
    json.dumps(finite(metrics), allow_nan=False)  # as run_experiment writes it
    summary = experiment.trial_summary(records[0])
    assert summary["expert_return"] == 12.0 and summary["team_return"] == -10.0
    assert summary["team_penalised_by_learner"] == 1.0

    text = report.render(metrics, tmp_path).read_text()
    assert "## The team by the expert's reward" in text
    assert "| 0 | 12.0 | -10.0 | 30.0 | 41.0 | 2 / 2 | 0 / 2 | 1 | 1 | done / idle |" in text, text
    assert "| 1 | 12.0 | 16.0 | 30.0 | 12.0 | 2 / 2 | 0 / 0 | 0 | 0 | done / done |" in text
    assert "| mean | 12.0 | 3.0 |" in text
    assert "made the outcome worse by the expert's reward in 1 of 2 trial(s)** (trials 0:" in text
    assert "The learner dropped 1 debris on the floor" in text
    metrics["team"]["return"] = [16.0, 16.0]
    metrics["team"]["penalised_by_learner"] = [0, 0]
    assert "did not make the outcome worse" in report.render(metrics, tmp_path).read_text()
    older = {k: v for k, v in metrics.items() if k != "team"}
    assert "by the expert's reward" not in report.render(older, tmp_path).read_text()


# ---------------------------------------------------------------- what the monitor sees


class FakeNode:
    """Enough of protocols.node.Node for the orchestrator's monitor and Experiment: callbacks are
    kept and called by the test; publishers swallow; ``query_one`` answers ``trajectory``."""

    def __init__(self) -> None:
        self.keys = Keys("fake")
        self.callbacks: dict[str, Any] = {}
        self.trajectory: m.Trajectory | None = None
        self.seqs: dict[str, int] = {}

    def subscribe(self, key: str, _cls: type, callback: Any) -> None:
        self.callbacks[key] = callback

    def publisher(self, _key: str) -> Any:
        return type("Pub", (), {"put": lambda self, _msg: None})()

    def query_one(self, _key: str, _req: Any, _cls: type, *, timeout: float = 10.0) -> Any:
        return self.trajectory

    OWNERS = ("sim_host", "expert", "learner")
    """The sessions that answer on their own NodeInfo keys (one name each: two would be a conflict)."""

    def query_keyed(self, wanted: list[str], _cls: type, *, timeout: float = 1.0) -> list[tuple[str, m.NodeInfo]]:
        return [
            (self.keys.node_info(n), m.NodeInfo(name=n, pid=1, host="fake", src=f"fake:{n}"))
            for n in self.OWNERS
            if self.keys.node_info(n) in wanted
        ]

    def send(self, key: str, msg: Any, src: str = "") -> None:
        """``msg`` on ``key`` from its owner's session (the robot's controller for a skill, else the sim),
        or from ``src``."""
        robot = next((r for r in ("expert", "learner") if key == self.keys.robot_skill(r)), "sim_host")
        seq = self.seqs[key] = self.seqs.get(key, -1) + 1  # numbered in order, as each key's one publisher does
        self.callbacks[key](key, SimpleNamespace(src=src or f"fake:{robot}", seq=seq), msg)


def skill(name: str, action: str, status: str, t: float, ep: int = 1) -> m.Skill:
    return m.Skill(tick=int(t / 0.2), sim_time=t, name=name, step=1, action=action, status=status, state=(), episode=ep)


def test_the_monitor_attributes_sorts_and_sees_the_robots_go_idle() -> None:
    node = FakeNode()
    k = node.keys
    mon = PhaseMonitor(node, ("expert", "learner"))  # type: ignore[arg-type]
    mon.begin(1)
    debris = (
        m.DebrisInfo(id=0, colour="red", x=0, y=0, z=0, where="table"),
        m.DebrisInfo(id=1, colour="green", x=0, y=0, z=0, where="table"),
        m.DebrisInfo(id=2, colour="green", x=0, y=0, z=0, where="table"),
    )
    node.send(k.world, m.World(tick=0, sim_time=0.0, debris=debris, episode=1))
    node.send(k.world, m.World(tick=0, sim_time=0.0, debris=debris, episode=7))  # another episode: ignored

    def events(t: float, *evs: m.Event) -> None:
        node.send(k.events, m.Events(tick=int(t / 0.2), sim_time=t, events=evs, episode=1))

    node.send(k.robot_skill("expert"), skill("expert", "goto_red", "started", 1.0))
    r = mon.snapshot()
    assert r.running == {"expert": "goto_red"} and not r.idle_for(5.0, 3)
    events(5.0, m.Event(kind="release", robots=("expert",), debris=0))
    events(5.4, m.Event(kind="sorted", debris=0, bin="red", correct=True))
    node.send(k.robot_skill("expert"), skill("expert", "goto_red", "succeeded", 6.0))
    events(7.0, m.Event(kind="fault", robots=("learner",), debris=1, detail="dropped"), m.Event(kind="floor", debris=1))
    events(8.0, m.Event(kind="release", robots=("learner",), debris=2))
    events(8.2, m.Event(kind="sorted", debris=2, bin="red", correct=False))
    events(9.0, m.Event(kind="floor", debris=5))  # never held, never in the world: nobody's, no colour
    r = mon.snapshot()
    assert r.sorts == [
        Sort(0, "red", "red", "expert", 5.4),
        Sort(1, "green", "floor", "learner", 7.0),
        Sort(2, "green", "red", "learner", 8.2),
        Sort(5, "", "floor", "", 9.0),
    ]
    assert r.sorted_correct == 1 and r.sorted_wrong == 1 and r.on_floor == 2
    assert r.actions == {"expert": 1} and not r.running and r.last_active_s == 6.0

    # noops every 0.5 s keep nobody busy: idle after idle_end_s from the last non-noop end
    for i in range(60):
        node.send(k.robot_skill("expert"), skill("expert", "noop", "started" if i % 2 == 0 else "succeeded", 6 + i / 2))
    node.send(k.clock, m.Clock(tick=180, sim_time=35.9, dt=0.2, episode=1))
    r = mon.snapshot()
    assert r.actions == {"expert": 1} and not r.idle_for(30.0, 3)
    node.send(k.clock, m.Clock(tick=181, sim_time=36.0, dt=0.2, episode=1))
    assert mon.snapshot().idle_for(30.0, 3)
    assert experiment.phase_end(mon.snapshot(), 3, 30.0, 1200.0) == "idle"
    # a failed non-noop action (a precondition) is an action too: the clock of idleness restarts
    node.send(k.robot_skill("learner"), skill("learner", "pickup", "started", 36.0))
    node.send(k.robot_skill("learner"), skill("learner", "pickup", "failed", 36.0))
    r = mon.snapshot()
    assert r.actions == {"expert": 1, "learner": 1} and not r.idle_for(30.0, 3)


def test_the_colour_of_a_sort_the_world_never_named_comes_from_its_bin() -> None:
    node = FakeNode()
    mon = PhaseMonitor(node, ("expert",))  # type: ignore[arg-type]
    mon.begin(2)
    ev = (
        m.Event(kind="sorted", debris=4, bin="green", correct=False),
        m.Event(kind="sorted", debris=6, bin="red", correct=True),
    )
    node.send(node.keys.events, m.Events(tick=1, sim_time=0.2, events=ev, episode=2))
    assert [(s.colour, s.where) for s in mon.snapshot().sorts] == [("red", "green"), ("red", "red")]


def test_phase_end_says_why() -> None:
    assert ENDS == ("done", "idle", "hard_lock", "limit")
    r = PhaseResult(1, sorted_correct=2, on_table=0, held=0, clock_s=40.0, last_active_s=39.0)
    assert experiment.phase_end(r, 2, 30.0, 1200.0) == "done"
    r = PhaseResult(1, sorted_correct=1, on_table=1, held=0, clock_s=70.0, last_active_s=39.0)
    assert experiment.phase_end(r, 2, 30.0, 1200.0) == "idle"
    r.running = {"expert": "goto_pickup"}  # a skill still running is not idleness
    assert experiment.phase_end(r, 2, 30.0, 1200.0) == ""  # the phase goes on
    assert experiment.phase_end(r, 2, 30.0, 70.0) == "limit"
    r.hard_lock = True
    assert experiment.phase_end(r, 2, 30.0, 1200.0) == "hard_lock"
    # the table empty, a debris still in hand, nobody working: idle with debris left
    r = PhaseResult(1, sorted_correct=1, on_table=0, held=1, clock_s=100.0)
    assert not r.all_done(2) and r.idle_for(30.0, 2)


def test_observer_match_ignores_noops_on_both_sides() -> None:
    node = FakeNode()
    exp = experiment.Experiment(experiment.RunConfig(out=Path("unused")), node)  # type: ignore[arg-type]
    r = PhaseResult(episode=4)
    work = ["goto_pickup", "extend", "pickup", "close", "goto_red", "extend", "drop"]
    r.succeeded_actions = {"expert": [*work, *["noop"] * 60]}  # an expert that idles after its work
    steps = [*work[:3], "noop", *work[3:], "noop"]
    node.trajectory = m.Trajectory(
        target="expert",
        steps=tuple(
            m.TrajectoryStep(state=(3, 6, 0, 0, 0), action=a, tick=i, sim_time=float(i)) for i, a in enumerate(steps)
        ),
        complete=True,
        episode=4,
        end=task.END_IDLE,
    )
    assert exp.observer_match(r) == 100.0
    r.succeeded_actions = {"expert": ["noop"] * 10}
    assert np.isnan(exp.observer_match(r))


def test_idle_end_must_exceed_the_observers_idle_time(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["run", "--idle-end", f"{IDLE_AFTER:g}", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--idle-end must be > 20 and <= 86400 (it must exceed the observer's idle time)" in err
    assert "Traceback" not in err
    assert experiment.RunConfig(out=Path("x")).idle_end_s == 30.0 > IDLE_AFTER


# ---------------------------------------------------------------- end to end


@pytest.mark.integration
def test_an_expert_that_stops_early_ends_idle_and_the_learner_penalises_nothing(tmp_path: Path, namespace: str) -> None:
    out = tmp_path / "stop"
    hub = f"tcp/127.0.0.1:{free_port()}"
    limit = 300.0
    argv = [
        *("run", "--hub", hub, "--namespace", namespace, "--no-progress", "--json", "--trials", "1"),
        *("--n-debris", "2", "--episodes", "200", "--expert-limit", str(limit), "--team-limit", str(limit)),
        *("--out", str(out), f"--expert-weights={STOP_ARG}"),
    ]
    r = subprocess.run(
        [sys.executable, "-m", "services.cli", *argv], cwd=ROOT, capture_output=True, text=True, timeout=240
    )
    assert r.returncode == 0, r.stderr[-3000:]
    metrics = json.loads(r.stdout.strip().splitlines()[-1])
    exp, team, irl = metrics["expert"], metrics["team"], metrics["irl"]
    assert metrics["expert_weights"] == list(STOP)
    # one delivery, then idle with a debris left: the phase ends idle, ~idle_end after its work
    assert exp["ended"] == ["idle"] and exp["valued_sorts"] == [1] and exp["penalised_sorts"] == [0]
    assert exp["sim_time_s"][0] + 30.0 <= exp["ended_at_s"][0] < exp["sim_time_s"][0] + 35.0 < limit / 3
    assert exp["return"][0] == pytest.approx(5.0 - 0.5 * exp["expert_actions"][0])
    # the observer ended the trajectory idle first: IRL read a whole demonstration, not a prefix
    assert irl["n_truncated"] == [0]
    assert metrics["observer_match_pct"] == [100.0]  # noops left out on both sides
    # the expert-terms measures, and the default-weights identity where the features agree
    for section in (exp, team):
        for f in ("ended", "return", "valued_sorts", "penalised_sorts", "penalised_by_learner", "floor_by_learner"):
            assert len(section[f]) == 1, f
        assert section["valued_sorts"] == section["sorted_correct"]
        assert section["penalised_sorts"] == section["sorted_wrong"]
    assert team["ended"][0] in ("done", "idle", "hard_lock")
    assert team["penalised_by_learner"] == [0]
    assert all(s["robot"] in ("expert", "learner") for s in team["sorts"][0])
    text = (out / "report.md").read_text()
    assert "## The team by the expert's reward" in text
