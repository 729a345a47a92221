"""The recorder: gap counting, the MCAP layout, splitting, and the recorder process itself."""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from conftest import child_env, wait_for
from mcap.reader import make_reader

from protocols.codec import decode, decode_header, encode, json_schema
from protocols.messages import Clock, Telemetry
from protocols.node import Node
from protocols.session import Settings
from services.nodes.recorder.core import Ledger, McapSink, split_path
from services.nodes.recorder.reader import iter_messages, scan
from services.run import procs

Spawn = Callable[..., subprocess.Popen[bytes]]


def tele(i: int, label: str = "") -> Telemetry:
    return Telemetry(tick=i, t=0.1 * i, x=1.0, y=2.0, z=3.0, qx=0.0, qy=0.0, qz=0.0, qw=1.0, label=label)


# ------------------------------------------------------------------ unit: the ledger


def test_ledger_counts_gaps_per_publisher_and_key() -> None:
    led = Ledger()
    for seq in (0, 1, 2, 5, 6, 10):  # 3, 4 and 7, 8, 9 missing
        led.observe("ns/a", "p1", seq)
    for seq in (7, 8, 9):  # a publisher that started before the recorder: no gap counted
        led.observe("ns/a", "p2", seq)
    for seq in (0, 1, 1, 0):  # a repeat and a step back: out of order, not missing
        led.observe("ns/b", "p1", seq)
    led.malformed["ns/b"] += 2
    rows = led.per_key()
    assert rows["ns/a"] == {"publishers": 2, "received": 9, "missing": 5, "out_of_order": 0, "malformed": 0}
    assert rows["ns/b"] == {"publishers": 1, "received": 4, "missing": 0, "out_of_order": 2, "malformed": 2}
    streams = {(s["key"], s["src"]): s for s in led.as_dict()["streams"]}
    assert streams[("ns/a", "p2")]["first_seq"] == 7 and streams[("ns/a", "p1")]["last_seq"] == 10
    assert led.received == 13 and led.missing == 5


def test_split_path_numbers_files() -> None:
    assert split_path(Path("/x/run.mcap"), 0) == Path("/x/run_000.mcap")
    assert split_path(Path("/x/run"), 12) == Path("/x/run_012.mcap")


# ------------------------------------------------------------------ unit: the MCAP layout


def _write(tmp_path: Path, items: list[tuple[str, bytes, int]], **kw: Any) -> McapSink:
    led = Ledger()
    sink = McapSink(tmp_path / "out.mcap", metadata={"namespace": "ns"}, ledger=led, **kw)
    for key, payload, t in items:
        try:
            h = decode_header(payload, key=key)
        except Exception:
            h = None
            led.malformed[key] += 1
        if h is not None:
            led.observe(key, h.src, h.seq)
        sink.write(key, payload, t, h)
    sink.close()
    return sink


