"""The debris task on the real stack as a Gymnasium environment: PyBullet physics, OMPL plans and
the controllers, over Zenoh, one MDP action per ``step``.

:class:`SimDebrisEnv` launches, through :class:`services.run.launcher.Launcher` on a loopback hub of
its own, the services of ``deploy/sim_env.toml`` - those ``apprentice run`` uses: ``sim_host``, the
expert's controller (its own policy, from ``expert_weights``), the observer of the expert, and the
learner's controller, here in the ``agent`` role (:mod:`robots.agent`) - and drives them as the
orchestrator does, with ``sim/reset`` and ``sim/control``. The environment's agent is the learner robot:

* ``reset(seed=s)`` resets the world with seed ``s`` (the world of ``apprentice run --seed s``'s
  first trial); each later ``reset()`` without a seed takes the next seed, as the run's next trial
  does; a first ``reset()`` without any seed draws one from ``np_random``. ``options={"world_seed":
  n}`` names the world directly. It returns the first decision point of the episode.
* ``step(a)`` publishes :class:`protocols.messages.AgentAction` on ``<ns>/robots/learner/action``
  for the decision point the robot published on ``<ns>/robots/learner/decision``; the robot runs
  the skill (plans, drives, grasps - whatever the sim makes of it) and publishes its next decision
  point when the skill has ended. The lockstep waits for the agent between the two, so the world
  (the expert included) stands still while the caller thinks: an episode is a function of its
  world seed and the actions (and so ``check_env``'s determinism checks hold).

Observation: with the expert (``expert=True``, the default) ``Discrete(23328)``, the joint state
index :func:`protocols.task.joint_index` of ``(xE, yE, handE, armE, xL, yL, handL, armL, empty)`` -
the expert's part being the observer's estimate of the tick before the decision (what the
learner's best response acts on) and the rest the robot's own discretised state; with
``expert=False`` (the learner alone, the expert parked) ``Discrete(216)``, the robot's own state
index :func:`protocols.task.state_index`. Action ``Discrete(8)``: :data:`protocols.task.ACTIONS`.
Reward ``weights . features(s, a)`` (:func:`protocols.task.features`) on the robot's own state
``s`` at the decision. An episode terminates when the robot sees the table empty and its hand empty,
and truncates after ``max_steps`` actions or ``max_sim_s`` simulated seconds.

``info``: ``state`` (own), ``expert_state`` (with the expert), ``tick``, ``sim_time``,
``world_seed``, and after a step ``action`` and ``status`` (the skill's end: succeeded or failed).

The processes end at :meth:`close`, when the environment is garbage-collected, and at interpreter
exit, whatever happened before (a failed start included). Registered as :data:`ENV_ID`.
"""

from __future__ import annotations

import itertools
import math
import os
import socket
import threading
import time
import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from protocols import messages as m
from protocols import task
from protocols.codec import Header
from protocols.errors import Failure
from protocols.node import Node, QueryFailed
from protocols.session import Settings
from services.run.launcher import Launcher, LaunchError, LaunchFailed, Manifest, manifest_from_dict
from services.run.orchestrator.topology import read_manifest, run_manifest

from .debris import Index, check_action, state_text

ENV_ID = "apprentice/SimDebris-v0"
DEFAULT_MANIFEST = Path(__file__).resolve().parents[2] / "deploy" / "sim_env.toml"
"""``deploy/sim_env.toml`` of the source tree: the env's services."""
EXPERT, LEARNER = "expert", "learner"
WAIT_FOREVER_S = 7 * 86_400.0
"""sim_host's ``--tick-timeout`` and the expert's ``--clock-timeout``: the lockstep waits for the
agent's next action as long as the caller takes (a week; the processes end with the env)."""
_COUNT = itertools.count(1)
_SESSION_PID: dict[str, int] = {}
"""``{"pid": p}``: the process that opened an env's Zenoh session (a fork inherits this, not a working runtime)."""
FORK_NOTE = (
    "this process was forked from one that had opened a Zenoh session (an earlier SimDebrisEnv), and "
    "Zenoh does not survive fork: start workers with the spawn or forkserver method, e.g. "
    "gymnasium.make_vec(..., vectorization_mode='async', vector_kwargs={'context': 'spawn'})"
)


class SimEnvError(Failure, RuntimeError):
    """The stack did not start or stopped answering; the message says what and where the logs are."""


