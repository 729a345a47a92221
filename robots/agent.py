"""The ``agent`` role: a robot whose every MDP action comes from outside (an RL environment).

::

    python -m robots.controller --robot learner --role agent [--expert expert | --alone]

The controller runs the robot's skills exactly as for the other roles; only the choice of the
next action is not its own. At each decision point - no skill running, the robot free to act -
it publishes ``MdpState`` on ``<ns>/robots/<robot>/decision`` (its own discretised state, the
tick, the episode) and does not answer that tick until an ``AgentAction`` naming that episode
and tick arrives on ``<ns>/robots/<robot>/action``. sim_host waits for every live controller's
answer before it steps, so the world stands still between two actions however long the
environment takes to choose: an episode is a function of its world seed and the actions alone,
not of the environment's speed. (sim_host's ``--tick-timeout`` and the other controllers'
``--clock-timeout`` must exceed that time; :mod:`services.envs.sim_env` launches them so.)

With the expert present (the default) the agent, like the learner, takes a decision only once
it has the observer's estimate of the expert - the estimate of tick ``k - 1`` at tick ``k`` - so
that the environment observes the joint state the decision is taken in; ``--alone`` decides on
its own state and reads nothing of the expert.

A new episode (a reset while the agent waits) ends the wait without an action. Every tick is
answered on the controller's loop thread: waiting for the action on a Zenoh callback thread
could stall the delivery of that very action.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from protocols import task
from protocols.codec import Header
from protocols.messages import AgentAction, MdpState
from protocols.node import Node

from .brain import Brain, LearnerBehaviour
from .tick_loop import Controller

KEEP_ACTIONS = 16
"""Actions kept that no decision has taken yet (a resent or stale one is dropped after these)."""


class AgentBehaviour(LearnerBehaviour):
    """Asks :attr:`decide` for each action (the controller's wait for the environment).

    It inherits the learner's view of the expert (:meth:`LearnerBehaviour.set_expert`), so that
    without ``alone`` it holds still until that view exists - the environment's observation is
    the joint state. It never goes idle on its own: when the episode ends is the environment's
    call."""

    role = "agent"

    def __init__(self, *, alone: bool = False) -> None:
        super().__init__()
        self.alone = alone
        self.decide: Callable[[task.State], int | None] | None = None

    def choose(self, own: task.State) -> int | None:
        if self.decide is None or (not self.alone and self.joint_state(own) is None):
            return None
        return self.decide(own)

    def finishes(self) -> bool:
        return False

    def locked(self, own: task.State) -> None:
        """A locked robot is still a decision point, so that the lockstep stands still at the lock
        and the environment hears of it (sim/events says it is a hard lock); the action is
        ignored: nothing moves a locked robot."""
        if self.decide is not None:
            self.decide(own)


class AgentController(Controller):
    """A :class:`~robots.tick_loop.Controller` whose brain waits for the environment's actions
    (module docstring)."""

    def __init__(
        self,
        node: Node,
        robot: str,
        brain: Brain,
        *,
        expert: str = "expert",
        alone: bool = False,
        clock_timeout: float = 2.0,
        state_wait: float = 0.5,
    ) -> None:
        super().__init__(node, robot, "agent", brain, expert=expert, clock_timeout=clock_timeout, state_wait=state_wait)
        beh = brain.behaviour
        if not isinstance(beh, AgentBehaviour):
            raise TypeError(f"an agent controller needs an AgentBehaviour, got {type(beh).__name__}")
        beh.decide = self._decide
        self.alone = alone
        self._decision_pub = node.publisher(self.keys.robot_decision(robot))
        self._actions: dict[tuple[int, int], AgentAction] = {}
        self.decisions = 0

    def extra_handlers(self) -> dict[str, tuple[type, Any]]:
        return {self.keys.robot_action(self.robot): (AgentAction, self._on_action)}

    def _ready(self) -> bool:
        return False  # never answer on a callback thread (module docstring)

    def _on_action(self, _key: str, _h: Header, msg: AgentAction) -> None:
        with self._cv:
            self._actions[(msg.episode, msg.tick)] = msg
            while len(self._actions) > KEEP_ACTIONS:
                del self._actions[min(self._actions)]
            self._cv.notify_all()

    def run(self, stop: threading.Event) -> None:
        self._stop = stop
        while not stop.is_set():
            with self._cv:
                self._cv.wait_for(lambda: stop.is_set() or self._pending(), timeout=0.1)
                clock = self._clock if self._pending() else None
            if clock is not None and not stop.is_set():
                with self._answering:
                    self._answer(clock, stop)

    def _newer_episode(self, episode: int) -> bool:
        """(Under ``_cv``.) A state or clock of a later episode has come: a reset."""
        s, c = self._state, self._clock
        return (s is not None and s.episode > episode) or (c is not None and c.episode > episode)

    def _decide(self, own: task.State) -> int | None:
        """(Loop thread, inside the brain's tick.) Publish the decision point and wait for its action."""
        clock = self.ticking
        assert clock is not None
        ep, tick = clock.episode, clock.tick
        self._decision_pub.put(
            MdpState(
                tick=tick,
                sim_time=clock.sim_time,
                target=self.robot,
                state=tuple(own),
                index=task.state_index(own),
                episode=ep,
            )
        )
        self.decisions += 1
        stop = self._stop
        with self._cv:
            while not (stop.is_set() or (ep, tick) in self._actions or self._newer_episode(ep)):
                self._cv.wait(0.1)
            msg = self._actions.pop((ep, tick), None)
            for k in [k for k in self._actions if k < (ep, tick)]:
                del self._actions[k]
        if msg is None:
            return None  # a reset (or the end) came first
        return task.action_index(msg.action)
