"""The observer's ``--source camera``: it sees only a camera's frames (``sensors/<camera>/image``).

Per ``Clock(tick=k)`` of an episode it waits for the camera's frame of tick ``k`` when ``k`` is a
frame tick (a multiple of the frame's ``every``; tick 0 always is), then: perceives the watched
robot in the picture (:mod:`.perception`) and updates its belief (:mod:`.belief`; a tick without a
frame, a dropped frame or an occluded robot is a prediction alone). It publishes exactly one
``MdpState(tick=k)``: the filter's most probable state of tick ``k`` while its posterior is at
least ``min_confidence`` (else the last such state), with the posterior. The trajectory is
inferred **with a stated lag** (``--lag``, default :data:`LAG_TICKS` = 10 ticks, 2 sim s): the
state of tick ``k - lag``, smoothed with the frames up to ``k``, goes to the action inference
(:class:`~.watch.Watcher`) when its posterior is at least ``min_confidence`` (else nothing), so
each step carries the smoothed posterior of the state it was inferred from, and its own tick.
The last ``lag`` ticks of an episode are inferred when the phase ends. It never reads the
simulator's state keys or ``sim/world``.

The camera takes part in the lockstep through this wait (sim_host waits for the observer's
estimate, the observer for the frame), so the estimates of a run depend on its seed only.
"""

from __future__ import annotations

import math
import os
import threading
from collections import Counter, deque
from dataclasses import dataclass, field

import msgspec
import numpy as np

from protocols import messages as m
from protocols.codec import Header
from protocols.node import Node
from protocols.service import ENV_ORCHESTRATOR
from protocols.task import state_index, state_of

from .belief import Belief
from .perception import FrameError, Percept, Scene, decode_image, perceive
from .watch import Episode, Observation, Watcher, trajectory_message

MOVING_M = 0.015
"""Base or gripper displacement between two frames (m) above which the robot is moving."""


LAG_TICKS = 10
"""The default fixed lag of the trajectory (ticks; 2 sim s at the run's 0.2 s): a step is inferred
from the belief of its tick smoothed with the frames of the ``lag`` ticks after it."""


@dataclass
class _Pending:
    tick: int
    sim_time: float
    seen: bool
    moving: bool


