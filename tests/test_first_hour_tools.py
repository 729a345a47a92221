"""Tools beside a default run find it by themselves, and a run can be watched at 1x (issue 21).

The records of live runs (protocols/live_runs.py) and how a tool's session picks one
(protocols/session.py tool_settings) are checked in-process; then a real ``apprentice run
--realtime`` (one trial, one debris, 12 sim s, its own router on a free port) with a real
``apprentice topic echo`` and ``node list`` beside it, given no option but the key: they must join
it, say so, and hear its clock at the wall clock's pace; its record is gone when it ends. Each test
has its own runtime directory (``$APPRENTICE_RUNTIME_DIR``), so no other run on the machine is seen.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from conftest import ROOT, free_port, wait_for
from test_replay_info import synthetic

from protocols import live_runs
from protocols.session import ConfigError, add_arguments, settings_from_args
from services.run import procs

Spawn = Callable[..., subprocess.Popen[bytes]]


@pytest.fixture
def runtime(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A runtime directory of this test's own, and no session variable of the caller's."""
    d = tmp_path / "rt"
    monkeypatch.setenv(live_runs.ENV_RUNTIME_DIR, str(d))
    for k in [k for k in os.environ if k.startswith("APPRENTICE_") and k != live_runs.ENV_RUNTIME_DIR]:
        monkeypatch.delenv(k)
    return d


def tool_args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_arguments(p, tool=True)
    return p.parse_args(list(argv))


def fake_run(tmp_path: Path, name: str, endpoint: str = "tcp/127.0.0.1:7447") -> Path:
    """A run's --out with an operator credential as the run writes it (mode 600)."""
    out = tmp_path / name
    cred = out / "secure" / "credentials" / "operator.toml"
    cred.parent.mkdir(parents=True)
    fd = os.open(cred, os.O_WRONLY | os.O_CREAT, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(
            f'namespace = "apprentice"\n[zenoh]\nmode = "client"\nconnect = ["{endpoint}"]\nlisten = []\n'
            '[zenoh.transport.auth.usrpwd]\nuser = "operator"\npassword = "x"\n'
        )
    return out


def record(runtime: Path, out: Path, pid: int, endpoint: str = "tcp/127.0.0.1:7447") -> Path:
    """A live-run record for ``pid`` as :func:`live_runs.register` writes it."""
    runtime.mkdir(mode=0o700, exist_ok=True)
    body = {
        "pid": pid,
        "start_ticks": live_runs._start_ticks(pid),
        "out": str(out.resolve()),
        "endpoint": endpoint,
        "namespaces": ["apprentice"],
        "credential": str(out / "secure" / "credentials" / "operator.toml"),
    }
    path = runtime / f"run-{pid}.json"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o600)
    with os.fdopen(fd, "w") as f:
        json.dump(body, f)
    return path


# ------------------------------------------------------------------ records and the tools' choice


def test_a_run_is_registered_while_it_runs_and_gone_after(runtime: Path, tmp_path: Path) -> None:
    out = fake_run(tmp_path, "a")
    cred = out / "secure" / "credentials" / "operator.toml"
    with live_runs.register(out, "tcp/127.0.0.1:7447", ["apprentice"], cred) as path:
        assert path is not None and oct(path.stat().st_mode & 0o777) == "0o600"
        assert oct(runtime.stat().st_mode & 0o777) == "0o700"
        (run,) = live_runs.live_runs()
        assert (run.pid, run.out, run.credential) == (os.getpid(), str(out.resolve()), str(cred.resolve()))
        s = settings_from_args(tool_args())
        assert s.source == str(cred.resolve()) and s.connect == ("tcp/127.0.0.1:7447",) and s.mode == "client"
        assert s.joined and s.joined.startswith(f"joined the run in {out} (pid {os.getpid()}")
    assert not path.exists() and live_runs.live_runs() == []
    assert settings_from_args(tool_args()).source == "<embedded default>"  # no run: the old default


def test_a_record_of_a_dead_run_is_stale_and_removed(runtime: Path, tmp_path: Path) -> None:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    stale = record(runtime, fake_run(tmp_path, "a"), p.pid)
    assert live_runs.live_runs() == [] and not stale.exists()
    assert settings_from_args(tool_args()).source == "<embedded default>"


