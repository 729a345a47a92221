"""The controller process of one robot.

::

    python -m robots.controller --robot expert --role expert [--weights RR,GG,RG,GR,AP] [--noise-xy 0.01] [--seed 1]
    python -m robots.controller --robot learner --role learner --expert expert
    python -m robots.controller --robot learner --role idle
    python -m robots.controller --robot learner --role agent [--alone]   (robots.agent: an outside env acts)

It asks ``<ns>/sim/info`` for the static world (retrying until sim_host
answers), builds its own kinematic copy of the robot and its OMPL planner,
subscribes, declares ``<ns>/alive/controller/<robot>`` and answers every
clock tick with exactly one ``RobotCmd`` once that tick's ``RobotState`` has
arrived (docs/interfaces.md, lockstep). The answer is computed on the Zenoh
callback thread of whichever input (clock, state, world) completed the tick,
so no thread hand-off sits on the lockstep's critical path; the loop thread
only steps in for a tick whose inputs are late (it waits ``--state-wait`` for
the state, then holds). With no tick for ``--clock-timeout``
wall seconds while the clock runs (sim_host's token ``alive/clock``: a paused
clock is not a stall) it publishes ``Skill(status="stalled")`` and holds the
robot (its next command has ``hold=True``). A new ``episode`` restarts the
state machine, its localisation noise and its planner (plan cache emptied,
OMPL reseeded from the episode's world seed): an episode's commands depend on
its own seed, never on the episodes the process ran before.

The learner answers tick ``k`` from the observer's estimate of tick ``k - 1``
(a camera one control period late, always the same): the observer takes part
in the lockstep (``alive/observer/<expert>``), so that estimate was published
before the sim stepped tick ``k - 1``; the learner waits for it as it waits for
its own state. Without a live observer it takes the newest estimate it has.

Subscriptions by role (:func:`subscription_keys`): every role takes the
clock, its own ``state`` and ``sim/world``; only the learner adds the
observer's ``mdp_state`` of the expert and the planner's policy; the agent (:mod:`robots.agent`)
the observer's estimate (unless ``--alone``) and ``robots/<robot>/action``. The expert
hears nothing of the learner. The expert's reward weights come on its command
line (``--weights``, from the run's launch manifest) and go on no key.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import threading
import time
import zlib
from collections.abc import Sequence
from typing import Any

import numpy as np

from protocols import task
from protocols.codec import Header
from protocols.keys import Keys, check_chunk
from protocols.mdp import debris_mdp, expert_policy
from protocols.messages import BestResponse, Clock, MdpState, RobotCmd, RobotState, Skill, World, WorldInfo
from protocols.node import Node, QueryFailed
from protocols.service import EXIT_OK, UsageError, run_service, service_parser
from protocols.team import MAX_LANES

from .arm import ArmModel, ArmModelError
from .base_planner import (
    DEFAULT_MAX_ITERATIONS,
    DEFAULT_TIME_BUDGET,
    MapPlanner,
    PlannerConfig,
    episode_seed,
    quiet_ompl,
    seed_ompl,
)
from .brain import Behaviour, Brain, ExpertBehaviour, IdleBehaviour, LearnerBehaviour, Report
from .geometry import static_map
from .pursuit import Localiser, NoiseConfig
from .skills import HOLD, Cmd, RobotContext, SkillConfig

ROLES = ("expert", "learner", "idle", "agent")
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


def build_parser() -> argparse.ArgumentParser:
    p = service_parser("python -m robots.controller", "The controller process of one robot.")
    p.add_argument("--robot", required=True, help="robot name (as in WorldInfo.robots)")
    p.add_argument(
        "--role",
        choices=ROLES,
        required=True,
        help="expert | learner | idle | agent (each action from robots/<robot>/action: an outside env, robots.agent)",
    )
    p.add_argument(
        "--expert",
        default="expert",
        help="the expert's robot name (learner and agent roles: whose mdp_state to read; default expert)",
    )
    p.add_argument(
        "--watch",
        default="",
        metavar="A,B",
        help="learner of a team: its neighbours in lane order, whose observer estimates it acts on by its "
        "decomposed policy (planner/policy/<robot>, robots.team_learner); default: today's learner of --expert",
    )
    p.add_argument(
        "--alone",
        action="store_true",
        help="agent role: decide on the robot's own state, reading nothing of the expert (default: off, the agent "
        "waits for the observer's estimate of the expert as the learner does)",
    )
    p.add_argument(
        "--noise-xy", type=float, default=0.01, metavar="M", help="localisation noise sigma, m (default 0.01)"
    )
    p.add_argument(
        "--noise-yaw", type=float, default=0.5, metavar="DEG", help="localisation noise sigma, deg (default 0.5)"
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="salt of the localisation noise and of OMPL, mixed with the robot's name and each episode's world "
        "seed: an episode's noise and plans depend on these only (default 0)",
    )
    p.add_argument(
        "--weights",
        default=task.format_weights(task.TRUE_WEIGHTS),
        metavar="RR,GG,RG,GR,AP",
        help="expert role: the weights of its reward over " + ",".join(task.FEATURES) + " (default DESIGN.md's "
        "%(default)s; write --weights=W when the first is negative); the expert's own, never published",
    )
    p.add_argument(
        "--plan-iterations",
        type=int,
        default=DEFAULT_MAX_ITERATIONS,
        metavar="N",
        help="OMPL budget per plan, in planner iterations (default %(default)s; a budget in iterations, unlike "
        "one in wall time, gives the same plans on a busy machine)",
    )
    p.add_argument(
        "--plan-time",
        type=float,
        default=DEFAULT_TIME_BUDGET,
        metavar="S",
        help="wall-clock cap per plan, s: a guard against a hang (default %(default)s)",
    )
    p.add_argument(
        "--clock-timeout",
        type=float,
        default=2.0,
        metavar="S",
        help="wall seconds without a tick before 'stalled' (default 2)",
    )
    p.add_argument(
        "--state-wait",
        type=float,
        default=0.5,
        metavar="S",
        help="wall seconds to wait for a tick's state before holding (default 0.5)",
    )
    p.add_argument(
        "--info-timeout",
        type=float,
        default=0.0,
        metavar="S",
        help="give up waiting for sim/info after S s (default 0: wait until stopped)",
    )
    p.add_argument(
        "--print-subscriptions", action="store_true", help="print the keys this role subscribes to (JSON) and exit"
    )
    return p


def check_watch(args: argparse.Namespace) -> None:
    """``--watch``: a team learner's one or two neighbours, each a robot name once, not itself."""
    watch = [n.strip() for n in args.watch.split(",") if n.strip()]
    if args.watch and args.role != "learner":
        raise UsageError(f"--watch: only a team's learner watches its neighbours, not --role {args.role}")
    if args.watch and not 1 <= len(watch) <= 2:
        raise UsageError(f"--watch {args.watch!r}: a learner has one or two neighbours (the lanes beside it)")
    try:
        for n in watch:
            check_chunk(n, "--watch")
    except ValueError as e:
        raise UsageError(str(e)) from None
    if args.robot in watch or len(set(watch)) != len(watch):
        raise UsageError(f"--watch {args.watch!r}: name each neighbour once, not the robot itself")


