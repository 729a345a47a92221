"""Read a recording through the ``mcap`` package, finished or not.

A recording cut short (``kill -9`` of the recorder, a full disk) has no summary or footer and
its last record may be torn. :func:`scan` and :func:`iter_messages` read every complete record
in file (= receive) order and say whether and where the file was cut; a damaged file (bad
magic, a chunk whose CRC or compression does not check out, a message on an undeclared channel)
raises :class:`McapFileError`, one line naming the file and what is wrong. The library parses
the records and decompresses and checks the chunks; this module adds what it lacks: framing
that tells a torn record from a damaged one, the truncation report, split sets
(:func:`recording_parts`) and several files merged by receive time (:func:`iter_merged`).
"""

from __future__ import annotations

import heapq
import io
import os
import re
import struct
from collections.abc import Generator, Iterator, Sequence
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from mcap import records
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.stream_reader import CRCValidationError, breakup_chunk

from protocols.service import UsageError

MAGIC = b"\x89MCAP0\r\n"
_REC = struct.Struct("<BQ")
Schema = records.Schema


class McapFileError(UsageError):
    """A recording that cannot be read: the message names the file and what is wrong."""

    def __init__(self, path: str | os.PathLike[str], what: str) -> None:
        self.path = str(path)
        self.what = what
        super().__init__(f"{self.path}: {what}")


@dataclass
class Channel(records.Channel):
    """One MCAP channel (one key, and one message type on it) and what was read of it."""

    schema: Schema | None = None
    count: int = 0
    bytes: int = 0
    first_ns: int = 0
    last_ns: int = 0

    @property
    def schema_name(self) -> str:
        return self.schema.name if self.schema is not None else ""


@dataclass
class Message(records.Message):
    """A recorded payload (receive time, sender's stamp and sequence, bytes as received) and its channel."""

    channel: Channel

    @property
    def key(self) -> str:
        return self.channel.topic


@dataclass
class FileInfo:
    """What a full sequential read of a recording found."""

    path: str
    size: int
    profile: str = ""
    library: str = ""
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    message_count: int = 0
    start_ns: int = 0
    end_ns: int = 0
    chunk_count: int = 0
    compression: dict[str, int] = field(default_factory=dict)
    compressed_bytes: int = 0
    uncompressed_bytes: int = 0
    finished: bool = False
    truncation: str = ""
    readable_bytes: int = 0

    @property
    def truncated(self) -> bool:
        return not self.finished

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9 if self.message_count else 0.0


def split_path(out: Path, index: int) -> Path:
    """Part ``index`` of a split recording: ``run.mcap`` -> run_000.mcap, run_001.mcap, ..."""
    suffix = out.suffix or ".mcap"
    return out.with_name(f"{out.stem}_{index:03d}{suffix}")


def recording_parts(path: str | os.PathLike[str]) -> list[Path]:
    """The file(s) a recording named on a command line stands for: ``path`` itself when it
    exists, else its split set (the recorder's ``-o run.mcap --split-...`` wrote run_000.mcap,
    run_001.mcap, ...), in order. A set with a part missing between its first and last is
    refused (:class:`McapFileError` naming the missing part) rather than replayed with a hole."""
    p = Path(path)
    if p.exists():
        return [p]
    suffix = p.suffix or ".mcap"
    pattern = re.compile(re.escape(p.stem) + r"_(\d{3,})" + re.escape(suffix) + "$")
    listing = p.parent.iterdir() if p.parent.is_dir() else ()
    parts = {int(m[1]): q for q in listing if (m := pattern.match(q.name)) and q.is_file()}
    if not parts:
        raise McapFileError(path, f"no such file (nor a split set {split_path(p, 0).name}, ...)")
    missing = [i for i in range(max(parts) + 1) if i not in parts]
    if missing:
        raise McapFileError(
            path,
            f"split set of {len(parts)} parts is missing {split_path(p, missing[0]).name}"
            + (f" and {len(missing) - 1} more" if len(missing) > 1 else "")
            + " (name the parts you have, to read them anyway)",
        )
    return [parts[i] for i in sorted(parts)]


def recording_files(paths: Sequence[str | os.PathLike[str]]) -> list[Path]:
    """Every file that the recordings named on a command line stand for, each once."""
    out: dict[Path, Path] = {}
    for f in (f for path in paths for f in recording_parts(path)):
        out.setdefault(f.resolve(), f)
    return list(out.values())


