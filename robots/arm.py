"""The arm's kinematics on the controller's own copy of the robot, and joint-space
interpolation.

:class:`ArmModel` loads the robot's URDF text (from WorldInfo) into a private
PyBullet DIRECT client, with the base fixed at the origin, so that the
world frame of that client *is* the robot frame (x forward, z up, origin at
the base link). Inverse kinematics targets the URDF link ``gripper_center``
with ``p.calculateInverseKinematics`` from a few seeds, refined iteratively
and verified by forward kinematics; a target the arm cannot reach within
``tolerance`` is a failed :class:`IkResult`, never a wrong answer.

Joint vectors ``q[i]`` are in the order of ``protocols.task.ARM_JOINTS``
(pan, lift, elbow, wrist), radians.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pybullet as p
from pybullet_utils import bullet_client

from protocols.errors import UsageError
from protocols.task import ARM_EXTENDED_LIFT, ARM_JOINTS

GRASP_LINK = "gripper_center"


class ArmModelError(UsageError, ValueError):
    """The URDF cannot serve as a kinematic copy (missing joints or links)."""


@dataclass(frozen=True, slots=True)
class IkResult:
    """``q`` (4 joints) reaching ``target`` within ``error`` metres; ``ok`` if within tolerance."""

    ok: bool
    q: tuple[float, ...]
    error: float
    target: tuple[float, float, float]


class ArmModel:
    """A kinematic copy of one robot (see the module docstring)."""

    def __init__(self, urdf_text: str, *, tolerance: float = 0.005) -> None:
        self.tolerance = tolerance
        self._client = bullet_client.BulletClient(connection_mode=p.DIRECT)
        fd, path = tempfile.mkstemp(suffix=".urdf", prefix="apprentice_robot_")
        try:
            with os.fdopen(fd, "w") as f:
                f.write(urdf_text)
            try:
                self._body = self._client.loadURDF(path, [0.0, 0.0, 0.0], useFixedBase=True)
            except p.error as e:
                self.close()
                raise ArmModelError(f"cannot load the robot URDF ({e})") from None
        finally:
            os.unlink(path)
        c = self._client
        by_name: dict[str, int] = {}
        links: dict[str, int] = {}
        self._dof: list[int] = []  # joint indices of the movable joints, in IK output order
        lo, hi = [], []
        for j in range(c.getNumJoints(self._body)):
            info = c.getJointInfo(self._body, j)
            by_name[info[1].decode()] = j
            links[info[12].decode()] = j
            if info[2] != p.JOINT_FIXED:
                self._dof.append(j)
                lo.append(float(info[8]))
                hi.append(float(info[9]))
        missing = [n for n in ARM_JOINTS if n not in by_name]
        if missing:
            self.close()
            raise ArmModelError(f"the robot URDF has no joint(s) {missing}")
        if GRASP_LINK not in links:
            self.close()
            raise ArmModelError(f"the robot URDF has no link {GRASP_LINK!r}")
        self._arm = [by_name[n] for n in ARM_JOINTS]
        self._arm_dof = [self._dof.index(j) for j in self._arm]
        self._ee = links[GRASP_LINK]
        self._lo = np.array(lo)
        self._hi = np.array(hi)
        self.limits = np.array([[lo[i], hi[i]] for i in self._arm_dof])
        """limits[i] = (lower, upper) of arm joint i (rad)."""

    # ------------------------------------------------------------ kinematics

    def _set(self, q: Sequence[float]) -> None:
        for j, v in zip(self._arm, q, strict=True):
            self._client.resetJointState(self._body, j, float(v))

    def fk(self, q: Sequence[float]) -> np.ndarray:
        """Position (3,) of gripper_center in the robot frame for arm joints ``q``."""
        self._set(q)
        state = self._client.getLinkState(self._body, self._ee, computeForwardKinematics=True)
        return np.array(state[4], dtype=float)

    def ik(
        self,
        target: Sequence[float],
        *,
        min_lift: float | None = None,
        seeds: Sequence[Sequence[float]] = (),
        iterations: int = 12,
    ) -> IkResult:
        """Arm joints that put gripper_center at ``target`` (robot frame, m).

        ``min_lift`` bounds the shoulder lift from below (an extended pose needs
        ``lift >= ARM_EXTENDED_LIFT``); solutions are clipped to the joint
        limits and verified by FK. Tries each seed, then a few of its own, and
        returns the most accurate valid one.
        """
        tgt = np.asarray(target, dtype=float)
        lo = self._lo.copy()
        hi = self._hi.copy()
        lift_i = self._arm_dof[1]
        if min_lift is not None:
            lo[lift_i] = max(lo[lift_i], float(min_lift))
        ranges = np.maximum(hi - lo, 1e-3)
        pan = math.atan2(tgt[1], tgt[0])
        lift0 = max(0.9, (min_lift or 0.0) + 0.2)
        own = [(pan, lift0, 1.0, 1.0), (pan, lift0 + 0.3, 0.6, 0.6), (pan, lift0, 1.6, 0.2)]
        best: IkResult | None = None
        for seed in [*seeds, *own]:
            q = np.clip(np.asarray(seed, dtype=float), self.limits[:, 0], self.limits[:, 1])
            rest = np.zeros(len(self._dof))
            for k, i in enumerate(self._arm_dof):
                rest[i] = q[k]
            for _ in range(iterations):
                self._set(q)
                sol = self._client.calculateInverseKinematics(
                    self._body,
                    self._ee,
                    tgt.tolist(),
                    lowerLimits=lo.tolist(),
                    upperLimits=hi.tolist(),
                    jointRanges=ranges.tolist(),
                    restPoses=rest.tolist(),
                    maxNumIterations=50,
                    residualThreshold=1e-5,
                )
                q = np.array([sol[i] for i in self._arm_dof])
                q = np.clip(q, self.limits[:, 0], self.limits[:, 1])
                if min_lift is not None:
                    q[1] = max(q[1], float(min_lift))
                err = float(np.linalg.norm(self.fk(q) - tgt))
                if err < self.tolerance * 0.2:
                    break
            err = float(np.linalg.norm(self.fk(q) - tgt))
            res = IkResult(err <= self.tolerance, tuple(float(v) for v in q), err, (tgt[0], tgt[1], tgt[2]))
            if best is None or res.error < best.error:
                best = res
            if res.ok:
                break
        assert best is not None
        return best

    def close(self) -> None:
        try:
            self._client.disconnect()
        except Exception:
            pass

    def __enter__(self) -> ArmModel:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def is_extended(q: Sequence[float]) -> bool:
    """The arm-state rule of protocols.task.arm_state on a joint vector."""
    return float(q[1]) >= ARM_EXTENDED_LIFT


# ---------------------------------------------------------------- interpolation


@dataclass(frozen=True)
class JointTrajectory:
    """A straight line in joint space from ``q0`` to ``q1`` starting at sim time ``t0``,
    timed so that no joint exceeds ``speed`` rad/s; ``at(t)`` gives q(t)."""

    q0: tuple[float, ...]
    q1: tuple[float, ...]
    t0: float
    duration: float

    @staticmethod
    def between(q0: Sequence[float], q1: Sequence[float], t0: float, speed: float) -> JointTrajectory:
        if speed <= 0:
            raise ValueError(f"joint speed {speed} must be positive")
        a = tuple(float(v) for v in q0)
        b = tuple(float(v) for v in q1)
        span = max((abs(y - x) for x, y in zip(a, b, strict=True)), default=0.0)
        return JointTrajectory(a, b, t0, span / speed)

    def at(self, t: float) -> tuple[float, ...]:
        if self.duration <= 0.0:
            return self.q1
        u = min(max((t - self.t0) / self.duration, 0.0), 1.0)
        return tuple(x + u * (y - x) for x, y in zip(self.q0, self.q1, strict=True))

    def finished(self, t: float) -> bool:
        return t >= self.t0 + self.duration
