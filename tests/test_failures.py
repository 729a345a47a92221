"""Failures end cleanly, and foreign input is refused (issue 12, parts 2 and 5).

Real processes throughout: ``apprentice run`` as a subprocess with every service its own OS
process on loopback Zenoh, real PyBullet. A service is killed with SIGKILL mid-trial, in a run
with ``--restarts 0`` (the service is past its restart limit at once; below it, the service is
restarted and the trial redone: tests/test_survive_run.py); the run must end within 2 s (5 s
allowed on a loaded machine; the measured time is printed) with a non-zero status, name the
service, and leave metrics.json with ``failed_service`` and ``interrupted``. ``apprentice bench
failures`` runs the same cases and prints the times.

A rogue client (tests/_rogue.py, its own process and session) answers every tick with the
expert's command and asks sim/control pause and sim/reset: the sim must apply none of it.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, free_port

from protocols.session import Settings
from services.bench.failures import SANDBOX, SERVICES, Case, run_case
from services.run.launcher import Launcher, manifest_from_dict

pytestmark = pytest.mark.integration

SLACK_S = 5.0
"""The target is 2 s; a machine shared by six test runs gets this much."""
FAST = ("expert",)
"""Killed in make test (a lockstep participant); the rest are expensive (``apprentice bench failures``
or ``pytest -m expensive tests/test_failures.py`` runs them all), to keep make test's share near 60 s."""


def _assert_clean_end(c: Case, target: str) -> None:
    print(f"\n{target}: run ended {c.end_s:.2f} s after the signal, status {c.status}")
    assert c.end_s <= SLACK_S, c.stderr_tail
    assert c.status not in (None, 0), c.stderr_tail
    assert c.names_it, c.stderr_tail
    assert not c.traceback, c.stderr_tail
    assert c.metrics_written, c.stderr_tail


@pytest.mark.parametrize(
    "service", [s if s in FAST else pytest.param(s, marks=pytest.mark.expensive) for s in SERVICES]
)
def test_kill_9_of_a_service_ends_the_run_and_names_it(service: str, tmp_path: Path, namespace: str) -> None:
    c = run_case(service, tmp_path / "run", namespace=namespace)
    _assert_clean_end(c, service)
    assert c.status == 1
    assert c.failed_service == service
    assert c.interrupted == 0  # trial 0 was cut short
    assert c.trials_finished == 0
    assert "killed by SIGKILL" in c.stderr_tail
    pids = json.loads((tmp_path / "run" / "logs" / "pids.json").read_text())
    assert set(SERVICES) <= set(pids["services"])  # pids.json names each service's pid by its name
    assert all(pids["services"][s]["pids"] for s in SERVICES)


@pytest.mark.expensive
def test_kill_9_of_a_sandbox_worker_ends_a_physics_sampler_run(tmp_path: Path, namespace: str) -> None:
    """With --restarts 0 (bench failures' runs: a service past its restart limit) a dead sandbox worker
    ends the run, naming the worker; below its limit it is restarted (tests/test_survive.py)."""
    c = run_case(SANDBOX, tmp_path / "run", namespace=namespace)
    _assert_clean_end(c, SANDBOX)
    assert c.status == 1 and c.failed_service == SANDBOX and c.interrupted == 0


@pytest.mark.parametrize("target", ["sigint", pytest.param("sigint2", marks=pytest.mark.expensive)])
def test_ctrl_c_ends_the_run_and_keeps_the_finished_trial(target: str, tmp_path: Path, namespace: str) -> None:
    c = run_case(target, tmp_path / "run", namespace=namespace)
    _assert_clean_end(c, target)
    assert c.status == 130
    assert c.failed_service is None
    assert c.interrupted == 1  # trial 0 finished, trial 1 was under way
    assert c.trials_finished == 1
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["expert"]["sorted_correct"] == [2] and metrics["trials_requested"] == 2
    assert "KeyboardInterrupt" not in c.stderr_tail


