"""A learner's neighbourhood model, backed up without its transition matrix: the lookahead of
:func:`services.nodes.planner.decompose.decomposed_best_response`.

A learner with two neighbours ranges over ``(part_nb1, part_nb2, part_own, empty)`` - 93,312
states x 8 actions on six rows. Its model is never built: the three robots move independently
(the designer model of each one's lane, the table emptied by any of them), so ``E[V(s') | s, a]``
is a product of three per-robot moves, 36 x 36 matrices along the three axes of the value tensor
(:class:`Mover`; a learner neighbour's moves depend on this learner's part, an expert's do not),
and each pair in S_I collides independently (a collided pair frozen for the step, the third robot
moving): corrections on the S_I states alone. :func:`backups` equals the exact team model's
backup, state for state, where the neighbourhood is the whole team (tests/test_decompose.py).

Pure numpy, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from protocols import task

from .best_response import InteractionConfig

G = len(task.EMPTY)


@dataclass(frozen=True, eq=False)
class Mover:
    """A robot's lane-local moves in a learner's neighbourhood, as matrices over parts indexed by the
    learner's part ``c`` (a learner neighbour's action depends on it): from a table-full state, to a
    table-full successor (``full[c, p, p']``) or an emptied one (``emptied``); from an empty table
    (``empty``: every successor empty). ``reward[c, p, g]``: its reward for its action."""

    full: np.ndarray
    emptied: np.ndarray
    empty: np.ndarray
    reward: np.ndarray
    shared: bool
    """Its moves do not depend on the learner's part (an expert): contracted once for all actions."""
    moved: np.ndarray
    """``full + emptied``: from a full table, wherever the table ends up."""
    sparse: dict[str, sp.csr_matrix]
    """``full``/``empty``/``moved`` as block-diagonal sparse operators over ``(p, c) -> (p', c)``
    (``[p * P + c, p' * P + c] = m[c, p, p']``): a robot has at most five successors, so the
    products cost ~nnz x 36 instead of 36^4."""
    plain: dict[str, sp.csr_matrix]
    """A shared mover's ``m[0]`` as sparse ``(P, P)`` matrices (else empty)."""


def mover(Td: np.ndarray, act: np.ndarray, R: np.ndarray, shared: bool = False) -> Mover:
    """A robot's :class:`Mover` from the lane-local model's dense transitions ``Td[s, a, s']`` and
    reward ``R[s, a]``: ``act[c, p, g]`` is its action at its part ``p``, table flag ``g``, the
    learner at part ``c``."""
    P = act.shape[1]
    p = np.arange(P)
    src0 = np.broadcast_to(p * G + task.NOT_EMPTY, act.shape[:2])
    src1 = np.broadcast_to(p * G + task.IS_EMPTY, act.shape[:2])
    to0 = Td[src0, act[:, :, 0]]  # (C, P, S)
    to1 = Td[src1, act[:, :, 1]]
    rew = np.stack((R[src0, act[:, :, 0]], R[src1, act[:, :, 1]]), axis=-1)
    full, emptied = to0[:, :, 0::G], to0[:, :, 1::G]
    mats = {"full": full, "empty": to1[:, :, 1::G], "moved": full + emptied}
    blocks = {k: _block(np.broadcast_to(m, (P, P, P))) for k, m in mats.items()}
    plain = {k: sp.csr_matrix(m[0]) for k, m in mats.items()} if shared else {}
    return Mover(full, emptied, mats["empty"], rew, shared, mats["moved"], blocks, plain)


def _block(m: np.ndarray) -> sp.csr_matrix:
    """``m[c, p, p']`` as the sparse operator ``[p * P + c, p' * P + c]`` (block-diagonal in ``c``)."""
    P = m.shape[1]
    c, p, q = np.nonzero(m)
    return sp.csr_matrix((m[c, p, q], (p * P + c, q * P + c)), shape=(P * P, P * P))


def _on_x(B: sp.csr_matrix, X: np.ndarray) -> np.ndarray:
    """``out[a, y, c] = sum_x B[a * P + c, x * P + c] X[x, y, c]``: the first neighbour moving."""
    P = X.shape[0]
    out: np.ndarray = (B @ X.transpose(0, 2, 1).reshape(P * P, P)).reshape(P, P, P).transpose(0, 2, 1)
    return out


def _on_y(B: sp.csr_matrix, X: np.ndarray) -> np.ndarray:
    """``out[x, b, c] = sum_y B[b * P + c, y * P + c] X[x, y, c]``: the second neighbour moving."""
    P = X.shape[0]
    out: np.ndarray = (B @ X.transpose(1, 2, 0).reshape(P * P, P)).reshape(P, P, P).transpose(2, 0, 1)
    return out


def _move3_all(n1: Mover, n2: Mover, which: str, m3s: list[sp.csr_matrix], D: np.ndarray) -> np.ndarray:
    """``E[u, a, b, c] = sum_{x,y,z} m1[c, a, x] m2[c, b, y] m3s[u][c, z] D[x, y, z]``: the three
    robots of a neighbourhood moving independently (the learner's part ``c`` last) under each learner
    action ``u`` (``which``: the neighbours' ``full``, ``empty`` or ``moved`` moves), as sparse
    products. A neighbour whose moves do not depend on the learner's part (``shared``) is
    contracted once, before the actions."""
    P = D.shape[0]
    if n1.shared:  # [a, y, z]
        D = (n1.plain[which] @ D.reshape(P, P * P)).reshape(P, P, P)
    if n2.shared:  # [x, b, z]
        D = (n2.plain[which] @ D.transpose(1, 0, 2).reshape(P, P * P)).reshape(P, P, P).transpose(1, 0, 2)
    flat = np.ascontiguousarray(D.reshape(P * P, P).T)  # [z, (x, y)]
    out: np.ndarray = np.empty((len(m3s), P, P, P))
    for u, m3 in enumerate(m3s):
        E = (m3 @ flat).T.reshape(P, P, P)  # [x, y, c]: the learner's move under action u
        if not n2.shared:
            E = _on_y(n2.sparse[which], E)
        if not n1.shared:
            E = _on_x(n1.sparse[which], E)
        out[u] = E
    return out


def _move1(B: sp.csr_matrix, D: np.ndarray, axis: int) -> np.ndarray:
    """One neighbour (``axis`` 0 or 1 of ``D[x, y, c]``) moving by its block operator ``B``, the
    others frozen."""
    return _on_y(B, D) if axis == 1 else _on_x(B, D)


def backups(
    Td: np.ndarray,
    at_pickup: np.ndarray,
    gamma: float,
    neighbours: tuple[tuple[Mover, np.ndarray], tuple[Mover, np.ndarray]],
    R_i: np.ndarray,
    Q0: np.ndarray,
    config: InteractionConfig,
    n: int,
) -> np.ndarray:
    """``n`` Bellman backups of ``Q0`` (``(P^3 * 2, A)``, the table's index) in a learner's
    neighbourhood model: both neighbours on their policies (``neighbours[k] = (mover, cp)`` in lane
    order), the learner choosing, every robot moving by the designer model, the table emptied by
    any of them; each pair in S_I colliding independently with its ``cp[j, a]`` (``j = (part_k * P
    + part_own) * 2 + empty``; a collided pair frozen for the step, the third robot moving); reward
    both neighbours' plus the learner's, the expected collision costs and a pickup inside either
    interaction. ``Td[s, a, s']``: the lane-local model's transitions (states ``part * 2 +
    empty``), ``at_pickup[part]``: the part is at the pickup row. Returns the last ``Q``."""
    P, A = at_pickup.size, task.N_ACTIONS
    (m1, cp1), (m2, cp2) = neighbours
    cps = (cp1, cp2)
    at = at_pickup
    in1 = at[:, None, None] & at[None, None, :]  # [a, b, c]: the first neighbour's pair in S_I
    in2 = at[None, :, None] & at[None, None, :]
    c1 = np.broadcast_to(cps[0].reshape(P, P, G, A)[:, None, :, :, :], (P, P, P, G, A))  # j = (a * P + c) * 2 + g
    c2 = np.broadcast_to(cps[1].reshape(P, P, G, A)[None, :, :, :, :], (P, P, P, G, A))  # j = (b * P + c) * 2 + g
    c_idx = np.arange(P)
    R = np.empty((P, P, P, G, A))
    for g in range(G):
        base = m1.reward[:, :, g].T[:, None, :] + m2.reward[:, :, g].T[None, :, :]  # [a, b, c]
        R[:, :, :, g, :] = base[..., None] + R_i[c_idx * G + g][None, None, :, :]
    R += config.collision_penalty * (c1 + c2)
    R[..., task.PICKUP] += np.where(in1 | in2, config.pickup_penalty, 0.0)[..., None]
    # collisions happen only where a pair is in S_I: the corrections on those states alone
    hit = np.flatnonzero(np.broadcast_to(in1 | in2, (P, P, P)).ravel())
    h1 = c1.reshape(P**3, G, A)[hit]
    h2 = c2.reshape(P**3, G, A)[hit]
    w00, w10, w01, w11 = (1.0 - h1) * (1.0 - h2), h1 * (1.0 - h2), h2 * (1.0 - h1), h1 * h2
    R_flat = R.reshape(P**3, G, A)
    Q = Q0.reshape(P**3, G, A)
    f_i = Td[c_idx * G + task.NOT_EMPTY].transpose(1, 0, 2)  # [u, c, s']: the learner's successors, table full
    full_i = [sp.csr_matrix(f_i[u, :, 0::G]) for u in range(A)]
    all_i = [sp.csr_matrix(f_i[u, :, 0::G] + f_i[u, :, 1::G]) for u in range(A)]
    e_i = Td[c_idx * G + task.IS_EMPTY].transpose(1, 0, 2)
    empty_i = [sp.csr_matrix(e_i[u, :, 1::G]) for u in range(A)]
    for _ in range(n):
        V = Q[..., 0].copy()
        for u in range(1, A):
            np.maximum(V, Q[..., u], out=V)  # max over actions, column by column (numpy's strided max is slow)
        V = V.reshape(P, P, P, G)  # [a, b, c, g]
        V0, V1 = V[..., task.NOT_EMPTY], V[..., task.IS_EMPTY]
        E00 = np.empty((P, P, P, G, A))
        # a full table stays full only if no robot empties it
        D01 = V0 - V1
        full = _move3_all(m1, m2, "full", full_i, D01) + _move3_all(m1, m2, "moved", all_i, V1)
        E00[..., task.NOT_EMPTY, :] = full.transpose(1, 2, 3, 0)
        E00[..., task.IS_EMPTY, :] = _move3_all(m1, m2, "empty", empty_i, V1).transpose(1, 2, 3, 0)
        # a collided pair is frozen (it picks nothing): the third robot moves from the state as it is
        b1, b2 = m1.sparse, m2.sparse
        E10 = np.stack((_move1(b2["full"], D01, 1) + _move1(b2["moved"], V1, 1), _move1(b2["empty"], V1, 1)), axis=-1)
        E01 = np.stack((_move1(b1["full"], D01, 0) + _move1(b1["moved"], V1, 0), _move1(b1["empty"], V1, 0)), axis=-1)
        EV = E00.reshape(P**3, G, A)
        e00 = EV[hit]
        e10 = E10.reshape(P**3, G, 1)[hit]
        e01 = E01.reshape(P**3, G, 1)[hit]
        e11 = V.reshape(P**3, G, 1)[hit]
        EV[hit] = w00 * e00 + w10 * e10 + w01 * e01 + w11 * e11
        Q = R_flat + gamma * EV
    out: np.ndarray = Q.reshape(P**3 * G, A)
    return out