def free_endpoint() -> str:
    """A loopback TCP endpoint on a port that was free a moment ago (the env's own hub)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def build_manifest(cfg: SimEnvConfig) -> dict[str, Any]:
    """The services of the environment, as a launcher manifest dict: ``cfg.manifest``
    (:data:`DEFAULT_MANIFEST`) filled in as apprentice run fills in its own
    (:func:`services.run.orchestrator.topology.run_manifest`): the expert's controller and the observer
    only with the expert, the recorder only with ``record``, the lockstep's waits at
    :data:`WAIT_FOREVER_S`."""
    p = task.DEFAULT_PARAMS
    path = Path(cfg.manifest) if cfg.manifest is not None else DEFAULT_MANIFEST
    variables = {
        "robots": f"{EXPERT}:{p.expert_lane},{LEARNER}:{p.learner_lane}",
        "n_debris": str(cfg.n_debris),
        "control_dt": repr(float(cfg.control_dt)),
        "physics_dt": repr(float(cfg.physics_dt)),
        "expert_weights": task.format_weights(cfg.expert_weights),
        "recording": str(cfg.record or ""),
        "alone": "" if cfg.expert else "--alone",
        "wait_s": repr(WAIT_FOREVER_S),
    }
    conditions = {"record": cfg.record is not None, "observer": cfg.expert}
    conditions.update(team=False, physics=False, view=False)  # the run's others: none of them here
    return run_manifest(read_manifest(path), variables, conditions, {"workers": 0}, source=str(path))


class _Inbox:
    """What the env's subscriptions receive, under one condition.

    Kept apart from the env so that the Zenoh callbacks hold no reference to it: the env can be
    garbage-collected (and its processes ended) while its session is open."""

    def __init__(self) -> None:
        self.cv = threading.Condition()
        self.decisions: dict[tuple[int, int], m.MdpState] = {}
        self.estimates: dict[tuple[int, int], tuple[int, ...]] = {}
        self.ends: dict[tuple[int, int], str] = {}
        """(episode, skill step) -> how the learner's skill ended."""
        self.episode = 0
        self.clock: tuple[int, int] = (0, -1)
        """(episode, tick) of the newest clock: every event up to that tick has come (sim_host
        publishes a tick's events before its clock)."""
        self.locks: dict[int, int] = {}
        """episode -> tick of its hard lock (a ``trial_end`` event)."""

    def on_clock(self, _key: str, _h: Header, msg: m.Clock) -> None:
        with self.cv:
            if (msg.episode, msg.tick) > self.clock:
                self.clock = (msg.episode, msg.tick)
                self.cv.notify_all()

    def on_events(self, _key: str, _h: Header, msg: m.Events) -> None:
        if any(e.kind == "trial_end" for e in msg.events):
            with self.cv:
                self.locks.setdefault(msg.episode, msg.tick)
                self.cv.notify_all()

    def on_decision(self, _key: str, _h: Header, msg: m.MdpState) -> None:
        with self.cv:
            if msg.episode >= self.episode:
                self.decisions[(msg.episode, msg.tick)] = msg
                self.cv.notify_all()

    def on_estimate(self, _key: str, _h: Header, msg: m.MdpState) -> None:
        with self.cv:
            if msg.episode >= self.episode:
                self.estimates[(msg.episode, msg.tick)] = tuple(msg.state)
                if len(self.estimates) > 4096:  # an episode's last ticks are enough
                    newest = max(self.estimates)
                    for k in [k for k in self.estimates if k[0] != newest[0] or k[1] < newest[1] - 2048]:
                        del self.estimates[k]
                self.cv.notify_all()

    def on_skill(self, _key: str, _h: Header, msg: m.Skill) -> None:
        if msg.status in ("succeeded", "failed"):
            with self.cv:
                self.ends[(msg.episode, msg.step)] = msg.status
                self.cv.notify_all()

    def new_episode(self, episode: int) -> None:
        with self.cv:
            self.episode = episode
            for d in (self.decisions, self.estimates, self.ends):
                for k in [k for k in d if k[0] < episode]:
                    del d[k]


def _shutdown(launcher: Launcher) -> None:
    """End every process of the env (the finalizer: also at garbage collection and at exit)."""
    try:
        launcher.stop(timeout=60.0)
    except RuntimeError:
        pass


