"""``apprentice run --stacks remote``: trials farmed to stacks that joined through a router, and a dead
stack's trial given to another.

A real router process; two stacks, each the run's whole manifest under its own ``apprentice launch``
in ``<ns>/stacks/<name>`` (as on two other hosts); the run, a process of its own, launches nothing.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT, free_port, wait_for

from services import procs

pytestmark = pytest.mark.integration

CLI = [sys.executable, "-m", "services.cli"]
ENV = {"PYTHONPATH": str(ROOT)}
RUN = ["--phase", "expert", "--trials", "3", "--n-debris", "2", "--no-record"]


def test_trials_go_to_the_stacks_that_joined_and_a_dead_stacks_trial_to_another(tmp_path: Path, namespace: str) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = tmp_path / "client.toml"
    client.write_text(
        f'namespace = "{namespace}"\n[zenoh]\nmode = "client"\nconnect = ["{endpoint}"]\nlisten = []\n'
    )
    started: list[subprocess.Popen[bytes]] = []

    def start(name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        with open(tmp_path / f"{name}.out", "wb") as out:
            p = procs.spawn(argv, env=ENV, stdout=out, stderr=subprocess.STDOUT, cwd=str(ROOT))
        started.append(p)
        return p

    def log(name: str) -> str:
        return (tmp_path / f"{name}.out").read_text(errors="replace")

    try:
        start("router", [*CLI, "router", "--listen", endpoint, "--namespace", namespace])
        assert wait_for(lambda: "listening on" in log("router"), 60), log("router")
        r = subprocess.run([*CLI, "run", "--config", str(client), *RUN, "--print-manifest", "stack"],
                           cwd=ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
        assert r.returncode == 0, r.stderr
        assert "--orchestrator" not in r.stdout  # the stack's launcher is not the run's
        (tmp_path / "stack.toml").write_text(r.stdout)
        def stack(s: str) -> None:
            start(s, [*CLI, "launch", str(tmp_path / "stack.toml"), "--config", str(client), "--quiet",
                      "--namespace", f"{namespace}/stacks/{s}", "--log-dir", str(tmp_path / s)])  # fmt: skip

        def ready(s: str) -> bool:
            try:
                svcs = json.loads((tmp_path / s / "pids.json").read_text())["services"]
            except (OSError, ValueError, KeyError):
                return False
            return all(v["ready"] for v in svcs.values())

        # s1 first, so that the run's first trial goes to it; s2 joins once the run is under way
        stack("s1")
        assert wait_for(lambda: ready("s1"), 120), (tmp_path / "s1" / "launcher.log").read_text()[-2000:]
        run = start("run", [*CLI, "run", "--config", str(client), *RUN, "--stacks", "remote", "--out",
                            str(tmp_path / "out"), "--json", "--no-progress"])  # fmt: skip
        stack("s2")
        # the first reset on stack s1: kill -9 its sim mid-trial
        sim_log = tmp_path / "s1" / "sim.log"
        assert wait_for(lambda: sim_log.exists() and "reset: seed" in sim_log.read_text(), 180), log("run")[-2000:]
        pid = json.loads((tmp_path / "s1" / "pids.json").read_text())["services"]["sim"]["pid"]
        os.kill(pid, signal.SIGKILL)
        rc = run.wait(timeout=300)
        assert rc == 0, log("run")[-3000:]
    finally:
        for p in reversed(started):
            procs.stop(p, sigint_s=10.0, sigterm_s=5.0)
    m = json.loads(log("run").strip().splitlines()[-1])
    assert m["trials"] == 3 and m["expert"]["sorted_correct"] == [2, 2, 2]
    assert m["stacks"] == "remote"
    # s1's trial was given again, to s2, which ran every trial to the end
    again = m["trials_given_again"]
    assert len(again) == 1 and again[0]["from"] == "s1", again
    assert again[0]["trial"] in m["remote_stacks"]["s2"]
    s1_done = set(m["remote_stacks"].get("s1", [])) - {again[0]["trial"]}
    assert sorted(s1_done | set(m["remote_stacks"]["s2"])) == [0, 1, 2]
    assert "Traceback" not in log("run")
