"""A learner of a team: it acts on its own state and the observer's estimates of its neighbours'.

The decomposed best response (:mod:`services.nodes.planner.decompose`) gives each learner of a
team a policy over its *neighbourhood* - the robots in the lanes next to its own, then itself -
published as a :class:`protocols.messages.TeamPolicy` on ``planner/policy/<learner>``. This
controller watches every neighbour through the observer (``observer/<robot>/mdp_state``, an expert
or another learner alike: the observer sees robots the way a camera would), and at tick ``k`` acts
on the estimates of tick ``k - 1``, exactly as today's learner does with its one expert
(:class:`robots.controller.Controller`); it waits for every neighbour's estimate as today's waits
for the expert's. The robots of a lane-local state are indexed without their lane (no action
changes a lane), so one table serves a learner wherever its lane is.

Today's expert + learner run does not use this module: its learner acts on the 23,328-state joint
policy of ``planner/policy``.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from typing import Any

from protocols import task
from protocols.codec import Header
from protocols.messages import Clock, MdpState, RobotState, TeamPolicy, World
from protocols.team import fallback_layout, fallback_size, neighbourhood_entry

from .brain import Brain, LearnerBehaviour
from .tick_loop import Controller

STATE_VARS = 5
"""Variables of a single-robot state (x, y, hand, arm, empty)."""


def lane_part(state: Sequence[int]) -> int:
    """A robot's lane-local part ``((y - 1) * 3 + hand) * 2 + arm`` (0..35 on six rows)."""
    return ((int(state[1]) - 1) * len(task.HAND) + int(state[2])) * len(task.ARM) + int(state[3])


class TeamLearnerBehaviour(LearnerBehaviour):
    """Acts by a :class:`TeamPolicy` over ``neighbours`` (lane order) and itself.

    The neighbours' states arrive together, concatenated in the order of ``neighbours``, through
    :meth:`LearnerBehaviour.set_expert` (the controller's one path for the watched robots)."""

    role = "learner"

    def __init__(self, neighbours: Sequence[str], lanes: int) -> None:
        super().__init__()
        if not neighbours:
            raise ValueError("a team learner needs at least one neighbour to act on")
        self.neighbours = tuple(neighbours)
        self.lanes = lanes
        self.parts = 0
        self.fallbacks: dict[int, bytes] = {}

    def set_team_policy(self, msg: TeamPolicy) -> None:
        if tuple(msg.neighbours) != self.neighbours:
            raise ValueError(
                f"policy over neighbours {list(msg.neighbours)}, this learner watches {list(self.neighbours)}"
            )
        n = msg.parts ** (len(self.neighbours) + 1) * len(task.EMPTY)
        if len(msg.actions) != n:
            raise ValueError(
                f"a policy over {len(self.neighbours)} neighbour(s) and {msg.parts} parts needs {n} actions"
            )
        if max(msg.actions) >= task.N_ACTIONS:
            raise ValueError("policy holds an action index out of range")
        nf = fallback_size(len(self.neighbours), msg.parts)
        if msg.fallbacks and (len(msg.fallbacks) != nf or max(msg.fallbacks) >= task.N_ACTIONS):
            raise ValueError(f"fallback tables of {len(msg.fallbacks)} actions, expected {nf} in range")
        self.actions = bytes(msg.actions)
        self.fallbacks = {
            done: bytes(msg.fallbacks[off : off + size])
            for done, off, size in (fallback_layout(len(self.neighbours), msg.parts) if msg.fallbacks else [])
        }
        self.parts = msg.parts
        self.policy_episode = msg.episode if msg.episode > 0 else None

    def set_expert(self, state: Sequence[int], episode: int | None = None) -> None:
        """The neighbours' states, concatenated (each checked on this world's lanes)."""
        if len(state) != STATE_VARS * len(self.neighbours):
            raise ValueError(f"need the states of {len(self.neighbours)} neighbour(s), got {len(state)} values")
        for i in range(len(self.neighbours)):
            task.check_state(state[i * STATE_VARS : (i + 1) * STATE_VARS], self.lanes)
        self.expert = tuple(int(v) for v in state)
        self.expert_episode = episode

    def index(self, own: task.State) -> tuple[bytes, int] | None:
        """The table and index of the neighbourhood's state (a neighbour with no debris left to pick:
        the fallback table without it, when the planner sent one), or None when a part lies beyond
        its rows."""
        if self.expert is None or self.actions is None:
            return None
        states = [self.expert[i * STATE_VARS : (i + 1) * STATE_VARS] for i in range(len(self.neighbours))]
        done, j = neighbourhood_entry(states, own, self.parts, fallbacks=bool(self.fallbacks))
        if j < 0:
            return None
        return (self.fallbacks[done] if done else self.actions), j

    def choose(self, own: task.State) -> int | None:
        if self.actions is None or self.expert is None:
            return None
        if self.expert_episode is not None and self.episode is not None and self.expert_episode != self.episode:
            return None
        if self.policy_episode is not None and self.episode is not None and self.policy_episode != self.episode:
            return None
        at = self.index(own)
        return None if at is None else int(at[0][at[1]])


