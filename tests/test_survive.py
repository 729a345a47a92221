"""Survive a failure (issue 25): a frozen service is a failure, it is restarted, the trial redone.

Launcher level first (library API, real processes on loopback Zenoh): in a steady launch (what
``apprentice run`` asks for) a service stopped with SIGSTOP is found within 2 s, killed and
respawned under its restart policy; one that exits 0 mid-run has failed; past its restart limit the
launch ends naming it.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import free_port, wait_for
from test_launcher import DUMMY

from protocols.session import Settings
from services.run import procs
from services.run.launcher import Launcher, LaunchFailed, manifest_from_dict
from services.run.launcher.runtime import FAILED

pytestmark = pytest.mark.integration

SLACK_S = 5.0
"""The target is 2 s (by the wall clock); a machine shared by many test runs gets this much."""


@pytest.fixture
def dummy(tmp_path: Path) -> Path:
    path = tmp_path / "dummy_service.py"
    path.write_text(DUMMY)
    return path


def svc(dummy: Path, *args: str, **fields: Any) -> dict[str, Any]:
    return {"command": [sys.executable, str(dummy)], "args": list(args), "name_arg": True, **fields}


def test_a_frozen_service_is_killed_named_and_respawned(tmp_path: Path, namespace: str, dummy: Path) -> None:
    m = manifest_from_dict(
        {
            "services": {
                "steady": svc(dummy),
                "freezer": svc(dummy, restart="on-failure", respawn_delay=0.1, respawn_max_retries=1),
            }
        }
    )
    la = Launcher(m, Settings(namespace=namespace), log_dir=tmp_path, hub=f"tcp/127.0.0.1:{free_port()}")
    la.steady = True
    with la:
        la.wait_ready(timeout=60)
        first = la.status()["freezer"].pid
        assert first is not None
        t0 = time.monotonic()
        os.kill(first, signal.SIGSTOP)
        assert wait_for(lambda: la.incidents, 30)
        found_s = la.incidents[0].at - t0
        print(f"\nfrozen service found {found_s:.2f} s after SIGSTOP")
        assert found_s <= SLACK_S
        inc = la.incidents[0]
        assert inc.service == "freezer" and inc.respawn and "frozen" in inc.reason
        assert procs.wait_dead([first], timeout=10) == []  # killed, not left stopped
        la.wait_ready(timeout=60)  # the respawn is ready: the stack is whole again
        second = la.status()["freezer"].pid
        assert second not in (None, first)
        # past its limit (1 respawn) the launch ends, naming it and its limit
        os.kill(second, signal.SIGSTOP)
        assert la.wait(timeout=60) == 1
    assert la.failed_service == "freezer"
    assert "frozen" in la.failure and "restart limit" in la.failure
    assert la.status()["freezer"].state == FAILED
    assert procs.wait_dead([second], timeout=10) == []


def test_a_service_that_exits_0_mid_run_has_failed(tmp_path: Path, namespace: str, dummy: Path) -> None:
    m = manifest_from_dict(
        {
            "services": {
                "steady": svc(dummy),
                "quitter": {
                    "command": [sys.executable, "-c", "import time; time.sleep(1.0)"],
                    "readiness": "none",
                },
            }
        }
    )
    la = Launcher(m, Settings(namespace=namespace), log_dir=tmp_path, hub=f"tcp/127.0.0.1:{free_port()}")
    la.steady = True
    with la:
        with pytest.raises(LaunchFailed, match="quitter"):
            for _ in range(100):
                la.wait_ready(timeout=60)
                time.sleep(0.1)
        assert la.wait(timeout=30) == 1
    assert la.failed_service == "quitter" and "exited 0 mid-run" in la.failure


def test_after_ending_an_exit_0_is_no_failure(tmp_path: Path, namespace: str, dummy: Path) -> None:
    m = manifest_from_dict(
        {
            "services": {
                "steady": svc(dummy),
                "quitter": {"command": [sys.executable, "-c", "import time; time.sleep(1.5)"], "readiness": "none"},
            }
        }
    )
    la = Launcher(m, Settings(namespace=namespace), log_dir=tmp_path, hub=f"tcp/127.0.0.1:{free_port()}")
    la.steady = True
    with la:
        la.wait_ready(timeout=60)
        la.ending()
        assert wait_for(lambda: la.status()["quitter"].state == "completed", 30)
    assert la.exit_code() == 0 and not la.incidents


def test_a_sandbox_worker_killed_mid_batch_loses_no_episode(tmp_path: Path, namespace: str) -> None:
    """Two sandbox workers under a steady launch; one is killed while a batch is in flight: the batch
    completes (the lost episodes redone on the other worker or the successor) and equals the same
    batch undisturbed - an episode depends only on its request's seed."""
    import threading

    import numpy as np

    from protocols import task
    from services.nodes.planner import bayes, measures
    from services.nodes.planner.mdp import debris_mdp
    from services.nodes.planner.sandbox_client import PhysicsSampler

    worker = {"module": "sim_host.sandbox", "restart": "on-failure", "respawn_delay": 0.1}
    m = manifest_from_dict(
        {
            "services": {
                "sandbox1": {**worker, "args": ["--worker", "w1"]},
                "sandbox2": {**worker, "args": ["--worker", "w2"]},
            }
        }
    )
    la = Launcher(m, Settings(namespace=namespace), log_dir=tmp_path, hub=f"tcp/127.0.0.1:{free_port()}")
    la.steady = True
    space = bayes.InteractionSpace()
    policy = measures.truth(debris_mdp()).policy
    rng = np.random.default_rng(3)
    plans = [
        (tuple(int(v) for v in task.joint_of(int(j))), [int(a) for a in rng.choice(list(space.actions), size=3)])
        for j in rng.choice(space.states, size=16)
    ]
    with la:
        la.wait_ready(timeout=120)
        sampler = PhysicsSampler(la.node, min_workers=2, wait_workers=60.0, timeout=10.0)
        t0 = time.monotonic()
        calm = sampler.sample_batch(plans, policy, np.random.default_rng(7))
        calm_s = time.monotonic() - t0
        victim = la.status()["sandbox1"].pid
        assert victim is not None
        before = sampler.episodes

        def kill_when_under_way() -> None:
            wait_for(lambda: sampler.episodes >= before + 4, 60, interval=0.01)
            os.kill(victim, signal.SIGKILL)

        killer = threading.Thread(target=kill_when_under_way)
        killer.start()
        t0 = time.monotonic()
        hit = sampler.sample_batch(plans, policy, np.random.default_rng(7))
        hit_s = time.monotonic() - t0
        killer.join()
        print(f"\nbatch of {len(plans)}: {calm_s:.1f} s undisturbed, {hit_s:.1f} s with a worker killed")
        assert la.incidents and la.incidents[0].service == "sandbox1" and la.incidents[0].respawn
        assert sampler.episodes - before >= len(plans)
    assert hit == calm
    assert procs.wait_dead([victim], timeout=10) == []


