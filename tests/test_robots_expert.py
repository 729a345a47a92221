"""The expert's policy on the shared debris MDP (protocols.mdp), simulated abstractly."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from protocols import task
from protocols.mdp import debris_mdp, expert_policy, feature_array, transition_matrix, value_iteration


def simulate(policy: np.ndarray, rng: np.random.Generator, params: task.TaskParams, max_steps: int = 3000):
    """Play ``policy`` in the designer model with a real table of ``n_debris`` balls
    (the table empties when the last ball is picked, not by chance).

    Returns (correct sorts, wrong sorts, steps, final state)."""
    colours = ["red"] * (params.n_debris - params.n_debris // 2) + ["green"] * (params.n_debris // 2)
    rng.shuffle(colours)
    x, y, hand, arm, empty = task.start_state(params.expert_lane, params)
    correct = wrong = 0
    for step in range(max_steps):
        if empty == task.IS_EMPTY and hand == task.H_NONE:
            return correct, wrong, step, (x, y, hand, arm, empty)
        a = int(policy[task.state_index((x, y, hand, arm, empty))])
        if a in (task.GOTO_PICKUP, task.GOTO_RED, task.GOTO_GREEN):
            row = params.station_row(a)
            if arm == task.ARM_CLOSED and y != row and rng.random() < params.p_move:
                y += 1 if row > y else -1
        elif a == task.EXTEND:
            arm = task.ARM_EXTENDED
        elif a == task.CLOSE:
            arm = task.ARM_CLOSED
        elif a == task.PICKUP:
            ok = y == params.pickup_row and arm == task.ARM_EXTENDED and hand == task.H_NONE and colours
            if ok and rng.random() < params.p_pick:
                hand = task.H_RED if colours.pop() == "red" else task.H_GREEN
                empty = task.NOT_EMPTY if colours else task.IS_EMPTY
        elif a == task.DROP and arm == task.ARM_EXTENDED and hand != task.H_NONE:
            right = (y == params.red_row and hand == task.H_RED) or (y == params.green_row and hand == task.H_GREEN)
            wrong_bin = (y == params.red_row and hand == task.H_GREEN) or (y == params.green_row and hand == task.H_RED)
            correct += right
            wrong += wrong_bin
            hand = task.H_NONE
    return correct, wrong, max_steps, (x, y, hand, arm, empty)


def test_model_arrays_are_well_formed() -> None:
    T = transition_matrix().toarray().reshape(task.N_STATES, task.N_ACTIONS, task.N_STATES)
    phi = feature_array()
    assert np.allclose(T.sum(axis=2), 1.0)
    assert set(np.unique(phi)) <= {0.0, 1.0}
    # a drop of red at the red bin with the arm extended is exactly red_in_red (+ the penalty)
    s = task.state_index((3, 1, task.H_RED, task.ARM_EXTENDED, 0))
    assert tuple(phi[s, task.DROP]) == (1.0, 0.0, 0.0, 0.0, 1.0)
    assert tuple(phi[s, task.NOOP]) == (0.0, 0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("gamma", [0.0, 0.5, 0.9])
def test_value_iteration_on_a_two_state_chain(gamma: float) -> None:
    # state 0: action 0 stays (r = 0), action 1 moves to state 1 (r = -1)
    # state 1: action 0 stays (r = +1), action 1 moves to state 0 (r = 0)
    T = np.zeros((2, 2, 2))
    T[0, 0, 0] = T[0, 1, 1] = T[1, 0, 1] = T[1, 1, 0] = 1.0
    R = np.array([[0.0, -1.0], [1.0, 0.0]])
    sol = value_iteration(T.reshape(4, 2), R, gamma, tol=1e-12)
    v1 = 1.0 / (1.0 - gamma)
    v0 = max(0.0, -1.0 + gamma * v1)
    assert sol.V == pytest.approx([v0, v1], abs=1e-8)
    assert sol.policy[1] == 0
    assert sol.policy[0] == (1 if -1.0 + gamma * v1 > 1e-9 else 0)  # ties go to the lower index


def test_expert_policy_sorts_all_twelve_under_the_designer_model(rng: np.random.Generator) -> None:
    sol = expert_policy(debris_mdp())
    params = task.DEFAULT_PARAMS
    for _ in range(20):
        correct, wrong, steps, final = simulate(sol.policy, rng, params)
        assert (correct, wrong) == (12, 0), (correct, wrong, steps)
        assert final[2] == task.H_NONE and final[4] == task.IS_EMPTY
    # and with the table empty and the hand empty it rests
    done = task.state_index((3, 1, task.H_NONE, task.ARM_EXTENDED, task.IS_EMPTY))
    assert sol.policy[done] == task.NOOP


def test_with_penalty_minus_one_the_expert_does_not_sort(rng: np.random.Generator) -> None:
    """With -1 per action a delivery round trip costs more than it earns: the
    optimal expert never walks back to the table from a bin, so it sorts at most
    the one debris it can reach from its start (row 6 is one row from the table;
    DESIGN.md's 'never moves' holds from every row two or more rows away)."""
    params = dataclasses.replace(task.DEFAULT_PARAMS, true_weights=(10.0, 10.0, -10.0, -10.0, -1.0))
    sol = expert_policy(debris_mdp(params))
    for row in (params.red_row, params.green_row, 2):
        for arm in (task.ARM_CLOSED, task.ARM_EXTENDED):
            s = task.state_index((3, row, task.H_NONE, arm, task.NOT_EMPTY))
            assert sol.policy[s] == task.NOOP, (row, arm, task.ACTIONS[sol.policy[s]])
            assert sol.V[s] == pytest.approx(0.0, abs=1e-9)
    for _ in range(20):
        correct, wrong, steps, final = simulate(sol.policy, rng, params, max_steps=400)
        assert correct + wrong <= 1 and steps == 400 and final[4] == task.NOT_EMPTY
    # the same MDP with -0.5 sorts everything (above): the penalty alone makes the difference
    start = task.state_index(task.start_state(3, params))
    assert sol.V[start] < 0.1 < expert_policy(debris_mdp()).V[start]


def test_equally_good_gotos_head_for_where_the_robot_will_stop() -> None:
    # From the table both bins lie south: goto_red and goto_green are equally good until the
    # green row. The expert names the one a camera can recover from where the motion ends.
    pol = expert_policy(debris_mdp()).policy
    name = {st: task.ACTIONS[pol[task.state_index(st)]] for st in [(3, 5, 2, 0, 0), (3, 4, 2, 0, 0), (3, 5, 1, 0, 0)]}
    assert name == {(3, 5, 2, 0, 0): "goto_green", (3, 4, 2, 0, 0): "goto_green", (3, 5, 1, 0, 0): "goto_red"}


@pytest.mark.parametrize(
    "weights",
    [
        task.TRUE_WEIGHTS,
        (6.7327, 3.4281, -9.5903, -9.8347, -0.4141),  # discards green, delivers one red, idles
        (5.0, 5.0, -5.0, -5.0, -0.5),  # one delivery, then idle
        (2.6, 9.7, -2.0, -5.2, -0.4),
        (9.6, 2.3, -0.3, -1.1, -0.4),
        (4.0, 9.0, -6.0, -2.0, -0.3),
    ],
)
def test_the_expert_plays_the_policy_the_planner_takes_for_its(weights: tuple[float, ...]) -> None:
    """One model for every room (issue 15): the controller's expert, the planner's reference
    (services.nodes.planner.measures.truth, which the benchmarks, synthetic demonstrations and table 4.2
    sample) are the same policy, tie-break included."""
    from robots.controller import expert_behaviour
    from services.nodes.planner import mdp as planner_mdp
    from services.nodes.planner import measures

    played = expert_behaviour(task.DEFAULT_PARAMS, task.format_weights(weights)).policy
    params = dataclasses.replace(task.DEFAULT_PARAMS, true_weights=weights)
    reference = measures.truth(planner_mdp.debris_mdp(params)).policy
    assert (played == reference).all()
    # and the tie-break is the expert's, not the lowest index: carrying green from the table
    # (both gotos move toward the bins there) it names the green bin
    if weights == task.TRUE_WEIGHTS:
        assert played[task.state_index((3, 5, task.H_GREEN, task.ARM_CLOSED, 0))] == task.GOTO_GREEN
