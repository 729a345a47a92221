"""``apprentice run --stacks remote``: trials farmed to stacks that joined through a router, and a dead
stack's trial given to another.

A real router process; two stacks, each the run's whole manifest under its own ``apprentice launch``
in ``<ns>/stacks/<name>`` (as on two other hosts); the run, a process of its own, launches nothing.
Once through a plain router, once through the shipped secure one (mutual TLS, every service of every
stack on its role's deploy, the generated ACL guarding the run's and each stack's namespace).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT, free_port, wait_for

from services.run import procs
from services.tools import acl as acl_cli
from services.tools import certs

pytestmark = pytest.mark.integration

CLI = [sys.executable, "-m", "services.cli"]
ENV = {"PYTHONPATH": str(ROOT)}
RUN = ["--phase", "expert", "--trials", "3", "--n-debris", "2", "--no-record"]


def farm(tmp_path: Path, namespace: str, router: list[str], deploy: Path, *launch: str) -> dict[str, Any]:
    """Start ``router``, stack s1, the run, then stack s2; kill -9 s1's sim at its first reset; the run's
    metrics. Every process is stopped on the way out."""
    started: list[subprocess.Popen[bytes]] = []

    def start(name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        with open(tmp_path / f"{name}.out", "wb") as out:
            p = procs.spawn(argv, env=ENV, stdout=out, stderr=subprocess.STDOUT, cwd=str(ROOT))
        started.append(p)
        return p

    def log(name: str) -> str:
        return (tmp_path / f"{name}.out").read_text(errors="replace")

    def stack(s: str) -> None:
        start(s, [*CLI, "launch", str(tmp_path / "stack.toml"), "--config", str(deploy), "--quiet",
                  "--namespace", f"{namespace}/stacks/{s}", "--log-dir", str(tmp_path / s), *launch])  # fmt: skip

    def ready(s: str) -> bool:
        try:
            svcs = json.loads((tmp_path / s / "pids.json").read_text())["services"]
        except (OSError, ValueError, KeyError):
            return False
        return all(v["ready"] for v in svcs.values())

    try:
        start("router", router)
        assert wait_for(lambda: "listening on" in log("router"), 60), log("router")
        r = subprocess.run([*CLI, "run", "--config", str(deploy), *RUN, "--print-manifest", "stack"],
                           cwd=ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
        assert r.returncode == 0, r.stderr
        assert "--orchestrator" not in r.stdout and "APPRENTICE_ORCHESTRATOR" not in r.stdout  # not the run's
        (tmp_path / "stack.toml").write_text(r.stdout)
        # s1 first, so that it is given a trial; s2 joins once the run is under way
        stack("s1")
        assert wait_for(lambda: ready("s1"), 120), (tmp_path / "s1" / "launcher.log").read_text()[-2000:]
        run = start("run", [*CLI, "run", "--config", str(deploy), *RUN, "--stacks", "remote", "--out",
                            str(tmp_path / "out"), "--json", "--no-progress"])  # fmt: skip
        stack("s2")
        sim_log = tmp_path / "s1" / "sim.log"
        assert wait_for(lambda: sim_log.exists() and "reset: seed" in sim_log.read_text(), 180), log("run")[-2000:]
        os.kill(json.loads((tmp_path / "s1" / "pids.json").read_text())["services"]["sim"]["pid"], signal.SIGKILL)
        rc = run.wait(timeout=300)
        assert rc == 0, log("run")[-3000:]
        assert "Traceback" not in log("run")
    finally:
        for p in reversed(started):
            procs.stop(p, sigint_s=10.0, sigterm_s=5.0)
    return json.loads(log("run").strip().splitlines()[-1])  # type: ignore[no-any-return]


def check(m: dict[str, Any]) -> None:
    assert m["trials"] == 3 and m["expert"]["sorted_correct"] == [2, 2, 2]
    assert m["stacks"] == "remote"
    # s1's trial was given again, to s2, and every trial was done
    again = m["trials_given_again"]
    assert len(again) == 1 and again[0]["from"] == "s1", again
    assert again[0]["trial"] in m["remote_stacks"]["s2"]
    s1_done = set(m["remote_stacks"].get("s1", [])) - {again[0]["trial"]}
    assert sorted(s1_done | set(m["remote_stacks"]["s2"])) == [0, 1, 2]


def test_trials_go_to_the_stacks_that_joined_and_a_dead_stacks_trial_to_another(tmp_path: Path, namespace: str) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    client = tmp_path / "client.toml"
    client.write_text(f'namespace = "{namespace}"\n[zenoh]\nmode = "client"\nconnect = ["{endpoint}"]\nlisten = []\n')
    check(farm(tmp_path, namespace, [*CLI, "router", "--listen", endpoint, "--namespace", namespace], client))


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed (apprentice certs)")
def test_remote_stacks_through_the_secure_router(tmp_path: Path) -> None:
    ns = f"rs{os.getpid()}"
    endpoint = f"tls/127.0.0.1:{free_port()}"
    assert certs.main(["--out", str(tmp_path / "certs")]) == 0
    creds = ["--credentials", str(tmp_path / "credentials"), "--certs", str(tmp_path / "certs")]
    assert acl_cli.main([*creds, "--namespace", ns, "--connect", endpoint]) == 0
    for name, default in (("router.toml", "tls/127.0.0.1:7447"), ("run.toml", "tls/127.0.0.1:7447")):
        text = (ROOT / "deploy" / "secure" / name).read_text()
        (tmp_path / name).write_text(text.replace('namespace = "apprentice"', f'namespace = "{ns}"').replace(
            default, endpoint))  # fmt: skip
    guarded = [a for s in ("", "/stacks/s1", "/stacks/s2") for a in ("--acl-namespace", f"{ns}{s}")]
    router = [*CLI, "router", "--config", str(tmp_path / "router.toml"), *guarded]
    check(farm(tmp_path, ns, router, tmp_path / "run.toml", "--role", "operator"))