def test_sink_layout_is_read_back_by_the_mcap_library(tmp_path: Path) -> None:
    items = []
    for i in range(50):
        items.append(("ns/toy/a", encode(tele(i), seq=i, stamp_ns=1000 + i, src="a"), 10_000 + 10 * i))
        if i % 10 == 0:
            items.append(
                ("ns/sim/clock", encode(Clock(tick=i, sim_time=0.1 * i, dt=0.1), seq=i // 10), 10_001 + 10 * i)
            )
    items.append(("ns/toy/a", b"\xc1garbage", 20_000))
    _write(tmp_path, items)

    with open(tmp_path / "out.mcap", "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(items)
        seen = [
            (ch.topic, msg.data, msg.log_time, msg.publish_time, msg.sequence, sch)
            for sch, ch, msg in reader.iter_messages(log_time_order=False)
        ]
    assert [(k, p, t) for k, p, t, *_ in seen] == items
    schema_of = {}
    for topic, data, _t, pub_time, seq, sch in seen:
        if data.startswith(b"\xc1"):
            assert sch is None  # malformed: a channel of its key with no schema
            continue
        h = decode_header(data)
        assert (pub_time, seq) == (h.stamp_ns, h.seq)
        schema_of[topic] = sch
    assert schema_of["ns/toy/a"].name == "apprentice.Telemetry"
    assert schema_of["ns/toy/a"].encoding == "jsonschema"
    assert json.loads(schema_of["ns/toy/a"].data) == json.loads(json.dumps(json_schema(Telemetry)))
    assert schema_of["ns/sim/clock"].name == "apprentice.Clock"

    info = scan(tmp_path / "out.mcap")
    assert info.finished and not info.truncation
    by_topic = {(c.topic, c.schema_name): c for c in info.channels.values()}
    assert by_topic[("ns/toy/a", "apprentice.Telemetry")].count == 50
    assert by_topic[("ns/toy/a", "")].metadata["malformed"] == "true"
    assert by_topic[("ns/toy/a", "")].message_encoding == "application/octet-stream"
    assert by_topic[("ns/sim/clock", "apprentice.Clock")].message_encoding == "msgpack"
    stats = info.metadata["apprentice.stats"]
    assert (stats["received"], stats["missing"], stats["malformed"]) == ("55", "0", "1")
    assert info.metadata["apprentice.recording"]["namespace"] == "ns"
    assert (info.start_ns, info.end_ns) == (10_000, 20_000)


def test_split_by_size_gives_numbered_complete_files(tmp_path: Path) -> None:
    items = [("ns/toy/a", encode(tele(i, "x" * 60), seq=i, src="a"), 1_000_000 + i) for i in range(3000)]
    sink = _write(tmp_path, items, split_bytes=100_000, chunk_bytes=16_384)
    files = sink.files
    assert len(files) >= 3
    assert [f.name for f in files] == [f"out_{i:03d}.mcap" for i in range(len(files))]
    got = []
    for f in files:
        info = scan(f)
        assert info.finished
        assert info.size < 100_000 + 40_000  # one chunk of slack over the limit
        got += [m.data for m in iter_messages(f)]
    assert got == [p for _k, p, _t in items]  # nothing lost or repeated at the seams


def test_split_by_duration(tmp_path: Path) -> None:
    items = [("ns/toy/a", encode(tele(i), seq=i, src="a"), i * 100_000_000) for i in range(1, 26)]  # 0.1 s apart
    sink = _write(tmp_path, items, split_ns=1_000_000_000)
    spans = [scan(f) for f in sink.files]
    assert len(spans) == 3
    assert all(s.end_ns - s.start_ns < 1_000_000_000 for s in spans)
    assert sum(s.message_count for s in spans) == 25


def test_reader_matches_mcap_library_message_for_message(tmp_path: Path) -> None:
    items = [(f"ns/k{i % 3}", encode(tele(i), seq=i // 3, src="s"), 5_000 + i) for i in range(400)]
    _write(tmp_path, items, chunk_bytes=4096)
    with open(tmp_path / "out.mcap", "rb") as f:
        theirs = [
            (c.topic, m.log_time, m.publish_time, m.sequence, m.data)
            for _s, c, m in make_reader(f).iter_messages(log_time_order=False)
        ]
    ours = [(m.key, m.log_time, m.publish_time, m.sequence, m.data) for m in iter_messages(tmp_path / "out.mcap")]
    assert ours == theirs and len(ours) == 400
    assert scan(tmp_path / "out.mcap").chunk_count > 3


def test_reader_reads_a_cut_file_up_to_its_last_complete_record(tmp_path: Path) -> None:
    """Cut inside a chunk's header, inside its data, in the summary section, in the footer and in
    the closing magic: never an error; the messages of the complete chunks before the cut, and
    the report names the record the file ends in."""
    items = [(f"ns/k{i % 3}", encode(tele(i), seq=i // 3, src="s"), 5_000 + i) for i in range(400)]
    _write(tmp_path, items, chunk_bytes=4096)
    raw = (tmp_path / "out.mcap").read_bytes()
    with open(tmp_path / "out.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    second = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[1]
    first_end = next(c.message_end_time for c in summary.chunk_indexes if c.message_start_time == 5_000)
    footer = len(raw) - 8 - 29  # opcode, length, summary start, summary offset start, crc; then the magic
    summary_start = int.from_bytes(raw[footer + 9 : footer + 17], "little")
    assert 0 < summary_start < footer
    full = [m.log_time for m in iter_messages(tmp_path / "out.mcap")]
    cuts = {
        second.chunk_start_offset + 9 + 12: (f"inside a Chunk record at offset {second.chunk_start_offset}", first_end),
        second.chunk_start_offset + second.chunk_length // 2: ("inside a Chunk record", first_end),
        summary_start + 3: (f"torn record header at offset {summary_start} (3 trailing bytes)", full[-1]),
        (summary_start + footer) // 2: ("no footer", full[-1]),
        footer + 12: (f"inside a Footer record at offset {footer}", full[-1]),
        len(raw) - 3: (f"footer at offset {footer} is not followed by the closing magic", full[-1]),
    }
    for cut, (where, last) in cuts.items():
        part = tmp_path / f"cut{cut}.mcap"
        part.write_bytes(raw[:cut])
        info = scan(part)
        got = [m.log_time for m in iter_messages(part)]
        assert info.truncated and where in info.truncation, (cut, info.truncation)
        assert got == [t for t in full if t <= last] and info.message_count == len(got)
        assert info.readable_bytes <= cut and info.metadata["apprentice.recording"]["namespace"] == "ns"
    assert info.channels.keys() == scan(tmp_path / "out.mcap").channels.keys()
    assert set(info.metadata) == {"apprentice.recording", "apprentice.stats"}  # the stats go before the summary


# ------------------------------------------------------------------ the recorder process


def recorder_json(log: Path) -> dict[str, Any]:
    for line in log.read_text().splitlines():
        if line.startswith("{"):
            out: dict[str, Any] = json.loads(line)
            return out
    raise AssertionError(f"no JSON summary in {log}:\n{log.read_text()}")


def start_recorder(
    spawn: Spawn, hub: Settings, node: Node, out: Path, name: str, *extra: str
) -> subprocess.Popen[bytes]:
    p = spawn(
        procs.python_module("services.nodes.recorder", "-o", str(out), "--name", name, "--json", *extra),
        env=child_env(hub),
        log=f"{name}.log",
    )
    assert wait_for(lambda: bool(node.alive(node.keys.alive_service(name), timeout=0.5)), timeout=20), (
        "recorder not ready"
    )
    return p


def test_recorder_process_records_toy_publishers_in_order(spawn: Spawn, hub: Settings, tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    with Node("test", hub) as node:
        rec = start_recorder(spawn, hub, node, out, "rec1", "--exclude", node.keys.toy("ignored"))
        toys = [
            spawn(
                procs.python_module(
                    "services.nodes.toy", "--name", "toyA", "--rate", "200", "--count", "300", "--exit"
                ),
                env=child_env(hub),
            ),
            spawn(
                procs.python_module(
                    "services.nodes.toy", "--name", "toyB", "--rate", "0", "--count", "3000", "--size", "200", "--exit"
                ),
                env=child_env(hub),
            ),
            spawn(
                procs.python_module(
                    "services.nodes.toy", "--name", "ignored", "--rate", "100", "--count", "50", "--exit"
                ),
                env=child_env(hub),
            ),
        ]
        for t in toys:
            assert t.wait(timeout=60) == 0
        assert procs.stop(rec) == 0
    s = recorder_json(tmp_path / "rec1.log")
    keys = s["keys"]
    assert set(keys) == {node.keys.toy("toyA"), node.keys.toy("toyB")}  # the excluded toy is not there
    assert keys[node.keys.toy("toyA")]["received"] == 300 and keys[node.keys.toy("toyB")]["received"] == 3000
    assert s["missing"] == 0 and s["malformed"] == 0
    for st in s["streams"]:
        assert st["first_seq"] == 0 and st["last_seq"] == st["received"] - 1 and st["out_of_order"] == 0

    # the file says the same, in order per publisher, payloads intact
    per_key: dict[str, list[int]] = {}
    sizes = []
    prev_log = 0
    for m in iter_messages(out):
        h, msg = decode(m.data, Telemetry, key=m.key)
        per_key.setdefault(m.key, []).append(h.seq)
        assert msg.tick == h.seq and m.sequence == h.seq and m.publish_time == h.stamp_ns
        assert m.publish_time <= m.log_time + 50_000_000  # sender stamp before receive (same clock)
        assert m.log_time >= prev_log - 5_000_000  # file order is receive order
        prev_log = max(prev_log, m.log_time)
        if m.key.endswith("toyB"):
            sizes.append(len(m.data))
    assert per_key[node.keys.toy("toyA")] == list(range(300))
    assert per_key[node.keys.toy("toyB")] == list(range(3000))
    assert 190 <= min(sizes) and max(sizes) <= 210  # --size 200
    info = scan(out)
    assert info.finished and info.metadata["apprentice.stats"]["received"] == "3300"


def test_recorder_budgets_count_what_they_do_not_write(spawn: Spawn, hub: Settings, tmp_path: Path) -> None:
    """Issue 12: 10 MB messages (an attacker's) are not written, and once the total budget is spent
    nothing more is; both are counted per key, and what was within budget is intact."""
    out = tmp_path / "budget.mcap"
    with Node("test", hub) as node:
        rec = start_recorder(spawn, hub, node, out, "rec3", "--max-message-mb", "1", "--max-total-mb", "0.05")
        small = node.publisher(node.keys.toy("small"))
        big = node.publisher(node.keys.toy("big"))
        assert wait_for(lambda: small.matching and big.matching, timeout=20)
        for _ in range(3):
            big.put_raw(b"\x00" * 10_000_000)
        for i in range(400):  # ~150 bytes each: the 50 kB total budget is spent after about 330
            small.put(tele(i, label="x" * 40))
        time.sleep(1.5)  # let the last ones arrive
        assert procs.stop(rec) == 0
    s = recorder_json(tmp_path / "rec3.log")
    k_small, k_big = node.keys.toy("small"), node.keys.toy("big")
    assert s["keys"][k_big]["over_budget"] == 3 and s["over_budget_by_reason"]["message"] == 3
    written = list(iter_messages(out))
    assert all(m.key == k_small for m in written)
    total = sum(len(m.data) for m in written)
    assert 0 < total <= 50_000 and len(written) < 400
    assert s["keys"][k_small]["over_budget"] == 400 - len(written) == s["over_budget_by_reason"]["total"]
    seqs = [decode(m.data, Telemetry, key=m.key)[0].seq for m in written]
    assert seqs == list(range(len(written)))  # the first ones, in order, nothing torn
    assert out.stat().st_size < 1_000_000


def test_key_filter_include_exclude_and_overlap() -> None:
    from protocols.service import UsageError
    from services.nodes.recorder.filters import KeyFilter

    f = KeyFilter(["ns/robots/**", "ns/robots/*/state", "ns/sim/*"], ["ns/robots/learner/**"])
    assert f("ns/robots/expert/state") and f("ns/sim/clock") and f("ns/robots/expert/cmd")
    assert not f("ns/robots/learner/state")  # excluded although included
    assert not f("ns/planner/policy") and not f("ns/sim/a/b")
    # overlapping includes: the sample is kept by the first subscriber that matches only
    assert f.first_include("ns/robots/expert/state") == 0 and f.first_include("ns/sim/clock") == 2
    assert KeyFilter()("anything/at/all")  # no include: everything
    with pytest.raises(UsageError, match="--exclude 'a//b'"):
        KeyFilter(["ns/**"], ["a//b"])


def test_bench_wire_reports_its_figures() -> None:
    """`apprentice bench wire --json` on tiny settings: every figure is there (no speed is asserted)."""
    r = subprocess.run(
        procs.python_module(
            "services.cli", "bench", "wire", "--json", "--seconds", "0.3", "--pings", "50",
            "--ramp", "2000", "--ramp-seconds", "0.5",
        ),
        capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    for k in (
        "throughput_ratio_vs_raw",
        "throughput_ratio_vs_msgpack",
        "parse_only_ratio_vs_raw",
        "parse_only_us",
        "subscriber_decode_us",
        "latency_p50_us",
        "raw_latency_p50_us",
        "recorder_lossless_msgs_per_s",
    ):
        assert d[k] > 0, k
    assert d["msgpack_msgs_per_s"] > 0 and d["parse_only_msgs_per_s"] > 0
    step = d["recorder_ramp"][0]
    assert step["ok"] and step["missing"] == 0 and step["in_file"] == step["sent"] == 1000
    assert "machine" in d and "versions" in d


def test_bench_wire_parse_only_struct_reads_every_wire_field() -> None:
    """The parse-only reference must read the whole payload: every header key and field, typed."""
    import msgspec

    from protocols.codec import decode, encode
    from protocols.messages import Telemetry
    from services.bench.wire import MESSAGE, wire_struct

    payload = encode(MESSAGE, seq=41, stamp_ns=42, src="bench:1:2")
    got = msgspec.structs.asdict(msgspec.msgpack.Decoder(wire_struct()).decode(payload))
    header, msg = decode(payload, Telemetry)
    assert got == {
        "schema": header.schema, "v": header.version, "seq": 41, "stamp": 42, "src": "bench:1:2",
        **{f: getattr(msg, f) for f in Telemetry.__struct_fields__},
    }  # fmt: skip
    wrong = {**msgspec.msgpack.decode(payload), "x": "one"}
    with pytest.raises(msgspec.ValidationError, match=r"\$\.x"):  # typed: a str is not read as the float
        msgspec.msgpack.Decoder(wire_struct()).decode(msgspec.msgpack.encode(wrong))
