"""The best response by decomposition (services.nodes.planner.decompose) against today's joint
best response and against the exact team solve."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from protocols import task
from protocols.team import lane_part, parse_team
from services.nodes.planner import bayes
from services.nodes.planner import best_response as B
from services.nodes.planner import decompose as D
from services.nodes.planner import neighbourhood as N
from services.nodes.planner import team_exact as X
from services.nodes.planner.mdp import debris_mdp
from services.nodes.planner.measures import truth

W = np.array(task.TRUE_WEIGHTS)


def small(rows: int, **kw: float) -> D.LocalModel:
    """A world of ``rows`` rows: the pickup table on the top row, the bins below it."""
    p = task.TaskParams(pickup_row=rows, green_row=2, red_row=1, start_row=rows, **kw)  # type: ignore[arg-type]
    return D.local_model(p, rows=rows)


def test_two_robot_default_equals_todays_joint_best_response() -> None:
    """expert + learner: the pair model on lane-local parts is today's 23,328-state joint model on
    the lanes the robots are in - same values and the same policy, state for state."""
    p = task.DEFAULT_PARAMS
    mdp = debris_mdp(p)
    pol = truth(mdp, W).policy
    space = bayes.InteractionSpace(p)
    res = bayes.run_sampling(
        space,
        bayes.AbstractSampler(p),
        pol,
        np.random.default_rng(3),
        true_collision=0.95,
        config=bayes.SamplingConfig(episodes=100, every=100, tie="action"),
    )
    cp = bayes.collision_table(res.counts, p)
    today = B.best_response(B.debris_joint_mdp(mdp, pol, W, cp))

    team = parse_team("expert,learner")
    loc = D.local_model(p)
    e, lr = team.robots
    j = D.embed_pair(loc, e.lane, lr.lane)
    prob = D.problem(team, W, loc=loc, expert_policies={0: D.lane_block(pol, e.lane, loc)})
    prob = dataclasses.replace(prob, collision={(1, 0): cp[j]})
    resp = D.decomposed_best_response(prob)
    pair = resp.pairs[(1, 0)].br
    assert resp.converged and resp.pair_solves == 1
    assert np.array_equal(pair.V, today.V[j])
    assert np.array_equal(resp.table(1), today.policy[j])
    # and the learned counts are what it planned with: the abstract truth instead gives other values
    truth_pair = D.decomposed_best_response(D.problem(team, W, loc=loc)).pairs[(1, 0)].br
    assert not np.allclose(truth_pair.V, today.V[j])


@pytest.mark.parametrize("lanes", [3, 5])
def test_two_robots_decomposition_is_the_exact_team_solve(lanes: int) -> None:
    """One learner whose only neighbour is an expert: its neighbourhood is the whole team, so the
    decomposition is exact - checked against the exact team model, built independently."""
    loc = small(3)
    for spec in ("expert,learner", "learner,expert"):
        prob = D.problem(parse_team(spec, lanes=lanes), W, loc=loc)
        resp = D.decomposed_best_response(prob)
        tm = X.team_mdp(prob)
        ex = X.exact_best_response(tm)
        vl = X.value_loss(resp, tm, ex)
        assert vl.loss_pct == pytest.approx(0.0, abs=1e-9) and vl.max_loss_pct == pytest.approx(0.0, abs=1e-9)
        assert vl.exact > 0.0


def test_exact_team_model_of_two_is_the_pair_model() -> None:
    """The exact team model (built robot by robot, collisions per pair) of an expert and a learner
    is the pair model (today's factored joint builder) entry for entry; a team of three's rows are
    distributions."""
    loc = small(3)
    prob = D.problem(parse_team("expert,learner"), W, loc=loc)
    tm = X.team_mdp(prob)
    nb = D.lift(prob.expert_policies[0], loc)
    jm = D.pair_mdp(
        loc, nb, prob.reward(0), prob.reward(1), D.pair_collision(loc, D.action_collision(0.95), None), prob.config
    )
    assert abs(tm.T - jm.T).max() < 1e-12 and np.allclose(tm.R, jm.R, atol=1e-12)
    three = X.team_mdp(D.problem(parse_team("learner,expert,learner"), W, loc=loc))
    assert np.allclose(np.asarray(three.T.sum(axis=1)).ravel(), 1.0, atol=1e-12)


def test_three_robots_within_the_bound_of_the_exact_solve() -> None:
    """Learners on both sides of an expert (each one's neighbourhood misses the other, who still
    shares the table), and a learner between two experts (two pair models combined): the
    decomposed policy, evaluated in the exact team model, loses under 1 % of the exact optimum."""
    loc = small(3)
    for spec in ("learner,expert,learner", "expert,learner,expert", "expert,learner,learner"):
        prob = D.problem(parse_team(spec), W, loc=loc)
        resp = D.decomposed_best_response(prob)
        vl = X.value_loss(resp, X.team_mdp(prob))
        assert resp.converged
        assert 0.0 <= vl.loss_pct <= 1.0, (spec, vl)


def test_lookahead_is_the_exact_backup_and_closes_the_gap() -> None:
    """A learner between two experts: its neighbourhood model is the whole team, so one backup of
    the factored value in it (:func:`neighbourhood.backups`, Kronecker-factored moves)
    equals the exact team model's backup, state for state; and the backups cut the value lost to
    the factored combination (1.48 % -> 0.05 % with three on three rows)."""
    loc = small(3)
    prob = D.problem(parse_team("expert,learner,expert"), W, loc=loc)
    tm = X.team_mdp(prob)
    base = D.decomposed_best_response(prob, lookahead=0)
    P, G = loc.n_parts, 2
    parts, g = tm.parts()
    q0 = base.factored_Q(1, parts, g)  # on the team's states
    rest, gg = np.divmod(np.arange(P**3 * G), G)
    rest, p_i = np.divmod(rest, P)
    p_1, p_2 = np.divmod(rest, P)
    q0_tab = base.factored_Q(1, {0: p_1, 2: p_2, 1: p_i}, gg)  # on the table's index
    perm = ((parts[0] * P + parts[2]) * P + parts[1]) * G + g
    assert np.array_equal(q0_tab[perm], q0)
    rewards = {r: prob.reward(r) for r in range(3)}
    p_act = D.action_collision(0.95)
    cps = tuple(prob.collision_table(1, k, D.lift(prob.expert_policies[k], loc), p_act) for k in (0, 2))
    Td = D.dense_local(loc)
    for shared in (False, True):  # an expert's moves contracted once, or per learner action: the same
        movers = [
            N.mover(Td, np.broadcast_to(np.asarray(prob.expert_policies[k]).reshape(P, G)[None], (P, P, G)),
                    rewards[k], shared=shared)
            for k in (0, 2)
        ]  # fmt: skip
        nbhd = ((movers[0], cps[0]), (movers[1], cps[1]))
        for n in (1, 2):
            q = N.backups(Td, loc.at_pickup, loc.mdp.gamma, nbhd, rewards[1], q0_tab, prob.config, n)
            qx = q0
            for _ in range(n):
                qx = tm.R + tm.gamma * (tm.T @ qx.max(axis=1)).reshape(-1, task.N_ACTIONS)
            assert np.abs(q[perm] - qx).max() < 1e-9
    ex = X.exact_best_response(tm)
    losses = [X.value_loss(D.decomposed_best_response(prob, lookahead=n), tm, ex).loss_pct for n in (0, 1, 3)]
    assert losses[0] > 1.0 and losses[2] < losses[1] < losses[0] / 2 and losses[2] < 0.1, losses
    # a learner with one neighbour has nothing to look ahead in: its pair model is its neighbourhood
    one = D.decomposed_best_response(D.problem(parse_team("expert,learner"), W, loc=loc))
    assert one.tables == {}


def test_iterated_best_response_between_learners_converges_and_helps() -> None:
    """expert,learner,learner: the learners next to each other coordinate by iterated best
    response; it converges, and each round does better than stopping after the first."""
    loc = small(3)
    prob = D.problem(parse_team("expert,learner,learner"), W, loc=loc)
    tm = X.team_mdp(prob)
    ex = X.exact_best_response(tm)
    once = X.value_loss(D.decomposed_best_response(prob, max_rounds=1), tm, ex)
    full = D.decomposed_best_response(prob)
    done = X.value_loss(full, tm, ex)
    assert full.converged and full.rounds > 1
    assert done.loss_pct < once.loss_pct / 3
    assert 0.0 <= done.loss_pct <= 2.0


def test_tables_over_the_neighbourhood() -> None:
    loc = small(3)
    team = parse_team("expert,learner,learner")
    resp = D.decomposed_best_response(D.problem(team, W, loc=loc))
    P = loc.n_parts
    tab = resp.table(1)  # neighbours expert (0) and learner2 (2), then itself
    assert resp.neighbourhood(1) == (0, 2, 1) and tab.shape == (P**3 * 2,) and tab.dtype == np.uint8
    rng = np.random.default_rng(0)
    parts = {r: rng.integers(P, size=50) for r in (0, 1, 2)}
    g = rng.integers(2, size=50)
    idx = ((parts[0] * P + parts[2]) * P + parts[1]) * 2 + g
    assert np.array_equal(tab[idx], resp.actions(1, parts, g))
    tab2 = resp.table(2)  # one neighbour: its pair policy
    assert tab2.shape == (P * P * 2,) and np.array_equal(tab2, resp.pairs[(2, 1)].br.policy)


def test_policy_index_from_the_robots_states() -> None:
    """The index a controller computes from the robots' states (protocols.team) finds the
    decomposition's action, on the full world."""
    team = parse_team("expert,learner,learner")
    resp = D.decomposed_best_response(D.problem(team, W))
    rng = np.random.default_rng(1)
    for i in team.learners:
        tab = resp.table(i)
        assert tab.size == team.policy_size(i)
        for _ in range(20):
            g = int(rng.integers(2))
            parts = {r: int(rng.integers(task.N_LANE_PART)) for r in range(team.n)}
            states = [(team.robots[r].lane, *task.robot_part_of(parts[r])[1:], g) for r in range(team.n)]
            want = resp.actions(i, {r: np.array([parts[r]]) for r in range(team.n)}, np.array([g]))[0]
            assert tab[team.policy_index(i, states)] == want


def test_exact_model_refuses_what_does_not_fit() -> None:
    prob = D.problem(parse_team("expert,learner,learner,learner"), W, loc=D.local_model())
    with pytest.raises(ValueError, match="too large"):
        X.team_mdp(prob)


@pytest.mark.expensive
@pytest.mark.timeout(900)
@pytest.mark.parametrize(
    ("spec", "rows"), [("expert,learner,learner", 4), ("expert,learner,learner", 6), ("expert,learner,expert", 6)]
)
def test_within_one_percent_on_larger_worlds(spec: str, rows: int) -> None:
    """The target: under 1 % of the exact joint value where the exact solve fits - two learners on
    the 4-row world (1.8 M rows, ~30 s) and on the real 6-row world (5.97 M rows, ~1 GB, 1-2 min),
    a learner between two experts on the real world (0.75 M rows, ~1 min)."""
    loc = small(rows) if rows < task.ROWS else D.local_model()
    prob = D.problem(parse_team(spec), W, loc=loc)
    vl = X.value_loss(D.decomposed_best_response(prob), X.team_mdp(prob, max_states=10**7))
    assert 0.0 <= vl.loss_pct < 1.0, vl


def _same_csr(a: object, b: object) -> bool:
    import scipy.sparse as sp

    assert isinstance(a, sp.csr_matrix) and isinstance(b, sp.csr_matrix)
    return (
        a.shape == b.shape
        and np.array_equal(a.indptr, b.indptr)
        and np.array_equal(a.indices, b.indices)
        and np.array_equal(a.data, b.data)
    )


def test_fast_builders_are_the_reference_bit_for_bit() -> None:
    """The compact CSR builder of joint and pair models is the padded reference entry for entry and
    bit for bit (so every solve on it, the default two-robot run's included, is unchanged): today's
    joint model with learned counts, and pair models against an expert and against a learner,
    with a collision certain in some cells (its factorised entries vanish)."""
    from services.nodes.planner import joint

    p = task.DEFAULT_PARAMS
    mdp = debris_mdp(p)
    pol = truth(mdp, W).policy
    res = bayes.run_sampling(
        bayes.InteractionSpace(p),
        bayes.AbstractSampler(p),
        pol,
        np.random.default_rng(3),
        true_collision=0.95,
        config=bayes.SamplingConfig(episodes=60, every=60, tie="action"),
    )
    cp = bayes.collision_table(res.counts, p)
    assert _same_csr(
        joint.factored_joint(mdp.T, pol, mdp.T, collision_prob=cp),
        joint.factored_joint_reference(mdp.T, pol, mdp.T, collision_prob=cp),
    )
    assert _same_csr(joint.factored_joint(mdp.T, pol, mdp.T), joint.factored_joint_reference(mdp.T, pol, mdp.T))
    loc = D.local_model()
    rng = np.random.default_rng(0)
    prob = D.problem(parse_team("expert,learner"), W, loc=loc)
    for nb in (D.lift(prob.expert_policies[0], loc), rng.integers(0, task.N_ACTIONS, 2 * loc.n_parts**2)):
        cpp = D.pair_collision(loc, D.action_collision(0.95), nb)
        cpp[D.pair_mask(loc), task.PICKUP] = 1.0
        for kw in ({}, {"collision_prob": cpp}):
            new = joint.factored_joint(loc.mdp.T, nb, loc.mdp.T, per_joint=True, **kw)  # type: ignore[arg-type]
            ref = joint.factored_joint_reference(loc.mdp.T, nb, loc.mdp.T, per_joint=True, **kw)  # type: ignore[arg-type]
            assert _same_csr(new, ref)


def test_fast_warmup_is_value_iteration_bit_for_bit() -> None:
    from services.nodes.planner import solve

    prob = D.problem(parse_team("expert,learner"), W)
    nb = D.lift(prob.expert_policies[0], prob.loc)
    cp = D.pair_collision(prob.loc, D.action_collision(0.95), None)
    jm = D.pair_mdp(prob.loc, nb, prob.reward(0), prob.reward(1), cp, prob.config)
    for tol in (100.0, 1.0):
        a = B.value_iteration(jm.T, jm.R, jm.gamma, tol=tol)
        b = solve.value_iteration(jm.T, jm.R, jm.gamma, tol=tol)
        assert a.iterations == b.iterations and np.array_equal(a.V, b.V) and np.array_equal(a.Q, b.Q)
        assert np.array_equal(a.policy, b.policy)


def test_pair_solves_grow_linearly_with_the_learners() -> None:
    """The work of the decomposition is pair solves: one per (learner, neighbour) per round, the
    rounds not growing with the chain - so the total grows linearly with N (the time per learner
    is in docs/decomposition.md; here the count, which a loaded machine cannot blur)."""
    solves = {}
    for n in (3, 4, 5, 6):
        team = parse_team(",".join(["expert"] + ["learner"] * (n - 1)))
        resp = D.decomposed_best_response(D.problem(team, W, loc=small(3)))
        assert resp.converged
        solves[n] = resp.pair_solves
    steps = [solves[n + 1] - solves[n] for n in (3, 4, 5)]
    assert max(steps) <= 6 and max(steps) - min(steps) <= 1, solves  # linear: a constant increment per learner


def test_a_learner_between_two_learners_keeps_the_factored_sum() -> None:
    """The state a four-robot stack trial livelocked in (trial 0 of `apprentice bench team --sizes 4`,
    the IRL weights and counts of that trial): the three learners at the pickup row, learner2
    holding a red debris. With three lookahead backups learner2 chose goto_pickup - a no-op there -
    forever; a learner whose two neighbours are learners keeps the factored sum, which goes to the
    red bin. The learners beside the expert still look ahead."""
    from services.nodes.planner import team_bayes as TB

    team = parse_team("expert,learner,learner,learner")
    learned = [740.1786132676486, 476.2635582295076, -1120.389410460207, -363.83634609380863, -6.176771658666899]
    prob = D.problem(team, {0: np.array(learned)})
    prob = dataclasses.replace(prob, counts=TB.learn_team(prob, seed=0, episodes=200)[0])
    resp = D.decomposed_best_response(prob)
    assert set(resp.tables) == {1}  # learner1 (beside the expert) looks ahead, learner2 does not
    states = {0: (4, 3, 0, 1, 1), 1: (3, 5, 0, 0, 0), 2: (2, 5, 2, 0, 0), 3: (1, 5, 0, 0, 0)}
    parts = {r: np.array([lane_part(s)]) for r, s in states.items()}
    assert task.ACTIONS[int(resp.actions(2, parts, np.array([0]))[0])] == "goto_red"
