"""``python -m sim_host``: the simulator process (PyBullet world + lockstep clock over Zenoh).

Examples::

    python -m sim_host --robots expert,learner --wait-for expert --autostart
    python -m sim_host --robots expert --seed 7 --realtime --gui
    python -m sim_host --faults deploy/faults.toml --fault arm_arm.lock_p=0

Robots are ``NAME`` or ``NAME:LANE``; ``expert`` defaults to lane 3 and
``learner`` to lane 2 (protocols.task.TaskParams). The clock starts on a
``sim/control`` ``start`` query, or with ``--autostart`` once every robot of
``--wait-for`` has a live controller. See docs/interfaces.md and
sim_host/README.md.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading

from protocols.auth import ENV_SECRET
from protocols.keys import check_chunk
from protocols.node import Node
from protocols.service import ENV_ORCHESTRATOR, EXIT_OK, UsageError, run_service, service_parser
from protocols.task import DEFAULT_PARAMS, LANES
from protocols.team import MAX_LANES, MAX_ROBOTS, TeamError, parse_team

from . import layout as L
from .faults import FaultConfigError, FaultModel

EXIT_CONFLICT = 3
"""Two sessions claimed one robot's controller (sim_host.binding): the run ends, naming both."""

# PyBullet (sim_host.world, sim_host.host) is imported only once the arguments are
# checked: its import prints a banner on stderr, and bad input gets one line only.

DEFAULT_LANES = {"expert": DEFAULT_PARAMS.expert_lane, "learner": DEFAULT_PARAMS.learner_lane}


def parse_robots(text: str, lanes: int = LANES) -> list[tuple[str, int]]:
    """``expert,learner`` or ``a:3,b:2`` -> (name, lane) pairs in a world of ``lanes`` lanes, one
    robot a lane, at most :data:`protocols.team.MAX_ROBOTS`; UsageError on anything else."""
    out: list[tuple[str, int]] = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        name, _, lane_s = item.partition(":")
        if lane_s:
            try:
                lane = int(lane_s)
            except ValueError:
                raise UsageError(f"--robots: lane {lane_s!r} of {name!r} is not an integer") from None
        elif name in DEFAULT_LANES:
            lane = DEFAULT_LANES[name]
        else:
            raise UsageError(f"--robots: robot {name!r} needs a lane (NAME:LANE)")
        if not 1 <= lane <= lanes:
            raise UsageError(f"--robots: lane {lane} of {name!r} is not in 1..{lanes}")
        try:
            check_chunk(name, "robot")
        except ValueError as e:
            raise UsageError(f"--robots: {e}") from None
        out.append((name, lane))
    if not out:
        raise UsageError("--robots: at least one robot is needed")
    if len({name for name, _ in out}) != len(out):
        raise UsageError("--robots: robot names must be unique")
    if len(out) > MAX_ROBOTS:
        raise UsageError(f"--robots: {len(out)} robots, more than the supported team size {MAX_ROBOTS}")
    if len({lane for _, lane in out}) != len(out):
        raise UsageError("--robots: two robots in one lane (one robot a lane)")
    return out


def team_robots(text: str, lanes: int | None) -> tuple[list[tuple[str, int]], int]:
    """``--team expert,learner,learner``: the team's (name, lane) pairs and its lane count."""
    try:
        team = parse_team(text, lanes)
    except TeamError as e:
        raise UsageError(f"--team: {e}") from None
    return [(r.name, r.lane) for r in team.robots], team.lanes


def fault_model(args: argparse.Namespace) -> FaultModel:
    try:
        m = FaultModel.from_toml(args.faults) if args.faults else FaultModel()
        m = m.with_overrides(args.fault)
    except FaultConfigError as e:
        raise UsageError(str(e)) from None
    if args.no_faults:
        m = m.with_value("enabled", False)
    return m


