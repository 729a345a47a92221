"""Teams on the command line: bad team specs exit 2 with one line; a team's run topology.

``apprentice run --team``, ``python -m sim_host --team/--lanes``, ``python -m robots.controller
--watch`` and ``python -m services.nodes.planner --team`` refuse what cannot run before anything
starts. The topology test checks that ``deploy/run.toml`` gives a team one controller per robot,
and today's expert + learner the services it always had.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from protocols.task import TaskParams
from protocols.team import parse_team
from services.run.orchestrator.config import RunConfig, reset_request
from services.run.orchestrator.manifest import build_manifest, observed_robots
from tests.conftest import ROOT

ENV = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}


def one_line_exit_2(argv: list[str], needle: str, tmp_path: Path) -> None:
    p = subprocess.run(argv, capture_output=True, text=True, timeout=120, env=ENV, cwd=tmp_path)
    # robots.controller imports PyBullet before it parses (its banner: an existing line, not this test's)
    out = "\n".join(ln for ln in (p.stdout + p.stderr).strip().splitlines() if not ln.startswith("pybullet build time"))
    assert p.returncode == 2, (argv, p.returncode, out)
    assert needle in out and "Traceback" not in out, (argv, out)
    assert len(out.splitlines()) == 1, out


@pytest.mark.parametrize(
    ("team", "needle"),
    [
        ("expert,bogus", "unknown role 'bogus'"),
        ("learner,learner", "no expert to learn from"),
        (",".join(["expert"] + ["learner"] * 6), "more than the supported team size 6"),
        ("expert,,learner", "empty role"),
    ],
)
def test_bad_team_specs_exit_2_with_one_line(team: str, needle: str, tmp_path: Path) -> None:
    one_line_exit_2([sys.executable, "-m", "services.cli", "run", "--team", team, "--out", "out"], needle, tmp_path)


def test_bad_team_worlds_exit_2_with_one_line(tmp_path: Path) -> None:
    sim = [sys.executable, "-m", "sim_host"]
    one_line_exit_2([*sim, "--team", "expert,learner,learner", "--lanes", "2"], "do not fit in 2 lanes", tmp_path)
    one_line_exit_2([*sim, "--robots", "expert:3,learner:3"], "two robots in one lane", tmp_path)
    one_line_exit_2([*sim, "--robots", "expert:4"], "not in 1..3", tmp_path)
    ctl = [sys.executable, "-m", "robots.controller", "--robot", "learner1"]
    one_line_exit_2([*ctl, "--role", "expert", "--watch", "expert"], "--watch", tmp_path)
    one_line_exit_2([*ctl, "--role", "learner", "--watch", "a,b,c"], "one or two neighbours", tmp_path)
    planner = [sys.executable, "-m", "services.nodes.planner", "--team", "learner"]
    one_line_exit_2(planner, "no expert to learn from", tmp_path)


def test_a_team_gets_one_controller_per_robot(tmp_path: Path) -> None:
    today = build_manifest(RunConfig(out=tmp_path))["services"]
    assert today["expert"]["args"] == [
        "--robot",
        "expert",
        "--role",
        "expert",
        "--weights=10.0,10.0,-10.0,-10.0,-0.5",
    ]
    assert today["learner"]["args"] == ["--robot", "learner", "--role", "learner"]
    assert today["observer"]["args"] == ["--target", "expert"] and "--team" not in " ".join(today["planner"]["args"])
    team = parse_team("learner,expert,learner,learner")
    svc = build_manifest(RunConfig(out=tmp_path, team_spec=team))["services"]
    robots = [n for n in svc if svc[n]["module"] == "robots.controller"]
    assert robots == ["learner1", "expert", "learner2", "learner3"]
    assert [svc[n]["role"] for n in robots] == robots
    assert svc["learner1"]["args"] == ["--robot", "learner1", "--role", "learner", "--watch=expert"]
    assert svc["learner2"]["args"][-1] == "--watch=expert,learner3"
    assert svc["expert"]["args"][-1].startswith("--weights=")
    assert "--lanes=4" in svc["sim"]["args"] and "learner1:4,expert:3,learner2:2,learner3:1" in svc["sim"]["args"]
    assert svc["observer"]["args"] == ["--target", "expert,learner2,learner3"]  # learner1 acts on no learner
    assert observed_robots(team) == ("expert", "learner2", "learner3")
    assert svc["planner"]["args"][-1] == "--team=learner,expert,learner,learner"
    # the expert phase: experts work, learners parked; a team of experts alone has no team phase
    req = reset_request(TaskParams(), 1, 4, learner_active=False, team=team)
    assert [(r.name, r.lane, r.active) for r in req.robots] == [
        ("learner1", 4, False),
        ("expert", 3, True),
        ("learner2", 2, False),
        ("learner3", 1, False),
    ]
    assert not RunConfig(out=tmp_path, team_spec=parse_team("expert,expert")).team


W1, W2 = "10.0,10.0,-10.0,-10.0,-0.5", "8.0,12.0,-4.0,-9.0,-0.25"


@pytest.mark.parametrize(
    ("given", "needle"),
    [
        ([W1, W2, W1], "given 3 times, but team 'expert,learner,expert' has 2 expert(s) (expert1, expert2)"),
        (["learner=" + W1], "'learner' is not an expert of team"),
        (["expert1=" + W1, W2], "NAME=W or none of them"),
        (["expert2=" + W1, "expert2=" + W2], "expert2 is given twice"),
        (["expert2=1,2"], "--expert-weights expert2: got 2 value(s)"),
    ],
)
def test_bad_expert_weights_of_a_team_exit_2_with_one_line(given: list[str], needle: str, tmp_path: Path) -> None:
    argv = [sys.executable, "-m", "services.cli", "run", "--team", "expert,learner,expert", "--out", "out"]
    one_line_exit_2([*argv, *(f"--expert-weights={w}" for w in given)], needle, tmp_path)


def test_default_team_refuses_two_sets_of_weights(tmp_path: Path) -> None:
    argv = [sys.executable, "-m", "services.cli", "run", "--out", "out", f"--expert-weights={W1}"]
    needle = "given 2 times, but team 'expert,learner' has 1 expert(s)"
    one_line_exit_2([*argv, f"--expert-weights={W2}"], needle, tmp_path)


def _expert_args(argv: list[str], tmp_path: Path) -> dict[str, list[str]]:
    import tomllib

    cmd = [sys.executable, "-m", "services.cli", "run", "--out", "out", "--print-manifest", "stack", *argv]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=ENV, cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    svc = tomllib.loads(p.stdout)["services"]
    return {n: s["args"] for n, s in svc.items() if s.get("module") == "robots.controller" and "expert" in n}


@pytest.mark.parametrize(
    ("given", "want"),
    [
        ([], {"expert1": W1, "expert2": W1}),  # the default for every expert
        ([W2], {"expert1": W2, "expert2": W2}),  # once: every expert's (today's option)
        ([W2, W1], {"expert1": W2, "expert2": W1}),  # once per expert, in lane order
        (["expert2=" + W2], {"expert1": W1, "expert2": W2}),  # by name, the other the default
    ],
)
def test_each_expert_gets_its_own_weights(given: list[str], want: dict[str, str], tmp_path: Path) -> None:
    """``--expert-weights`` once per expert (or NAME=W) reaches each expert's controller as its own ``--weights``."""
    argv = ["--team", "expert,learner,expert", *(f"--expert-weights={w}" for w in given)]
    got = _expert_args(argv, tmp_path)
    assert {n: a[-1] for n, a in got.items()} == {n: f"--weights={w}" for n, w in want.items()}


