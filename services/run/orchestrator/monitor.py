"""What the orchestrator watches during a phase: clock, world, events, skills.

A :class:`PhaseMonitor` subscribes once and keeps per-episode tallies: debris
sorted (correct or not) with the sim time of each, every sort and floor drop
with its colour and the robot that released it, robot-robot contacts, faults
and hard locks, failed skills and replans per robot, the non-noop skills each
robot started and when the last one started or ended (how long the robots
have been idle), the clock's sim time and RTF. The orchestrator resets it when
it starts a phase and reads a :class:`PhaseResult` when the phase ends.

It takes the clock, sim/world and sim/events only from the sim's session and each robot's skill
only from its controller's: the sessions whose NodeInfo answers on their own ``nodes/<name>``
keys (protocols.sources), resolved when a phase begins. Anything else is refused and counted
(``foreign_inputs``) - one forged event would otherwise end a phase or change its results.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import NamedTuple

from protocols import messages as m
from protocols.codec import Header
from protocols.keys import SERVICE_NAMES
from protocols.node import Node
from protocols.sources import Sources

ENDS = ("done", "idle", "hard_lock", "limit")
"""How a phase ended (``PhaseResult.ended``): every debris accounted for with table and hands
clear; no robot started a non-noop skill for the idle time with debris left; a hard lock; the
sim-time (or wall-time) limit."""


class Sort(NamedTuple):
    """One debris that left the task: into a bin or onto the floor."""

    debris: int
    colour: str
    """``red`` / ``green`` (``""`` if the world never named it)."""
    where: str
    """The bin's colour (``red`` / ``green``) or ``floor``."""
    robot: str
    """The robot that released it last (``""`` if none did: it was knocked off the table)."""
    sim_time: float


@dataclass
class PhaseResult:
    """The outcome of one phase (one sim episode)."""

    episode: int
    sorted_correct: int = 0
    sorted_wrong: int = 0
    on_floor: int = 0
    sim_time_s: float = 0.0
    """Sim time the phase took: when its last debris was accounted for (bin or floor) - the same
    for the same seed - or, if it ended otherwise, the clock when it was stopped."""
    clock_s: float = 0.0
    """The newest clock seen (runs on a little after the end: the pause is asynchronous)."""
    last_accounted_s: float = 0.0
    sim_time_at_sort_s: list[float] = field(default_factory=list)
    """Sim time of each correct sort, in order."""
    sorted_order: list[int] = field(default_factory=list)
    """Debris ids in the order they landed in a bin (correct or not)."""
    contacts: int = 0
    faults: int = 0
    hard_lock: bool = False
    failed_skills: dict[str, int] = field(default_factory=dict)
    skills: dict[str, int] = field(default_factory=dict)
    replans: dict[str, int] = field(default_factory=dict)
    rtf: float = 0.0
    wall_s: float = 0.0
    on_table: int = -1
    held: int = 0
    timed_out: bool = False
    succeeded_actions: dict[str, list[str]] = field(default_factory=dict)
    """Per robot, the actions its controller reported succeeded, in order (its skill log)."""
    sorts: list[Sort] = field(default_factory=list)
    """Every sort and floor drop, in order, with the robot that released the debris."""
    actions: dict[str, int] = field(default_factory=dict)
    """Per robot, the non-noop skills it started (failed ones included: each is an MDP action)."""
    running: dict[str, str] = field(default_factory=dict)
    """Per robot, the non-noop skill it is running now."""
    last_active_s: float = 0.0
    """Sim time a robot last started or ended a non-noop skill (0: the episode's start)."""
    ended: str = ""
    """How the phase ended (:data:`ENDS`); set by the orchestrator."""
    stalled: list[str] = field(default_factory=list)
    """``controller_timeout`` events: who missed a lockstep tick (a robot's name, or ``observer``), and
    the detail, as ``"who: detail"`` - a participant that stops answering has failed."""

    @property
    def accounted(self) -> int:
        """Debris that ended in a bin or on the floor."""
        return self.sorted_correct + self.sorted_wrong + self.on_floor

    @property
    def table_clear(self) -> bool:
        """No debris left on the table or in a gripper."""
        return self.on_table == 0 and self.held == 0

    def all_done(self, n_debris: int) -> bool:
        """Every debris in a bin or on the floor, table and hands clear."""
        return self.accounted >= n_debris and self.table_clear

    def idle_for(self, seconds: float, n_debris: int) -> bool:
        """No robot started (or is running) a non-noop skill for ``seconds`` sim s, with debris left."""
        return not self.running and self.clock_s - self.last_active_s >= seconds and not self.all_done(n_debris)


