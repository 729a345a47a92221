"""A recorder killed with SIGKILL leaves its MCAP file without a footer; the next one repairs it (issue 25).

Unit level: a finished recording cut at many points is rewritten complete and indexed, every
readable message kept (payloads, times, stamps, sequences), with an ``apprentice.repair`` record;
a rewrite that does not verify leaves the original as it was; a file a recorder still writes (its
lock held) is not touched. Process level: a real recorder is killed with -9 while a publisher
floods it, and a second one started with ``--keep-existing`` repairs its predecessor's part while
it records its own.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from conftest import child_env, wait_for
from mcap.reader import make_reader
from mcap.writer import Writer
from test_recorder import recorder_json, start_recorder, tele

from protocols.codec import decode_header, encode
from protocols.node import Node
from protocols.session import Settings
from services.nodes.recorder import repair as repair_mod
from services.nodes.recorder.core import Ledger, McapSink
from services.nodes.recorder.reader import McapFileError, iter_messages, scan
from services.nodes.recorder.repair import (
    TMP_SUFFIX,
    InUse,
    RepairFailed,
    needs_repair,
    parts_of,
    repair,
    repair_parts,
    repairs_of,
)
from services.run import procs
from services.run.orchestrator.survive import recording_repairs, repair_recordings

Spawn = Callable[..., subprocess.Popen[bytes]]


def _recording(path: Path, n: int = 3000) -> None:
    """A finished recording of ``n`` messages on two keys, in small chunks (many cut points)."""
    led = Ledger()
    run = {"apprentice.run": {"seed": "0"}}
    sink = McapSink(path, metadata={"namespace": "ns"}, records=run, ledger=led, chunk_bytes=4096)
    for i in range(n):
        key = "ns/toy/a" if i % 3 else "ns/toy/b"
        payload = encode(tele(i, label="x" * (i % 50)), seq=i, stamp_ns=1000 + i, src="a")
        sink.write(key, payload, 10_000 + i, None if i == 7 else decode_header(payload))  # 7: as if malformed
        if i % 200 == 0:
            sink.flush()
    sink.close()


def _messages(path: Path) -> list[tuple[str, int, int, int, str, bytes]]:
    return [(m.key, m.log_time, m.publish_time, m.sequence, m.channel.schema_name, m.data) for m in iter_messages(path)]


def test_a_file_cut_anywhere_is_rewritten_complete_and_indexed_with_every_readable_message(tmp_path: Path) -> None:
    whole = tmp_path / "whole.mcap"
    _recording(whole)
    data = whole.read_bytes()
    full = _messages(whole)
    for frac in (0.999, 0.9, 0.5, 0.13, 0.01):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        readable = _messages(cut)  # what the record-by-record read gets of the torn file
        assert needs_repair(cut) and not scan(cut).finished
        before = cut.stat().st_size
        r = repair(cut, by="test")
        assert r is not None and r.messages_recovered == len(readable) and r.original_bytes == before
        assert "no footer" in r.truncation or "ends inside" in r.truncation, r.truncation
        assert _messages(cut) == readable == full[: len(readable)]  # same messages, in order, bytes intact
        info = scan(cut)
        assert info.finished and not needs_repair(cut)
        assert info.metadata["apprentice.recording"]["namespace"] == "ns"
        assert info.metadata["apprentice.run"] == {"seed": "0"}
        with open(cut, "rb") as f:  # indexed: the library's seeking reader finds every message by its index
            rd = make_reader(f, validate_crcs=True)
            summary = rd.get_summary()
            assert summary is not None and summary.statistics is not None
            assert summary.statistics.message_count == len(readable)
            assert len(summary.chunk_indexes) > 0 or not readable
            assert sum(1 for _ in rd.iter_messages()) == len(readable)
        rec = repairs_of(cut)
        assert rec is not None and rec["repaired"] == "true" and rec["messages_recovered"] == str(len(readable))
        assert rec["original_bytes"] == str(before) and rec["repaired_by"] == "test"
        assert not cut.with_name(cut.name + TMP_SUFFIX).exists()
        assert repair(cut) is None  # finished now: nothing to do
    assert len(_messages(tmp_path / "cut0.9.mcap")) > 0.8 * len(full)


def test_an_empty_part_and_a_finished_one_and_no_mcap_file(tmp_path: Path) -> None:
    empty = tmp_path / "empty.mcap"  # a recorder killed before its first flush
    empty.write_bytes(b"")
    r = repair(empty)
    assert r is not None and r.messages_recovered == 0 and scan(empty).finished
    whole = tmp_path / "whole.mcap"
    _recording(whole, 50)
    assert not needs_repair(whole) and repair(whole) is None and repairs_of(whole) is None
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    assert not needs_repair(junk)
    with pytest.raises(McapFileError, match="bad magic"):
        repair(junk)
    assert junk.read_bytes() == b"not an mcap file at all"


def test_a_rewrite_that_does_not_verify_keeps_the_original(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A writer that loses one message: the read-back finds it missing, the rewrite goes, the original stays."""
    whole = tmp_path / "r.mcap"
    _recording(whole, 500)
    cut = whole.read_bytes()[: whole.stat().st_size // 2]
    whole.write_bytes(cut)

    class Lossy(Writer):
        n = 0

        def add_message(self, *args: Any, **kwargs: Any) -> None:
            Lossy.n += 1
            if Lossy.n != 10:
                super().add_message(*args, **kwargs)

    monkeypatch.setattr(repair_mod, "Writer", Lossy)
    with pytest.raises(RepairFailed, match="does not read back as written"):
        repair(whole)
    assert whole.read_bytes() == cut  # untouched
    assert not whole.with_name(whole.name + TMP_SUFFIX).exists()
    Lossy.n = 0
    assert repair_parts([whole]) == [] and whole.read_bytes() == cut  # logged, left as it is


def test_a_file_a_recorder_still_writes_is_not_touched(tmp_path: Path) -> None:
    out = tmp_path / "live.mcap"
    sink = McapSink(out, metadata={"namespace": "ns"})  # open: it holds the file's lock
    sink.write("ns/toy/a", encode(tele(0), seq=0), 1, None)
    sink.flush()
    assert needs_repair(out)
    with pytest.raises(InUse):
        repair(out)
    assert repair_parts([out]) == []
    sink.close()
    assert not needs_repair(out)


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_a_recorder_killed_with_sigkill_mid_run_has_its_part_repaired_by_its_successor(
    spawn: Spawn, hub: Settings, tmp_path: Path
) -> None:
    out = tmp_path / "recording.mcap"
    with Node("test", hub) as node:
        first = start_recorder(spawn, hub, node, out, "rec1", "--keep-existing")
        toy = spawn(  # publishing all along: the recorder dies with messages coming in
            procs.python_module("services.nodes.toy", "--name", "toyA", "--rate", "2000", "--count", "1000000"),
            env=child_env(hub),
            log="toy.log",
        )
        assert wait_for(lambda: out.stat().st_size > 100_000, timeout=30), "the recorder wrote nothing"
        time.sleep(0.37)  # into a chunk (the recorder closes one every 0.25 s)
        os.kill(first.pid, signal.SIGKILL)
        assert first.wait(timeout=10) == -signal.SIGKILL
        torn = scan(out)
        assert not torn.finished and torn.message_count > 0, torn.truncation
        readable = _messages(out)
        assert len(readable) == torn.message_count

        second = start_recorder(spawn, hub, node, out, "rec2", "--keep-existing")
        assert wait_for(lambda: scan(out).finished, timeout=60), "the predecessor's part was not repaired"
        time.sleep(0.5)
        assert toy.poll() is None, "the publisher stopped"
        assert procs.stop(second) == 0
        procs.stop(toy)
    assert _messages(out) == readable  # every message the killed recorder had written, as it was
    rec = repairs_of(out)
    assert rec is not None and rec["messages_recovered"] == str(len(readable)), rec
    assert rec["repaired_by"].startswith("rec2:")
    s = recorder_json(tmp_path / "rec2.log")
    assert [r["messages_recovered"] for r in s["repaired"]] == [len(readable)]
    assert s["files"] == [str(tmp_path / "recording.r1.mcap")] and scan(tmp_path / "recording.r1.mcap").finished
    assert parts_of(out) == [out, tmp_path / "recording.r1.mcap"]
    print(
        f"\n{len(readable)} messages recovered from {rec['readable_bytes']} of {rec['original_bytes']} bytes"
        f" ({rec['truncation']})"
    )
    # the run's view: the parts' repair records, and nothing left to repair at the end
    assert [r["part"] for r in recording_repairs(tmp_path, "recording.mcap")] == ["recording.mcap"]
    assert repair_recordings(tmp_path, "recording.mcap") == []
