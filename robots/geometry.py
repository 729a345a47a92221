"""2-D geometry of the static map for base planning: boxes seen from above,
inflated by the robot's footprint radius.

A box (``protocols.messages.Box``: centre, half extents, yaw) blocks the base
when it stands on the floor and reaches into the robot's height band; its
footprint is an oriented rectangle. A base pose is free when the footprint
circle (radius ``r``) around it clears every rectangle by ``r`` and stays
inside the floor bounds shrunk by ``r``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from protocols.messages import Box

FLOOR_TOP = 0.01
"""Boxes whose top is at or below this height (m) are floor mats, not obstacles."""
BASE_HEIGHT = 0.45
"""Boxes whose bottom is above this height (m) pass over the base."""


@dataclass(frozen=True, slots=True)
class Footprint:
    """An oriented rectangle on the floor: centre (cx, cy), half extents, yaw (rad)."""

    name: str
    cx: float
    cy: float
    hx: float
    hy: float
    yaw: float = 0.0

    def distance(self, x: float, y: float) -> float:
        """Distance (m) from point (x, y) to the rectangle; 0 inside it."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        dx, dy = x - self.cx, y - self.cy
        lx = c * dx + s * dy
        ly = -s * dx + c * dy
        ex = max(abs(lx) - self.hx, 0.0)
        ey = max(abs(ly) - self.hy, 0.0)
        return math.hypot(ex, ey)


def footprints(boxes: Sequence[Box]) -> list[Footprint]:
    """The boxes that block a base, as floor rectangles (floor mats and overhangs left out)."""
    out: list[Footprint] = []
    for b in boxes:
        top, bottom = b.z + b.hz, b.z - b.hz
        if top <= FLOOR_TOP or bottom >= BASE_HEIGHT:
            continue
        out.append(Footprint(b.name, b.x, b.y, b.hx, b.hy, b.yaw))
    return out


@dataclass(frozen=True, slots=True)
class StaticMap:
    """The floor a base moves on: bounds (xmin, xmax, ymin, ymax) and obstacle rectangles."""

    bounds: tuple[float, float, float, float]
    obstacles: tuple[Footprint, ...]

    def clearance(self, x: float, y: float) -> float:
        """Distance (m) from (x, y) to the nearest obstacle or floor edge (negative outside)."""
        xmin, xmax, ymin, ymax = self.bounds
        d = min(x - xmin, xmax - x, y - ymin, ymax - y)
        for f in self.obstacles:
            d = min(d, f.distance(x, y))
        return d

    def clearances(self, xy: np.ndarray) -> np.ndarray:
        """clearance() of every row of ``xy`` (shape (N, 2)), shape (N,)."""
        return np.array([self.clearance(float(p[0]), float(p[1])) for p in xy])

    def checker(self, inflation: float) -> Callable[[float, float], bool]:
        """A validity checker: True where the clearance exceeds ``inflation`` (m).

        The test ``clearance(x, y) > inflation``, but OMPL calls it thousands of
        times per plan, so it is written for speed: each rectangle's rotation
        is computed once, the test is on squared distances (no square root)
        and it returns at the first rectangle that is too close.
        """
        xmin, xmax, ymin, ymax = self.bounds
        lo_x, hi_x, lo_y, hi_y = xmin + inflation, xmax - inflation, ymin + inflation, ymax - inflation
        r2 = inflation * inflation
        rects = tuple(
            (f.cx, f.cy, math.cos(f.yaw), math.sin(f.yaw), f.hx, f.hy) for f in self.obstacles
        )  # fmt: skip

        def ok(x: float, y: float) -> bool:
            if not (lo_x < x < hi_x and lo_y < y < hi_y):
                return False
            for cx, cy, c, s, hx, hy in rects:
                dx = x - cx
                dy = y - cy
                ex = abs(c * dx + s * dy) - hx
                ey = abs(c * dy - s * dx) - hy
                if ex <= 0.0:
                    if ey <= 0.0 or ey * ey <= r2:
                        return False
                elif ey <= 0.0:
                    if ex * ex <= r2:
                        return False
                elif ex * ex + ey * ey <= r2:
                    return False
            return True

        return ok


def static_map(boxes: Sequence[Box], bounds: Sequence[float]) -> StaticMap:
    """StaticMap from WorldInfo's obstacles and bounds (xmin, xmax, ymin, ymax)."""
    if len(bounds) != 4:
        raise ValueError(f"bounds needs 4 numbers (xmin, xmax, ymin, ymax), got {len(bounds)}")
    xmin, xmax, ymin, ymax = (float(v) for v in bounds)
    if not (xmin < xmax and ymin < ymax):
        raise ValueError(f"bounds {tuple(bounds)} are empty")
    return StaticMap((xmin, xmax, ymin, ymax), tuple(footprints(boxes)))


def wrap_angle(a: float) -> float:
    """``a`` wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi
