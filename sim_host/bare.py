"""``python -m sim_host.bare --seconds S [--json]``: bare PyBullet stepping of the sim_host world.

The same :class:`~sim_host.world.SimWorld` as ``python -m sim_host`` (same
bodies, ``physics_dt``, ``control_dt``, contact checks and debris
bookkeeping), its robots active (or, with ``--active``, only those named; the
others parked outside the walls as in the expert phase) and commanded by a
canned pattern instead of controllers over Zenoh: each drives back and forth along its
start lane (v = -0.3 sin(2 pi t / 8) m/s, a gentle yaw wiggle) while its arm
swings between the rest pose and a reach over the table side and its gripper
opens and closes.

With ``--replay FILE`` it steps instead the very motions of a stack run: FILE
is a command script - a stream of protocol messages, each a 4-byte big-endian
length and a payload - in which a ``ResetRequest`` starts an episode and the
``RobotCmd`` messages that follow are the commands its controllers answered,
by tick. Each episode is reset as sim_host resets it and every tick applies
that tick's commands (a robot without one is held, as in lockstep) before
stepping, so the physics, contacts, grasps and debris bookkeeping are those of
the run, less the processes and Zenoh around them. ``bench sim`` writes the
script from the stack's recording, divides the stack's RTF by the replay's
and checks that the replay sorts the same debris at the same sim times.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from protocols.codec import decode, decode_header
from protocols.errors import ProtocolError, UsageError
from protocols.messages import ResetRequest, RobotCmd

from . import layout as L
from .world import RobotSpec, SimWorld, Start, WorldError

REACH_POSE = (0.0, 0.8, 1.1, 0.3)


def canned(k: int, control_dt: float) -> tuple[float, float, tuple[float, ...], float]:
    """(v, w, arm targets, gripper) of the canned pattern at tick ``k``."""
    t = k * control_dt
    v = -0.3 * math.sin(2 * math.pi * t / 8.0)
    w = 0.2 * math.sin(2 * math.pi * t / 4.0)
    s = 0.5 - 0.5 * math.cos(2 * math.pi * t / 6.0)  # 0 .. 1 .. 0 every 6 s
    arm = tuple(r + s * (e - r) for r, e in zip(L.REST_POSE, REACH_POSE, strict=True))
    grip = 1.0 if (int(t / 3.0) % 2 == 0) else 0.0
    return v, w, arm, grip


def _specs(robots: str) -> list[RobotSpec]:
    """The world's robots from ``--robots`` (expert in lane 3, learner in lane 2, others lane 1)."""
    return [RobotSpec(name, {"expert": 3, "learner": 2}.get(name, 1)) for name in robots.split(",")]


def world_of(robots: str, team: str) -> tuple[list[RobotSpec], L.Layout, str]:
    """The robots, layout and robot names of ``--robots`` (today's world) or of ``--team ROLES``
    (its robots, lanes and islands, as ``python -m sim_host --team`` builds it)."""
    if not team:
        return _specs(robots), L.DEFAULT_LAYOUT, robots
    from protocols.team import TeamError, parse_team

    try:
        spec = parse_team(team)
    except TeamError as e:
        raise WorldError(f"--team: {e}") from None
    specs = [RobotSpec(r.name, r.lane) for r in spec.robots]
    return specs, L.team_layout(spec.lanes, [r.lane for r in spec.robots]), ",".join(spec.names)


def measure(
    seconds: float,
    *,
    physics_dt: float = 1.0 / 240.0,
    control_dt: float = 0.1,
    robots: str = "expert,learner",
    active: str = "",
    seed: int = 0,
    team: str = "",
) -> dict[str, float | int | str]:
    """Step the world for ``seconds`` of sim time; returns the figures.

    ``active`` names the robots that take part (comma separated; default all). ``team``: the world
    of a team instead (``--team expert,learner,learner``: its robots, lanes and islands, as
    ``python -m sim_host --team`` builds it)."""
    specs, layout, robots = world_of(robots, team)
    names = {s.name for s in specs}
    act = [a for a in active.split(",") if a] or sorted(names)
    for a in act:
        if a not in names:
            raise WorldError(f"--active: {a!r} is not one of --robots")
    starts = [Start(s.name, s.lane, 6) for s in specs if s.name in act]
    with SimWorld(specs, physics_dt=physics_dt, control_dt=control_dt, layout=layout) as world:
        world.reset(seed, starts=starts)
        ticks = max(1, round(seconds / control_dt))
        t0 = time.perf_counter()
        for k in range(ticks):
            v, w, arm, grip = canned(k, control_dt)
            for s in starts:
                world.command(s.name, v, w, arm, grip)
            world.step()
        wall = time.perf_counter() - t0
        sim_s = world.sim_time
    return {
        "bare_physics_rtf": sim_s / wall,
        "sim_s": sim_s,
        "wall_s": wall,
        "ticks": ticks,
        "physics_dt": physics_dt,
        "control_dt": control_dt,
        "robots": robots,
        "active": ",".join(s.name for s in starts),
        "ms_per_tick": 1000.0 * wall / ticks,
    }


class ScriptError(UsageError, ValueError):
    """A command script that cannot be replayed (the message names the file and the record)."""


