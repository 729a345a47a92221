"""The launcher: manifest validation, start order, readiness, respawn, ordered shutdown,
failure exit codes, no orphans after kill -9, a console that never blocks a child.

Every service here is a real OS process (a small Node-based service written to
tmp_path, or ``python -c``) and every launch talks over a real zenoh session
on a free loopback port.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT, free_port, wait_for

from protocols.session import Settings
from services.run import procs
from services.run.launcher import (
    Launcher,
    LaunchFailed,
    ManifestError,
    load_manifest,
    manifest_from_dict,
)
from services.run.launcher.runtime import FAILED, READY, STOPPED

Spawn = Callable[..., subprocess.Popen[bytes]]

# A service for the tests: a real Node that declares its readiness token, with knobs.
DUMMY = r"""
import argparse, os, signal, sys, threading, time
from protocols.service import run_service, service_parser
from services.run import procs

p = service_parser("dummy", "launcher test service")
p.add_argument("--journal")
p.add_argument("--ready-delay", type=float, default=0.0)
p.add_argument("--no-ready", action="store_true")
p.add_argument("--stubborn", action="store_true", help="ignore SIGINT and SIGTERM")
p.add_argument("--flood", type=int, default=0, help="print this many lines before ready")
p.add_argument("--grandchild", help="start a grandchild and write its pid to this file")

def note(args, what):
    if args.journal:
        with open(args.journal, "a") as f:
            f.write(f"{what} {args.name}\n")

def main(args, node, stop):
    note(args, "start")
    if args.grandchild:
        g = procs.spawn([sys.executable, "-c", "import time; time.sleep(600)"])
        with open(args.grandchild, "w") as f:
            f.write(str(g.pid))
    for i in range(args.flood):
        print(f"flood line {i:06d}")
    if args.ready_delay:
        time.sleep(args.ready_delay)
    if args.stubborn:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if not args.no_ready:
        note(args, "ready")
        node.ready()
    if args.stubborn:
        while True:
            time.sleep(1)
    stop.wait()
    note(args, "stop")
    return 0

