"""How good a learned reward is: inverse learning error and policy divergence.

Both are measured on the expert's MDP under the true reward (DESIGN.md):

* **ILE** ``= sum_s |V^{pi*}(s) - V^{pi_L}(s)|`` where ``pi*`` is optimal for
  the true reward and ``pi_L`` is greedy for the learned reward, both evaluated
  exactly under the true reward (:func:`solve.policy_evaluation`). Also per
  state (``ile_per_state[s]``) and its mean over states.
* **policy divergence** ``= 100 * |{s : pi_L(s) not optimal in s}| / |states|``
  where an action is optimal when ``Q*(s, a) >= max_a Q*(s, .) - (1e-9 + 1e-6 |max|)``
  on the exactly solved ``Q*`` (:func:`solve.optimal_action_mask`): about a
  quarter of the debris MDP's states have tied optimal actions, so a plain
  argmax comparison measures tie-breaking, not learning. Reported over all
  states and over a given state set (the visited states), with the strict figure
  (``pi_L(s) != pi*(s)``, the expert's own choice among tied actions) beside it.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from protocols.mdp import MDP, expert_policy

from . import solve

DIVERGENCE_RTOL = 1e-6
DIVERGENCE_ATOL = 1e-9


@dataclass(frozen=True)
class Truth:
    """The expert's MDP solved exactly under the true reward: ``R[s, a]``, ``V*[s]``,
    ``Q*[s, a]``, ``policy[s]`` (the expert's: optimal, its tie-break) and ``optimal[s, a]``."""

    R: np.ndarray
    V: np.ndarray
    Q: np.ndarray
    policy: np.ndarray
    optimal: np.ndarray


def truth(mdp: MDP, true_weights: Sequence[float] | np.ndarray | None = None) -> Truth:
    """Solve ``mdp`` exactly under ``true_weights`` (default ``mdp.true_weights``); ``policy`` is the
    one the expert plays (:func:`protocols.mdp.expert_policy`: its tie-break among optimal actions)."""
    w = mdp.true_weights if true_weights is None else np.asarray(true_weights, dtype=float)
    if w is None:
        raise ValueError("no true weights: pass true_weights or build the MDP with them")
    R = mdp.reward(w)
    best = expert_policy(mdp, w)
    V = solve.policy_evaluation(mdp.T, R, mdp.gamma, best.policy) if mdp.gamma < 1.0 else best.V
    Q = solve.q_values(mdp.T, R, mdp.gamma, V)
    mask = solve.optimal_action_mask(Q, rtol=DIVERGENCE_RTOL, atol=DIVERGENCE_ATOL)
    return Truth(R, V, Q, best.policy, mask)


def ile(mdp: MDP, tr: Truth, learned_policy: np.ndarray) -> tuple[float, np.ndarray]:
    """``(ILE, per_state[s])`` with ``per_state[s] = |V^{pi*}(s) - V^{pi_L}(s)|`` under the true reward."""
    V_L = solve.policy_evaluation(mdp.T, tr.R, mdp.gamma, np.asarray(learned_policy, dtype=np.int64))
    per_state = np.abs(tr.V - V_L)
    return float(per_state.sum()), per_state


@dataclass(frozen=True)
class Divergence:
    """Percentages of states where the learned greedy action is not optimal (``pct``), over all
    states and over the given ``visited`` set, and the strict argmax figures beside them."""

    pct: float
    visited_pct: float
    strict_pct: float
    strict_visited_pct: float
    n_states: int
    n_visited: int
    wrong_states: tuple[int, ...]


def policy_divergence(tr: Truth, learned_policy: np.ndarray, visited: Iterable[int] | None = None) -> Divergence:
    """See the module docstring; ``visited`` defaults to all states."""
    pol = np.asarray(learned_policy, dtype=np.int64)
    S = tr.Q.shape[0]
    if pol.shape != (S,):
        raise ValueError(f"learned policy must have {S} entries, got shape {pol.shape}")
    wrong = ~tr.optimal[np.arange(S), pol]
    strict = pol != tr.policy
    vis = np.arange(S) if visited is None else np.unique(np.fromiter(visited, dtype=np.int64))
    if vis.size and (vis.min() < 0 or vis.max() >= S):
        raise ValueError(f"visited states must be in 0..{S - 1}")

    def pct(x: np.ndarray) -> float:
        return 100.0 * float(x.mean()) if x.size else float("nan")

    return Divergence(
        pct=pct(wrong),
        visited_pct=pct(wrong[vis]),
        strict_pct=pct(strict),
        strict_visited_pct=pct(strict[vis]),
        n_states=S,
        n_visited=int(vis.size),
        wrong_states=tuple(int(s) for s in np.flatnonzero(wrong)),
    )


def visited_states(trajectories: Iterable[Iterable[tuple[int, int]]]) -> np.ndarray:
    """The sorted distinct states of the demonstrations."""
    return np.unique(np.fromiter((int(s) for t in trajectories for s, _ in t), dtype=np.int64))
