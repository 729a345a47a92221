"""The recorder as a service: options, ``main``, the exit summary.

``apprentice record -o FILE ...`` and ``python -m services.nodes.recorder -o FILE ...``
take the same options and behave the same; the second is what a launch
manifest runs.
"""

from __future__ import annotations

import argparse
import json
import threading
from pathlib import Path
from typing import Any

from protocols.node import Node
from protocols.service import EXIT_FAILED, EXIT_OK, UsageError, run_parsed
from protocols.session import add_arguments as add_session_arguments

from .core import FLUSH_S, Ledger, McapSink, Recorder
from .filters import KeyFilter
from .repair import Repair, parts_of, repair_parts

NAME = "recorder"


def _positive(kind: type, what: str) -> Any:
    def conv(text: str) -> Any:
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be a number, not {text!r}") from None
        if v <= 0:
            raise argparse.ArgumentTypeError(f"{what} must be > 0, not {text}")
        return v

    return conv


def metadata_arg(text: str) -> tuple[str, dict[str, str]]:
    """``NAME=JSON`` (a JSON object) -> an MCAP metadata record: string values as they are,
    any other value as its JSON text (MCAP metadata maps strings to strings)."""
    name, sep, body = text.partition("=")
    name = name.strip()
    if not sep or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=JSON-OBJECT, not {text!r}")
    try:
        obj = json.loads(body)
    except json.JSONDecodeError as e:
        raise argparse.ArgumentTypeError(f"{name}: not JSON ({e.msg} at column {e.colno})") from None
    if not isinstance(obj, dict):
        raise argparse.ArgumentTypeError(f"{name}: expected a JSON object, got {type(obj).__name__}")
    if name in RESERVED_METADATA:
        raise argparse.ArgumentTypeError(f"{name}: the recorder writes that record itself")
    return name, {str(k): v if isinstance(v, str) else json.dumps(v) for k, v in obj.items()}


RESERVED_METADATA = ("apprentice.recording", "apprentice.stats")
MAX_MESSAGE_MB = 4.0
"""Budget of one message: the largest message of a run (a best-response policy, a long
trajectory) is well under 1 MB."""
MAX_TOTAL_MB = 4096.0
MAX_QUEUE_MB = 512.0  # core.MAX_QUEUED_BYTES
"""Payload bytes the recorder holds in memory between zenoh and the writer (a flood is dropped past it)."""
"""Budget of a recording's payloads: a 100-trial run records about 100 MB."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Recorder options, the zenoh options, ``--name`` and ``--log-level``."""
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="MCAP file to write")
    p.add_argument(
        "--keys",
        action="append",
        default=None,
        metavar="EXPR",
        help="zenoh key expression to record (repeatable; default <ns>/**)",
    )
    p.add_argument("--exclude", action="append", default=[], metavar="EXPR", help="key expression to leave out")
    p.add_argument(
        "--keep-existing",
        action="store_true",
        help="if FILE exists, write <stem>.rN<suffix> (the first free N >= 1) instead of overwriting it: a "
        "restarted recorder keeps what its predecessor wrote",
    )
    p.add_argument(
        "--split-size",
        type=_positive(float, "--split-size"),
        metavar="MB",
        help="start a new numbered file (FILE stem + _000.mcap, ...) every MB megabytes",
    )
    p.add_argument(
        "--split-duration",
        type=_positive(float, "--split-duration"),
        metavar="S",
        help="start a new numbered file every S seconds of receive time",
    )
    p.add_argument(
        "--flush-interval",
        type=_positive(float, "--flush-interval"),
        default=FLUSH_S,
        metavar="S",
        help=f"close and flush the chunk in progress at least this often (default {FLUSH_S} s)",
    )
    p.add_argument(
        "--metadata",
        action="append",
        type=metadata_arg,
        default=[],
        metavar="NAME=JSON",
        help="also write an MCAP metadata record NAME with the JSON object's entries (repeatable; in every "
        "file of a split recording), e.g. 'apprentice.run={\"seed\": 0}'",
    )
    p.add_argument(
        "--max-message-mb",
        type=_positive(float, "--max-message-mb"),
        default=MAX_MESSAGE_MB,
        metavar="MB",
        help=f"do not write a message larger than this; count it per key (default {MAX_MESSAGE_MB:g} MB)",
    )
    p.add_argument(
        "--max-total-mb",
        type=_positive(float, "--max-total-mb"),
        default=MAX_TOTAL_MB,
        metavar="MB",
        help="stop writing messages once their payloads reach this many MB; count the rest per key"
        f" (default {MAX_TOTAL_MB:g} MB)",
    )
    p.add_argument(
        "--max-queue-mb",
        type=_positive(float, "--max-queue-mb"),
        default=MAX_QUEUE_MB,
        metavar="MB",
        help="hold at most this much received payload in memory before it is written; more is dropped and "
        f"counted (default {MAX_QUEUE_MB:g} MB)",
    )
    p.add_argument("--json", action="store_true", help="print the exit summary as one JSON object")
    add_session_arguments(p)
    p.add_argument("--name", help="service name (liveliness token, log prefix)")
    p.add_argument("--log-level", default=None, help="DEBUG, INFO, WARNING (default $APPRENTICE_LOG or INFO)")


