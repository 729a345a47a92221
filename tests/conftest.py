"""Shared fixtures: free loopback ports, a zenoh hub, child processes that always end."""

from __future__ import annotations

import atexit
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from protocols.node import Node  # noqa: E402
from protocols.session import Settings  # noqa: E402
from services.run import procs  # noqa: E402

# Live-run records (protocols/live_runs.py) of the runs the tests start go to a directory of this
# session's own, never the user's: a tool started by hand beside `make test` must not join a test's run.
os.environ["APPRENTICE_RUNTIME_DIR"] = _RUNTIME = tempfile.mkdtemp(prefix="apprentice-test-runtime-")
atexit.register(shutil.rmtree, _RUNTIME, True)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)


@pytest.fixture
def namespace(request: pytest.FixtureRequest) -> str:
    """A namespace of this test's own, so concurrent tests never hear each other."""
    return f"t{os.getpid()}_{abs(hash(request.node.nodeid)) % 10**8}"


@pytest.fixture
def hub(namespace: str) -> Iterator[Settings]:
    """A zenoh peer listening on a free loopback port; yields settings that connect to it."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    hub_settings = Settings(namespace=namespace, connect=(), listen=(endpoint,))
    node = Node("hub", hub_settings)
    client = Settings(namespace=namespace, connect=(endpoint,), listen=("tcp/127.0.0.1:0",))
    try:
        yield client
    finally:
        node.close()


def child_env(settings: Settings) -> dict[str, str]:
    """Environment that points a child process at the test's hub and namespace."""
    return {
        "APPRENTICE_CONNECT": ",".join(settings.connect),
        "APPRENTICE_NS": settings.namespace,
        "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
    }


@pytest.fixture
def spawn(tmp_path: Path) -> Iterator[Callable[..., subprocess.Popen[bytes]]]:
    """Start child processes; every one is ended (SIGINT, SIGTERM, SIGKILL) at teardown."""
    started: list[subprocess.Popen[bytes]] = []

    def _spawn(
        argv: list[str], *, env: dict[str, str] | None = None, log: str | None = None
    ) -> subprocess.Popen[bytes]:
        out = open(tmp_path / (log or f"child{len(started)}.log"), "wb")
        p = procs.spawn(argv, env=env, stdout=out, stderr=subprocess.STDOUT)
        out.close()
        started.append(p)
        return p

    try:
        yield _spawn
    finally:
        for p in started:
            procs.stop(p, sigint_s=3.0, sigterm_s=2.0)


def wait_for(pred: Callable[[], bool], timeout: float = 20.0, interval: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(interval)
    return pred()