@dataclass
class CameraTracker:
    """Percepts -> belief -> discrete states for a :class:`Watcher` (pure; no I/O).

    Two estimates per tick: the **live** one (the filter's most probable state, as of this tick's
    frame: what ``mdp_state`` carries, for a learner acting now) and the **smoothed** one of the
    tick ``lag`` ticks back (the belief of that tick given the frames after it too, fixed-lag
    forward-backward): that one is what the action inference gets, so the trajectory is ``lag``
    ticks behind the clock, its steps stamped with their own ticks. A later frame can so correct
    an earlier one - a ball seen in the closed hand after the arm folded says the pickup came
    before the close; a carried ball hidden behind the fingers for a while is not dropped. The
    last ``lag`` ticks of an episode are inferred when it ends (:meth:`flush`)."""

    watcher: Watcher
    scene: Scene
    belief: Belief = field(default_factory=Belief)
    min_confidence: float = 0.6
    lag: int = LAG_TICKS
    episode: int = -1
    confidence: dict[int, dict[int, float]] = field(default_factory=dict)
    """episode -> tick -> posterior of the (smoothed) estimate at that tick."""
    smoothed: dict[int, dict[int, int]] = field(default_factory=dict)
    """episode -> tick -> the smoothed estimate's state index (whatever its posterior)."""
    live: dict[int, tuple[tuple[int, ...], float]] = field(default_factory=dict)
    """episode -> the last live estimate whose posterior reached ``min_confidence`` (state, p)."""
    last: Percept | None = None
    pending: deque[_Pending] = field(default_factory=deque)
    record: bool = False
    """Keep every tick's likelihood (``recorded``): for the most likely sequence of a whole episode
    (:func:`~.belief.most_likely_sequence`, ``apprentice bench perception``)."""
    recorded: list[tuple[_Pending, np.ndarray]] = field(default_factory=list)
    frames = 0
    dropped = 0
    unseen = 0

    def __post_init__(self) -> None:
        if self.lag < 0:
            raise ValueError(f"lag={self.lag} must be >= 0 ticks")
        self.belief.lag = self.lag

    def tick(self, episode: int, tick: int, sim_time: float, frame: m.CameraFrame | None) -> tuple[Observation, float]:
        """One tick, with the frame of the tick (None: not a frame tick). Returns the watcher's
        observation (of the tick ``lag`` back) and the posterior of this tick's live estimate."""
        pc: Percept | None = None
        if frame is not None:
            self.frames += 1
            try:
                img = decode_image(frame)
            except FrameError:
                img = None
            if img is None:
                self.dropped += 1
            else:
                pc = perceive(img, frame, self.scene)
                if not pc.visible:
                    self.unseen += 1
        return self.percept(episode, tick, sim_time, pc)

    def percept(self, episode: int, tick: int, sim_time: float, pc: Percept | None) -> tuple[Observation, float]:
        """One tick, with what its frame showed (None: no frame, or dropped): :meth:`tick` after the pixels."""
        if episode != self.episode:
            self.flush()
            self.episode = episode
            self.belief.reset()
            self.last = None
            self.recorded = []
            self.watcher.on_table = 0  # the camera path never reads sim/world
            self.watcher.world_episode = episode
        ep = self.watcher.episode(episode)
        self.belief.lag = self.lag
        self.belief.update(pc)
        state, p = self.belief.estimate()
        seen = pc is not None and pc.visible
        moving = seen and self._moving(pc)
        if seen:
            self.last = pc
        if seen and p >= self.min_confidence:
            self.live[episode] = (state, p)
        self.pending.append(_Pending(tick, sim_time, seen, moving))
        if self.record:
            self.recorded.append((self.pending[-1], self.belief.window[-1][1]))
        obs = None
        while len(self.pending) > self.lag:
            obs = self._feed(ep, len(self.pending) - 1)
        if obs is None:
            now = ep.inferrer.current
            obs = Observation(ep, now, False, [], False)
        return obs, p

    def _feed(self, ep: Episode, back: int) -> Observation:
        """Pass the oldest pending tick (``back`` ticks before the newest) to the watcher, smoothed."""
        pend = self.pending.popleft()
        post = self.belief.smoothed(back)
        i = int(np.argmax(post))
        p = float(post[i])
        self.confidence.setdefault(ep.number, {})[pend.tick] = p
        self.smoothed.setdefault(ep.number, {})[pend.tick] = i
        state = state_of(i) if pend.seen and p >= self.min_confidence else None
        return self.watcher.on_discrete(ep, state, pend.moving, pend.tick, pend.sim_time)

    def flush(self) -> list[Observation]:
        """Infer from the ticks still pending (the episode's last ``lag``), smoothed with what is known."""
        out: list[Observation] = []
        ep = self.watcher.episodes.get(self.episode)
        while self.pending and ep is not None:
            out.append(self._feed(ep, len(self.pending) - 1))
        self.pending.clear()
        return out

    def finish(self) -> Episode | None:
        """The run's phase ended: infer the pending ticks, then end the episode (:meth:`Watcher.finish`)."""
        self.flush()
        return self.watcher.finish()

    def live_state(self, episode: int) -> tuple[tuple[int, ...], float] | None:
        """The last confident live estimate of ``episode`` (None: none yet)."""
        return self.live.get(episode)

    def _moving(self, pc: Percept | None) -> bool:
        prev = self.last
        if pc is None or prev is None:
            return False
        d = math.hypot(pc.x - prev.x, pc.y - prev.y)
        dr = abs(pc.reach - prev.reach) if math.isfinite(pc.reach) and math.isfinite(prev.reach) else 0.0
        return d > MOVING_M or dr > MOVING_M

    def trajectory(self, ep: Episode) -> m.Trajectory:
        """The episode's trajectory, each step with the posterior of the estimate at its tick."""
        conf = self.confidence.get(ep.number, {})
        t = trajectory_message(self.watcher.target, ep)
        probs = tuple(min(1.0, max(0.0, conf.get(st.tick, 1.0))) for st in ep.steps)
        return msgspec.structs.replace(t, probabilities=probs)


