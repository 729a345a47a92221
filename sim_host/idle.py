"""The ``idle_end`` stop rule: pause when nothing in the world has moved for so long.

A ``start`` request's ``idle_end`` > 0 pauses the clock at the first tick at which no robot has
moved and no debris has changed for ``idle_end`` sim s (an expert that stops early with debris
left). It is a function of the world's state at each tick only, so the tick it pauses at is the
same for the same seed and commands, whatever the machine's load (the orchestrator's own idle
test, from skill reports, ends a phase at whatever tick its pause request reaches the sim).

"Moved" is measured against the last reference pose, not tick to tick: a robot moved when its
base (x, y in m, yaw in rad), an arm joint (rad) or its gripper opening (0..1) differs from the
pose at the last change by more than :data:`MOVE_TOL`; a debris changed when its region
(``where``) changed or it is more than :data:`MOVE_TOL` m from where it was then. A slow creep
therefore counts once it adds up to the tolerance, and a joint that jitters below it under
position control counts as still.
"""

from __future__ import annotations

import operator
from collections.abc import Sequence

from .world import SimWorld

MOVE_TOL = 1e-3
"""What counts as a motion: 1 mm of base or debris, 1 mrad of yaw or joint, 0.1 % of gripper opening."""


def world_pose(world: SimWorld) -> tuple[tuple[float, ...], tuple[str, ...]]:
    """The numbers the rule compares (robots' base, arm and gripper; debris positions) and the debris' regions."""
    nums: list[float] = []
    add = nums.extend
    for r in world.robots.values():
        add((r.x, r.y, r.yaw, r.opening))
        add(r.q[3:7])
    for d in world.debris:
        add(d.pos)
    return tuple(nums), tuple(d.where for d in world.debris)


def moved(a: Sequence[float], b: Sequence[float], tol: float = MOVE_TOL) -> bool:
    """Whether any number differs by more than ``tol`` (or the two differ in length)."""
    if len(a) != len(b):
        return True
    return bool(a) and max(map(abs, map(operator.sub, a, b))) > tol  # (C-level loops: a tick's cost is ~us)


class IdleRule:
    """Sim time since the world last moved (module docstring); ``observe`` it once per tick."""

    def __init__(self) -> None:
        self.idle_end = 0.0
        self._ref: tuple[tuple[float, ...], tuple[str, ...]] | None = None
        self.last_change = 0.0
        """Sim time of the last tick at which something moved (the episode's start until then)."""

    def reset(self) -> None:
        """A new episode: nothing seen yet, the idle time counts from sim time 0."""
        self._ref = None
        self.last_change = 0.0

    def observe(self, world: SimWorld) -> None:
        """Take the world's state at this tick."""
        now = world_pose(world)
        ref = self._ref
        if ref is None:
            self._ref = now
            return
        if now[1] != ref[1] or moved(now[0], ref[0]):
            self._ref = now
            self.last_change = world.sim_time

    def holds(self, sim_time: float) -> bool:
        """Whether the rule is on and nothing has moved for ``idle_end`` sim s by ``sim_time``."""
        return self.idle_end > 0 and sim_time - self.last_change >= self.idle_end - 1e-9
