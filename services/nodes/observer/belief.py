"""A belief over the watched robot's MDP state, from camera percepts (pure; numpy only).

A discrete Bayes filter over the 216 states of ``protocols.task``, with the designer model as its
transition model. Per tick:

* **predict** - with probability ``step`` one MDP step happens, its action drawn uniformly from
  the eight (``protocols.task.transitions``); else nothing changes:
  ``b' = (1 - step) b + step b M`` with ``M = mean_a T(., a, .)``. So a row changes by one at a
  time, the hand fills only by a pickup at the pickup row with the arm extended and a non-empty
  table, and empties only by a drop with the arm extended - what the model allows;
* **update** - with the likelihood of the tick's :class:`~.perception.Percept`, one factor per
  variable the frame shows: the base position (Gaussian about each cell's centre, ``sigma_xy``),
  the arm (a logistic in the reach about ``Scene.extended_reach``), the hand (a ball seen in the
  gripper is ``p_hand`` right; no ball seen is weak evidence, ``p_hidden``, as fingers hide one),
  the table (``p_table`` right). A variable not seen in the frame (the gripper hides the ball, the
  learner hides the robot) contributes no factor; a dropped frame or an occluded robot gives
  the prediction alone. Every factor has a floor (``floor``): one odd frame cannot make a state
  impossible.

:meth:`Belief.estimate` gives the most probable state and its posterior probability. The
observer passes that state on to action inference only while its probability is at least
``min_confidence``: a frame that shows nothing lowers the confidence, and a confidence too low
holds the last accepted state - it never invents an action.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from protocols.task import (
    ACTIONS,
    ARM_EXTENDED,
    DEFAULT_GRID,
    H_GREEN,
    H_NONE,
    H_RED,
    IS_EMPTY,
    N_STATES,
    Grid,
    State,
    TaskParams,
    state_index,
    state_of,
    transitions,
)

from .perception import Percept

HAND_OF = {"none": H_NONE, "red": H_RED, "green": H_GREEN}


def designer_mixture(params: TaskParams) -> np.ndarray:
    """M[s, s'] = mean over the actions of the designer model T(s, a, s')."""
    out = np.zeros((N_STATES, N_STATES))
    for i in range(N_STATES):
        s = state_of(i)
        for a in range(len(ACTIONS)):
            for pr, ns in transitions(s, a, params):
                out[i, state_index(ns)] += pr / len(ACTIONS)
    return out


@dataclass
class Belief:
    """The filter (module docstring); ``b[i]`` is the probability of ``state_of(i)``."""

    grid: Grid = DEFAULT_GRID
    params: TaskParams = field(default_factory=TaskParams)
    step: float = 0.1
    sigma_xy: float = 0.12
    reach_scale: float = 0.03
    extended_reach: float = 0.3
    p_hand: float = 0.9
    p_hidden: float = 0.35
    """P(no ball seen | a ball in hand): the fingers hide it often."""
    p_table: float = 0.9
    floor: float = 0.02
    b: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.M = _mixture(self.params)
        states = [state_of(i) for i in range(N_STATES)]
        self._xy = np.array([self.grid.center(s[0], s[1]) for s in states])
        self._hand = np.array([s[2] for s in states])
        self._arm = np.array([s[3] for s in states])
        self._empty = np.array([s[4] for s in states])
        self.reset()

    def reset(self) -> None:
        """A new episode: nothing known."""
        self.b = np.full(N_STATES, 1.0 / N_STATES)

    def predict(self) -> None:
        self.b = (1.0 - self.step) * self.b + self.step * (self.b @ self.M)

    def likelihood(self, pc: Percept) -> np.ndarray:
        """L[i] = P(percept | state i), up to a constant (1 where nothing is seen)."""
        lik = np.ones(N_STATES)
        if not pc.visible:
            return lik
        if math.isfinite(pc.x) and math.isfinite(pc.y):
            d2 = (self._xy[:, 0] - pc.x) ** 2 + (self._xy[:, 1] - pc.y) ** 2
            lik *= np.maximum(np.exp(-0.5 * d2 / self.sigma_xy**2), self.floor**3)
        if math.isfinite(pc.reach):
            p_ext = 1.0 / (1.0 + math.exp(-(pc.reach - self.extended_reach) / self.reach_scale))
            p_ext = min(max(p_ext, self.floor), 1.0 - self.floor)
            lik *= np.where(self._arm == ARM_EXTENDED, p_ext, 1.0 - p_ext)
        if pc.hand in HAND_OF:
            seen = HAND_OF[pc.hand]
            if seen == H_NONE:  # no ball in sight: the fingers may hide one, weak evidence of an empty hand
                lik *= np.where(self._hand == H_NONE, self.p_hand, self.p_hidden)
            else:
                lik *= np.where(self._hand == seen, self.p_hand, (1.0 - self.p_hand) / 2)
        if pc.table_balls >= 0:
            seen_empty = pc.table_balls == 0
            lik *= np.where((self._empty == IS_EMPTY) == seen_empty, self.p_table, 1.0 - self.p_table)
        return lik

    def update(self, pc: Percept | None) -> None:
        """One tick: predict, then the percept's evidence (None: no frame this tick, or dropped)."""
        self.predict()
        if pc is None:
            return
        post = self.b * self.likelihood(pc)
        total = float(post.sum())
        if total > 0 and math.isfinite(total):
            self.b = post / total

    def estimate(self) -> tuple[State, float]:
        """The most probable state and its posterior probability."""
        i = int(np.argmax(self.b))
        return state_of(i), float(self.b[i])


_MIXTURES: dict[TaskParams, np.ndarray] = {}


def _mixture(params: TaskParams) -> np.ndarray:
    """:func:`designer_mixture`, built once per parameters (about 0.1 s)."""
    if params not in _MIXTURES:
        _MIXTURES[params] = designer_mixture(params)
    return _MIXTURES[params]
