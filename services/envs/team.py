"""The expert and the learner on the joint state space, as a PettingZoo parallel environment.

Agents ``"expert"`` and ``"learner"`` (``expert="agent"``), or the learner alone with the expert
part of the environment playing the optimal policy of its weights (``expert="policy"``). Every
agent observes the whole joint state as ``Discrete(23328)`` (:func:`protocols.task.joint_index`)
and acts with ``Discrete(8)`` (:data:`protocols.task.ACTIONS`).

Dynamics, the model of :mod:`services.nodes.planner.joint` and :mod:`services.nodes.planner.bayes`:

* outside a collision each robot moves by the single-robot designer model on its own state (its
  part of the joint state plus the shared ``empty``), independently, in its own lane
  (``params.expert_lane``, ``params.learner_lane``); the table is shared: ``empty' = empty'_E or
  empty'_L`` (a pickup that empties the table empties it for both);
* in S_I (both robots at the pickup row, :func:`protocols.task.is_interaction`) the pair collides
  with the probability :meth:`services.nodes.planner.bayes.AbstractSampler.collision_prob` gives the
  learner's action (``p_collision`` for an interaction action - extend, close, pickup, drop,
  noop - and 0 for a goto; one uniform is drawn at every step in S_I, as that sampler does). A
  collision changes nothing (:func:`services.nodes.planner.joint.collision_successor`) and both robots
  get ``collision_penalty`` on top of their reward.

Rewards: each agent its own ``weights . features(s, a)`` on its single-robot state and action
(``expert_weights``, ``learner_weights``), plus ``collision_penalty`` when the pair collides - the
reward the best response plans with (``R + collision_penalty * P(collision)``) in expectation.
An episode terminates when the table is empty and both hands are empty and truncates after
``max_steps`` steps; then every agent is done and ``agents`` is empty.
"""

from __future__ import annotations

from bisect import bisect_right
from collections.abc import Sequence
from typing import Any, Literal

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from protocols import task
from services.nodes.planner.bayes import AbstractSampler

from .debris import build_tables, check_action, state_text

EXPERT, LEARNER = "expert", "learner"
ExpertMode = Literal["agent", "policy"]
EXPERT_MODES: tuple[ExpertMode, ...] = ("agent", "policy")
_HANDARM = len(task.HAND) * len(task.ARM)


def expert_policy_of(params: task.TaskParams, weights: Sequence[float]) -> np.ndarray:
    """The expert's optimal single-robot policy ``pi[s]`` under ``weights`` (lowest index among ties)."""
    from services.nodes.planner.mdp import debris_mdp
    from services.nodes.planner.measures import truth

    policy: np.ndarray = truth(debris_mdp(params), np.asarray(weights, dtype=float)).policy
    return policy.astype(np.int64)


