"""``apprentice node list``: the services that are alive, with role, pid and host, like ``ros2 node list``.

Who is alive comes from liveliness: the ``<ns>/alive/...`` tokens of every token row of the key
table (``alive/service/<name>`` for each ready service, and the lockstep's participants'
tokens), asked one row at a time so that an ACL that grants each row (the ``operator`` role)
allows every question. A token carries only its key, so each ready service also answers
``<ns>/nodes/<name>`` (protocols.node.Node.ready) with its pid, host, role, session id and the
tokens it declared; a token whose owner does not answer is still listed, without pid and host.

Output: one line per service (NAME ROLE PID HOST TOKENS), then the tokens no service claimed;
``--json``: a list of ``{name, role, pid, host, src, started_ns, tokens}`` (pid, host, src null
for a service that did not answer; a token no service claimed is an entry with name null).
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from protocols.keys import KEY_TABLE, TOKEN, role_of_service
from protocols.node import Node
from protocols.service import EXIT_OK
from protocols.session import add_arguments as add_session_arguments

from . import nothing_heard_hint, open_node, positive

SETTLE_S = 0.3
"""A session that has just connected learns the others' declarations within this (loopback)."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="node_command", metavar="{list}", parser_class=type(p))
    sub.required = True
    ls = sub.add_parser("list", help="services that are alive: role, pid, host", description=__doc__)
    ls.add_argument(
        "--json", action="store_true", help="print one JSON list of {name, role, pid, host, ...} (default: a table)"
    )
    ls.add_argument(
        "--timeout",
        type=positive("--timeout"),
        default=2.0,
        metavar="S",
        help="wait up to this long for tokens and for every service's answer (default 2 s)",
    )
    add_session_arguments(ls, tool=True)


def run(args: argparse.Namespace) -> int:
    node = open_node("node", args)
    try:
        entries = alive_nodes(node, args.timeout)
    finally:
        node.close()
    if args.json:
        print(json.dumps(entries))
        return EXIT_OK
    if not entries:
        hint = nothing_heard_hint(node.settings)
        print(f"no service is alive under {node.keys.ns} (session: {node.settings.source}){hint}")
        return EXIT_OK
    rows = [
        (
            e["name"] or "-",
            e["role"] or "-",
            "-" if e["pid"] is None else str(e["pid"]),
            e["host"] or "-",
            " ".join(t.removeprefix(node.keys.ns + "/") for t in e["tokens"]),
        )
        for e in entries
    ]
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(("NAME", "ROLE", "PID", "HOST"))]
    print("  ".join(h.ljust(w) for h, w in zip(("NAME", "ROLE", "PID", "HOST"), widths, strict=True)) + "  TOKENS")
    for r in rows:
        print("  ".join(v.ljust(w) for v, w in zip(r[:4], widths, strict=True)) + "  " + r[4])
    return EXIT_OK


def alive_tokens(node: Node, timeout: float) -> list[str]:
    """Every liveliness token under the namespace, one question per token row of the key table."""
    handlers = [
        node.session.liveliness().get(row.expr(node.keys.ns), timeout=timeout) for row in KEY_TABLE if row.kind == TOKEN
    ]
    out: set[str] = set()
    for h in handlers:
        out.update(str(r.ok.key_expr) for r in h if r.ok is not None)
    return sorted(out)


def alive_nodes(node: Node, timeout: float) -> list[dict[str, Any]]:
    """The ``--json`` entries: services by name, then unclaimed tokens."""
    time.sleep(SETTLE_S)
    tokens = alive_tokens(node, timeout)
    service_prefix = node.keys.alive_service_all[:-1]
    names = {t[len(service_prefix) :] for t in tokens if t.startswith(service_prefix)}
    infos = {i.name: i for i in node.node_infos(names, timeout)}
    claimed: set[str] = set()
    out: list[dict[str, Any]] = []
    for name in sorted(names | set(infos)):
        info = infos.get(name)
        own = sorted(set(info.tokens) & set(tokens)) if info is not None else [node.keys.alive_service(name)]
        claimed.update(own)
        out.append(
            {
                "name": name,
                "role": (info.role if info is not None and info.role else role_of_service(name)),
                "pid": info.pid if info is not None else None,
                "host": info.host if info is not None else None,
                "src": info.src if info is not None else None,
                "started_ns": info.started_ns if info is not None else None,
                "tokens": own,
            }
        )
    for t in tokens:
        if t not in claimed:
            out.append(
                {"name": None, "role": None, "pid": None, "host": None, "src": None, "started_ns": None, "tokens": [t]}
            )
    return out
