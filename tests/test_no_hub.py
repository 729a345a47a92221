"""Standalone tools on the embedded default (issue 21): with no hub they say so in one line and how to
start one; a replay that nobody heard is not a success; replay-ctl answers with the state after its
command. Real processes on loopback: a hub (the conftest's), a replay, topic echo, replay-ctl."""

from __future__ import annotations

import os
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from conftest import child_env, free_port, wait_for
from test_replay_info import synthetic

from protocols.session import Settings
from services.run import procs

pytestmark = pytest.mark.integration
Spawn = Callable[..., subprocess.Popen[bytes]]


def _cli(env: dict[str, str], *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    argv = procs.python_module("services.cli", *args)
    return subprocess.run(argv, env={**os.environ, **env}, capture_output=True, text=True, timeout=timeout)


WHY = (
    "no zenoh hub at {endpoint} (nothing listens there): start one in another terminal ('apprentice router'), "
    "or run this beside 'apprentice run' or 'apprentice launch', whose launcher listens there"
)


@pytest.mark.parametrize("argv", [["node", "list"], ["replay-ctl", "status"]])
def test_a_tool_that_asks_with_no_hub_fails_in_one_line(argv: list[str], namespace: str) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there
    r = _cli({"APPRENTICE_CONNECT": endpoint, "APPRENTICE_NS": namespace}, *argv)
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [f"apprentice {argv[0]}: failed: " + WHY.format(endpoint=endpoint)]


def test_a_listening_tool_with_no_hub_says_so_and_keeps_listening(namespace: str) -> None:
    """topic echo may be started before the hub (zenoh retries the connection): it says so, then listens."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {"APPRENTICE_CONNECT": endpoint, "APPRENTICE_NS": namespace}
    r = _cli(env, "topic", "echo", "sim/clock", "--duration", "2")
    assert r.returncode == 0 and not r.stdout, (r.stdout, r.stderr)
    assert r.stderr.strip().splitlines() == [
        "apprentice topic: waiting: " + WHY.format(endpoint=endpoint),
        f"apprentice topic echo: 0 message(s) on {namespace}/sim/clock",
    ]


def test_replay_with_no_hub_says_so(namespace: str, tmp_path: Path) -> None:
    path = tmp_path / "syn.mcap"
    synthetic(path, namespace)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    r = _cli({"APPRENTICE_CONNECT": endpoint, "APPRENTICE_NS": namespace}, "replay", str(path), "--no-progress")
    assert r.returncode == 1 and "replayed" not in r.stdout, (r.stdout, r.stderr)
    assert f"no zenoh hub at {endpoint}" in r.stderr and "apprentice router" in r.stderr


def test_a_replay_nobody_hears_is_no_success(hub: Settings, tmp_path: Path) -> None:
    path = tmp_path / "syn.mcap"
    synthetic(path, hub.namespace)
    r = _cli(child_env(hub), "replay", str(path), "--no-progress", "--rate", "0", "--wait", "0.5")
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert "replayed" not in r.stdout and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("apprentice replay: failed: sent 40 messages on 2 keys")
    assert "no subscriber matched any of them: nothing heard them" in r.stderr


def test_a_replay_heard_by_topic_echo_succeeds(spawn: Spawn, hub: Settings, tmp_path: Path) -> None:
    path = tmp_path / "syn.mcap"
    synthetic(path, hub.namespace)
    echo = spawn(
        procs.python_module("services.cli", "topic", "echo", "toy/**", "--count", "40"),
        env=child_env(hub),
        log="echo.log",
    )
    time.sleep(1.0)  # the echo's session and subscriber (the replay waits up to --wait for it too)
    r = _cli(child_env(hub), "replay", str(path), "--no-progress", "--wait", "20")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("replayed 40 messages on 2 keys"), r.stdout
    assert echo.wait(timeout=60) == 0
    got = (tmp_path / "echo.log").read_text().splitlines()
    assert sum(1 for line in got if "apprentice.Telemetry" in line) == 40


def test_replay_ctl_pause_and_resume_print_the_state_after_the_command(
    spawn: Spawn, hub: Settings, tmp_path: Path
) -> None:
    path = tmp_path / "syn.mcap"
    synthetic(path, hub.namespace)  # 2 s of messages, 0.1 s apart
    echo = spawn(procs.python_module("services.cli", "topic", "echo", "toy/**"), env=child_env(hub), log="echo.log")
    time.sleep(1.0)
    spawn(
        procs.python_module("services.cli", "replay", str(path), "--no-progress", "--rate", "0.2", "--stay"),
        env=child_env(hub),
        log="replay.log",
    )  # 10 s of wall time at rate 0.2

    def ctl(*args: str) -> subprocess.CompletedProcess[str]:
        return _cli(child_env(hub), "replay-ctl", *args)

    assert wait_for(lambda: ctl("status").stdout.startswith("playing"), timeout=30)
    for _ in range(2):
        r = ctl("pause")
        assert r.returncode == 0 and r.stdout.startswith("paused at "), (r.stdout, r.stderr)
        r = ctl("resume")
        assert r.returncode == 0 and r.stdout.startswith("playing at "), (r.stdout, r.stderr)
    assert echo.poll() is None
