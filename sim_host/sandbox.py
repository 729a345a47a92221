"""``python -m sim_host.sandbox --worker NAME``: sampled interaction episodes in PyBullet.

A sandbox worker serves ``SandboxRequest`` queries on ``<ns>/sim/sandbox/NAME``
and declares the token ``<ns>/alive/sandbox/NAME`` (docs/interfaces.md,
"Sandbox workers"). Several workers are separate processes, each with its
own world; clients find them by their tokens.

One episode (:meth:`Sandbox.run`):

1. **Build the start state physically** in a freshly rebuilt world (so the
   same request and seed give the same episode): each robot at its (lane,
   row) cell facing the station islands, its arm at the rest pose (closed)
   or reaching over the nearest table ball / above the station (extended),
   a ball of the right colour in its gripper if its hand holds one, and -
   unless the table is empty - ``n`` balls on seeded table slots with seeded
   colours, where ``n = 1`` with probability 1/12 (so one pickup empties the
   table about as often as in the designer model) and uniform in 2..12
   otherwise.
2. **Per step** the expert plays ``expert_policy[state_index(its own state)]``
   and the learner its next action, together, as scripted motions
   (joint-space interpolation at 1.2 rad/s to canonical targets solved by IK
   in the worker's own kinematic copy):

   * ``extend`` - reach 6 cm above the nearest table ball (at the pickup
     row), else 12 cm above the station's top (the table's or a bin's rim);
   * ``pickup`` - at the pickup row with the arm extended, an empty hand and
     balls on the table: descend onto the ball, close, lift back (the grasp
     is the simulator's rule: closing within 4 cm of a ball); else nothing;
   * ``close`` - back to the rest pose;  ``drop`` - open the gripper;
   * ``goto_*`` - with the arm closed and not yet at the station's row, slide
     the base one row (0.8 m) toward it (a scripted shortcut of the
     differential drive); else nothing;   ``noop`` - stay 0.5 s.

   A step ends when both motions are done and 0.2 s have settled (at most
   8 s). A contact between the two robots' links during the step is a
   ``collision``; the episode ends there. ``next_state`` is the
   discretisation (protocols.task.Discretiser) of the physical result.
3. The episode ends at the first collision or after the last learner action.
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import zenoh

from protocols.codec import decode, encode
from protocols.errors import ProtocolError
from protocols.messages import SandboxReply, SandboxRequest, SandboxStep
from protocols.node import Node
from protocols.service import EXIT_OK, UsageError, run_service, service_parser
from protocols.task import (
    ACTIONS,
    ARM_EXTENDED,
    ARM_EXTENDED_LIFT,
    GOTO_GREEN,
    GOTO_PICKUP,
    GOTO_RED,
    H_NONE,
    H_RED,
    IS_EMPTY,
    N_ACTIONS,
    N_STATES,
    Discretiser,
    arm_state,
    check_state,
    split_joint,
    state_index,
)

from . import layout as L
from .faults import FaultModel
from .kinematics import ArmIK, to_robot_frame
from .world import RobotSpec, SimWorld, Start

log = logging.getLogger("apprentice.sandbox")

ROBOTS = ("expert", "learner")
ARM_SPEED = 1.2
"""rad/s of the scripted joint-space interpolation."""
SLIDE_SPEED = 0.4
PRE_GRASP_Z = 0.06
ABOVE_RIM_Z = 0.12
STEP_LIMIT_S = 8.0
SETTLE_S = 0.2
GRIP_S = 0.5
NOOP_S = 0.5


class SandboxError(UsageError, ValueError):
    """A request that cannot be run (bad start state, policy or action); names the field."""


@dataclass
class Phase:
    """One piece of a scripted motion."""

    arm: tuple[float, ...] | None = None
    grip: float | None = None
    slide_to_y: float | None = None
    min_s: float = 0.0


@dataclass
class _Motion:
    phases: list[Phase]
    index: int = 0
    t0: float = 0.0
    q0: tuple[float, ...] = ()
    duration: float = 0.0
    started: bool = False
    done: bool = False


class Sandbox:
    """The physics sampler of one worker process (no Zenoh here; see :func:`main`)."""

    def __init__(self, *, physics_dt: float = 1.0 / 240.0, control_dt: float = 0.1, name: str = "") -> None:
        self.name = name
        self.world = SimWorld(
            [RobotSpec("expert", 3), RobotSpec("learner", 2)],
            physics_dt=physics_dt,
            control_dt=control_dt,
            faults=FaultModel(enabled=False),
        )
        self.ik = ArmIK()
        self.disc = Discretiser(self.world.layout.grid)
        self.layout = self.world.layout
        self._target_ball: dict[str, int] = {}
        self._ik_cache: dict[tuple[int, ...], tuple[float, ...]] = {}
        self.episodes = 0

    def close(self) -> None:
        self.world.close()
        self.ik.close()

    # ------------------------------------------------------------ validation

    @staticmethod
    def check(req: SandboxRequest) -> tuple[tuple[int, ...], bytes, list[str]]:
        if len(req.start) != 9:
            raise SandboxError(f"start: a joint state has 9 variables, got {len(req.start)}")
        se, sl = split_joint(req.start)
        for who, s in (("expert", se), ("learner", sl)):
            try:
                check_state(s)
            except ValueError as e:
                raise SandboxError(f"start ({who}): {e}") from None
        if len(req.expert_policy) != N_STATES:
            raise SandboxError(f"expert_policy: needs {N_STATES} action indices, got {len(req.expert_policy)}")
        bad = [i for i, a in enumerate(req.expert_policy) if a >= N_ACTIONS]
        if bad:
            raise SandboxError(f"expert_policy[{bad[0]}]={req.expert_policy[bad[0]]} is not an action index")
        for i, a in enumerate(req.learner_actions):
            if a not in ACTIONS:
                raise SandboxError(f"learner_actions[{i}]={a!r} is not one of {list(ACTIONS)}")
        return tuple(int(v) for v in req.start), bytes(req.expert_policy), list(req.learner_actions)

    # ------------------------------------------------------------ episode

    def run(self, req: SandboxRequest) -> SandboxReply:
        t0 = time.perf_counter()
        start, policy, actions = self.check(req)
        rng = np.random.default_rng([req.seed, 0x5A4D])
        self._build(start, rng)
        steps: list[SandboxStep] = []
        state = start
        for a_l in actions:
            s_e, _ = split_joint(state)
            a_e = ACTIONS[policy[state_index(s_e)]]
            collision = self._play({"expert": a_e, "learner": a_l}, state)
            nxt = self.discretise()
            steps.append(
                SandboxStep(state=state, expert_action=a_e, learner_action=a_l, next_state=nxt, collision=collision)
            )
            if collision:
                break
            state = nxt
        self.episodes += 1
        return SandboxReply(steps=tuple(steps), worker=self.name, wall_s=time.perf_counter() - t0)

    def _build(self, start: Sequence[int], rng: np.random.Generator) -> None:
        w = self.world
        s_e, s_l = split_joint(start)
        w.reset(0, n_debris=0, starts=[Start("expert", s_e[0], s_e[1]), Start("learner", s_l[0], s_l[1])])
        if start[8] != IS_EMPTY:
            n_slots = len(self.layout.debris_slots())
            n = 1 if rng.random() < 1.0 / n_slots else int(rng.integers(2, n_slots + 1))
            slots = rng.choice(n_slots, size=n, replace=False)
            for sl in slots:
                w.add_debris("red" if rng.random() < 0.5 else "green", self.layout.debris_slots()[int(sl)])
        self._target_ball = {}
        for name, s in zip(ROBOTS, (s_e, s_l), strict=True):
            pose = self.layout.station_pose(s[0], s[1])
            arm = self._extend_q(name, pose) if s[3] == ARM_EXTENDED else L.REST_POSE
            w.teleport(name, pose, arm, 0.0 if s[2] != H_NONE else 1.0)
        for name, s in zip(ROBOTS, (s_e, s_l), strict=True):
            if s[2] != H_NONE:
                w.give_ball(name, "red" if s[2] == H_RED else "green")

    def discretise(self) -> tuple[int, ...]:
        w = self.world
        empty = w.table_empty()
        parts: list[int] = []
        for name in ROBOTS:
            r = w.robots[name]
            colour = w.debris[r.held].colour if r.held >= 0 else None
            s = self.disc.discretise(r.x, r.y, r.q[3:7], colour, empty)
            parts.extend(s[:4])
        return (*parts, IS_EMPTY if empty else 0)

    # ------------------------------------------------------------ targets

    def _ik(self, pose: Sequence[float], point: Sequence[float], seed: Sequence[float]) -> tuple[float, ...]:
        key = tuple(round(v * 1000) for v in (*pose, *point))
        q = self._ik_cache.get(key)
        if q is None:
            q = self.ik.solve(to_robot_frame(pose, point), seed).q
            if len(self._ik_cache) < 20000:
                self._ik_cache[key] = q
        return q

    def _nearest_ball(self, name: str) -> int:
        w = self.world
        r = w.robots[name]
        best, best_d = -1, math.inf
        for d in w.debris:
            if d.where != "table":
                continue
            dist = math.hypot(d.pos[0] - r.x, d.pos[1] - r.y)
            if dist < best_d:
                best, best_d = d.id, dist
        return best

    def _at_pickup(self, name: str) -> bool:
        r = self.world.robots[name]
        return self.layout.grid.row_of(r.y) == self.layout.params.pickup_row

    def _extend_q(self, name: str, pose: Sequence[float]) -> tuple[float, ...]:
        """Reach over the nearest table ball (pickup row) or above the station's rim."""
        w = self.world
        ball = self._nearest_ball(name) if self._at_pickup(name) else -1
        if ball >= 0:
            self._target_ball[name] = ball
            bx, by, bz = w.debris[ball].pos
            q = self._ik(pose, (bx, by, bz + PRE_GRASP_Z), L.REST_POSE)
        else:
            row = self.layout.grid.row_of(pose[1])
            row_y = self.layout.grid.row_y0 + (row - 1) * self.layout.grid.row_spacing
            top = L.TABLE_TOP if row == self.layout.params.pickup_row else L.BIN_RIM
            q = self._ik(pose, (self.layout.grid.station_x, row_y, top + ABOVE_RIM_Z), L.REST_POSE)
        if q[1] < ARM_EXTENDED_LIFT:  # an extended arm leans forward (protocols.task.arm_state)
            q = (q[0], ARM_EXTENDED_LIFT + 0.1, *q[2:])
        return q

    def _motion(self, name: str, action: str) -> _Motion:
        w = self.world
        r = w.robots[name]
        pose = (r.x, r.y, r.yaw)
        extended = arm_state(r.q[3:7]) == ARM_EXTENDED
        if action == "extend":
            return _Motion([Phase(arm=self._extend_q(name, pose))])
        if action == "close":
            return _Motion([Phase(arm=L.REST_POSE)])
        if action == "drop":
            return _Motion([Phase(grip=1.0, min_s=GRIP_S)])
        if action == "pickup":
            if not (self._at_pickup(name) and extended and r.held < 0):
                return _Motion([Phase(min_s=NOOP_S)])
            ball = self._target_ball.get(name, -1)
            if ball < 0 or w.debris[ball].where != "table":
                ball = self._nearest_ball(name)
            if ball < 0:
                return _Motion([Phase(min_s=NOOP_S)])
            bx, by, bz = w.debris[ball].pos
            at = self._ik(pose, (bx, by, bz), r.q[3:7])
            above = self._ik(pose, (bx, by, bz + PRE_GRASP_Z), at)
            return _Motion([Phase(arm=at, grip=1.0), Phase(grip=0.0, min_s=GRIP_S), Phase(arm=above)])
        if action in ("goto_pickup", "goto_red", "goto_green"):
            a = {"goto_pickup": GOTO_PICKUP, "goto_red": GOTO_RED, "goto_green": GOTO_GREEN}[action]
            row = self.layout.grid.row_of(r.y)
            goal = self.layout.params.station_row(a)
            if extended or row == goal:
                return _Motion([Phase(min_s=NOOP_S)])
            step = 1 if goal > row else -1
            y = self.layout.grid.row_y0 + (row - 1 + step) * self.layout.grid.row_spacing
            return _Motion([Phase(slide_to_y=y)])
        return _Motion([Phase(min_s=NOOP_S)])  # noop

    # ------------------------------------------------------------ playing

    def _play(self, actions: dict[str, str], state: Sequence[int]) -> bool:
        """Run both robots' motions together; True at the first robot-robot contact."""
        w = self.world
        motions = {n: self._motion(n, actions[n]) for n in ROBOTS}
        t_start = w.sim_time
        settle_until = -1.0
        while w.sim_time - t_start < STEP_LIMIT_S:
            for n in ROBOTS:
                self._drive(n, motions[n])
            events = w.step()
            if any(e.kind == "contact" for e in events):
                return True
            if all(m.done for m in motions.values()):
                if settle_until < 0:
                    settle_until = w.sim_time + SETTLE_S
                elif w.sim_time >= settle_until - 1e-9:
                    break
        del state
        return False

    def _drive(self, name: str, m: _Motion) -> None:
        w = self.world
        r = w.robots[name]
        now = w.sim_time
        if m.done:
            w.command(name, 0.0, 0.0)
            return
        ph = m.phases[m.index]
        if not m.started:
            m.started, m.t0 = True, now
            m.q0 = tuple(r.q[3:7])
            if ph.arm is not None:
                m.duration = max(0.3, max(abs(a - b) for a, b in zip(ph.arm, m.q0, strict=True)) / ARM_SPEED)
            else:
                m.duration = 0.0
        t = now - m.t0
        arm: tuple[float, ...] = ()
        if ph.arm is not None:
            s = min(1.0, t / m.duration) if m.duration > 0 else 1.0
            arm = tuple(a0 + s * (a1 - a0) for a0, a1 in zip(m.q0, ph.arm, strict=True))
        w.command(name, 0.0, 0.0, arm, -1.0 if ph.grip is None else ph.grip)
        finished = t >= max(ph.min_s, m.duration)
        if ph.grip is not None and abs(r.opening - ph.grip) > 0.05 and t < ph.min_s + 1.0:
            finished = False
        if ph.slide_to_y is not None:
            err = ph.slide_to_y - r.y
            if abs(err) > 0.01:
                w.slide(name, 0.0, max(-SLIDE_SPEED, min(SLIDE_SPEED, err / w.control_dt)))
                finished = False
        if finished:
            m.index += 1
            m.started = False
            if m.index >= len(m.phases):
                m.done = True


