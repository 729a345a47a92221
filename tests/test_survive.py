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