@dataclass(frozen=True)
class SimEnvConfig:
    """How :class:`SimDebrisEnv` runs the stack (each field a keyword of the env too).

    ``expert``: the expert robot plays its own policy beside the learner (observation: the joint
    state) or is parked (observation: the learner's own state); ``expert_weights``: the expert's
    reward, which its controller solves for its policy; ``n_debris``: debris on the table (a small
    world resets and runs faster); ``max_steps`` / ``max_sim_s``: truncation; ``control_dt`` /
    ``physics_dt``: the sim's periods (``apprentice run``'s defaults); ``step_timeout``: wall
    seconds a step, or a reset, may take before :class:`SimEnvError`; ``start_timeout``: wall
    seconds for the processes to be ready; ``log_dir``: the services' logs (default a new temporary
    directory); ``record``: an MCAP file to record every message to (default none); ``manifest``:
    the services' launch manifest (default :data:`DEFAULT_MANIFEST`, ``deploy/sim_env.toml``).
    """

    expert: bool = True
    expert_weights: tuple[float, ...] = task.TRUE_WEIGHTS
    n_debris: int = 2
    max_steps: int = 200
    max_sim_s: float = 600.0
    control_dt: float = 0.2
    physics_dt: float = 1.0 / 240.0
    step_timeout: float = 120.0
    start_timeout: float = 180.0
    log_dir: str | None = None
    record: str | None = None
    manifest: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.expert, bool):
            raise ValueError(f"expert={self.expert!r}: expected True or False")
        object.__setattr__(self, "expert_weights", task.parse_weights(self.expert_weights, what="expert_weights"))
        if not isinstance(self.n_debris, int) or not 1 <= self.n_debris <= 12:
            raise ValueError(f"n_debris={self.n_debris!r}: expected an int in 1..12")
        if not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise ValueError(f"max_steps={self.max_steps!r}: expected an int >= 1")
        for name in ("max_sim_s", "control_dt", "physics_dt", "step_timeout", "start_timeout"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name}={v!r}: expected a finite number > 0")
        if self.physics_dt > self.control_dt:
            raise ValueError(f"physics_dt={self.physics_dt!r}: must not exceed control_dt={self.control_dt!r}")


