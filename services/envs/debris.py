"""The one-robot debris MDP of DESIGN.md as a Gymnasium environment.

Observation ``Discrete(216)``: the state index of :func:`protocols.task.state_index`. Action
``Discrete(8)``: :data:`protocols.task.ACTIONS`. Reward ``weights . features(s, a)``
(:func:`protocols.task.features`). Transitions are drawn from the designer model
(:func:`protocols.task.transitions` with :class:`protocols.task.TaskParams`), through the
planner's arrays (:func:`services.nodes.planner.mdp.debris_mdp`), so the environment and the planner
never disagree on a rule. An episode starts at the robot's start
(:func:`protocols.task.start_state` of its lane), terminates when the table is empty and the hand
is empty, and truncates after ``max_steps`` steps.

Everything is tabulated at construction (:class:`Tables`): per row ``s * 8 + a`` the outcome
next-state indices and their cumulative probabilities, and ``R[s, a]``. ``step`` draws one
uniform from ``self.np_random`` and looks it up - no dicts, no numpy scalars on the hot path.

Registered with Gymnasium as :data:`ENV_ID` (``gymnasium.make("apprentice/Debris-v0")``).
"""

from __future__ import annotations

from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from protocols import task

ENV_ID = "apprentice/Debris-v0"
Index = int | np.int64
"""An observation or action: reset and step return Python ints; sampled actions are np.int64."""


@dataclass(frozen=True, eq=False)
class Tables:
    """The single-robot designer model under one reward, tabulated.

    ``next_states[row, k]`` / ``cum_probs[row, k]`` (row ``s * A + a``; ``K`` = the most outcomes
    of any row, padding repeats the row's last outcome with cumulative probability 1), ``n_outcomes[row]``,
    ``R[s, a] = weights . phi[s, a]``, ``phi[s, a, k]``, and the same as Python tuples for the hot
    path: ``succ[row]`` and ``cum[row]`` (the real outcomes only), ``reward[row]``."""

    next_states: np.ndarray
    cum_probs: np.ndarray
    n_outcomes: np.ndarray
    R: np.ndarray
    phi: np.ndarray
    weights: tuple[float, ...]
    succ: tuple[tuple[int, ...], ...]
    cum: tuple[tuple[float, ...], ...]
    reward: tuple[float, ...]
    decoded: tuple[task.State, ...]


def build_tables(params: task.TaskParams, weights: Sequence[float]) -> Tables:
    """:class:`Tables` of the designer model of ``params`` under ``weights`` (validated by
    :func:`protocols.task.parse_weights`; the caller names the argument)."""
    from services.nodes.planner.mdp import debris_mdp

    w = tuple(float(x) for x in weights)
    mdp = debris_mdp(params)
    T = mdp.T.tocsr()
    T.sort_indices()
    n_rows = T.shape[0]
    counts = np.diff(T.indptr)
    K = int(counts.max(initial=1))
    next_states = np.zeros((n_rows, K), dtype=np.int64)
    cum_probs = np.ones((n_rows, K))
    succ: list[tuple[int, ...]] = []
    cum: list[tuple[float, ...]] = []
    for row in range(n_rows):
        b, e = int(T.indptr[row]), int(T.indptr[row + 1])
        ns = T.indices[b:e].astype(np.int64)
        c = np.cumsum(T.data[b:e])
        c[-1] = 1.0  # u < 1 always lands on a real outcome, whatever the round-off
        next_states[row, : e - b] = ns
        next_states[row, e - b :] = ns[-1]
        cum_probs[row, : e - b] = c
        succ.append(tuple(int(x) for x in ns))
        cum.append(tuple(float(x) for x in c))
    R = mdp.reward(np.asarray(w))
    return Tables(
        next_states=next_states,
        cum_probs=cum_probs,
        n_outcomes=counts.astype(np.int64),
        R=R,
        phi=mdp.phi,
        weights=w,
        succ=tuple(succ),
        cum=tuple(cum),
        reward=tuple(float(x) for x in R.ravel()),
        decoded=tuple(task.state_of(s) for s in range(task.N_STATES)),
    )


def done_states() -> tuple[bool, ...]:
    """``done[s]``: the table is empty and the hand is empty (the task is finished)."""
    return tuple(st[4] == task.IS_EMPTY and st[2] == task.H_NONE for st in task.all_states())