class TeamEnv(ParallelEnv):  # type: ignore[misc]  # pettingzoo has no type information: its base is Any
    """Two robots on the joint debris MDP (module docstring).

    ``expert="agent"``: both agents act; ``"policy"``: the expert plays ``expert_policy`` (default:
    optimal for ``expert_weights``) and ``"learner"`` is the only agent. ``p_collision``: a float, or
    one value per :data:`protocols.task.INTERACTION_ACTIONS` action. ``reset(options={"state": j})``
    starts from another joint state (an index or a 9-tuple). Each agent's info has the decoded joint
    ``state``, whether the step was a ``collision`` and the ``expert_action`` taken.
    """

    metadata: dict[str, Any] = {  # noqa: RUF012 - pettingzoo's convention
        "name": "apprentice_team_v0",
        "render_modes": ["ansi"],
        "render_fps": 4,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        *,
        expert: ExpertMode = "agent",
        expert_weights: Sequence[float] | str = task.TRUE_WEIGHTS,
        learner_weights: Sequence[float] | str = task.TRUE_WEIGHTS,
        expert_policy: Sequence[int] | np.ndarray | None = None,
        params: task.TaskParams = task.DEFAULT_PARAMS,
        p_collision: float | Sequence[float] = 0.95,
        collision_penalty: float = -20.0,
        max_steps: int = 500,
        render_mode: str | None = None,
    ) -> None:
        if expert not in EXPERT_MODES:
            raise ValueError(f"expert={expert!r}: expected one of {list(EXPERT_MODES)}")
        w_e = task.parse_weights(expert_weights, what="expert_weights")
        w_l = task.parse_weights(learner_weights, what="learner_weights")
        if max_steps < 1:
            raise ValueError(f"max_steps={max_steps} must be >= 1")
        if not np.isfinite(collision_penalty):
            raise ValueError(f"collision_penalty={collision_penalty} is not a finite number")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}: expected None or one of {self.metadata['render_modes']}")
        pc: float | tuple[float, ...]
        if isinstance(p_collision, (int, float)):
            pc = float(p_collision)
            bad = not 0.0 <= pc <= 1.0
        else:
            pc = tuple(float(p) for p in p_collision)
            if len(pc) != len(task.INTERACTION_ACTIONS):
                names = list(task.INTERACTION_ACTIONS)
                raise ValueError(f"p_collision needs one value per interaction action {names}, got {len(pc)}")
            bad = not all(0.0 <= p <= 1.0 for p in pc)
        if bad:
            raise ValueError(f"p_collision={p_collision!r} is not a probability")
        self.expert_mode: ExpertMode = expert
        self.params = params
        self.max_steps = int(max_steps)
        self.render_mode = render_mode
        self.collision_penalty = float(collision_penalty)
        self.sampler = AbstractSampler(params, pc)
        self.p_collision = pc
        self._p_coll = tuple(self.sampler.collision_prob(a) for a in range(task.N_ACTIONS))

        self.expert_tables = build_tables(params, w_e)
        self.learner_tables = build_tables(params, w_l)
        self.expert_weights = self.expert_tables.weights
        self.learner_weights = self.learner_tables.weights
        self.expert_policy: np.ndarray | None = None
        if expert == "policy":
            pol = expert_policy_of(params, w_e) if expert_policy is None else np.asarray(expert_policy)
            if pol.shape != (task.N_STATES,) or not np.issubdtype(pol.dtype, np.integer):
                raise ValueError(f"expert_policy must be {task.N_STATES} action indices, got shape {pol.shape}")
            if pol.min() < 0 or pol.max() >= task.N_ACTIONS:
                raise ValueError(f"expert_policy has actions outside 0..{task.N_ACTIONS - 1}")
            self.expert_policy = pol.astype(np.int64)
        self._pol: tuple[int, ...] = () if self.expert_policy is None else tuple(int(a) for a in self.expert_policy)

        self.possible_agents: list[str] = [EXPERT, LEARNER] if expert == "agent" else [LEARNER]
        self.agents: list[str] = []
        self._obs_spaces = {a: spaces.Discrete(task.N_JOINT_STATES) for a in self.possible_agents}
        self._act_spaces = {a: spaces.Discrete(task.N_ACTIONS) for a in self.possible_agents}
        self.observation_spaces = dict(self._obs_spaces)
        self.action_spaces = dict(self._act_spaces)

        parts = tuple(task.robot_part_of(p) for p in range(task.N_ROBOT_PART))
        self._parts = parts
        self._at_pickup = tuple(p[1] == params.pickup_row for p in parts)
        self._hand_none = tuple(p[2] == task.H_NONE for p in parts)
        e0 = task.start_state(params.expert_lane, params)
        l0 = task.start_state(params.learner_lane, params)
        self.start: task.JointState = (*e0[:4], *l0[:4], task.NOT_EMPTY)
        self._rng: np.random.Generator | None = None
        self._e = self._l = self._empty = -1
        self._t = 0
        self._last: tuple[int, int] | None = None
        self._collided = False

    # ------------------------------------------------------------ spaces

    def observation_space(self, agent: str) -> gymnasium.spaces.Space[Any]:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Space[Any]:
        return self._act_spaces[agent]

    # ------------------------------------------------------------ state

    @property
    def joint(self) -> int:
        """The current joint state index (-1 before the first reset)."""
        if self._e < 0:
            return -1
        return (self._e * task.N_ROBOT_PART + self._l) * 2 + self._empty

    def decoded(self) -> task.JointState:
        """The current joint state ``(xE, yE, handE, armE, xL, yL, handL, armL, empty)``."""
        if self._e < 0:
            raise RuntimeError("call reset() first")
        return (*self._parts[self._e], *self._parts[self._l], self._empty)

    def state(self) -> np.ndarray:
        """The global state: the decoded joint state as an int array of 9."""
        return np.array(self.decoded(), dtype=np.int64)

    def in_interaction(self) -> bool:
        """Whether the current joint state is in S_I."""
        return self._e >= 0 and self._at_pickup[self._e] and self._at_pickup[self._l]

    # ------------------------------------------------------------ API

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, int], dict[str, dict[str, Any]]]:
        if seed is not None or self._rng is None:
            self._rng, _ = seeding.np_random(seed)
        start: Any = (options or {}).get("state")
        if start is None:
            j = task.joint_index(self.start)
        elif isinstance(start, (int, np.integer)):
            j = int(start)
            task.joint_of(j)  # validates the index
        else:
            j = task.joint_index(start)
        rest, self._empty = divmod(j, 2)
        self._e, self._l = divmod(rest, task.N_ROBOT_PART)
        self._t = 0
        self._last = None
        self._collided = False
        self.agents = list(self.possible_agents)
        info = {"state": self.decoded(), "collision": False, "expert_action": None}
        return {a: j for a in self.agents}, {a: dict(info) for a in self.agents}

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[dict[str, int], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict[str, Any]]]:
        if not self.agents:
            raise RuntimeError("no live agents: call reset() first")
        rng = self._rng
        assert rng is not None
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for agent(s) {missing}")
        e, lp, em = self._e, self._l, self._empty
        s_e, s_l = e * 2 + em, lp * 2 + em
        a_l = check_action(actions[LEARNER], "learner action")
        a_e = self._pol[s_e] if self.expert_policy is not None else check_action(actions[EXPERT], "expert action")
        row_e, row_l = s_e * 8 + a_e, s_l * 8 + a_l
        r_e = self.expert_tables.reward[row_e]
        r_l = self.learner_tables.reward[row_l]
        collision = False
        if self._at_pickup[e] and self._at_pickup[lp]:  # S_I: AbstractSampler's rule
            collision = rng.random() < self._p_coll[a_l]
        if collision:
            r_e += self.collision_penalty
            r_l += self.collision_penalty
        else:
            te, tl = self.expert_tables, self.learner_tables
            n_e = te.succ[row_e][bisect_right(te.cum[row_e], rng.random())]
            n_l = tl.succ[row_l][bisect_right(tl.cum[row_l], rng.random())]
            self._e, self._l, self._empty = n_e >> 1, n_l >> 1, (n_e | n_l) & 1
        self._t += 1
        self._last = (a_e, a_l)
        self._collided = collision
        j = (self._e * task.N_ROBOT_PART + self._l) * 2 + self._empty
        terminated = bool(self._empty) and self._hand_none[self._e] and self._hand_none[self._l]
        truncated = not terminated and self._t >= self.max_steps
        live = self.agents
        rewards = {EXPERT: r_e, LEARNER: r_l}
        info = {"state": self.decoded(), "collision": collision, "expert_action": a_e}
        out = (
            {a: j for a in live},
            {a: rewards[a] for a in live},
            dict.fromkeys(live, terminated),
            dict.fromkeys(live, truncated),
            {a: dict(info) for a in live},
        )
        if terminated or truncated:
            self.agents = []
        return out

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        if self._e < 0:
            return "not reset"
        j = self.decoded()
        s_e, s_l = task.split_joint(j)
        last = "-" if self._last is None else f"{task.ACTIONS[self._last[0]]}/{task.ACTIONS[self._last[1]]}"
        hit = " COLLISION" if self._collided else ""
        return f"t={self._t} expert[{state_text(s_e)}] learner[{state_text(s_l)}] last={last}{hit}"

    def close(self) -> None:
        pass