class SimDebrisEnv(gym.Env[Index, Index]):
    """The learner robot of the real stack, one MDP action per step (module docstring).

    ``weights``: the reward over :data:`protocols.task.FEATURES` (default the default expert's);
    ``config``: how the stack runs (:class:`SimEnvConfig`), and any of its fields as a keyword on
    top of it (``SimDebrisEnv(expert=False, n_debris=4)``, also through ``gymnasium.make``).
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}  # noqa: RUF012 - gymnasium's convention

    def __init__(
        self,
        weights: Sequence[float] | str = task.TRUE_WEIGHTS,
        *,
        config: SimEnvConfig | None = None,
        render_mode: str | None = None,
        **options: Any,
    ) -> None:
        self.weights = task.parse_weights(weights, what="weights")
        known = {f.name for f in fields(SimEnvConfig)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValueError(f"{unknown[0]}: not an option of SimDebrisEnv (known: {', '.join(sorted(known))})")
        cfg = replace(config if config is not None else SimEnvConfig(), **options)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}: expected None or one of {self.metadata['render_modes']}")
        self.config = cfg
        self.expert = cfg.expert
        self.render_mode = render_mode
        self.observation_space = spaces.Discrete(task.N_JOINT_STATES if cfg.expert else task.N_STATES)
        self.action_space = spaces.Discrete(task.N_ACTIONS)
        self.step_timeout = float(cfg.step_timeout)
        self._inbox = _Inbox()
        self._world_seed: int | None = None
        self._decision: m.MdpState | None = None
        self._steps = 0
        self._last: tuple[str, str] | None = None
        self._expert_state: tuple[int, ...] = ()
        if _SESSION_PID.get("pid", os.getpid()) != os.getpid():
            raise SimEnvError(FORK_NOTE)  # the launcher's session would hear nothing: fail now, not after 120 s
        manifest = build_manifest(cfg)
        ns = f"simenv{os.getpid()}x{next(_COUNT)}"
        spec = manifest_from_dict(manifest, source=str(cfg.manifest or DEFAULT_MANIFEST))
        self._launcher = Launcher(spec, Settings(namespace=ns), log_dir=cfg.log_dir, hub=free_endpoint())
        self.log_dir = self._launcher.log_dir
        self._finalizer = weakref.finalize(self, _shutdown, self._launcher)
        _SESSION_PID["pid"] = os.getpid()
        try:
            self._start_launcher(spec, ns, cfg.log_dir)
            self._launcher.wait_ready(timeout=float(cfg.start_timeout))
            self._subscribe()
        except (LaunchError, LaunchFailed, TimeoutError) as e:
            self.close()
            raise SimEnvError(f"the services did not start: {e} (logs in {self.log_dir})") from None
        except BaseException:
            self.close()
            raise

    def _start_launcher(self, spec: Manifest, ns: str, log_dir: str | None, attempts: int = 3) -> None:
        """Start the launcher; its hub's port was free a moment ago, and when another process took
        it in between (the launcher's session cannot listen there) try another, nothing having
        started yet."""
        for attempt in range(attempts):
            try:
                self._launcher.start()
                return
            except LaunchError:
                if attempt == attempts - 1:
                    raise
            self._finalizer.detach()
            self._launcher = Launcher(spec, Settings(namespace=ns), log_dir=log_dir, hub=free_endpoint())
            self.log_dir = self._launcher.log_dir
            self._finalizer = weakref.finalize(self, _shutdown, self._launcher)

    def _subscribe(self) -> None:
        node = self._launcher.node
        keys = node.keys
        inbox = self._inbox
        node.subscribe(keys.robot_decision(LEARNER), m.MdpState, inbox.on_decision)
        node.subscribe(keys.robot_skill(LEARNER), m.Skill, inbox.on_skill)
        node.subscribe(keys.clock, m.Clock, inbox.on_clock)
        node.subscribe(keys.events, m.Events, inbox.on_events)
        if self.expert:
            node.subscribe(keys.mdp_state(EXPERT), m.MdpState, inbox.on_estimate)
        self._pub_action = node.publisher(keys.robot_action(LEARNER))

    # ------------------------------------------------------------ the stack

    @property
    def node(self) -> Node:
        """The env's Zenoh session (the launcher's; role ``orchestrator``)."""
        return self._launcher.node

    @property
    def hub(self) -> str:
        """The loopback endpoint of the env's own hub: another session may connect to it to watch
        (``apprentice topic echo --connect HUB --namespace NS``, ``apprentice view``); only the env's
        session may reset or start the sim."""
        hub = self._launcher.hub
        assert hub is not None
        return hub

    @property
    def pids(self) -> dict[str, int]:
        """Process id of each service (while it runs)."""
        return {n: s.pid for n, s in self._launcher.status().items() if s.pid is not None}

    def _query(self, key: str, req: Any, reply_cls: type[Any]) -> Any:
        try:
            rep = self.node.query_one(key, req, reply_cls, timeout=min(self.step_timeout, 60.0))
        except QueryFailed as e:
            raise SimEnvError(f"{e} (logs in {self.log_dir})") from None
        if not rep.ok:
            raise SimEnvError(f"{key}: {rep.detail}")
        return rep

    def _control(self, command: str) -> m.SimStatus:
        rep: m.SimStatus = self._query(self.node.keys.control, m.ControlRequest(command=command), m.SimStatus)
        return rep

    def _wait(self, ready: Callable[[], Any], what: str, timeout: float | None = None) -> Any:
        """``ready()``'s first truthy value (called under the inbox's lock), or SimEnvError after
        ``timeout`` (default ``step_timeout``) or when a service fails."""
        inbox = self._inbox
        deadline = time.monotonic() + (self.step_timeout if timeout is None else timeout)
        with inbox.cv:
            while True:
                got = ready()
                if got:
                    return got
                failure = self._launcher.failure
                if failure:
                    raise SimEnvError(f"{what}: a service failed: {failure} (logs in {self.log_dir})")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise SimEnvError(f"{what}: nothing within {self.step_timeout:g} s (logs in {self.log_dir})")
                inbox.cv.wait(min(left, 0.2))

    def _next_decision(self, episode: int, after: int) -> m.MdpState:
        d = self._inbox.decisions

        def ready() -> m.MdpState | None:
            later = [k for k in d if k[0] == episode and k[1] > after]
            return d[min(later)] if later else None

        got: m.MdpState = self._wait(ready, f"the learner's decision in episode {episode} after tick {after}")
        return got

    def _observe(self, dec: m.MdpState) -> tuple[Index, dict[str, Any]]:
        own = tuple(int(v) for v in dec.state)
        info: dict[str, Any] = {
            "state": own,
            "tick": int(dec.tick),
            "sim_time": float(dec.sim_time),
            "world_seed": self._world_seed,
        }
        if not self.expert:
            return task.state_index(own), info
        est = self._inbox.estimates
        key = (dec.episode, dec.tick - 1)  # the learner acts at tick k on the estimate of tick k - 1
        e = self._wait(lambda: est.get(key), f"the observer's estimate of the expert at tick {key[1]}", timeout=10.0)
        self._expert_state = tuple(int(v) for v in e)
        info["expert_state"] = self._expert_state
        joint = (*self._expert_state[:4], *own[:4], own[4])
        return task.joint_index(joint), info

    # ------------------------------------------------------------ gymnasium API

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Index, dict[str, Any]]:
        super().reset(seed=seed)
        opts = dict(options or {})
        unknown = sorted(set(opts) - {"world_seed"})
        if unknown:
            raise ValueError(f"options: unknown key(s) {unknown}; known: ['world_seed']")
        if self._finalizer is None or not self._finalizer.alive:
            raise RuntimeError("the environment is closed")
        if "world_seed" in opts:
            ws = opts["world_seed"]
            if not isinstance(ws, (int, np.integer)) or ws < 0:
                raise ValueError(f"options['world_seed']={ws!r}: expected an int >= 0")
            world_seed = int(ws)
        elif seed is not None:
            world_seed = int(seed)
        elif self._world_seed is None:
            world_seed = int(self.np_random.integers(0, 2**31 - 1))
        else:
            world_seed = self._world_seed + 1
        if world_seed < 0:
            raise ValueError(f"seed={seed!r}: expected an int >= 0")
        self._world_seed = world_seed
        p = task.DEFAULT_PARAMS
        req = m.ResetRequest(
            seed=world_seed,
            n_debris=self.config.n_debris,
            robots=(
                m.RobotStart(name=EXPERT, lane=p.expert_lane, row=p.start_row, active=self.expert),
                m.RobotStart(name=LEARNER, lane=p.learner_lane, row=p.start_row, active=True),
            ),
        )
        self._control("pause")  # the new episode starts from a stopped clock, as a phase of apprentice run does
        rep: m.ResetReply = self._query(self.node.keys.reset, req, m.ResetReply)
        self._inbox.new_episode(rep.episode)
        self._control("start")
        self._decision = self._next_decision(rep.episode, -1)
        self._steps = 0
        self._last = None
        return self._observe(self._decision)

    def step(self, action: Index) -> tuple[Index, SupportsFloat, bool, bool, dict[str, Any]]:
        a = check_action(action)
        dec = self._decision
        if dec is None:
            raise RuntimeError("call reset() before step()")
        own = tuple(int(v) for v in dec.state)
        reward = float(np.dot(self.weights, task.features(own, a)))
        self._steps += 1
        step = self._steps
        self._pub_action.put(m.AgentAction(episode=dec.episode, tick=dec.tick, action=task.ACTIONS[a], step=step))
        nxt = self._next_decision(dec.episode, dec.tick)
        inbox = self._inbox
        here = (nxt.episode, nxt.tick)
        self._wait(lambda: inbox.clock >= here, f"the clock of tick {nxt.tick}", 10.0)
        lock = inbox.locks.get(nxt.episode, -1)
        hard_lock = 0 <= lock <= nxt.tick
        if hard_lock and dec.tick >= lock:
            status = "failed"  # a step after the lock: nothing ran
        else:
            status = self._wait(
                lambda: inbox.ends.get((dec.episode, step)), f"the end of the learner's action {step}", 10.0
            )
        self._decision = nxt
        self._last = (task.ACTIONS[a], status)
        obs, info = self._observe(nxt)
        info.update(action=task.ACTIONS[a], status=status, hard_lock=hard_lock)
        s = info["state"]
        terminated = hard_lock or (s[4] == task.IS_EMPTY and s[2] == task.H_NONE)
        truncated = not terminated and (step >= self.config.max_steps or nxt.sim_time >= self.config.max_sim_s)
        return obs, reward, terminated, truncated, info

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        dec = self._decision
        if dec is None:
            return "not reset"
        text = f"t={self._steps} tick={dec.tick} sim={dec.sim_time:.1f}s learner {state_text(dec.state)}"
        if self.expert and self._expert_state:
            text += f" | expert {state_text(self._expert_state)}"
        last = "-" if self._last is None else f"{self._last[0]} ({self._last[1]})"
        return f"{text} last={last}"

    def close(self) -> None:
        """End the processes (idempotent; also runs when the env is garbage-collected)."""
        self._finalizer()
        self._decision = None


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="services.envs.sim_env:SimDebrisEnv")
