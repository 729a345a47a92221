"""Base planning with OMPL: SE(2) poses, RRTConnect, a validity-checker callable.

The planner knows nothing of the simulator: it takes ``is_valid(x, y) -> bool``
(for a round base the heading does not matter for collisions), the floor
bounds and a time budget, and returns a :class:`PlanResult`. The controller
builds ``is_valid`` from WorldInfo's boxes inflated by the robot radius
(:mod:`robots.geometry`); tests pass their own.

OMPL's random generator is process-wide: call :func:`seed_ompl` once before
the first plan for a reproducible sequence of plans.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from .geometry import wrap_angle

Validity = Callable[[float, float], bool]
Pose = tuple[float, float, float]

DEFAULT_TIME_BUDGET = 0.1
"""Seconds of planning per call (RRTConnect usually stops far earlier)."""

_seeded = False


def seed_ompl(seed: int) -> None:
    """Seed OMPL's process-wide generator (effective only before the first plan)."""
    global _seeded
    if not _seeded:
        ou.RNG.setSeed(int(seed) & 0x7FFFFFFF or 1)
        _seeded = True


def quiet_ompl() -> None:
    """Only warnings and errors from OMPL's logger."""
    ou.setLogLevel(ou.LOG_WARN)


@dataclass(frozen=True)
class PlanResult:
    """Outcome of one planning call.

    ``path[i] = (x, y, yaw)`` are the interpolated states from start to goal
    (empty on failure); ``status`` is OMPL's status name or a precheck
    failure (``invalid_start``, ``invalid_goal``).
    """

    ok: bool
    status: str
    path: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    plan_s: float = 0.0
    length: float = 0.0
    detail: str = ""


@dataclass(frozen=True, slots=True)
class PlannerConfig:
    """Time budget (s), collision-check resolution (m) and interpolation step (m)."""

    time_budget: float = DEFAULT_TIME_BUDGET
    check_resolution: float = 0.01
    step: float = 0.05


def plan_base(
    start: Sequence[float],
    goal: Sequence[float],
    is_valid: Validity,
    bounds: Sequence[float],
    config: PlannerConfig = PlannerConfig(),
) -> PlanResult:
    """An SE(2) path from ``start`` to ``goal`` (x, y, yaw) with RRTConnect.

    Fails fast and clearly: a start or goal that ``is_valid`` refuses is
    reported without planning; an unreachable goal ends when the time budget
    runs out (status ``TIMEOUT`` or an approximate solution, both failures).
    The solution is simplified to convergence (deterministic for a seed, unlike a
    simplification budget in wall time), interpolated every ``config.step``
    metres and every interpolated state is checked again with ``is_valid``.
    """
    t0 = time.perf_counter()
    xmin, xmax, ymin, ymax = (float(v) for v in bounds)
    sx, sy, syaw = (float(v) for v in start)
    gx, gy, gyaw = (float(v) for v in goal)
    syaw, gyaw = wrap_angle(syaw), wrap_angle(gyaw)  # OMPL's SO(2) bounds are [-pi, pi)
    for what, x, y in (("start", sx, sy), ("goal", gx, gy)):
        if not (xmin <= x <= xmax and ymin <= y <= ymax):
            status = f"invalid_{what}"
            return PlanResult(
                False, status, plan_s=time.perf_counter() - t0, detail=f"{what} {x:.3f},{y:.3f} is off the map"
            )
    if not is_valid(sx, sy):
        return PlanResult(
            False, "invalid_start", plan_s=time.perf_counter() - t0, detail=f"start {sx:.3f},{sy:.3f} is in collision"
        )
    if not is_valid(gx, gy):
        return PlanResult(
            False, "invalid_goal", plan_s=time.perf_counter() - t0, detail=f"goal {gx:.3f},{gy:.3f} is in collision"
        )
    return _solve(sx, sy, syaw, gx, gy, gyaw, is_valid, (xmin, xmax, ymin, ymax), config, t0)


