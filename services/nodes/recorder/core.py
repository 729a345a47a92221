"""The recorder: raw zenoh samples in, MCAP out, with an honest count of what was lost.

Layout of a recording (see also docs/interfaces.md, "Recordings"):

* one MCAP channel per (key, message type): topic = the zenoh key, message
  encoding ``msgpack``, schema = the JSON Schema of the type named in the
  payload's header (schema encoding ``jsonschema``, name = the schema name,
  channel metadata ``schema_version``);
* log_time = receive time (wall clock, ns, taken in the zenoh callback),
  publish_time = the sender's stamp (header ``_stamp``), sequence = the
  sender's sequence number (header ``_seq``, modulo 2**32);
* payloads byte-for-byte as received;
* a payload whose header does not decode is still recorded, on a channel of
  its key with no schema, message encoding ``application/octet-stream`` and
  metadata ``malformed=true``; it is counted as malformed, never as received;
* DELETE samples carry no payload and are not recorded;
* metadata record ``apprentice.recording`` (namespace, filters, recorder id,
  file index) at the start, then those given with ``--metadata`` (``apprentice run``
  writes ``apprentice.run``: the expert's weights, seed, ...), ``apprentice.stats``
  (counts so far) at the end;
* zstd chunks, closed when they reach ``chunk_bytes`` and at least every
  ``flush_s`` seconds, and flushed to the OS then, so that after ``kill -9``
  everything but the last ``flush_s`` (plus the writer's backlog) is on disk.

The zenoh callback only stamps the sample and queues (time, key, bytes); a
writer thread decodes headers, counts and writes, so the callback never
waits on compression or the disk.

Gaps are counted per (key, publisher ``_src``): each publisher numbers its
messages on one key 0, 1, 2, ...; a jump from n to n + k counts k - 1
missing. Messages sent before the first one received (the recorder started
late) are not counted as missing: ``first_seq`` says where a stream began. A
sequence number that does not increase counts as out of order.
"""

from __future__ import annotations

import fcntl
import json
import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh
from mcap.writer import CompressionType, Writer

import protocols.messages  # noqa: F401  (registers every message type with the codec)
from protocols.codec import REGISTRY, Header, decode_header, json_schema
from protocols.errors import ProtocolError
from protocols.node import Node
from protocols.service import UsageError

from .filters import KeyFilter
from .reader import split_path

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
MALFORMED_ENCODING = "application/octet-stream"
LIBRARY = "apprentice-recorder/1"
FLUSH_S = 0.25
CHUNK_BYTES = 1 << 20

log = logging.getLogger("apprentice.recorder")


@dataclass
class StreamStats:
    """What arrived from one publisher on one key."""

    received: int = 0
    first_seq: int = -1
    last_seq: int = -1
    missing: int = 0
    out_of_order: int = 0


