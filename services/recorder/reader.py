"""Read a recording sequentially, finished or not.

A recording cut short (the recorder was killed with ``kill -9``, the disk
filled up) has no summary section and no footer, and its last record may be
incomplete. :func:`scan` and :func:`iter_messages` read every complete record
from the start of the file, in file order (which is receive order), and say
whether and where the file was truncated. A file that is damaged rather than
cut short (bad magic, a chunk whose CRC or compression does not check out, a
message on an undeclared channel) raises :class:`McapFileError`, whose message
is one line naming the file and what is wrong.

This reader is independent of the ``mcap`` package's readers on purpose: those
need the summary section (seeking reader) or give up with assorted exceptions
at the first torn record (stream reader). The record layouts are those of the
MCAP specification (https://mcap.dev/spec); the tests check this reader
against the ``mcap`` package on finished files.
"""

from __future__ import annotations

import heapq
import mmap
import os
import re
import struct
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocols.service import UsageError

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_DATA_END = 0x0F
OP_METADATA = 0x0C
OP_NAMES = {
    0x01: "Header",
    0x02: "Footer",
    0x03: "Schema",
    0x04: "Channel",
    0x05: "Message",
    0x06: "Chunk",
    0x07: "MessageIndex",
    0x08: "ChunkIndex",
    0x09: "Attachment",
    0x0A: "AttachmentIndex",
    0x0B: "Statistics",
    0x0C: "Metadata",
    0x0D: "MetadataIndex",
    0x0E: "SummaryOffset",
    0x0F: "DataEnd",
}

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK_HEAD = struct.Struct("<QQQI")


class McapFileError(UsageError):
    """A recording that cannot be read: the message names the file and what is wrong."""

    def __init__(self, path: str | os.PathLike[str], what: str) -> None:
        self.path = str(path)
        self.what = what
        super().__init__(f"{self.path}: {what}")


@dataclass
class Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass
class Channel:
    """One MCAP channel (one key, and one message type on it) and what was read of it."""

    id: int
    topic: str
    message_encoding: str
    schema_id: int
    metadata: dict[str, str]
    schema: Schema | None = None
    count: int = 0
    bytes: int = 0
    first_ns: int = 0
    last_ns: int = 0

    @property
    def schema_name(self) -> str:
        return self.schema.name if self.schema is not None else ""


@dataclass
class Message:
    """A recorded payload: its channel, receive time, sender's stamp and bytes as received."""

    channel: Channel
    log_time: int
    publish_time: int
    sequence: int
    data: bytes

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


class _Cursor:
    """Bounds-checked little-endian reads over one record body."""

    __slots__ = ("buf", "end", "pos")

    def __init__(self, buf: Any, pos: int, end: int) -> None:
        self.buf = buf
        self.pos = pos
        self.end = end

    def _need(self, n: int) -> None:
        if self.pos + n > self.end:
            raise ValueError(f"field runs past the end of its record ({n} bytes needed)")

    def u16(self) -> int:
        self._need(2)
        v: int = _U16.unpack_from(self.buf, self.pos)[0]
        self.pos += 2
        return v

    def u32(self) -> int:
        self._need(4)
        v: int = _U32.unpack_from(self.buf, self.pos)[0]
        self.pos += 4
        return v

    def u64(self) -> int:
        self._need(8)
        v: int = _U64.unpack_from(self.buf, self.pos)[0]
        self.pos += 8
        return v

    def raw(self, n: int) -> bytes:
        self._need(n)
        out = bytes(self.buf[self.pos : self.pos + n])
        self.pos += n
        return out

    def string(self) -> str:
        return self.raw(self.u32()).decode("utf-8")

    def str_map(self) -> dict[str, str]:
        n = self.u32()
        stop = self.pos + n
        if stop > self.end:
            raise ValueError("map runs past the end of its record")
        out = {}
        while self.pos < stop:
            k = self.string()
            out[k] = self.string()
        return out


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
    parts: dict[int, Path] = {}
    if p.parent.is_dir():
        for q in p.parent.iterdir():
            m = pattern.match(q.name)
            if m and q.is_file():
                parts[int(m.group(1))] = q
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
    out: list[Path] = []
    seen: set[Path] = set()
    for path in paths:
        for f in recording_parts(path):
            r = f.resolve()
            if r not in seen:
                seen.add(r)
                out.append(f)
    return out


