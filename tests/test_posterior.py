"""The committee vote (services.nodes.planner.posterior) and the family benchmark."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from protocols import task
from services.bench import irl_family
from services.nodes.planner import irl, measures, pipeline, posterior, solve
from services.nodes.planner import mdp as M


@pytest.fixture(scope="module")
def debris() -> M.MDP:
    return M.debris_mdp()


@pytest.fixture(scope="module")
def committee(debris: M.MDP) -> posterior.Committee:
    return posterior.committee_for(debris, posterior.default_prior(debris, size=1500))


def test_prior_draws_directions_inside_the_signs(debris: M.MDP) -> None:
    signs = posterior.prior_signs(debris)
    assert signs == (1.0, 1.0, -1.0, -1.0, -1.0)
    for kind in ("gaussian", "loguniform"):
        U = posterior.draw_prior(posterior.Prior(signs, size=500, kind=kind))
        assert U.shape == (500, 5)
        assert np.allclose(np.linalg.norm(U, axis=1), 1.0)
        assert (U[:, :2] >= 0).all() and (U[:, 2:] <= 0).all()
    free = posterior.draw_prior(posterior.Prior((0.0, 1.0), size=400))
    assert (free[:, 0] < 0).any() and (free[:, 0] > 0).any() and (free[:, 1] > 0).all()
    with pytest.raises(ValueError, match="signs"):
        posterior.Prior((2.0,))
    with pytest.raises(ValueError, match="size"):
        posterior.Prior((1.0,), size=0)


def test_committee_masks_equal_an_exact_solve_of_each_direction(debris: M.MDP, committee: posterior.Committee) -> None:
    """The cone shortcut (one solve per distinct policy) gives each member the mask that solving
    it alone gives."""
    assert committee.policies < len(committee.directions)  # the shortcut did share solves
    rng = np.random.default_rng(5)
    for k in rng.choice(len(committee.directions), size=25, replace=False):
        R = debris.reward(committee.directions[k])
        best = solve.optimal_solution(debris.T, R, debris.gamma)
        assert (solve.optimal_action_mask(best.Q) == committee.optimal[k]).all(), k


def test_vote_takes_the_majority_and_breaks_equal_shares_by_preference() -> None:
    optimal = np.zeros((4, 2, 3), dtype=bool)
    optimal[:, 0, 0] = True  # state 0: every member has action 0 optimal (the demonstrated one)
    optimal[0, 0, 1] = True  # member 0 also finds action 1 optimal there
    optimal[:3, 1, 2] = True  # state 1: three members say 2 ...
    optimal[3, 1, 1] = True  # ... one says 1
    com = posterior.Committee(np.eye(4, 3), optimal, 4)
    v = posterior.vote(com, np.array([[0, 0]]), [np.array([1, 1])])
    assert v.kept.all() and v.unexplained == 0
    assert v.policy.tolist() == [0, 2] and v.support.tolist() == [1.0, 0.75]
    # a demonstrated step only member 0 explains keeps member 0 alone
    v = posterior.vote(com, np.array([[0, 1]]), [])
    assert v.kept.tolist() == [True, False, False, False]
    assert v.policy.tolist() == [0, 2]  # member 0: actions 0 and 1 tie in state 0 -> lowest index
    # a step no member explains: the members with the fewest unexplained steps stay
    v = posterior.vote(com, np.array([[1, 0], [0, 0]]), [])
    assert v.kept.all() and v.unexplained == 1
    # equal shares: the preferred action wins
    optimal2 = np.zeros((2, 1, 2), dtype=bool)
    optimal2[0, 0, 0] = optimal2[1, 0, 1] = True
    com2 = posterior.Committee(np.eye(2), optimal2, 2)
    assert posterior.vote(com2, np.empty((0, 2)), [np.array([1])]).policy.tolist() == [1]
    assert posterior.vote(com2, np.empty((0, 2)), []).policy.tolist() == [0]
    assert posterior.representative(com, posterior.vote(com, np.array([[0, 0]]), [])) == 0


def _idle_expert_weights() -> tuple[float, ...]:
    return (6.7327, 3.4281, -9.5903, -9.8347, -0.4141)  # delivers one red, discards green, idles


def test_the_vote_keeps_every_demonstrated_unique_optimum(committee: posterior.Committee) -> None:
    """Issue 11: the greedy policy takes the demonstrated action in every visited state where that
    action is the expert's unique optimum - for experts of several rewards, whole and cut."""
    vectors = [
        task.TRUE_WEIGHTS,
        _idle_expert_weights(),
        (9.01, 3.04, -3.77, -9.16, -0.38),
        (2.6, 9.7, -2.0, -5.2, -0.4),
    ]
    for w in vectors:
        params = dataclasses.replace(task.DEFAULT_PARAMS, true_weights=w)
        m = M.debris_mdp(params)
        tr = measures.truth(m)
        rng = np.random.default_rng(1)
        demos = [M.demonstration(tr.policy, rng, params) for _ in range(5)]
        for cut in (0, 5):
            pairs = [M.cut_with_end(m, t, e, cut) for t, e in demos]
            trajs, ends = [t for t, _ in pairs], [e for _, e in pairs]
            rep = pipeline.learn_reward(
                dataclasses.replace(m, true_weights=None), trajs, ends=ends, committee=committee
            )
            for s, a in {p for t in trajs for p in t}:
                if tr.optimal[s].sum() == 1:
                    assert rep.policy[s] == a, (w, cut, task.state_of(s), task.ACTIONS[a])


