"""Repair a recording that its recorder could not finish (``kill -9``, a power cut): issue 25.

A recorder killed with SIGKILL leaves its MCAP file without a summary or footer, and its last
record may be torn. Every complete record before that is on disk (the recorder closes and flushes
its chunk every ``flush_s``). :func:`repair` reads what is readable (:mod:`.reader`, record by
record, the torn tail left out) and rewrites it as a complete, indexed MCAP file: the same
header, metadata, schemas, channels and messages in the same order - payloads, receive times,
stamps and sequence numbers as they were - with chunk and message indexes, statistics, a summary
and a footer, and one more metadata record, ``apprentice.repair`` (:data:`REPAIR_RECORD`): that
it was repaired, how many messages were recovered, how many bytes the original had and how many
of them were readable, and why the rest was not.

The original stays as it is until the rewrite is verified: the rewrite goes to
``<name>.repair.tmp`` beside it, is fsynced, then read back twice - sequentially, which must find
its footer and the same messages (a digest over every key, time, stamp, sequence and payload),
and through the library's indexed reader (summary, chunk indexes, CRCs), which must count the
same messages - and only then replaces the original (a rename; the original's modification time
is kept). A rewrite that fails to verify is
deleted and the original kept; so is one cut short by a second kill (its stale ``.repair.tmp`` is
removed by the next repair).

Who repairs: a restarted recorder (``--keep-existing``) repairs its predecessors' parts
(``recording.mcap``, ``recording.r1.mcap``, ...) in the background while it records
(:func:`repair_parts`), and ``apprentice run`` can do the same at the end
(services/run/orchestrator/survive.py, ``repair_recordings``).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import logging
import os
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from .reader import FileInfo, McapFileError, iter_messages, scan

REPAIR_RECORD = "apprentice.repair"
TMP_SUFFIX = ".repair.tmp"
CHUNK_BYTES = 1 << 20

log = logging.getLogger("apprentice.recorder")


@dataclass(frozen=True)
class Repair:
    """What :func:`repair` did to one file (also its ``apprentice.repair`` metadata record)."""

    path: str
    messages_recovered: int
    original_bytes: int
    readable_bytes: int
    truncation: str
    """Why the original ended where it did (the reader's words), or what damage stopped the read."""
    repaired_at: str
    repaired_by: str

    def as_record(self) -> dict[str, str]:
        d = {k: str(v) for k, v in asdict(self).items() if k != "path"}
        return {"repaired": "true", **d}

    def as_json(self) -> dict[str, Any]:
        return asdict(self)


class RepairFailed(McapFileError):
    """The rewrite did not verify (it was deleted; the original is untouched)."""


class InUse(McapFileError):
    """A recorder is still writing the file (it holds the file's lock): it is not repaired."""


def needs_repair(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a recording without its footer (an empty file counts: a recorder killed
    before its first flush). A file that is no MCAP file at all (bad magic) is not ours to repair."""
    p = Path(path)
    try:
        if p.stat().st_size == 0:
            return True
        return not scan(p).finished
    except McapFileError as e:
        return "corrupted" in e.what  # damaged mid-file: what comes before the damage is recovered
    except OSError:
        return False


def _digest(h: Any, topic: str, log_time: int, publish_time: int, sequence: int, data: bytes) -> None:
    h.update(f"{topic}\0{log_time}\0{publish_time}\0{sequence}\0{len(data)}\0".encode())
    h.update(data)


def repair(path: str | os.PathLike[str], *, by: str = "") -> Repair | None:
    """Rewrite ``path`` (a recording without its footer) as a complete, indexed MCAP file; None if it
    has its footer already. Raises :class:`McapFileError` for a file that is no MCAP file, and
    :class:`RepairFailed` when the rewrite does not verify (the original is then kept as it was)."""
    src = Path(path)
    with open(src, "rb") as held:
        try:  # a recorder holds its file's lock while it writes it (core.McapSink); the kernel drops it at death
            fcntl.flock(held.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InUse(src, "a recorder is writing it (its lock is held): not repaired") from None
        return _repair(src, os.fstat(held.fileno()).st_size, by)


def _repair(src: Path, size: int, by: str) -> Repair | None:
    tmp = src.with_name(src.name + TMP_SUFFIX)
    tmp.unlink(missing_ok=True)  # a repair cut short before
    infos: list[FileInfo] = []
    h = hashlib.sha256()
    count = 0
    try:
        with open(tmp, "wb") as out:
            w = Writer(out, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
            if size == 0:
                fi = FileInfo(path=str(src), size=0, truncation="empty: the recorder wrote nothing before it ended")
                w.start(profile="", library="")
            else:
                fi = _copy(src, w, infos, h)
                if fi.finished:
                    out.close()
                    tmp.unlink(missing_ok=True)
                    return None
            count = fi.message_count
            done = Repair(
                path=str(src),
                messages_recovered=count,
                original_bytes=size,
                readable_bytes=fi.readable_bytes if size else 0,
                truncation=fi.truncation,
                repaired_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                repaired_by=by,
            )
            w.add_metadata(REPAIR_RECORD, done.as_record())
            w.finish()
            out.flush()
            os.fsync(out.fileno())
        _verify(tmp, count, h.hexdigest())
        st = src.stat()  # the original's times: an order of parts by modification time stays as it was
        os.utime(tmp, ns=(st.st_atime_ns, st.st_mtime_ns))
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, src)
    with contextlib.suppress(OSError):
        fd = os.open(src.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    return done


def _copy(src: Path, w: Writer, infos: list[FileInfo], h: Any) -> FileInfo:
    """Every readable record of ``src`` into ``w`` (started here with the original's header); the
    FileInfo of the read (``truncation`` names damage that stopped it early)."""
    it = iter_messages(src, infos)
    started = False
    written_meta: set[str] = set()
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}

    def start(fi: FileInfo) -> None:
        nonlocal started
        if not started:
            w.start(profile=fi.profile, library=fi.library)
            started = True
        for name, values in fi.metadata.items():
            if name not in written_meta and name != REPAIR_RECORD:
                w.add_metadata(name, dict(values))
                written_meta.add(name)

    try:
        for m in it:
            fi = infos[0]
            if not started or len(fi.metadata) > len(written_meta):
                start(fi)
            ch = m.channel
            cid = channels.get(ch.id)
            if cid is None:
                sid = 0
                if ch.schema is not None:
                    sid = schemas.get(ch.schema.id, 0)
                    if not sid:
                        sid = w.register_schema(ch.schema.name, ch.schema.encoding, ch.schema.data)
                        schemas[ch.schema.id] = sid
                cid = w.register_channel(ch.topic, ch.message_encoding, sid, dict(ch.metadata))
                channels[ch.id] = cid
            w.add_message(cid, m.log_time, m.data, m.publish_time, m.sequence)
            _digest(h, ch.topic, m.log_time, m.publish_time, m.sequence, m.data)
    except McapFileError as e:
        if not infos:  # no MCAP file at all
            raise
        infos[0].truncation = f"read stopped by damage: {e.what}"
    fi = infos[0]
    start(fi)  # a file with no message still gets its header and metadata
    return fi


def _verify(tmp: Path, count: int, digest: str) -> None:
    """The rewrite reads back whole (footer, same messages) and through its index (same count)."""
    fi: list[FileInfo] = []
    h = hashlib.sha256()
    for m in iter_messages(tmp, fi):
        _digest(h, m.channel.topic, m.log_time, m.publish_time, m.sequence, m.data)
    if not fi[0].finished or fi[0].message_count != count or h.hexdigest() != digest:
        raise RepairFailed(
            tmp,
            f"rewrite does not read back as written (footer {fi[0].finished}, "
            f"{fi[0].message_count} of {count} messages, digest {'same' if h.hexdigest() == digest else 'differs'})",
        )
    with open(tmp, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        summary = r.get_summary()
        if summary is None or summary.statistics is None or summary.statistics.message_count != count:
            raise RepairFailed(tmp, "rewrite has no summary, or its statistics count other messages")
        if count and not summary.chunk_indexes:
            raise RepairFailed(tmp, "rewrite has no chunk index")
        indexed = sum(1 for _ in r.iter_messages(log_time_order=False))
        if indexed != count:
            raise RepairFailed(tmp, f"rewrite's index finds {indexed} of {count} messages")
        if not any(md.name == REPAIR_RECORD for md in r.iter_metadata()):
            raise RepairFailed(tmp, f"rewrite has no {REPAIR_RECORD} record")


def parts_of(out: Path) -> list[Path]:
    """``out`` and its restarted recorders' parts (``<stem>.rN<suffix>``) that exist, in order."""
    found = [out] if out.exists() else []
    n = 1
    while (p := out.with_name(f"{out.stem}.r{n}{out.suffix}")).exists():
        found.append(p)
        n += 1
    return found


def repair_parts(paths: Iterable[Path], *, by: str = "") -> list[Repair]:
    """Repair each of ``paths`` that lacks its footer; what was repaired. A file that cannot be
    repaired is logged and left as it is."""
    done: list[Repair] = []
    for p in paths:
        if not needs_repair(p):
            continue
        try:
            r = repair(p, by=by)
        except (McapFileError, OSError) as e:
            log.error("cannot repair %s: %s", p, e)
            continue
        if r is not None:
            log.warning(
                "repaired %s: %d messages recovered from %d of its %d bytes (%s)",
                p,
                r.messages_recovered,
                r.readable_bytes,
                r.original_bytes,
                r.truncation,
            )
            done.append(r)
    return done


def repairs_of(path: str | os.PathLike[str]) -> dict[str, str] | None:
    """The ``apprentice.repair`` record of a finished recording (through its metadata index), or None."""
    try:
        with open(path, "rb") as f:
            r = make_reader(f)
            if r.get_summary() is None:
                return None
            for md in r.iter_metadata():
                if md.name == REPAIR_RECORD:
                    return dict(md.metadata)
    except Exception:  # not a readable, finished MCAP file
        return None
    return None