sys.exit(run_service("dummy", p, main))
"""


@pytest.fixture
def dummy(tmp_path: Path) -> Path:
    path = tmp_path / "dummy_service.py"
    path.write_text(DUMMY)
    return path


def svc(dummy: Path, *args: str, **fields: Any) -> dict[str, Any]:
    """A manifest entry running the dummy service (``--name`` passed by the launcher)."""
    return {"command": [sys.executable, str(dummy)], "args": list(args), "name_arg": True, **fields}


def read_pids(log_dir: Path) -> dict[str, Any]:
    try:
        return json.loads((log_dir / "pids.json").read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def state(log_dir: Path, name: str) -> dict[str, Any]:
    return read_pids(log_dir).get("services", {}).get(name, {})


def launch_cli(
    spawn: Spawn, manifest: Path, log_dir: Path, ns: str, *extra: str, log: str = "launcher.out"
) -> subprocess.Popen[bytes]:
    hub = f"tcp/127.0.0.1:{free_port()}"
    env = {"PYTHONPATH": str(ROOT)}
    argv = procs.python_module(
        "services.run.launcher", str(manifest), "--log-dir", str(log_dir), "--hub", hub, "--namespace", ns, *extra
    )
    return spawn(argv, env=env, log=log)


def write_manifest(path: Path, services: dict[str, dict[str, Any]]) -> Path:
    """A TOML manifest from plain values (strings, numbers, bools, lists of strings)."""
    lines = []
    for name, body in services.items():
        lines.append(f"[services.{name}]")
        for k, v in body.items():
            lines.append(f"{k} = {json.dumps(v)}")
        lines.append("")
    path.write_text("\n".join(lines))
    return path


# ------------------------------------------------------------------ manifests (no processes)


def test_toys_manifest_is_valid_and_fills_defaults() -> None:
    m = load_manifest(ROOT / "deploy" / "toys.toml")
    assert m.names == ["recorder", "toyA", "toyB"]
    rec, toy = m.get("recorder"), m.get("toyA")
    assert rec.stop_sigint_timeout == 15.0 and toy.stop_sigint_timeout == 5.0  # own value beats [defaults]
    assert toy.after == ("recorder",) and toy.readiness == "token" and toy.required
    argv = toy.argv("python")
    assert argv[:3] == ["python", "-m", "services.nodes.toy"] and argv[-2:] == ["--name", "toyA"]
    assert "${log_dir}" in " ".join(rec.args)


def test_manifest_from_dict_for_the_orchestrator() -> None:
    m = manifest_from_dict(
        {
            "defaults": {"env": {"A": "1"}, "respawn_delay": 0.25},
            "services": {
                "sim": {"module": "sim_host", "env": {"B": 2}},
                "tool": {"command": "echo 'two words'", "after": "sim", "readiness": "none"},
            },
        }
    )
    sim, tool = m.get("sim"), m.get("tool")
    assert dict(sim.env) == {"A": "1", "B": "2"} and sim.respawn_delay == 0.25
    assert tool.command == ("echo", "two words") and tool.after == ("sim",)
    assert tool.argv("py") == ["echo", "two words"]  # no --name for a command
    assert [sim.respawn_wait(k) for k in range(3)] == [0.25, 0.5, 1.0]
    capped = manifest_from_dict({"services": {"x": {"module": "m", "respawn_delay": 4, "respawn_delay_max": 10}}})
    assert [capped.get("x").respawn_wait(k) for k in range(4)] == [4.0, 8.0, 10.0, 10.0]
    assert sim.nice == 0 and manifest_from_dict({"services": {"r": {"module": "m", "nice": 10}}}).get("r").nice == 10


def test_a_niced_child_runs_at_that_priority_in_every_thread() -> None:
    code = "import os, threading\nt = threading.Thread(target=lambda: print(os.nice(0)))\nt.start(); t.join()"
    p = procs.spawn([sys.executable, "-c", code], stdout=subprocess.PIPE, nice=7)
    out, _ = p.communicate(timeout=30)
    assert p.returncode == 0 and int(out.decode().strip()) == os.nice(0) + 7


@pytest.mark.parametrize(
    ("raw", "where"),
    [
        ({}, "services: missing"),
        ({"services": {}}, "services: empty"),
        ({"services": {"a": {"args": []}}}, "services.a: needs module"),
        ({"services": {"a": {"module": "m", "command": ["x"]}}}, "services.a: give module or command"),
        ({"services": {"a": {"module": "not a module"}}}, "services.a.module"),
        ({"services": {"a": {"module": "m", "respawn_delay": "soon"}}}, "services.a.respawn_delay"),
        ({"services": {"a": {"module": "m", "respawn_delay": -1}}}, "services.a.respawn_delay"),
        ({"services": {"a": {"module": "m", "respawn_max_retries": 1.5}}}, "services.a.respawn_max_retries"),
        ({"services": {"a": {"module": "m", "ready_timeout": 0}}}, "services.a.ready_timeout"),
        ({"services": {"a": {"module": "m", "nice": 20}}}, "services.a.nice"),
        ({"services": {"a": {"module": "m", "nice": True}}}, "services.a.nice"),
        ({"services": {"a": {"module": "m", "readiness": "maybe"}}}, "services.a.readiness"),
        ({"services": {"a": {"module": "m", "required": "yes"}}}, "services.a.required"),
        ({"services": {"a": {"module": "m", "args": ["x", {"y": 1}]}}}, "services.a.args[1]"),
        ({"services": {"a": {"module": "m", "env": {"K": [1]}}}}, "services.a.env.K"),
        ({"services": {"a": {"module": "m", "namespace": "bad/**"}}}, "services.a.namespace"),
        ({"services": {"a": {"module": "m", "respwan": True}}}, "services.a.respwan: unknown field"),
        ({"services": {"a b": {"module": "m"}}}, "services.a b"),
        ({"services": {"a": {"module": "m", "after": ["ghost"]}}}, "services.a.after: unknown service 'ghost'"),
        ({"services": {"a": {"module": "m", "after": ["a"]}}}, "services.a.after"),
        (
            {"services": {"a": {"module": "m", "after": ["b"]}, "b": {"module": "m", "after": ["a"]}}},
            "cycle",
        ),
        ({"services": {"a": {"module": "m"}}, "extra": 1}, "unknown top-level key"),
        ({"services": {"a": {"module": "m"}}, "defaults": {"module": "x"}}, "defaults.module"),
    ],
)
def test_invalid_manifest_names_the_field(raw: dict[str, Any], where: str) -> None:
    with pytest.raises(ManifestError) as e:
        manifest_from_dict(raw, source="m.toml")
    msg = str(e.value)
    assert msg.startswith("m.toml: ") and where in msg and "\n" not in msg


def test_remote_host_is_refused_unless_skipped(tmp_path: Path) -> None:
    m = manifest_from_dict(
        {"services": {"here": {"module": "m"}, "there": {"module": "m", "host": "robot2", "after": []}}}
    )
    with pytest.raises(ManifestError, match=r"services\.there\.host: 'robot2'"):
        Launcher(m, Settings(), log_dir=tmp_path)
    la = Launcher(m, Settings(), log_dir=tmp_path, skip_remote=True)
    assert la.status()["there"].state == "remote"


def test_cli_bad_manifest_exits_2_with_one_line(tmp_path: Path) -> None:
    bad = write_manifest(tmp_path / "bad.toml", {"toy": {"module": "services.nodes.toy", "respawn_delay": "x"}})
    broken = tmp_path / "broken.toml"
    broken.write_text("[services.nodes.toy\nmodule = 1\n")
    cases = [
        (bad, "services.toy.respawn_delay"),
        (broken, "not valid TOML"),
        (tmp_path / "missing.toml", "manifest not found"),
    ]
    for path, what in cases:
        r = subprocess.run(
            procs.python_module("services.cli", "launch", str(path)),
            capture_output=True,
            text=True,
            timeout=60,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and str(path) in lines[0] and what in lines[0], r.stderr
        assert "Traceback" not in r.stderr


# ------------------------------------------------------------------ runtime (real processes)


def test_order_readiness_and_reverse_shutdown_with_escalation(tmp_path: Path, namespace: str, dummy: Path) -> None:
    """a -> b -> c start only after the one before is ready; the stop goes c, b, a; a service
    that ignores SIGINT and SIGTERM is SIGKILLed after its timeouts; an optional failure is
    reported and the launch goes on. Library API, in this process."""
    journal = tmp_path / "journal.txt"
    j = ["--journal", str(journal)]
    m = manifest_from_dict(
        {
            "services": {
                "a": svc(dummy, *j, "--ready-delay", "0.5"),
                "b": svc(dummy, *j, after=["a"]),
                "c": svc(dummy, *j, after=["b"]),
                "stubborn": svc(dummy, "--stubborn", after=["c"], stop_sigint_timeout=0.3, stop_sigterm_timeout=0.3),
                "broken": {"command": [sys.executable, "-c", "raise SystemExit(3)"], "required": False},
            }
        }
    )
    hub = f"tcp/127.0.0.1:{free_port()}"
    log_dir = tmp_path / "logs"
    la = Launcher(m, Settings(namespace=namespace), log_dir=log_dir, hub=hub)
    with la:
        la.wait_ready(timeout=60)
        st = la.status()
        assert all(st[n].state == READY and st[n].ready for n in ("a", "b", "c", "stubborn"))
        assert st["broken"].state == FAILED and st["broken"].last_rc == 3 and not st["broken"].required
        pids = [st[n].pid for n in ("a", "b", "c", "stubborn")]
        assert la.node.alive(la.node.keys.alive_service("b"))  # the token, seen over zenoh
    assert la.exit_code() == 0
    assert procs.wait_dead([p for p in pids if p]) == []
    events = journal.read_text().split("\n")[:-1]
    assert events[:6] == ["start a", "ready a", "start b", "ready b", "start c", "ready c"]
    assert events[6:] == ["stop c", "stop b", "stop a"]
    text = (log_dir / "launcher.log").read_text()
    assert "stubborn: still running 0.3 s after SIGINT; sending SIGTERM" in text
    assert "stubborn: still running 0.3 s after SIGTERM; sending SIGKILL" in text
    assert "broken: failed: exit code 3 (optional" in text
    assert la.status()["stubborn"].last_rc == -signal.SIGKILL
    done = read_pids(log_dir)
    assert done["finished"] and done["services"]["a"]["state"] == STOPPED


def test_required_never_ready_fails_and_cancels_pending_respawn(tmp_path: Path, namespace: str, dummy: Path) -> None:
    """A required service without its token within ready_timeout fails the launch; the
    shutdown that follows cancels a respawn still 60 s away and starts nothing new."""
    m = manifest_from_dict(
        {
            "services": {
                "flaky": {
                    "command": [sys.executable, "-c", "raise SystemExit(1)"],
                    "readiness": "none",
                    "required": False,
                    "respawn": True,
                    "respawn_delay": 60,
                },
                "mute": svc(dummy, "--no-ready", ready_timeout=3.0, after=["flaky"]),
                "later": svc(dummy, after=["mute"]),
            }
        }
    )
    la = Launcher(m, Settings(namespace=namespace), log_dir=tmp_path, hub=f"tcp/127.0.0.1:{free_port()}")
    la.start()
    try:
        with pytest.raises(LaunchFailed, match="mute"):
            la.wait_ready(timeout=60)
        assert la.wait(timeout=45) == 1
    finally:
        la.stop(timeout=30)
    st = la.status()
    assert st["mute"].state == FAILED and "not ready within 3 s" in st["mute"].reason
    assert st["flaky"].state == STOPPED and len(st["flaky"].pids) == 1  # never respawned
    assert st["later"].state == STOPPED and st["later"].pids == ()  # never started
    assert "required service mute failed" in la.failure
    assert "flaky: pending respawn cancelled" in (tmp_path / "launcher.log").read_text()
    assert procs.wait_dead(list(st["mute"].pids)) == []


def test_kill9_respawns_then_kill9_launcher_leaves_no_child(
    tmp_path: Path, namespace: str, dummy: Path, spawn: Spawn
) -> None:
    grand = tmp_path / "grandchild.pid"
    manifest = write_manifest(
        tmp_path / "m.toml",
        {
            "worker": svc(dummy, respawn=True, respawn_delay=0.2, respawn_max_retries=2),
            "keeper": svc(dummy, "--grandchild", str(grand)),
        },
    )
    log_dir = tmp_path / "logs"
    la = launch_cli(spawn, manifest, log_dir, namespace)
    assert wait_for(lambda: state(log_dir, "worker").get("ready") and state(log_dir, "keeper").get("ready"), 60)
    old = state(log_dir, "worker")["pid"]
    os.kill(old, signal.SIGKILL)
    assert wait_for(
        lambda: state(log_dir, "worker").get("ready") and state(log_dir, "worker").get("pid") not in (None, old),
        60,
    ), read_pids(log_dir)
    w = state(log_dir, "worker")
    assert w["restarts"] == 1 and w["pids"][0] == old and len(w["pids"]) == 2
    assert w["reason"] == "killed by SIGKILL"
    doc = read_pids(log_dir)
    assert doc["launcher_pid"] == la.pid
    pids = [*doc["all_pids"], int(grand.read_text())]
    live = [p for p in pids if procs.pid_alive(p)]
    assert len(live) == 3  # new worker, keeper, its grandchild
    os.kill(la.pid, signal.SIGKILL)
    la.wait(timeout=10)
    assert procs.wait_dead(pids, timeout=10) == []


def test_required_crash_beyond_retries_exits_1(tmp_path: Path, namespace: str, dummy: Path, spawn: Spawn) -> None:
    manifest = write_manifest(
        tmp_path / "m.toml",
        {
            "steady": svc(dummy),
            "crasher": {
                "command": [sys.executable, "-c", "raise SystemExit(7)"],
                "readiness": "none",
                "respawn": True,
                "respawn_delay": 0.1,
                "respawn_max_retries": 2,
                "after": ["steady"],
            },
        },
    )
    log_dir = tmp_path / "logs"
    la = launch_cli(spawn, manifest, log_dir, namespace)
    assert la.wait(timeout=60) == 1
    doc = read_pids(log_dir)
    c = doc["services"]["crasher"]
    assert c["state"] == FAILED and c["restarts"] == 2 and len(c["pids"]) == 3 and c["last_rc"] == 7
    assert doc["services"]["steady"]["state"] == STOPPED
    assert "required service crasher failed: exit code 7; no respawns left after 2" in doc["failure"]
    assert procs.wait_dead(doc["all_pids"]) == []
    console = (tmp_path / "launcher.out").read_text()
    assert "crasher: exit code 7; respawn 1 in 0.1 s" in console
    assert "crasher: exit code 7; respawn 2 in 0.2 s" in console  # the delay doubles


def test_slow_console_never_blocks_a_child(tmp_path: Path, namespace: str, dummy: Path) -> None:
    """Nobody reads the launcher's stdout: a service that prints 30,000 lines still gets
    ready, and its log file has every line."""
    n = 30_000
    manifest = write_manifest(tmp_path / "m.toml", {"flood": svc(dummy, "--flood", str(n))})
    log_dir = tmp_path / "logs"
    hub = f"tcp/127.0.0.1:{free_port()}"
    argv = procs.python_module(
        "services.run.launcher", str(manifest), "--log-dir", str(log_dir), "--hub", hub, "--namespace", namespace
    )
    p = procs.spawn(argv, env={"PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        assert wait_for(lambda: state(log_dir, "flood").get("ready"), 90), read_pids(log_dir)

        def flood_lines() -> int:
            return sum(1 for line in (log_dir / "flood.log").read_text().splitlines() if line.startswith("flood"))

        assert wait_for(lambda: flood_lines() == n, 60), flood_lines()  # the pump may lag a little
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=60)
    finally:
        procs.stop(p)
    assert p.returncode == 0
    text = out.decode()
    assert "flood    | flood line 000000" in text  # the merged view, prefixed
    assert "console line(s) dropped (console too slow)" in text  # and honest about what it left out


def test_hub_already_taken_is_one_line_and_exit_1(tmp_path: Path, hub: Settings) -> None:
    manifest = write_manifest(tmp_path / "m.toml", {"t": {"command": ["true"], "readiness": "none"}})
    taken = hub.connect[0]  # the fixture's peer listens there
    r = subprocess.run(
        procs.python_module("services.run.launcher", str(manifest), "--hub", taken, "--log-dir", str(tmp_path / "l")),
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and taken in lines[0] and "--hub" in lines[0], r.stderr
    assert not (tmp_path / "l" / "t.log").exists()  # nothing was started


def test_child_whose_parent_dies_before_prctl_never_runs(tmp_path: Path) -> None:
    """The fork -> prctl window: a parent that dies there leaves a re-parented child that no
    PDEATHSIG will ever reach. The child's setup must notice and exit before it execs. Here the
    window is held open on purpose: the parent forks and exits, the child waits until it has
    been re-parented, then runs the very setup ``procs.spawn`` runs between fork and exec."""
    marker = tmp_path / "ran"
    script = f"""
import os, sys, time
sys.path.insert(0, {str(ROOT)!r})
from services.run import procs
parent = os.getpid()
r, w = os.pipe()
if os.fork() == 0:  # child
    os.close(r)
    os.write(w, str(os.getpid()).encode()); os.close(w)
    while os.getppid() == parent:
        time.sleep(0.01)
    procs._set_pdeathsig(parent)
    open({str(marker)!r}, "w").write("ran")  # only if the setup let it through
    os._exit(0)
os.close(w)
print(os.read(r, 32).decode(), flush=True)
os._exit(0)  # the parent dies inside the window
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=30)
    child = int(out.stdout.strip())
    assert procs.wait_dead([child], timeout=10) == []
    assert not marker.exists()
    # and the same setup, parent alive, lets the child through
    ok = subprocess.run(
        [sys.executable, "-c", f"import os, sys; sys.path.insert(0, {str(ROOT)!r}); from services.run import procs; "
         f"procs._set_pdeathsig(os.getppid()); print('through')"],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    assert ok.returncode == 0 and ok.stdout.strip() == "through", ok.stderr