def test_a_reused_pid_is_no_match(runtime: Path, tmp_path: Path) -> None:
    path = record(runtime, fake_run(tmp_path, "a"), os.getpid())
    body = json.loads(path.read_text())
    path.write_text(json.dumps({**body, "start_ticks": body["start_ticks"] - 1}))  # another process's start
    assert live_runs.live_runs() == []


def test_records_and_credentials_others_could_touch_are_not_used(runtime: Path, tmp_path: Path) -> None:
    out = fake_run(tmp_path, "a")
    path = record(runtime, out, os.getpid())
    os.chmod(path, 0o622)  # writable by others: someone could point the tools elsewhere
    assert live_runs.live_runs() == []
    os.chmod(path, 0o600)
    os.chmod(runtime, 0o777)
    assert live_runs.live_runs() == []
    os.chmod(runtime, 0o700)
    assert len(live_runs.live_runs()) == 1
    os.chmod(out / "secure" / "credentials" / "operator.toml", 0o644)  # readable by others
    with pytest.raises(ConfigError, match=r"readable or writable by others \(mode 644; chmod 600 it\)"):
        settings_from_args(tool_args())


def test_with_several_live_runs_a_tool_does_not_guess(runtime: Path, tmp_path: Path) -> None:
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        a, b = fake_run(tmp_path, "a"), fake_run(tmp_path, "b", "tcp/127.0.0.1:7448")
        record(runtime, a, os.getpid())
        record(runtime, b, other.pid, "tcp/127.0.0.1:7448")
        with pytest.raises(ConfigError) as e:
            settings_from_args(tool_args())
        why = str(e.value)
        assert why.startswith("2 runs are live here: ") and "\n" not in why
        assert f"{a} (pid {os.getpid()}, tcp/127.0.0.1:7447)" in why
        assert f"{b} (pid {other.pid}, tcp/127.0.0.1:7448)" in why
        assert "--run DIR" in why and "APPRENTICE_DEPLOY=DIR/secure/credentials/operator.toml" in why
        s = settings_from_args(tool_args("--run", str(b)))  # picked by name
        assert s.connect == ("tcp/127.0.0.1:7448",) and s.joined and f"pid {other.pid}" in s.joined
        # an endpoint or a deploy given: no discovery at all
        assert settings_from_args(tool_args("--connect", "tcp/127.0.0.1:9")).joined is None
    finally:
        other.kill()
        other.wait()


def test_run_dir_without_a_credential_is_one_line(runtime: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"^--run .*/nothing: no run's credential at .*operator.toml \("):
        settings_from_args(tool_args("--run", str(tmp_path / "nothing")))
    out = fake_run(tmp_path, "ended")  # a run that ended: its credential, and it says there is no live run
    s = settings_from_args(tool_args("--run", str(out)))
    assert s.joined == f"using the operator credential of {out} (no live run of this user is registered there)"


# ------------------------------------------------------------------ a real run beside real tools


def _env(runtime: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("APPRENTICE_")}
    return {**env, live_runs.ENV_RUNTIME_DIR: str(runtime), "PYTHONPATH": str(ROOT)}


