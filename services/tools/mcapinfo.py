"""``apprentice info FILE [FILE ...] [--json]``: what a recording holds, like ``mcap info``.

FILE may name a split recording by the name it was recorded under
(``run.mcap`` for run_000.mcap, run_001.mcap, ...), or several files: each
part is described, then the whole (``recording:``; in ``--json`` one object
``{"parts": [...], "total": {...}}``). A single file gives the same output as
always.

Channels (key, message type, count, rate), schemas, duration, start and end,
chunks and compression, the recorder's own counts when it finished, and
whether the file is truncated (the recorder was killed before it could write
the summary and footer). A truncated file is read up to its last complete
record. An unreadable or damaged file: one error line, exit code 2.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
from typing import Any

from protocols.service import EXIT_OK
from services.nodes.recorder.reader import FileInfo, recording_files, scan


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "file",
        metavar="FILE",
        nargs="+",
        help="MCAP recording: a file, a split set by its recorded name (run.mcap for run_000.mcap, ...), or several",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _iso(ns: int) -> str:
    return dt.datetime.fromtimestamp(ns / 1e9, tz=dt.UTC).isoformat(timespec="microseconds")


def _rate(count: int, first: int, last: int) -> float:
    return (count - 1) / ((last - first) / 1e9) if count > 1 and last > first else 0.0


def describe(info: FileInfo) -> dict[str, Any]:
    """The recording as plain data (the ``--json`` object)."""
    channels = []
    for ch in sorted(info.channels.values(), key=lambda c: (c.topic, c.id)):
        channels.append(
            {
                "id": ch.id,
                "key": ch.topic,
                "schema": ch.schema_name,
                "schema_version": int(ch.metadata.get("schema_version", "0") or 0),
                "schema_encoding": ch.schema.encoding if ch.schema is not None else "",
                "message_encoding": ch.message_encoding,
                "malformed": ch.metadata.get("malformed") == "true",
                "messages": ch.count,
                "bytes": ch.bytes,
                "rate_hz": round(_rate(ch.count, ch.first_ns, ch.last_ns), 3),
                "first_ns": ch.first_ns,
                "last_ns": ch.last_ns,
            }
        )
    stats: dict[str, Any] = {}
    raw_stats = info.metadata.get("apprentice.stats")
    if raw_stats:
        stats = {k: int(v) for k, v in raw_stats.items() if k != "keys" and v.isdigit()}
        try:
            stats["keys"] = json.loads(raw_stats.get("keys", "{}"))
        except json.JSONDecodeError:
            pass
    return {
        "file": info.path,
        "size_bytes": info.size,
        "library": info.library,
        "profile": info.profile,
        "messages": info.message_count,
        "start_ns": info.start_ns,
        "end_ns": info.end_ns,
        "start": _iso(info.start_ns) if info.message_count else "",
        "end": _iso(info.end_ns) if info.message_count else "",
        "duration_s": round(info.duration_s, 6),
        "chunks": info.chunk_count,
        "compression": dict(info.compression),
        "compressed_bytes": info.compressed_bytes,
        "uncompressed_bytes": info.uncompressed_bytes,
        "channels": channels,
        "schemas": [
            {"id": s.id, "name": s.name, "encoding": s.encoding, "bytes": len(s.data)}
            for s in sorted(info.schemas.values(), key=lambda s: s.id)
        ],
        "metadata": info.metadata,
        "recorder_stats": stats,
        "truncated": info.truncated,
        "truncation": info.truncation,
        "readable_bytes": info.readable_bytes,
    }


def _size(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} GiB"  # pragma: no cover


def format_text(d: dict[str, Any]) -> str:
    lines = [
        f"file:        {d['file']} ({_size(d['size_bytes'])})",
        f"library:     {d['library'] or '-'}",
        f"messages:    {d['messages']}",
        f"duration:    {d['duration_s']:.3f} s",
    ]
    if d["messages"]:
        lines.append(f"start:       {d['start']} ({d['start_ns'] / 1e9:.9f})")
        lines.append(f"end:         {d['end']} ({d['end_ns'] / 1e9:.9f})")
    if d["chunks"]:
        comp = ", ".join(f"{k}: {n}" for k, n in d["compression"].items())
        ratio = d["compressed_bytes"] / d["uncompressed_bytes"] if d["uncompressed_bytes"] else 1.0
        lines.append(
            f"chunks:      {d['chunks']} ({comp}; {_size(d['uncompressed_bytes'])} -> "
            f"{_size(d['compressed_bytes'])}, {100 * ratio:.0f} %)"
        )
    lines.append(f"channels:    {len(d['channels'])}")
    width = max([0] + [len(c["key"]) for c in d["channels"]])
    cwidth = max([0] + [len(str(c["messages"])) for c in d["channels"]])
    for c in d["channels"]:
        if c["malformed"]:
            what = f"(malformed payloads, no schema) {c['message_encoding']}"
        else:
            what = f"{c['schema']} v{c['schema_version']} [{c['schema_encoding']}] {c['message_encoding']}"
        lines.append(
            f"  ({c['id']}) {c['key']:<{width}}  {c['messages']:>{cwidth}} msgs ({c['rate_hz']:.2f} Hz)  {what}"
        )
    lines.append(f"schemas:     {len(d['schemas'])}")
    for s in d["schemas"]:
        lines.append(f"  ({s['id']}) {s['name']} [{s['encoding']}]")
    st = d["recorder_stats"]
    if st:
        lines.append(
            f"recorder:    received {st.get('received', '?')}, missing {st.get('missing', '?')}, "
            f"malformed {st.get('malformed', '?')}"
        )
    rec = d["metadata"].get("apprentice.recording", {})
    if rec:
        lines.append(f"namespace:   {rec.get('namespace', '?')} (keys {rec.get('keys', '?')})")
    if d["truncated"]:
        lines.append(f"truncated:   yes - {d['truncation']}; read {d['readable_bytes']} of {d['size_bytes']} bytes")
    else:
        lines.append("truncated:   no")
    return "\n".join(lines)


def total(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """Several described files as one recording: counts and bytes summed per key and schema."""
    with_msgs = [d for d in parts if d["messages"]]
    start = min((d["start_ns"] for d in with_msgs), default=0)
    end = max((d["end_ns"] for d in with_msgs), default=0)
    keys: dict[tuple[str, str], dict[str, Any]] = {}
    for d in parts:
        for c in d["channels"]:
            row = keys.setdefault(
                (c["key"], c["schema"]),
                {
                    "key": c["key"],
                    "schema": c["schema"],
                    "messages": 0,
                    "bytes": 0,
                    "first_ns": c["first_ns"],
                    "last_ns": 0,
                },
            )
            row["messages"] += c["messages"]
            row["bytes"] += c["bytes"]
            row["first_ns"] = min(row["first_ns"], c["first_ns"])
            row["last_ns"] = max(row["last_ns"], c["last_ns"])
    for row in keys.values():
        row["rate_hz"] = round(_rate(row["messages"], row["first_ns"], row["last_ns"]), 3)
    return {
        "files": [d["file"] for d in parts],
        "size_bytes": sum(d["size_bytes"] for d in parts),
        "messages": sum(d["messages"] for d in parts),
        "start_ns": start,
        "end_ns": end,
        "start": _iso(start) if with_msgs else "",
        "end": _iso(end) if with_msgs else "",
        "duration_s": round((end - start) / 1e9, 6),
        "channels": [keys[k] for k in sorted(keys)],
        "truncated_files": [d["file"] for d in parts if d["truncated"]],
    }


def format_total(t: dict[str, Any]) -> str:
    lines = [
        f"recording:   {len(t['files'])} files ({_size(t['size_bytes'])})",
        f"messages:    {t['messages']}",
        f"duration:    {t['duration_s']:.3f} s",
    ]
    if t["messages"]:
        lines.append(f"start:       {t['start']} ({t['start_ns'] / 1e9:.9f})")
        lines.append(f"end:         {t['end']} ({t['end_ns'] / 1e9:.9f})")
    lines.append(f"keys:        {len(t['channels'])}")
    width = max([0] + [len(c["key"]) for c in t["channels"]])
    cwidth = max([0] + [len(str(c["messages"])) for c in t["channels"]])
    for c in t["channels"]:
        what = c["schema"] or "(malformed payloads, no schema)"
        lines.append(f"  {c['key']:<{width}}  {c['messages']:>{cwidth}} msgs ({c['rate_hz']:.2f} Hz)  {what}")
    cut = t["truncated_files"]
    lines.append(f"truncated:   {', '.join(cut)}" if cut else "truncated:   none")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    files = recording_files(args.file)  # McapFileError is a UsageError: one line, exit 2
    parts = [describe(scan(f)) for f in files]
    if len(parts) == 1:
        print(json.dumps(parts[0], sort_keys=True) if args.json else format_text(parts[0]))
        return EXIT_OK
    t = total(parts)
    if args.json:
        print(json.dumps({"parts": parts, "total": t}, sort_keys=True))
    else:
        print("\n\n".join([*(format_text(d) for d in parts), format_total(t)]))
    return EXIT_OK
