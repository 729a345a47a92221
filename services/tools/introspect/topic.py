"""``apprentice topic list|echo|hz``: the keys of a running system, like ``ros2 topic``.

* ``list`` listens to every key under the namespace for ``--duration`` seconds and prints each key
  that carried messages - its schema and version (from each payload's header), its rate and its
  publishers (the header's ``_src``: ``name:pid:id`` of the publishing session) - and the keys
  that ready services declare publishers on but that were silent in the window (rate 0, from
  their ``<ns>/nodes/<name>`` answers). ``--json``: a list of ``{key, schema, publishers,
  rate_hz}`` (plus ``version``, ``schemas`` - every ``name/version`` seen, most frequent first -,
  ``messages`` and ``malformed``).
* ``echo KEY`` prints every message on KEY (wildcards allowed) decoded and validated by its
  schema, one per line; ``--json`` makes each line a JSON object ``{key, schema, version, seq,
  stamp_ns, src, msg}`` (bytes base64, NaN null). A payload that does not decode is one line on
  stderr naming key and reason, and echo goes on.
* ``hz KEY`` prints the rate of KEY once a second over the last ``--window`` messages: mean
  rate, shortest, longest and the spread of the periods (receive times, in this process).

Each runs until ``--count`` / ``--duration`` says or Ctrl-C (exit 0). A bad KEY or a bad
``--config``: one error line, exit 2.
"""

from __future__ import annotations

import argparse
import json
import queue
import statistics
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import zenoh

from protocols.codec import decode, decode_header, to_dict
from protocols.errors import ProtocolError
from protocols.node import Node
from protocols.service import EXIT_OK
from protocols.session import add_arguments as add_session_arguments
from protocols.session import settings_from_args

from . import brief, nothing_heard_hint, open_node, plain, positive, resolve_key, stop_on_signals

PROG = "apprentice topic"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="topic_command", metavar="{list,echo,hz}", parser_class=type(p))
    sub.required = True
    ls = sub.add_parser("list", help="keys with messages: schema, rate, publishers", description=_doc("list"))
    ls.add_argument(
        "--json", action="store_true", help="one JSON list of {key, schema, publishers, rate_hz} (default: a table)"
    )
    ls.add_argument(
        "--duration",
        type=positive("--duration"),
        default=2.0,
        metavar="S",
        help="listen this long before printing (default 2 s)",
    )
    echo = sub.add_parser("echo", help="print the messages on KEY, decoded by their schema", description=_doc("echo"))
    echo.add_argument("key", metavar="KEY", help="key below the namespace (sim/clock, robots/*/state, **) or whole")
    echo.add_argument("--json", action="store_true", help="one JSON object per message (default: a readable line)")
    echo.add_argument(
        "--count", type=positive("--count", integer=True), metavar="N", help="stop after N messages (default: never)"
    )
    echo.add_argument(
        "--duration", type=positive("--duration"), metavar="S", help="stop after S seconds (default: never)"
    )
    hz = sub.add_parser("hz", help="the rate of KEY, like ros2 topic hz", description=_doc("hz"))
    hz.add_argument("key", metavar="KEY", help="key below the namespace or whole; a wildcard gives the rate of all")
    hz.add_argument(
        "--window",
        type=positive("--window", integer=True),
        default=1000,
        metavar="N",
        help="rate over the last N messages (default 1000)",
    )
    hz.add_argument(
        "--json", action="store_true", help="each report as a JSON object (default: a readable line a second)"
    )
    hz.add_argument(
        "--duration", type=positive("--duration"), metavar="S", help="stop after S seconds (default: never)"
    )
    for sp in (ls, echo, hz):
        add_session_arguments(sp, tool=True)
    p.set_defaults(_sub_run={"list": run_list, "echo": run_echo, "hz": run_hz})


def _doc(command: str) -> str:
    text = __doc__ or ""
    for para in text.split("\n* "):
        if para.startswith(f"``{command}"):
            return " ".join(para.split("\n\n")[0].split())  # its own paragraph, not the module's closing one
    return ""