class Ledger:
    """Received / missing / malformed counts, per (key, publisher) and per key."""

    def __init__(self) -> None:
        self.streams: dict[tuple[str, str], StreamStats] = {}
        self.malformed: Counter[str] = Counter()
        self.over_budget: Counter[tuple[str, str]] = Counter()
        """Messages not written, per (key, reason): ``message`` (larger than the per-message budget)
        or ``total`` (the recording's total budget was spent)."""

    def observe(self, key: str, src: str, seq: int) -> None:
        st = self.streams.get((key, src))
        if st is None:
            st = StreamStats(first_seq=seq, last_seq=seq)
            self.streams[(key, src)] = st
        else:
            gap = seq - st.last_seq
            if gap >= 1:
                st.missing += gap - 1
                st.last_seq = seq
            else:
                st.out_of_order += 1
        st.received += 1

    @property
    def received(self) -> int:
        return sum(s.received for s in self.streams.values())

    @property
    def missing(self) -> int:
        return sum(s.missing for s in self.streams.values())

    def per_key(self) -> dict[str, dict[str, int]]:
        """``{key: {publishers, received, missing, out_of_order, malformed}}``, sorted by key."""
        out: dict[str, dict[str, int]] = {}
        for (key, _src), st in self.streams.items():
            row = out.setdefault(key, {"publishers": 0, "received": 0, "missing": 0, "out_of_order": 0, "malformed": 0})
            row["publishers"] += 1
            row["received"] += st.received
            row["missing"] += st.missing
            row["out_of_order"] += st.out_of_order
        for key, n in self.malformed.items():
            row = out.setdefault(key, {"publishers": 0, "received": 0, "missing": 0, "out_of_order": 0, "malformed": 0})
            row["malformed"] = n
        for (key, _reason), n in self.over_budget.items():
            row = out.setdefault(key, {"publishers": 0, "received": 0, "missing": 0, "out_of_order": 0, "malformed": 0})
            row["over_budget"] = row.get("over_budget", 0) + n
        return dict(sorted(out.items()))

    def as_dict(self) -> dict[str, Any]:
        return {
            "received": self.received,
            "missing": self.missing,
            "malformed": sum(self.malformed.values()),
            "over_budget": sum(self.over_budget.values()),
            "over_budget_by_reason": {
                r: sum(n for (_k, why), n in self.over_budget.items() if why == r)
                for r in ("message", "total", "queue")
            },
            "keys": self.per_key(),
            "streams": [{"key": k, "src": s, **st.__dict__} for (k, s), st in sorted(self.streams.items())],
        }


