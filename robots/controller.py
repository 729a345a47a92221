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

import numpy as np

from protocols import task
from protocols.keys import check_chunk
from protocols.mdp import debris_mdp, expert_policy
from protocols.messages import WorldInfo
from protocols.node import Node, QueryFailed
from protocols.service import EXIT_OK, UsageError, run_service, service_parser
from protocols.team import MAX_LANES

from . import hang
from .agent import AgentBehaviour, AgentController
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
from .brain import Behaviour, Brain, ExpertBehaviour, IdleBehaviour, LearnerBehaviour
from .geometry import static_map
from .pursuit import Localiser, NoiseConfig
from .skills import RobotContext, SkillConfig
from .tick_loop import WATCHING, Controller, subscription_keys

__all__ = ["ROLES", "WATCHING", "Controller", "subscription_keys"]

ROLES = ("expert", "learner", "idle", "agent")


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
    hang.install(brain, node.log)  # a fault hook for tests, off unless its variable is set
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