class TeamLearnerController(Controller):
    """Today's lockstep answering, watching every neighbour through the observer (module docstring)."""

    def __init__(self, node: Any, robot: str, brain: Brain, neighbours: Sequence[str], **kw: Any) -> None:
        super().__init__(node, robot, "learner", brain, expert=neighbours[0], **kw)
        self.neighbours = tuple(neighbours)
        self._team_est: dict[str, dict[tuple[int, int], tuple[int, ...]]] = {n: {} for n in self.neighbours}
        self._team_newest: dict[str, tuple[int, int, tuple[int, ...]]] = {}
        self._observers_live: set[str] = set()

    def subscription_list(self) -> list[str]:
        k = self.keys
        return [
            k.clock,
            k.robot_state(self.robot),
            k.world,
            *(k.mdp_state(n) for n in self.neighbours),
            k.planner_team_policy(self.robot),
        ]

    def start(self) -> None:
        k = self.keys
        handlers: dict[str, tuple[type, Any]] = {
            k.clock: (Clock, self._on_clock),
            k.robot_state(self.robot): (RobotState, self._on_state),
            k.world: (World, self._on_world),
            k.planner_team_policy(self.robot): (TeamPolicy, self._on_team_policy),
            **{k.mdp_state(n): (MdpState, self._on_neighbour_state) for n in self.neighbours},
        }
        for key in self.subscription_list():
            cls, cb = handlers[key]
            self.node.subscribe(key, cls, cb)
            self.subscriptions.append(key)
        self.node.log.info("subscriptions: %s", json.dumps(self.subscriptions))
        self.node.watch_liveliness(k.alive_clock, self._on_clock_token)
        for n in self.neighbours:
            self.node.watch_liveliness(k.alive_observer(n), functools.partial(self._on_token_of, n))
        self.node.declare_token(k.alive_controller(self.robot))
        self.node.ready()

    def _on_token_of(self, name: str, _key: str, alive: bool) -> None:
        with self._cv:
            if alive:
                self._observers_live.add(name)
            else:
                self._observers_live.discard(name)
            self._observer_live = self._observers_live == set(self.neighbours)
            self._cv.notify_all()
            ready = self._ready()
        self.node.log.info("observer of %s %s", name, "live" if alive else "gone")
        if ready:
            self._answer_now()

    def _on_team_policy(self, _key: str, _h: Header, msg: TeamPolicy) -> None:
        beh = self.brain.behaviour
        if not isinstance(beh, TeamLearnerBehaviour):
            return
        with self._inputs:
            try:
                beh.set_team_policy(msg)
            except ValueError as e:
                self.node.log.warning("ignored %s: %s", self.keys.planner_team_policy(self.robot), e)
                return
        self.node.log.info("team policy received (%d states over %s)", len(msg.actions), ",".join(msg.neighbours))

    def _on_neighbour_state(self, _key: str, _h: Header, msg: MdpState) -> None:
        if msg.target not in self._team_est:
            return
        with self._cv:
            est = self._team_est[msg.target]
            est[(msg.episode, msg.tick)] = tuple(msg.state)
            if len(est) > 64:
                for key in [key for key in est if key[0] != msg.episode or key[1] < msg.tick - 32]:
                    del est[key]
            newest = self._team_newest.get(msg.target)
            if newest is None or (msg.episode, msg.tick) >= newest[:2]:
                self._team_newest[msg.target] = (msg.episode, msg.tick, tuple(msg.state))
            self._cv.notify_all()
            ready = self._ready()
        if ready:
            self._answer_now()

    def _estimate_for(self, clock: Clock) -> bool:
        if not self._observer_live or clock.tick == 0:
            return True
        return all((clock.episode, clock.tick - 1) in self._team_est[n] for n in self.neighbours)

    def _expert_estimate(self, clock: Clock) -> tuple[int, tuple[int, ...]] | None:
        """(Under ``_cv``.) Every neighbour's estimate of the tick before, concatenated in lane order."""
        out: list[int] = []
        episode = clock.episode
        for n in self.neighbours:
            if not self._observer_live:
                newest = self._team_newest.get(n)
                if newest is None or not newest[2]:
                    return None
                episode, state = newest[0], newest[2]
            else:
                got = self._team_est[n].get((clock.episode, clock.tick - 1)) if clock.tick > 0 else None
                if not got:
                    return None
                state = got
            out.extend(state)
        return (episode, tuple(out))