def check_args(args: argparse.Namespace) -> None:
    try:
        check_chunk(args.robot, "--robot")
        check_chunk(args.expert, "--expert")
    except ValueError as e:
        raise UsageError(str(e)) from None
    for name in ("noise_xy", "noise_yaw", "clock_timeout", "state_wait", "info_timeout"):
        v = getattr(args, name)
        if not math.isfinite(v) or v < 0:
            raise UsageError(f"--{name.replace('_', '-')} {v}: must be a finite number >= 0")
    if not (math.isfinite(args.plan_time) and 0 < args.plan_time <= 10):
        raise UsageError(f"--plan-time {args.plan_time}: must be in (0, 10] seconds")
    if not 1 <= args.plan_iterations <= 1_000_000:
        raise UsageError(f"--plan-iterations {args.plan_iterations}: must be in 1..1000000")
    if args.clock_timeout <= 0:
        raise UsageError("--clock-timeout must be > 0")
    if args.seed < 0:
        raise UsageError(f"--seed {args.seed}: must be >= 0")
    check_watch(args)
    if args.alone and args.role != "agent":
        raise UsageError(f"--alone: only the agent role decides alone, not --role {args.role}")
    try:
        args.weights = task.parse_weights(args.weights, what="--weights")
    except ValueError as e:
        raise UsageError(str(e)) from None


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
            self.keys.clock: (Clock, self._on_clock),
            self.keys.robot_state(self.robot): (RobotState, self._on_state),
            self.keys.world: (World, self._on_world),
            self.keys.mdp_state(self.expert): (MdpState, self._on_expert_state),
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
        return self._state_for(clock) and self._estimate_for(clock)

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

    def _on_expert_state(self, _key: str, _h: Header, msg: MdpState) -> None:
        if msg.state:
            try:
                task.check_state(msg.state)
            except ValueError as e:
                self.node.log.warning("ignored expert mdp_state: %s", e)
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

    def _on_policy(self, _key: str, _h: Header, msg: BestResponse) -> None:
        beh = self.brain.behaviour
        if isinstance(beh, LearnerBehaviour):
            with self._inputs:
                try:
                    beh.set_policy(msg.actions, msg.episode if msg.episode > 0 else None)
                except ValueError as e:
                    self.node.log.warning("ignored %s: %s", self.keys.planner_policy, e)
                    return
            self.node.log.info("best-response policy received (%d joint states)", len(msg.actions))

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