def run(args: argparse.Namespace) -> int:
    rc: int = args._sub_run[args.topic_command](args)
    return rc


# ---------------------------------------------------------------- list


@dataclass
class KeyStats:
    """What one key carried in the window."""

    messages: int = 0
    malformed: int = 0
    first: float = 0.0
    last: float = 0.0
    schemas: dict[str, int] = field(default_factory=dict)  # "name/version" -> messages
    publishers: set[str] = field(default_factory=set)

    def rate_hz(self, window_s: float) -> float:
        n = self.messages + self.malformed
        if n > 1 and self.last > self.first:
            return (n - 1) / (self.last - self.first)
        return n / window_s


def survey(node: Node, duration: float) -> list[dict[str, Any]]:
    """Listen to every key for ``duration`` s; one entry per key (see the module docstring)."""
    stats: dict[str, KeyStats] = {}

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.monotonic()
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        if not payload and sample.kind != zenoh.SampleKind.PUT:
            return
        st = stats.get(key)
        if st is None:
            st = stats[key] = KeyStats(first=now)
        st.last = now
        try:
            h = decode_header(payload, key=key)
        except ProtocolError:
            st.malformed += 1
            return
        st.messages += 1
        name = f"{h.schema}/{h.version}"
        st.schemas[name] = st.schemas.get(name, 0) + 1
        st.publishers.add(h.src)

    node.subscribe_raw(node.keys.all, on_sample)  # callbacks run on one zenoh thread per session
    began = time.monotonic()
    time.sleep(duration)
    window = time.monotonic() - began
    snapshot = dict(stats)
    infos = node.node_infos(node.service_names(0.5), timeout=0.5)  # after the window: the mesh has formed
    out: list[dict[str, Any]] = []
    for key, st in sorted(snapshot.items()):
        schemas = sorted(st.schemas, key=lambda s: -st.schemas[s])
        name, _, version = schemas[0].rpartition("/") if schemas else ("", "", "0")
        out.append(
            {
                "key": key,
                "schema": name,  # the most frequent; every one seen is in "schemas"
                "version": int(version),
                "schemas": schemas,
                "publishers": sorted(st.publishers),
                "rate_hz": round(st.rate_hz(window), 3),
                "messages": st.messages,
                "malformed": st.malformed,
            }
        )
    silent: dict[str, set[str]] = {}
    for info in infos:
        for key in info.publishes:
            if key not in snapshot:
                silent.setdefault(key, set()).add(info.src)
    for key, srcs in silent.items():
        out.append(
            {"key": key, "schema": "", "version": 0, "schemas": [], "publishers": sorted(srcs), "rate_hz": 0.0,
             "messages": 0, "malformed": 0}
        )  # fmt: skip
    out.sort(key=lambda e: e["key"])
    return out


def run_list(args: argparse.Namespace) -> int:
    node = open_node("topic", args, listens=True)
    try:
        entries = survey(node, args.duration)
    finally:
        node.close()
    if args.json:
        print(json.dumps(entries))
        return EXIT_OK
    if not entries:
        print(
            f"no messages under {node.keys.ns}/** in {args.duration:g} s and no ready service declares a publisher"
            f"{nothing_heard_hint(node.settings)}"
        )
        return EXIT_OK
    width = max(len(e["key"]) for e in entries)
    swidth = max(len("SCHEMA"), *(len(_schema(e)) for e in entries))
    print(f"{'KEY':<{width}}  {'SCHEMA':<{swidth}}  {'RATE Hz':>9}  PUBLISHERS")
    for e in entries:
        bad = f" ({e['malformed']} malformed)" if e["malformed"] else ""
        print(f"{e['key']:<{width}}  {_schema(e):<{swidth}}  {e['rate_hz']:>9.2f}  {', '.join(e['publishers'])}{bad}")
    return EXIT_OK


def _schema(e: dict[str, Any]) -> str:
    return ",".join(e["schemas"]) or "-"


# ---------------------------------------------------------------- echo


