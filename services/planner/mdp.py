"""The debris-sorting MDP as arrays, and a generic finite MDP container.

Array conventions used throughout ``services.planner``:

* ``T`` is a ``scipy.sparse.csr_matrix`` of shape ``(S * A, S)``; row
  ``s * A + a`` is the distribution of the next state, so
  ``T[s * A + a, s'] = T[s, a, s']`` and ``(T @ V).reshape(S, A)[s, a] =
  E[V(s') | s, a]``.
* ``phi[s, a, k]`` dense float: feature ``k`` of taking action ``a`` in state ``s``.
* ``R[s, a]`` dense float: reward (``phi @ theta``).
* ``p0[s]``: start distribution.
* a deterministic policy is an int array ``pi[s]``; a stochastic one a float
  array ``pi[s, a]`` whose rows sum to 1.

The debris MDP is built from ``protocols.task`` (the designer transition model
``transitions(s, a, params)``, ``features(s, a, params)`` and the state
indexing); nothing here re-states those rules. Pure numpy/scipy, no I/O.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.sparse as sp

from protocols import task

Trajectory = Sequence[tuple[int, int]]
"""One demonstration: a sequence of ``(state_index, action_index)`` pairs."""


@dataclass(frozen=True, eq=False)
class MDP:
    """A finite discounted MDP with state-action features.

    ``T`` (S*A, S) CSR with row ``s*A + a`` = T[s, a, .]; ``phi[s, a, k]``;
    ``p0[s]``; ``gamma`` in [0, 1]. Names are optional labels for actions and
    features. Validated on construction (shapes, row sums, probabilities).
    """

    T: sp.csr_matrix
    phi: np.ndarray
    p0: np.ndarray
    gamma: float
    action_names: tuple[str, ...] = ()
    feature_names: tuple[str, ...] = ()
    true_weights: np.ndarray | None = None
    states: np.ndarray | None = field(default=None, repr=False)
    """Optional decoding table ``states[s] = state variables of s`` (S, n_vars) int."""
    weight_bounds: tuple[tuple[float | None, float | None], ...] = ()
    """Optional prior knowledge for IRL: ``(low, high)`` per feature weight (None: unbounded);
    empty means every weight is free."""
    idle_action: int | None = None
    """Optional action that does nothing and has no features: among optimal actions a
    learned policy prefers it (a learner indifferent between moving and not stays put)."""

    def __post_init__(self) -> None:
        phi = np.asarray(self.phi, dtype=float)
        if phi.ndim != 3:
            raise ValueError(f"phi must be (S, A, K), got shape {phi.shape}")
        S, A, _ = phi.shape
        T = sp.csr_matrix(self.T, dtype=float)
        if T.shape != (S * A, S):
            raise ValueError(f"T must be (S*A, S) = ({S * A}, {S}), got {T.shape}")
        if T.nnz and T.data.min() < 0.0:
            raise ValueError("T has negative probabilities")
        rows = np.asarray(T.sum(axis=1)).ravel()
        bad = np.flatnonzero(np.abs(rows - 1.0) > 1e-9)
        if bad.size:
            s, a = divmod(int(bad[0]), A)
            raise ValueError(f"T[s={s}, a={a}, :] sums to {rows[bad[0]]:.6g}, not 1")
        p0 = np.asarray(self.p0, dtype=float)
        if p0.shape != (S,) or p0.min() < 0.0 or abs(p0.sum() - 1.0) > 1e-9:
            raise ValueError(f"p0 must be a distribution over {S} states")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma={self.gamma} is not in [0, 1]")
        object.__setattr__(self, "T", T)
        object.__setattr__(self, "phi", phi)
        object.__setattr__(self, "p0", p0)
        if self.true_weights is not None:
            w = np.asarray(self.true_weights, dtype=float)
            if w.shape != (phi.shape[2],):
                raise ValueError(f"true_weights must have {phi.shape[2]} entries")
            object.__setattr__(self, "true_weights", w)
        if self.weight_bounds:
            if len(self.weight_bounds) != phi.shape[2]:
                raise ValueError(f"weight_bounds must have {phi.shape[2]} (low, high) pairs")
            for k, (lo, hi) in enumerate(self.weight_bounds):
                if lo is not None and hi is not None and lo > hi:
                    raise ValueError(f"weight_bounds[{k}] = ({lo}, {hi}): low is above high")
        if self.idle_action is not None:
            if not 0 <= self.idle_action < A:
                raise ValueError(f"idle_action {self.idle_action} is not an action 0..{A - 1}")
            if phi[:, self.idle_action].any():
                raise ValueError(f"idle_action {self.idle_action} has non-zero features")

    @property
    def n_states(self) -> int:
        return int(self.phi.shape[0])

    @property
    def n_actions(self) -> int:
        return int(self.phi.shape[1])

    @property
    def n_features(self) -> int:
        return int(self.phi.shape[2])

    def reward(self, theta: Sequence[float] | np.ndarray) -> np.ndarray:
        """``R[s, a] = theta . phi[s, a]``."""
        th = np.asarray(theta, dtype=float)
        if th.shape != (self.n_features,):
            raise ValueError(f"theta needs {self.n_features} entries, got shape {th.shape}")
        r: np.ndarray = self.phi @ th
        return r

    def dense_T(self) -> np.ndarray:
        """``T[s, a, s']`` as a dense (S, A, S) array (small MDPs only)."""
        return np.asarray(self.T.toarray()).reshape(self.n_states, self.n_actions, self.n_states)

    def with_start(self, p0: np.ndarray) -> MDP:
        return dataclasses.replace(self, p0=p0)


def from_dense(
    T: np.ndarray,
    phi: np.ndarray,
    gamma: float,
    p0: np.ndarray | None = None,
    **kw: object,
) -> MDP:
    """An MDP from a dense ``T[s, a, s']`` (hand-built test MDPs); ``p0`` uniform by default."""
    T = np.asarray(T, dtype=float)
    S, A, S2 = T.shape
    if S != S2:
        raise ValueError(f"T must be (S, A, S), got {T.shape}")
    if p0 is None:
        p0 = np.full(S, 1.0 / S)
    return MDP(sp.csr_matrix(T.reshape(S * A, S)), phi, p0, gamma, **kw)  # type: ignore[arg-type]


# ---------------------------------------------------------------- the debris MDP


def state_table() -> np.ndarray:
    """``states[s] = (x, y, hand, arm, empty)`` for every single-robot state index, (216, 5) int."""
    return np.array([task.state_of(i) for i in range(task.N_STATES)], dtype=np.int64)


def transition_matrix(params: task.TaskParams = task.DEFAULT_PARAMS) -> sp.csr_matrix:
    """The designer model as CSR (S*A, S): row ``s*A + a`` = ``task.transitions(s, a)``."""
    S, A = task.N_STATES, task.N_ACTIONS
    rows: list[int] = []
    cols: list[int] = []
    vals: list[float] = []
    for s in range(S):
        st = task.state_of(s)
        for a in range(A):
            for p, ns in task.transitions(st, a, params):
                rows.append(s * A + a)
                cols.append(task.state_index(ns))
                vals.append(p)
    return sp.csr_matrix((vals, (rows, cols)), shape=(S * A, S))


def feature_array(params: task.TaskParams = task.DEFAULT_PARAMS) -> np.ndarray:
    """``phi[s, a, k] = task.features(state_of(s), a)[k]``, (216, 8, 5) float."""
    return np.array(
        [[task.features(task.state_of(s), a, params) for a in range(task.N_ACTIONS)] for s in range(task.N_STATES)],
        dtype=float,
    )


def start_distribution(
    params: task.TaskParams = task.DEFAULT_PARAMS,
    *,
    start: Literal["robot", "uniform"] = "robot",
    lane: int | None = None,
) -> np.ndarray:
    """``p0[s]``: a point mass on ``task.start_state(lane)`` (lane default: the expert's), or uniform."""
    if start == "uniform":
        return np.full(task.N_STATES, 1.0 / task.N_STATES)
    if start != "robot":
        raise ValueError(f"start={start!r}: expected 'robot' or 'uniform'")
    p0 = np.zeros(task.N_STATES)
    p0[task.state_index(task.start_state(params.expert_lane if lane is None else lane, params))] = 1.0
    return p0


SIGN_PRIOR: tuple[tuple[float | None, float | None], ...] = tuple(
    (0.0, None) if name in ("red_in_red", "green_in_green") else (None, 0.0) for name in task.FEATURES
)
"""Weight bounds of the debris task's sign prior, what the designer knows of the features' meaning:
a debris sorted into the bin of its colour is worth something (``red_in_red``, ``green_in_green``
at least 0), into the other bin it is not (``red_in_green``, ``green_in_red`` at most 0), and every
action but noop costs effort (``action_penalty`` at most 0). Magnitudes and ratios are left to the
data. A demonstration cut before the expert finishes never shows it idling, so without the
penalty's bound the data cannot tell a cost of moving from a reward for it (see
:mod:`services.planner.irl`); the committee of :mod:`services.planner.posterior` draws its reward
directions inside these signs."""

def debris_mdp(
    params: task.TaskParams = task.DEFAULT_PARAMS,
    *,
    start: Literal["robot", "uniform"] = "robot",
    lane: int | None = None,
    sign_prior: bool = True,
) -> MDP:
    """The single-robot debris MDP of DESIGN.md (216 states, 8 actions, 5 features).

    ``sign_prior``: IRL may assume what the designer knows of the reward's signs
    (:data:`SIGN_PRIOR`); noop is the idle action."""
    return MDP(
        T=transition_matrix(params),
        phi=feature_array(params),
        p0=start_distribution(params, start=start, lane=lane),
        gamma=params.gamma,
        action_names=task.ACTIONS,
        feature_names=task.FEATURES,
        true_weights=np.asarray(params.true_weights, dtype=float),
        states=state_table(),
        weight_bounds=SIGN_PRIOR if sign_prior else (),
        idle_action=task.NOOP,
    )


# ---------------------------------------------------------------- synthetic demonstrations


def is_sort_step(mdp: MDP, s: int, a: int) -> bool:
    """Whether (s, a) sorts a debris into a bin: one of the four drop features fires."""
    return bool(mdp.phi[s, a, :4].any())


def demonstration(
    policy: np.ndarray,
    rng: np.random.Generator,
    params: task.TaskParams = task.DEFAULT_PARAMS,
    *,
    lane: int | None = None,
    max_steps: int = 10_000,
) -> tuple[list[tuple[int, int]], str]:
    """One demonstration like the physical expert's, and how it ended: the robot plays
    ``policy[s]`` from its start state under the designer model until the table is empty and
    its hand is empty (``task.END_FINISHED``), or until the policy says ``noop`` with work left
    (``task.END_IDLE``: the designer model's noop changes nothing, so a deterministic expert
    that idles once idles for good; that last noop step is part of the demonstration - the
    observer sees the expert stand still).

    Like the simulator (and unlike the designer model's 1/n_debris coin), the table
    holds exactly ``params.n_debris`` debris: colours are a seeded shuffle of
    ``n_debris // 2`` green and the rest red, and ``empty`` becomes ``yes`` when the
    last one is picked up. Every other outcome (moves, pick failures) is drawn from
    ``task.transitions``; every step is a transition of non-zero designer
    probability. Returns ``([(state_index, action_index), ...], end)``; RuntimeError if
    neither end comes within ``max_steps``.
    """
    pol = np.asarray(policy)
    if pol.shape != (task.N_STATES,):
        raise ValueError(f"policy must have {task.N_STATES} entries, got shape {pol.shape}")
    n = params.n_debris
    deck = [task.H_GREEN] * (n // 2) + [task.H_RED] * (n - n // 2)
    rng.shuffle(deck)
    left = n
    state = task.start_state(params.expert_lane if lane is None else lane, params)
    out: list[tuple[int, int]] = []
    for _ in range(max_steps):
        hand, empty = state[2], state[4]
        if empty == task.IS_EMPTY and hand == task.H_NONE:
            return out, task.END_FINISHED
        s = task.state_index(state)
        a = int(pol[s])
        out.append((s, a))
        if a == task.NOOP:
            return out, task.END_IDLE
        outcomes = task.transitions(state, a, params)
        probs = np.array([p for p, _ in outcomes])
        nxt = outcomes[int(rng.choice(len(outcomes), p=probs / probs.sum()))][1]
        if a == task.PICKUP and nxt[2] != task.H_NONE and hand == task.H_NONE:
            # a debris was picked: its colour and the table's emptiness come from the deck
            colour = deck[n - left]
            left -= 1
            nxt = (nxt[0], nxt[1], colour, nxt[3], task.IS_EMPTY if left == 0 else task.NOT_EMPTY)
        state = task.check_state(nxt)
    raise RuntimeError(f"the expert neither finished nor went idle within {max_steps} steps")


def expert_episode(
    policy: np.ndarray,
    rng: np.random.Generator,
    params: task.TaskParams = task.DEFAULT_PARAMS,
    *,
    lane: int | None = None,
    max_steps: int = 10_000,
) -> list[tuple[int, int]]:
    """The steps of a :func:`demonstration` that must finish the task (RuntimeError if the expert
    goes idle with debris left)."""
    steps, end = demonstration(policy, rng, params, lane=lane, max_steps=max_steps)
    if end != task.END_FINISHED:
        raise RuntimeError(f"the expert went {end} with debris left after {len(steps)} steps")
    return steps


def cut_to_debris(mdp: MDP, trajectory: Trajectory, n_debris: int) -> list[tuple[int, int]]:
    """The prefix of ``trajectory`` up to and including its ``n_debris``-th sort step."""
    if n_debris <= 0:
        return list(trajectory)
    out: list[tuple[int, int]] = []
    sorted_ = 0
    for s, a in trajectory:
        out.append((int(s), int(a)))
        if is_sort_step(mdp, int(s), int(a)):
            sorted_ += 1
            if sorted_ == n_debris:
                break
    return out


def cut_with_end(
    mdp: MDP, trajectory: Trajectory, end: str, n_debris: int
) -> tuple[list[tuple[int, int]], str]:
    """:func:`cut_to_debris`, and how the cut demonstration ended: a cut that shortened it closed
    the observation window (``task.END_WINDOW``); otherwise it keeps its own ``end``."""
    cut = cut_to_debris(mdp, trajectory, n_debris)
    return cut, (task.END_WINDOW if len(cut) < len(trajectory) else end)


def is_prefix(end: str) -> bool:
    """Whether a demonstration that ended this way is a prefix of what the expert went on to do:
    only when the observation window closed (``task.END_WINDOW``). A finished task and an expert
    that went idle are whole demonstrations."""
    if end not in task.TRAJECTORY_ENDS:
        raise ValueError(f"unknown trajectory end {end!r}; expected one of {list(task.TRAJECTORY_ENDS)}")
    return end == task.END_WINDOW


def end_of(mdp: MDP, trajectory: Sequence[tuple[int, int]]) -> str:
    """A guess at how a demonstration of unknown provenance ended, for trajectories that do not
    say (old export files): ``finished`` when its last state has the table empty, ``idle`` when it
    ends in the idle action, else ``window``. Observed demonstrations carry their end instead."""
    if mdp.states is None or len(trajectory) == 0:
        return task.END_FINISHED
    s, a = trajectory[-1]
    if int(mdp.states[int(s)][4]) == task.IS_EMPTY:
        return task.END_FINISHED
    if mdp.idle_action is not None and int(a) == mdp.idle_action:
        return task.END_IDLE
    return task.END_WINDOW


# ---------------------------------------------------------------- ragged trajectory arrays


def pack_trajectories(trajectories: Sequence[Trajectory]) -> dict[str, np.ndarray]:
    """Ragged layout: ``traj_states``/``traj_actions`` concatenated (int64) and
    ``traj_offsets`` (n+1,) so that trajectory ``i`` is ``[offsets[i], offsets[i+1])``."""
    lengths = [len(t) for t in trajectories]
    offsets = np.zeros(len(trajectories) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(lengths)
    states = np.fromiter((s for t in trajectories for s, _ in t), dtype=np.int64, count=int(offsets[-1]))
    actions = np.fromiter((a for t in trajectories for _, a in t), dtype=np.int64, count=int(offsets[-1]))
    return {"traj_states": states, "traj_actions": actions, "traj_offsets": offsets}


def unpack_trajectories(states: np.ndarray, actions: np.ndarray, offsets: np.ndarray) -> list[list[tuple[int, int]]]:
    """Inverse of :func:`pack_trajectories`; ValueError on an inconsistent layout."""
    states = np.asarray(states)
    actions = np.asarray(actions)
    offsets = np.asarray(offsets)
    for name, arr in (("traj_states", states), ("traj_actions", actions), ("traj_offsets", offsets)):
        if arr.ndim != 1:
            raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
        if arr.size and not np.issubdtype(arr.dtype, np.integer):
            raise ValueError(f"{name} must hold integers, got dtype {arr.dtype}")
    if states.shape != actions.shape:
        raise ValueError(f"traj_states ({states.size}) and traj_actions ({actions.size}) differ in length")
    if offsets.size < 1 or offsets[0] != 0 or offsets[-1] != states.size or np.any(np.diff(offsets) < 0):
        raise ValueError(
            f"traj_offsets must rise from 0 to len(traj_states)={states.size}, got {offsets[:3].tolist()}..."
        )
    return [
        list(zip(states[b:e].tolist(), actions[b:e].tolist(), strict=True))
        for b, e in zip(offsets[:-1].tolist(), offsets[1:].tolist(), strict=True)
    ]
