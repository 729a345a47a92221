"""``apprentice replay-ctl {pause,resume,seek T,rate R,step [N],status}``: steer a running replay.

Sends one :class:`~protocols.messages.ReplayControl` to ``<ns>/replay/control`` (the namespace
the replay publishes into: the session's ``--namespace``, or the replay's ``--to-namespace``)
and prints each replay's answer, a :class:`~protocols.messages.ReplayStatus`: state (waiting,
playing, paused, ended), position and length of the replayed window in recording seconds, rate,
messages sent and the key of the next one. ``--json``: one JSON object per answering replay.

* ``pause`` / ``resume``: hold before the next message / go on from there (no catching up).
* ``seek T``: go to T seconds after the window's start (``apprentice replay --start-offset``
  counts from the recording's start); a paused replay stays paused there.
* ``rate R``: time scale from the next message on (2 = twice as fast, 0 = as fast as possible).
* ``step [N]``: while paused, send the next N messages (default 1) at once; answered once out.
* ``status``: nothing changes.

Exit codes: 0 done; 2 bad input (a bad argument or config, or a request the replay refuses,
e.g. a seek past the end or a step while playing: the replay's reason on one line); 1 no replay
answered within ``--timeout``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from protocols.codec import to_dict
from protocols.messages import ReplayControl, ReplayStatus
from protocols.node import QueryFailed
from protocols.service import EXIT_FAILED, EXIT_OK, UsageError
from protocols.session import add_arguments as add_session_arguments
from services.tools.introspect import live_run_on_hub, open_node, positive

PROG = "apprentice replay-ctl"


def _nonneg(what: str) -> Any:
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be a number, not {text!r}") from None
        if not 0 <= v < float("inf"):
            raise argparse.ArgumentTypeError(f"{what} must be a finite number >= 0, not {text}")
        return v

    return conv


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (__doc__ or "").split("\n\n")[0]
    sub = p.add_subparsers(dest="op", metavar="{pause,resume,seek,rate,step,status}", parser_class=type(p))
    sub.required = True
    parsers = [
        sub.add_parser("pause", help="hold before the next message"),
        sub.add_parser("resume", help="play on from where it holds"),
    ]
    seek = sub.add_parser("seek", help="go to T seconds after the replayed window's start")
    seek.add_argument("time", type=_nonneg("T"), metavar="T", help="seconds of recording time after the window's start")
    rate = sub.add_parser("rate", help="set the time scale")
    rate.add_argument("rate", type=_nonneg("R"), metavar="R", help="2 = twice as fast, 0 = as fast as possible")
    step = sub.add_parser("step", help="while paused: send the next N messages, then hold again")
    step.add_argument(
        "count", type=positive("N", integer=True), nargs="?", default=1, metavar="N", help="messages (default 1)"
    )
    parsers += [seek, rate, step, sub.add_parser("status", help="where the replay is; nothing changes")]
    for sp in parsers:
        sp.add_argument(
            "--json", action="store_true", help="each answer as one JSON object (default: a readable line per replay)"
        )
        sp.add_argument(
            "--timeout",
            type=positive("--timeout"),
            default=5.0,
            metavar="S",
            help="wait this long for the replay's answer (default 5 s)",
        )
        add_session_arguments(sp)


def describe(st: ReplayStatus) -> str:
    """One line for a person."""
    nxt = f", next {st.next_key}" if st.next_key else ""
    return (
        f"{st.state} at {st.position_s:.3f} s of {st.duration_s:.3f} s, rate {st.rate:g}, "
        f"sent {st.sent} (window holds {st.total}){nxt}"
    )


def run(args: argparse.Namespace) -> int:
    req = ReplayControl(
        op=args.op,
        time=getattr(args, "time", 0.0),
        rate=getattr(args, "rate", 1.0),
        count=getattr(args, "count", 1),
    )
    node = open_node("replay-ctl", args)
    key = node.keys.replay_control
    try:
        time.sleep(0.2)  # a session that has just connected learns the replay's queryable within this
        try:
            answers = node.query(key, req, ReplayStatus, timeout=args.timeout, every_queryable=True)  # each replay
        except QueryFailed as e:  # an answer that is not a ReplayStatus, or a failure in the replay
            raise UsageError(f"{key}: {'; '.join(e.errors)}") from None
    finally:
        node.close()
    if not answers:
        print(f"{PROG}: no replay answers on {key} within {args.timeout:g} s (is one running in this namespace?)"
              f"{live_run_on_hub(node.settings)}", file=sys.stderr)  # fmt: skip
        return EXIT_FAILED
    refused = [st.detail for st in answers if not st.ok]
    if refused:
        raise UsageError(f"{args.op} refused: {'; '.join(refused)}")
    for st in answers:
        print(json.dumps(to_dict(st)) if args.json else describe(st))
    return EXIT_OK
