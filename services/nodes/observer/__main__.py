"""The passive observer: watches one robot as a camera would and infers its actions.

``python -m services.nodes.observer [--target expert] [--noise-xy M] [--noise-joint RAD] [--seed S]
[--noop-after S] [--idle-after S] [--max-sorts N]``

Subscribes to the clock, the target's ``state`` and ``sim/world`` (never to its
``skill`` key), discretises every observation to the MDP state (the grid comes
from the ``sim/info`` query), infers actions (:mod:`services.nodes.observer.infer`),
and publishes the live ``mdp_state`` and the trajectory so far on
``<ns>/observer/<target>/trajectory``. The trajectory is also served on request
as a queryable at the same key.

The observer takes part in the lockstep as a controller does (docs/interfaces.md, "Time"): it
declares ``<ns>/alive/observer/<target>``, and sim_host waits every tick for its estimate. Per
``Clock(tick=k)`` it waits for the target's ``RobotState(tick=k)`` and the ``World`` the clock
names (``world_tick``) - samples of different keys arrive in any order - then publishes exactly
one ``MdpState(tick=k)``: the state it infers after that observation (``state=()`` while it has
none yet: before the debounce has settled on a first state). So the estimate of tick ``k`` is a
function of the episode's observations up to ``k``, fixed before the tick completes, and a learner
that acts on the estimate of ``k - 1`` at tick ``k`` acts on the same estimate in every run.

Each trajectory says how it ended (``Trajectory.end``, :mod:`services.nodes.observer.watch`), with
``complete=True`` from then on and no more steps:

* ``finished`` - table empty, hand empty, and still for a noop;
* ``idle`` - no action (no motion, no change of state) for ``--idle-after`` sim s with debris
  left on the table or in hand; the noops the camera saw are its last steps;
* ``window`` - the observation window closed while the robot went on: the orchestrator ended
  the expert phase on ``run/phase`` first (``finished`` instead when the table and the hand
  were empty by then), or ``--max-sorts N`` drops at a bin station were seen.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
from collections import Counter

from protocols import messages as m
from protocols.codec import Header
from protocols.errors import ProtocolError
from protocols.node import Node, QueryFailed
from protocols.service import (
    ENV_ORCHESTRATOR,
    EXIT_FAILED,
    EXIT_OK,
    EXIT_USAGE,
    UsageError,
    run_service,
    service_parser,
)
from protocols.sources import SIM, SIM_OWNERS, Sources, from_owner, report_refusals
from protocols.task import ARM_JOINTS, Grid, TaskParams, state_index

from .belief import Belief
from .camera_source import LAG_TICKS, PIPELINE_TICKS, CameraObserver, CameraTracker
from .perception import Scene
from .watch import IDLE_AFTER, Watcher, trajectory_message


class Observer:
    """The process around a :class:`Watcher`: subscriptions in, mdp_state and trajectory out."""

    def __init__(self, node: Node, watcher: Watcher) -> None:
        self.node = node
        self.watcher = watcher
        self.lock = threading.Lock()
        k = node.keys
        self.pub_state = node.publisher(k.mdp_state(watcher.target))
        self.pub_traj = node.publisher(k.trajectory(watcher.target))
        self._clock: m.Clock | None = None
        self._state: m.RobotState | None = None
        self._world: m.World | None = None
        self._answered: tuple[int, int] | None = None
        """(episode, tick) of the last clock answered."""
        self.answered = 0
        self.orchestrator = os.environ.get(ENV_ORCHESTRATOR, "")
        """The run's session (``$APPRENTICE_ORCHESTRATOR``): run/phase only from it ('' : anyone's)."""
        self.foreign_phases: Counter[str] = Counter()
        """run/phase messages refused per src: not the orchestrator's (one warning per src)."""
        self.sources = Sources(node, SIM_OWNERS, sync=True)
        """The clock, the target's state and sim/world count only from the sim's session (protocols.sources)."""
        report_refusals(node, lambda: {k.run_phase: sum(self.foreign_phases.values())})

    @property
    def subscriptions(self) -> tuple[str, ...]:
        k = self.node.keys
        return (k.clock, k.robot_state(self.watcher.target), k.world, k.run_phase)

    def start(self) -> None:
        k = self.node.keys
        self.node.subscribe(k.clock, m.Clock, from_owner(self.sources, SIM, self.on_clock))
        self.node.subscribe(
            k.robot_state(self.watcher.target), m.RobotState, from_owner(self.sources, SIM, self.on_state)
        )
        self.node.subscribe(k.world, m.World, from_owner(self.sources, SIM, self.on_world))
        self.node.subscribe(k.run_phase, m.RunPhase, self.on_phase)
        self.node.queryable(k.trajectory(self.watcher.target), None, lambda _k, _r: self.trajectory())
        self.node.declare_token(k.alive_observer(self.watcher.target))  # sim_host waits for us from now on

    # ------------------------------------------------------------ lockstep

    def on_clock(self, _key: str, _h: Header, c: m.Clock) -> None:
        with self.lock:
            self._clock = c
            self._try_answer()

    def on_state(self, key: str, _h: Header, s: m.RobotState) -> None:
        if s.name != self.watcher.target:
            return
        if len(s.joints) != len(ARM_JOINTS):  # the schema allows it; the arm has no such pose
            why = f"{len(s.joints)} arm joints, expected {len(ARM_JOINTS)}"
            self.node.bad.record(ProtocolError(why, key=key, schema=m.RobotState.SCHEMA, field="joints"))
            return
        with self.lock:
            self._state = s
            self._try_answer()

    def on_world(self, _key: str, _h: Header, w: m.World) -> None:
        with self.lock:
            self._world = w
            self._try_answer()

    def _try_answer(self) -> None:
        """(Under ``lock``.) Answer the clock's tick once its state and World are here."""
        c, s, w = self._clock, self._state, self._world
        if c is None or s is None or w is None or (c.episode, c.tick) == self._answered:
            return
        if (s.episode, s.tick) != (c.episode, c.tick) or w.episode != c.episode or w.tick < c.world_tick:
            return
        self._answered = (c.episode, c.tick)
        self.answered += 1
        self.watcher.on_world(w)
        self.observe(s)

    def on_phase(self, _key: str, h: Header, p: m.RunPhase) -> None:
        if self.orchestrator and h.src != self.orchestrator:
            self.foreign_phases[h.src] += 1
            if self.foreign_phases[h.src] == 1:
                self.node.log.warning(
                    "refused run/phase from %s (not the run's session); counted, logged once per source", h.src
                )
            return
        if p.phase != "expert" or p.status != "done":
            return
        with self.lock:
            ep = self.watcher.current
            if ep is not None and not ep.complete:
                self.watcher.finish()
                self.pub_traj.put(trajectory_message(self.watcher.target, ep))

    def observe(self, s: m.RobotState) -> None:
        """(Under ``lock``.) One tick's observation: the estimate of the tick, always, and the
        trajectory when it grew or ended."""
        obs = self.watcher.on_state(s)
        state = obs.state if obs is not None else None
        self.pub_state.put(
            m.MdpState(
                tick=s.tick,
                sim_time=s.sim_time,
                target=self.watcher.target,
                state=state if state is not None else (),
                index=state_index(state, len(self.watcher.grid.lane_x)) if state is not None else 0,
                episode=s.episode,
            )
        )
        if obs is not None and (obs.became_complete or (obs.new_steps and not obs.episode.complete)):
            self.pub_traj.put(trajectory_message(self.watcher.target, obs.episode))

    def trajectory(self) -> m.Trajectory:
        with self.lock:
            ep = self.watcher.current
            if ep is None:
                return m.Trajectory(target=self.watcher.target, steps=(), complete=False, episode=0)
            return trajectory_message(self.watcher.target, ep)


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
    return Grid(
        lane_x=info.lane_x,
        row_y0=info.row_y0,
        row_spacing=info.row_spacing,
        station_x=info.station_x,
        islands=tuple(info.islands),
    )