def test_per_expert_weights_in_metrics_and_metadata(tmp_path: Path) -> None:
    """Each expert's return is valued by its own weights; metrics.json and the recording's metadata
    name each expert's weights when they differ (and say nothing new when they do not)."""
    import json

    from protocols.task import TRUE_WEIGHTS, parse_weights
    from services.run.orchestrator.manifest import run_metadata
    from services.run.orchestrator.metrics import returns_by_expert
    from services.run.orchestrator.monitor import PhaseResult, Sort

    team = parse_team("expert,learner,expert")
    w2 = parse_weights(W2)
    cfg = RunConfig(out=tmp_path, team_spec=team, expert_weights=TRUE_WEIGHTS, expert_weights_by=(("expert2", w2),))
    assert cfg.weights_of("expert1") == TRUE_WEIGHTS and cfg.weights_of("expert2") == w2 and not cfg.uniform_weights
    assert json.loads(run_metadata(cfg))["expert_weights_by"] == {"expert2": list(w2)}
    assert "expert_weights_by" not in json.loads(run_metadata(RunConfig(out=tmp_path, team_spec=team)))
    r = PhaseResult(0)
    r.actions.update({"expert1": 4, "expert2": 2})
    r.sorts.append(Sort(0, "green", "green", "learner", 1.0))  # green_in_green: 10 to expert1, 12 to expert2
    got = returns_by_expert(r, {"expert1": TRUE_WEIGHTS, "expert2": w2})
    assert got == {"expert1": 10.0 + 4 * -0.5, "expert2": 12.0 + 2 * -0.25}
