"""Live introspection of a running system: ``apprentice topic list|echo|hz`` and ``apprentice node list``.

Each command opens its own zenoh session with the options every process takes (``--config FILE``,
``--connect``, ``--namespace``, ...; default the embedded local deployment) and only listens and
asks: it subscribes, asks which liveliness tokens are alive and queries ``<ns>/nodes/<name>``; it
never puts and never declares a token, so it is not a service of the run and takes no part in
lockstep. In a secure deployment it runs as the key table's ``operator`` role.

A KEY on the command line is below the namespace (``sim/clock``, ``robots/*/state``, ``**``) or
a whole key expression that starts with the namespace (``apprentice/sim/clock``).
"""

from __future__ import annotations

import argparse
import base64
import math
import signal
import sys
import threading
from typing import Any

import zenoh

from protocols import live_runs
from protocols.node import Node
from protocols.service import UsageError
from protocols.session import Settings, missing_hub, require_hub, settings_from_args


def open_node(name: str, args: argparse.Namespace, settings: Settings | None = None, *, listens: bool = False) -> Node:
    """A session for the tool (``--config`` and the other session options); bad config: UsageError.
    With no hub where the deploy connects, a tool that asks (node list, replay-ctl) fails in one line
    naming the endpoint and how to start a hub (exit 1); one that ``listens`` (topic) says the same
    line on stderr and goes on listening, since zenoh keeps retrying and a hub may come."""
    if settings is None:
        settings = settings_from_args(args)  # ConfigError: one line, exit 2
    say_joined(name, settings)
    if listens:
        why = missing_hub(settings)
        if why is not None:
            print(f"apprentice {name}: waiting: {why}", file=sys.stderr, flush=True)
    else:
        require_hub(settings)
    try:
        return Node(name, settings)
    except Exception as e:  # zenoh refuses the configuration (an endpoint it cannot parse, ...)
        raise UsageError(f"cannot open a zenoh session with {settings.source} ({e})") from None


def say_joined(name: str, settings: Settings) -> None:
    """One line on stderr naming the live run a tool found by itself (protocols.session.tool_settings)."""
    if settings.joined:
        print(f"apprentice {name}: {settings.joined}", file=sys.stderr, flush=True)


def live_run_on_hub(settings: Settings) -> str:
    """What to add when a replay (or replay-ctl) met nobody on the embedded default: a live default run
    holds that endpoint, and its router lets no replay in (the operator's credential, the tools', may
    not put; a replay into a live run would fight its sim anyway)."""
    if settings.source != "<embedded default>":
        return ""
    run = next((r for r in live_runs.live_runs() if r.endpoint in settings.connect), None)
    if run is None:
        return ""
    return (
        f"; the live run in {run.shown()} holds that endpoint, and its own router lets no replay in: give the "
        "replay a hub of its own ('apprentice router --listen tcp/127.0.0.1:7450' in another terminal, then "
        "--connect tcp/127.0.0.1:7450 for the replay and the tools that listen to it)"
    )


def nothing_heard_hint(settings: Settings) -> str:
    """What to add when a tool heard nothing: a hub was there (it got past :func:`open_node`), but no live
    run was registered (a run of another user, or of an older version), and a run's own router refuses a
    session without the run's credential, and says nothing of it."""
    if settings.source != "<embedded default>":
        return ""
    return (
        "; beside an 'apprentice run' that this tool did not find by itself (another user's, or one whose "
        "record is elsewhere), whose own router refuses sessions without the run's credential, give --run <out>"
    )


def resolve_key(ns: str, key: str) -> str:
    """``key`` below ``ns`` unless it already starts with it; refused (UsageError) unless zenoh
    takes it as a key expression as it is written (no canonisation: ``a//b``, ``**/**``)."""
    if not key:
        raise UsageError("KEY must not be empty")
    full = key if key == ns or key.startswith(ns + "/") else f"{ns}/{key}"
    try:
        ke = zenoh.KeyExpr(full)
    except Exception as e:
        why = str(e).split(" at /", 1)[0].removeprefix(f"Invalid Key Expr `{full}`: ")
        raise UsageError(f"KEY {key!r}: not a zenoh key expression ({why})") from None
    if str(ke) != full:
        raise UsageError(f"KEY {key!r}: not a canonical key expression (zenoh reads it as {str(ke)!r})")
    return full


def plain(x: Any) -> Any:
    """A decoded message as strict JSON data: bytes as base64 text, NaN and infinities as null."""
    if isinstance(x, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(x)).decode("ascii")
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    return x


def brief(x: Any) -> Any:
    """Like :func:`plain` for a person: bytes as ``<N bytes>`` instead of their base64."""
    if isinstance(x, (bytes, bytearray, memoryview)):
        return f"<{len(x)} bytes>"
    if isinstance(x, dict):
        return {k: brief(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [brief(v) for v in x]
    return plain(x)


def stop_on_signals() -> threading.Event:
    """An event that SIGINT and SIGTERM set, so that a tool ends its output cleanly (exit 0)."""
    stop = threading.Event()

    def on_signal(_signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    return stop


def positive(what: str, *, integer: bool = False) -> Any:
    """argparse type: a number > 0 (an int with ``integer``), refused with a message naming ``what``."""

    def conv(text: str) -> float | int:
        try:
            v: float | int = int(text) if integer else float(text)
        except ValueError:
            kind = "an integer" if integer else "a number"
            raise argparse.ArgumentTypeError(f"{what} must be {kind}, not {text!r}") from None
        if not v > 0 or (isinstance(v, float) and not math.isfinite(v)):
            raise argparse.ArgumentTypeError(f"{what} must be > 0, not {text}")
        return v

    return conv