def state_text(s: Sequence[int]) -> str:
    """One line for a single-robot state: ``x=3 y=6 hand=none arm=closed table=full``."""
    x, y, hand, arm, empty = task.check_state(s)
    table = "empty" if empty == task.IS_EMPTY else "full"
    return f"x={x} y={y} hand={task.HAND[hand]} arm={task.ARM[arm]} table={table}"


def check_action(action: Any, what: str = "action") -> int:
    """``action`` as an action index 0..7, or ValueError."""
    try:
        a = int(action)
    except (TypeError, ValueError):
        raise ValueError(f"{what} {action!r} is not an action index 0..{task.N_ACTIONS - 1}") from None
    if not 0 <= a < task.N_ACTIONS or a != action:
        raise ValueError(f"{what} {action!r} is not an action index 0..{task.N_ACTIONS - 1}")
    return a


class DebrisEnv(gym.Env[Index, Index]):
    """One robot in the debris MDP (module docstring).

    ``weights``: the reward over :data:`protocols.task.FEATURES` (default the default expert's);
    ``lane``: the robot's lane (default ``params.expert_lane``); ``max_steps``: truncation.
    ``reset(options={"state": s})`` starts from another state (an index or a 5-tuple).
    ``info["state"]`` is the decoded state ``(x, y, hand, arm, empty)``.
    """

    metadata = {"render_modes": ["ansi"], "render_fps": 4}  # noqa: RUF012 - gymnasium's convention

    def __init__(
        self,
        weights: Sequence[float] | str = task.TRUE_WEIGHTS,
        *,
        params: task.TaskParams = task.DEFAULT_PARAMS,
        lane: int | None = None,
        max_steps: int = 500,
        render_mode: str | None = None,
    ) -> None:
        w = task.parse_weights(weights, what="weights")
        if max_steps < 1:
            raise ValueError(f"max_steps={max_steps} must be >= 1")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}: expected None or one of {self.metadata['render_modes']}")
        self.params = params
        self.lane = params.expert_lane if lane is None else int(lane)
        self.start = task.start_state(self.lane, params)
        task.check_state(self.start)
        self.max_steps = int(max_steps)
        self.render_mode = render_mode
        self.observation_space = spaces.Discrete(task.N_STATES)
        self.action_space = spaces.Discrete(task.N_ACTIONS)
        self.tables = build_tables(params, w)
        self.weights = self.tables.weights
        self._succ = self.tables.succ
        self._cum = self.tables.cum
        self._reward = self.tables.reward
        self._decoded = self.tables.decoded
        self._done = done_states()
        self._s = -1
        self._t = 0
        self._last: int | None = None

    @property
    def state(self) -> int:
        """The current state index (-1 before the first reset)."""
        return self._s

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Index, dict[str, Any]]:
        super().reset(seed=seed)
        self.np_random  # noqa: B018 - creates the generator (randomly seeded) on a first reset without a seed
        start: Any = (options or {}).get("state")
        if start is None:
            s = task.state_index(self.start)
        elif isinstance(start, (int, np.integer)):
            s = int(start)
            task.state_of(s)  # validates the index
        else:
            s = task.state_index(start)
        self._s = s
        self._t = 0
        self._last = None
        return s, {"state": self._decoded[s]}

    def step(self, action: Index) -> tuple[Index, SupportsFloat, bool, bool, dict[str, Any]]:
        a = action if type(action) is int and 0 <= action < 8 else check_action(action)
        s = self._s
        if s < 0:
            raise RuntimeError("call reset() before step()")
        row = s * 8 + a
        rng = self._np_random
        assert rng is not None
        ns = self._succ[row][bisect_right(self._cum[row], rng.random())]
        self._s = ns
        self._t += 1
        self._last = a
        terminated = self._done[ns]
        truncated = not terminated and self._t >= self.max_steps
        return ns, self._reward[row], terminated, truncated, {"state": self._decoded[ns]}

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        if self._s < 0:
            return "not reset"
        last = "-" if self._last is None else task.ACTIONS[self._last]
        return f"t={self._t} {state_text(self._decoded[self._s])} last={last}"


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="services.envs.debris:DebrisEnv")
