"""The debris MDP as the planner uses it: the shared model of :mod:`protocols.mdp` (its names are
re-exported here), demonstrations of an expert on it, cuts, and the ragged trajectory layout.
Pure numpy, no I/O.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from protocols import task
from protocols.mdp import (
    MDP,
    SIGN_PRIOR,
    debris_mdp,
    feature_array,
    from_dense,
    start_distribution,
    state_table,
    transition_matrix,
)

__all__ = [
    "MDP",
    "SIGN_PRIOR",
    "debris_mdp",
    "feature_array",
    "from_dense",
    "start_distribution",
    "state_table",
    "transition_matrix",
]

Trajectory = Sequence[tuple[int, int]]
"""One demonstration: a sequence of ``(state_index, action_index)`` pairs."""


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


def cut_with_end(mdp: MDP, trajectory: Trajectory, end: str, n_debris: int) -> tuple[list[tuple[int, int]], str]:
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
