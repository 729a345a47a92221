"""Path following for a differential-drive base: regulated pure pursuit, the
fine alignment at a station, localisation noise and a small pose filter.

All of it is per-tick arithmetic on a few numbers; planning is elsewhere
(:mod:`robots.base_planner`). Poses are (x, y, yaw) in the world frame,
metres and radians; commands are (v forward m/s, w yaw rate rad/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import wrap_angle

Pose = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class PursuitConfig:
    """Regulated pure pursuit (Macenski et al. 2023) for a differential drive."""

    lookahead: float = 0.25
    v_max: float = 0.4
    w_max: float = 1.8
    v_min: float = 0.04
    rotate_angle: float = 0.7
    """Turn in place first when the lookahead point is further off the heading (rad)."""
    k_rotate: float = 2.5
    min_radius: float = 0.4
    """Slow down on curves tighter than this radius (m)."""
    slow_distance: float = 0.35
    """Slow down linearly within this distance of the path's end (m)."""
    goal_tolerance: float = 0.03
    window: int = 40
    """Path points searched ahead of the last closest point each tick."""


@dataclass(frozen=True, slots=True)
class PursuitStep:
    v: float
    w: float
    done: bool
    cross_track: float
    """Distance (m) from the robot to the path near its closest point."""
    remaining: float
    """Path length (m) from the closest point to the end, plus the distance to the path."""


class PurePursuit:
    """Follows ``path[i] = (x, y, ...)`` (shape (N, >=2)) from its start to its end."""

    def __init__(self, path: np.ndarray, config: PursuitConfig = PursuitConfig()) -> None:
        pts = np.asarray(path, dtype=float)[:, :2]
        if len(pts) < 2:
            pts = np.vstack([pts, pts]) if len(pts) else np.zeros((2, 2))
        self.path = pts
        self.config = config
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        self._cum = np.concatenate([[0.0], np.cumsum(seg)])
        self.length = float(self._cum[-1])
        self._i = 0

    def _closest(self, x: float, y: float) -> tuple[int, float]:
        """Index of the closest path point in the window ahead, and the cross-track error."""
        lo = self._i
        hi = min(len(self.path), lo + self.config.window)
        d = np.hypot(self.path[lo:hi, 0] - x, self.path[lo:hi, 1] - y)
        i = lo + int(np.argmin(d))
        self._i = i
        # distance to the two segments around point i
        best = float(d[i - lo])
        for j in (i - 1, i):
            if 0 <= j < len(self.path) - 1:
                best = min(best, _seg_dist(x, y, self.path[j], self.path[j + 1]))
        return i, best

    def step(self, x: float, y: float, yaw: float) -> PursuitStep:
        c = self.config
        i, xte = self._closest(x, y)
        gx, gy = self.path[-1]
        dgoal = math.hypot(gx - x, gy - y)
        remaining = float(self.length - self._cum[i]) + xte
        if dgoal < c.goal_tolerance and i >= len(self.path) - 2:
            return PursuitStep(0.0, 0.0, True, xte, dgoal)
        # lookahead point: first path point at least `lookahead` away, else the end
        j = i
        while j < len(self.path) - 1 and math.hypot(self.path[j, 0] - x, self.path[j, 1] - y) < c.lookahead:
            j += 1
        tx, ty = self.path[j]
        dx, dy = tx - x, ty - y
        cy, sy = math.cos(yaw), math.sin(yaw)
        lx = cy * dx + sy * dy
        ly = -sy * dx + cy * dy
        alpha = math.atan2(ly, lx)
        if abs(alpha) > c.rotate_angle:
            w = math.copysign(min(c.w_max, c.k_rotate * abs(alpha)), alpha)
            return PursuitStep(0.0, w, False, xte, remaining)
        d2 = lx * lx + ly * ly
        kappa = 2.0 * ly / d2 if d2 > 1e-9 else 0.0
        v = c.v_max
        if abs(kappa) > 1e-9 and 1.0 / abs(kappa) < c.min_radius:
            v *= (1.0 / abs(kappa)) / c.min_radius
        if remaining < c.slow_distance:
            v *= max(remaining / c.slow_distance, 0.0)
        v = max(v, c.v_min)
        w = v * kappa
        if abs(w) > c.w_max:
            v *= c.w_max / abs(w)
            w = math.copysign(c.w_max, w)
        return PursuitStep(v, w, False, xte, remaining)


def _seg_dist(x: float, y: float, a: np.ndarray, b: np.ndarray) -> float:
    ax, ay = float(a[0]), float(a[1])
    bx, by = float(b[0]), float(b[1])
    vx, vy = bx - ax, by - ay
    n2 = vx * vx + vy * vy
    t = 0.0 if n2 < 1e-12 else min(max(((x - ax) * vx + (y - ay) * vy) / n2, 0.0), 1.0)
    return math.hypot(x - (ax + t * vx), y - (ay + t * vy))


