"""``apprentice bench sim --profile``: where a lockstep tick's wall time goes, by part and by phase.

Two sources, both of the very run the bench measures:

* **the sim's counters** (sim_host/profile.py): sim_host times each tick's parts - ``publish``
  (the RobotStates, World, Events and Clock put), ``wait`` (Clock put to the last answer),
  ``apply`` (the commands onto the robots), ``physics`` (``SimWorld.step``) - and, per participant,
  the wall time from the Clock's put to its answer; it logs them per episode in ``logs/sim.log``.
  :func:`tick_profile` averages them, weighted by ticks, over the episodes of a phase (the
  expert alone: only the expert active; the team: the learner active too). Every part is
  measured in the same ticks, interleaved, so that a share such as ``physics_share_of_tick`` is
  about as steady under a loaded machine as the load itself allows;
* **the processes' CPU** (:class:`CpuSampler`): every service's user + system CPU time, read
  from ``/proc/<pid>/stat`` of the pids the launcher lists in ``logs/pids.json`` while the run
  goes on (the last reading before a process ends: up to one polling period short), divided by
  the run's ticks - among them the recorder's, which is in no tick's wait but shares the
  machine's two cores with those that are.
"""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path
from typing import Any

from protocols.profile import CPU_PARTS, PARTS, read_log

EXPERT = "expert"
LEARNER = "learner"


def tick_profile(sim_log: Path, *, team: bool) -> dict[str, Any]:
    """ms per tick by part over the expert-alone (``team`` False) or the team episodes of a sim log.

    Returns ``{}`` when the log holds no profile of such an episode.
    """
    rows = [(ep, act, ms) for ep, act, ms in read_log(sim_log) if (LEARNER in act) == team and EXPERT in act]
    ticks = sum(ms.get("ticks", 0.0) for _, _, ms in rows)
    if ticks <= 0:
        return {}
    out: dict[str, Any] = {"ticks": int(ticks), "episodes": len(rows)}
    for part in (*PARTS, *CPU_PARTS):
        out[part] = sum(ms.get(part, 0.0) * ms.get("ticks", 0.0) for _, _, ms in rows) / ticks
    waits: dict[str, float] = {}
    for _, _, ms in rows:
        for k, v in ms.items():
            if k.startswith("wait:"):
                waits[k[len("wait:") :]] = waits.get(k[len("wait:") :], 0.0) + v * ms.get("ticks", 0.0)
    out["wait_by_participant"] = {who: v / ticks for who, v in sorted(waits.items())}
    total = sum(out[p] for p in PARTS)
    out["total"] = total
    out["physics_share_of_tick"] = out["physics"] / total if total > 0 else 0.0
    return out


def figures(profile: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """The bench's keys of one phase's profile (``tick_ms_physics``, ``tick_ms_wait``, ...)."""
    if not profile:
        return {}
    out: dict[str, Any] = {f"{prefix}tick_ms_{p}": profile[p] for p in (*PARTS, *CPU_PARTS)}
    out[f"{prefix}tick_ms_total"] = profile["total"]
    out[f"{prefix}tick_ms_wait_by_participant"] = profile["wait_by_participant"]
    out[f"{prefix}physics_share_of_tick"] = profile["physics_share_of_tick"]
    out[f"{prefix}profile_ticks"] = profile["ticks"]
    return out


def _cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a live process (None when it is gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) "
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class CpuSampler:
    """Polls the CPU time of every service the launcher of ``log_dir`` lists (module docstring)."""

    def __init__(self, log_dir: Path, period: float = 0.5) -> None:
        self.log_dir = log_dir
        self.period = period
        self._seen: dict[tuple[str, int], float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="cpu-sampler", daemon=True)

    def __enter__(self) -> CpuSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self.sample()

    def sample(self) -> None:
        try:
            services = json.loads((self.log_dir / "pids.json").read_text()).get("services", {})
        except (OSError, ValueError):
            return  # not written yet, or being rewritten
        for name, st in services.items():
            for pid in st.get("pids") or []:
                cpu = _cpu_s(int(pid))
                if cpu is not None:
                    self._seen[(name, int(pid))] = max(cpu, self._seen.get((name, int(pid)), 0.0))

    def cpu_s(self) -> dict[str, float]:
        """CPU seconds per service (its processes summed)."""
        out: dict[str, float] = {}
        for (name, _pid), s in sorted(self._seen.items()):
            out[name] = out.get(name, 0.0) + s
        return out


def cpu_figures(cpu_s: dict[str, float], ticks: int, prefix: str = "") -> dict[str, Any]:
    """CPU ms per tick by service, and the recorder's share of the stack's CPU."""
    if ticks <= 0 or not cpu_s:
        return {}
    per = {k: 1000.0 * v / ticks for k, v in cpu_s.items()}
    total = sum(per.values())
    return {
        f"{prefix}cpu_ms_per_tick": per,
        f"{prefix}recorder_cpu_ms_per_tick": per.get("recorder", 0.0),
        f"{prefix}recorder_cpu_share": per.get("recorder", 0.0) / total if total > 0 else 0.0,
    }
