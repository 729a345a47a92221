"""``apprentice view``: a run, live, in Foxglove (``python -m services.tools.foxglove`` in a manifest).

Subscribes to every key of the namespace - as the recorder does, and with the ``viewer`` role
of the key table, which may subscribe and nothing else - and serves what
``apprentice export foxglove`` writes to a file over the Foxglove WebSocket protocol
(foxglove-sdk's server, ``ws://HOST:PORT``, subprotocol ``foxglove.websocket.v1``): every key as
a ``json`` channel, ``/scene`` (the top view), ``/tf``, ``/inference`` and, with ``--logs``, the
services' log lines on ``/log``. Open Foxglove, "Open connection", Foxglove WebSocket,
``ws://localhost:8765``.

It never publishes on the run's keys and takes no part in lockstep, so the run does not wait
for it; it costs the run CPU only. To keep that small a key's JSON is made only while a client
subscribes to its channel, a payload the top view does not need is not decoded then, and the
scene goes out at most ``--rate`` times a second of wall time (a lockstep run ticks far faster).
"""

from __future__ import annotations

import argparse
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any

from protocols.node import Node
from protocols.service import EXIT_OK, UsageError, run_parsed
from protocols.session import add_arguments as add_session_arguments

NAME = "viewer"
DEFAULT_PORT = 8765
DEFAULT_RATE = 20.0


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, not {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, not {text}")
    return v


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, not {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"must be in 0..65535 (0: any free port), not {text}")
    return v


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--port",
        type=_port,
        default=DEFAULT_PORT,
        help=f"TCP port of the Foxglove WebSocket server (default {DEFAULT_PORT}; 0: any free port, printed)",
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to listen on (default 127.0.0.1: this machine only; 0.0.0.0 for every interface)",
    )
    p.add_argument(
        "--rate",
        type=_positive,
        default=DEFAULT_RATE,
        metavar="HZ",
        help=f"send the top view at most this often per wall second (default {DEFAULT_RATE:g}); "
        "the JSON channels carry every message",
    )
    p.add_argument(
        "--logs",
        metavar="DIR",
        default=None,
        help="also follow the *.log files of this folder (a run's logs/) on /log (default: none)",
    )
    add_session_arguments(p, tool=True, role="viewer")  # beside a default run: its viewer credential
    p.add_argument("--name", help=f"service name (liveliness token, log prefix; default {NAME})")
    p.add_argument("--log-level", default=None, help="DEBUG, INFO, WARNING (default $APPRENTICE_LOG or INFO)")


def build_parser(prog: str = "python -m services.tools.foxglove") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="serve a run live over the Foxglove WebSocket protocol")
    add_arguments(p)
    return p


class _LogFollower(threading.Thread):
    """Sends the lines services append to ``folder/*.log`` to the bridge, from the end they had
    when it started (a viewer that joins late shows what happens from then on)."""

    def __init__(self, folder: Path, emit: Any, stop: threading.Event) -> None:
        super().__init__(name="viewer-logs", daemon=True)
        self.folder, self.emit, self.stop = folder, emit, stop
        self.offsets: dict[Path, int] = {p: p.stat().st_size for p in folder.glob("*.log")}

    def run(self) -> None:
        from .logs import LINE

        while not self.stop.wait(0.5):
            for p in sorted(self.folder.glob("*.log")):
                try:
                    with open(p, "rb") as f:
                        f.seek(self.offsets.get(p, 0))
                        data = f.read()
                except OSError:
                    continue
                end = data.rfind(b"\n") + 1  # whole lines only; the rest next time
                self.offsets[p] = self.offsets.get(p, 0) + end
                for raw in data[:end].decode("utf-8", "replace").splitlines():
                    if raw.strip():
                        m = LINE.match(raw)
                        level, name, text = (m[6], m[4], m[7]) if m else ("INFO", p.stem, raw)
                        self.emit(time.time_ns(), level, name, text)


def main(args: argparse.Namespace, node: Node, stop: threading.Event) -> int:
    import foxglove

    from .sdk import Bridge

    if node.settings.joined:  # a live run found by itself (protocols.session.tool_settings)
        print(f"apprentice view: {node.settings.joined}", file=sys.stderr, flush=True)
    folder = Path(args.logs) if args.logs else None
    if folder is not None and not folder.is_dir():
        raise UsageError(f"--logs {args.logs}: not a folder")
    ctx = foxglove.Context()
    try:
        server = foxglove.start_server(name=f"apprentice {node.keys.ns}", host=args.host, port=args.port, context=ctx)
    except Exception as e:  # the SDK raises its own error type for a port in use
        raise UsageError(f"--port {args.port}: cannot listen on {args.host}:{args.port} ({e})") from None
    bridge = Bridge(ctx, scene_every_s=1.0 / args.rate, want_json=lambda ch: ch.has_sinks(), lazy=True)
    inbox: queue.SimpleQueue[tuple[str, bytes, int] | None] = queue.SimpleQueue()
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:  # zenoh's thread: hand over, never block it
        inbox.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    def work() -> None:
        while (item := inbox.get()) is not None:
            with lock:
                bridge.payload(*item)

    def log_line(stamp_ns: int, level: str, name: str, text: str) -> None:
        with lock:
            bridge.log_line(stamp_ns, level, name, text)

    worker = threading.Thread(target=work, name="viewer-bridge", daemon=True)
    worker.start()
    if folder is not None:
        _LogFollower(folder, log_line, stop).start()
    node.subscribe_raw(node.keys.all, on_sample)
    node.ready()
    node.log.info(
        "serving %s live on ws://%s:%d (Foxglove WebSocket); scene at most %g Hz",
        node.keys.all,
        args.host,
        server.port,
        args.rate,
    )
    print(f"viewer: ws://{args.host}:{server.port}", flush=True)
    stop.wait()
    inbox.put(None)
    worker.join(timeout=5.0)
    server.stop()
    c = bridge.counts
    node.log.info(
        "stopped: %d messages, %d scenes, %d undecodable payloads", c.messages, c.scenes, sum(c.refused.values())
    )
    return EXIT_OK


def run(args: argparse.Namespace) -> int:
    """``apprentice view``."""
    return run_parsed(args.name or NAME, "apprentice view", main, args)