class PhaseMonitor:
    """Subscriptions of the orchestrator, tallied per episode."""

    def __init__(self, node: Node, robots: tuple[str, ...], sources: Sources | None = None) -> None:
        self.node = node
        self.robots = robots
        owners = {"sim": SERVICE_NAMES["sim"], **{r: (r, f"controller_{r}") for r in robots}}
        self.sources = sources or Sources(node, owners)
        """Whose messages count (module docstring); refused ones are :meth:`foreign_inputs`."""
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._episode = -1
        self._result = PhaseResult(-1)
        self._wall0 = time.monotonic()
        self._t_first: float | None = None
        self._colours: dict[int, str] = {}
        self._released_by: dict[int, str] = {}
        k = node.keys
        node.subscribe(k.clock, m.Clock, self._on_clock)
        node.subscribe(k.world, m.World, self._on_world)
        node.subscribe(k.events, m.Events, self._on_events)
        for r in robots:
            node.subscribe(k.robot_skill(r), m.Skill, self._on_skill)

    def begin(self, episode: int) -> None:
        """Start tallying ``episode`` (messages of other episodes are ignored); who the sim and the
        controllers are is asked anew (SourceConflict when two sessions claim one)."""
        self.sources.resolve()
        with self._lock:
            self._episode = episode
            self._result = PhaseResult(episode)
            self._wall0 = time.monotonic()
            self._t_first = None
            self._colours = {}
            self._released_by = {}

    def foreign_inputs(self) -> dict[str, int]:
        """Messages refused per key: not from the sim's or the robot's controller's session."""
        return self.sources.summary()

    def snapshot(self) -> PhaseResult:
        with self._lock:
            r = self._result
            r.wall_s = time.monotonic() - self._wall0
            return r

    def wait(self, predicate: object, timeout: float) -> bool:
        """Wait until ``predicate(result)`` holds (re-checked on every message) or ``timeout`` wall s."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while True:
                if predicate(self._result):  # type: ignore[operator]
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(min(left, 0.5))

    # ------------------------------------------------------------ callbacks

    def _on_clock(self, k: str, h: Header, c: m.Clock) -> None:
        if not self.sources.accept("sim", k, h.src, h.seq):
            return
        with self._changed:
            if c.episode != self._episode:
                return
            r = self._result
            r.clock_s = c.sim_time
            if self._t_first is None:
                self._t_first = time.monotonic()
            elif c.sim_time > 0:
                wall = time.monotonic() - self._t_first
                r.rtf = c.sim_time / wall if wall > 0 else 0.0
            self._changed.notify_all()

    def _on_world(self, k: str, h: Header, w: m.World) -> None:
        if not self.sources.accept("sim", k, h.src, h.seq):
            return
        with self._changed:
            if w.episode != self._episode:
                return
            r = self._result
            r.on_table = sum(1 for d in w.debris if d.where == "table")
            r.held = sum(1 for d in w.debris if d.where == "held")
            for d in w.debris:
                self._colours[d.id] = d.colour
            self._changed.notify_all()

    def _on_events(self, k: str, h: Header, ev: m.Events) -> None:
        if self.sources.accept("sim", k, h.src, h.seq):
            self._tally_events(ev)

    def _tally_events(self, ev: m.Events) -> None:
        with self._changed:
            if ev.episode != self._episode:
                return
            r = self._result
            r.stalled += [_stall(e) for e in ev.events if e.kind == "controller_timeout"]
            for e in ev.events:
                if e.kind in ("sorted", "floor"):
                    r.last_accounted_s = ev.sim_time
                    r.sorts.append(self._sort(e, ev.sim_time))
                if e.kind == "release" or (e.kind == "fault" and e.detail == "dropped"):
                    if e.robots and e.debris >= 0:
                        self._released_by[e.debris] = e.robots[0]
                if e.kind == "sorted":
                    r.sorted_order.append(e.debris)
                    if e.correct:
                        r.sorted_correct += 1
                        r.sim_time_at_sort_s.append(ev.sim_time)
                    else:
                        r.sorted_wrong += 1
                elif e.kind == "floor":
                    r.on_floor += 1
                elif e.kind == "contact":
                    r.contacts += 1
                elif e.kind == "fault":
                    r.faults += 1
                elif e.kind == "trial_end":
                    r.hard_lock = True
            self._changed.notify_all()

    def _sort(self, e: m.Event, sim_time: float) -> Sort:
        colour = self._colours.get(e.debris, "")
        if not colour and e.kind == "sorted" and e.bin:  # the bin and whether it was right name it too
            colour = e.bin if e.correct else ("green" if e.bin == "red" else "red")
        where = e.bin if e.kind == "sorted" else "floor"
        return Sort(e.debris, colour, where, self._released_by.get(e.debris, ""), sim_time)

    def _on_skill(self, k: str, h: Header, s: m.Skill) -> None:
        if (
            s.name not in self.robots
            or k != self.node.keys.robot_skill(s.name)
            or not self.sources.accept(s.name, k, h.src, h.seq)
        ):
            return
        with self._changed:
            if s.episode != self._episode:
                return
            r = self._result
            if s.action and s.action != "noop":
                if s.status == "started":
                    r.actions[s.name] = r.actions.get(s.name, 0) + 1
                    r.running[s.name] = s.action
                    r.last_active_s = max(r.last_active_s, s.sim_time)
                elif s.status in ("succeeded", "failed"):
                    r.running.pop(s.name, None)
                    r.last_active_s = max(r.last_active_s, s.sim_time)
            if s.status in ("succeeded", "failed"):
                r.skills[s.name] = r.skills.get(s.name, 0) + 1
                r.replans[s.name] = r.replans.get(s.name, 0) + s.replans
            if s.status == "succeeded":
                r.succeeded_actions.setdefault(s.name, []).append(s.action)
            if s.status == "failed":
                r.failed_skills[s.name] = r.failed_skills.get(s.name, 0) + 1
            self._changed.notify_all()


def _stall(e: m.Event) -> str:
    """A ``controller_timeout`` event as ``"who: detail"``: the robot, or ``observer`` (its detail
    starts ``observer:<target>:``)."""
    who = e.robots[0] if e.robots else e.detail.split(":", 1)[0]
    return f"{who}: {e.detail}"
