"""What a camera pointed at one robot makes of it (pure; no I/O).

:class:`Watcher` takes decoded ``World`` and ``RobotState`` messages - live
from the observer process or read back from a recording - discretises every
observation of the target (with optional observation noise) and keeps one
:class:`~services.observer.infer.ActionInferrer` per episode.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protocols import messages as m
from protocols.task import H_NONE, IS_EMPTY, NOOP, Discretiser, Grid, State, TaskParams

from .infer import ActionInferrer, Step

MOVING_V = 0.02  # m/s
MOVING_W = 0.05  # rad/s
MOVING_JOINT = 0.005  # rad per observation


@dataclass
class Episode:
    """What the watcher knows of one episode."""

    number: int
    inferrer: ActionInferrer
    complete: bool = False
    last_joints: tuple[float, ...] = ()

    @property
    def steps(self) -> list[Step]:
        return self.inferrer.steps


@dataclass(frozen=True)
class Observation:
    """The outcome of one state message: the live state and any steps that became final."""

    episode: Episode
    state: State | None
    changed: bool
    new_steps: list[Step]
    became_complete: bool


@dataclass
class Watcher:
    """Discretise and infer; ``complete`` once the target is done (table and hand empty, still)."""

    target: str
    grid: Grid = field(default_factory=Grid)
    params: TaskParams = field(default_factory=TaskParams)
    noise_xy: float = 0.0
    noise_joint: float = 0.0
    seed: int = 0
    debounce: int = 3
    noop_after: float = 4.0
    colours: dict[int, str] = field(default_factory=dict)
    on_table: int = -1
    world_episode: int = -1
    episodes: dict[int, Episode] = field(default_factory=dict)
    current: Episode | None = None

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.disc = Discretiser(self.grid)

    def on_world(self, w: m.World) -> None:
        for d in w.debris:
            self.colours[d.id] = d.colour
        self.on_table = sum(1 for d in w.debris if d.where == "table")
        self.world_episode = w.episode

    def finish(self) -> Episode | None:
        """Mark the current episode complete (the orchestrator says the phase ended)."""
        ep = self.current
        if ep is not None and not ep.complete:
            ep.inferrer.flush()
            ep.complete = True
        return ep

    def on_state(self, s: m.RobotState) -> Observation | None:
        """Feed one state of the target; None until a world of its episode was seen."""
        if s.name != self.target or self.on_table < 0 or self.world_episode != s.episode:
            return None
        ep = self.episodes.get(s.episode)
        if ep is None:
            ep = Episode(s.episode, ActionInferrer(self.params, self.debounce, self.noop_after))
            self.episodes[s.episode] = ep
        self.current = ep
        x, y, joints = s.x, s.y, s.joints
        if self.noise_xy > 0:
            x += float(self.rng.normal(0.0, self.noise_xy))
            y += float(self.rng.normal(0.0, self.noise_xy))
        if self.noise_joint > 0:
            joints = tuple(j + float(self.rng.normal(0.0, self.noise_joint)) for j in joints)
        held = self.colours.get(s.held) if s.held >= 0 else None
        state = self.disc.discretise(x, y, joints, held, self.on_table == 0)
        moving = abs(s.v) > MOVING_V or abs(s.w) > MOVING_W
        if ep.last_joints and len(ep.last_joints) == len(s.joints):
            moving = moving or max(abs(a - b) for a, b in zip(ep.last_joints, s.joints, strict=True)) > MOVING_JOINT
        ep.last_joints = s.joints
        before = ep.inferrer.current
        new_steps = ep.inferrer.observe(state, s.tick, s.sim_time, moving=moving)
        now = ep.inferrer.current
        became_complete = False
        if new_steps and not ep.complete and self._done(new_steps, now):
            ep.complete = True
            became_complete = True
        return Observation(ep, now, now != before, new_steps, became_complete)

    @staticmethod
    def _done(new_steps: list[Step], now: State | None) -> bool:
        """Done: table empty, hand empty, and standing still long enough for a noop."""
        return (
            now is not None and now[4] == IS_EMPTY and now[2] == H_NONE and any(st.action == NOOP for st in new_steps)
        )


def trajectory_message(target: str, ep: Episode) -> m.Trajectory:
    steps = tuple(
        m.TrajectoryStep(state=st.state, action=st.action_name, tick=st.tick, sim_time=st.sim_time) for st in ep.steps
    )
    return m.Trajectory(target=target, steps=steps, complete=ep.complete, episode=ep.number)