class McapSink:
    """Owns the MCAP file(s) being written: schemas, channels, chunk flushing, splitting.

    ``split_bytes`` / ``split_ns`` > 0 start a new numbered file when the
    current one reaches that size (approximately: compressed chunks are only
    known when closed) or that span of receive time.
    """

    def __init__(
        self,
        out: Path,
        *,
        metadata: dict[str, str],
        records: dict[str, dict[str, str]] | None = None,
        split_bytes: int = 0,
        split_ns: int = 0,
        chunk_bytes: int = CHUNK_BYTES,
        ledger: Ledger | None = None,
    ) -> None:
        self.out = out
        self.split = split_bytes > 0 or split_ns > 0
        self.split_bytes = split_bytes
        self.split_ns = split_ns
        self.chunk_bytes = chunk_bytes
        self.metadata = dict(metadata)
        self.records = dict(records or {})
        """Further metadata records (name -> map), written after ``apprentice.recording`` in every file."""
        self.ledger = ledger
        self.files: list[Path] = []
        self.messages = 0
        self._writer: Writer | None = None
        self._stream: Any = None
        self._schemas: dict[tuple[str, int], int] = {}
        self._channels: dict[tuple[str, str, int], int] = {}
        self._file_start_ns = -1
        self._bytes_est = 0
        self._open()

    # ---------------------------------------------------------------- files

    def _open(self) -> None:
        path = split_path(self.out, len(self.files)) if self.split else self.out
        try:
            stream = open(path, "wb")
        except OSError as e:
            raise UsageError(f"-o {path}: cannot create ({e.strerror})") from None
        try:  # held while this file is written (the kernel drops it when the process dies): a restarted
            fcntl.flock(stream.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)  # recorder repairs only unlocked parts
        except OSError:
            log.warning("%s: another process holds its lock (another recorder writes it?)", path)
        self._stream = stream
        w = Writer(stream, chunk_size=self.chunk_bytes, compression=CompressionType.ZSTD)
        w.start(profile="", library=LIBRARY)
        meta = dict(self.metadata)
        meta["file_index"] = str(len(self.files))
        w.add_metadata("apprentice.recording", meta)
        for name, values in self.records.items():
            w.add_metadata(name, dict(values))
        self._writer = w
        self.files.append(path)
        self._schemas.clear()
        self._channels.clear()
        self._file_start_ns = -1
        self._bytes_est = 0

    def _close_file(self) -> None:
        w, self._writer = self._writer, None
        if w is None:
            return
        if self.ledger is not None:
            d = self.ledger.as_dict()
            w.add_metadata(
                "apprentice.stats",
                {
                    "received": str(d["received"]),
                    "missing": str(d["missing"]),
                    "malformed": str(d["malformed"]),
                    "keys": json.dumps(d["keys"]),
                },
            )
        w.finish()
        self._stream.close()

    # ---------------------------------------------------------------- writing

    def _channel(self, key: str, header: Header | None) -> int:
        w = self._writer
        assert w is not None
        if header is None:
            ck = (key, "", 0)
            cid = self._channels.get(ck)
            if cid is None:
                cid = w.register_channel(key, MALFORMED_ENCODING, 0, {"malformed": "true"})
                self._channels[ck] = cid
            return cid
        ck = (key, header.schema, header.version)
        cid = self._channels.get(ck)
        if cid is None:
            sk = (header.schema, header.version)
            sid = self._schemas.get(sk)
            if sid is None:
                cls = REGISTRY[header.schema][header.version].cls
                data = json.dumps(json_schema(cls), sort_keys=True).encode()
                sid = w.register_schema(header.schema, SCHEMA_ENCODING, data)
                self._schemas[sk] = sid
            cid = w.register_channel(key, MESSAGE_ENCODING, sid, {"schema_version": str(header.version)})
            self._channels[ck] = cid
        return cid

    def write(self, key: str, payload: bytes, log_ns: int, header: Header | None) -> None:
        if self.split and self.messages:
            if (self.split_ns and log_ns - self._file_start_ns >= self.split_ns) or (
                self.split_bytes and self._bytes_est >= self.split_bytes
            ):
                self._close_file()
                self._open()
        if self._file_start_ns < 0:
            self._file_start_ns = log_ns
        cid = self._channel(key, header)
        w = self._writer
        assert w is not None
        if header is None:
            w.add_message(cid, log_ns, payload, 0, 0)
        else:
            w.add_message(cid, log_ns, payload, header.stamp_ns, header.seq & 0xFFFFFFFF)
        self.messages += 1
        self._bytes_est += len(payload) + 31

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS."""
        if self._writer is not None:
            self._writer.flush()
            self._bytes_est = self._stream.tell()

    def close(self) -> None:
        self._close_file()


_STOP = object()


def _next(q: queue.SimpleQueue[Any]) -> Any:
    try:
        return q.get_nowait()
    except queue.Empty:
        return None


MAX_QUEUED_BYTES = 512_000_000
"""The recorder's default bound on payload bytes queued in memory (``--max-queue-mb``)."""