def test_a_phase_that_does_not_complete_is_a_failure(tmp_path: Path, namespace: str) -> None:
    """A phase ended by the wall-time limit, not by a stop rule of the sim (as when the sim is
    paused behind the run's back), never turns into exit 0."""
    out = tmp_path / "run"
    r = subprocess.run(
        [
            *(sys.executable, "-m", "services.cli", "run", "--hub", f"tcp/127.0.0.1:{free_port()}"),
            *("--namespace", namespace, "--no-progress", "--phase", "expert", "--trials", "1"),
            *("--n-debris", "12", "--wall-limit", "1", "--out", str(out)),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert r.returncode == 1, r.stderr[-2000:]
    assert "did not complete: wall-time limit 1 s reached" in r.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["incomplete_phases"] and metrics["failure"]
    assert "Traceback" not in r.stderr


def test_rogue_client_commands_and_control_are_refused(tmp_path: Path, namespace: str) -> None:
    """On the --insecure hub, a client with its own session answers every tick with the expert's
    command (hold still) and asks sim/control pause and sim/reset twice a second: none is applied,
    the expert sorts 12/12, the run says how many it refused and exits 3."""
    out = tmp_path / "run"
    hub = f"tcp/127.0.0.1:{free_port()}"
    run = subprocess.Popen(
        [
            *(sys.executable, "-m", "services.cli", "run", "--hub", hub, "--namespace", namespace, "--no-progress"),
            *("--phase", "expert", "--trials", "1", "--n-debris", "12", "--out", str(out)),
            "--insecure",  # the sim's in-band checks, on a hub anyone reaches (tests/test_attacks.py: the default)
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    rogue: subprocess.Popen[str] | None = None
    try:
        deadline = time.monotonic() + 120
        while not (out / "logs" / "pids.json").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        rogue = subprocess.Popen(
            [sys.executable, str(ROOT / "tests" / "_rogue.py"), "--connect", hub, "--namespace", namespace],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        _, err = run.communicate(timeout=240)
    finally:
        for p in (run, rogue):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10)
    assert rogue is not None
    rogue_out, rogue_err = rogue.communicate(timeout=10)
    sent = json.loads(rogue_out.strip().splitlines()[-1])
    assert sent["cmds"] > 50 and sent["control"] > 4, (sent, rogue_err[-2000:])
    assert sent["served"] == 0 and sent["refused"] == sent["control"], sent
    assert run.returncode == 3, err[-3000:]
    assert "foreign input" in err and "none was applied" in err and "Traceback" not in err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["expert"]["sorted_correct"] == [12], metrics["expert"]
    assert metrics["foreign_commands"]["expert"] > 0
    assert metrics["foreign_commands"]["learner"] == 0
    assert metrics["foreign_control_requests"] > 0
    assert metrics["foreign_commands_applied"] == {"expert": 0, "learner": 0}  # the target: none applied
    sim_log = (out / "logs" / "sim.log").read_text()
    assert sim_log.count("foreign command on robots/expert/cmd from rogue:") == 1  # once per source
    assert sim_log.count("refused sim/control pause from rogue:") == 1


def test_restart_on_failure_respawns_a_failed_service_and_not_a_finished_one(tmp_path: Path, namespace: str) -> None:
    """The manifest's per-service restart policy: ``on-failure`` respawns after a non-zero exit and
    never after exit 0; ``never`` fails the launch."""
    flag = tmp_path / "failed_once"
    once = f"import os,sys; p={str(flag)!r}; sys.exit(0 if os.path.exists(p) else (open(p,'w').close() or 3))"
    manifest = manifest_from_dict(
        {
            "defaults": {"readiness": "none", "respawn_delay": 0.1},
            "services": {
                "flaky": {"command": [sys.executable, "-c", once], "restart": "on-failure"},
                "fine": {"command": [sys.executable, "-c", "pass"], "restart": "on-failure"},
            },
        }
    )
    la = Launcher(
        manifest, Settings(namespace=namespace), log_dir=tmp_path / "logs", hub=f"tcp/127.0.0.1:{free_port()}"
    )
    la.start()
    try:
        assert la.wait(30) == 0, la.failure
    finally:
        la.stop(10)
    st = la.status()
    assert st["flaky"].restarts == 1 and st["flaky"].state == "completed", st["flaky"]
    assert st["fine"].restarts == 0 and st["fine"].state == "completed", st["fine"]

    manifest = manifest_from_dict(
        {"services": {"dies": {"command": [sys.executable, "-c", "raise SystemExit(3)"], "readiness": "none"}}}
    )
    la = Launcher(
        manifest, Settings(namespace=namespace), log_dir=tmp_path / "logs2", hub=f"tcp/127.0.0.1:{free_port()}"
    )
    la.start()
    try:
        assert la.wait(30) == 1
    finally:
        la.stop(10)
    assert la.failed_service == "dies" and "exit code 3" in la.failure


def test_restart_policy_is_validated() -> None:
    from services.run.launcher import ManifestError

    with pytest.raises(ManifestError, match=r"services.x.restart: expected one of 'never', 'on-failure', 'always'"):
        manifest_from_dict({"services": {"x": {"command": ["true"], "restart": "sometimes"}}})
    with pytest.raises(ManifestError, match="contradicts respawn = true"):
        manifest_from_dict({"services": {"x": {"command": ["true"], "restart": "never", "respawn": True}}})


# The binding of a robot to its controller's session (impostor NodeInfo, squatter with a late
# controller, two claimants): tests/test_binding.py.