# ---------------------------------------------------------------- fine alignment


@dataclass(frozen=True, slots=True)
class AlignConfig:
    """Rotate to the goal heading, then creep along it onto the exact pose."""

    yaw_tolerance: float = math.radians(2.0)
    position_tolerance: float = 0.015
    k_yaw: float = 2.0
    k_creep: float = 1.5
    w_max: float = 1.5
    w_min: float = 0.08
    v_creep: float = 0.08
    v_min: float = 0.015


class Aligner:
    """The final fine alignment at a station, as the thesis did on top of move_base.

    Turns in place to ``goal[2]`` (the yaw facing the station), then creeps
    forward or back along that heading to cancel the error along it; the
    lateral error is left to the pursuit that got here (its goal tolerance).
    Hysteresis: once a phase is done it is not re-entered for errors below
    twice its tolerance, so noise does not make it chatter.
    """

    def __init__(self, goal: Pose, config: AlignConfig = AlignConfig()) -> None:
        self.goal = goal
        self.config = config
        self._yaw_ok = False

    def errors(self, x: float, y: float, yaw: float) -> tuple[float, float, float]:
        """(along, lateral, yaw) errors of the pose to the goal, in the goal's frame."""
        gx, gy, gyaw = self.goal
        dx, dy = gx - x, gy - y
        c, s = math.cos(gyaw), math.sin(gyaw)
        return (c * dx + s * dy, -s * dx + c * dy, wrap_angle(gyaw - yaw))

    def step(self, x: float, y: float, yaw: float) -> tuple[float, float, bool]:
        """(v, w, done) for this tick."""
        c = self.config
        along, _, eyaw = self.errors(x, y, yaw)
        yaw_band = c.yaw_tolerance * (2.0 if self._yaw_ok else 1.0)
        if abs(eyaw) > yaw_band:
            self._yaw_ok = False
            w = math.copysign(min(c.w_max, max(c.w_min, c.k_yaw * abs(eyaw))), eyaw)
            return (0.0, w, False)
        self._yaw_ok = True
        if abs(along) > c.position_tolerance:
            v = math.copysign(min(c.v_creep, max(c.v_min, c.k_creep * abs(along))), along)
            return (v, c.k_yaw * eyaw, False)
        return (0.0, 0.0, True)


# ---------------------------------------------------------------- localisation


@dataclass(frozen=True, slots=True)
class NoiseConfig:
    """Gaussian localisation noise on the pose the controller sees (σ in m and rad)."""

    sigma_xy: float = 0.01
    sigma_yaw: float = math.radians(0.5)


class Localiser:
    """The controller's pose estimate: the true pose plus seeded Gaussian noise,
    fused with dead reckoning of the commanded velocities (a fixed-gain filter).

    ``measure`` draws the noisy pose a localiser would report; ``update``
    predicts from the last command and blends in the measurement with gain
    ``gain`` (1 = raw measurement). ``reset(seed)`` starts an episode: the
    noise stream restarts from ``(a key drawn from rng, seed)``, so that an
    episode's noise does not depend on how many ticks the episodes before it
    happened to run.
    """

    def __init__(self, noise: NoiseConfig, rng: np.random.Generator, gain: float = 0.35) -> None:
        if not 0.0 < gain <= 1.0:
            raise ValueError(f"filter gain {gain} is not in (0, 1]")
        self.noise = noise
        self.rng = rng
        self.gain = gain
        self.estimate: Pose | None = None
        self._key = int(rng.integers(2**63))

    def reset(self, seed: int | None = None) -> None:
        self.estimate = None
        if seed is not None:
            self.rng = np.random.default_rng([self._key, int(seed)])

    def measure(self, x: float, y: float, yaw: float) -> Pose:
        n = self.noise
        ex, ey = self.rng.normal(0.0, n.sigma_xy, 2) if n.sigma_xy > 0 else (0.0, 0.0)
        eyaw = self.rng.normal(0.0, n.sigma_yaw) if n.sigma_yaw > 0 else 0.0
        return (x + float(ex), y + float(ey), wrap_angle(yaw + float(eyaw)))

    def update(self, measured: Pose, v: float, w: float, dt: float) -> Pose:
        """New estimate from the last command (v, w) over ``dt`` and a measurement."""
        if self.estimate is None:
            self.estimate = measured
            return measured
        x, y, yaw = self.estimate
        mid = yaw + 0.5 * w * dt
        px, py, pyaw = x + v * dt * math.cos(mid), y + v * dt * math.sin(mid), yaw + w * dt
        k = self.gain
        mx, my, myaw = measured
        est = (px + k * (mx - px), py + k * (my - py), wrap_angle(pyaw + k * wrap_angle(myaw - pyaw)))
        self.estimate = est
        return est