@dataclass
class ScriptEpisode:
    reset: ResetRequest
    cmds: dict[tuple[int, str], RobotCmd] = field(default_factory=dict)


def read_script(path: str | Path) -> list[ScriptEpisode]:
    """The episodes of a command script (see the module docstring)."""
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise ScriptError(f"{path}: {e.strerror or e}") from None
    out: list[ScriptEpisode] = []
    pos, n = 0, 0
    while pos < len(data):
        n += 1
        if pos + 4 > len(data):
            raise ScriptError(f"{path}: record {n} is cut short (truncated file?)")
        size = int.from_bytes(data[pos : pos + 4], "big")
        payload = data[pos + 4 : pos + 4 + size]
        if len(payload) != size:
            raise ScriptError(f"{path}: record {n} is cut short (truncated file?)")
        pos += 4 + size
        try:
            schema = decode_header(payload, key=f"record {n}").schema
            if schema == ResetRequest.SCHEMA:
                out.append(ScriptEpisode(decode(payload, ResetRequest, key=f"record {n}")[1]))
                continue
            _, cmd = decode(payload, RobotCmd, key=f"record {n}")
        except ProtocolError as e:
            raise ScriptError(f"{path}: {e}") from None
        if not out:
            raise ScriptError(f"{path}: record {n} is a RobotCmd before any ResetRequest")
        out[-1].cmds[(cmd.tick, cmd.name)] = cmd
    if not out:
        raise ScriptError(f"{path}: no episode in the script")
    return out


def replay(
    path: str | Path,
    *,
    physics_dt: float = 1.0 / 240.0,
    control_dt: float = 0.1,
    robots: str = "expert,learner",
    team: str = "",
) -> dict[str, object]:
    """Step the episodes of a command script; returns the figures and what each episode sorted
    (``team``: in the world of that team)."""
    episodes = read_script(path)
    specs, layout, robots = world_of(robots, team)
    names = [s.name for s in specs]
    for i, ep in enumerate(episodes):
        strangers = sorted({n for _, n in ep.cmds} - set(names))
        if strangers:
            raise ScriptError(f"{path}: episode {i + 1} commands {', '.join(strangers)}, not one of --robots {robots}")
    wall = sim_s = 0.0
    ticks_total = 0
    results = []
    with SimWorld(specs, physics_dt=physics_dt, control_dt=control_dt, layout=layout) as world:
        for ep in episodes:
            req = ep.reset
            world.reset(req.seed, req.n_debris, [Start(r.name, r.lane, r.row, r.active) for r in req.robots])
            ticks = 1 + max((k for k, _ in ep.cmds), default=-1)
            order: list[int] = []
            times: list[float] = []
            cmds = ep.cmds
            t0 = time.perf_counter()
            for k in range(ticks):
                for n in names:
                    c = cmds.get((k, n))
                    if c is None:
                        world.hold(n)
                    else:
                        world.command(n, c.v, c.w, c.arm, c.gripper, c.hold)
                for e in world.step():
                    if e.kind == "sorted":
                        order.append(e.debris)
                        if e.correct:
                            times.append(world.sim_time)
            wall += time.perf_counter() - t0
            sim_s += world.sim_time
            ticks_total += ticks
            results.append({"seed": req.seed, "ticks": ticks, "sorted_order": order, "sim_time_at_sort_s": times})
    return {
        "replay_physics_rtf": sim_s / wall if wall > 0 else 0.0,
        "sim_s": sim_s,
        "wall_s": wall,
        "ticks": ticks_total,
        "ms_per_tick": 1000.0 * wall / max(ticks_total, 1),
        "physics_dt": physics_dt,
        "control_dt": control_dt,
        "episodes": results,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_host.bare", description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="sim seconds to step (default 60)")
    ap.add_argument("--physics-dt", type=float, default=1.0 / 240.0)
    ap.add_argument("--control-dt", type=float, default=0.1)
    ap.add_argument("--robots", default="expert,learner", help="robots of the world (default expert,learner)")
    ap.add_argument("--active", default="", help="robots that take part (default all; others parked)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--team", default="", metavar="ROLES", help="the world of a team (its robots and islands)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument(
        "--replay",
        metavar="FILE",
        default=None,
        help="step the commands of a command script (module docstring) instead of the canned pattern",
    )
    args = ap.parse_args(argv)
    if args.seconds <= 0:
        print(f"{ap.prog}: error: --seconds must be > 0", file=sys.stderr)
        return 2
    fig: Mapping[str, object]
    try:
        if args.replay is not None:
            fig = replay(
                args.replay, physics_dt=args.physics_dt, control_dt=args.control_dt, robots=args.robots, team=args.team
            )
        else:
            fig = measure(
                args.seconds,
                physics_dt=args.physics_dt,
                control_dt=args.control_dt,
                robots=args.robots,
                active=args.active,
                seed=args.seed,
                team=args.team,
            )
    except (WorldError, ScriptError) as e:
        print(f"{ap.prog}: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(fig, sort_keys=True))
    else:
        for k, v in fig.items():
            print(f"{k:>18}  {v:.4g}" if isinstance(v, float) else f"{k:>18}  {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