class CameraObserver:
    """The process around a :class:`CameraTracker`: clock and frames in, mdp_state and trajectory out."""

    def __init__(self, node: Node, tracker: CameraTracker, camera: str) -> None:
        self.node = node
        self.tracker = tracker
        self.camera = camera
        self.target = tracker.watcher.target
        self.lock = threading.Lock()
        k = node.keys
        self.pub_state = node.publisher(k.mdp_state(self.target))
        self.pub_traj = node.publisher(k.trajectory(self.target))
        self._clocks: list[m.Clock] = []
        self._frames: dict[tuple[int, int], m.CameraFrame] = {}
        self._every: dict[int, int] = {}
        self.answered = 0
        self.orchestrator = os.environ.get(ENV_ORCHESTRATOR, "")
        """The run's session (``$APPRENTICE_ORCHESTRATOR``): run/phase only from it ('': anyone's)."""
        self.foreign_phases: Counter[str] = Counter()

    @property
    def subscriptions(self) -> tuple[str, ...]:
        k = self.node.keys
        return (k.clock, k.camera_image(self.camera), k.run_phase)

    def start(self) -> None:
        k = self.node.keys
        self.node.subscribe(k.clock, m.Clock, self.on_clock)
        self.node.subscribe(k.camera_image(self.camera), m.CameraFrame, self.on_frame)
        self.node.subscribe(k.run_phase, m.RunPhase, self.on_phase)
        self.node.queryable(k.trajectory(self.target), None, lambda _k, _r: self.trajectory())
        self.node.declare_token(k.alive_observer(self.target))

    def on_clock(self, _k: str, _h: Header, c: m.Clock) -> None:
        with self.lock:
            if self._clocks and (c.episode, c.tick) <= (self._clocks[-1].episode, self._clocks[-1].tick):
                if c.episode == self._clocks[-1].episode:
                    return  # a clock seen already
            self._clocks.append(c)
            self._advance()

    def on_frame(self, _k: str, _h: Header, f: m.CameraFrame) -> None:
        with self.lock:
            self._frames[(f.episode, f.tick)] = f
            self._every[f.episode] = f.every
            self._advance()

    def _advance(self) -> None:
        """(Under ``lock``.) Answer the clocks in order, each once its frame (if it has one) is in."""
        while self._clocks:
            c = self._clocks[0]
            if self._clocks[-1].episode != c.episode:  # a reset: the older episode's clocks are moot
                self._clocks.pop(0)
                continue
            every = self._every.get(c.episode)
            frame_tick = c.tick == 0 or every is None or c.tick % every == 0
            frame = self._frames.pop((c.episode, c.tick), None)
            if frame_tick and frame is None:
                return
            self._clocks.pop(0)
            for key in [key for key in self._frames if key < (c.episode, c.tick)]:
                del self._frames[key]
            self._answer(c, frame)

    def _answer(self, c: m.Clock, frame: m.CameraFrame | None) -> None:
        obs, p = self.tracker.tick(c.episode, c.tick, c.sim_time, frame)
        live = self.tracker.live_state(c.episode)  # the filter's, now: the trajectory is lag ticks behind
        now = live[0] if live is not None else None
        self.answered += 1
        self.pub_state.put(
            m.MdpState(
                tick=c.tick,
                sim_time=c.sim_time,
                target=self.target,
                state=now if now is not None else (),
                index=state_index(now) if now is not None else 0,
                episode=c.episode,
                probability=p,
            )
        )
        if obs.became_complete or (obs.new_steps and not obs.episode.complete):
            self.pub_traj.put(self.tracker.trajectory(obs.episode))

    def on_phase(self, _k: str, h: Header, p: m.RunPhase) -> None:
        if self.orchestrator and h.src != self.orchestrator:  # as the state source's Observer does
            self.foreign_phases[h.src] += 1
            if self.foreign_phases[h.src] == 1:
                self.node.log.warning("refused run/phase from %s (not the run's session); counted", h.src)
            return
        if p.phase != "expert" or p.status != "done":
            return
        with self.lock:
            ep = self.tracker.watcher.current
            if ep is not None and not ep.complete:
                self.tracker.finish()
                self.pub_traj.put(self.tracker.trajectory(ep))

    def trajectory(self) -> m.Trajectory:
        with self.lock:
            ep = self.tracker.watcher.current
            if ep is None:
                return m.Trajectory(target=self.target, steps=(), complete=False, episode=0)
            return self.tracker.trajectory(ep)
