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
  the arm (a logistic in the reach about ``Scene.extended_reach``), the hand (the held colour is
  seen in about half the frames of a closed arm, ``p_seen``; a folded gripper showing no ball is
  weak evidence of an empty hand, ``p_none_empty`` against ``p_none_held``), the table
  (``p_table`` right). The factors are calibrated on the frames of several seeds (each
  attribute's docstring says on what). A variable not seen in the frame (the gripper hides the
  ball, the learner hides the robot) contributes no factor; a dropped frame or an occluded robot
  gives the prediction alone. Every factor has a floor: one odd frame cannot make a state
  impossible;
* **smooth** (``lag`` > 0) - the belief keeps its last ``lag + 1`` filtered posteriors and
  likelihoods, and :meth:`Belief.smoothed` gives the posterior of a tick of that window given
  the frames after it too (forward-backward over the window). A carried ball hidden behind the
  fingers for many frames is a run of weak "no ball" evidence, and the frames after it, that
  show the ball again, keep the hand full; a ball first seen after the arm folded puts the
  pickup before the close, where the model allows it.

:meth:`Belief.estimate` gives the most probable state and its posterior probability. The
observer passes that state on to action inference only while its probability is at least
``min_confidence``: a frame that shows nothing lowers the confidence, and a confidence too low
holds the last accepted state - it never invents an action.
"""

from __future__ import annotations

import math
from collections import deque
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
    reach_scale: float = 0.02
    """Logistic scale of the arm's factor in the reach (m): a closed arm reads 0.14-0.26 m, an
    extended one 0.32-0.50 m (0.5 to 99.5 percentiles, seeds 1-3, default and noisy cameras)."""
    extended_reach: float = 0.3
    arm_floor: float = 0.002
    """The arm factor's floor: the reach is read right in 98 % of the frames, and the frames it
    misreads are the ones in mid-move (a tick late or early), never a carry."""
    p_seen: float = 0.45
    """P(the held colour seen | a ball in hand): a carried ball is 1-2 pixels behind the fingers,
    seen in 46 % of the frames of a closed arm with a ball (seeds 1-3, default camera)."""
    p_none_held: float = 0.55
    """P(no ball seen by a folded gripper | a ball in hand)."""
    p_none_empty: float = 0.97
    """P(no ball seen by a folded gripper | an empty hand): 96 % of such frames (the rest say
    'unseen'); none of 2544 showed a ball."""
    p_false: float = 0.01
    """P(a colour seen that is not in the hand): no such frame in seeds 1-3; a floor."""
    p_table: float = 0.97
    """P(the table read right): no frame of seeds 1-3 misread it (the gripper over it is 'unseen')."""
    floor: float = 0.02
    lag: int = 0
    """Fixed-lag smoothing: :meth:`smoothed` gives the posterior of the tick ``lag`` ticks back
    given every frame up to now (forward-backward over the window); 0: filtering only."""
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
        self.window: deque[tuple[np.ndarray, np.ndarray]] = deque()
        """(filtered posterior, likelihood) of the last ``lag + 1`` ticks, oldest first."""

    def predict(self) -> None:
        self.b = (1.0 - self.step) * self.b + self.step * (self.b @ self.M)

    def _back(self, v: np.ndarray) -> np.ndarray:
        """A v: the backward message through one tick's transition (the predict step's transpose)."""
        out: np.ndarray = (1.0 - self.step) * v + self.step * (self.M @ v)
        return out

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
            p_ext = min(max(p_ext, self.arm_floor), 1.0 - self.arm_floor)
            lik *= np.where(self._arm == ARM_EXTENDED, p_ext, 1.0 - p_ext)
        if pc.hand in HAND_OF:
            seen = HAND_OF[pc.hand]
            if seen == H_NONE:  # no ball in sight: the fingers hide one about half the time
                lik *= np.where(self._hand == H_NONE, self.p_none_empty, self.p_none_held)
            else:
                lik *= np.where(self._hand == seen, self.p_seen, self.p_false)
        if pc.table_balls >= 0:
            seen_empty = pc.table_balls == 0
            lik *= np.where((self._empty == IS_EMPTY) == seen_empty, self.p_table, 1.0 - self.p_table)
        return lik

    def update(self, pc: Percept | None) -> None:
        """One tick: predict, then the percept's evidence (None: no frame this tick, or dropped)."""
        self.predict()
        lik = np.ones(N_STATES) if pc is None else self.likelihood(pc)
        post = self.b * lik
        total = float(post.sum())
        if total > 0 and math.isfinite(total):
            self.b = post / total
        else:
            lik = np.ones(N_STATES)
        self.window.append((self.b.copy(), lik))
        while len(self.window) > self.lag + 1:
            self.window.popleft()

    def smoothed(self, back: int | None = None) -> np.ndarray:
        """The posterior of the tick ``back`` ticks before the last update (default ``lag``, at most
        what the window holds) given every percept up to the last: filtered x backward message."""
        n = len(self.window)
        if n == 0:
            return self.b
        k = min(self.lag if back is None else back, n - 1)
        beta = np.ones(N_STATES)
        for j in range(n - 1, n - 1 - k, -1):  # from the newest tick back to the one asked for
            beta = self._back(self.window[j][1] * beta)
            beta /= max(float(beta.max()), 1e-300)
        post = self.window[n - 1 - k][0] * beta
        total = float(post.sum())
        return post / total if total > 0 and math.isfinite(total) else self.window[n - 1 - k][0]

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


def most_likely_sequence(belief: Belief, likelihoods: np.ndarray) -> np.ndarray:
    """The most probable sequence of states (Viterbi) of a whole episode, given each tick's
    likelihood (``likelihoods[t]``, as :meth:`Belief.likelihood` gives it; ones for a tick with
    no frame), under ``belief``'s transition model from a uniform start. One state index per tick."""
    n = likelihoods.shape[0]
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    with np.errstate(divide="ignore"):
        log_a = np.log((1.0 - belief.step) * np.eye(N_STATES) + belief.step * belief.M)
        log_l = np.log(np.maximum(likelihoods, 1e-300))
    delta = log_l[0] - math.log(N_STATES)
    back = np.zeros((n, N_STATES), dtype=np.int64)
    for t in range(1, n):
        scores = delta[:, None] + log_a
        back[t] = np.argmax(scores, axis=0)
        delta = scores[back[t], np.arange(N_STATES)] + log_l[t]
        delta -= delta.max()
    out = np.zeros(n, dtype=np.int64)
    out[-1] = int(np.argmax(delta))
    for t in range(n - 1, 0, -1):
        out[t - 1] = back[t, out[t]]
    return out
