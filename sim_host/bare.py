"""``python -m sim_host.bare --seconds S [--json]``: bare PyBullet stepping of the sim_host world.

The same :class:`~sim_host.world.SimWorld` as ``python -m sim_host`` (same
bodies, ``physics_dt``, ``control_dt``, contact checks and debris
bookkeeping), its robots active (or, with ``--active``, only those named; the
others parked outside the walls as in the expert phase) and commanded by a
canned pattern instead of controllers over Zenoh: each drives back and forth along its
start lane (v = -0.3 sin(2 pi t / 8) m/s, a gentle yaw wiggle) while its arm
swings between the rest pose and a reach over the table side and its gripper
opens and closes. ``bench sim`` divides the full stack's RTF by this one,
measured in the same run.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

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


def measure(
    seconds: float,
    *,
    physics_dt: float = 1.0 / 240.0,
    control_dt: float = 0.1,
    robots: str = "expert,learner",
    active: str = "",
    seed: int = 0,
) -> dict[str, float | int | str]:
    """Step the world for ``seconds`` of sim time; returns the figures.

    ``active`` names the robots that take part (comma separated; default all).
    """
    specs = []
    for name in robots.split(","):
        lane = {"expert": 3, "learner": 2}.get(name, 1)
        specs.append(RobotSpec(name, lane))
    names = {s.name for s in specs}
    act = [a for a in active.split(",") if a] or sorted(names)
    for a in act:
        if a not in names:
            raise WorldError(f"--active: {a!r} is not one of --robots")
    starts = [Start(s.name, s.lane, 6) for s in specs if s.name in act]
    with SimWorld(specs, physics_dt=physics_dt, control_dt=control_dt) as world:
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_host.bare", description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="sim seconds to step (default 60)")
    ap.add_argument("--physics-dt", type=float, default=1.0 / 240.0)
    ap.add_argument("--control-dt", type=float, default=0.1)
    ap.add_argument("--robots", default="expert,learner", help="robots of the world (default expert,learner)")
    ap.add_argument("--active", default="", help="robots that take part (default all; others parked)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.seconds <= 0:
        print(f"{ap.prog}: error: --seconds must be > 0", file=sys.stderr)
        return 2
    try:
        fig = measure(
            args.seconds,
            physics_dt=args.physics_dt,
            control_dt=args.control_dt,
            robots=args.robots,
            active=args.active,
            seed=args.seed,
        )
    except WorldError as e:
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