def iter_merged(paths: Sequence[str | os.PathLike[str]]) -> Iterator[tuple[int, Message]]:
    """(file index, message) of several recordings in receive-time order: a split set's parts
    one after the other, recordings made side by side interleaved (ties: the earlier file first)."""
    streams = [((i, m) for m in iter_messages(p)) for i, p in enumerate(paths)]
    yield from heapq.merge(*streams, key=lambda e: e[1].log_time)  # stable: ties keep file order


def _decompress(path: str, compression: str, data: bytes, size: int, offset: int) -> bytes:
    try:
        if compression == "":
            return data
        if compression == "zstd":
            import zstandard

            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        if compression == "lz4":
            import lz4.frame

            out: bytes = lz4.frame.decompress(data)
            return out
    except Exception as e:
        raise McapFileError(
            path, f"corrupted: chunk at offset {offset} does not decompress ({compression}: {e})"
        ) from None
    raise McapFileError(path, f"chunk at offset {offset} uses unsupported compression {compression!r}")


class _Scanner:
    """One pass over a file: records in order, state kept in ``info``."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = str(path)
        p = Path(path)
        try:
            size = p.stat().st_size
            self._f = open(p, "rb")
        except FileNotFoundError:
            raise McapFileError(path, "no such file") from None
        except IsADirectoryError:
            raise McapFileError(path, "is a directory, not an MCAP file") from None
        except OSError as e:
            raise McapFileError(path, f"cannot read ({e.strerror})") from None
        self.info = FileInfo(path=self.path, size=size)
        if size < len(MAGIC):
            self._f.close()
            raise McapFileError(path, f"not an MCAP file ({size} bytes, too short for the magic)")
        self._mm = mmap.mmap(self._f.fileno(), 0, access=mmap.ACCESS_READ)
        if self._mm[: len(MAGIC)] != MAGIC:
            self.close()
            raise McapFileError(path, "not an MCAP file (bad magic)")

    def close(self) -> None:
        try:
            self._mm.close()
        except Exception:
            pass
        self._f.close()

    def _bad(self, what: str) -> McapFileError:
        return McapFileError(self.path, f"corrupted: {what}")

    def messages(self) -> Iterator[Message]:
        """Every message in file order; fills ``info`` as it goes."""
        mm, info = self._mm, self.info
        size = len(mm)
        pos = len(MAGIC)
        first = True
        while True:
            info.readable_bytes = pos
            if pos == size:
                info.truncation = f"no footer: the file ends after {pos} bytes without a summary"
                return
            if pos + _REC.size > size:
                info.truncation = f"torn record header at offset {pos} ({size - pos} trailing bytes); no footer"
                return
            op, length = _REC.unpack_from(mm, pos)
            body = pos + _REC.size
            if first and op != OP_HEADER:
                raise self._bad(f"first record is {OP_NAMES.get(op, f'opcode 0x{op:02x}')}, not a Header")
            if op == 0 or 0x10 <= op < 0x80:
                raise self._bad(f"invalid record opcode 0x{op:02x} at offset {pos}")
            if body + length > size:
                name = OP_NAMES.get(op, f"opcode 0x{op:02x}")
                info.truncation = (
                    f"the file ends inside a {name} record at offset {pos} "
                    f"({size - body} of {length} bytes present); no footer"
                )
                return
            first = False
            try:
                if op == OP_CHUNK:
                    yield from self._chunk(mm, body, body + length, pos)
                elif op == OP_MESSAGE:
                    m = self._message(mm, body, body + length)
                    yield m
                elif op == OP_FOOTER:
                    end = body + length
                    if mm[end : end + len(MAGIC)] != MAGIC:
                        info.truncation = f"footer at offset {pos} is not followed by the closing magic"
                    else:
                        info.finished = True
                        info.readable_bytes = end + len(MAGIC)
                    return
                else:
                    self._other(op, mm, body, body + length)
            except ValueError as e:
                raise self._bad(f"{OP_NAMES.get(op, hex(op))} record at offset {pos}: {e}") from None
            pos = body + length

    def _other(self, op: int, buf: Any, start: int, end: int) -> None:
        info = self.info
        c = _Cursor(buf, start, end)
        if op == OP_HEADER:
            info.profile = c.string()
            info.library = c.string()
        elif op == OP_SCHEMA:
            self._schema(c)
        elif op == OP_CHANNEL:
            self._channel(c)
        elif op == OP_METADATA:
            name = c.string()
            info.metadata[name] = c.str_map()
        # indexes, statistics, attachments, data end: not needed for a sequential read

    def _schema(self, c: _Cursor) -> None:
        sid = c.u16()
        name = c.string()
        enc = c.string()
        data = c.raw(c.u32())
        self.info.schemas[sid] = Schema(sid, name, enc, data)

    def _channel(self, c: _Cursor) -> None:
        cid = c.u16()
        sid = c.u16()
        topic = c.string()
        enc = c.string()
        meta = c.str_map()
        schema = None
        if sid != 0:
            schema = self.info.schemas.get(sid)
            if schema is None:
                raise ValueError(f"channel {cid} ({topic}) names schema {sid}, which was never declared")
        if cid not in self.info.channels:
            self.info.channels[cid] = Channel(cid, topic, enc, sid, meta, schema)

    def _message(self, buf: Any, start: int, end: int) -> Message:
        if end - start < _MSG.size:
            raise ValueError("message record too short")
        cid, seq, log_time, pub_time = _MSG.unpack_from(buf, start)
        ch = self.info.channels.get(cid)
        if ch is None:
            raise ValueError(f"message on channel {cid}, which was never declared")
        data = bytes(buf[start + _MSG.size : end])
        info = self.info
        if info.message_count == 0:
            info.start_ns = info.end_ns = log_time
        else:
            if log_time < info.start_ns:
                info.start_ns = log_time
            if log_time > info.end_ns:
                info.end_ns = log_time
        info.message_count += 1
        if ch.count == 0:
            ch.first_ns = log_time
        ch.count += 1
        ch.bytes += len(data)
        if log_time > ch.last_ns:
            ch.last_ns = log_time
        return Message(ch, log_time, pub_time, seq, data)

    def _chunk(self, buf: Any, start: int, end: int, offset: int) -> Iterator[Message]:
        c = _Cursor(buf, start, end)
        c._need(_CHUNK_HEAD.size)
        _t0, _t1, usize, crc = _CHUNK_HEAD.unpack_from(buf, c.pos)
        c.pos += _CHUNK_HEAD.size
        compression = c.string()
        n = c.u64()
        data = c.raw(n)
        raw = _decompress(self.path, compression, data, usize, offset)
        if len(raw) != usize:
            raise ValueError(f"chunk decompresses to {len(raw)} bytes, its header says {usize}")
        if crc != 0 and zlib.crc32(raw) != crc:
            raise ValueError("chunk CRC mismatch")
        info = self.info
        info.chunk_count += 1
        info.compression[compression or "none"] = info.compression.get(compression or "none", 0) + 1
        info.compressed_bytes += n
        info.uncompressed_bytes += usize
        pos = 0
        size = len(raw)
        while pos < size:
            if pos + _REC.size > size:
                raise ValueError("torn record inside a chunk")
            op, length = _REC.unpack_from(raw, pos)
            body = pos + _REC.size
            if body + length > size:
                raise ValueError(f"{OP_NAMES.get(op, hex(op))} record runs past the end of its chunk")
            if op == OP_MESSAGE:
                yield self._message(raw, body, body + length)
            elif op in (OP_SCHEMA, OP_CHANNEL):
                self._other(op, raw, body, body + length)
            pos = body + length


def iter_messages(path: str | os.PathLike[str], info: list[FileInfo] | None = None) -> Iterator[Message]:
    """Every message of a recording in file (= receive) order.

    If ``info`` is a list, the :class:`FileInfo` being filled is appended to
    it first, so that a caller can look at channels and truncation as it goes
    and at the end. Raises :class:`McapFileError` for a file that is not a
    readable MCAP file; a truncated file ends early without error.
    """
    s = _Scanner(path)
    if info is not None:
        info.append(s.info)
    try:
        yield from s.messages()
    finally:
        s.close()


def metadata(path: str | os.PathLike[str], name: str) -> dict[str, str] | None:
    """The metadata record ``name`` of a recording, or None. Records written at the start (as
    the recorder writes ``apprentice.recording`` and its ``--metadata``) are found without
    reading past the first message; others cost a full read."""
    s = _Scanner(path)
    try:
        for _ in s.messages():
            if name in s.info.metadata:
                break
    finally:
        s.close()
    return s.info.metadata.get(name)


def scan(path: str | os.PathLike[str]) -> FileInfo:
    """Read a whole recording and return what is in it (see :class:`FileInfo`)."""
    out: list[FileInfo] = []
    for _ in iter_messages(path, out):
        pass
    return out[0]
