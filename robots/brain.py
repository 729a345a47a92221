"""One robot's decision loop, stepped once per clock tick, with no I/O.

Per tick the :class:`Brain` updates its pose estimate (localisation noise +
filter), discretises its own MDP state, asks its :class:`Behaviour` for the
next action when no skill is running, steps the running skill and returns
the command plus any skill reports. :mod:`robots.controller` feeds it from
Zenoh; tests feed it from a scripted or kinematic world.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from protocols import task
from protocols.messages import DebrisInfo, RobotState, World

from .base_planner import episode_seed
from .pursuit import Localiser
from .skills import FAILED, HOLD, RUNNING, STOP, Cmd, Obs, RobotContext, Skill, make_skill


@dataclass(frozen=True, slots=True)
class Report:
    """A skill status to publish (fields of protocols.messages.Skill)."""

    step: int
    action: str
    status: str
    state: tuple[int, ...]
    duration_s: float = 0.0
    detail: str = ""
    replans: int = 0


class Behaviour:
    """Chooses the next MDP action from the robot's own discretised state."""

    role = "idle"

    def choose(self, own: task.State) -> int | None:
        """Action index, or None to hold still (nothing known yet / nothing to do)."""
        return None

    def finishes(self) -> bool:
        """Whether this robot stops (``idle``) once the table and its hand are empty."""
        return False

    def new_episode(self, episode: int) -> None:
        """The world was reset (the brain calls this before the episode's first tick)."""

    def locked(self, own: task.State) -> None:
        """The robot is locked by a fault and holds still, its skill ended (each such tick): no
        action runs again. An agent (robots.agent) reports it as a decision point."""


class IdleBehaviour(Behaviour):
    """Answers ticks and holds still (the parked learner during the expert phase)."""


class ExpertBehaviour(Behaviour):
    """Acts by a fixed single-robot policy: ``policy[s]`` = action index for state index s."""

    role = "expert"

    def __init__(self, policy: Sequence[int] | np.ndarray, lanes: int = task.LANES) -> None:
        pol = np.asarray(policy, dtype=np.int64)
        n = task.n_states(lanes)
        if pol.shape != (n,):
            raise ValueError(f"expert policy needs {n} actions ({lanes} lanes), got shape {pol.shape}")
        if pol.min() < 0 or pol.max() >= task.N_ACTIONS:
            raise ValueError("expert policy holds an action index out of range")
        self.policy = pol
        self.lanes = lanes

    def choose(self, own: task.State) -> int | None:
        return int(self.policy[task.state_index(own, self.lanes)])

    def finishes(self) -> bool:
        return True


class LearnerBehaviour(Behaviour):
    """Acts by the best response pi_L on the joint state (expert's live MdpState + its own).

    ``actions[joint_index(j)]`` is the learner's action index for joint state
    ``j = (xE, yE, handE, armE, xL, yL, handL, armL, empty)``; ``empty`` is the
    learner's own view of the table. Holds still until both a policy and the
    expert's state have arrived. A policy published for a sim episode (its
    ``episode`` field) is used in that episode only, so a parked learner never
    acts on the previous trial's policy while the expert works alone.
    """

    role = "learner"

    def __init__(self) -> None:
        self.actions: bytes | None = None
        self.policy_episode: int | None = None
        self.expert: tuple[int, ...] | None = None
        self.expert_episode: int | None = None
        self.episode: int | None = None

    def new_episode(self, episode: int) -> None:
        self.episode = episode

    def set_policy(self, actions: bytes, episode: int | None = None) -> None:
        """π_L; with ``episode`` it applies in that sim episode only."""
        if len(actions) != task.N_JOINT_STATES:
            raise ValueError(f"best response needs {task.N_JOINT_STATES} actions, got {len(actions)}")
        if max(actions) >= task.N_ACTIONS:
            raise ValueError("best response holds an action index out of range")
        self.actions = bytes(actions)
        self.policy_episode = episode

    def set_expert(self, state: Sequence[int], episode: int | None = None) -> None:
        """The observer's MdpState of the expert; with ``episode`` given it counts only
        in that episode (a state left over from before a reset is not used)."""
        self.expert = tuple(task.check_state(state))
        self.expert_episode = episode

    def clear_expert(self) -> None:
        """No estimate of the expert's state to act on (this tick)."""
        self.expert = None
        self.expert_episode = None

    def joint_state(self, own: task.State) -> tuple[int, ...] | None:
        if self.expert is None:
            return None
        if self.expert_episode is not None and self.episode is not None and self.expert_episode != self.episode:
            return None
        e = self.expert
        return (e[0], e[1], e[2], e[3], own[0], own[1], own[2], own[3], own[4])

    def choose(self, own: task.State) -> int | None:
        j = self.joint_state(own)
        if self.actions is None or j is None:
            return None
        if self.policy_episode is not None and self.episode is not None and self.policy_episode != self.episode:
            return None
        return int(self.actions[task.joint_index(j)])

    def finishes(self) -> bool:
        return True


def held_colour(held: int, debris: Sequence[DebrisInfo]) -> str | None:
    """Colour of debris ``held`` (None for -1); KeyError if the world does not list it."""
    if held < 0:
        return None
    for d in debris:
        if d.id == held:
            return d.colour
    raise KeyError(held)