def test_the_vote_beats_maxent_alone_where_the_demonstrations_leave_weights_open(
    committee: posterior.Committee,
) -> None:
    """An expert that discards green and idles after one red: MaxEnt pulls the weight of the
    green sort it never shows to 0, so its learner never carries green anywhere; the committee
    keeps the rewards that explain the demonstrations, and most of them value a green sort."""
    params = dataclasses.replace(task.DEFAULT_PARAMS, true_weights=_idle_expert_weights())
    m = M.debris_mdp(params)
    tr = measures.truth(m)
    rng = np.random.default_rng(0)
    demos = [M.demonstration(tr.policy, rng, params) for _ in range(20)]
    trajs = [t for t, _ in demos]
    assert {e for _, e in demos} == {task.END_IDLE}
    fit = irl.maxent_irl(m, trajs)
    voted = irl.maxent_irl(m, trajs, committee=committee)
    assert abs(fit.weights[1]) < 1e-2  # green_in_green: never shown, pulled to 0
    d_fit = measures.policy_divergence(tr, fit.greedy_policy).pct
    d_vote = measures.policy_divergence(tr, voted.greedy_policy).pct
    assert d_vote < d_fit - 5.0, (d_vote, d_fit)
    assert voted.maxent_policy is not None and (voted.maxent_policy == fit.greedy_policy).all()
    assert voted.unexplained == 0 and voted.committee_kept >= 1
    # the reported weights are a kept member's: its optimal policy is the vote almost everywhere
    best = solve.optimal_solution(m.T, m.reward(voted.weights), m.gamma)
    mask = solve.optimal_action_mask(best.Q)
    assert mask[np.arange(m.n_states), voted.greedy_policy].mean() > 0.9


def test_family_benchmark_runs(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    """``apprentice bench irl --family 3`` as a test that it runs, not that it meets the targets."""
    from services import cli

    png = tmp_path / "fam.png"
    argv = ["bench", "irl", "--family", "3", "--seed", "0", "--json", "--committee-size", "800", "--figure", str(png)]
    assert cli.main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    for key in (
        "family_n",
        "family_dropped",
        "family_mean_div_20_full_pct",
        "family_worst_div_20_full_pct",
        "family_mean_div_5_full_pct",
        "family_mean_div_5_cut_pct",
        "family_bc_mean_div_20_full_pct",
        "family_bc_mean_div_5_full_pct",
        "family_bc_mean_div_5_cut_pct",
        "family_wall_s_max",
        "machine",
        "versions",
    ):
        assert key in out, key
    assert out["family_n"] == 3 and len(out["family_vectors"]) == 3
    assert 0.0 <= out["family_mean_div_20_full_pct"] <= out["family_worst_div_20_full_pct"] <= 100.0
    for r in out["family_vectors"]:
        lo, hi = irl_family.LOW, irl_family.HIGH
        assert all(a <= w <= b for w, a, b in zip(r["weights"], lo, hi, strict=True))
    assert png.stat().st_size > 5000
    assert cli.main(["bench", "irl", "--family", "-1"]) == 2
