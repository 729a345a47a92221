"""A toy publisher service for tests and benchmarks.

``python -m services.nodes.toy --name toyA --rate HZ --count N`` publishes N
``protocols.messages.Telemetry`` messages (tick 0 .. N-1) at HZ on
``keys.toy(name)`` through a normal stamped publisher, then keeps running
until SIGINT/SIGTERM (``--exit``: ends with code 0 instead). It declares its
liveliness token (``node.ready()``) once its publisher is declared.

Options: ``--rate 0`` publishes as fast as possible; ``--count 0`` never stops
publishing; ``--size BYTES`` pads the label so that each payload is about that
many bytes; ``--wait-match S`` waits up to S seconds for a matching subscriber
before the first message and then ``--settle S`` (default 0.5) more while
the peer mesh forms (a peer that has just joined can lose the first
messages of a burst to route changes otherwise), so that a finite burst is
not published into the void; ``--drop`` publishes with congestion control DROP (a slow subscriber
loses messages instead of slowing the publisher); ``--echo EXPR`` subscribes
(validated, Telemetry only) to EXPR instead and republishes every good message
it receives on its own key with label ``echo`` - the bad-input tests use this
to see that malformed payloads are dropped and the process keeps serving.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import msgspec

from protocols.codec import Header, encode
from protocols.messages import Telemetry
from protocols.node import Node, Pub
from protocols.service import EXIT_OK, run_service, service_parser

LABEL_MAX = 64


def _nonneg(kind: type, what: str) -> Callable[[str], Any]:
    def conv(text: str) -> Any:
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be a number, not {text!r}") from None
        if v < 0:
            raise argparse.ArgumentTypeError(f"{what} must be >= 0, not {text}")
        return v

    return conv


def build_parser() -> argparse.ArgumentParser:
    p = service_parser("python -m services.nodes.toy", "publish Telemetry on <ns>/toy/<name> (tests, benchmarks)")
    p.add_argument("--rate", type=_nonneg(float, "--rate"), default=10.0, metavar="HZ", help="0: flat out")
    p.add_argument("--count", type=_nonneg(int, "--count"), default=100, metavar="N", help="0: forever")
    p.add_argument("--size", type=_nonneg(int, "--size"), default=0, metavar="BYTES", help="pad payloads")
    p.add_argument("--wait-match", type=_nonneg(float, "--wait-match"), default=3.0, metavar="S")
    p.add_argument(
        "--settle",
        type=_nonneg(float, "--settle"),
        default=0.5,
        metavar="S",
        help="pause after the match, while the peer mesh forms (default 0.5)",
    )
    p.add_argument("--drop", action="store_true", help="congestion control DROP instead of BLOCK")
    p.add_argument("--exit", action="store_true", help="exit 0 once COUNT messages are out")
    p.add_argument("--echo", metavar="EXPR", help="republish good Telemetry received on EXPR instead")
    return p


def sample(i: int, label: str) -> Telemetry:
    """Message number ``i``: deterministic values, a slow circle."""
    a = i * 0.01
    return Telemetry(
        tick=i,
        t=i * 0.001,
        x=math.cos(a),
        y=math.sin(a),
        z=0.5,
        qx=0.0,
        qy=0.0,
        qz=math.sin(a / 2),
        qw=math.cos(a / 2),
        label=label,
    )


def label_for(size: int, src: str, name: str) -> str:
    """A label that makes an encoded message about ``size`` bytes (clamped to 0..64 chars)."""
    if size <= 0:
        return name[:LABEL_MAX]
    base = len(encode(sample(1000, ""), seq=1000, stamp_ns=time.time_ns(), src=src))
    n = max(0, min(LABEL_MAX, size - base))
    return (name * (n // max(1, len(name)) + 1))[:n]


def main(args: argparse.Namespace, node: Node, stop: threading.Event) -> int:
    pub = node.publisher(node.keys.toy(node.name), reliable=not args.drop)
    if args.echo:
        return _echo(args, node, stop, pub)
    node.ready()
    deadline = time.monotonic() + args.wait_match
    while not pub.matching and time.monotonic() < deadline and not stop.is_set():
        time.sleep(0.01)
    stop.wait(args.settle)
    label = label_for(args.size, node.src, node.name)
    t0 = time.monotonic()
    sent = _publish(pub, label, args.rate, args.count, stop)
    took = time.monotonic() - t0
    node.log.info("published %d message(s) on %s in %.3f s (%.0f/s)", sent, pub.key, took, sent / took if took else 0.0)
    if args.exit:
        stop.wait(0.3)  # let the last batch leave before the session closes
        return EXIT_OK
    stop.wait()
    return EXIT_OK


def _publish(pub: Pub, label: str, rate: float, count: int, stop: threading.Event) -> int:
    """Publish at ``rate`` (paced against the start time, so no drift); returns the count sent."""
    put = pub.put
    i = 0
    start = time.monotonic()
    while (count == 0 or i < count) and not stop.is_set():
        if rate > 0:
            due = int((time.monotonic() - start) * rate) + 1
            if count:
                due = min(due, count)
            if i >= due:
                wait = i / rate - (time.monotonic() - start)
                if wait > 0.002:
                    stop.wait(min(wait, 0.05))
                elif wait > 0:
                    time.sleep(wait)
                continue
            while i < due:
                put(sample(i, label))
                i += 1
        else:
            put(sample(i, label))
            i += 1
    return i


def _echo(args: argparse.Namespace, node: Node, stop: threading.Event, pub: Pub) -> int:
    echoed = 0

    def on_msg(_key: str, _h: Header, msg: Telemetry) -> None:
        nonlocal echoed
        pub.put(msgspec.structs.replace(msg, label="echo"))
        echoed += 1

    node.subscribe(args.echo, Telemetry, on_msg)
    node.ready()
    stop.wait()
    node.log.info("echoed %d message(s), dropped %d malformed", echoed, node.bad.total)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(run_service("toy", build_parser(), main))
