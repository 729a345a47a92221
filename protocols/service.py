"""The shape of every process's ``main``: argparse, logging, signals, exit codes.

::

    def main(args: argparse.Namespace, node: Node, stop: threading.Event) -> int:
        ...  # wire things up, node.ready(), then stop.wait()

    if __name__ == "__main__":
        sys.exit(run_service("recorder", build_parser(), main))

Exit codes: 0 done, 1 failed at run time, 2 bad input (arguments, config,
files). SIGINT and SIGTERM set ``stop``; the process then ends cleanly.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence

from .errors import EXIT_FAILED, EXIT_OK, EXIT_USAGE, ApprenticeError, UsageError, exit_status
from .node import Node
from .session import ConfigError, add_arguments, settings_from_args

__all__ = [  # the exit codes and UsageError live in protocols.errors; services take them from here too
    "EXIT_FAILED",
    "EXIT_OK",
    "EXIT_USAGE",
    "StopEvent",
    "UsageError",
    "run_parsed",
    "run_service",
    "service_parser",
    "setup_logging",
]


class StopEvent(threading.Event):
    """The ``stop`` event handed to ``main``: ``wait()`` wakes at least every quarter second.

    A signal may be delivered to one of zenoh's threads instead of the main
    thread; Python then runs its handler only when the main thread next runs
    bytecode, so a main thread parked in a plain ``Event.wait()`` could miss
    SIGINT until some other signal arrived.
    """

    def wait(self, timeout: float | None = None) -> bool:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = 0.25 if deadline is None else min(0.25, deadline - time.monotonic())
            if left <= 0:
                return self.is_set()
            if super().wait(left):
                return True


def setup_logging(name: str, level: str | None = None) -> logging.Logger:
    lvl = (level or os.environ.get("APPRENTICE_LOG", "INFO")).upper()
    logging.basicConfig(
        level=getattr(logging, lvl, logging.INFO),
        format=f"%(asctime)s {name}[%(process)d] %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
    )
    return logging.getLogger(f"apprentice.{name}")


def service_parser(prog: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description)
    add_arguments(p)
    p.add_argument("--name", help="service name (liveliness token, log prefix)")
    p.add_argument("--log-level", default=None, help="DEBUG, INFO, WARNING (default $APPRENTICE_LOG or INFO)")
    return p


ENV_ORCHESTRATOR = "APPRENTICE_ORCHESTRATOR"
"""The header src of the run's orchestrator session, set by apprentice run for the services that
take requests or phases from it only (sim_host, the observer): in the environment, not on a command
line anyone can read."""


def run_service(
    default_name: str,
    parser: argparse.ArgumentParser,
    main: Callable[[argparse.Namespace, Node, threading.Event], int],
    argv: Sequence[str] | None = None,
) -> int:
    """Parse, open the node, run ``main`` until it returns or a signal arrives."""
    args = parser.parse_args(argv)  # exits 2 with argparse's one-line message
    return run_parsed(default_name, parser.prog, main, args)


def run_parsed(
    default_name: str,
    prog: str,
    main: Callable[[argparse.Namespace, Node, threading.Event], int],
    args: argparse.Namespace,
) -> int:
    """:func:`run_service` after parsing: for a service that is also an ``apprentice`` subcommand."""
    name = getattr(args, "name", None) or default_name
    log = setup_logging(name, getattr(args, "log_level", None))
    try:
        settings = settings_from_args(args)
    except ConfigError as e:
        return exit_status(prog, e)
    stop = StopEvent()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        node = Node(name, settings, logger=log)
    except Exception as e:
        print(f"{prog}: error: cannot open zenoh session ({e})", file=sys.stderr)
        return EXIT_FAILED
    try:
        return main(args, node, stop)
    except ApprenticeError as e:
        return exit_status(prog, e)
    except KeyboardInterrupt:
        return EXIT_OK
    except Exception:
        log.exception("%s failed", name)
        return EXIT_FAILED
    finally:
        if node.bad.total:
            log.warning("dropped %d malformed payload(s): %s", node.bad.total, node.bad.summary())
        node.close()