# ---------------------------------------------------------------- a team of any size


class TeamSpecEnv(ParallelEnv):  # type: ignore[misc]  # pettingzoo has no type information: its base is Any
    """A team of any size (:class:`protocols.team.TeamSpec`, ``"expert,learner,learner"``) on the
    abstract model of :class:`services.nodes.planner.team_sim.TeamWorld`: every robot in its lane,
    the team's one table of exactly ``n_debris`` debris, each adjacent pair in S_I colliding with
    the abstract model's probability (a learner's interaction action; either one's between
    learners; never between experts), a collided pair staying where it is.

    Agents are the robots' names (``expert="agent"``), or the learners alone with every expert
    playing its optimal policy (``expert="policy"``). Each agent observes its neighbourhood - its
    neighbours' and its own lane-local state - as ``Discrete(team.policy_size(r))``, the index
    :meth:`protocols.team.TeamSpec.policy_index` gives and the decomposed best response's tables
    use, and acts with ``Discrete(8)``. Rewards: the agent's ``weights . features`` of its own
    state and action, plus ``collision_penalty`` for each collision of a pair it is in. The
    episode terminates when the table and every hand are empty and truncates after ``max_steps``.
    ``state()`` is every robot's ``(lane, y, hand, arm)`` and the table flag. The two-robot
    :class:`TeamEnv` (the thesis's joint state space) is unchanged."""

    metadata: dict[str, Any] = {  # noqa: RUF012 - pettingzoo's convention
        "name": "apprentice_team_spec_v0",
        "render_modes": ["ansi"],
        "render_fps": 4,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        team: str | Any = "expert,learner",
        *,
        expert: ExpertMode = "policy",
        weights: Sequence[float] | str = task.TRUE_WEIGHTS,
        p_collision: float = 0.95,
        collision_penalty: float = -20.0,
        max_steps: int = 500,
        params: task.TaskParams = task.DEFAULT_PARAMS,
        render_mode: str | None = None,
    ) -> None:
        from protocols.team import TeamSpec, parse_team
        from services.nodes.planner import decompose

        spec = parse_team(team) if isinstance(team, str) else team
        if not isinstance(spec, TeamSpec):
            raise ValueError(f"team must be a TeamSpec or roles like 'expert,learner', got {team!r}")
        if expert not in EXPERT_MODES:
            raise ValueError(f"expert={expert!r}: expected one of {list(EXPERT_MODES)}")
        if max_steps < 1:
            raise ValueError(f"max_steps={max_steps} must be >= 1")
        if not 0.0 <= p_collision <= 1.0:
            raise ValueError(f"p_collision={p_collision!r} is not a probability")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}: expected None or one of {self.metadata['render_modes']}")
        self.team = spec
        self.weights = np.asarray(task.parse_weights(weights, what="weights"), dtype=float)
        self.loc = decompose.local_model(params)
        self.R = self.loc.mdp.reward(self.weights)
        self.expert_mode: ExpertMode = expert
        self.p_collision = float(p_collision)
        self.collision_penalty = float(collision_penalty)
        self.max_steps = int(max_steps)
        self.render_mode = render_mode
        self._expert_policy = decompose.solo_policy(self.loc, self.weights)
        acting = range(spec.n) if expert == "agent" else spec.learners
        self.possible_agents: list[str] = [spec.names[r] for r in acting]
        self._index = {spec.names[r]: r for r in acting}
        self.agents: list[str] = []
        self.observation_spaces = {a: spaces.Discrete(spec.policy_size(r)) for a, r in self._index.items()}
        self.action_spaces = {a: spaces.Discrete(task.N_ACTIONS) for a in self.possible_agents}
        self._world: Any = None
        self._rng: np.random.Generator | None = None
        self._t = 0
        self._collided: tuple[tuple[int, int], ...] = ()

    def observation_space(self, agent: str) -> gymnasium.spaces.Space[Any]:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Space[Any]:
        return self.action_spaces[agent]

    def _robot_states(self) -> list[tuple[int, int, int, int, int]]:
        w = self._world
        out = []
        for r, robot in enumerate(self.team.robots):
            _, y, hand, arm = task.robot_part_of(w.parts[r])
            out.append((robot.lane, y, hand, arm, w.g))
        return out

    def _observe(self) -> dict[str, int]:
        states = self._robot_states()
        return {a: self.team.policy_index(self._index[a], states) for a in self.agents}

    def state(self) -> np.ndarray:
        if self._world is None:
            raise RuntimeError("call reset() first")
        flat = [v for s in self._robot_states() for v in s[:4]]
        return np.array([*flat, self._world.g], dtype=np.int64)

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, int], dict[str, dict[str, Any]]]:
        from services.nodes.planner.team_sim import TeamWorld

        if seed is not None or self._rng is None:
            self._rng, _ = seeding.np_random(seed)
        self._world = TeamWorld(self.team, self.loc, self._rng, p_collision=self.p_collision)
        self._t = 0
        self._collided = ()
        self.agents = list(self.possible_agents)
        info = {"state": tuple(self._robot_states()), "collisions": ()}
        return self._observe(), {a: dict(info) for a in self.agents}

    def step(
        self, actions: dict[str, Any]
    ) -> tuple[
        dict[str, int], dict[str, float], dict[str, bool], dict[str, bool], dict[str, dict[str, Any]]
    ]:
        if not self.agents:
            raise RuntimeError("no live agents: call reset() first")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for agent(s) {missing}")
        w = self._world
        acts: dict[int, int] = {}
        for r in range(self.team.n):
            name = self.team.names[r]
            if name in self._index:
                acts[r] = check_action(actions[name], f"{name} action")
            else:
                acts[r] = int(self._expert_policy[w.state(r)])
        rewards = {a: float(self.R[w.state(self._index[a]), acts[self._index[a]]]) for a in self.agents}
        res = w.step(acts)
        for a in self.agents:
            rewards[a] += self.collision_penalty * sum(1 for pq in res.collided if self._index[a] in pq)
        self._t += 1
        self._collided = res.collided
        terminated = bool(w.finished)
        truncated = not terminated and self._t >= self.max_steps
        live = self.agents
        obs = self._observe()
        names = self.team.names
        info = {
            "state": tuple(self._robot_states()),
            "collisions": tuple((names[i], names[k]) for i, k in res.collided),
            "actions": {names[r]: task.ACTIONS[a] for r, a in acts.items()},
        }
        out = (
            obs,
            rewards,
            dict.fromkeys(live, terminated),
            dict.fromkeys(live, truncated),
            {a: dict(info) for a in live},
        )
        if terminated or truncated:
            self.agents = []
        return out

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        if self._world is None:
            return "not reset"
        parts = " ".join(
            f"{n}[x={s[0]} y={s[1]} hand={task.HAND[s[2]]} arm={task.ARM[s[3]]}]"
            for n, s in zip(self.team.names, self._robot_states(), strict=True)
        )
        table = "empty" if self._world.g == task.IS_EMPTY else "full"
        hit = f" COLLISION {self._collided}" if self._collided else ""
        return f"t={self._t} {parts} table={table}{hit}"

    def close(self) -> None:
        pass