def build_parser() -> argparse.ArgumentParser:
    ap = service_parser("python -m sim_host", "PyBullet simulator with a lockstep clock over Zenoh")
    g = ap.add_argument_group("simulation")
    g.add_argument("--gui", action="store_true", help="PyBullet GUI instead of DIRECT")
    g.add_argument("--realtime", action="store_true", help="pace ticks to the wall clock")
    g.add_argument("--seed", type=int, default=0, help="debris placement of the initial world (default 0)")
    g.add_argument(
        "--n-debris", type=int, default=L.MAX_DEBRIS, help=f"debris of the initial world (default {L.MAX_DEBRIS})"
    )
    g.add_argument("--robots", default="expert,learner", help="NAME[:LANE],... (default expert,learner)")
    g.add_argument(
        "--team",
        default="",
        metavar="ROLES",
        help="the robots of a team instead of --robots: roles in lane order from the top lane down, "
        "e.g. expert,learner,learner (protocols.team: names expert, learner1, learner2, ...)",
    )
    g.add_argument(
        "--lanes",
        type=int,
        default=None,
        metavar="W",
        help=f"lanes of the world (default {LANES}, or the team's: max({LANES}, robots)); a station island "
        "stands between every two adjacent robots",
    )
    g.add_argument("--wait-for", default="", help="robots whose controllers --autostart waits for")
    g.add_argument("--autostart", action="store_true", help="start the clock once --wait-for controllers are live")
    g.add_argument("--tick-timeout", type=float, default=2.0, help="wall s to wait for a tick's commands (default 2)")
    g.add_argument("--control-dt", type=float, default=0.1, help="control period, sim s (default 0.1)")
    g.add_argument("--physics-dt", type=float, default=1.0 / 240.0, help="physics step, sim s (default 1/240)")
    g.add_argument("--world-every", type=int, default=10, help="publish World at least every N ticks (default 10)")
    g.add_argument(
        "--orchestrator",
        default=os.environ.get(ENV_ORCHESTRATOR, ""),
        metavar="SRC",
        help="serve sim/control and sim/reset only for the session whose header src is SRC; others are "
        f"refused and counted as foreign (default ${ENV_ORCHESTRATOR}, which apprentice run sets to its own "
        "session's, so that it is on no command line; empty: serve anyone)",
    )
    f = ap.add_argument_group("faults (see sim_host/faults.py)")
    f.add_argument("--faults", metavar="FILE.toml", help="fault consequence model")
    f.add_argument("--fault", action="append", metavar="CLASS.KEY=VALUE", help="override, e.g. arm_arm.lock_p=0")
    f.add_argument("--no-faults", action="store_true", help="contacts are reported but have no consequence")
    return ap


def world_robots(args: argparse.Namespace) -> tuple[list[tuple[str, int]], L.Layout]:
    """``--team`` or ``--robots`` in ``--lanes``: the world's (name, lane) pairs and its layout."""
    if args.lanes is not None and not 2 <= args.lanes <= MAX_LANES:
        raise UsageError(f"--lanes {args.lanes}: a world has 2..{MAX_LANES} lanes")
    if args.team:
        robots, lanes = team_robots(args.team, args.lanes)
    else:
        lanes = LANES if args.lanes is None else args.lanes
        robots = parse_robots(args.robots, lanes)
    return robots, L.team_layout(lanes, [lane for _, lane in robots])


def main(args: argparse.Namespace, node: Node, stop: threading.Event) -> int:
    robots, layout = world_robots(args)
    names = {name for name, _ in robots}
    wait_for = tuple(t.strip() for t in args.wait_for.split(",") if t.strip())
    for n in wait_for:
        if n not in names:
            raise UsageError(f"--wait-for: {n!r} is not one of --robots ({', '.join(sorted(names))})")
    if args.tick_timeout <= 0:
        raise UsageError("--tick-timeout must be > 0")
    if args.world_every < 1:
        raise UsageError("--world-every must be >= 1")
    if not 0 <= args.n_debris <= L.MAX_DEBRIS:
        raise UsageError(f"--n-debris must be in 0..{L.MAX_DEBRIS}")
    if args.seed < 0:
        raise UsageError("--seed must be >= 0")
    if args.gui and not os.environ.get("DISPLAY"):
        raise UsageError("--gui needs a display ($DISPLAY is not set); leave it out for DIRECT mode")
    try:
        L.substeps(args.control_dt, args.physics_dt)
    except ValueError as e:
        raise UsageError(f"--control-dt/--physics-dt: {e}") from None
    faults = fault_model(args)
    from .host import HostOptions, SimHost
    from .world import RobotSpec, SimWorld, WorldError

    try:
        world = SimWorld(
            [RobotSpec(n, lane) for n, lane in robots],
            physics_dt=args.physics_dt,
            control_dt=args.control_dt,
            gui=args.gui,
            faults=faults,
            layout=layout,
        )
    except WorldError as e:
        raise UsageError(str(e)) from None
    host: SimHost | None = None
    try:
        world.reset(args.seed, args.n_debris)
        opts = HostOptions(
            tick_timeout=args.tick_timeout,
            realtime=args.realtime,
            world_every=args.world_every,
            wait_for=wait_for,
            autostart=args.autostart,
            n_debris=args.n_debris,
            orchestrator=args.orchestrator,
            secret=os.environ.get(ENV_SECRET, ""),
        )
        host = SimHost(node, world, opts)
        host.run(stop)
    finally:
        world.close()
    if host is not None and host.conflict:
        print(f"sim_host: {host.conflict}", file=sys.stderr)
        return EXIT_CONFLICT
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(run_service("sim_host", build_parser(), main))
