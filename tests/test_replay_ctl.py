"""A replay you can steer: ``apprentice replay --start-paused`` and ``apprentice replay-ctl``.

A real replay process plays a real MCAP file (written by the recorder's own sink, 40 messages
0.1 s apart on two keys, so that a time names exactly one message); the test's own subscriber,
in this process, counts and compares byte for byte what arrives while paused, after each step,
after a seek and at a new rate; every control goes through the ``replay-ctl`` command line in a
process of its own.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import zenoh
from conftest import child_env, wait_for
from test_replay_info import synthetic

from protocols.node import Node
from protocols.session import Settings
from services import cli
from services.run import procs

pytestmark = pytest.mark.integration
Spawn = Callable[..., subprocess.Popen[bytes]]


class Arrivals:
    """(key, payload, monotonic receive time) of everything under the namespace."""

    def __init__(self, node: Node) -> None:
        self.items: list[tuple[str, bytes, float]] = []
        self._lock = threading.Lock()

        def cb(sample: zenoh.Sample) -> None:
            with self._lock:
                self.items.append((str(sample.key_expr), sample.payload.to_bytes(), time.monotonic()))

        node.subscribe_raw(f"{node.keys.ns}/toy/**", cb)

    def got(self) -> list[tuple[str, bytes]]:
        with self._lock:
            return [(k, p) for k, p, _ in self.items]

    def count(self) -> int:
        with self._lock:
            return len(self.items)

    def times(self) -> list[float]:
        with self._lock:
            return [t for _, _, t in self.items]


def ctl(hub: Settings, *args: str, timeout: float = 30) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, **child_env(hub)}
    argv = procs.python_module("services.cli", "replay-ctl", *args)
    return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout)


def status(hub: Settings, *args: str) -> dict[str, Any]:
    r = ctl(hub, *args, "--json")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 1, r.stdout  # one replay answers
    out: dict[str, Any] = json.loads(lines[0])
    return out


def settled(arrivals: Arrivals, n: int, quiet: float = 0.4) -> int:
    """Wait for ``n`` arrivals, then ``quiet`` s more: the count then (more than ``n`` is a bug)."""
    wait_for(lambda: arrivals.count() >= n, timeout=10)
    time.sleep(quiet)
    return arrivals.count()


def test_pause_step_seek_rate_resume_on_a_real_replay(spawn: Spawn, hub: Settings, tmp_path: Path) -> None:
    path = tmp_path / "syn.mcap"
    items = [(k, p) for k, p, _t in synthetic(path, hub.namespace)]  # a0 b0 a1 b1 ... a19 b19, 0.1 s apart
    with Node("test", hub) as node:
        arrivals = Arrivals(node)
        argv = procs.python_module(
            "services.cli", "replay", str(path), "--start-paused", "--stay", "--no-progress", "--wait", "5"
        )
        replay = spawn(argv, env=child_env(hub), log="replay.log")
        assert wait_for(lambda: ctl(hub, "status").returncode == 0, timeout=30)
        st = status(hub, "status")
        assert st["state"] in ("waiting", "paused") and st["sent"] == 0 and st["total"] == 40
        assert abs(st["duration_s"] - 1.9) < 1e-5  # b19 is 1 µs after a19
        # paused: nothing goes out, however long we wait
        assert wait_for(lambda: status(hub, "status")["state"] == "paused", timeout=10)
        time.sleep(1.0)
        assert arrivals.count() == 0
        # one step: exactly the first message; three more: the next three, in order, byte for byte
        st = status(hub, "step")
        assert st["state"] == "paused" and st["sent"] == 1 and st["next_key"].endswith("/toy/b")
        assert settled(arrivals, 1) == 1
        assert status(hub, "step", "3")["sent"] == 4
        assert settled(arrivals, 4) == 4
        assert arrivals.got() == items[:4]
        # seek while paused: stays paused at 1.5 s; a step sends the message recorded there
        st = status(hub, "seek", "1.5")
        assert st["state"] == "paused" and abs(st["position_s"] - 1.5) < 1e-6
        time.sleep(0.5)
        assert arrivals.count() == 4
        assert status(hub, "step")["sent"] == 5
        assert settled(arrivals, 5) == 5
        assert arrivals.got()[4] == items[30]
        # as fast as possible, resumed: the rest of the file from there, then 'ended' (--stay)
        assert status(hub, "rate", "0")["rate"] == 0.0
        status(hub, "resume")
        assert settled(arrivals, 14, quiet=0.5) == 14
        assert arrivals.got() == items[:4] + items[30:]
        st = status(hub, "status")
        assert st["state"] == "ended" and st["sent"] == 14
        # a step now is refused with the reason; nothing goes out
        r = ctl(hub, "step")
        assert r.returncode == 2 and not r.stdout, r
        assert r.stderr.strip().splitlines() == [
            "apprentice replay-ctl: error: step refused: step: the replay is at its end (seek first)"
        ]
        # pause, seek to the start, twice as fast, resume: the whole file again in ~0.95 s
        status(hub, "pause")
        assert status(hub, "seek", "0")["state"] in ("paused", "ended")
        assert wait_for(lambda: status(hub, "status")["state"] == "paused", timeout=10)
        time.sleep(0.3)
        assert arrivals.count() == 14
        status(hub, "rate", "2")
        status(hub, "resume")
        assert settled(arrivals, 54, quiet=0.5) == 54
        assert arrivals.got()[14:] == items
        t = arrivals.times()[14:]
        assert 0.75 < t[-1] - t[0] < 1.6, t[-1] - t[0]  # 1.9 s of recording at rate 2 (1.9 s at rate 1)
        assert status(hub, "status")["sent"] == 54
        replay.send_signal(signal.SIGINT)
        assert replay.wait(timeout=20) == 0
    log = (tmp_path / "replay.log").read_text()
    assert "replayed 54 messages on 2 keys" in log


@pytest.mark.parametrize(
    ("args", "word"),
    [
        (["seek", "-1"], "T"),
        (["seek", "x"], "T"),
        (["seek", "inf"], "T"),
        (["rate", "-0.5"], "R"),
        (["step", "0"], "N"),
        (["status", "--timeout", "0"], "--timeout"),
        (["warp"], "warp"),
        (["status", "--config", "/nonexistent/deploy.toml"], "deploy.toml"),
    ],
)
def test_replay_ctl_bad_input_is_one_line_and_exit_2(
    args: list[str], word: str, capsys: pytest.CaptureFixture[str]
) -> None:
    try:
        rc = cli.main(["replay-ctl", *args])
    except SystemExit as e:  # argparse
        rc = e.code  # type: ignore[assignment]
    err = capsys.readouterr().err
    assert rc == 2, (args, err)
    errors = [line for line in err.splitlines() if "error" in line]
    assert len(errors) == 1 and word in errors[0], (args, err)
    assert "Traceback" not in err


def test_replay_ctl_without_a_replay_fails_in_one_line(hub: Settings) -> None:
    r = ctl(hub, "status", "--timeout", "0.5")  # nobody answers in this namespace
    assert r.returncode == 1 and not r.stdout and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [
        f"apprentice replay-ctl: no replay answers on {hub.namespace}/replay/control within 0.5 s "
        "(is one running in this namespace?)"
    ]
    r = ctl(hub, "seek", "-1")
    assert r.returncode == 2 and r.stderr.strip().splitlines()[-1].startswith("apprentice replay-ctl seek: error:")


def test_a_seek_past_the_end_is_refused(spawn: Spawn, hub: Settings, tmp_path: Path) -> None:
    path = tmp_path / "syn.mcap"
    synthetic(path, hub.namespace)
    argv = procs.python_module("services.cli", "replay", str(path), "--start-paused", "--no-progress")
    spawn(argv, env=child_env(hub), log="replay.log")
    assert wait_for(lambda: ctl(hub, "status").returncode == 0, timeout=30)
    r = ctl(hub, "seek", "99")
    assert r.returncode == 2 and not r.stdout
    assert r.stderr.strip().splitlines() == [
        "apprentice replay-ctl: error: seek refused: seek 99: beyond the end of the replayed window (1.900 s)"
    ]
    assert status(hub, "status")["state"] in ("waiting", "paused")  # and nothing changed


def test_the_control_messages_round_trip_and_refuse_what_they_must() -> None:
    """ReplayControl / ReplayStatus / NodeInfo: the values replay-ctl and node list rely on travel, and
    the ones the replay must never act on (an unknown op, a negative rate, no step, an endless seek)
    are refused on decode (the codec's own tests cover every type of ALL_TYPES in general)."""
    import msgpack

    from protocols.codec import decode, encode, json_schema
    from protocols.errors import ProtocolError
    from protocols.messages import NodeInfo, ReplayControl, ReplayStatus

    samples = [
        ReplayControl(op="seek", time=1.5),
        ReplayControl(op="step", count=3),
        ReplayStatus(state="paused", position_s=1.5, duration_s=1.9, rate=0.0, sent=4, total=40, next_key="a/b"),
        ReplayStatus(ok=False, detail="no", state="ended", position_s=0.0, duration_s=0.0, rate=1.0, sent=0, total=0),
        NodeInfo(name="toyA", role="toy", pid=12, host="vm", src="toyA:12:abc", tokens=("ns/alive/service/toyA",)),
    ]
    for msg in samples:
        assert decode(encode(msg, seq=1, src="t"), type(msg))[1] == msg
        assert json_schema(type(msg))["title"] == type(msg).SCHEMA
    good = msgpack.unpackb(encode(ReplayControl(op="rate", rate=2.0)))
    for field, bad in (("op", "warp"), ("rate", -1.0), ("count", 0), ("time", float("inf"))):
        with pytest.raises(ProtocolError, match=field):
            decode(msgpack.packb({**good, field: bad}), ReplayControl, key="k")
