"""What a camera pointed at one robot makes of it (pure; no I/O).

:class:`Watcher` takes decoded ``World`` and ``RobotState`` messages - live
from the observer process or read back from a recording - discretises every
observation of the target (with optional observation noise) and keeps one
:class:`~services.nodes.observer.infer.ActionInferrer` per episode.

It also decides how each episode's trajectory ended (``protocols.task.TRAJECTORY_ENDS``), from
what a camera sees:

* ``finished`` - the table is empty, the hand empty, and the robot stood still long enough for
  a noop; or the run's phase ended (:meth:`Watcher.finish`) with table and hand empty;
* ``idle`` - with debris left on the table or in hand, the robot has done nothing (no motion,
  no change of state) for ``idle_after`` sim seconds; its noop steps are in the trajectory;
* ``window`` - the observation window closed while the robot went on: the phase ended first
  (:meth:`Watcher.finish`), or ``max_sorts`` drops at a bin station were seen.

Once it has ended, an episode's trajectory no longer grows; its live state is still tracked.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protocols import messages as m
from protocols.task import (
    DROP,
    END_FINISHED,
    END_IDLE,
    END_WINDOW,
    H_NONE,
    IS_EMPTY,
    NOOP,
    Discretiser,
    Grid,
    State,
    TaskParams,
)

from .infer import ActionInferrer, Step

MOVING_V = 0.02  # m/s
MOVING_W = 0.05  # rad/s
MOVING_JOINT = 0.005  # rad per observation
IDLE_AFTER = 20.0
"""Default sim seconds without an action (no motion, no change of state) after which a robot with
debris left has gone idle."""


@dataclass
class Episode:
    """What the watcher knows of one episode."""

    number: int
    inferrer: ActionInferrer
    end: str = ""
    """How the trajectory ended (``protocols.task.TRAJECTORY_ENDS``); empty while it is open."""
    last_joints: tuple[float, ...] = ()
    last_active: float | None = None
    """Sim time the robot was last seen moving or changing state."""
    sorts: int = 0
    """Drops at a bin station seen so far."""
    final_steps: list[Step] | None = None

    @property
    def complete(self) -> bool:
        return bool(self.end)

    @property
    def steps(self) -> list[Step]:
        """The trajectory: the inferred steps, frozen once it has ended."""
        return self.final_steps if self.final_steps is not None else self.inferrer.steps

    def close(self, end: str, n_steps: int | None = None) -> None:
        """End the trajectory ``end``-wise, keeping its first ``n_steps`` steps (default all)."""
        steps = self.inferrer.steps
        self.final_steps = list(steps if n_steps is None else steps[:n_steps])
        self.end = end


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
    """Discretise and infer; each episode's trajectory ends ``finished``, ``idle`` (no action for
    ``idle_after`` sim s with debris left; must exceed ``noop_after``) or ``window`` (the phase
    ended first, or ``max_sorts`` > 0 sorts were seen)."""

    target: str
    grid: Grid = field(default_factory=Grid)
    params: TaskParams = field(default_factory=TaskParams)
    noise_xy: float = 0.0
    noise_joint: float = 0.0
    seed: int = 0
    debounce: int = 3
    noop_after: float = 4.0
    idle_after: float = IDLE_AFTER
    max_sorts: int = 0
    colours: dict[int, str] = field(default_factory=dict)
    on_table: int = -1
    table_x: list[float] = field(default_factory=list)
    """X of every ball on a table (which of them the target reaches decides its ``empty``)."""
    world_episode: int = -1
    world_seed: int = 0
    episodes: dict[int, Episode] = field(default_factory=dict)
    current: Episode | None = None

    def __post_init__(self) -> None:
        if not self.idle_after > self.noop_after:
            raise ValueError(f"idle_after={self.idle_after} must be longer than noop_after={self.noop_after}")
        if self.max_sorts < 0:
            raise ValueError(f"max_sorts={self.max_sorts} must be >= 0 (0: no limit)")
        self.rng = np.random.default_rng(self.seed)
        self.disc = Discretiser(self.grid)

    def on_world(self, w: m.World) -> None:
        for d in w.debris:
            self.colours[d.id] = d.colour
        self.on_table = sum(1 for d in w.debris if d.where == "table")
        self.table_x = [d.x for d in w.debris if d.where == "table"]
        self.world_episode = w.episode
        self.world_seed = w.seed

    def finish(self, ep: Episode | None = None) -> Episode | None:
        """End an episode (default the current one) because the run's phase ended: ``finished``
        if its last state has the table and the hand empty (the last sort was seen, the noop
        that would have said so not yet), else ``window``. An episode already ended keeps its end."""
        ep = self.current if ep is None else ep
        if ep is not None and not ep.complete:
            n_before = len(ep.inferrer.steps)
            ep.inferrer.flush()
            if not self._cut_at_sorts(ep, n_before):
                now = ep.inferrer.current
                ep.close(END_FINISHED if now is not None and self._table_and_hand_empty(now) else END_WINDOW)
        return ep

    def on_state(self, s: m.RobotState) -> Observation | None:
        """Feed one state of the target; None until a world of its episode was seen."""
        if s.name != self.target or self.on_table < 0 or self.world_episode != s.episode:
            return None
        ep = self.episodes.get(s.episode)
        if ep is None:
            ep = Episode(s.episode, ActionInferrer(self.params, self.debounce, self.noop_after))
            self.episodes[s.episode] = ep
            # the noise restarts from the seed and the world's: an episode's does not depend on the ones before
            self.rng = np.random.default_rng([self.seed, self.world_seed & 0xFFFFFFFF])
        self.current = ep
        state, moving = self._seen(ep, s)
        before = ep.inferrer.current
        was_open = not ep.complete
        n_before = len(ep.inferrer.steps)
        new_steps = ep.inferrer.observe(state, s.tick, s.sim_time, moving=moving)
        now = ep.inferrer.current
        if not was_open:
            return Observation(ep, now, now != before, [], False)
        if moving or now != before or ep.last_active is None:
            ep.last_active = s.sim_time
        if now is not None and not self._cut_at_sorts(ep, n_before):
            if self._table_and_hand_empty(now):
                if any(st.action == NOOP for st in new_steps):
                    ep.close(END_FINISHED)  # the task done, and standing still long enough for a noop
            elif self._idle(ep, s.sim_time):
                ep.close(END_IDLE)
        if ep.complete:
            new_steps = ep.steps[n_before:]
        return Observation(ep, now, now != before, new_steps, ep.complete)

    def _seen(self, ep: Episode, s: m.RobotState) -> tuple[State, bool]:
        """The state as the camera sees it (with its noise) discretised, and whether the robot moves."""
        x, y, joints = s.x, s.y, s.joints
        if self.noise_xy > 0:
            x += float(self.rng.normal(0.0, self.noise_xy))
            y += float(self.rng.normal(0.0, self.noise_xy))
        if self.noise_joint > 0:
            joints = tuple(j + float(self.rng.normal(0.0, self.noise_joint)) for j in joints)
        held = self.colours.get(s.held) if s.held >= 0 else None
        lane = self.grid.lane_of(x)  # its tables: every one in today's world, those it reaches in a team's
        empty = not any(self.grid.reaches_table(lane, tx) for tx in self.table_x)
        state = self.disc.discretise(x, y, joints, held, empty)
        moving = abs(s.v) > MOVING_V or abs(s.w) > MOVING_W
        if ep.last_joints and len(ep.last_joints) == len(s.joints):
            moving = moving or max(abs(a - b) for a, b in zip(ep.last_joints, s.joints, strict=True)) > MOVING_JOINT
        ep.last_joints = s.joints
        return state, moving

    def _cut_at_sorts(self, ep: Episode, n_before: int) -> bool:
        """With ``max_sorts``, count the sorts among the steps from index ``n_before``; at the
        ``max_sorts``-th the window closes right after it (``finished`` if that sort emptied the
        table and the hand). Whether ``ep`` was ended."""
        if self.max_sorts <= 0:
            return False
        steps = ep.inferrer.steps
        for i in range(n_before, len(steps)):
            st = steps[i]
            if st.action == DROP and st.state[1] in (self.params.red_row, self.params.green_row):
                ep.sorts += 1
                if ep.sorts >= self.max_sorts:
                    ep.close(END_FINISHED if st.state[4] == IS_EMPTY else END_WINDOW, i + 1)
                    return True
        return False

    def _idle(self, ep: Episode, sim_time: float) -> bool:
        """No action for ``idle_after`` sim s, and the camera saw the robot stand still (a noop)."""
        steps = ep.inferrer.steps
        return (
            ep.last_active is not None
            and sim_time - ep.last_active >= self.idle_after
            and bool(steps)
            and steps[-1].action == NOOP
        )

    @staticmethod
    def _table_and_hand_empty(now: State) -> bool:
        return now[4] == IS_EMPTY and now[2] == H_NONE


def trajectory_message(target: str, ep: Episode) -> m.Trajectory:
    steps = tuple(
        m.TrajectoryStep(state=st.state, action=st.action_name, tick=st.tick, sim_time=st.sim_time) for st in ep.steps
    )
    return m.Trajectory(target=target, steps=steps, complete=ep.complete, episode=ep.number, end=ep.end)
