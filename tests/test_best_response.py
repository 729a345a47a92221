"""The joint model and the learner's best response: a tiny joint MDP whose answer is
known, the vectorised joint transitions against the per-state model, and spot checks
on the real 23,328-state joint space."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from protocols import task
from services.nodes.planner import bayes as B
from services.nodes.planner import best_response as BR
from services.nodes.planner import joint, measures
from services.nodes.planner import mdp as M


def test_tiny_joint_mdp_learner_waits_while_the_other_robot_is_at_the_table() -> None:
    """Expert parts: 0 away, 1 and 2 at the table (it stays two steps), cycling 0 -> 1 -> 2 -> 0
    with its single action. Learner: one part, actions wait (a0) / work (a1), both self-loops.
    Work earns 1, but at the table with the expert it collides with certainty: state unchanged,
    penalty -5. No shared variable (G = 1). Known answer: work when the expert is away, wait
    while it is at the table."""
    T_e = np.zeros((3, 1, 3))
    T_e[0, 0, 1] = 1.0  # away -> table (first step)
    T_e[1, 0, 2] = 1.0  # table -> table (second step)
    T_e[2, 0, 0] = 1.0  # table -> away
    T_l = np.ones((1, 2, 1))  # wait, work: the learner stays put
    cp = np.zeros((3, 2))
    cp[[1, 2], 1] = 1.0  # joint j = e (one learner part, G = 1): work collides at the table
    T = joint.factored_joint(
        sp.csr_matrix(T_e.reshape(3, 3)),
        np.zeros(3, dtype=int),
        sp.csr_matrix(T_l.reshape(2, 1)),
        n_shared=1,
        collision_prob=cp,
    )
    np.testing.assert_allclose(np.asarray(T.sum(axis=1)).ravel(), 1.0)
    R = np.array([[0.0, 1.0], [0.0, 1.0 - 5.0], [0.0, 1.0 - 5.0]])
    jm = BR.JointMDP(T, R, 0.9, np.array([False, True, True]), 0.0)
    br = BR.best_response(jm)
    assert br.policy.tolist() == [1, 0, 0]
    assert br.policy.dtype == np.uint8
    # V: away -> work (1), then wait twice (0): V(0) = 1 / (1 - 0.9^3)
    assert br.V[0] == pytest.approx(1.0 / (1.0 - 0.9**3))
    # a collision is certain, so working at the table would also stall the expert: never worth it
    assert br.Q[1, 1] < br.Q[1, 0]


def test_joint_transitions_match_the_per_state_model(rng: np.random.Generator) -> None:
    m = M.debris_mdp()
    pol = rng.integers(8, size=216)
    cp = np.zeros((task.N_JOINT_STATES, 8))
    mask = joint.interaction_mask()
    cp[mask] = rng.uniform(0, 1, size=(int(mask.sum()), 8))
    T = joint.factored_joint(m.T, pol, m.T, collision_prob=cp)
    assert T.shape == (task.N_JOINT_STATES * 8, task.N_JOINT_STATES)
    np.testing.assert_allclose(np.asarray(T.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    picks = list(rng.choice(task.N_JOINT_STATES, size=60, replace=False)) + list(np.flatnonzero(mask)[:20])
    for j in picks:
        js = task.joint_of(int(j))
        a_e = int(pol[task.state_index(task.split_joint(js)[0])])
        for a in range(8):
            row = T[int(j) * 8 + a].toarray().ravel()
            expect = np.zeros(task.N_JOINT_STATES)
            for p, ns in joint.factorised_successors(js, a_e, a):
                expect[task.joint_index(ns)] += p * (1.0 - cp[j, a])
            expect[j] += cp[j, a]  # collision: unchanged
            np.testing.assert_allclose(row, expect, atol=1e-12)


def test_the_table_is_shared() -> None:
    """Both robots pick from a table with debris left: it is empty afterwards if either picked the
    last one: P = 1 - (1 - 0.9/12)^2. A robot that picks from an empty table gets nothing."""
    j = (3, 5, 0, 1, 2, 5, 0, 1, 0)
    succ = joint.factorised_successors(j, task.PICKUP, task.PICKUP)
    p_empty = sum(p for p, ns in succ if ns[8] == task.IS_EMPTY)
    assert p_empty == pytest.approx(1 - (1 - 0.9 / 12) ** 2)
    assert sum(p for p, _ in succ) == pytest.approx(1.0)
    done = joint.factorised_successors((3, 5, 0, 1, 2, 5, 0, 1, 1), task.PICKUP, task.PICKUP)
    assert done == [(1.0, (3, 5, 0, 1, 2, 5, 0, 1, 1))]
    assert joint.interaction_mask()[task.joint_index(j)]
    assert not joint.interaction_mask()[task.joint_index((3, 4, 0, 1, 2, 5, 0, 1, 0))]


@pytest.fixture(scope="module")
def real() -> tuple[M.MDP, measures.Truth, BR.BestResponse]:
    """The debris joint space with the true expert and counts from 1000 abstract episodes."""
    m = M.debris_mdp()
    tr = measures.truth(m)
    space = B.InteractionSpace()
    res = B.run_sampling(
        space,
        B.AbstractSampler(),
        tr.policy,
        np.random.default_rng(0),
        true_collision=0.95,
        config=B.SamplingConfig(tie="all"),
    )
    jm = BR.debris_joint_mdp(m, tr.policy, m.true_weights, B.collision_table(res.counts))
    return m, tr, BR.best_response(jm)


def test_real_joint_space_spot_checks(real: tuple[M.MDP, measures.Truth, BR.BestResponse]) -> None:
    _, tr, br = real
    assert br.converged and br.policy.shape == (task.N_JOINT_STATES,)
    e_pol = tr.policy

    def a_e(j: tuple[int, ...]) -> int:
        return int(e_pol[task.state_index(task.split_joint(j)[0])])

    checked = 0
    for j_idx in range(task.N_JOINT_STATES):
        j = task.joint_of(j_idx)
        if j[0] != 3 or j[4] != 2 or j[8] != task.NOT_EMPTY:
            continue
        act = int(br.policy[j_idx])
        if j[1] == 5 and a_e(j) == task.PICKUP:
            if j[5] == 5:  # both at the table while the expert picks: the learner does not pick
                assert act != task.PICKUP, j
                checked += 1
            if j[5] == 4 and j[6] == task.H_NONE and j[7] == task.ARM_CLOSED:  # waiting next to it
                assert act != task.GOTO_PICKUP, j
                checked += 1
    assert checked == 7  # 6 learner configurations at the table, 1 waiting at row 4
    # the expert is away with a debris, the learner's hand is empty at row 4: it goes to the table
    assert br.policy[task.joint_index((3, 3, 1, 0, 2, 4, 0, 0, 0))] == task.GOTO_PICKUP


def test_team_value_beats_the_expert_alone(real: tuple[M.MDP, measures.Truth, BR.BestResponse]) -> None:
    _, tr, br = real
    start = task.joint_index((*task.start_state(3)[:4], *task.start_state(2)[:4], task.NOT_EMPTY))
    solo = tr.V[task.state_index(task.start_state(3))]
    assert br.V[start] > 1.2 * solo


def test_bad_collision_tables_are_rejected() -> None:
    m = M.debris_mdp()
    pol = measures.truth(m).policy
    with pytest.raises(ValueError, match="collision_prob must be"):
        BR.debris_joint_mdp(m, pol, m.true_weights, np.zeros((10, 8)))
    cp = np.zeros((task.N_JOINT_STATES, 8))
    cp[0, 0] = 0.5  # joint state 0 is not in S_I
    with pytest.raises(ValueError, match="outside S_I"):
        BR.debris_joint_mdp(m, pol, m.true_weights, cp)
    with pytest.raises(ValueError, match="expert_policy"):
        joint.factored_joint(m.T, np.full(216, 9), m.T)


def test_learned_weight_scale_does_not_change_the_best_response(
    real: tuple[M.MDP, measures.Truth, BR.BestResponse],
) -> None:
    """MaxEnt weights come at an arbitrary scale (hundreds); they are rescaled to the designer's
    units before the interaction penalties apply, so x50 weights give the same answer."""
    m, tr, br = real
    cfg = BR.InteractionConfig()
    np.testing.assert_allclose(cfg.scaled(50 * m.true_weights), m.true_weights)
    assert BR.InteractionConfig(weight_scale=None).scaled(50 * m.true_weights)[0] == 500
    space = B.InteractionSpace()
    res = B.run_sampling(
        space,
        B.AbstractSampler(),
        tr.policy,
        np.random.default_rng(0),
        true_collision=0.95,
        config=B.SamplingConfig(tie="all"),
    )
    big = BR.best_response(BR.debris_joint_mdp(m, tr.policy, 50 * m.true_weights, B.collision_table(res.counts)))
    assert (big.policy == br.policy).all()
