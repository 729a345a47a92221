"""The sim's stop rules as a phase uses them: a phase ends at a tick of the simulation.

A phase's ``start`` carries ``until`` (its sim-time limit), ``settle`` and ``idle_end``
(:func:`start_rules`), so that sim_host pauses by itself at the tick a rule fixes - the same
tick for the same seed, whatever the machine's load - instead of whenever the orchestrator's
pause request happens to arrive. The idle end in particular is the sim's (sim_host/idle.py: no
robot moved and no debris changed for ``idle_end`` sim s): the orchestrator no longer ends a
phase on its own reading of the skill reports, it asks the paused sim which rule stopped it
(:func:`sim_end`) once the clock has stood still for a while.
"""

from __future__ import annotations

from protocols import messages as m

SIM_ENDS = {"idle": "idle", "until": "limit", "lock": "hard_lock", "settle": "done"}
"""SimStatus.stopped_by -> how the phase ended (monitor.ENDS)."""


def start_rules(limit_s: float, settle_s: float, idle_end_s: float) -> dict[str, float]:
    """The stop rules of a phase's ``start`` request."""
    return {"until": limit_s, "settle": settle_s, "idle_end": idle_end_s}


def sim_end(st: m.SimStatus) -> str:
    """How the phase ended when the sim paused itself at a stop rule; '' while it runs (or was
    paused by a request)."""
    return "" if st.running else SIM_ENDS.get(st.stopped_by, "")
