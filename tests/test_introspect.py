"""Live introspection against a running launch: ``apprentice topic list|echo|hz`` and ``node list``.

A real ``apprentice launch`` (the launcher CLI, its own hub on a free loopback port) runs the
recorder and two toy publishers as separate OS processes; each tool is the real command line in a
process of its own that reaches them the way a user's would (``--connect`` to the launch's hub,
``--namespace``). The target of the issue - ``topic echo`` decodes every key of a full run - is a
real ``apprentice run`` (expert phase, one debris) echoed whole and compared with its recording.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT, free_port, wait_for
from test_launcher import read_pids
from test_replay_info import synthetic

from services import cli
from services.nodes.recorder.reader import iter_messages
from services.run import procs
from services.tools import acl as acl_cli

pytestmark = pytest.mark.integration
Spawn = Callable[..., subprocess.Popen[bytes]]

MANIFEST = """
[defaults]
ready_timeout = 30.0

[services.recorder]
module = "services.nodes.recorder"
args = ["-o", "${log_dir}/toys.mcap"]

[services.toyA]
module = "services.nodes.toy"
args = ["--rate", "50", "--count", "0"]
after = ["recorder"]

[services.toyB]
module = "services.nodes.toy"
args = ["--rate", "20", "--count", "0"]
after = ["recorder"]
"""


def tool(hub: str, ns: str, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    argv = procs.python_module("services.cli", *args, "--connect", hub, "--namespace", ns)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout, cwd=ROOT)


@pytest.fixture
def launch(spawn: Spawn, tmp_path: Path, namespace: str) -> tuple[str, str, dict[str, Any]]:
    """A running launch of the recorder and two toys; (hub, namespace, pids.json's services)."""
    manifest = tmp_path / "toys.toml"
    manifest.write_text(MANIFEST)
    log_dir = tmp_path / "launch"
    hub = f"tcp/127.0.0.1:{free_port()}"
    argv = procs.python_module(
        "services.run.launcher", str(manifest), "--log-dir", str(log_dir), "--hub", hub, "--namespace", namespace
    )
    spawn(argv, env={"PYTHONPATH": str(ROOT)}, log="launcher.out")

    def ready() -> bool:
        svcs = read_pids(log_dir).get("services", {})
        return len(svcs) == 3 and all(s.get("state") == "ready" for s in svcs.values())

    assert wait_for(ready, timeout=60), read_pids(log_dir)
    return hub, namespace, read_pids(log_dir)["services"]


def test_node_and_topic_commands_on_a_running_launch(launch: tuple[str, str, dict[str, Any]]) -> None:
    hub, ns, services = launch
    pids = {name: s["pid"] for name, s in services.items()}

    r = tool(hub, ns, "node", "list", "--json")
    assert r.returncode == 0, r.stderr
    nodes = {n["name"]: n for n in json.loads(r.stdout)}
    assert set(nodes) == {"recorder", "toyA", "toyB"}, nodes
    for name, role in (("recorder", "recorder"), ("toyA", "toy"), ("toyB", "toy")):
        n = nodes[name]
        assert (n["role"], n["pid"], n["host"]) == (role, pids[name], socket.gethostname())
        assert f"{ns}/alive/service/{name}" in n["tokens"]
        assert n["src"].startswith(f"{name}:{pids[name]}:")
    r = tool(hub, ns, "node", "list")
    assert r.returncode == 0 and r.stdout.splitlines()[0].split() == ["NAME", "ROLE", "PID", "HOST", "TOKENS"]
    assert any(line.split()[:3] == ["toyA", "toy", str(pids["toyA"])] for line in r.stdout.splitlines())

    r = tool(hub, ns, "topic", "list", "--json", "--duration", "2")
    assert r.returncode == 0, r.stderr
    topics = {t["key"]: t for t in json.loads(r.stdout)}
    for name, hz in (("toyA", 50.0), ("toyB", 20.0)):
        t = topics[f"{ns}/toy/{name}"]
        assert (t["schema"], t["version"], t["schemas"], t["malformed"]) == (
            "apprentice.Telemetry", 1, ["apprentice.Telemetry/1"], 0
        )  # fmt: skip
        assert len(t["publishers"]) == 1 and t["publishers"][0].startswith(f"{name}:{pids[name]}:")
        assert 0.6 * hz < t["rate_hz"] < 1.4 * hz, t
    assert set(topics) == {f"{ns}/toy/toyA", f"{ns}/toy/toyB"}  # the recorder publishes nothing

    r = tool(hub, ns, "topic", "echo", "toy/toyA", "--json", "--count", "5")
    assert r.returncode == 0, r.stderr
    lines = [json.loads(line) for line in r.stdout.splitlines()]
    assert len(lines) == 5
    seqs = [m["seq"] for m in lines]
    assert seqs == list(range(seqs[0], seqs[0] + 5))  # consecutive: nothing lost, nothing twice
    assert all(m["schema"] == "apprentice.Telemetry" and m["msg"]["tick"] == m["seq"] for m in lines)
    assert all(m["key"] == f"{ns}/toy/toyA" and m["src"].startswith(f"toyA:{pids['toyA']}:") for m in lines)
    r = tool(hub, ns, "topic", "echo", f"{ns}/toy/*", "--count", "3")  # a whole key, a wildcard, readable
    assert r.returncode == 0 and len(r.stdout.splitlines()) == 3
    assert all(" apprentice.Telemetry/1 #" in line and '"label": "toy' in line for line in r.stdout.splitlines())

    r = tool(hub, ns, "topic", "hz", "toy/toyB", "--window", "20", "--duration", "3.5", "--json")
    assert r.returncode == 0, r.stderr
    reports = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    assert reports, r.stdout
    assert 14.0 < reports[-1]["rate_hz"] < 26.0 and reports[-1]["window"] <= 20, reports


@pytest.mark.parametrize(
    ("args", "word"),
    [
        (["topic", "echo", "a//b"], "'a//b'"),
        (["topic", "hz", "toy/**/**"], "'toy/**/**'"),
        (["topic", "echo", "x#y"], "'x#y'"),
        (["topic", "echo", "toy/a", "--count", "0"], "--count"),
        (["topic", "hz", "toy/a", "--window", "x"], "--window"),
        (["topic", "list", "--duration", "-1"], "--duration"),
        (["topic", "list", "--config", "/nonexistent/deploy.toml"], "deploy.toml"),
        (["node", "list", "--config", "/nonexistent/deploy.toml"], "deploy.toml"),
        (["node", "list", "--timeout", "0"], "--timeout"),
        (["topic", "list", "--connect", "nonsense"], "nonsense"),
        (["topic", "warp"], "warp"),
        (["node", "lst"], "lst"),
    ],
)
def test_bad_key_or_config_is_one_line_and_exit_2(
    args: list[str], word: str, namespace: str, capsys: pytest.CaptureFixture[str]
) -> None:
    try:
        rc = cli.main([*args, "--namespace", namespace])
    except SystemExit as e:  # argparse
        rc = e.code  # type: ignore[assignment]
    err = capsys.readouterr().err
    assert rc == 2, (args, err)
    errors = [line for line in err.splitlines() if "error" in line]
    assert len(errors) == 1 and word in errors[0], (args, err)
    assert "Traceback" not in err


def test_the_command_line_says_so_too(namespace: str) -> None:
    """The same, through the console command in a process of its own (no session is opened)."""
    for args, line in (
        (["topic", "echo", "a//b"], "apprentice topic: error: KEY 'a//b': not a zenoh key expression (empty chunks"),
        (["node", "list", "--config", "/nonexistent/deploy.toml"], "apprentice node: error: /nonexistent/deploy.toml:"),
    ):
        argv = procs.python_module("services.cli", *args, "--namespace", namespace)
        r = subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert r.returncode == 2 and not r.stdout, (args, r)
        assert len(r.stderr.splitlines()) == 1 and r.stderr.startswith(line), (args, r.stderr)


def test_topic_echo_decodes_every_key_of_a_full_run(tmp_path: Path, namespace: str) -> None:
    """Every key the run's recorder wrote, echoed live and decoded by its schema, none malformed; and
    node list, asked over and over while the run goes on, finds each of its services with pid and host."""
    hub = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = tmp_path / "run"
    echo_out = open(tmp_path / "echo.jsonl", "w")  # closed below, after the echo has ended
    # started before the run's hub exists: it retries the connection every 0.1-0.2 s (zenoh: 1-4 s), so
    # it is connected and subscribed long before the run's services are ready and its first put
    retry = '--cfg=connect/retry:{"period_init_ms": 100, "period_max_ms": 200}'
    echo_argv = ["topic", "echo", "**", "--json", "--connect", hub, "--namespace", namespace, retry]
    echo = subprocess.Popen(
        procs.python_module("services.cli", *echo_argv),
        env=env, stdout=echo_out, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )  # fmt: skip
    seen: dict[str, dict[str, Any]] = {}
    done = threading.Event()

    def poll_nodes() -> None:
        while not done.is_set():
            r = tool(hub, namespace, "node", "list", "--json", "--timeout", "1")
            for n in json.loads(r.stdout) if r.returncode == 0 else []:
                if n["name"] and n["pid"]:
                    seen.setdefault(n["name"], n)

    poller = threading.Thread(target=poll_nodes, daemon=True)
    poller.start()
    try:
        run = subprocess.run(
            # --insecure: the echo starts before the run, so before the run's own router has made the
            # operator's credential (the tools through that router: test_the_tools_in_a_secure_deployment...)
            [sys.executable, "-m", "services.cli", "run", "--hub", hub, "--namespace", namespace, "--no-progress",
             "--insecure", "--phase", "all", "--trials", "1", "--n-debris", "1", "--episodes", "100",
             "--out", str(out)],
            env=env, capture_output=True, text=True, timeout=240, cwd=ROOT,
        )  # fmt: skip
        assert run.returncode == 0, run.stderr[-3000:]
    finally:
        done.set()
        poller.join(timeout=30)
        echo.send_signal(signal.SIGINT)
        try:
            _, err = echo.communicate(timeout=20)
        finally:
            if echo.poll() is None:
                echo.kill()
            echo_out.close()
    assert echo.returncode == 0, err
    assert "malformed" not in err, err
    echoed: dict[str, int] = {}
    for line in (tmp_path / "echo.jsonl").read_text().splitlines():
        m = json.loads(line)
        echoed[m["key"]] = echoed.get(m["key"], 0) + 1
    recorded: dict[str, int] = {}
    for msg in iter_messages(out / "recording.mcap"):
        recorded[msg.key] = recorded.get(msg.key, 0) + 1
    # both robots' commands and skills, the observer's, the planner's and the run's keys: the whole run
    for below in (
        "sim/clock",
        "sim/world",
        "sim/events",
        "robots/learner/cmd",
        "robots/expert/skill",
        "observer/expert/mdp_state",
        "observer/expert/trajectory",
        "planner/policy",
        "run/phase",
    ):
        assert f"{namespace}/{below}" in recorded, sorted(recorded)  # fmt: skip
    missing = sorted(set(recorded) - set(echoed))
    assert not missing, f"recorded but never echoed: {missing}"
    assert echoed == recorded  # every message, decoded (the echo started before the run's first put)
    roles = {"sim": "sim", "expert": "expert", "learner": "learner", "observer": "observer", "planner": "planner",
             "recorder": "recorder"}  # fmt: skip
    assert set(roles) <= set(seen), sorted(seen)
    for name, role in roles.items():
        n = seen[name]
        assert n["role"] == role and n["host"] == socket.gethostname() and n["src"].startswith(f"{name}:{n['pid']}:")
        assert f"{namespace}/alive/service/{name}" in n["tokens"]
    assert len({seen[name]["pid"] for name in roles}) == len(roles)  # six processes


def test_the_tools_in_a_secure_deployment_as_the_operator(spawn: Spawn, tmp_path: Path) -> None:
    """A router that requires credentials and applies the generated ACL; a toy and a replay run as
    their own roles; the tools, given the operator's client deploy (``--config``), see the toy's key,
    rate and pid and steer the replay, while the same commands as the expert see nothing."""
    ns = f"sec{os.getpid()}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    creds = tmp_path / "creds"
    assert acl_cli.main(["--credentials", str(creds), "--namespace", ns, "--connect", endpoint]) == 0
    (tmp_path / "router.toml").write_text(
        f'namespace = "{ns}"\n[zenoh]\nmode = "router"\nlisten = ["{endpoint}"]\nconnect = []\n'
        '[zenoh.transport.auth.usrpwd]\ndictionary_file = "creds/users.txt"\n'
    )
    env = {"PYTHONPATH": str(ROOT)}
    argv = procs.python_module(
        "services.nodes.router", "--config", str(tmp_path / "router.toml"), "--acl-namespace", ns
    )
    spawn(argv, env=env, log="router.log")
    assert wait_for(lambda: "listening on" in (tmp_path / "router.log").read_text(), 60)
    toy_argv = procs.python_module(
        "services.nodes.toy", "--config", str(creds / "toy.toml"), "--name", "toyA", "--rate", "20", "--count", "0"
    )
    toy = spawn(toy_argv, env=env, log="toy.log")
    recording = tmp_path / "syn.mcap"
    synthetic(recording, ns)
    rp_argv = procs.python_module(
        "services.cli", "replay", str(recording), "--config", str(creds / "replay.toml"), "--start-paused",
        "--no-progress", "--wait", "0",
    )  # fmt: skip
    spawn(rp_argv, env=env, log="replay.log")

    def as_role(role: str, *args: str) -> subprocess.CompletedProcess[str]:
        argv = procs.python_module("services.cli", *args, "--config", str(creds / f"{role}.toml"))
        return subprocess.run(argv, env={**os.environ, **env}, capture_output=True, text=True, timeout=60, cwd=ROOT)

    def nodes() -> dict[str, Any]:
        r = as_role("operator", "node", "list", "--json")
        return {n["name"]: n for n in json.loads(r.stdout)} if r.returncode == 0 else {}

    assert wait_for(lambda: {"toyA", "replay"} <= set(nodes()), timeout=30), nodes()
    found = nodes()
    assert (found["toyA"]["role"], found["toyA"]["pid"]) == ("toy", toy.pid)
    assert found["replay"]["role"] == "replay" and found["replay"]["pid"]
    r = as_role("operator", "topic", "list", "--json", "--duration", "1.5")
    assert r.returncode == 0, r.stderr
    topics = {t["key"]: t for t in json.loads(r.stdout)}
    toy_key = f"{ns}/toy/toyA"
    assert topics[toy_key]["schema"] == "apprentice.Telemetry" and 10 < topics[toy_key]["rate_hz"] < 30
    assert topics[toy_key]["publishers"][0].startswith(f"toyA:{toy.pid}:")
    r = as_role("operator", "topic", "echo", "toy/toyA", "--count", "2", "--json")
    assert r.returncode == 0 and len(r.stdout.splitlines()) == 2, r.stderr
    r = as_role("operator", "replay-ctl", "step", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["sent"] == 1
    # the expert's role may subscribe to the clock, the world and its own state only; it asks no tokens
    r = as_role("expert", "topic", "list", "--json", "--duration", "1")
    assert r.returncode == 0 and json.loads(r.stdout) == [], r.stdout
    r = as_role("expert", "node", "list", "--json", "--timeout", "0.5")
    assert r.returncode == 0 and json.loads(r.stdout) == [], r.stdout
    r = as_role("expert", "replay-ctl", "status", "--timeout", "1")
    assert r.returncode == 1 and "no replay answers" in r.stderr