class Brain:
    """The per-tick loop of one robot (see the module docstring)."""

    def __init__(self, ctx: RobotContext, behaviour: Behaviour, localiser: Localiser, *, salt: int = 0) -> None:
        self.ctx = ctx
        self.salt = salt
        """Mixed with each episode's world seed into the seed of that episode's plans."""
        self.behaviour = behaviour
        self.localiser = localiser
        self.discretiser = task.Discretiser(ctx.grid)
        self.episode: int | None = None
        self.skill: Skill | None = None
        self.skill_state: task.State | None = None
        self.step_no = 0
        self.idle_sent = False
        self.own: task.State | None = None
        self.counts = {"succeeded": 0, "failed": 0, "replans": 0}
        self._rest_until = -1.0
        self.waiting = ""
        """Why the last tick held still for want of input ('' when it did not)."""

    def reset(self, episode: int, seed: int | None = None) -> None:
        """A new episode (of world ``seed``): forget the running skill, the pose estimate and
        the counters, and restart the localisation noise and the planner (empty plan cache,
        OMPL reseeded) from the seed, so that nothing of an earlier episode carries over."""
        self.episode = episode
        self.skill = None
        self.skill_state = None
        self.step_no = 0
        self.idle_sent = False
        self.own = None
        self.localiser.reset(seed)
        new_episode = getattr(self.ctx.planner, "new_episode", None)
        if new_episode is not None:
            new_episode(episode_seed(self.salt, 0 if seed is None else seed))
        self.ctx.chosen_ball = -1
        self._rest_until = -1.0
        self.behaviour.new_episode(episode)

    def tick(self, state: RobotState | None, world: World | None, dt: float) -> tuple[Cmd, list[Report]]:
        """The command for this tick and the skill reports it produced."""
        if state is None:
            return (HOLD, [])
        seen = self._observe(state, world, dt)
        if seen is None:
            return (HOLD, [])
        obs, own, table_empty = seen
        reports: list[Report] = []
        if state.fault == "locked":
            if self.skill is not None:
                reports.append(self._end(obs, FAILED, "robot locked by a fault"))
            else:  # from the tick after the skill's end: its report has gone out by then
                self.behaviour.locked(own)
            return (HOLD, reports)

        if self.skill is not None:
            cmd, status = self.skill.step(obs)
            if status != RUNNING:
                reports.append(self._end(obs, status, self.skill.detail))
            return (cmd, reports)
        if obs.t < self._rest_until:
            return (STOP, reports)
        return self._start_next(obs, own, table_empty, reports)

    def _observe(self, state: RobotState, world: World | None, dt: float) -> tuple[Obs, task.State, bool] | None:
        """This tick's observation, the robot's own MDP state and whether the table is empty; None
        (and ``waiting`` says why) while the inputs of the episode are not all there."""
        if world is None or world.episode != state.episode:
            self.waiting = "no sim/world of this episode yet"
            return None
        if state.episode != self.episode:
            self.reset(state.episode, world.seed)
            if len(state.joints) >= 4 and task.arm_state(state.joints) == task.ARM_CLOSED:
                self.ctx.rest_pose = tuple(float(v) for v in state.joints[:4])
        measured = self.localiser.measure(state.x, state.y, state.yaw)
        pose = self.localiser.update(measured, state.v, state.w, dt)
        self.waiting = ""
        if len(state.joints) < 4:
            self.waiting = f"state lists {len(state.joints)} arm joints, need 4"
            return None
        try:
            colour = held_colour(state.held, world.debris)
        except KeyError:
            self.waiting = f"held debris {state.held} not in sim/world yet"
            return None
        grid, lane = self.ctx.grid, self.ctx.lane  # the tables this robot reaches (a team's world has several)
        table_empty = not any(d.where == "table" and grid.reaches_table(lane, d.x) for d in world.debris)
        own = self.discretiser.discretise(pose[0], pose[1], state.joints, colour, table_empty)
        self.own = own
        obs = Obs(
            state.tick, state.sim_time, pose, tuple(state.joints), state.gripper, state.held, state.fault, world.debris
        )
        return obs, own, table_empty

    def _start_next(
        self, obs: Obs, own: task.State, table_empty: bool, reports: list[Report]
    ) -> tuple[Cmd, list[Report]]:
        """No skill runs: go idle (reported once), or start the behaviour's next action."""
        idle_why = ""
        if self.behaviour.role == "idle":
            idle_why = "role idle"
        elif self.behaviour.finishes() and table_empty and own[2] == task.H_NONE:
            idle_why = "table and hand empty"
        if idle_why:
            if not self.idle_sent:
                self.idle_sent = True
                reports.append(Report(self.step_no, "", "idle", own, detail=idle_why))
            return (HOLD, reports)
        action = self.behaviour.choose(own)
        if action is None:
            return (HOLD, reports)
        self.skill = make_skill(self.ctx, obs, action)
        self.skill_state = own
        self.step_no += 1
        reports.append(Report(self.step_no, task.ACTIONS[action], "started", own, detail=self.skill.detail))
        cmd, status = self.skill.step(obs)
        if status != RUNNING:
            reports.append(self._end(obs, status, self.skill.detail))
        return (cmd, reports)

    def _end(self, obs: Obs, status: str, detail: str) -> Report:
        sk = self.skill
        assert sk is not None and self.skill_state is not None
        self.counts[status] = self.counts.get(status, 0) + 1
        self.counts["replans"] += sk.replans
        rep = Report(
            self.step_no,
            sk.action,
            status,
            self.skill_state,
            duration_s=max(obs.t - sk.t0, 0.0),
            detail=detail,
            replans=sk.replans,
        )
        if status == FAILED and obs.t - sk.t0 < self.ctx.config.noop_s:
            # failed at once (a precondition): the MDP state did not change and the
            # policy would ask again next tick - wait a little instead of spinning
            self._rest_until = obs.t + self.ctx.config.retry_s
        self.skill = None
        self.skill_state = None
        return rep
