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
MOTION_TICKS = 5
"""A change of the smoothed state within this many ticks of motion seen is activity (the state
changes a tick or two before or after the pixels move)."""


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
    last_motion: int = -(10**9)
    """The tick the robot was last seen moving (this episode)."""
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
        pc = None if frame is None else self.count(frame, self.see(frame))
        return self.percept(episode, tick, sim_time, pc)

    def see(self, frame: m.CameraFrame) -> Percept | None:
        """What the frame shows (None: dropped, or it does not decode). Pure: no state of the tracker."""
        try:
            img = decode_image(frame)
        except FrameError:
            img = None
        return None if img is None else perceive(img, frame, self.scene)

    def count(self, frame: m.CameraFrame, pc: Percept | None) -> Percept | None:
        """Count a frame and what :meth:`see` made of it."""
        self.frames += 1
        if pc is None:
            self.dropped += 1
        elif not pc.visible:
            self.unseen += 1
        return pc

    def percept(self, episode: int, tick: int, sim_time: float, pc: Percept | None) -> tuple[Observation, float]:
        """One tick, with what its frame showed (None: no frame, or dropped): :meth:`tick` after the pixels."""
        if episode != self.episode:
            self.flush()
            self.episode = episode
            self.belief.reset()
            self.last = None
            self.recorded = []
            self.last_motion = -(10**9)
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
        if pend.moving:
            self.last_motion = pend.tick
        near = [q.moving for q in list(self.pending)[:MOTION_TICKS]]
        active_before = ep.last_active
        obs = self.watcher.on_discrete(ep, state, pend.moving, pend.tick, pend.sim_time)
        still = not any(near) and pend.tick - self.last_motion > MOTION_TICKS
        if obs.changed and still and active_before is not None and not ep.complete:
            # a change of state with no motion seen around it (the belief's model at work, e.g. a
            # drop it comes to believe in while the arm stays out over the bin) is not activity:
            # the robot's idle time runs from the last motion the camera saw
            ep.last_active = active_before
        return obs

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


PIPELINE_TICKS = 1
"""The observer answers ``Clock(tick=k)`` with its estimate of tick ``k - PIPELINE_TICKS`` (from the
frames up to that tick): the camera renders frame ``k`` and the observer reads it while the sim
steps to ``k + 1``, instead of the sim waiting for both every tick."""


class CameraObserver:
    """The process around a :class:`CameraTracker`: clock and frames in, mdp_state and trajectory out.

    A frame is perceived (decoded and read: the costly part) as soon as it comes, on the frame's
    own callback; the belief takes the percepts in tick order. With ``pipeline`` = d ticks, the
    answer to ``Clock(tick=k)`` waits for the percept of tick ``k - d`` only (when that is a frame
    tick) and carries the estimate of that tick: the camera and perception of tick ``k - d`` run
    while the sim and the controllers do ticks ``k - d + 1 .. k``. Whatever the timing, the answer
    to tick ``k`` is a function of the frames up to ``k - d``, so runs stay deterministic; the last
    ``d`` frames of an episode are never read."""

    def __init__(self, node: Node, tracker: CameraTracker, camera: str, pipeline: int = PIPELINE_TICKS) -> None:
        if pipeline < 0:
            raise ValueError(f"pipeline={pipeline} must be >= 0 ticks")
        self.node = node
        self.tracker = tracker
        self.camera = camera
        self.pipeline = pipeline
        self.target = tracker.watcher.target
        self.lock = threading.Lock()
        k = node.keys
        self.pub_state = node.publisher(k.mdp_state(self.target))
        self.pub_traj = node.publisher(k.trajectory(self.target))
        self._clocks: list[m.Clock] = []
        self._recent: dict[tuple[int, int], m.Clock] = {}
        """The clocks of the last ``pipeline`` ticks (their sim time is the estimate's)."""
        self._percepts: dict[tuple[int, int], Percept | None] = {}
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
        pc = self.tracker.see(f)  # the pixels, outside the lock: clocks are answered meanwhile
        with self.lock:
            self._percepts[(f.episode, f.tick)] = self.tracker.count(f, pc)
            self._every[f.episode] = f.every
            self._advance()

    def _advance(self) -> None:
        """(Under ``lock``.) Answer the clocks in order, each once the percept of its tick minus the
        pipeline (if that tick has a frame) is in."""
        while self._clocks:
            c = self._clocks[0]
            if self._clocks[-1].episode != c.episode:  # a reset: the older episode's clocks are moot
                self._clocks.pop(0)
                continue
            j = c.tick - self.pipeline
            if j >= 0:
                every = self._every.get(c.episode)
                frame_tick = j == 0 or every is None or j % every == 0
                key = (c.episode, j)
                if frame_tick and key not in self._percepts:
                    return
                pc = self._percepts.pop(key, None)
                shown = self._recent.get(key, c)
            self._clocks.pop(0)
            self._recent[(c.episode, c.tick)] = c
            for old in [x for x in self._recent if x[0] != c.episode or x[1] < j]:
                del self._recent[old]
            for old in [x for x in self._percepts if x < (c.episode, j)]:
                del self._percepts[old]
            if j >= 0:
                self._answer(c, shown, pc)
            else:
                self._publish(c, None, 0.0)

    def _answer(self, c: m.Clock, shown: m.Clock, pc: Percept | None) -> None:
        """Answer ``c`` with the belief of tick ``shown`` (``c`` minus the pipeline) after its percept."""
        obs, p = self.tracker.percept(shown.episode, shown.tick, shown.sim_time, pc)
        live = self.tracker.live_state(shown.episode)  # the filter's: the trajectory is lag ticks behind
        self._publish(c, live[0] if live is not None else None, p)
        if obs.became_complete or (obs.new_steps and not obs.episode.complete):
            self.pub_traj.put(self.tracker.trajectory(obs.episode))

    def _publish(self, c: m.Clock, now: tuple[int, ...] | None, p: float) -> None:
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