def fetch_info(node: Node, stop: threading.Event, timeout: float) -> WorldInfo | None:
    """Ask sim/info until sim_host answers (or ``timeout`` s pass, 0 = forever, or stop)."""
    t0 = time.monotonic()
    warned = False
    while not stop.is_set():
        try:
            return node.query_one(node.keys.info, None, WorldInfo, timeout=1.0)
        except QueryFailed as e:
            if not warned:
                node.log.info("waiting for %s (%s)", node.keys.info, e)
                warned = True
        if timeout and time.monotonic() - t0 > timeout:
            return None
        stop.wait(0.2)
    return None


def expert_behaviour(params: task.TaskParams, weights: str, lanes: int = task.LANES) -> ExpertBehaviour:
    """The expert acting on its own reward: ``weights`` (from ``--weights``, published nowhere) solved
    on the shared model (:func:`protocols.mdp.expert_policy`, the policy the planner and the
    benchmarks take for the expert's)."""
    own = task.parse_weights(weights, what="--weights")
    mdp = debris_mdp(dataclasses.replace(params, true_weights=own), lanes=lanes)
    return ExpertBehaviour(expert_policy(mdp).policy, lanes)


def build_brain(info: WorldInfo, robot: str, role: str, args: argparse.Namespace) -> Brain:
    rinfo = next((r for r in info.robots if r.name == robot), None)
    if rinfo is None:
        names = [r.name for r in info.robots]
        raise UsageError(f"--robot {robot!r}: sim/info knows robots {names}")
    if not 2 <= len(info.lane_x) <= MAX_LANES or len(info.bounds) != 4:
        raise UsageError(
            f"sim/info has {len(info.lane_x)} lanes and {len(info.bounds)} bounds; need 2..{MAX_LANES} and 4"
        )
    grid = task.Grid(tuple(info.lane_x), info.row_y0, info.row_spacing, info.station_x, tuple(info.islands))
    quiet_ompl()
    salt = episode_seed(args.seed, zlib.crc32(robot.encode()))
    seed_ompl(salt)  # reseeded at every episode (Brain.reset) from the salt and the world seed
    smap = static_map(info.obstacles, info.bounds)
    planner = MapPlanner(
        smap.checker(rinfo.radius + 0.02),
        smap.checker(rinfo.radius * 0.8),
        smap.bounds,
        PlannerConfig(time_budget=args.plan_time, max_iterations=args.plan_iterations),
    )
    try:
        arm = ArmModel(rinfo.urdf)
    except ArmModelError as e:
        raise UsageError(f"sim/info robot {robot!r}: {e}") from None
    params = task.TaskParams()
    ctx = RobotContext(robot, rinfo.lane, info, grid, params, arm, planner, SkillConfig())
    behaviour: Behaviour
    if role == "expert":
        behaviour = expert_behaviour(params, args.weights, len(info.lane_x))
    elif role == "learner":
        behaviour = LearnerBehaviour()
    elif role == "agent":
        from .agent import AgentBehaviour

        behaviour = AgentBehaviour(alone=bool(getattr(args, "alone", False)))
    else:
        behaviour = IdleBehaviour()
    noise = NoiseConfig(sigma_xy=args.noise_xy, sigma_yaw=math.radians(args.noise_yaw))
    return Brain(ctx, behaviour, Localiser(noise, np.random.default_rng(salt)), salt=salt)


