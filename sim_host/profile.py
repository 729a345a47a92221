"""Where a lockstep tick's wall time goes, counted by sim_host per episode (``SimStatus.profile``).

Per tick the loop adds the wall time of its parts:

* ``publish``: the RobotStates, World, Events and the Clock put (encoding and the queueing of
  each message for Zenoh's transmit thread);
* ``wait``: from the Clock's put to the last answer the tick waits for (the round trip of the
  two Zenoh hops plus what the slowest participant computes);
* ``apply``: the answers' commands on the robots;
* ``physics``: ``SimWorld.step`` (the substeps, contacts, grasps and debris bookkeeping).

the loop thread's CPU time in ``publish`` and ``physics`` (``publish_cpu``, ``physics_cpu``: on a
loaded machine the wall time of a part exceeds its CPU time by the time the thread waited for a
core), and, per participant (a robot's name, ``observer:<target>``), the wall time from the Clock's
put to the moment its answer reached the sim (``wait:<who>``, averaged over the ticks it
answered). :meth:`TickProfile.ms` gives each as ms per tick; ``ticks`` is the count. The
counters restart at every reset, so that the status a phase's pause returns holds that phase's
figures alone. At every reset (and at exit) sim_host logs the ending episode's as one line,
``profile of episode N (active A,B): {json}`` (:meth:`TickProfile.log_line`), which
``apprentice bench sim --profile`` reads back from the run's ``logs/sim.log``
(:func:`protocols.profile.read_log`).
"""

from __future__ import annotations

import threading

from protocols.profile import CPU_PARTS, PARTS, log_line


class TickProfile:
    """Counters of one episode (module docstring). ``answer`` may be called from any thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.ticks = 0
        self.seconds = dict.fromkeys(PARTS, 0.0)
        self.cpu_s = dict.fromkeys(CPU_PARTS, 0.0)
        self._answer_s: dict[str, float] = {}
        self._answers: dict[str, int] = {}

    def reset(self) -> None:
        with self._lock:
            self.ticks = 0
            self.seconds = dict.fromkeys(PARTS, 0.0)
            self.cpu_s = dict.fromkeys(CPU_PARTS, 0.0)
            self._answer_s = {}
            self._answers = {}

    def tick(self, publish: float, wait: float, apply: float, physics: float) -> None:
        """Add one stepped tick's wall seconds by part."""
        with self._lock:
            s = self.seconds
            s["publish"] += publish
            s["wait"] += wait
            s["apply"] += apply
            s["physics"] += physics
            self.ticks += 1

    def cpu(self, publish: float, physics: float) -> None:
        """Add the loop thread's CPU seconds in the tick's publish and physics."""
        with self._lock:
            self.cpu_s["publish_cpu"] += publish
            self.cpu_s["physics_cpu"] += physics

    def answer(self, who: str, seconds: float) -> None:
        """``who``'s answer reached the sim ``seconds`` after the tick's Clock was put."""
        with self._lock:
            self._answer_s[who] = self._answer_s.get(who, 0.0) + max(0.0, seconds)
            self._answers[who] = self._answers.get(who, 0) + 1

    def ms(self) -> dict[str, float]:
        """Wall ms per tick by part, ``wait:<who>`` per participant, and ``ticks``."""
        with self._lock:
            n = max(1, self.ticks)
            out = {k: 1000.0 * v / n for k, v in (*self.seconds.items(), *self.cpu_s.items())}
            for who, s in sorted(self._answer_s.items()):
                out[f"wait:{who}"] = 1000.0 * s / max(1, self._answers[who])
            out["ticks"] = float(self.ticks)
            return out

    def log_line(self, episode: int, active: list[str]) -> str:
        """The line sim_host logs for the ending episode (:func:`protocols.profile.log_line`)."""
        return log_line(episode, active, self.ms())