def _camera_observer(args: argparse.Namespace, node: Node, info: m.WorldInfo, targets: list[str]) -> CameraObserver:
    """``--source camera``: the observer of the one target through the camera's frames."""
    if len(targets) != 1:
        raise UsageError("--source camera watches one --target")
    if not 0.0 < args.min_confidence <= 1.0:
        raise UsageError("--min-confidence must be in (0, 1]")
    if args.lag < 0 or args.pipeline < 0:
        raise UsageError("--lag and --pipeline must be >= 0 ticks")
    watcher = Watcher(
        targets[0],
        grid_of(info),
        TaskParams(),
        debounce=args.debounce,
        noop_after=args.noop_after,
        idle_after=args.idle_after,
        max_sorts=args.max_sorts,
    )
    belief = Belief(grid=watcher.grid, params=watcher.params)
    tracker = CameraTracker(
        watcher, Scene.of(info, targets[0]), belief, min_confidence=args.min_confidence, lag=args.lag
    )
    cam = CameraObserver(node, tracker, args.camera, pipeline=args.pipeline)
    cam.start()
    node.log.info("watching %s via %s", targets[0], ", ".join(cam.subscriptions))
    return cam


def _target(o: Observer | CameraObserver) -> str:
    return o.target if isinstance(o, CameraObserver) else o.watcher.target


