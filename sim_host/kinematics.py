"""Arm inverse kinematics on a kinematic copy of ``robot.urdf`` (the sandbox's
scripted motions, the reach checks of the tests).

:class:`ArmIK` loads the robot into a PyBullet DIRECT client of its own with
the base fixed at the origin, so that its world frame is the robot frame
(x forward, z up, origin on the floor under the base centre). ``solve``
iterates ``p.calculateInverseKinematics`` (damped least squares) from a seed
and checks the answer by forward kinematics.

Joint vectors are in the order of ``protocols.task.ARM_JOINTS``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import pybullet as p

from protocols.task import ARM_JOINTS

from . import layout as L
from .urdfgen import asset_path

Vec3 = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class IkSolution:
    q: tuple[float, ...]
    """Arm joints (ARM_JOINTS order)."""
    error: float
    """Distance from the target reached by forward kinematics (m)."""
    position: Vec3
    """Where gripper_center ends up, robot frame."""
    pointing: Vec3
    """The gripper's pointing direction (unit vector, robot frame)."""


def to_robot_frame(pose: Sequence[float], point: Sequence[float]) -> Vec3:
    """A world point in the frame of a robot at ``pose`` = (x, y, yaw)."""
    x, y, yaw = pose
    dx, dy = point[0] - x, point[1] - y
    c, s = math.cos(yaw), math.sin(yaw)
    return (c * dx + s * dy, -s * dx + c * dy, float(point[2]))


class ArmIK:
    """Position IK for ``gripper_center`` (see the module docstring)."""

    def __init__(self) -> None:
        self.cid = p.connect(p.DIRECT)
        self.body = p.loadURDF(str(asset_path("robot.urdf")), useFixedBase=True, physicsClientId=self.cid)
        joints: dict[str, int] = {}
        links: dict[str, int] = {}
        for j in range(p.getNumJoints(self.body, physicsClientId=self.cid)):
            info = p.getJointInfo(self.body, j, physicsClientId=self.cid)
            joints[info[1].decode()] = j
            links[info[12].decode()] = j
            p.setCollisionFilterGroupMask(self.body, j, 0, 0, physicsClientId=self.cid)
        self.arm = [joints[n] for n in ARM_JOINTS]
        self.fingers = [joints[n] for n in L.FINGER_JOINTS]
        self.movable = sorted(self.arm + self.fingers)
        self.gc = links[L.GRIPPER_CENTER]

    def fk(self, q: Sequence[float]) -> tuple[Vec3, Vec3]:
        """gripper_center position and pointing direction for arm joints ``q`` (robot frame)."""
        for j, v in zip(self.arm, q, strict=True):
            p.resetJointState(self.body, j, v, physicsClientId=self.cid)
        ls = p.getLinkState(self.body, self.gc, computeForwardKinematics=True, physicsClientId=self.cid)
        m = p.getMatrixFromQuaternion(ls[5])
        return (ls[4][0], ls[4][1], ls[4][2]), (m[2], m[5], m[8])

    def solve(self, target: Sequence[float], seed: Sequence[float] = L.REST_POSE, *, rounds: int = 8) -> IkSolution:
        """Arm joints putting gripper_center at ``target`` (robot frame), within the joint limits."""
        q = [float(v) for v in seed]
        for _ in range(rounds):
            for j, v in zip(self.arm, q, strict=True):
                p.resetJointState(self.body, j, v, physicsClientId=self.cid)
            sol = p.calculateInverseKinematics(
                self.body,
                self.gc,
                list(target),
                maxNumIterations=100,
                residualThreshold=1e-6,
                physicsClientId=self.cid,
            )
            by_joint = dict(zip(self.movable, sol, strict=True))
            q = [min(max(by_joint[j], lo), hi) for j, (lo, hi) in zip(self.arm, L.ARM_LIMITS, strict=True)]
        pos, pointing = self.fk(q)
        return IkSolution(tuple(q), math.dist(pos, target), pos, pointing)

    def close(self) -> None:
        if self.cid >= 0:
            try:
                p.disconnect(physicsClientId=self.cid)
            except p.error:
                pass
            self.cid = -1

    def __enter__(self) -> ArmIK:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
