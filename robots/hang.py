"""A fault hook: a controller that stops answering the lockstep while it stays alive (issue 25).

A controller started with ``APPRENTICE_FAULT_HANG=1`` in its environment hangs when it receives
SIGUSR1: the next tick its brain is asked for never gets an answer. The brain's call blocks for
good, as on a deadlock (or an endless loop) in it, and holds the controller's answering lock, so no
later tick is answered either. The process keeps running (its state is ``S``, not the ``T`` of
SIGSTOP), and its zenoh session keeps its lease and its liveliness token: only the lockstep tells,
by the ticks it misses (sim_host's ``controller_timeout``, which the run turns into a failure of
the service: services/run/orchestrator/survive.py, ``Guard``).

With ``APPRENTICE_FAULT_HANG=E@T`` it hangs instead at the first tick ``>= T`` of episode ``E``
(a test that must hang at a given moment, e.g. in a phase's last ticks; a restarted controller does
not hang again, as a redo is another episode).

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


def _at() -> tuple[int, int] | None:
    """(episode, tick) of ``E@T``; None for the signal form."""
    episode, sep, tick = os.environ.get(ENV, "").partition("@")
    if not sep:
        return None
    try:
        return int(episode), int(tick)
    except ValueError:
        return None


def install(brain: Any, log: logging.Logger) -> bool:
    """With :data:`ENV` set, arm ``brain`` (a robots.brain.Brain) to hang at its next tick after
    SIGUSR1; call from the main thread. Returns whether it did."""
    if not enabled() or threading.current_thread() is not threading.main_thread():
        return False
    armed = threading.Event()
    tick = brain.tick
    at = _at()

    def on_signal(_signum: int, _frame: object) -> None:
        armed.set()

    def hung_tick(*args: Any, **kwargs: Any) -> Any:
        state = args[0] if args else None
        if at is not None and state is not None and state.episode == at[0] and state.tick >= at[1]:
            armed.set()
        if armed.is_set():
            log.warning("fault %s: the brain hangs from this tick on (alive, answering nothing)", ENV)
            threading.Event().wait()  # never set: the deadlock
        return tick(*args, **kwargs)

    if at is None:
        signal.signal(SIGNAL, on_signal)
    brain.tick = hung_tick
    when = f"episode {at[0]}, tick {at[1]}" if at else SIGNAL.name
    log.info("fault hook %s: this controller hangs at %s", ENV, when)
    return True