# ---------------------------------------------------------------- process


def build_parser() -> argparse.ArgumentParser:
    ap = service_parser("python -m sim_host.sandbox", "PyBullet sandbox worker: sampled interaction episodes")
    ap.add_argument("--worker", required=True, help="worker name (key chunk): sim/sandbox/NAME")
    ap.add_argument("--physics-dt", type=float, default=1.0 / 240.0)
    ap.add_argument("--control-dt", type=float, default=0.1)
    return ap


def main(args: argparse.Namespace, node: Node, stop: threading.Event) -> int:
    keys = node.keys
    try:
        key = keys.sandbox(args.worker)
    except ValueError as e:
        raise UsageError(f"--worker: {e}") from None
    sandbox = Sandbox(physics_dt=args.physics_dt, control_dt=args.control_dt, name=args.worker)
    inbox: queue.Queue[tuple[zenoh.Query, SandboxRequest]] = queue.Queue()

    def on_query(q: zenoh.Query) -> None:
        k = str(q.key_expr)
        try:
            payload = q.payload.to_bytes() if q.payload is not None else b""
            _, req = decode(payload, SandboxRequest, key=k)
        except ProtocolError as e:
            node.bad.record(e)
            q.reply_err(str(e).encode())
            return
        inbox.put((q, req))  # the episode runs on the main thread (PyBullet is single-threaded)

    qable = node.session.declare_queryable(key, on_query, complete=True)
    node.declare_token(keys.alive_sandbox(args.worker))
    node.ready()
    log.info("sandbox worker %s serving %s", args.worker, key)
    served = 0
    t_busy = 0.0
    try:
        while not stop.is_set():
            try:
                q, req = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            t0 = time.perf_counter()
            try:
                reply = sandbox.run(req)
            except SandboxError as e:
                node.bad.record(ProtocolError(str(e), key=key, schema=SandboxRequest.SCHEMA))
                q.reply_err(f"{key}: {e}".encode())
            except Exception as e:  # never a dead worker
                log.exception("episode failed")
                q.reply_err(f"{key}: {type(e).__name__}: {e}".encode())
            else:
                q.reply(key, encode(reply, stamp_ns=time.time_ns(), src=node.src))
            finally:
                del q
            served += 1
            t_busy += time.perf_counter() - t0
    finally:
        qable.undeclare()
        log.info("served %d episodes (%.1f episodes/s busy)", served, served / t_busy if t_busy else 0.0)
        sandbox.close()
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(run_service("sandbox", build_parser(), main))
