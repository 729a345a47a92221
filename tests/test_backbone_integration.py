"""The backbone end to end: ``apprentice launch deploy/toys.toml`` runs the recorder and two
toy publishers as separate OS processes; after the stop, the MCAP file holds every message
of each publisher, once, in order.

Real processes, real zenoh sessions on a free loopback port (the launcher is the hub), a
real MCAP file read with the mcap reader, headers decoded with protocols.codec.
"""

from __future__ import annotations

import json
import signal
import subprocess
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

from conftest import ROOT, free_port, wait_for
from mcap.reader import make_reader

from protocols.codec import decode, decode_header
from protocols.keys import Keys
from protocols.messages import Telemetry
from services.run import procs
from services.run.launcher import load_manifest

Spawn = Callable[..., subprocess.Popen[bytes]]
MANIFEST = ROOT / "deploy" / "toys.toml"


def services(log_dir: Path) -> dict[str, Any]:
    try:
        return dict(json.loads((log_dir / "pids.json").read_text())["services"])
    except (OSError, ValueError, KeyError):
        return {}


def expected_count(toy: str) -> int:
    args = list(load_manifest(MANIFEST).get(toy).args)
    return int(args[args.index("--count") + 1])


def test_toys_and_recorder_every_message_in_order(tmp_path: Path, namespace: str, spawn: Spawn) -> None:
    log_dir = tmp_path / "logs"
    hub = f"tcp/127.0.0.1:{free_port()}"
    la = spawn(
        procs.python_module(
            "services.run.launcher", str(MANIFEST), "--log-dir", str(log_dir), "--hub", hub, "--namespace", namespace
        ),
        env={"PYTHONPATH": str(ROOT)},
        log="launcher.out",
    )

    def toys_done() -> bool:
        s = services(log_dir)
        return all(s.get(t, {}).get("state") == "completed" for t in ("toyA", "toyB")) or la.poll() is not None

    assert wait_for(toys_done, 90), (tmp_path / "launcher.out").read_text()
    assert la.poll() is None, (tmp_path / "launcher.out").read_text()
    s = services(log_dir)
    assert s["recorder"]["state"] == "ready" and s["toyA"]["last_rc"] == 0 and s["toyB"]["last_rc"] == 0
    pids = [p for v in s.values() for p in v["pids"]]
    la.send_signal(signal.SIGINT)
    assert la.wait(timeout=60) == 0, (tmp_path / "launcher.out").read_text()
    assert procs.wait_dead(pids) == []
    assert services(log_dir)["recorder"]["last_rc"] == 0  # stopped by SIGINT, not escalated

    keys = Keys(namespace)
    seqs: dict[str, list[int]] = defaultdict(list)
    ticks: dict[str, list[int]] = defaultdict(list)
    srcs: dict[str, set[str]] = defaultdict(set)
    log_times: list[int] = []
    with open(log_dir / "toys.mcap", "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema is not None and schema.name == "apprentice.Telemetry"
            assert channel.message_encoding == "msgpack"
            h = decode_header(message.data, key=channel.topic)
            _, msg = decode(message.data, Telemetry, key=channel.topic)
            seqs[channel.topic].append(h.seq)
            ticks[channel.topic].append(msg.tick)
            srcs[channel.topic].add(h.src)
            assert message.publish_time == h.stamp_ns
            log_times.append(message.log_time)
    assert set(seqs) == {keys.toy("toyA"), keys.toy("toyB")}
    for toy in ("toyA", "toyB"):
        k, n = keys.toy(toy), expected_count(toy)
        assert len(srcs[k]) == 1  # one publisher process per toy
        assert seqs[k] == list(range(n)), f"{k}: {len(seqs[k])} of {n}, first gaps {_gaps(seqs[k], n)[:5]}"
        assert ticks[k] == list(range(n))
    assert log_times == sorted(log_times)  # messages stored in arrival order

    recorder_log = (log_dir / "recorder.log").read_text()
    for toy in ("toyA", "toyB"):
        row = next(line.split() for line in recorder_log.splitlines() if line.strip().startswith(keys.toy(toy)))
        assert row[1:4] == ["1", str(expected_count(toy)), "0"], row  # pubs, received, missing
    console = (tmp_path / "launcher.out").read_text()
    assert "toyA     | " in console and "recorder | " in console  # the merged view, prefixed
    order = [line.split(": ")[0].split("| ")[-1] for line in console.splitlines() if ": stopped" in line]
    assert order == ["recorder"]  # the toys had completed; only the recorder was left to stop


def _gaps(seqs: list[int], n: int) -> list[int]:
    have = set(seqs)
    return [i for i in range(n) if i not in have]
