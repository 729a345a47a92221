"""A run survives its services' failures and its orchestrator's death, with a clean run's results (issue 25).

Real processes throughout: ``apprentice run`` as a subprocess (services/bench/chaos.py) with every
service its own OS process on loopback Zenoh, real PyBullet. A clean run and a run in which chosen
services are killed (SIGKILL) or frozen (SIGSTOP) mid-trial - the orchestrator killed and the run
continued with ``--resume`` - are compared the way ``bench repro`` compares: metrics.json per
trial without wall times, and every recorded message, the abandoned attempts left out.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT

from protocols.errors import UsageError
from services.bench.chaos import HANG_ENV, Kill, chaos
from services.nodes.planner.recording import trajectories_from_recording
from services.run.orchestrator.config import RunConfig
from services.run.orchestrator.survive import TICK_TIMEOUT_S, write_run_file

pytestmark = pytest.mark.integration

SMALL = ("--n-debris", "2", "--episodes", "200")
LONGER = ("--n-debris", "4", "--episodes", "200")
"""For a kill 1 s into a trial: a 2-debris expert phase can be over in about a second on a quiet machine."""


def _assert_survived(f: dict[str, Any], kills: list[Kill]) -> None:
    summary = {k: f[k] for k in ("identical", "redone", "first_difference", "status", "max_kill_cost_s", "resumes")}
    print("\n" + json.dumps(summary, indent=1))
    assert f["status"] == {"clean": 0, "chaos": 0}, f.get("stderr_tail")
    assert len(f["kills"]) == len(kills), f["kills"]  # every failure happened
    assert f["identical"], f["first_difference"]
    chaos_m = f["metrics"]["chaos"]
    assert chaos_m["failed_service"] is None and chaos_m["trials"] == f["trials"]


@pytest.mark.timeout(900)
def test_a_frozen_expert_then_a_killed_orchestrator_leave_a_clean_runs_results(tmp_path: Path) -> None:
    """One trial (the expert phase: short): the expert is frozen, the trial redone, and in the redo the
    orchestrator is killed with SIGKILL; ``--resume`` redoes the trial again."""
    kills = [Kill("expert", "stop", 0, 1.0), Kill("orchestrator", "kill", 0, 1.0)]
    f = chaos(tmp_path, trials=1, seed=0, kills=kills, run_args=(*LONGER, "--phase", "expert"), timeout=600)
    _assert_survived(f, kills)
    redone = f["redone"]
    assert [(r["trial"], r["service"]) for r in redone] == [(0, "expert"), (0, "orchestrator")], redone
    assert "frozen" in redone[0]["reason"]
    assert f["resumes"] == 1
    # offline IRL reads the redo's demonstration only: the abandoned attempts are marked in the recording
    # (the resumed run's part, recording.r1.mcap, marks the trial the dead orchestrator cut short)
    ns = {run: f["namespaces"][run] for run in ("clean", "chaos")}
    clean = trajectories_from_recording(tmp_path / "clean" / "recording.mcap", namespace=ns["clean"])
    with pytest.raises(UsageError, match="no expert trajectory"):  # both attempts there were abandoned
        trajectories_from_recording(tmp_path / "chaos" / "recording.mcap", namespace=ns["chaos"])
    resumed = trajectories_from_recording(tmp_path / "chaos" / "recording.r1.mcap", namespace=ns["chaos"])
    assert list(resumed.episodes.values()) == list(clean.episodes.values())
    # the recorder died with the orchestrator (SIGKILL): the resumed run's recorder repaired its part
    assert f["unfinished_parts"] == [], f["recording_parts"]
    first = f["recording_parts"][0]
    assert first["part"] == "recording.mcap" and first["repaired_messages"] > 0, f["recording_parts"]
    # and the resumed run's metrics.json says so
    repairs = json.loads((tmp_path / "chaos" / "metrics.json").read_text())["recording_repairs"]
    assert [r["part"] for r in repairs] == ["recording.mcap"], repairs


@pytest.mark.expensive
@pytest.mark.timeout(1800)
def test_a_resume_reads_the_finished_trials_back(tmp_path: Path) -> None:
    """The orchestrator killed in trial 1: trial 0 is read back from its record, trial 1 is redone."""
    kills = [Kill("expert", "stop", 0, 1.0), Kill("orchestrator", "kill", 1, 1.0)]
    f = chaos(tmp_path, trials=2, seed=0, kills=kills, run_args=(*SMALL, "--phase", "expert"), timeout=900)
    _assert_survived(f, kills)
    redone = f["redone"]
    assert {(r["trial"], r["service"]) for r in redone} == {(0, "expert"), (1, "orchestrator")}, redone
    assert f["resumes"] == 1


@pytest.mark.expensive
@pytest.mark.timeout(1800)
def test_each_service_killed_once(tmp_path: Path) -> None:
    """One trial, six failures: each comes a while into the redo that the one before caused."""
    kills = [
        Kill("sim", "kill", 0, 1.0),
        Kill("learner", "kill", 0, 2.0),
        Kill("expert", "kill", 0, 1.0),
        Kill("observer", "kill", 0, 2.0),
        Kill("recorder", "kill", 0, 3.0),
        Kill("planner", "kill", 0, 1.5),
    ]
    f = chaos(tmp_path, trials=1, seed=0, kills=kills, run_args=SMALL, timeout=1800)
    _assert_survived(f, kills)
    assert {r["service"] for r in f["redone"]} == {k.target for k in kills}


@pytest.mark.expensive
@pytest.mark.timeout(1800)
def test_each_service_frozen_once(tmp_path: Path) -> None:
    kills = [
        Kill("sim", "stop", 0, 1.0),
        Kill("expert", "stop", 0, 2.0),
        Kill("observer", "stop", 0, 1.0),
        Kill("recorder", "stop", 0, 3.0),
        Kill("planner", "stop", 0, 1.5),
    ]
    f = chaos(tmp_path, trials=1, seed=0, kills=kills, run_args=SMALL, timeout=1800)
    _assert_survived(f, kills)
    assert {r["service"] for r in f["redone"]} == {k.target for k in kills}
    assert all("frozen" in r["reason"] for r in f["redone"]), f["redone"]


@pytest.mark.timeout(600)
def test_a_hung_controller_is_found_by_the_lockstep_killed_and_its_trial_redone(tmp_path: Path) -> None:
    """The expert hangs (robots/hang.py: its brain blocks for good; the process runs, state S, and its
    zenoh session keeps its lease and token): the ticks it misses are the only sign. The sim's
    ``controller_timeout`` reaches the orchestrator, which has the launcher kill and respawn it; the
    trial is redone and the run equals the undisturbed one."""
    kills = [Kill("expert", "hang", 0, 1.0)]
    f = chaos(tmp_path, trials=1, seed=0, kills=kills, run_args=(*LONGER, "--phase", "expert"), timeout=500)
    _assert_survived(f, kills)
    (k,) = f["kills"]
    print(
        f"hang found {k['found_s']:.2f} s after SIGUSR1, successor ready {k['ready_s']:.2f} s, "
        f"whole {k['cost_s']:.2f} s"
    )
    assert [(r["trial"], r["service"]) for r in f["redone"]] == [(0, "expert")], f["redone"]
    assert "stopped answering the lockstep" in f["redone"][0]["reason"], f["redone"]
    # found by the lockstep: its tick timeout (2 s) after the hang, and at most a moment after that
    assert TICK_TIMEOUT_S - 0.1 <= k["found_s"] <= TICK_TIMEOUT_S + 1.0, k
    log = (tmp_path / "chaos" / "logs" / "expert.log").read_text()
    assert "the brain hangs" in log and "killed by SIGKILL" in log, log[-2000:]


@pytest.mark.timeout(600)
def test_a_controller_that_hangs_in_a_phases_last_ticks_still_has_its_trial_redone(tmp_path: Path) -> None:
    """The expert hangs at tick 333 of the first episode (robots/hang.py ``E@T``), in the settle ticks
    after the last debris: the phase is over before any check of the orchestrator sees the sim's
    ``controller_timeout``. Before ``Guard.accept`` the run exited 0 with the trial kept (its robot held
    still in its last ticks) and the hung expert never killed; now the trial's result names the stall,
    the expert is killed and respawned, and the redo (another episode: it does not hang) equals the
    clean run."""
    f = chaos(
        tmp_path,
        trials=1,
        seed=0,
        kills=[],
        run_args=(*SMALL, "--phase", "expert"),
        timeout=500,
        env={HANG_ENV: "1@333"},
    )
    _assert_survived(f, [])
    assert [(r["trial"], r["service"]) for r in f["redone"]] == [(0, "expert")], f["redone"]
    log = (tmp_path / "chaos" / "logs" / "expert.log").read_text()
    assert "the brain hangs" in log and "killed by SIGKILL" in log, log[-2000:]


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    argv = [sys.executable, "-m", "services.cli", "run", "--no-progress", *args]
    return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=120)


def test_a_resume_with_other_options_or_of_no_run_is_refused(tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    write_run_file(
        out, RunConfig(out=out, trials=2, seed=0, n_debris=2, episodes=200, tie="all"), ["apprentice", "run"]
    )
    base = ("--trials", "2", "--n-debris", "2", "--episodes", "200")
    for other, says in (
        (("--seed", "3"), "option seed is 3, the run's was 0"),
        (("--seed", "0", "--expert-weights=8,2,-9.6,-9.8,-0.41"), "option expert_weights"),
    ):
        r = _run(*base, *other, "--resume", str(out))
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and says in lines[0] and "Traceback" not in r.stderr, r.stderr
    r = _run("--trials", "3", "--n-debris", "2", "--episodes", "200", "--resume", str(out))
    assert r.returncode == 2 and "option trials is 3, the run's was 2" in r.stderr, r.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    r = _run(*base, "--resume", str(empty))
    assert r.returncode == 2 and "no run.json there" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not list(out.glob("logs")), "a refused resume launches nothing"