def build_parser() -> argparse.ArgumentParser:
    p = service_parser("observer", "Watch a robot as a camera would; infer its MDP states and actions.")
    p.add_argument(
        "--target", default="expert", help="robot to watch, or robots (A,B: every expert of a team; default expert)"
    )
    p.add_argument("--noise-xy", type=float, default=0.0, help="observation noise on x, y (m, Gaussian sigma)")
    p.add_argument("--noise-joint", type=float, default=0.0, help="observation noise on arm joints (rad)")
    p.add_argument("--seed", type=int, default=0, help="seed of the observation noise")
    p.add_argument("--debounce", type=int, default=3, help="observations a new state must persist (default 3)")
    p.add_argument("--noop-after", type=float, default=4.0, help="still this long (sim s) counts as a noop")
    p.add_argument(
        "--idle-after",
        type=float,
        default=IDLE_AFTER,
        help="no action (no motion, no change of state) this long (sim s) with debris left ends the"
        f" trajectory 'idle' (default {IDLE_AFTER:g}; must be longer than --noop-after)",
    )
    p.add_argument(
        "--max-sorts",
        type=int,
        default=0,
        help="end the trajectory 'window' after this many sorts (drops at a bin station; default 0: no limit)",
    )
    p.add_argument("--info-timeout", type=float, default=60.0, help="wait this long for sim/info (s)")
    p.add_argument(
        "--source",
        choices=("state", "camera"),
        default="state",
        help="state: the simulator's state keys (default); camera: only a camera's frames (docs/camera.md)",
    )
    p.add_argument("--camera", default="overhead", help="with --source camera: the camera's name (default overhead)")
    p.add_argument(
        "--min-confidence",
        type=float,
        default=0.6,
        help="with --source camera: the belief's posterior below which a tick's estimate is not used (default 0.6)",
    )
    p.add_argument(
        "--lag",
        type=int,
        default=LAG_TICKS,
        help=f"with --source camera: the trajectory's fixed lag, ticks of frames that smooth a tick's state"
        f" before its action is inferred (default {LAG_TICKS}; 0: the filter alone)",
    )
    p.add_argument(
        "--pipeline",
        type=int,
        default=PIPELINE_TICKS,
        help=f"with --source camera: answer tick k with the estimate of tick k - PIPELINE, so that the camera and"
        f" perception run while the sim steps (default {PIPELINE_TICKS}; 0: wait for each tick's own frame)",
    )
    return p


def main(args: argparse.Namespace, node: Node, stop: threading.Event) -> int:
    for name in ("noise_xy", "noise_joint", "noop_after"):
        if getattr(args, name) < 0:
            print(f"observer: error: --{name.replace('_', '-')} must be >= 0", file=sys.stderr)
            return EXIT_USAGE
    if args.debounce < 1:
        print("observer: error: --debounce must be >= 1", file=sys.stderr)
        return EXIT_USAGE
    if not args.idle_after > args.noop_after:
        print(
            f"observer: error: --idle-after ({args.idle_after:g} s) must be longer than --noop-after"
            f" ({args.noop_after:g} s)",
            file=sys.stderr,
        )
        return EXIT_USAGE
    if args.max_sorts < 0:
        print("observer: error: --max-sorts must be >= 0 (0: no limit)", file=sys.stderr)
        return EXIT_USAGE
    info = fetch_world_info(node, stop, timeout=args.info_timeout)
    if info is None:
        if stop.is_set():
            return EXIT_OK
        node.log.error("no reply from %s within %.0f s: is sim_host running?", node.keys.info, args.info_timeout)
        return EXIT_FAILED
    targets = [t.strip() for t in args.target.split(",") if t.strip()]
    known = {r.name for r in info.robots}
    unknown = [t for t in targets if t not in known]
    if not targets or unknown or len(set(targets)) != len(targets):
        why = f"{unknown[0]!r} is not a robot of sim/info ({', '.join(sorted(known))})" if unknown else "give each once"
        print(f"observer: error: --target {args.target!r}: {why}", file=sys.stderr)
        return EXIT_USAGE
    observers: list[Observer | CameraObserver] = []
    if args.source == "camera":
        observers.append(_camera_observer(args, node, info, targets))  # UsageError: one line, exit 2
        targets = []
    for i, target in enumerate(targets):  # one watcher per expert of a team, each its own noise stream
        watcher = Watcher(
            target,
            grid_of(info),
            TaskParams(),
            noise_xy=args.noise_xy,
            noise_joint=args.noise_joint,
            seed=args.seed if i == 0 else args.seed + 7919 * i,
            debounce=args.debounce,
            noop_after=args.noop_after,
            idle_after=args.idle_after,
            max_sorts=args.max_sorts,
        )
        obs = Observer(node, watcher)
        obs.start()
        observers.append(obs)
        node.log.info("watching %s via %s", target, ", ".join(obs.subscriptions))
    node.ready()
    stop.wait()
    node.log.info("answered %s ticks", ", ".join(f"{_target(o)}: {o.answered}" for o in observers))
    foreign = sum(sum(o.foreign_phases.values()) for o in observers)
    if foreign:
        node.log.warning("refused %d run/phase message(s) not from the run's session", foreign)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(run_service("observer", build_parser(), main))
