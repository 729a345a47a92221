"""Base planning with OMPL: SE(2) poses, RRTConnect, a validity-checker callable.

The planner knows nothing of the simulator: it takes ``is_valid(x, y) -> bool``
(for a round base the heading does not matter for collisions), the floor
bounds and a time budget, and returns a :class:`PlanResult`. The controller
builds ``is_valid`` from WorldInfo's boxes inflated by the robot radius
(:mod:`robots.geometry`); tests pass their own.

Plans are reproducible: OMPL's random generators (one per planner, sampler and
path simplifier, created anew for every plan) take their seeds from one
process-wide seed generator, which :func:`seed_ompl` (re)seeds - the
controller does so at the start of every episode, from the episode's world
seed, so that an episode's plans depend on that seed only, not on what was
planned before. A plan's budget is a number of planner iterations, not wall
time (a wall-clock budget would make the outcome depend on the machine's load);
a generous wall-clock cap only guards against a hang.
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

DEFAULT_MAX_ITERATIONS = 2000
"""RRTConnect iterations per plan: the budget (the lane plans of the task take 2-12, 0.2 ms each;
an unreachable goal uses it all in about 0.2 s)."""
DEFAULT_TIME_BUDGET = 1.0
"""Wall-clock cap per plan (s): a guard against a hang, never reached by a healthy plan. A plan
that reaches it ends early by how busy the machine is, so its outcome is not reproducible."""


def seed_ompl(seed: int) -> None:
    """(Re)seed OMPL's process-wide seed generator: the plans that follow depend on ``seed`` only.

    Every OMPL random generator takes its seed from this one when it is created, and each plan
    creates its own (planner, samplers, simplifier), so reseeding between plans restarts the
    sequence. OMPL logs an error when the seed changes after generators were made, although it
    does reseed (checked by tests/test_robots_planning.py); the log is silenced around the call.
    """
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)
    try:
        ou.RNG.setSeed(int(seed) & 0x7FFFFFFF or 1)
    finally:
        ou.setLogLevel(level)


def episode_seed(*parts: int) -> int:
    """A 31-bit seed, nonzero, mixed from ``parts`` (e.g. a controller's salt and a world seed)."""
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(1)[0]) & 0x7FFFFFFF or 1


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
    capped: bool = False
    """The wall-clock cap ended the planning (not the iteration budget): not reproducible."""


@dataclass(frozen=True, slots=True)
class PlannerConfig:
    """Iteration budget, wall-clock cap (s), collision-check resolution (m) and interpolation step (m)."""

    time_budget: float = DEFAULT_TIME_BUDGET
    check_resolution: float = 0.01
    step: float = 0.05
    max_iterations: int = DEFAULT_MAX_ITERATIONS


class _Budget:
    """OMPL's termination condition: ``max_iterations`` checks (RRTConnect checks once per
    iteration), or the wall-clock cap. ``capped`` says whether the cap ended it."""

    def __init__(self, max_iterations: int, cap_s: float) -> None:
        self.left = max_iterations
        self.until = time.perf_counter() + cap_s
        self.capped = False

    def __call__(self) -> bool:
        self.left -= 1
        if self.left < 0:
            return True
        if time.perf_counter() > self.until:
            self.capped = True
            return True
        return False


def plan_base(
    start: Sequence[float],
    goal: Sequence[float],
    is_valid: Validity,
    bounds: Sequence[float],
    config: PlannerConfig = PlannerConfig(),
) -> PlanResult:
    """An SE(2) path from ``start`` to ``goal`` (x, y, yaw) with RRTConnect.

    Fails fast and clearly: a start or goal that ``is_valid`` refuses is
    reported without planning; an unreachable goal ends when the iteration budget
    runs out (status ``Timeout`` or an approximate solution, both failures).
    A free straight segment is the plan (status ``direct``, no OMPL); otherwise the
    RRTConnect solution is simplified to convergence (deterministic for a seed, unlike a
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
    direct = _direct(sx, sy, syaw, gx, gy, gyaw, is_valid, config)
    if direct is not None:
        return PlanResult(True, "direct", direct, time.perf_counter() - t0, math.hypot(gx - sx, gy - sy))
    return _solve((sx, sy, syaw), (gx, gy, gyaw), is_valid, (xmin, xmax, ymin, ymax), config, t0)


def _direct(
    sx: float, sy: float, syaw: float, gx: float, gy: float, gyaw: float, is_valid: Validity, config: PlannerConfig
) -> np.ndarray | None:
    """The straight segment from start to goal, resampled, if every point of it every
    ``check_resolution`` metres is valid (else None).

    What RRTConnect plus simplification to convergence returns when the segment is free (the
    one-row gotos of the task, nearly all of its plans) - a shortcut to the straight line - at a
    hundredth of the cost (about 80 checks instead of about 4500), and with no randomness."""
    d = math.hypot(gx - sx, gy - sy)
    n = max(1, math.ceil(d / config.check_resolution))
    for k in range(n + 1):
        u = k / n
        if not is_valid(sx + u * (gx - sx), sy + u * (gy - sy)):
            return None
    pts = resample(np.array([(sx, sy, syaw), (gx, gy, gyaw)]), config.step)
    if not all(is_valid(float(p[0]), float(p[1])) for p in pts):
        return None
    return pts


def _solve(
    start_pose: tuple[float, float, float],
    goal_pose: tuple[float, float, float],
    is_valid: Validity,
    bounds: tuple[float, float, float, float],
    config: PlannerConfig,
    t0: float,
) -> PlanResult:
    """RRTConnect from ``start_pose`` to ``goal_pose`` (x, y, yaw) within ``bounds`` (xmin, xmax,
    ymin, ymax), its path simplified to convergence and resampled."""
    # Every OMPL object lives in this frame only (nanobind frees them on return).
    (sx, sy, syaw), (gx, gy, gyaw) = start_pose, goal_pose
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
    budget = _Budget(config.max_iterations, config.time_budget)
    status = ss.solve(ob.PlannerTerminationCondition(budget))
    name = status.asString()
    if not ss.haveExactSolutionPath():
        within = f"{config.max_iterations} iterations"
        if budget.capped:
            within = f"{config.time_budget:g} s (the wall-clock cap)"
        return PlanResult(
            False,
            name,
            plan_s=time.perf_counter() - t0,
            detail=f"no path to {gx:.3f},{gy:.3f} within {within} ({name})",
            capped=budget.capped,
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

    :meth:`new_episode` empties the cache and reseeds OMPL, so that what an episode plans
    depends on its own seed and its own plans, never on an earlier episode's.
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
        self.stats = {"plans": 0, "cache_hits": 0, "failures": 0, "tight": 0, "capped": 0, "episodes": 0}

    def new_episode(self, seed: int) -> None:
        """Forget every cached plan and reseed OMPL with ``seed`` (:func:`seed_ompl`)."""
        self._cache.clear()
        seed_ompl(seed)
        self.stats["episodes"] += 1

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
            self.stats["capped"] += int(res.capped)
            return res
        paths = self._cache.setdefault(key, [])
        paths.append(res.path)
        if len(paths) > 4:
            paths.pop(0)
        while len(self._cache) > self.cache_size:
            self._cache.pop(next(iter(self._cache)))
        return res