class Recorder:
    """Subscribes raw to the include expressions and writes every accepted sample to a sink."""

    def __init__(
        self,
        node: Node,
        sink: McapSink,
        ledger: Ledger,
        keys: KeyFilter,
        *,
        flush_s: float = FLUSH_S,
        on_failure: Callable[[BaseException], None] | None = None,
        max_message_bytes: int = 0,
        max_total_bytes: int = 0,
    ) -> None:
        """``max_message_bytes`` / ``max_total_bytes`` > 0: budgets. A payload larger than the first,
        or one that would take the payload bytes written past the second, is not written (nor
        queued): it is counted per key in ``ledger.over_budget``. :attr:`max_queued_bytes` bounds the
        memory the queue between zenoh and the writer may hold."""
        if not keys.include:
            raise ValueError("a Recorder needs at least one include expression")
        self.node = node
        self.sink = sink
        self.ledger = ledger
        self.keys = keys
        self.flush_s = flush_s
        self.on_failure = on_failure
        self.max_message_bytes = max_message_bytes
        self.max_total_bytes = max_total_bytes
        self.max_queued_bytes = MAX_QUEUED_BYTES
        """> 0: a payload that would take the queue's bytes past this is dropped and counted (``queue``),
        so that a flood cannot grow the recorder's memory without bound (set before :meth:`start`)."""
        self._queued = 0
        """Payload bytes in the queue now (added by zenoh's threads, taken off by the writer's)."""
        self._queued_lock = threading.Lock()
        self.payload_bytes = 0
        self.failed: BaseException | None = None
        self.max_backlog = 0
        self.started_ns = 0
        self.stopped_ns = 0
        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._subs: list[Any] = []
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)

    # ---------------------------------------------------------------- zenoh side

    def _callback(self, index: int) -> Callable[[zenoh.Sample], None]:
        accept: dict[str, bool] = {}
        put = self._q.put
        now = time.time_ns
        keys = self.keys
        PUT = zenoh.SampleKind.PUT
        over = self.ledger.over_budget
        max_message = self.max_message_bytes
        max_queued = self.max_queued_bytes
        lock = self._queued_lock

        def on_sample(sample: zenoh.Sample) -> None:
            t = now()
            if sample.kind != PUT:
                return
            key = str(sample.key_expr)
            ok = accept.get(key)
            if ok is None:
                ok = keys(key) and keys.first_include(key) == index
                accept[key] = ok
            if ok:
                payload = sample.payload.to_bytes()
                if max_message and len(payload) > max_message:
                    over[(key, "message")] += 1
                    return
                if max_queued:
                    with lock:
                        if self._queued + len(payload) > max_queued:
                            over[(key, "queue")] += 1
                            return
                        self._queued += len(payload)
                put((t, key, payload))

        return on_sample

    def start(self) -> None:
        self.started_ns = time.time_ns()
        self._thread.start()
        for i, expr in enumerate(self.keys.include):
            self._subs.append(self.node.subscribe_raw(expr, self._callback(i)))

    def stop(self) -> None:
        """Stop listening, write what is queued, finish the file(s)."""
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self._subs.clear()
        self.stopped_ns = time.time_ns()
        self._q.put(_STOP)
        self._thread.join()
        if self.failed is None:
            self.sink.close()

    # ---------------------------------------------------------------- writer thread

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as e:  # disk full, permission lost: end the service, say why
            self.failed = e
            log.error("writing %s failed: %s: %s", self.sink.files[-1], type(e).__name__, e)
            if self.on_failure is not None:
                self.on_failure(e)

    def _dequeued(self, n: int) -> None:
        if self.max_queued_bytes:
            with self._queued_lock:
                self._queued -= n

    def _loop(self) -> None:
        q = self._q
        get = q.get
        sink = self.sink
        ledger = self.ledger
        bad = self.node.bad
        mono = time.monotonic
        flush_s = self.flush_s
        next_flush = mono() + flush_s
        while True:
            timeout = max(0.0, next_flush - mono())
            try:
                item = get(timeout=timeout)
            except queue.Empty:
                item = None
            n = 0
            while item is not None:
                if item is _STOP:
                    sink.flush()
                    return
                t, key, payload = item
                self._dequeued(len(payload))
                if self.max_total_bytes and self.payload_bytes + len(payload) > self.max_total_bytes:
                    ledger.over_budget[(key, "total")] += 1
                    item = None if n + 1 >= 512 else _next(q)
                    n += 1
                    continue
                self.payload_bytes += len(payload)
                try:
                    header: Header | None = decode_header(payload, key=key)
                except ProtocolError as e:
                    header = None
                    bad.record(e)
                    ledger.malformed[key] += 1
                if header is not None:
                    ledger.observe(key, header.src, header.seq)
                sink.write(key, payload, t, header)
                n += 1
                if n >= 512:
                    break
                try:
                    item = q.get_nowait()
                except queue.Empty:
                    item = None
            backlog = q.qsize()
            if backlog > self.max_backlog:
                self.max_backlog = backlog
            now = mono()
            if now >= next_flush:
                sink.flush()
                next_flush = now + flush_s