def iter_merged(
    paths: Sequence[str | os.PathLike[str]], infos: list[FileInfo] | None = None
) -> Iterator[tuple[int, Message]]:
    """(file index, message) of several recordings in receive-time order: a split set's parts
    one after the other, recordings made side by side interleaved (ties: the earlier file first).
    ``infos``, if a list, gets each file's :class:`FileInfo` as it is opened (truncation at the end)."""
    streams = [((i, m) for m in iter_messages(p, infos)) for i, p in enumerate(paths)]
    yield from heapq.merge(*streams, key=lambda e: e[1].log_time)  # stable: ties keep file order


class _Body(io.BytesIO):
    """One record's bytes, on which a field running past the end raises EndOfFile (the library's
    ReadDataStream would return the bytes there are)."""

    def read(self, n: int | None = -1, /) -> bytes:
        data = super().read(n)
        if n is not None and n > len(data):
            raise EndOfFile()
        return data


def _name(op: int) -> str:
    try:
        return Opcode(op).name.title().replace("_", "")
    except ValueError:
        return f"opcode 0x{op:02x}"


def _bad(info: FileInfo, what: str) -> McapFileError:
    return McapFileError(info.path, f"corrupted: {what}")


# the records a sequential read needs; indexes, statistics, attachments, data end are skipped
_PARSE: dict[int, Any] = {
    Opcode.HEADER: records.Header,
    Opcode.SCHEMA: records.Schema,
    Opcode.CHANNEL: records.Channel,
    Opcode.CHUNK: records.Chunk,
    Opcode.METADATA: records.Metadata,
}


def iter_messages(path: str | os.PathLike[str], info: list[FileInfo] | None = None) -> Generator[Message, None, None]:
    """Every message of a recording in file (= receive) order.

    If ``info`` is a list, the :class:`FileInfo` being filled is appended to it first, so that a
    caller can look at channels and truncation as it goes and at the end. Raises
    :class:`McapFileError` for a file that is not a readable MCAP file; a truncated file ends
    early without error (a record the end of the file cut is framed here, never parsed).
    """
    f, fi = _open(path)
    with f:
        if info is not None:
            info.append(fi)
        yield from _records(f, fi)


def _open(path: str | os.PathLike[str]) -> tuple[BinaryIO, FileInfo]:
    """The file, read past its magic, and its FileInfo; McapFileError if it is no MCAP file."""
    try:
        f = open(path, "rb")
    except OSError as e:
        what = {FileNotFoundError: "no such file", IsADirectoryError: "is a directory, not an MCAP file"}
        raise McapFileError(path, what.get(type(e), f"cannot read ({e.strerror})")) from None
    fi = FileInfo(path=str(path), size=(size := os.fstat(f.fileno()).st_size))
    if size < len(MAGIC):
        f.close()
        raise McapFileError(path, f"not an MCAP file ({size} bytes, too short for the magic)")
    if f.read(len(MAGIC)) != MAGIC:
        f.close()
        raise McapFileError(path, "not an MCAP file (bad magic)")
    return f, fi


def _records(f: BinaryIO, fi: FileInfo) -> Generator[Message, None, None]:
    """Frame every record against the file size; parse those that carry messages or channels."""
    size = fi.size
    pos = fi.readable_bytes = len(MAGIC)
    while (head := f.read(min(9, size - pos))) and len(head) == 9:
        op, length = _REC.unpack(head)
        name = _name(op)
        if pos == len(MAGIC) and op != Opcode.HEADER:
            raise _bad(fi, f"first record is {name}, not a Header")
        if op == 0 or 0x10 <= op < 0x80:
            raise _bad(fi, f"invalid record opcode 0x{op:02x} at offset {pos}")
        if length > size - pos - 9:
            fi.truncation = (
                f"the file ends inside a {name} record at offset {pos} "
                f"({size - pos - 9} of {length} bytes present); no footer"
            )
            return
        if op == Opcode.FOOTER:
            f.seek(length, io.SEEK_CUR)
            if f.read(min(len(MAGIC), size - pos - 9 - length)) == MAGIC:
                fi.finished, fi.readable_bytes = True, pos + 9 + length + len(MAGIC)
            else:
                fi.truncation = f"footer at offset {pos} is not followed by the closing magic"
            return
        if op in _PARSE or op == Opcode.MESSAGE:
            yield from _parse(f, fi, op, length, pos)
        else:
            f.seek(length, io.SEEK_CUR)
        pos = fi.readable_bytes = pos + 9 + length
    fi.truncation = (
        f"torn record header at offset {pos} ({len(head)} trailing bytes); no footer"
        if head
        else f"no footer: the file ends after {pos} bytes without a summary"
    )