def main(args: argparse.Namespace, node: Node, stop: threading.Event) -> int:
    check_args(args)
    if args.print_subscriptions:
        print(json.dumps(subscription_keys(node.keys, args.robot, args.role, args.expert, alone=args.alone)))
        return EXIT_OK
    node.log.info("controller %s (%s) waiting for %s", args.robot, args.role, node.keys.info)
    info = fetch_info(node, stop, args.info_timeout)
    if info is None:
        if stop.is_set():
            return EXIT_OK
        node.log.error("no reply from %s within %g s", node.keys.info, args.info_timeout)
        return 1
    brain = build_brain(info, args.robot, args.role, args)
    ctl: Controller
    if args.role == "learner" and args.watch:
        from .team_learner import TeamLearnerBehaviour, TeamLearnerController

        watch = [n.strip() for n in args.watch.split(",") if n.strip()]
        known = {r.name for r in info.robots}
        if not set(watch) <= known:
            raise UsageError(f"--watch {args.watch!r}: sim/info knows robots {sorted(known)}")
        brain.behaviour = TeamLearnerBehaviour(watch, len(info.lane_x))
        ctl = TeamLearnerController(
            node, args.robot, brain, watch, clock_timeout=args.clock_timeout, state_wait=args.state_wait
        )
    elif args.role == "agent":
        from .agent import AgentController

        ctl = AgentController(
            node,
            args.robot,
            brain,
            expert=args.expert,
            alone=args.alone,
            clock_timeout=args.clock_timeout,
            state_wait=args.state_wait,
        )
    else:
        ctl = Controller(
            node,
            args.robot,
            args.role,
            brain,
            expert=args.expert,
            clock_timeout=args.clock_timeout,
            state_wait=args.state_wait,
        )
    ctl.start()
    cpu0 = time.process_time()
    node.log.info("controller %s ready (lane %d, role %s)", args.robot, brain.ctx.lane, args.role)
    try:
        ctl.run(stop)
    finally:
        stats = brain.ctx.planner.stats if isinstance(brain.ctx.planner, MapPlanner) else {}
        node.log.info(
            "answered %d ticks (%d without state, %.2f ms CPU per tick, %.3f ms from clock to command); "
            "skills %s; planner %s",
            ctl.answered,
            ctl.missing_state,
            1000.0 * (time.process_time() - cpu0) / max(ctl.answered, 1),
            1000.0 * ctl.answer_s / max(ctl.answered, 1),
            brain.counts,
            stats,
        )
        brain.ctx.arm.close()
    return EXIT_OK


def cli(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    pre, _ = parser.parse_known_args(argv)
    name = getattr(pre, "name", None) or f"controller_{pre.robot}"
    return run_service(name, parser, main, argv)


if __name__ == "__main__":
    sys.exit(cli())
