"""Replay and info: byte-for-byte republishing with timing, filters, clock, loop, truncated files.

Timing tolerance at ``--rate 1``: every gap between consecutive replayed
messages (in receive order) is within 20 ms + 10 % of the recorded gap.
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

import pytest
import zenoh
from conftest import child_env, wait_for
from test_recorder import recorder_json, start_recorder, tele

from protocols.codec import decode, decode_header, encode
from protocols.keys import Keys
from protocols.messages import Clock
from protocols.node import Node
from protocols.session import Settings
from services.nodes.recorder.core import Ledger, McapSink
from services.nodes.recorder.reader import (
    McapFileError,
    iter_merged,
    iter_messages,
    recording_files,
    recording_parts,
    scan,
)
from services.run import procs
from services.tools.mcapinfo import describe

Spawn = Callable[..., subprocess.Popen[bytes]]
GAP_ABS_S = 0.020
GAP_REL = 0.10


def cli(*args: str) -> list[str]:
    return procs.python_module("services.cli", *args)


def run_cli(hub: Settings, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, **child_env(hub)}
    return subprocess.run(cli(*args), env=env, capture_output=True, text=True, timeout=timeout)


class Collector:
    """The test's own raw subscriber: (key, payload, receive time) of everything under the namespace."""

    def __init__(self, node: Node) -> None:
        self.items: list[tuple[str, bytes, int]] = []
        self._lock = threading.Lock()

        def cb(sample: zenoh.Sample) -> None:
            with self._lock:
                self.items.append((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

        node.subscribe_raw(node.keys.all, cb)

    def count(self) -> int:
        with self._lock:
            return len(self.items)


def synthetic(path: Path, ns: str) -> list[tuple[str, bytes, int]]:
    """A recording made without zenoh: keys toy/a and toy/b, 0.1 s apart over 2 s, no clock."""
    keys = Keys(ns)
    t0 = 1_700_000_000_000_000_000
    items = []
    for i in range(20):
        items.append(
            (keys.toy("a"), encode(tele(i, "a"), seq=i, stamp_ns=t0 + i * 100_000_000, src="a"), t0 + i * 100_000_000)
        )
        items.append(
            (
                keys.toy("b"),
                encode(tele(i, "b"), seq=i, stamp_ns=t0 + i * 100_000_000, src="b"),
                t0 + i * 100_000_000 + 1000,
            )
        )
    led = Ledger()
    sink = McapSink(path, metadata={"namespace": ns}, ledger=led)
    for k, p, t in items:
        h = decode_header(p)
        led.observe(k, h.src, h.seq)
        sink.write(k, p, t, h)
    sink.close()
    return items


def test_replay_into_second_recorder_is_byte_equal_and_keeps_timing(
    spawn: Spawn, hub: Settings, tmp_path: Path
) -> None:
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"
    with Node("test", hub) as node:
        rec1 = start_recorder(spawn, hub, node, first, "rec1")
        toys = [
            spawn(
                procs.python_module("services.nodes.toy", "--name", "fast", "--rate", "50", "--count", "50", "--exit"),
                env=child_env(hub),
            ),
            spawn(
                procs.python_module("services.nodes.toy", "--name", "slow", "--rate", "7", "--count", "8", "--exit"),
                env=child_env(hub),
            ),
        ]
        for t in toys:
            assert t.wait(timeout=60) == 0
        assert procs.stop(rec1) == 0
        rec2 = start_recorder(spawn, hub, node, second, "rec2")
        r = run_cli(hub, "replay", str(first), "--rate", "1", "--no-progress")
        assert r.returncode == 0, r.stderr
        assert "replayed 58 messages on 2 keys" in r.stdout
        assert procs.stop(rec2) == 0
    assert recorder_json(tmp_path / "rec2.log")["missing"] == 0

    a = list(iter_messages(first))
    b = list(iter_messages(second))
    assert len(a) == 58
    assert [(m.key, m.data) for m in a] == [(m.key, m.data) for m in b]  # byte for byte, same order
    for m in b:  # the replayed payload still carries the original sender's stamp and sequence
        h = decode_header(m.data)
        assert m.publish_time == h.stamp_ns and h.src.startswith(("fast:", "slow:"))
    bad = []
    for i in range(1, len(a)):
        g_a = (a[i].log_time - a[i - 1].log_time) / 1e9
        g_b = (b[i].log_time - b[i - 1].log_time) / 1e9
        if abs(g_b - g_a) > GAP_ABS_S + GAP_REL * g_a:
            bad.append((i, round(g_a, 4), round(g_b, 4)))
    assert not bad, f"gaps outside 20 ms + 10 %: {bad}"
    span_a = (a[-1].log_time - a[0].log_time) / 1e9
    span_b = (b[-1].log_time - b[0].log_time) / 1e9
    assert span_a > 0.9 and abs(span_b - span_a) <= GAP_ABS_S + GAP_REL * span_a


def test_replay_filters_window_and_synthesized_clock(hub: Settings, tmp_path: Path) -> None:
    path = tmp_path / "syn.mcap"
    items = synthetic(path, hub.namespace)
    keys = Keys(hub.namespace)
    with Node("test", hub) as node:
        got = Collector(node)
        r = run_cli(
            hub,
            "replay",
            str(path),
            "--rate",
            "0",
            "--no-progress",
            "--keys",
            keys.toy("a"),
            "--start-offset",
            "0.5",
            "--duration",
            "1.0",
            "--clock",
        )
        assert r.returncode == 0, r.stderr
        assert wait_for(lambda: got.count() >= 20, timeout=10)
        time.sleep(0.2)
    replayed = [(k, p) for k, p, _ in got.items if k == keys.toy("a")]
    # t = 0.5 .. 1.4 s of key a only: ticks 5..14
    assert replayed == [(k, p) for k, p, t in items if k == keys.toy("a")][5:15]
    assert not [k for k, _p, _t in got.items if k == keys.toy("b")]
    clocks = [decode(p, Clock)[1] for k, p, _ in got.items if k == keys.clock]
    assert [c.tick for c in clocks] == list(range(10))  # 10 Hz over the 1 s window
    assert [round(c.sim_time, 6) for c in clocks] == [round(0.1 * i, 6) for i in range(10)]
    assert all(abs(c.dt - 0.1) < 1e-9 for c in clocks)


def test_replay_loop_and_recorded_clock_is_reemitted(hub: Settings, tmp_path: Path) -> None:
    ns = hub.namespace
    keys = Keys(ns)
    path = tmp_path / "clock.mcap"
    led = Ledger()
    sink = McapSink(path, metadata={"namespace": ns}, ledger=led)
    payloads = []
    for i in range(5):
        p = encode(Clock(tick=i, sim_time=0.1 * i, dt=0.1), seq=i, src="sim")
        payloads.append(p)
        sink.write(keys.clock, p, 1_000_000 + i * 1000, decode_header(p))
        q = encode(tele(i), seq=i, src="t")
        sink.write(keys.toy("t"), q, 1_000_500 + i * 1000, decode_header(q))
    sink.close()
    with Node("test", hub) as node:
        got = Collector(node)
        env = child_env(hub)
        # --exclude everything but --clock: the recorded Clock messages still go out; --loop repeats them
        p = subprocess.Popen(
            cli("replay", str(path), "--rate", "0", "--loop", "--no-progress", "--exclude", f"{ns}/**", "--clock"),
            env={**os.environ, **env},
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            assert wait_for(lambda: got.count() >= 15, timeout=20)
        finally:
            p.send_signal(signal.SIGINT)
            out, err = p.communicate(timeout=20)
        assert p.returncode == 0, err
        assert "passes" in out
    clocks = [pl for k, pl, _ in got.items if k == keys.clock]
    assert not [k for k, _p, _t in got.items if k != keys.clock]
    assert clocks[:15] == payloads * 3  # re-emitted byte for byte, three passes at least


def test_kill9_recorder_then_info_and_replay_the_truncated_file(spawn: Spawn, hub: Settings, tmp_path: Path) -> None:
    out = tmp_path / "killed.mcap"
    with Node("test", hub) as node:
        rec = start_recorder(spawn, hub, node, out, "rec1")
        toy = spawn(
            procs.python_module("services.nodes.toy", "--name", "steady", "--rate", "200", "--count", "0"),
            env=child_env(hub),
        )
        assert wait_for(lambda: out.stat().st_size > 20_000, timeout=30)
        time.sleep(1.0)
        kill_ns = time.time_ns()
        rec.send_signal(signal.SIGKILL)
        rec.wait(timeout=10)
        assert procs.stop(toy) == 0

        info = scan(out)
        assert info.truncated and "no footer" in info.truncation
        msgs = list(iter_messages(out))
        seqs = [decode_header(m.data).seq for m in msgs]
        assert seqs == list(range(len(seqs)))  # everything up to the cut, nothing missing
        assert msgs[-1].log_time >= kill_ns - 1_000_000_000  # at most the last second is lost

        r = run_cli(hub, "info", str(out))
        assert r.returncode == 0, r.stderr
        assert "truncated:   yes" in r.stdout and f"messages:    {len(msgs)}" in r.stdout
        d = json.loads(run_cli(hub, "info", str(out), "--json").stdout)
        assert d["truncated"] is True and d["messages"] == len(msgs)

        got = Collector(node)
        r = run_cli(hub, "replay", str(out), "--rate", "0", "--no-progress", "--keys", node.keys.toy("steady"))
        assert r.returncode == 0, r.stderr
        assert "truncated" in r.stderr and "from a truncated file" in r.stdout
        key = node.keys.toy("steady")
        assert wait_for(lambda: got.count() >= len(msgs), timeout=10)
        time.sleep(0.2)
    assert [p for k, p, _ in got.items if k == key] == [m.data for m in msgs]


def test_info_json_describes_channels(tmp_path: Path) -> None:
    path = tmp_path / "syn.mcap"
    synthetic(path, "ns")
    d = describe(scan(path))
    assert d["messages"] == 40 and not d["truncated"]
    assert abs(d["duration_s"] - 1.900001) < 1e-6
    chans = {c["key"]: c for c in d["channels"]}
    assert set(chans) == {"ns/toy/a", "ns/toy/b"}
    a = chans["ns/toy/a"]
    assert (a["messages"], a["schema"], a["schema_version"], a["message_encoding"]) == (
        20,
        "apprentice.Telemetry",
        1,
        "msgpack",
    )
    assert abs(a["rate_hz"] - 10.0) < 1e-6
    assert d["recorder_stats"]["received"] == 40 and d["recorder_stats"]["missing"] == 0
    assert d["compression"] == {"zstd": 1}


# ------------------------------------------------------------------ split sets and several files


def split_recording(out: Path, ns: str, *, n: int = 60, split_s: float = 1.0) -> list[tuple[str, bytes, int]]:
    """What ``apprentice record -o out --split-duration split_s`` writes: 10 Hz on two keys,
    parts out_000.mcap, out_001.mcap, ... (the recorder's own McapSink)."""
    keys = Keys(ns)
    t0 = 1_700_000_000_000_000_000
    items = []
    for i in range(n):
        for name, off in (("a", 0), ("b", 1000)):
            p = encode(tele(i, name), seq=i, stamp_ns=t0 + i * 100_000_000, src=name)
            items.append((keys.toy(name), p, t0 + i * 100_000_000 + off))
    led = Ledger()
    sink = McapSink(out, metadata={"namespace": ns}, ledger=led, split_ns=int(split_s * 1e9))
    for k, p, t in items:
        h = decode_header(p)
        led.observe(k, h.src, h.seq)
        sink.write(k, p, t, h)
    sink.close()
    assert not out.exists() and len(sink.files) == n // 10 / split_s
    return items


def test_recording_parts_resolve_a_split_set_and_refuse_a_hole(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    split_recording(out, "ns")
    parts = recording_parts(out)
    assert [p.name for p in parts] == [f"run_{i:03d}.mcap" for i in range(6)]
    assert recording_parts(parts[2]) == [parts[2]]  # a part named on its own is just that file
    assert recording_files([out, parts[0], parts[5]]) == parts  # each file once, in set order
    (tmp_path / "run_003.mcap").unlink()
    with pytest.raises(McapFileError, match=r"run.mcap: split set of 5 parts is missing run_003.mcap"):
        recording_parts(out)
    with pytest.raises(McapFileError, match=r"nope.mcap: no such file \(nor a split set nope_000.mcap"):
        recording_parts(tmp_path / "nope.mcap")


def test_iter_merged_interleaves_recordings_made_side_by_side(tmp_path: Path) -> None:
    """Two recorders' files of one run (say one per host): merged by receive time, every message once."""
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    for path, offset, name in ((a, 0, "a"), (b, 50_000_000, "b")):  # b's messages fall between a's
        led = Ledger()
        sink = McapSink(path, metadata={"namespace": "ns"}, ledger=led)
        for i in range(10):
            p = encode(tele(i, name), seq=i, src=name)
            sink.write(f"ns/toy/{name}", p, 1_000_000_000 + i * 100_000_000 + offset, decode_header(p))
        sink.close()
    merged = [(i, m.log_time, m.key) for i, m in iter_merged([a, b])]
    assert [t for _i, t, _k in merged] == sorted(t for _i, t, _k in merged)
    assert [k for _i, _t, k in merged] == ["ns/toy/a", "ns/toy/b"] * 10
    assert {i for i, _t, k in merged if k == "ns/toy/b"} == {1}


def test_info_and_replay_of_a_split_set_by_its_recorded_name(spawn: Spawn, hub: Settings, tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    items = split_recording(out, hub.namespace)
    r = run_cli(hub, "info", str(out))
    assert r.returncode == 0, r.stderr
    assert "recording:   6 files" in r.stdout and "messages:    120" in r.stdout and "truncated:   none" in r.stdout
    d = json.loads(run_cli(hub, "info", str(out), "--json").stdout)
    assert [Path(f).name for f in d["total"]["files"]] == [f"run_{i:03d}.mcap" for i in range(6)]
    assert sum(p["messages"] for p in d["parts"]) == d["total"]["messages"] == 120
    assert {c["key"]: c["messages"] for c in d["total"]["channels"]} == {
        Keys(hub.namespace).toy("a"): 60,
        Keys(hub.namespace).toy("b"): 60,
    }
    assert abs(d["total"]["duration_s"] - 5.9) < 1e-3

    second = tmp_path / "second.mcap"
    with Node("test", hub) as node:
        rec = start_recorder(spawn, hub, node, second, "rec2")
        r = run_cli(hub, "replay", str(out), "--rate", "0", "--no-progress")
        assert r.returncode == 0, r.stderr
        assert "replayed 120 messages on 2 keys" in r.stdout and "from 6 files" in r.stdout
        assert procs.stop(rec) == 0
    assert recorder_json(tmp_path / "rec2.log")["missing"] == 0
    assert [(m.key, m.data) for m in iter_messages(second)] == [(k, p) for k, p, _t in items]  # across the seams

    (tmp_path / "run_002.mcap").unlink()
    for command in ("info", "replay"):
        r = run_cli(hub, command, str(out))
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1, r.stderr
        assert "run.mcap: split set of 5 parts is missing run_002.mcap" in lines[0] and "Traceback" not in r.stderr


def test_replay_to_another_namespace_keeps_payloads(hub: Settings, tmp_path: Path) -> None:
    """A recording of namespace ``lab`` played into the test's namespace: same bytes, new keys,
    the clock too; --keys still names the recorded keys."""
    path = tmp_path / "lab.mcap"
    items = synthetic(path, "lab")
    ns = hub.namespace
    with Node("test", hub) as node:
        got = Collector(node)
        r = run_cli(
            hub, "replay", str(path), "--rate", "0", "--no-progress", "--to-namespace", ns,
            "--keys", "lab/toy/a", "--clock",
        )  # fmt: skip
        assert r.returncode == 0, r.stderr
        assert f"lab -> {ns}" in r.stdout
        assert wait_for(lambda: got.count() >= 20 + 20, timeout=10)
        time.sleep(0.2)
    assert [(k, p) for k, p, _t in got.items if k != f"{ns}/sim/clock"] == [
        (f"{ns}/toy/a", p) for k, p, _t in items if k == "lab/toy/a"
    ]
    assert sum(1 for k, _p, _t in got.items if k == f"{ns}/sim/clock") == 20  # 10 Hz over 1.9 s
    r = run_cli(hub, "replay", str(path), "--to-namespace", "a//b")
    assert r.returncode == 2 and "--to-namespace 'a//b'" in r.stderr and "Traceback" not in r.stderr