def _cli(runtime: Path, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    argv = procs.python_module("services.cli", *args)
    return subprocess.run(argv, env=_env(runtime), capture_output=True, text=True, timeout=timeout)


@pytest.mark.integration
def test_tools_beside_a_realtime_run_join_it_and_hear_it_at_wall_speed(
    spawn: Spawn, runtime: Path, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    limit = 16.0
    run_argv = procs.python_module(
        "services.cli", "run", "--realtime", "--phase", "expert", "--trials", "1", "--n-debris", "1",
        "--expert-limit", str(limit), "--hub", endpoint, "--out", str(out), "--no-progress", "--no-record", "--json",
    )  # fmt: skip
    run = subprocess.Popen(run_argv, env=_env(runtime), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert wait_for(lambda: bool(live_runs.live_runs()) or run.poll() is not None, timeout=60)
        assert run.poll() is None, run.communicate()
        (live,) = live_runs.live_runs()
        assert live.pid == run.pid and live.endpoint == endpoint
        # echo the clock with no option but the key; each line stamped when it arrives
        echo = subprocess.Popen(
            procs.python_module("services.cli", "topic", "echo", "sim/clock", "--json", "--count", "16"),
            env=_env(runtime), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            heard = [(time.monotonic(), json.loads(line)["msg"]["sim_time"]) for line in echo.stdout or []]
            _, echo_err = echo.communicate(timeout=60)
        finally:
            if echo.poll() is None:
                echo.kill()
                echo.wait()
        assert echo.returncode == 0, echo_err
        joined = f"apprentice topic: joined the run in {out} (pid {run.pid}, {endpoint}), namespace apprentice"
        assert echo_err.splitlines()[0].startswith(joined), echo_err
        assert len(heard) == 16, echo_err  # heard the run: its router let the operator's credential in
        # paced: sim time advances as the wall clock does over the 15 ticks heard (3 sim s at 0.2 s a
        # tick); a lockstep run here does 10-30 sim s per wall s
        pace = (heard[-1][1] - heard[0][1]) / (heard[-1][0] - heard[0][0])
        assert 0.7 <= pace <= 1.3, heard
        nodes = _cli(runtime, "node", "list")
        assert nodes.returncode == 0 and "sim" in nodes.stdout and "apprentice node: joined the run" in nodes.stderr
        # a replay does not join (the tools' credential may not put): on the run's endpoint it is not heard,
        # and it says whose router that is and how to give the replay a hub of its own
        synthetic(tmp_path / "syn.mcap", "apprentice")
        rep = subprocess.run(
            procs.python_module("services.cli", "replay", str(tmp_path / "syn.mcap"), "--no-progress", "--rate", "0"),
            env={**_env(runtime), "APPRENTICE_CONNECT": endpoint}, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        assert rep.returncode == 1 and "replayed" not in rep.stdout, (rep.stdout, rep.stderr)
        assert f"the live run in {out} (pid {run.pid}, {endpoint}) holds that endpoint" in rep.stderr, rep.stderr
        # the live view joins as the run's viewer, and what it serves comes through the run's router
        view = spawn(procs.python_module("services.cli", "view", "--port", "0"), env=_env(runtime), log="view.log")
        view_log = tmp_path / "view.log"
        assert wait_for(lambda: "viewer: ws://" in view_log.read_text() or view.poll() is not None, timeout=30)
        time.sleep(1.5)
        procs.stop(view, sigint_s=5.0, sigterm_s=2.0)
        text = view_log.read_text()
        assert (
            f"apprentice view: joined the run in {out} (pid {run.pid}" in text and "with its viewer credential" in text
        )
        served = re.search(r"stopped: (\d+) messages", text)
        assert served and int(served[1]) > 0, text
        stdout, stderr = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            procs.stop(run, sigint_s=5.0, sigterm_s=3.0)  # type: ignore[arg-type]
    assert run.returncode == 0, stderr
    assert "tools beside this run join it by themselves" in stderr
    expert = json.loads(stdout)["expert"]
    assert expert["sim_time_s"] == [limit] and expert["ended"] == ["limit"]
    assert 0.8 <= expert["rtf"][0] <= 1.1, expert  # sim s per wall s of the phase
    assert expert["wall_s"][0] >= 0.8 * limit
    assert live_runs.live_runs() == [] and not list(runtime.glob("run-*.json"))  # its record went with it
    after = _cli(runtime, "topic", "echo", "sim/clock", "--duration", "0.5")
    assert "joined" not in after.stderr  # no run: the embedded default, as before (7447 may be another's)


def test_realtime_is_refused_with_several_stacks(runtime: Path, tmp_path: Path) -> None:
    r = _cli(runtime, "run", "--realtime", "--stacks", "2", "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    why = "--realtime paces one run to be watched: give --stacks 1, not 2"
    assert r.stderr.strip().splitlines()[-1] == f"apprentice run: error: {why}"


def test_the_shipped_secure_router_listens_on_this_machine_only() -> None:
    """deploy/secure/router.toml, the single-host recipe, opens no port on another interface; across hosts
    its listen is set to the router's LAN address on purpose (docs/security.md)."""
    from protocols.session import load_settings

    s = load_settings(ROOT / "deploy" / "secure" / "router.toml")
    assert s.listen == ("tls/127.0.0.1:7447",)
    assert 'set its `listen = ["tls/R:7447"]`' in (ROOT / "docs" / "security.md").read_text()
