"""The lockstep loop of one robot's controller: :class:`Controller` answers every clock tick.

It is the half of the controller process that runs once the process has its world and its
brain (:mod:`robots.controller` builds both from the command line and ``sim/info``); an agent
controller (:mod:`robots.agent`) is a subclass. The lockstep rules it keeps - one ``RobotCmd``
per tick, answered on the callback thread that completed the tick's inputs, the learner a
control period late on the observer's estimate, a stalled clock told from a paused one - are
in :mod:`robots.controller`'s docstring.
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import numpy as np

from protocols import task
from protocols.codec import Header
from protocols.errors import ProtocolError
from protocols.keys import Keys
from protocols.messages import BestResponse, Clock, MdpState, RobotCmd, RobotState, Skill, World
from protocols.node import Node
from protocols.sources import SIM, SIM_OWNERS, Sources, from_owner

from .brain import Brain, LearnerBehaviour, Report
from .skills import HOLD, Cmd

WATCHING = ("learner", "agent")
"""Roles that act on the observer's estimate of the expert (the agent unless ``--alone``)."""
LATE_POLL_S = 0.005
"""How often the loop thread looks for a tick the callbacks could not answer (s)."""


def subscription_keys(keys: Keys, robot: str, role: str, expert: str = "expert", *, alone: bool = False) -> list[str]:
    """Every key a controller of ``role`` subscribes to (the expert's list names no learner key)."""
    if role == "idle":
        return []  # a parked robot: nothing to follow, no tick to answer
    out = [keys.clock, keys.robot_state(robot), keys.world]
    if role == "learner":
        out += [keys.mdp_state(expert), keys.planner_policy]
    if role == "agent":
        out += ([] if alone else [keys.mdp_state(expert)]) + [keys.robot_action(robot)]
    return out


