"""The passive observer: watches one robot as a camera would and infers its actions.

``python -m services.observer [--target expert] [--noise-xy M] [--noise-joint RAD] [--seed S]``

Subscribes to the target's ``state`` and to ``sim/world`` (never to its
``skill`` key), discretises every observation to the MDP state (the grid comes
from the ``sim/info`` query), infers actions (:mod:`services.observer.infer`),
and publishes the live ``mdp_state`` and the trajectory so far on
``<ns>/observer/<target>/trajectory`` (``complete=True`` once the robot is done:
table empty, hand empty, and still). The trajectory is also served on request
as a queryable at the same key.
"""

from __future__ import annotations

import argparse
import sys
import threading
from dataclasses import dataclass, field

import numpy as np

from protocols import messages as m
from protocols.codec import Header
from protocols.node import Node, QueryFailed
from protocols.service import EXIT_FAILED, EXIT_OK, run_service, service_parser
from protocols.task import IS_EMPTY, H_NONE, NOOP, Discretiser, Grid, TaskParams, state_index

from .infer import ActionInferrer, Step

MOVING_V = 0.02  # m/s
MOVING_W = 0.05  # rad/s
MOVING_JOINT = 0.005  # rad per observation


@dataclass
class Episode:
    """What the observer knows of the current episode."""

    number: int
    inferrer: ActionInferrer
    complete: bool = False
    last_joints: tuple[float, ...] = ()
    steps_published: int = -1


@dataclass
class Observer:
    """The observer's logic, driven by the subscription callbacks."""

    node: Node
    target: str
    grid: Grid
    params: TaskParams
    noise_xy: float = 0.0
    noise_joint: float = 0.0
    seed: int = 0
    debounce: int = 3
    noop_after: float = 4.0
    colours: dict[int, str] = field(default_factory=dict)
    on_table: int = -1
    world_episode: int = -1
    episode: Episode | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.disc = Discretiser(self.grid)
        k = self.node.keys
        self.pub_state = self.node.publisher(k.mdp_state(self.target))
        self.pub_traj = self.node.publisher(k.trajectory(self.target))

    @property
    def subscriptions(self) -> tuple[str, ...]:
        k = self.node.keys
        return (k.robot_state(self.target), k.world, k.run_phase)

    def start(self) -> None:
        k = self.node.keys
        self.node.subscribe(k.robot_state(self.target), m.RobotState, self.on_state)
        self.node.subscribe(k.world, m.World, self.on_world)
        self.node.subscribe(k.run_phase, m.RunPhase, self.on_phase)
        self.node.queryable(k.trajectory(self.target), None, lambda _k, _r: self.trajectory_msg())

    # ------------------------------------------------------------ callbacks

    def on_world(self, _key: str, _h: Header, w: m.World) -> None:
        with self.lock:
            for d in w.debris:
                self.colours[d.id] = d.colour
            self.on_table = sum(1 for d in w.debris if d.where == "table")
            self.world_episode = w.episode

    def on_phase(self, _key: str, _h: Header, p: m.RunPhase) -> None:
        if p.phase == "expert" and p.status == "done":
            with self.lock:
                ep = self.episode
                if ep is not None and not ep.complete:
                    ep.inferrer.flush()
                    ep.complete = True
                    self._publish_trajectory(ep)

    def on_state(self, _key: str, _h: Header, s: m.RobotState) -> None:
        with self.lock:
            if self.on_table < 0 or self.world_episode != s.episode:
                return  # no world of this episode yet: the table is unknown
            ep = self.episode
            if ep is None or ep.number != s.episode:
                ep = Episode(s.episode, ActionInferrer(self.params, self.debounce, self.noop_after))
                self.episode = ep
            x, y = s.x, s.y
            joints = s.joints
            if self.noise_xy > 0:
                x += float(self.rng.normal(0.0, self.noise_xy))
                y += float(self.rng.normal(0.0, self.noise_xy))
            if self.noise_joint > 0:
                joints = tuple(j + float(self.rng.normal(0.0, self.noise_joint)) for j in joints)
            held = self.colours.get(s.held) if s.held >= 0 else None
            state = self.disc.discretise(x, y, joints, held, self.on_table == 0)
            moving = abs(s.v) > MOVING_V or abs(s.w) > MOVING_W
            if ep.last_joints and len(ep.last_joints) == len(s.joints):
                moving = moving or max(abs(a - b) for a, b in zip(ep.last_joints, s.joints, strict=True)) > MOVING_JOINT
            ep.last_joints = s.joints
            before = ep.inferrer.current
            new_steps = ep.inferrer.observe(state, s.tick, s.sim_time, moving=moving)
            now = ep.inferrer.current
            if now is not None and (now != before or s.tick % 10 == 0):
                self.pub_state.put(
                    m.MdpState(
                        tick=s.tick, sim_time=s.sim_time, target=self.target, state=now,
                        index=state_index(now), episode=ep.number,
                    )
                )
            if new_steps and not ep.complete:
                if self._done(new_steps, now):
                    ep.complete = True
                self._publish_trajectory(ep)

    # ------------------------------------------------------------ helpers

    @staticmethod
    def _done(new_steps: list[Step], now: tuple[int, int, int, int, int] | None) -> bool:
        return (
            now is not None
            and now[4] == IS_EMPTY
            and now[2] == H_NONE
            and any(st.action == NOOP for st in new_steps)
        )

    def trajectory_msg(self) -> m.Trajectory:
        with self.lock:
            ep = self.episode
            if ep is None:
                return m.Trajectory(target=self.target, steps=(), complete=False, episode=0)
            return self._traj(ep)

    def _traj(self, ep: Episode) -> m.Trajectory:
        steps = tuple(
            m.TrajectoryStep(state=st.state, action=st.action_name, tick=st.tick, sim_time=st.sim_time)
            for st in ep.inferrer.steps
        )
        return m.Trajectory(target=self.target, steps=steps, complete=ep.complete, episode=ep.number)

    def _publish_trajectory(self, ep: Episode) -> None:
        self.pub_traj.put(self._traj(ep))
        ep.steps_published = len(ep.inferrer.steps)