def _solve(
    sx: float,
    sy: float,
    syaw: float,
    gx: float,
    gy: float,
    gyaw: float,
    is_valid: Validity,
    bounds: tuple[float, float, float, float],
    config: PlannerConfig,
    t0: float,
) -> PlanResult:
    # Every OMPL object lives in this frame only (nanobind frees them on return).
    xmin, xmax, ymin, ymax = bounds
    space = ob.SE2StateSpace()
    rb = ob.RealVectorBounds(2)
    rb.setLow(0, xmin)
    rb.setHigh(0, xmax)
    rb.setLow(1, ymin)
    rb.setHigh(1, ymax)
    space.setBounds(rb)
    space.setLongestValidSegmentFraction(max(config.check_resolution / space.getMaximumExtent(), 1e-4))
    ss = og.SimpleSetup(space)
    ss.setStateValidityChecker(lambda s: bool(is_valid(s.getX(), s.getY())))
    start = space.allocState()
    start.setX(sx)
    start.setY(sy)
    start.setYaw(syaw)
    goal = space.allocState()
    goal.setX(gx)
    goal.setY(gy)
    goal.setYaw(gyaw)
    ss.setStartAndGoalStates(start, goal)
    ss.setPlanner(og.RRTConnect(ss.getSpaceInformation()))
    status = ss.solve(config.time_budget)
    name = status.asString()
    if not ss.haveExactSolutionPath():
        return PlanResult(
            False,
            name,
            plan_s=time.perf_counter() - t0,
            detail=f"no path to {gx:.3f},{gy:.3f} within {config.time_budget:g} s ({name})",
        )
    path = ss.getSolutionPath()
    # Simplified to convergence, not for a wall-clock budget: a budget would make the path,
    # and every run after it, depend on how busy the machine was.
    ss.getPathSimplifier().simplifyMax(path)
    way = np.array(
        [
            (path.getState(i).getX(), path.getState(i).getY(), path.getState(i).getYaw())
            for i in range(path.getStateCount())
        ]
    )
    pts = resample(way, config.step)
    length = float(np.sum(np.hypot(*np.diff(pts[:, :2], axis=0).T)))
    bad = [i for i, p in enumerate(pts) if not is_valid(float(p[0]), float(p[1]))]
    if bad:
        return PlanResult(
            False,
            "invalid_path",
            plan_s=time.perf_counter() - t0,
            detail=f"{len(bad)} interpolated state(s) in collision after simplification",
        )
    return PlanResult(True, name, pts, time.perf_counter() - t0, length)


def resample(way: np.ndarray, step: float) -> np.ndarray:
    """Points every <= ``step`` metres along the straight xy segments of ``way[i] = (x, y, yaw)``.

    SE(2) edges are straight in xy (OMPL checked them so), so the samples lie
    on checked motions. Each sample's yaw is the heading of its segment; the
    last keeps the goal's yaw.
    """
    out = [way[0]]
    for a, b in itertools.pairwise(way):
        d = math.hypot(b[0] - a[0], b[1] - a[1])
        n = max(1, math.ceil(d / step))
        heading = math.atan2(b[1] - a[1], b[0] - a[0]) if d > 1e-9 else a[2]
        for k in range(1, n + 1):
            u = k / n
            out.append(np.array([a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1]), heading]))
    pts = np.array(out)
    pts[-1, 2] = way[-1, 2]
    return pts


class MapPlanner:
    """Plans on one static map for one base, with a small cache of plans.

    ``is_valid`` is the map's clearance against ``radius + margin``; a start
    or goal refused by it (a base pushed against an obstacle, a station pose
    close to its island) is planned again with the tighter ``radius *
    tight_factor``. A plan is reused when the same goal is asked for from
    within ``reuse_within`` metres of a cached start (its first state is
    replaced by the actual start).
    """

    def __init__(
        self,
        is_valid: Validity,
        tight_valid: Validity,
        bounds: Sequence[float],
        config: PlannerConfig = PlannerConfig(),
        *,
        reuse_within: float = 0.05,
        cache_size: int = 64,
    ) -> None:
        self.is_valid = is_valid
        self.tight_valid = tight_valid
        self.bounds = tuple(float(v) for v in bounds)
        self.config = config
        self.reuse_within = reuse_within
        self.cache_size = cache_size
        self._cache: dict[tuple[float, float, float], list[np.ndarray]] = {}
        self.stats = {"plans": 0, "cache_hits": 0, "failures": 0, "tight": 0}

    def __call__(self, start: Sequence[float], goal: Sequence[float]) -> PlanResult:
        key = (round(float(goal[0]), 3), round(float(goal[1]), 3), round(float(goal[2]), 3))
        sx, sy = float(start[0]), float(start[1])
        for path in self._cache.get(key, []):
            if math.hypot(path[0, 0] - sx, path[0, 1] - sy) <= self.reuse_within:
                p = path.copy()
                p[0, :] = (sx, sy, float(start[2]))
                if all(self.is_valid(float(q[0]), float(q[1])) for q in p[:3]):
                    self.stats["cache_hits"] += 1
                    return PlanResult(True, "cached", p, 0.0, float(np.sum(np.hypot(*np.diff(p[:, :2], axis=0).T))))
        self.stats["plans"] += 1
        res = plan_base(start, goal, self.is_valid, self.bounds, self.config)
        if res.status in ("invalid_start", "invalid_goal"):
            self.stats["tight"] += 1
            res = plan_base(start, goal, self.tight_valid, self.bounds, self.config)
        if not res.ok:
            self.stats["failures"] += 1
            return res
        paths = self._cache.setdefault(key, [])
        paths.append(res.path)
        if len(paths) > 4:
            paths.pop(0)
        while len(self._cache) > self.cache_size:
            self._cache.pop(next(iter(self._cache)))
        return res
