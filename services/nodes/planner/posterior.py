"""What the demonstrations leave open: a committee of rewards drawn from a prior, and the
posterior-predictive policy of the rewards that explain the demonstrations (pure; no I/O).

MaxEnt IRL (:mod:`services.nodes.planner.irl`) fits one weight vector. Where the demonstrations
decide the expert's action, that fit is right; where they do not - states the expert never
visits, weights of features it never triggers (an expert that discards green never shows what
a green sort is worth to it) - the fit lands on a boundary of what the data allow (an L2 prior
pulls an unseen feature's weight to 0, the likelihood pushes the margin of seen choices to
infinity), and its greedy policy there is a guess with a systematic bias. This module replaces
that guess by a vote:

* **prior**: reward directions ``u`` over the features, drawn once per MDP (:func:`draw_prior`):
  each weight's sign is the designer's (``MDP.weight_bounds``; for the debris task
  :data:`protocols.mdp.SIGN_PRIOR`: a sort into the right bin is worth something, into the wrong
  bin costs, every action but noop costs effort), its magnitude ``|N(0, 1)|``, so the directions
  are uniform on the part of the sphere the signs allow - no scale, no ratio between the weights,
  is preferred (:func:`default_prior`; ``kind="loguniform"`` and ``"box"`` exist for comparison).
  Only directions matter: an optimal policy does not change when the reward is scaled.
* **committee** (:func:`build_committee`): each direction's optimal-action mask
  ``optimal[k, s, a]``, solved exactly. Many directions share one optimal policy: a direction
  ``u`` lies in the cone of a policy ``pi`` already solved when ``pi`` is greedy for
  ``Q = Psi_pi . u`` (``Psi_pi[s, a, k]``, the successor features of ``pi``), so each distinct
  policy is solved once and the rest of the committee is one matrix product per policy.
* **likelihood**: the limit of the MaxEnt likelihood for an expert that acts optimally - a
  member explains a demonstration when every demonstrated action is optimal for it in its state.
  When no member explains every step (observation errors, a prior without the true reward's
  direction), the members with the fewest unexplained steps are kept.
* **posterior-predictive policy** (:func:`vote`): in each state, the action that is optimal for
  the largest share of the kept members; among equal shares the caller's preferred action (the
  MaxEnt fit's greedy action, then the MDP's idle action).

The committee depends only on the MDP (T, phi, gamma) and the prior, never on demonstrations,
so it is built once per MDP and reused for every IRL run on it.
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import solve
from .mdp import MDP

DEFAULT_SIZE = 4000
"""Committee members by default: the posterior shares are means over the members that explain the
demonstrations, so more members resolve them finer (about 2 s to build at 4000 on the debris MDP)."""


@dataclass(frozen=True)
class Prior:
    """Reward directions: ``signs[k]`` in {-1, 0, +1} (0: either sign); magnitudes ``|N(0, 1)|``
    (``kind="gaussian"``), log-uniform over ``magnitude_decades`` decades (``"loguniform"``), or
    uniform in the box ``low``..``high`` (``"box"``, signs unused); ``size`` draws from ``seed``."""

    signs: tuple[float, ...]
    size: int = DEFAULT_SIZE
    magnitude_decades: float = 3.0
    seed: int = 0
    kind: Literal["gaussian", "loguniform", "box"] = "gaussian"
    low: tuple[float, ...] = ()
    high: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.size < 1:
            raise ValueError(f"prior size {self.size} must be >= 1")
        if self.magnitude_decades < 0:
            raise ValueError(f"magnitude_decades {self.magnitude_decades} must be >= 0")
        if any(s not in (-1.0, 0.0, 1.0) for s in self.signs):
            raise ValueError(f"prior signs {self.signs} must each be -1, 0 or +1")


def draw_prior(prior: Prior) -> np.ndarray:
    """``U[k, :]``: ``prior.size`` unit reward directions (rows), reproducible from ``prior.seed``."""
    rng = np.random.default_rng(prior.seed)
    K = len(prior.signs)
    if prior.kind == "box":
        U0: np.ndarray = rng.uniform(prior.low, prior.high, size=(prior.size, K))
        Ub: np.ndarray = U0 / np.linalg.norm(U0, axis=1, keepdims=True)
        return Ub
    if prior.kind == "gaussian":
        mag = np.abs(rng.normal(size=(prior.size, K)))
    else:
        mag = 10.0 ** rng.uniform(-prior.magnitude_decades / 2, prior.magnitude_decades / 2, size=(prior.size, K))
    signs = np.asarray(prior.signs, dtype=float)
    free = signs == 0.0
    s = np.where(free, rng.choice((-1.0, 1.0), size=(prior.size, K)), signs)
    U: np.ndarray = mag * s
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    return U


@dataclass(frozen=True)
class Committee:
    """``directions[k, :]`` and their exact optimal-action masks ``optimal[k, s, a]``; ``policies``
    distinct optimal policies were solved to build it."""

    directions: np.ndarray
    optimal: np.ndarray
    policies: int


def successor_features(mdp: MDP, T: solve.Transition, policy: np.ndarray) -> np.ndarray:
    """``Psi[s, a, k] = phi[s, a, k] + gamma E[Psi_pi(s') | s, a]``: the discounted feature counts
    of taking ``a`` in ``s`` and then following ``policy``, so that ``Q^pi = Psi . w`` for any ``w``."""
    S, A = mdp.n_states, mdp.n_actions
    phi_pi = mdp.phi[np.arange(S), policy]  # (S, K)
    P = solve.policy_matrix(T, policy)
    M = sp.identity(S, format="csc") - mdp.gamma * sp.csc_matrix(P)
    psi_pi = np.asarray(spla.splu(M).solve(np.ascontiguousarray(phi_pi)))
    nxt = np.asarray(T @ psi_pi).reshape(S, A, -1)
    out: np.ndarray = mdp.phi + mdp.gamma * nxt
    return out


def build_committee(mdp: MDP, directions: np.ndarray, *, rtol: float = 1e-6, atol: float = 1e-9) -> Committee:
    """The exact optimal-action mask of every direction (module docstring: one policy solve per
    distinct optimal policy, a matrix product for each direction in a known policy's cone)."""
    U = np.asarray(directions, dtype=float)
    if U.ndim != 2 or U.shape[1] != mdp.n_features:
        raise ValueError(f"directions must be (K, {mdp.n_features}), got {U.shape}")
    S, A = mdp.n_states, mdp.n_actions
    T = mdp.T
    optimal = np.zeros((len(U), S, A), dtype=bool)
    pending = np.arange(len(U))
    rows = np.arange(S)
    solved = 0
    while pending.size:
        k = int(pending[0])
        R = mdp.reward(U[k])
        best = solve.policy_iteration(T, R, mdp.gamma, policy0=solve.greedy_policy(R))
        solved += 1
        psi = successor_features(mdp, T, best.policy).reshape(S * A, -1)
        Q = (psi @ U[pending].T).reshape(S, A, -1)  # (S, A, n_pending)
        qmax = Q.max(axis=1)
        q_pi = Q[rows, best.policy]  # (S, n_pending)
        inside = np.all(q_pi >= qmax - (atol + rtol * np.abs(qmax)), axis=0)
        inside[0] = True  # the direction just solved, whatever rounding says
        qm = qmax[:, None, inside]
        optimal[pending[inside]] = np.moveaxis(Q[:, :, inside] >= qm - (atol + rtol * np.abs(qm)), 2, 0)
        pending = pending[~inside]
    return Committee(U, optimal, solved)


@dataclass(frozen=True)
class Vote:
    """The posterior-predictive ``policy[s]``, the share ``support[s]`` of kept members for which it
    is optimal, which members were kept (``kept[k]``) and how many demonstrated steps the kept ones
    leave unexplained (0: they explain every step)."""

    policy: np.ndarray
    support: np.ndarray
    kept: np.ndarray
    unexplained: int


def vote(
    committee: Committee,
    steps: np.ndarray,
    preferred: Sequence[np.ndarray],
) -> Vote:
    """The posterior-predictive policy of ``committee`` given demonstrated ``steps`` ((n, 2) state,
    action). ``preferred``: action arrays ``pi[s]`` in order of preference, for equal shares (the
    first whose action has the largest share wins; the lowest index otherwise)."""
    steps = np.asarray(steps, dtype=np.int64).reshape(-1, 2)
    pairs = np.unique(steps, axis=0) if steps.size else steps
    explained = committee.optimal[:, pairs[:, 0], pairs[:, 1]] if pairs.size else np.ones((len(committee.optimal), 0))
    missing = (~explained.astype(bool)).sum(axis=1)
    kept = missing == missing.min()
    share = committee.optimal[kept].mean(axis=0)  # (S, A)
    top = share >= share.max(axis=1, keepdims=True) - 1e-12
    S = share.shape[0]
    rows = np.arange(S)
    policy = np.argmax(top, axis=1).astype(np.int64)
    chosen = np.zeros(S, dtype=bool)
    for pref in preferred:
        p = np.asarray(pref, dtype=np.int64)
        take = ~chosen & top[rows, p]
        policy = np.where(take, p, policy)
        chosen |= take
    return Vote(policy, share[rows, policy], kept, int(missing.min()))


def prior_signs(mdp: MDP) -> tuple[float, ...]:
    """The sign of each weight that ``mdp.weight_bounds`` states (+1 for ``low >= 0``, -1 for
    ``high <= 0``, 0 for free)."""
    if not mdp.weight_bounds:
        return (0.0,) * mdp.n_features
    out = []
    for lo, hi in mdp.weight_bounds:
        out.append(1.0 if lo is not None and lo >= 0 else -1.0 if hi is not None and hi <= 0 else 0.0)
    return tuple(out)


def default_prior(mdp: MDP, *, size: int = DEFAULT_SIZE, seed: int = 0) -> Prior:
    """The prior this project uses: the MDP's stated signs, Gaussian magnitudes (directions uniform
    on the part of the sphere those signs allow: no scale and no ratio between weights preferred)."""
    return Prior(prior_signs(mdp), size=size, seed=seed)


_CACHE: dict[str, Committee] = {}
_CACHE_LOCK = threading.Lock()


def _key(mdp: MDP, prior: Prior) -> str:
    h = hashlib.sha256()
    T = mdp.T.tocsr()
    for arr in (T.data, T.indices, T.indptr, mdp.phi):
        h.update(np.ascontiguousarray(arr).tobytes())
    h.update(repr((mdp.gamma, prior)).encode())
    return h.hexdigest()


def committee_for(mdp: MDP, prior: Prior | None = None) -> Committee:
    """:func:`build_committee` of ``prior`` (default :func:`default_prior`) on ``mdp``, built once per
    process for each (MDP, prior) and then reused: it depends on no demonstration."""
    pr = default_prior(mdp) if prior is None else prior
    key = _key(mdp, pr)
    with _CACHE_LOCK:  # one build per key, whichever thread asks first
        com = _CACHE.get(key)
        if com is None:
            com = build_committee(mdp, draw_prior(pr))
            _CACHE[key] = com
    return com


def representative(committee: Committee, v: Vote) -> int:
    """The kept member whose optimal actions agree with ``v.policy`` in the most states (the lowest
    index among equals): a reward whose optimal policy is (nearly) the vote, for planners that need
    a reward rather than a policy."""
    kept = np.flatnonzero(v.kept)
    S = committee.optimal.shape[1]
    agree = committee.optimal[kept][:, np.arange(S), v.policy].sum(axis=1)
    return int(kept[int(np.argmax(agree))])
