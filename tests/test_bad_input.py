"""Bad input: malformed payloads are dropped by a running service; bad files and arguments exit 2."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import threading
from collections.abc import Callable
from pathlib import Path

import msgpack
import pytest
import zenoh
from conftest import child_env, wait_for
from test_recorder import tele

from protocols.codec import decode, encode
from protocols.messages import Clock, Telemetry
from protocols.node import Node
from protocols.session import Settings
from services.nodes.recorder.core import Ledger, McapSink
from services.nodes.recorder.reader import McapFileError, scan
from services.run import procs

Spawn = Callable[..., subprocess.Popen[bytes]]


def _hdr(**over: object) -> dict[str, object]:
    d: dict[str, object] = {"_schema": "apprentice.Telemetry", "_v": 1, "_seq": 0, "_stamp": 0, "_src": "x"}
    d.update(over)
    return d


def _fields(**over: object) -> dict[str, object]:
    d: dict[str, object] = {
        "tick": 1,
        "t": 0.0,
        "x": 0.0,
        "y": 0.0,
        "z": 0.0,
        "qx": 0.0,
        "qy": 0.0,
        "qz": 0.0,
        "qw": 1.0,
    }
    d.update(over)
    return d


BAD_PAYLOADS: list[tuple[str, bytes]] = [
    ("random bytes", bytes(range(256))[::7] * 3),
    ("not msgpack", b"\xc1\xc1\xc1"),
    ("a list", msgpack.packb([1, 2, 3])),
    ("wrong type", msgpack.packb({**_hdr(), **_fields(tick="one")})),
    ("missing field", msgpack.packb({**_hdr(), **{k: v for k, v in _fields().items() if k != "qw"}})),
    ("oversized", msgpack.packb({**_hdr(), **_fields(label="L" * 65)})),
    ("unknown version", msgpack.packb({**_hdr(_v=7), **_fields()})),
    ("other type", encode(Clock(tick=1, sim_time=0.0, dt=0.1))),
    ("negative range", msgpack.packb({**_hdr(), **_fields(tick=-4)})),
]


def test_service_drops_malformed_payloads_and_keeps_serving(spawn: Spawn, hub: Settings, tmp_path: Path) -> None:
    with Node("test", hub) as node:
        inbox = node.keys.toy("in")
        echo = spawn(
            procs.python_module("services.nodes.toy", "--name", "echo1", "--echo", inbox),
            env=child_env(hub),
            log="echo.log",
        )
        assert wait_for(lambda: bool(node.alive(node.keys.alive_service("echo1"), timeout=0.5)), timeout=20)
        got: list[int] = []
        lock = threading.Lock()

        def on_echo(_k: str, _h: object, msg: Telemetry) -> None:
            with lock:
                got.append(msg.tick)

        node.subscribe(node.keys.toy("echo1"), Telemetry, on_echo)
        raw = node.session.declare_publisher(inbox, congestion_control=zenoh.CongestionControl.BLOCK)
        good = node.publisher(inbox)
        assert wait_for(lambda: raw.matching_status, timeout=10)
        # garbage first, twice over (logged once per key and reason), then good messages, then garbage again
        for _ in range(2):
            for _name, payload in BAD_PAYLOADS:
                raw.put(payload)
        for i in range(5):
            good.put(tele(100 + i))
        for _name, payload in BAD_PAYLOADS:
            raw.put(payload)
        good.put(tele(200))
        assert wait_for(lambda: len(got) == 6, timeout=10), got
        assert echo.poll() is None  # still running
        assert got == [100, 101, 102, 103, 104, 200]
        raw.undeclare()
    assert procs.stop(echo) == 0
    log = (tmp_path / "echo.log").read_text()
    assert "Traceback" not in log
    warnings = [line for line in log.splitlines() if "dropped malformed payload:" in line]
    assert len(warnings) == len(BAD_PAYLOADS)  # once per key and reason, not once per message
    assert all(inbox in w for w in warnings)
    assert any("Telemetry.tick: expected int" in w for w in warnings)
    assert any("Telemetry.qw: missing required field" in w for w in warnings)
    assert any("Telemetry.label" in w for w in warnings)
    assert any("unknown schema version 7" in w for w in warnings)
    assert any("expected apprentice.Telemetry, got apprentice.Clock" in w for w in warnings)
    assert f"dropped {3 * len(BAD_PAYLOADS)} malformed payload(s)" in log
    assert "echoed 6 message(s)" in log


def test_recorder_keeps_malformed_payloads_apart(tmp_path: Path) -> None:
    """What the recorder does with a payload whose header does not decode (unit level)."""
    led = Ledger()
    sink = McapSink(tmp_path / "m.mcap", metadata={}, ledger=led)
    sink.write("ns/a", b"\x00\x01", 10, None)
    sink.write("ns/a", encode(tele(1), seq=1, src="s"), 11, decode(encode(tele(1), seq=1, src="s"))[0])
    sink.close()
    chans = {c.schema_name: c for c in scan(tmp_path / "m.mcap").channels.values()}
    assert chans[""].count == 1 and chans[""].metadata == {"malformed": "true"}
    assert chans["apprentice.Telemetry"].count == 1


# ------------------------------------------------------------------ files


def _cli(hub: Settings, *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, **child_env(hub)}
    return subprocess.run(
        procs.python_module("services.cli", *args), env=env, capture_output=True, text=True, timeout=60
    )


def _one_error_line(r: subprocess.CompletedProcess[str], *needles: str) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    errors = [line for line in lines if "error:" in line]
    assert len(errors) == 1, r.stderr
    for n in needles:
        assert n in errors[0], errors[0]
    return errors[0]


@pytest.fixture
def good_file(tmp_path: Path) -> Path:
    led = Ledger()
    path = tmp_path / "good.mcap"
    sink = McapSink(path, metadata={}, ledger=led, chunk_bytes=2048)
    for i in range(200):
        p = encode(tele(i, "x" * 40), seq=i, src="s")
        sink.write("ns/toy/a", p, 1_000 + i, decode(p)[0])
    sink.close()
    return path


def _first_chunk_data_offset(path: Path) -> int:
    data = path.read_bytes()
    i = data.index(b"zstd")  # the compression string of the first chunk record
    return i + 4 + 8 + 20  # past the string and the records length, into the compressed bytes


@pytest.mark.parametrize("command", ["info", "replay"])
def test_damaged_files_exit_2_with_one_line(command: str, hub: Settings, tmp_path: Path, good_file: Path) -> None:
    cases: dict[str, tuple[bytes | None, str]] = {}
    raw = good_file.read_bytes()
    off = _first_chunk_data_offset(good_file)
    flipped = bytearray(raw)
    flipped[off] ^= 0x55
    cases["crc.mcap"] = (bytes(flipped), "corrupted")
    cases["garbage.mcap"] = (b"this is not an mcap file at all", "bad magic")
    cases["empty.mcap"] = (b"", "too short")
    cases["noheader.mcap"] = (raw[:8] + raw[8:][::-1][:200], "corrupted")
    cases["missing.mcap"] = (None, "no such file")
    for name, (content, needle) in cases.items():
        path = tmp_path / name
        if content is not None:
            path.write_bytes(content)
        line = _one_error_line(_cli(hub, command, str(path)), str(path), needle)
        assert re.match(rf"apprentice {command}: error: ", line)
    _one_error_line(_cli(hub, command, str(tmp_path)), "directory")


def test_corruption_is_caught_in_process(good_file: Path, tmp_path: Path) -> None:
    raw = bytearray(good_file.read_bytes())
    raw[_first_chunk_data_offset(good_file)] ^= 0x01
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(raw))
    with pytest.raises(McapFileError, match=r"corrupted: (Chunk record|chunk) at offset"):
        scan(bad)
    # cut anywhere: never an error, always "truncated", and a prefix of the messages
    full = scan(good_file)
    for cut in (9, 100, len(raw) // 2, len(raw) - 9):
        part = tmp_path / f"cut{cut}.mcap"
        part.write_bytes(good_file.read_bytes()[:cut])
        info = scan(part)
        assert info.truncated and info.message_count <= full.message_count
    assert full.finished


def test_replay_of_a_file_with_nothing_to_replay_exits_2(hub: Settings, good_file: Path) -> None:
    _one_error_line(_cli(hub, "replay", str(good_file), "--keys", "ns/other/**"), "no messages to replay")
    _one_error_line(_cli(hub, "replay", str(good_file), "--start-offset", "100"), "no messages to replay")


# ------------------------------------------------------------------ arguments


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["record"], "-o"),
        (["record", "-o", "x.mcap", "--split-size", "-1"], "--split-size"),
        (["record", "-o", "x.mcap", "--split-duration", "abc"], "--split-duration"),
        (["replay", "f.mcap", "--rate", "-1"], "--rate"),
        (["replay", "f.mcap", "--duration", "0"], "--duration"),
        (["replay"], "FILE"),
        (["info"], "FILE"),
        (["record", "-o", "x.mcap", "--mode", "bogus"], "--mode"),
    ],
)
def test_bad_arguments_exit_2(argv: list[str], needle: str, hub: Settings) -> None:
    _one_error_line(_cli(hub, *argv), needle)


def test_recorder_bad_output_and_key_expression_exit_2(hub: Settings, tmp_path: Path) -> None:
    _one_error_line(_cli(hub, "record", "-o", str(tmp_path / "nodir" / "x.mcap")), "does not exist")
    _one_error_line(_cli(hub, "record", "-o", str(tmp_path / "x.mcap"), "--keys", "a//b"), "--keys", "a//b")
    # the launchable form says the same
    env = {**os.environ, **child_env(hub)}
    r = subprocess.run(
        procs.python_module("services.nodes.recorder", "-o", str(tmp_path / "x.mcap"), "--exclude", "**/x//"),
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    _one_error_line(r, "--exclude")


def test_toy_bad_rate_exits_2(hub: Settings) -> None:
    env = {**os.environ, **child_env(hub)}
    r = subprocess.run(
        procs.python_module("services.nodes.toy", "--rate", "fast"), env=env, capture_output=True, text=True, timeout=60
    )
    _one_error_line(r, "--rate")


def test_record_stops_cleanly_on_sigterm(hub: Settings, tmp_path: Path) -> None:
    env = {**os.environ, **child_env(hub)}
    p = subprocess.Popen(
        procs.python_module("services.cli", "record", "-o", str(tmp_path / "t.mcap")),
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    with Node("test", hub) as node:
        assert wait_for(lambda: bool(node.alive(node.keys.alive_service("recorder"), timeout=0.5)), timeout=20)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err
    assert "recorded 0 messages" in out and "total" in out
    assert scan(tmp_path / "t.mcap").finished