class Controller:
    """Lockstep answering around a :class:`~robots.brain.Brain` (see the module docstring)."""

    def __init__(
        self,
        node: Node,
        robot: str,
        role: str,
        brain: Brain,
        *,
        expert: str = "expert",
        clock_timeout: float = 2.0,
        state_wait: float = 0.5,
    ) -> None:
        self.node = node
        self.robot = robot
        self.role = role
        self.brain = brain
        self.keys = node.keys
        self.sources = Sources(node, {"planner": ("planner",), "observer": ("observer",), **SIM_OWNERS}, sync=True)
        """A best response counts only from the planner's session, the expert's estimate from the observer's,
        clock, state and World from the sim's (protocols.sources)."""
        self.expert = expert
        self.clock_timeout = clock_timeout
        self.state_wait = state_wait
        self.subscriptions: list[str] = []
        """Every key this controller subscribed to, in order (a test checks the expert's)."""
        self._cv = threading.Condition()
        self._answering = threading.Lock()
        """Held while one tick is answered (by a callback thread or the loop)."""
        self._stop = threading.Event()
        self._inputs = threading.Lock()
        """Guards the learner's policy and expert state against the brain's tick."""
        self._clock: Clock | None = None
        self._state: RobotState | None = None
        self._world: World | None = None
        self._last_answer: tuple[int, int] | None = None
        self._estimates: dict[tuple[int, int], tuple[int, ...]] = {}
        """The learner's estimates of the expert's state by (episode, tick); () for none."""
        self._newest_estimate: tuple[int, int, tuple[int, ...]] | None = None
        """(episode, tick, state) of the newest estimate."""
        self._observer_live = False
        self._clock_runs = True
        """sim_host's clock runs (its token ``alive/clock``); assumed until heard otherwise."""
        self._last_tick_wall: float | None = None
        self._stalled = False
        self._hold_next = False
        self._cmd_pub = node.publisher(self.keys.robot_cmd(robot))
        self._skill_pub = node.publisher(self.keys.robot_skill(robot))
        self.answered = 0
        self.parked_ticks = 0
        """Ticks seen while the robot was parked (``RobotState.active`` false): not answered."""
        self._waiting = ""
        self.missing_state = 0
        self._clock_in = 0.0
        self.answer_s = 0.0
        """Total wall time from a tick's clock arriving to its command sent (s)."""
        self.alone = False
        """An agent that reads nothing of the expert (robots.agent, ``--alone``)."""
        self.ticking: Clock | None = None
        """The tick the brain is computing an answer to (an agent's decision is stamped with it)."""

    # ------------------------------------------------------------ wiring

    def start(self) -> None:
        handlers: dict[str, tuple[type, Any]] = {
            self.keys.clock: (Clock, from_owner(self.sources, SIM, self._on_clock)),
            self.keys.robot_state(self.robot): (RobotState, from_owner(self.sources, SIM, self._on_state)),
            self.keys.world: (World, from_owner(self.sources, SIM, self._on_world)),
            self.keys.mdp_state(self.expert): (MdpState, from_owner(self.sources, "observer", self._on_expert_state)),
            self.keys.planner_policy: (BestResponse, self._on_policy),
            **self.extra_handlers(),
        }
        alone = self.alone
        for key in subscription_keys(self.keys, self.robot, self.role, self.expert, alone=alone):
            cls, cb = handlers[key]
            self.node.subscribe(key, cls, cb)
            self.subscriptions.append(key)
        self.node.log.info("subscriptions: %s", json.dumps(self.subscriptions))
        if self.role != "idle":
            self.node.watch_liveliness(self.keys.alive_clock, self._on_clock_token)
        if self.role in WATCHING and not alone:
            self.node.watch_liveliness(self.keys.alive_observer(self.expert), self._on_observer_token)
        if self.role != "idle":
            # Only a controller that drives its robot takes part in lockstep; an idle one would
            # only make every tick wait for a "hold still" the simulator applies anyway.
            self.node.declare_token(self.keys.alive_controller(self.robot))
        self.node.ready()

    def extra_handlers(self) -> dict[str, tuple[type, Any]]:
        """Handlers of keys a subclass's role subscribes to besides the base ones (key -> (type, callback))."""
        return {}

    def _on_clock(self, _key: str, _h: Header, msg: Clock) -> None:
        with self._cv:
            self._clock = msg
            self._last_tick_wall = time.monotonic()
            self._clock_in = time.perf_counter()
            self._cv.notify_all()
            ready = self._ready()
        if ready:
            self._answer_now()

    def _on_state(self, _key: str, _h: Header, msg: RobotState) -> None:
        if msg.name != self.robot:
            return
        with self._cv:
            self._state = msg
            self._cv.notify_all()
            ready = self._ready()
        if ready:
            self._answer_now()

    def _on_world(self, _key: str, _h: Header, msg: World) -> None:
        with self._cv:
            self._world = msg
            self._cv.notify_all()
            ready = self._ready()
        if ready:
            self._answer_now()

    def _on_clock_token(self, _key: str, alive: bool) -> None:
        with self._cv:
            self._clock_runs = alive
            self._last_tick_wall = time.monotonic() if self._last_tick_wall is not None else None

    def _on_observer_token(self, _key: str, alive: bool) -> None:
        with self._cv:
            self._observer_live = alive
            self._cv.notify_all()
            ready = self._ready()
        self.node.log.info("observer of %s %s", self.expert, "live" if alive else "gone")
        if ready:
            self._answer_now()

    def _ready(self) -> bool:
        """(Under ``_cv``.) A tick is unanswered and all its inputs are here."""
        c = self._clock
        return self.role != "idle" and c is not None and self._pending() and self._inputs_for(c)

    def _inputs_for(self, clock: Clock) -> bool:
        """(Under ``_cv``.) The tick's own inputs are here: its state and World
        (:meth:`_state_for`), and for the learner the observer's estimate of the tick before."""
        if not self._state_for(clock):
            return False
        parked = self._state is not None and not self._state.active  # nothing to act on: no estimate needed
        return parked or self._estimate_for(clock)

    def _estimate_for(self, clock: Clock) -> bool:
        if self.role not in WATCHING or not self._observer_live or clock.tick == 0:
            return True
        return (clock.episode, clock.tick - 1) in self._estimates

    def _answer_now(self) -> None:
        """Answer the pending tick on this thread, unless another thread is answering.

        That thread looks again when it is done, so a tick whose inputs came
        in while it was busy is answered by it without waiting for the loop.
        """
        while self._answering.acquire(blocking=False):
            try:
                with self._cv:
                    clock = self._clock if self._pending() else None
                if clock is not None:
                    self._answer(clock, self._stop)
            finally:
                self._answering.release()
            with self._cv:
                if not self._ready():
                    return

    def _on_expert_state(self, key: str, _h: Header, msg: MdpState) -> None:
        if msg.state:
            try:
                task.check_state(msg.state)
            except ValueError as e:  # counted; logged once per key and reason (the node's bad-input ledger)
                self.node.bad.record(ProtocolError(str(e), key=key, schema=MdpState.SCHEMA, field="state"))
                return
        with self._cv:
            est = self._estimates
            est[(msg.episode, msg.tick)] = tuple(msg.state)
            if len(est) > 64:  # keep the last few ticks of the newest episode
                for k in [k for k in est if k[0] != msg.episode or k[1] < msg.tick - 32]:
                    del est[k]
            newest = self._newest_estimate
            if newest is None or (msg.episode, msg.tick) >= newest[:2]:
                self._newest_estimate = (msg.episode, msg.tick, tuple(msg.state))
            self._cv.notify_all()
            ready = self._ready()
        if ready:
            self._answer_now()

    def _expert_estimate(self, clock: Clock) -> tuple[int, tuple[int, ...]] | None:
        """(Under ``_cv``.) The (episode, state) the learner acts on at ``clock``'s tick: the
        observer's estimate of the tick before (none at tick 0), or the newest one without a live observer."""
        if not self._observer_live:
            newest = self._newest_estimate
            return (newest[0], newest[2]) if newest is not None and newest[2] else None
        state = self._estimates.get((clock.episode, clock.tick - 1)) if clock.tick > 0 else None
        return (clock.episode, state) if state else None

    def _on_policy(self, key: str, h: Header, msg: BestResponse) -> None:
        beh = self.brain.behaviour
        if isinstance(beh, LearnerBehaviour) and self.sources.accept("planner", key, h.src):
            with self._inputs:
                try:
                    beh.set_policy(msg.actions, msg.episode if msg.episode > 0 else None)
                except ValueError as e:  # counted; logged once per key and reason
                    self.node.bad.record(ProtocolError(str(e), key=key, schema=BestResponse.SCHEMA, field="actions"))
                    return
            self.node.log.info(
                "best-response policy received (%d joint states, episode %d)", len(msg.actions), msg.episode
            )

    # ------------------------------------------------------------ loop

    def run(self, stop: threading.Event) -> None:
        self._stop = stop
        if self.role == "idle":
            stop.wait()
            return
        while not stop.wait(LATE_POLL_S):
            with self._cv:
                clock = self._clock if self._pending() else None
                late = clock is not None and time.monotonic() - (self._last_tick_wall or 0.0) >= LATE_POLL_S
            if clock is None:
                self._check_stall()
                continue
            if late:  # the callbacks did not complete this tick: wait for its state here, then hold
                with self._answering:
                    with self._cv:
                        clock = self._clock if self._pending() else None
                    if clock is not None:
                        self._answer(clock, stop)

    def _pending(self) -> bool:
        c = self._clock
        return c is not None and (c.episode, c.tick) != self._last_answer

    def _check_stall(self) -> None:
        last = self._last_tick_wall
        if last is None or self._stalled or time.monotonic() - last < self.clock_timeout:
            return
        if not self._clock_runs:  # paused (between phases, say): silence is no stall
            self._last_tick_wall = time.monotonic()
            return
        self._stalled = True
        self._hold_next = True
        c = self._clock
        assert c is not None
        self.node.log.warning("no clock tick for %.1f s: holding still", self.clock_timeout)
        self._publish_skill(
            c,
            Report(
                self.brain.step_no,
                self._current_action(),
                "stalled",
                self.brain.own or (),
                detail=f"no tick for {self.clock_timeout:g} s",
            ),
        )

    def _current_action(self) -> str:
        sk = self.brain.skill
        return sk.action if sk is not None else ""

    def _answer(self, clock: Clock, stop: threading.Event) -> None:
        deadline = time.monotonic() + self.state_wait
        with self._cv:
            self._cv.wait_for(
                lambda: self._inputs_for(clock) or stop.is_set() or time.monotonic() >= deadline,
                timeout=self.state_wait,
            )
            newest = self._clock
            if newest is not None and (newest.episode, newest.tick) != (clock.episode, clock.tick):
                clock = newest  # a newer tick came while waiting: answer that one
            state = self._state if self._state_is(clock) else None
            world = self._world
            expert = self._expert_estimate(clock) if self.role in WATCHING else None
        if self._stalled:
            self._stalled = False
            self.node.log.info("clock back at tick %d", clock.tick)
        if state is not None and not state.active:  # parked: not a participant of this episode (sim_host rule 2)
            self._last_answer = (clock.episode, clock.tick)
            self.parked_ticks += 1
            return
        reports: list[Report] = []
        if state is None:
            self.missing_state += 1
            cmd = HOLD
        else:
            with self._inputs:  # the learner's inputs change under the zenoh threads
                beh = self.brain.behaviour
                if isinstance(beh, LearnerBehaviour):
                    if expert is None:
                        beh.clear_expert()
                    else:
                        beh.set_expert(expert[1], expert[0])
                self.ticking = clock
                cmd, reports = self.brain.tick(state, world, clock.dt or 0.1)
            if self.brain.waiting and self.brain.waiting != self._waiting:
                self.node.log.debug("tick %d: holding, %s", clock.tick, self.brain.waiting)
            self._waiting = self.brain.waiting
        if self._hold_next:
            self._hold_next = False
            cmd = HOLD
        for r in reports:  # before the command: sent before the tick can complete
            self._publish_skill(clock, r)
        self._publish_cmd(clock, cmd)
        self.answer_s += time.perf_counter() - self._clock_in
        self._last_answer = (clock.episode, clock.tick)
        self.answered += 1

    def _state_for(self, clock: Clock) -> bool:
        """The tick's own RobotState is here, and the World the clock names (``world_tick``;
        any World of the episode when the clock does not say).

        Each subscription has its own callback thread, so samples of different
        keys may arrive in any order even though sim_host sends them in order;
        answering from whatever World came first would make the command depend
        on thread timing, and the run on the machine's load.
        """
        s = self._state
        w = self._world
        return (
            s is not None
            and s.tick == clock.tick
            and s.episode == clock.episode
            and w is not None
            and w.episode == clock.episode
            and w.tick >= clock.world_tick
        )

    def _state_is(self, clock: Clock) -> bool:
        s = self._state
        return s is not None and s.tick == clock.tick and s.episode == clock.episode

    def _publish_cmd(self, clock: Clock, cmd: Cmd) -> None:
        self._cmd_pub.put(
            RobotCmd(
                tick=clock.tick,
                name=self.robot,
                v=float(np.clip(cmd.v, -2.0, 2.0)),
                w=float(np.clip(cmd.w, -10.0, 10.0)),
                arm=tuple(float(q) for q in cmd.arm),
                gripper=float(np.clip(cmd.gripper, -1.0, 1.0)),
                hold=cmd.hold,
            )
        )

    def _publish_skill(self, clock: Clock, r: Report) -> None:
        self._skill_pub.put(
            Skill(
                tick=clock.tick,
                sim_time=clock.sim_time,
                name=self.robot,
                step=r.step,
                action=r.action,
                status=r.status,
                state=tuple(r.state),
                duration_s=r.duration_s,
                detail=r.detail[:512],
                replans=r.replans,
                episode=clock.episode,
            )
        )
        if r.status in ("failed", "stalled", "idle"):
            self.node.log.info("skill %s %s %s", r.action or "-", r.status, r.detail)


# ---------------------------------------------------------------- building