def fetch_world_info(node: Node, stop: threading.Event, *, timeout: float = 60.0) -> m.WorldInfo | None:
    """Query sim/info until sim_host answers (or ``stop``/``timeout``)."""
    waited = 0.0
    while not stop.is_set() and waited < timeout:
        try:
            return node.query_one(node.keys.info, None, m.WorldInfo, timeout=2.0)
        except QueryFailed:
            waited += 2.0
            stop.wait(0.2)
    return None


def grid_of(info: m.WorldInfo) -> Grid:
    return Grid(lane_x=info.lane_x, row_y0=info.row_y0, row_spacing=info.row_spacing, station_x=info.station_x)


def build_parser() -> argparse.ArgumentParser:
    p = service_parser("observer", "Watch a robot as a camera would; infer its MDP states and actions.")
    p.add_argument("--target", default="expert", help="robot to watch (default expert)")
    p.add_argument("--noise-xy", type=float, default=0.0, help="observation noise on x, y (m, Gaussian sigma)")
    p.add_argument("--noise-joint", type=float, default=0.0, help="observation noise on arm joints (rad)")
    p.add_argument("--seed", type=int, default=0, help="seed of the observation noise")
    p.add_argument("--debounce", type=int, default=3, help="observations a new state must persist (default 3)")
    p.add_argument("--noop-after", type=float, default=4.0, help="still this long (sim s) counts as a noop")
    p.add_argument("--info-timeout", type=float, default=60.0, help="wait this long for sim/info (s)")
    return p


def main(args: argparse.Namespace, node: Node, stop: threading.Event) -> int:
    for name in ("noise_xy", "noise_joint", "noop_after"):
        if getattr(args, name) < 0:
            print(f"observer: error: --{name.replace('_', '-')} must be >= 0", file=sys.stderr)
            return 2
    if args.debounce < 1:
        print("observer: error: --debounce must be >= 1", file=sys.stderr)
        return 2
    info = fetch_world_info(node, stop, timeout=args.info_timeout)
    if info is None:
        if stop.is_set():
            return EXIT_OK
        node.log.error("no reply from %s within %.0f s: is sim_host running?", node.keys.info, args.info_timeout)
        return EXIT_FAILED
    obs = Observer(
        node, args.target, grid_of(info), TaskParams(),
        noise_xy=args.noise_xy, noise_joint=args.noise_joint, seed=args.seed,
        debounce=args.debounce, noop_after=args.noop_after,
    )
    obs.start()
    node.log.info("watching %s via %s", args.target, ", ".join(obs.subscriptions))
    node.ready()
    stop.wait()
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(run_service("observer", build_parser(), main))
