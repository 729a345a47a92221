"""The abstract team simulator and the measures the bench and the report use (team_sim)."""

from __future__ import annotations

import numpy as np
import pytest

from protocols import task
from protocols.team import parse_team
from services.nodes.planner import decompose as D
from services.nodes.planner import team_sim as S

W = np.asarray(task.TRUE_WEIGHTS)


def test_discounted_return_by_hand() -> None:
    loc = D.local_model()
    s = task.state_index((1, task.DEFAULT_PARAMS.red_row, task.H_RED, task.ARM_EXTENDED, 0))
    states = np.array([s, s])
    actions = np.array([task.DROP, task.NOOP])
    # drop red in red: +10 and the effort -0.5; then a noop, free
    assert S.discounted_return(loc, W, states, actions) == pytest.approx(9.5)
    assert S.discounted_return(loc, W, np.array([s, s]), np.array([task.NOOP, task.DROP])) == pytest.approx(0.99 * 9.5)


def test_expert_alone_sorts_every_debris_and_the_deck_is_exact() -> None:
    team = parse_team("expert,learner,learner")
    resp = D.decomposed_best_response(D.problem(team, W))
    pol = S.TeamPolicies.of(resp)
    n = task.DEFAULT_PARAMS.n_debris
    for t in range(3):
        alone = S.simulate(pol, np.random.default_rng([7, t]), robots=team.experts)
        full = S.simulate(pol, np.random.default_rng([7, t]))
        for ep in (alone, full):
            assert ep.finished and ep.correct + ep.wrong + ep.lost == n
        assert alone.correct == n and alone.states.shape == (alone.steps, 1)
        assert full.states.shape == (full.steps, 3) and full.steps < alone.steps
        # the learners did sort: the expert's own drops are fewer than all debris
        drops = np.sum(full.actions[:, 0] == task.DROP)
        assert drops < n


def test_a_policy_that_never_finishes_is_a_disaster() -> None:
    team = parse_team("expert")
    loc = D.local_model()
    idle = S.TeamPolicies(team, loc, {0: np.full(loc.n_states, task.NOOP)})
    ep = S.simulate(idle, np.random.default_rng(0), max_steps=50)
    assert ep.disaster and ep.steps == 50 and ep.correct == 0


def test_learner_without_table_is_refused() -> None:
    team = parse_team("expert,learner")
    loc = D.local_model()
    with pytest.raises(ValueError, match="without a policy table"):
        S.simulate(S.TeamPolicies(team, loc, {0: np.zeros(loc.n_states, dtype=np.int64)}), np.random.default_rng(0))


def test_composition_figures_and_the_team_is_not_worse_by_the_experts_reward() -> None:
    res = S.evaluate(parse_team("expert,learner,expert"), trials=3, seed=1, exact_rows=None)
    f = res.figures("team_2e1l")
    assert set(f) == {
        "team_2e1l_sorted_12_pct",
        "team_2e1l_time_ratio",
        "team_2e1l_disasters",
        "team_2e1l_br_s",
        "team_2e1l_br_total_s",
    }
    assert f["team_2e1l_disasters"] == 0 and f["team_2e1l_sorted_12_pct"] == 100.0
    assert 0.0 < f["team_2e1l_time_ratio"] < 1.0
    assert len(res.expert_return_alone) == 2
    assert all(t > a for t, a in zip(res.team_return_by_expert, res.team_return_by_expert_alone, strict=True))
    two = S.evaluate(parse_team("expert,learner"), trials=2, seed=1, exact_rows=3)
    assert two.value_loss_pct == pytest.approx(0.0, abs=1e-9)
    assert "team_2_br_value_loss_pct" in two.figures("team_2")


def test_reference_figures_for_the_bench() -> None:
    figures, results = S.reference((2,), trials=2, seed=3, two_experts=False, exact_rows=3)
    for key in ("sorted_12_pct", "time_ratio", "disasters", "br_s", "br_value_loss_pct", "br_ratio_vs_today"):
        assert f"team_2_{key}" in figures
    assert figures["team_br_today_s"] > 0.0 and set(results) == {"team_2"}
    assert figures["team_2_br_value_loss_pct"] == pytest.approx(0.0, abs=1e-9)
