"""Trajectories from a recording: the observer's inference run on recorded states.

A recording of ``apprentice run --phase expert`` holds the expert's
``RobotState`` and the ``World`` of every tick. Reading them back in receive
order through the same :class:`~services.nodes.observer.watch.Watcher` the live
observer uses gives the trajectories a camera would have seen, one per
episode, and how each ended as the live observer decides it (finished, idle, or window when
the phase - or the recording - ended first; ``protocols.task.TRAJECTORY_ENDS``). When the
recording has the orchestrator's ``run/phase`` messages, only the episodes of expert phases
are kept.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from protocols import messages as m
from protocols.codec import decode
from protocols.errors import ProtocolError
from protocols.keys import Keys
from protocols.service import UsageError
from protocols.task import Grid, state_index
from services.nodes.observer.watch import IDLE_AFTER, Watcher
from services.nodes.recorder.reader import FileInfo, iter_messages


@dataclass(frozen=True)
class RecordedTrajectories:
    """Per expert episode: (state index, action index) steps and how the trajectory ended; and
    what was read."""

    episodes: dict[int, list[tuple[int, int]]]
    messages_read: int
    malformed: int
    truncated: bool
    ends: dict[int, str] = field(default_factory=dict)
    """Per episode of ``episodes``: how it ended (``protocols.task.TRAJECTORY_ENDS``)."""


def _iter_records(path: Path, topics: set[str]) -> tuple[list[tuple[int, str, bytes]], bool]:
    """(log_time, key, payload) of the wanted keys in receive order; and whether the file was cut short."""
    infos: list[FileInfo] = []
    out = [(msg.log_time, msg.key, msg.data) for msg in iter_messages(path, infos) if msg.key in topics]
    out.sort(key=lambda r: r[0])
    return out, bool(infos) and infos[0].truncated


def _watch(
    watcher: Watcher, records: list[tuple[int, str, bytes]], k_state: str, k_world: str
) -> tuple[set[int], bool, int]:
    """Feed the recorded world, states and phases to ``watcher`` in time order, as the live
    observer gets them; the expert phases' episodes, whether any phase was recorded, and the
    count of payloads that did not decode."""
    expert_episodes: set[int] = set()
    saw_phases = False
    malformed = 0
    for _t, topic, payload in records:
        try:
            if topic == k_world:
                watcher.on_world(decode(payload, m.World, key=topic)[1])
            elif topic == k_state:
                watcher.on_state(decode(payload, m.RobotState, key=topic)[1])
            else:
                ph = decode(payload, m.RunPhase, key=topic)[1]
                saw_phases = True
                if ph.phase == "expert" and ph.status == "started":
                    expert_episodes.add(ph.episode)
                elif ph.phase == "expert" and ph.status == "done":
                    watcher.finish()  # as the live observer does when the phase ends
        except ProtocolError:
            malformed += 1
    return expert_episodes, saw_phases, malformed


def abandoned_episodes(path: Path, k_phase: str) -> set[int]:
    """Episodes of trials that a failure cut short and the run redid (docs/resilience.md): ``run/phase``
    says ``failed`` for each of them, or ``trial failed`` once for the trial (then every episode the
    trial had run is abandoned). Read from ``path`` and the parts a restarted recorder, or a resumed
    run's, wrote beside it (``<stem>.rN<suffix>``, in order), where the mark of a trial whose
    recorder died is."""

    def part(p: Path) -> int:  # N of <stem>.rN<suffix>, -1 if it is not a part
        n = p.name[len(path.stem) + 2 : len(p.name) - len(path.suffix)]
        return int(n) if n.isdigit() else -1

    siblings = [p for p in path.parent.glob(f"{path.stem}.r*{path.suffix}") if part(p) >= 0]
    parts = [path, *sorted(siblings, key=part)]
    trial_episodes: dict[int, set[int]] = {}
    abandoned: set[int] = set()
    for f in parts:
        for msg in iter_messages(f, []):
            if msg.key != k_phase:
                continue
            try:
                ph = decode(msg.data, m.RunPhase, key=msg.key)[1]
            except ProtocolError:
                continue
            if ph.phase == "trial" and ph.status == "failed":
                abandoned |= trial_episodes.pop(ph.trial, set())
            elif ph.status == "failed" and ph.episode > 0:
                abandoned.add(ph.episode)
            elif ph.episode > 0:
                trial_episodes.setdefault(ph.trial, set()).add(ph.episode)
    return abandoned


def trajectories_from_recording(
    path: str | Path,
    *,
    target: str = "expert",
    namespace: str = "apprentice",
    grid: Grid | None = None,
    noise_xy: float = 0.0,
    seed: int = 0,
    idle_after: float = IDLE_AFTER,
    max_sorts: int = 0,
) -> RecordedTrajectories:
    """Infer the target's trajectories from the recorded states, with the observer's
    ``idle_after`` and ``max_sorts``; raises UsageError on a bad file."""
    p = Path(path)
    if not p.exists():
        raise UsageError(f"{p}: recording not found")
    keys = Keys(namespace)
    k_state, k_world, k_phase = keys.robot_state(target), keys.world, keys.run_phase
    records, truncated = _iter_records(p, {k_state, k_world, k_phase})
    try:
        watcher = Watcher(
            target, grid or Grid(), noise_xy=noise_xy, seed=seed, idle_after=idle_after, max_sorts=max_sorts
        )
    except ValueError as e:
        raise UsageError(str(e)) from None
    expert_episodes, saw_phases, malformed = _watch(watcher, records, k_state, k_world)
    expert_episodes -= abandoned_episodes(p, k_phase)
    episodes: dict[int, list[tuple[int, int]]] = {}
    ends: dict[int, str] = {}
    for number, ep in sorted(watcher.episodes.items()):
        watcher.finish(ep)  # the recording ended: an episode still open ends here
        if saw_phases and number not in expert_episodes:
            continue
        if ep.steps:
            episodes[number] = [(state_index(st.state), st.action) for st in ep.steps]
            ends[number] = ep.end
    if not episodes:
        raise UsageError(
            f"{p}: no {target} trajectory in this recording (it needs {k_state} and {k_world}; "
            "record one with 'apprentice run --phase expert')"
        )
    return RecordedTrajectories(episodes, len(records), malformed, truncated, ends)