def _parse(f: BinaryIO, fi: FileInfo, op: int, length: int, pos: int) -> Generator[Message, None, None]:
    """One whole record through the mcap library: a chunk's messages, or a message, or what it declares."""
    name = _name(op)
    try:
        body = ReadDataStream(_Body(f.read(length)))
        rec = records.Message.read(body, length) if op == Opcode.MESSAGE else _PARSE[op].read(body)
        if isinstance(rec, records.Chunk):
            yield from _chunk(fi, rec, pos)
        elif (m := _take(fi, rec)) is not None:
            yield m
    except EndOfFile:
        raise _bad(fi, f"{name} record at offset {pos}: a field runs past the end of its record") from None
    except McapFileError:
        raise
    except Exception as e:  # struct.error, UnicodeDecodeError, an undeclared channel, ...
        raise _bad(fi, f"{name} record at offset {pos}: {e}") from None


def _take(fi: FileInfo, rec: records.McapRecord) -> Message | None:
    """Keep what a record says in ``fi``; a message comes back with its channel."""
    if isinstance(rec, records.Message):
        ch = fi.channels.get(rec.channel_id)
        if ch is None:
            raise ValueError(f"message on channel {rec.channel_id}, which was never declared")
        t = rec.log_time
        fi.start_ns = min(fi.start_ns, t) if fi.message_count else t
        fi.end_ns = max(fi.end_ns, t) if fi.message_count else t
        fi.message_count += 1
        ch.first_ns = ch.first_ns if ch.count else t
        ch.last_ns = max(ch.last_ns, t)
        ch.count += 1
        ch.bytes += len(rec.data)
        return Message(rec.channel_id, t, rec.data, rec.publish_time, rec.sequence, ch)
    if isinstance(rec, records.Header):
        fi.profile, fi.library = rec.profile, rec.library
    elif isinstance(rec, records.Schema):
        fi.schemas[rec.id] = rec
    elif isinstance(rec, records.Channel):
        schema = fi.schemas.get(sid := rec.schema_id)
        if sid != 0 and schema is None:
            raise ValueError(f"channel {rec.id} ({rec.topic}) names schema {sid}, which was never declared")
        if rec.id not in fi.channels:
            fi.channels[rec.id] = Channel(rec.id, rec.topic, rec.message_encoding, rec.metadata, sid, schema)
    elif isinstance(rec, records.Metadata):
        fi.metadata[rec.name] = rec.metadata
    return None


def _chunk(fi: FileInfo, chunk: records.Chunk, pos: int) -> Iterator[Message]:
    """The messages of a chunk, decompressed and CRC-checked by the library."""
    comp = chunk.compression
    if comp not in ("", "zstd", "lz4"):
        raise McapFileError(fi.path, f"chunk at offset {pos} uses unsupported compression {comp!r}")
    try:
        inner = breakup_chunk(chunk, validate_crc=True)
    except CRCValidationError:
        raise _bad(fi, f"Chunk record at offset {pos}: chunk CRC mismatch") from None
    except (EndOfFile, struct.error, UnicodeDecodeError):
        raise  # a record inside that does not parse: reported as the chunk's
    except Exception as e:
        raise _bad(fi, f"chunk at offset {pos} does not decompress ({comp}: {e})") from None
    fi.chunk_count += 1
    fi.compression[comp or "none"] = fi.compression.get(comp or "none", 0) + 1
    fi.compressed_bytes += len(chunk.data)
    fi.uncompressed_bytes += chunk.uncompressed_size
    for rec in inner:
        if (m := _take(fi, rec)) is not None:
            yield m


def metadata(path: str | os.PathLike[str], name: str) -> dict[str, str] | None:
    """The metadata record ``name`` of a recording, or None. Records written at the start (as
    the recorder writes ``apprentice.recording`` and its ``--metadata``) are found without
    reading past the first message; others cost a full read."""
    out: list[FileInfo] = []
    with closing(iter_messages(path, out)) as it:
        for _ in it:
            if name in out[0].metadata:
                break
    return out[0].metadata.get(name)


def scan(path: str | os.PathLike[str]) -> FileInfo:
    """Read a whole recording and return what is in it (see :class:`FileInfo`)."""
    out: list[FileInfo] = []
    for _ in iter_messages(path, out):
        pass
    return out[0]