def build_parser(prog: str = "python -m services.nodes.recorder") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="record every message under the namespace to MCAP")
    add_arguments(p)
    return p


def main(args: argparse.Namespace, node: Node, stop: threading.Event) -> int:
    """Record until ``stop`` is set, then print the summary; 1 if writing failed."""
    out = Path(args.output)
    if out.is_dir():
        raise UsageError(f"-o {out}: is a directory")
    if not out.parent.exists():
        raise UsageError(f"-o {out}: directory {out.parent} does not exist")
    predecessors: list[Path] = []
    if args.keep_existing:
        predecessors = parts_of(out)  # a restarted recorder's: repaired below if one has no footer
        out = next_free(out)
    include = args.keys or [node.keys.all]
    keys = KeyFilter(include, args.exclude)
    ledger = Ledger()
    meta = {
        "namespace": node.keys.ns,
        "keys": json.dumps(include),
        "exclude": json.dumps(args.exclude),
        "recorder": node.src,
    }
    sink = McapSink(
        out,
        metadata=meta,
        records=dict(args.metadata),
        split_bytes=int((args.split_size or 0) * 1e6),
        split_ns=int((args.split_duration or 0) * 1e9),
        ledger=ledger,
    )
    rec = Recorder(
        node,
        sink,
        ledger,
        keys,
        flush_s=args.flush_interval,
        on_failure=lambda _e: stop.set(),
        max_message_bytes=int(args.max_message_mb * 1e6),
        max_total_bytes=int(args.max_total_mb * 1e6),
    )
    rec.max_queued_bytes = int(args.max_queue_mb * 1e6)
    rec.start()
    node.ready()
    node.log.info("recording %s to %s", " ".join(include), sink.files[0])
    repaired: list[Repair] = []
    fixer = threading.Thread(  # beside the recording, not before it: a restart's readiness waits for nothing
        target=lambda: repaired.extend(repair_parts(predecessors, by=node.src)), name="mcap-repair", daemon=True
    )
    fixer.start()
    stop.wait()
    rec.stop()
    fixer.join()
    summary = {
        **ledger.as_dict(),
        "files": [str(f) for f in sink.files],
        "messages_written": sink.messages,
        "max_backlog": rec.max_backlog,
        "duration_s": round((rec.stopped_ns - rec.started_ns) / 1e9, 3),
        "failed": f"{type(rec.failed).__name__}: {rec.failed}" if rec.failed else "",
        "repaired": [r.as_json() for r in repaired],
    }
    if args.json:
        print(json.dumps(summary, sort_keys=True), flush=True)
    else:
        print(format_summary(summary), flush=True)
    return EXIT_FAILED if rec.failed else EXIT_OK


def next_free(out: Path) -> Path:
    """``out`` if it does not exist, else ``<stem>.rN<suffix>`` for the first N >= 1 that does not."""
    n = 0
    path = out
    while path.exists():
        n += 1
        path = out.with_name(f"{out.stem}.r{n}{out.suffix}")
    return path


def format_summary(s: dict[str, Any]) -> str:
    """The exit table: received / missing / malformed per key."""
    files = s["files"]
    where = files[0] if len(files) == 1 else f"{files[0]} .. {files[-1]} ({len(files)} files)"
    lines = [f"recorded {s['messages_written']} messages in {s['duration_s']:.1f} s to {where}"]
    rows = s["keys"]
    width = max([len("key")] + [len(k) for k in rows])
    head = f"  {'key':<{width}}  {'pubs':>4}  {'received':>9}  {'missing':>8}  {'malformed':>9}"
    lines.append(head)
    for k, r in rows.items():
        extra = f"  ({r['out_of_order']} out of order)" if r["out_of_order"] else ""
        if r.get("over_budget"):
            extra += f"  ({r['over_budget']} over budget, not written)"
        lines.append(
            f"  {k:<{width}}  {r['publishers']:>4}  {r['received']:>9}  {r['missing']:>8}  {r['malformed']:>9}{extra}"
        )
    lines.append(f"  {'total':<{width}}  {'':>4}  {s['received']:>9}  {s['missing']:>8}  {s['malformed']:>9}")
    if s.get("over_budget"):
        why = s.get("over_budget_by_reason", {})
        lines.append(
            f"  over budget, not written: {s['over_budget']} ({why.get('message', 0)} too large,"
            f" {why.get('total', 0)} past the total budget, {why.get('queue', 0)} past the memory queue's bound)"
        )
    if s.get("failed"):
        lines.append(f"  writing failed: {s['failed']}")
    for r in s.get("repaired", []):
        lines.append(
            f"  repaired {r['path']} (no footer): {r['messages_recovered']} messages recovered from "
            f"{r['readable_bytes']} of its {r['original_bytes']} bytes"
        )
    return "\n".join(lines)


def run_args(args: argparse.Namespace) -> int:
    """Run with parsed ``args`` (the ``apprentice record`` subcommand)."""
    return run_parsed(NAME, "apprentice record", main, args)