def run_echo(args: argparse.Namespace) -> int:
    settings = settings_from_args(args)
    key = resolve_key(settings.namespace, args.key)  # a bad KEY is refused before a session opens
    node = open_node("topic", args, settings, listens=True)
    try:
        return _echo(node, key, args)
    finally:
        node.close()


def _echo(node: Node, key: str, args: argparse.Namespace) -> int:
    stop = stop_on_signals()
    inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()

    def on_sample(sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        if payload or sample.kind == zenoh.SampleKind.PUT:
            inbox.put((str(sample.key_expr), payload))

    node.subscribe_raw(key, on_sample)
    deadline = None if args.duration is None else time.monotonic() + args.duration
    shown = bad = 0
    out = sys.stdout
    while not stop.is_set() and (args.count is None or shown < args.count):
        left = 0.1 if deadline is None else min(0.1, deadline - time.monotonic())
        if left <= 0:
            break
        try:
            k, payload = inbox.get(timeout=left)
        except queue.Empty:
            continue
        try:
            header, msg = decode(payload, None, key=k)  # type: ignore[var-annotated]
        except ProtocolError as e:
            bad += 1
            print(f"{PROG} echo: malformed payload: {e}", file=sys.stderr, flush=True)
            continue
        data = to_dict(msg)
        if args.json:
            line = json.dumps(
                {"key": k, "schema": header.schema, "version": header.version, "seq": header.seq,
                 "stamp_ns": header.stamp_ns, "src": header.src, "msg": plain(data)},
                allow_nan=False,
            )  # fmt: skip
        else:
            body = json.dumps(brief(data), allow_nan=False, separators=(", ", ": "))
            line = f"{k} {header.schema}/{header.version} #{header.seq} from {header.src}: {body}"
        out.write(line + "\n")
        out.flush()
        shown += 1
    print(f"{PROG} echo: {shown} message(s) on {key}" + (f", {bad} malformed" if bad else ""), file=sys.stderr)
    return EXIT_OK


# ---------------------------------------------------------------- hz


def rate_report(times: deque[float]) -> dict[str, float] | None:
    """Rate and period statistics over receive times (oldest first); None below two messages."""
    if len(times) < 2:
        return None
    periods = [b - a for a, b in zip(times, list(times)[1:], strict=False)]
    span = times[-1] - times[0]
    return {
        "rate_hz": (len(times) - 1) / span if span > 0 else 0.0,
        "min_s": min(periods),
        "max_s": max(periods),
        "std_s": statistics.pstdev(periods),
        "window": len(periods),
    }


def run_hz(args: argparse.Namespace) -> int:
    settings = settings_from_args(args)
    key = resolve_key(settings.namespace, args.key)  # a bad KEY is refused before a session opens
    node = open_node("topic", args, settings, listens=True)
    try:
        return _hz(node, key, args)
    finally:
        node.close()


def _hz(node: Node, key: str, args: argparse.Namespace) -> int:
    stop = stop_on_signals()
    times: deque[float] = deque(maxlen=args.window + 1)
    total = 0

    def on_sample(sample: zenoh.Sample) -> None:
        nonlocal total
        times.append(time.monotonic())
        total += 1

    node.subscribe_raw(key, on_sample)
    began = time.monotonic()
    deadline = None if args.duration is None else began + args.duration
    seen = 0
    while not stop.is_set():
        wait = 1.0 if deadline is None else min(1.0, deadline - time.monotonic())
        if wait <= 0 or stop.wait(wait):
            break
        rep = rate_report(deque(list(times)))
        fresh, seen = total - seen, total
        if rep is None or not fresh:
            print(f"{key}: no new messages" if total else f"{key}: no messages yet", flush=True)
            continue
        if args.json:
            print(json.dumps({"key": key, **{k: round(v, 6) for k, v in rep.items()}, "messages": total}), flush=True)
        else:
            print(
                f"{key}: average rate {rep['rate_hz']:.3f} Hz  min {rep['min_s']:.4f} s  max {rep['max_s']:.4f} s  "
                f"std dev {rep['std_s']:.5f} s  window {int(rep['window'])}",
                flush=True,
            )
    return EXIT_OK
