"""The simulator process's loop: the lockstep clock over Zenoh around a :class:`SimWorld`.

Per tick ``k`` (docs/interfaces.md, "Time: the lockstep clock"):

1. publish ``RobotState(tick=k)`` of every robot, ``World`` when it changed
   (and at least every ``world_every`` ticks), ``Events`` when there are
   some, and last ``Clock(tick=k)``, whose ``world_tick`` names the newest
   World sent, so that a controller knows which World the tick's answer
   must be computed from;
2. wait until every live participant has answered tick ``k``, or
   ``tick_timeout`` wall seconds: each controller (liveliness
   ``alive/controller/<robot>``) with ``RobotCmd(tick=k)``, and each observer
   (liveliness ``alive/observer/<target>``) with its estimate
   ``MdpState(tick=k)`` of the episode - a learner acts on that estimate at tick
   ``k + 1``, so it must be fixed before the tick completes. A parked robot
   (``RobotState.active`` false: a learner during the expert phase) is no
   participant: its controller does not answer and the tick does not wait for
   it, and neither for an observer of a parked robot;
3. apply the answers - a robot without one is held still (base stopped, arm
   frozen) and a live participant that missed the tick gets one
   ``controller_timeout`` event per outage (while in an outage it is not
   waited for; any answer, even to an old tick, ends it) - step the physics one
   control period and ``k += 1``.

A ``start`` request may carry stop rules, which make the end of a phase a
tick of the simulation rather than the moment a pause request arrives:
``until`` (pause at the first tick at or after that sim time) and ``settle``
(pause ``settle`` sim s after every debris is accounted for - as many
``sorted`` and ``floor`` events as debris, none on the table or held - and at
the tick that reports a hard lock) and ``idle_end`` (pause when no robot has moved and no
debris has changed for ``idle_end`` sim s: sim_host/idle.py). Such a tick is published and
answered, not stepped; the next ``start`` steps it; ``SimStatus.stopped_by`` names the rule.
Each episode's wall time per tick by part is counted in sim_host/profile.py. While the clock
runs, sim_host declares the token ``alive/clock``, so that a controller told nothing for a while can
tell a paused clock from a stalled one.

With ``realtime`` the loop is paced to the wall clock instead: it waits at most
until the end of the period; a controller that missed a tick keeps its last
command until it has been silent for ``tick_timeout`` wall seconds, then its
robot is held and reported.

All PyBullet calls happen on the loop's thread. Query handlers (Zenoh threads)
hand resets to the loop and wait for the answer; ``info`` is built once at
start-up; ``control`` only flips flags. A malformed or inconsistent command
(wrong robot name, wrong number of arm joints) is dropped and counted in the
node's bad-input ledger, and the loop keeps running.

Commands and control in band. A robot's command is applied only when it comes
from the session its controller token's NodeInfo names on the robot's own ``nodes/<robot>`` key
(sim_host.binding: one claimant binds, none leaves the robot unbound and its commands refused,
two are a conflict that ends the run naming both; there is no first-commander fallback). Zenoh
hands a subscriber no sender identity, so a session is named by the ``src`` that its Node stamps
into every header (``name:pid:random``). Any other command on ``robots/<robot>/cmd`` is foreign:
counted per robot (``SimStatus.foreign_commands``), logged once per source, and never applied.
With ``HostOptions.orchestrator`` set, ``sim/control`` and ``sim/reset`` requests from any other
src are refused, counted (``foreign_control_requests``) and answered "refused" and nothing else.
In band any identity can be copied: behind the run's own router (the default ``apprentice run``,
docs/threat-model.md) the generated ACL lets only the robot's role put its command, answer its
``nodes/`` keys and query ``sim/control``.

Why one module, over 600 lines: :class:`SimHost` is one loop, and its state - the tick, the
answers pending, the robots bound to their controllers' sessions, the stop rules, the outages -
is shared by the loop thread and the query handlers under one lock; the numbered rules above are
its methods. The parts that stand alone are modules of their own: the physics
(:mod:`sim_host.world`), the faults (:mod:`sim_host.faults`), the sandbox
(:mod:`sim_host.sandbox`), the binding of robots to sessions (:mod:`sim_host.binding`) and the
command line (:mod:`sim_host.__main__`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass

from protocols.auth import Verifier
from protocols.codec import Header
from protocols.errors import ProtocolError
from protocols.messages import (
    Box,
    Clock,
    ControlRequest,
    Event,
    Events,
    MdpState,
    ResetReply,
    ResetRequest,
    RobotCmd,
    RobotInfo,
    SimStatus,
    World,
    WorldInfo,
)
from protocols.node import Node

from . import layout as L
from .binding import Binder
from .idle import IdleRule
from .profile import TickProfile
from .urdfgen import robot_urdf
from .world import SimWorld, Start, WorldError

log = logging.getLogger("apprentice.sim_host")

OBSERVER = "observer:"
"""Prefix of an observer's participant id (``observer:<target>``; a robot's id is its name, and a
name cannot hold a colon)."""


@dataclass(frozen=True, slots=True)
class HostOptions:
    tick_timeout: float = 2.0
    realtime: bool = False
    world_every: int = 10
    wait_for: tuple[str, ...] = ()
    autostart: bool = False
    n_debris: int = L.MAX_DEBRIS
    orchestrator: str = ""
    """The src of the one session whose sim/control and sim/reset requests are served ('': anyone's)."""
    secret: str = ""
    """The run's secret: sim/control and sim/reset are served only signed with it (protocols.auth; '': unsigned)."""


def world_info(world: SimWorld) -> WorldInfo:
    """The static world as the ``sim/info`` queryable describes it."""
    lay = world.layout
    urdf = robot_urdf()
    return WorldInfo(
        lane_x=tuple(lay.grid.lane_x),
        row_y0=lay.grid.row_y0,
        row_spacing=lay.grid.row_spacing,
        station_x=lay.grid.station_x,
        obstacles=tuple(
            Box(name=b.name, x=b.x, y=b.y, z=b.z, hx=b.hx, hy=b.hy, hz=b.hz, yaw=b.yaw) for b in lay.obstacles()
        ),
        robots=tuple(
            RobotInfo(name=s.name, lane=s.lane, radius=L.BASE_RADIUS, urdf=urdf, arm_mount=L.ARM_MOUNT)
            for s in world.specs
        ),
        control_dt=world.control_dt,
        physics_dt=world.physics_dt,
        table_z=L.TABLE_TOP,
        bin_rim_z=L.BIN_RIM,
        bounds=lay.bounds,
        islands=tuple(lay.grid.islands),
    )


class _Pending:
    """A request handed from a Zenoh thread to the loop."""

    def __init__(self, request: ResetRequest) -> None:
        self.request = request
        self.done = threading.Event()
        self.reply: ResetReply | None = None


class SimHost:
    """Lockstep clock, publications and queryables around one world (module docstring)."""

    def __init__(self, node: Node, world: SimWorld, options: HostOptions) -> None:
        self.node = node
        self.world = world
        self.opts = options
        keys = node.keys
        self.keys = keys
        self.names = tuple(s.name for s in world.specs)
        self.tick = 0
        self.episode = 0
        self.running = False
        self.ticks_run = 0
        self.timeouts = 0
        self.late_cmds = 0
        self._lock = threading.Lock()
        self._answered: dict[str, RobotCmd | MdpState] = {}
        """This tick's answers by participant id (a robot's name, ``observer:<target>``)."""
        self._expected: frozenset[str] = frozenset()
        self._all_in = threading.Event()
        self._wake = threading.Event()
        self._live: set[str] = set()
        self._outage: set[str] = set()
        self._last_cmd: dict[str, RobotCmd] = {}
        self._last_answer_wall: dict[str, float] = {}
        self._pending: list[_Pending] = []
        self._events: list[Event] = []
        self._world_sig: object = None
        self._world_age = 0
        self._world_tick = -1
        """Tick of the newest World published (Clock.world_tick)."""
        self._run_wall = 0.0
        self._run_sim = 0.0
        self.rtf = 0.0
        self._stop: threading.Event | None = None
        self._autostarted = False
        self._live_since: dict[str, float] = {}
        self.phase_s = {"publish": 0.0, "wait": 0.0, "apply": 0.0, "step": 0.0}
        """Wall seconds spent per phase of a tick since start-up (status reports ms per tick)."""
        self._pace_wall, self._pace_sim = time.perf_counter(), 0.0
        self._until = 0.0
        self._settle = -1.0
        """The stop rules of the last start (module docstring); cleared at a reset."""
        self._accounted = 0
        self._last_accounted = 0.0
        self._locked = False
        """This episode's sorted + floor events, the sim time of the last, and whether a lock was reported."""
        self._held_tick: tuple[int, int] | None = None
        """(episode, tick) published and answered but not stepped: a stop rule paused there."""
        self._idle = IdleRule()
        """The idle_end stop rule (sim_host/idle.py): its setting and when the world last moved."""
        self._stopped_by = ""
        """The stop rule the clock last paused at (SimStatus.stopped_by); cleared at a start or reset."""
        self.profile = TickProfile()
        """This episode's wall time per tick by part (sim_host/profile.py)."""
        self._t_clock = 0.0
        self._clock_token = False
        self.binder = Binder(node, self.names, on_conflict=self._on_conflict, on_bound=self._on_bound)
        """robot -> src of the session whose commands are applied (module docstring)."""
        self.conflict = ""
        """Why the run must end: two sessions claim one robot's controller ('' while none do)."""
        self._unbound_cmd: dict[tuple[str, str], RobotCmd] = {}
        """(robot, src) -> the last command refused while the robot was unbound: the controller's own,
        once the bind names src, answers the tick it was sent for."""
        self.foreign_cmds: Counter[str] = Counter()
        self.foreign_applied: Counter[str] = Counter()
        """Commands applied from a session not the robot's controller (no fallback binds one: 0)."""
        self.foreign_control = 0
        self._verifier = Verifier(options.secret)
        self._foreign_seen: set[tuple[str, str]] = set()

        # not express: a put queues the message for zenoh's transmit thread (about 1 us instead
        # of 30 us for an immediate send from this thread); measured the same round trip on
        # loopback (52 vs 56 us median) and the same RTF of the full stack
        self.pub_state = {n: node.publisher(keys.robot_state(n)) for n in self.names}
        self.pub_world = node.publisher(keys.world)
        self.pub_events = node.publisher(keys.events)
        self.pub_clock = node.publisher(keys.clock)
        self._info = world_info(world)

    # ------------------------------------------------------------ wiring

    def declare(self) -> None:
        k = self.keys
        self.node.subscribe(k.robot_cmd_all, RobotCmd, self._on_cmd)
        self.node.subscribe(k.mdp_state_all, MdpState, self._on_estimate)
        self.node.watch_liveliness(k.alive_controller_all, self._on_live)
        self.node.watch_liveliness(k.alive_observer_all, self._on_live_observer)
        self.node.watch_liveliness(k.alive_service_all, lambda _k, _alive: self.binder.trigger())
        self.binder.start()
        self.node.queryable(k.info, None, lambda _k, _r: self._info)
        self.node.queryable(k.reset, ResetRequest, self._on_reset_from, with_source=True)
        self.node.queryable(k.control, ControlRequest, self._on_control_from, with_source=True)
        self.node.ready()

    def _bad(self, key: str, fieldname: str, reason: str) -> None:
        self.node.bad.record(ProtocolError(reason, key=key, schema=RobotCmd.SCHEMA, field=fieldname))

    def _on_cmd(self, key: str, header: Header, cmd: RobotCmd) -> None:
        robot = self.keys.robot_of(key)
        if robot not in self.names:
            self._bad(key, "", f"no robot named {robot!r} in this world")
            return
        if cmd.name != robot:
            self._bad(key, "name", f"command names robot {cmd.name!r} on the key of {robot!r}")
            return
        if cmd.arm and len(cmd.arm) != 4:
            self._bad(key, "arm", f"{len(cmd.arm)} arm targets, expected 0 or 4")
            return
        if not self._from_controller(robot, header.src, cmd):  # malformed first, then foreign
            return
        self._take_answer(robot, cmd, cmd.tick, None)

    def _on_estimate(self, key: str, _header: Header, est: MdpState) -> None:
        target = key.rsplit("/", 2)[-2]
        if est.target != target:
            self._bad(key, "target", f"estimate of {est.target!r} on the key of {target!r}")
            return
        self._take_answer(OBSERVER + target, est, est.tick, est.episode)

    def _take_answer(self, who: str, answer: RobotCmd | MdpState, tick: int, episode: int | None) -> None:
        """Count ``answer`` (of the current tick, and of the current episode when it says one)."""
        with self._lock:
            ep = self.episode if episode is None else episode
            if tick != self.tick or ep != self.episode:
                self.late_cmds += 1
                if who in self._outage and (ep, tick) < (self.episode, self.tick):
                    # a sign of life: wait for it again from the next tick on
                    self._outage.discard(who)
                    log.info("%s is back (answered tick %d late)", who, tick)
                return
            self._answered[who] = answer
            self.profile.answer(who, time.perf_counter() - self._t_clock)
            if self._expected and self._expected.issubset(self._answered):
                self._all_in.set()

    # ---- who may command, who may control (module docstring)

    def _from_controller(self, robot: str, src: str, cmd: RobotCmd | None = None) -> bool:
        """Whether a command of ``robot`` from ``src`` comes from its controller's session; counts it if not."""
        owner = self.binder.owner(robot)
        if owner == src:
            return True
        with self._lock:
            self.foreign_cmds[robot] += 1
            seen = (robot, src if owner is not None else "unbound:" + src)  # logged once per source and reason
            first = seen not in self._foreign_seen
            self._foreign_seen.add(seen)
            if owner is None and cmd is not None and robot in self._live:
                # maybe the controller's own, before the bind: kept (the newest, a few srcs) for its tick
                if len(self._unbound_cmd) < 8 * len(self.names) or (robot, src) in self._unbound_cmd:
                    self._unbound_cmd[(robot, src)] = cmd
        if owner is None:
            self.binder.refused(robot, src)
            self.binder.trigger()
            if first:
                log.info(
                    "command on robots/%s/cmd from %s while no session is bound to %s: not applied; counted as "
                    "foreign unless its NodeInfo binds it; logged once per source",
                    robot,
                    src,
                    robot,
                )
        if first and owner is not None:
            log.warning(
                "foreign command on robots/%s/cmd from %s (not the controller's session %s): not applied; "
                "counted, logged once per source",
                robot,
                src,
                owner,
            )
        return False

    def _on_bound(self, robot: str, src: str) -> None:
        """The binder named ``src`` the controller of ``robot``: what it sent before is not foreign, and its
        command for the current tick, if one waits, is its answer."""
        credit = self.binder.bind_credit(robot)
        with self._lock:
            self.foreign_cmds[robot] = max(0, self.foreign_cmds[robot] - credit)
            cmd = self._unbound_cmd.pop((robot, src), None)
            for k in [k for k in self._unbound_cmd if k[0] == robot]:
                del self._unbound_cmd[k]
        if cmd is not None:
            self._take_answer(robot, cmd, cmd.tick, None)

    def _on_conflict(self, robot: str, srcs: tuple[str, ...]) -> None:
        """Two sessions claim ``robot``'s controller: end the run, naming both (sim_host.binding)."""
        self.conflict = (
            f"conflict: sessions {' and '.join(srcs)} both claim the controller of robot {robot} on its own "
            f"NodeInfo keys ({self.keys.node_info(robot)}, {self.keys.node_info('controller_' + robot)}); the run "
            "cannot tell which is real"
        )
        log.error("%s: ending the run", self.conflict)
        if self._stop is not None:
            self._stop.set()
        self._all_in.set()
        self._wake.set()

    def _from_orchestrator(self, what: str, src: str, req: ControlRequest | ResetRequest | None) -> bool:
        """Whether a sim/control or sim/reset request from ``src`` may be served: from the orchestrator's
        session and, with a secret, signed with it and newer than the last served (protocols.auth);
        counts and logs it (once per source and reason) if not."""
        orch = self.opts.orchestrator
        why = "not the orchestrator's session" if orch and src != orch else ""
        if not why and req is not None:
            why = self._verifier.check(req)
        if not why:
            return True
        with self._lock:
            self.foreign_control += 1
            first = (why, src) not in self._foreign_seen
            self._foreign_seen.add((why, src))
        if first:
            log.warning("refused %s from %s (%s); counted, logged once per source and reason", what, src, why)
        return False

    def _on_reset_from(self, key: str, req: ResetRequest | None, src: str) -> ResetReply:
        if not self._from_orchestrator("sim/reset", src, req):
            return ResetReply(ok=False, detail="refused")
        return self._on_reset(key, req)

    def _on_control_from(self, key: str, req: ControlRequest | None, src: str) -> SimStatus:
        if not self._from_orchestrator(f"sim/control {req.command if req else ''}".strip(), src, req):
            return SimStatus(ok=False, detail="refused")  # nothing else: no tick, no counters, no one's names
        return self._on_control(key, req)

    def _on_live(self, key: str, alive: bool) -> None:
        robot = self.keys.last_chunk(key)
        self._participant(robot, alive)
        if robot in self.names:
            self.binder.token(robot, alive)  # checked anew: bound to the one session that claims it

    def _on_live_observer(self, key: str, alive: bool) -> None:
        self._participant(OBSERVER + self.keys.last_chunk(key), alive)

    def _participant(self, who: str, alive: bool) -> None:
        with self._lock:
            if alive:
                self._live.add(who)
                self._live_since[who] = time.perf_counter()
            else:
                self._live.discard(who)
                self._outage.discard(who)
                # a vanished participant must not hold up the tick
                if self._expected and self._expected - {who} <= set(self._answered):
                    self._all_in.set()
        log.info("%s %s", who if who.startswith(OBSERVER) else f"controller {who}", "alive" if alive else "gone")
        self._wake.set()

    def _participates(self, who: str) -> bool:
        """A live id that the loop waits for: a robot of this world, or an observer of one."""
        return who in self.names or (who.startswith(OBSERVER) and who[len(OBSERVER) :] in self.names)

    def _works(self, who: str) -> bool:
        """(A participant id.) Its robot, or the robot it observes, works in this episode: a parked
        robot's controller has nothing to answer (module docstring, rule 2)."""
        robot = who[len(OBSERVER) :] if who.startswith(OBSERVER) else who
        return self.world.robots[robot].active

    def _on_reset(self, _key: str, req: ResetRequest | None) -> ResetReply:
        assert req is not None
        pending = _Pending(req)
        with self._lock:
            self._pending.append(pending)
        self._wake.set()
        self._all_in.set()
        if not pending.done.wait(30.0):
            return ResetReply(
                ok=False, detail="reset timed out in the simulator loop", tick=self.tick, episode=self.episode
            )
        assert pending.reply is not None
        return pending.reply

    def _on_control(self, _key: str, req: ControlRequest | None) -> SimStatus:
        assert req is not None
        cmd = req.command
        if cmd == "start":
            with self._lock:
                self._until, self._settle = req.until, req.settle
                self._idle.idle_end, self._stopped_by = req.idle_end, ""
            self._start_running()
        elif cmd == "pause":
            self.running = False
        elif cmd == "shutdown":
            if self._stop is not None:
                self._stop.set()
            self._all_in.set()
        self._wake.set()
        return self.status()

    def _start_running(self) -> None:
        if not self.running:
            self._pace_wall, self._pace_sim = time.perf_counter(), self.world.sim_time
            self.running = True

    def status(self, ok: bool = True, detail: str = "") -> SimStatus:
        with self._lock:
            live = tuple(sorted(r for r in self._live if not r.startswith(OBSERVER)))
            observers = tuple(sorted(r[len(OBSERVER) :] for r in self._live if r.startswith(OBSERVER)))
            outage = tuple(sorted(self._outage))
        return SimStatus(
            ok=ok,
            detail=detail,
            running=self.running,
            tick=self.tick,
            sim_time=self.world.sim_time,
            episode=self.episode,
            rtf=self.rtf,
            live_controllers=live,
            live_observers=observers,
            until=self._until,
            settle=self._settle,
            idle_end=self._idle.idle_end,
            stopped_by=self._stopped_by,
            profile=self.profile.ms(),
            controller_timeouts=self.timeouts,
            outage=outage,
            late_cmds=self.late_cmds,
            bad_input=self.node.bad.total,
            seed=self.world.seed,
            ticks_run=self.ticks_run,
            ms_per_tick={k: 1000.0 * v / max(1, self.ticks_run) for k, v in self.phase_s.items()},
            foreign_commands={n: self.foreign_cmds[n] for n in self.names},
            foreign_control_requests=self.foreign_control,
            foreign_applied={n: self.foreign_applied[n] for n in self.names},
        )

    # ------------------------------------------------------------ loop

    def run(self, stop: threading.Event) -> None:
        self._stop = stop
        self.declare()
        log.info(
            "sim_host ready: robots %s, control_dt %g s, physics_dt %g s, %s, faults: %s",
            ",".join(self.names),
            self.world.control_dt,
            self.world.physics_dt,
            "realtime" if self.opts.realtime else "lockstep",
            self.world.faults.describe(),
        )
        self._publish_static_snapshot()
        while not stop.is_set():
            self._serve_pending()
            self._maybe_autostart()
            self._clock_liveliness()
            if not self.running:
                self._wake.wait(0.1)
                self._wake.clear()
                continue
            self._one_tick(stop)
        self.binder.stop()
        self._serve_pending(shutting_down=True)
        self._log_profile()
        self.running = False
        self._clock_liveliness()
        st = self.status()
        log.info(
            "stopped after %d ticks: rtf %.1f, ms per tick %s",
            self.ticks_run,
            self.rtf,
            {k: round(v, 4) for k, v in st.ms_per_tick.items()},
        )

    def _active(self) -> list[str]:
        return [n for n in self.names if self.world.robots[n].active]

    def _log_profile(self, episode: int | None = None, active: list[str] | None = None) -> None:
        """Log the ending episode's time per tick by part (sim_host/profile.py), and start anew."""
        if self.profile.ticks:
            ep = self.episode if episode is None else episode
            log.info("%s", self.profile.log_line(ep, self._active() if active is None else active))
        self.profile.reset()

    def _clock_liveliness(self) -> None:
        """Declare ``alive/clock`` while running, undeclare it while paused."""
        if self.running != self._clock_token:
            self._clock_token = self.running
            if self.running:
                self.node.declare_token(self.keys.alive_clock)
            else:
                self.node.undeclare_token(self.keys.alive_clock)

    def _maybe_autostart(self) -> None:
        if not self.opts.autostart or self._autostarted:
            return
        with self._lock:
            ready = all(r in self._live for r in self.opts.wait_for)
        if ready:
            self._autostarted = True
            log.info("autostart: controllers %s are live", ",".join(self.opts.wait_for) or "(none awaited)")
            self._start_running()

    def _serve_pending(self, *, shutting_down: bool = False) -> None:
        with self._lock:
            pending, self._pending = self._pending, []
        for pnd in pending:
            if shutting_down:
                pnd.reply = ResetReply(
                    ok=False, detail="simulator is shutting down", tick=self.tick, episode=self.episode
                )
            else:
                pnd.reply = self._do_reset(pnd.request)
            pnd.done.set()

    def _do_reset(self, req: ResetRequest) -> ResetReply:
        starts = [Start(s.name, s.lane, s.row, s.active) for s in req.robots]
        ending = (self.episode, self._active())
        try:
            self.world.reset(req.seed, req.n_debris, starts)
        except WorldError as e:
            return ResetReply(ok=False, detail=f"reset refused: {e}", tick=self.tick, episode=self.episode)
        with self._lock:
            self.tick = 0
            self.episode = max(self.episode + 1, req.first_episode)  # a restarted sim continues the run's numbers
            self._answered = {}
            self._outage = set()
            self._last_cmd = {}
            self._last_answer_wall = {}
            self._until, self._settle = 0.0, -1.0
            self._idle.idle_end, self._stopped_by = 0.0, ""
        self._idle.reset()
        self._log_profile(*ending)
        self._accounted, self._last_accounted, self._locked = 0, 0.0, False
        self._held_tick = None
        self._events = [Event(kind="reset", detail=f"seed {req.seed}")]
        self._world_sig = None
        self._run_wall = self._run_sim = 0.0
        self._pace_wall, self._pace_sim = time.perf_counter(), 0.0
        self.rtf = 0.0
        active = [n for n in self.names if self.world.robots[n].active]
        log.info("reset: seed %d, %d debris, active %s, episode %d", req.seed, req.n_debris, active, self.episode)
        if not self.running:
            self._publish_static_snapshot()
        return ResetReply(ok=True, tick=0, episode=self.episode, seed=req.seed, active=tuple(active))

    def _publish_static_snapshot(self) -> None:
        """States and World without a Clock (paused: lets subscribers see the new episode)."""
        for n in self.names:
            self.pub_state[n].put(self.world.robot_state(n, self.tick, self.episode))
        self.pub_world.put(self._world_msg())

    def _world_msg(self) -> World:
        w = self.world
        self._world_tick = self.tick
        return World(tick=self.tick, sim_time=w.sim_time, debris=w.debris_infos(), seed=w.seed, episode=self.episode)

    def _publish_tick(self) -> None:
        w = self.world
        tick, ep = self.tick, self.episode
        for n in self.names:
            self.pub_state[n].put(w.robot_state(n, tick, ep))
        sig = w.debris_signature()
        self._world_age += 1
        if sig != self._world_sig or self._world_age >= self.opts.world_every:
            self.pub_world.put(self._world_msg())
            self._world_sig = sig
            self._world_age = 0
        if self._events:
            for e in self._events:
                if e.kind in ("sorted", "floor"):
                    self._accounted += 1
                    self._last_accounted = w.sim_time
                elif e.kind == "trial_end":
                    self._locked = True
            self.pub_events.put(Events(tick=tick, sim_time=w.sim_time, events=tuple(self._events), episode=ep))
            self._events = []
        self._t_clock = time.perf_counter()  # (just before the put: an answer cannot come before it)
        self.pub_clock.put(
            Clock(
                tick=tick,
                sim_time=w.sim_time,
                dt=w.control_dt,
                rtf=self.rtf,
                episode=ep,
                world_tick=self._world_tick,
            )
        )

    def _stop_rule(self) -> str:
        """Which stop rule of the last start holds at this tick ('' for none; module docstring)."""
        w = self.world
        self._idle.observe(w)  # once per tick (a held tick's second look sees the same world)
        if self._until > 0 and w.sim_time >= self._until:
            self._stopped_by = "until"
            return f"sim time {w.sim_time:g} s reached {self._until:g} s"
        if self._settle >= 0 and self._locked:
            self._stopped_by = "lock"
            return "a hard lock"
        if (
            self._settle >= 0
            and self._accounted >= len(w.debris)
            and w.sim_time >= self._last_accounted + self._settle
            and not any(d.where in ("table", "held") for d in w.debris)
        ):
            self._stopped_by = "settle"
            return f"every debris accounted for, {self._settle:g} s after the last"
        if self._idle.holds(w.sim_time):
            self._stopped_by = "idle"
            return f"nothing moved for {self._idle.idle_end:g} s (since sim time {self._idle.last_change:g} s)"
        return ""

    def _one_tick(self, stop: threading.Event) -> None:
        w = self.world
        realtime = self.opts.realtime
        t_start, c_start = time.perf_counter(), time.thread_time()
        with self._lock:
            self._expected = frozenset(
                r for r in self._live if self._participates(r) and r not in self._outage and self._works(r)
            )
            self._all_in.clear()
            done = self._expected.issubset(self._answered)
        if self._held_tick != (self.episode, self.tick):
            self._publish_tick()  # (a tick a stop rule paused at was published already)
        self._held_tick = None
        t_pub, c_pub = time.perf_counter(), time.thread_time()
        if not done:
            self._wait_answers(stop, t_start)
        t_wait = time.perf_counter()
        with self._lock:
            if self._pending or stop.is_set():
                return  # a reset (or the end) arrived: serve it before stepping
            why = self._stop_rule()
            if why:
                self._held_tick = (self.episode, self.tick)
                self._until, self._settle = 0.0, -1.0  # spent: a new start runs on without them
                self._idle.idle_end = 0.0
                self.running = False
                log.info("paused at tick %d (sim time %g s): %s", self.tick, w.sim_time, why)
                return
            answered, self._answered = self._answered, {}
            expected = self._expected
            now = time.perf_counter()
            for r in answered:
                self._outage.discard(r)
                self._last_answer_wall[r] = now
            self.tick += 1
        self._apply(answered, expected, now)
        t_apply, c_apply = time.perf_counter(), time.thread_time()
        self._events.extend(w.step())
        t_step, c_step = time.perf_counter(), time.thread_time()
        ph = self.phase_s
        ph["publish"] += t_pub - t_start
        ph["wait"] += t_wait - t_pub
        ph["apply"] += t_apply - t_wait
        ph["step"] += t_step - t_apply
        self.profile.tick(t_pub - t_start, t_wait - t_pub, t_apply - t_wait, t_step - t_apply)
        self.profile.cpu(c_pub - c_start, c_step - c_apply)
        self.ticks_run += 1
        if realtime:
            self._pace(stop)
        self._run_wall += time.perf_counter() - t_start
        self._run_sim += w.control_dt
        self.rtf = self._run_sim / self._run_wall if self._run_wall > 0 else 0.0

    def _wait_answers(self, stop: threading.Event, t_start: float) -> None:
        """Until every expected participant answered the tick, or its time is up: the tick timeout
        in lockstep, the tick's wall-clock slot with ``--realtime``."""
        w = self.world
        if self.opts.realtime:
            until = self._pace_wall + (w.sim_time - self._pace_sim) + w.control_dt
        else:
            until = t_start + self.opts.tick_timeout
        while not stop.is_set():
            left = until - time.perf_counter()
            if left <= 0 or self._all_in.wait(min(left, 0.1)):
                break

    def _apply(self, answered: dict[str, RobotCmd | MdpState], expected: frozenset[str], now: float) -> None:
        """Each robot's answer to the tick on its robot; a silent participant is reported
        (``controller_timeout``) and its robot held still."""
        w = self.world
        for obs in sorted(r for r in expected - set(answered) if r.startswith(OBSERVER)):
            with self._lock:
                self._outage.add(obs)
            self.timeouts += 1
            self._events.append(Event(kind="controller_timeout", detail=f"{obs}: no estimate for tick {self.tick - 1}"))
            log.warning("%s missed tick %d", obs, self.tick - 1)
        for n in self.names:
            ans = answered.get(n)
            cmd = ans if isinstance(ans, RobotCmd) else None
            if cmd is None and n in expected:
                silent = now - self._last_answer_wall.get(n, self._live_since.get(n, now))
                if self.opts.realtime and silent < self.opts.tick_timeout:
                    cmd = self._last_cmd.get(n)  # late in real time: keep its last command for now
                else:
                    with self._lock:
                        self._outage.add(n)
                    self.timeouts += 1
                    self._events.append(
                        Event(kind="controller_timeout", robots=(n,), detail=f"no cmd for tick {self.tick - 1}")
                    )
                    log.warning("controller of %s missed tick %d: robot held still", n, self.tick - 1)
            if cmd is None:
                w.hold(n)
            else:
                self._last_cmd[n] = cmd
                w.command(n, cmd.v, cmd.w, cmd.arm, cmd.gripper, cmd.hold)

    def _pace(self, stop: threading.Event) -> None:
        """``--realtime``: sleep until the wall clock catches up with sim time (never burst to catch up)."""
        w = self.world
        ahead = self._pace_wall + (w.sim_time - self._pace_sim) - time.perf_counter()
        if ahead > 0:
            stop.wait(ahead)
        elif ahead < -w.control_dt:
            self._pace_wall, self._pace_sim = time.perf_counter(), w.sim_time


def serve(node: Node, world: SimWorld, options: HostOptions, stop: threading.Event) -> SimHost:
    host = SimHost(node, world, options)
    host.run(stop)
    return host