def test_the_lease_finds_a_frozen_service_without_the_proc_probe(
    tmp_path: Path, namespace: str, dummy: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With the /proc probe off, a SIGSTOPped service is still found: its sessions go silent, zenoh's
    lease (the run's 1.5 s, not zenoh's 10 s default) drops its token, and the launcher kills it."""
    from services.run.launcher import runtime
    from services.run.orchestrator.survive import LEASE_MS, leased

    monkeypatch.setattr(runtime, "FREEZE_PROBE_S", 3600.0)
    m = manifest_from_dict({"services": {"steady": svc(dummy), "freezer": svc(dummy)}})
    settings = leased(Settings(namespace=namespace))
    la = Launcher(m, settings, log_dir=tmp_path, hub=f"tcp/127.0.0.1:{free_port()}")
    la.steady = True
    with la:
        la.wait_ready(timeout=60)
        assert f"lease = {LEASE_MS}" in (tmp_path / "config" / "freezer.toml").read_text()
        pid = la.status()["freezer"].pid
        assert pid is not None
        t0 = time.monotonic()
        os.kill(pid, signal.SIGSTOP)
        assert wait_for(lambda: la.incidents, 60)
        found_s = la.incidents[0].at - t0
        print(f"\nfrozen service found by the lease {found_s:.2f} s after SIGSTOP (lease {LEASE_MS} ms)")
        assert "readiness token" in la.incidents[0].reason and "lease" in la.incidents[0].reason
        assert found_s <= LEASE_MS / 1000 + SLACK_S
        assert la.wait(timeout=30) == 1  # restart = never: the launch ends, naming it
    assert la.failed_service == "freezer"
    assert procs.wait_dead([pid], timeout=10) == []


def test_a_service_that_crashes_at_once_hits_its_limit(tmp_path: Path, namespace: str, dummy: Path) -> None:
    """restart = "on-failure" with 2 respawns: the third crash ends the launch within 2 s, naming it and its
    limit (apprentice run then ends as before: exit status 1, metrics.json of the finished trials)."""
    m = manifest_from_dict(
        {
            "services": {
                "steady": svc(dummy),
                "crasher": {
                    "command": [sys.executable, "-c", "raise SystemExit(5)"],
                    "readiness": "none",
                    "restart": "on-failure",
                    "respawn_delay": 0.1,
                    "respawn_max_retries": 2,
                    "after": ["steady"],
                },
            }
        }
    )
    la = Launcher(m, Settings(namespace=namespace), log_dir=tmp_path, hub=f"tcp/127.0.0.1:{free_port()}")
    la.steady = True
    with la:
        assert la.wait(timeout=60) == 1
        ended = time.monotonic()
    last = la.incidents[-1]
    print(f"\nlaunch ended {ended - last.at:.2f} s after the last crash")
    assert ended - last.at <= SLACK_S
    assert [i.respawn for i in la.incidents] == [True, True, False]
    assert la.failed_service == "crasher"
    assert "exit code 5; no respawns left after 2 (its restart limit)" in la.failure


def test_a_restarted_recorder_keeps_its_predecessors_file(tmp_path: Path) -> None:
    from services.nodes.recorder.service import next_free
    from services.run.orchestrator.survive import clear_recordings

    out = tmp_path / "recording.mcap"
    assert next_free(out) == out
    out.write_bytes(b"first")
    assert next_free(out) == tmp_path / "recording.r1.mcap"
    (tmp_path / "recording.r1.mcap").write_bytes(b"second")
    assert next_free(out) == tmp_path / "recording.r2.mcap"
    (tmp_path / "recording.rx.mcap").write_bytes(b"not a part")
    clear_recordings(tmp_path, "recording.mcap")  # a fresh run: an earlier run's parts go, nothing else
    assert sorted(p.name for p in tmp_path.iterdir()) == ["recording.rx.mcap"]


WARM_DUMMY = r"""
import slow_dep  # the heavy imports a warm standby has done already
from protocols.service import run_service, service_parser

def main(args, node, stop):
    node.ready()
    stop.wait()
    return 0

if __name__ == "__main__":
    raise SystemExit(run_service("warm", service_parser("warm", "standby test service"), main))
"""

SLOW_DEP = r"""
import os, time
time.sleep(2.0)
with open(os.environ["IMPORTED_LOG"], "a") as f:
    f.write(f"{os.getpid()}\n")
"""


def test_a_warm_standby_takes_over_without_the_imports(tmp_path: Path, namespace: str) -> None:
    """``standby = true``: once the service is ready a successor is started that does its (here 2 s of)
    imports and waits; the service killed, the respawn runs in it and is ready in well under those
    2 s. Every process, standbys included, is gone after the launch."""
    from conftest import ROOT

    (tmp_path / "warm_dummy.py").write_text(WARM_DUMMY)
    (tmp_path / "slow_dep.py").write_text(SLOW_DEP)
    imported = tmp_path / "imported.log"
    env = {"PYTHONPATH": f"{tmp_path}{os.pathsep}{ROOT}", "IMPORTED_LOG": str(imported)}
    spec = {"module": "warm_dummy", "restart": "on-failure", "respawn_delay": 0.05, "standby": True, "env": env}
    m = manifest_from_dict({"services": {"warm": {**spec, "respawn_max_retries": 2}}})
    la = Launcher(m, Settings(namespace=namespace), log_dir=tmp_path / "logs", hub=f"tcp/127.0.0.1:{free_port()}")
    la.steady = True
    seen: list[int] = []
    with la:
        t0 = time.monotonic()
        la.wait_ready(timeout=60)
        cold_s = time.monotonic() - t0
        first = la.status()["warm"].pid
        assert first is not None
        # the standby: spawned once the service was ready, its imports done when it logs its pid
        assert wait_for(lambda: len(imported.read_text().split()) >= 2 if imported.exists() else False, 30)
        standby = int(imported.read_text().split()[1])
        assert standby != first
        t1 = time.monotonic()
        os.kill(first, signal.SIGKILL)
        assert wait_for(lambda: la.status()["warm"].pid not in (None, first) and la.status()["warm"].ready, 30)
        warm_s = time.monotonic() - t1
        second = la.status()["warm"].pid
        print(f"\ncold start {cold_s:.2f} s, respawn in the warm standby {warm_s:.2f} s")
        assert second == standby, (second, standby)  # the respawn is the standby
        assert cold_s >= 2.0 and warm_s < 1.5, (cold_s, warm_s)
        assert wait_for(lambda: len(imported.read_text().split()) >= 3, 30)  # the next standby is ready too
        seen = [int(p) for p in imported.read_text().split()]
    log = (tmp_path / "logs" / "launcher.log").read_text()
    assert "respawning (respawn 1), in its warm standby" in log, log
    assert procs.wait_dead(seen, timeout=10) == [], "a standby outlived its launch"
