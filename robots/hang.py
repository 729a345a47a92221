"""A fault hook: a controller that stops answering the lockstep while it stays alive (issue 25).

A controller started with ``APPRENTICE_FAULT_HANG=1`` in its environment hangs when it receives
SIGUSR1: the next tick its brain is asked for never gets an answer. The brain's call blocks for
good, as on a deadlock (or an endless loop) in it, and holds the controller's answering lock, so no
later tick is answered either. The process keeps running (its state is ``S``, not the ``T`` of
SIGSTOP), and its zenoh session keeps its lease and its liveliness token: only the lockstep tells,
by the ticks it misses (sim_host's ``controller_timeout``, which the run turns into a failure of
the service: services/run/orchestrator/survive.py, ``Guard``).

Without the variable nothing is installed, and SIGUSR1 keeps its default action (it ends the
process). ``apprentice bench chaos`` uses it for its ``hang`` failures (docs/resilience.md).
"""

from __future__ import annotations

import logging
import os
import signal
import threading
from typing import Any

ENV = "APPRENTICE_FAULT_HANG"
SIGNAL = signal.SIGUSR1


def enabled() -> bool:
    return os.environ.get(ENV, "") not in ("", "0")


def install(brain: Any, log: logging.Logger) -> bool:
    """With :data:`ENV` set, arm ``brain`` (a robots.brain.Brain) to hang at its next tick after
    SIGUSR1; call from the main thread. Returns whether it did."""
    if not enabled() or threading.current_thread() is not threading.main_thread():
        return False
    armed = threading.Event()
    tick = brain.tick

    def on_signal(_signum: int, _frame: object) -> None:
        armed.set()

    def hung_tick(*args: Any, **kwargs: Any) -> Any:
        if armed.is_set():
            log.warning("fault %s: the brain hangs from this tick on (alive, answering nothing)", ENV)
            threading.Event().wait()  # never set: the deadlock
        return tick(*args, **kwargs)

    signal.signal(SIGNAL, on_signal)
    brain.tick = hung_tick
    log.info("fault hook %s: %s makes this controller hang", ENV, SIGNAL.name)
    return True
