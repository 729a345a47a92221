"""Interaction counts per pair of a team (services.nodes.planner.team_bayes)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from protocols import task
from protocols.team import parse_team
from services.nodes.planner import bayes
from services.nodes.planner import decompose as D
from services.nodes.planner import team_bayes as TB
from services.nodes.planner.mdp import debris_mdp
from services.nodes.planner.measures import truth

W = np.array(task.TRUE_WEIGHTS)


def test_todays_counts_become_a_pairs_counts() -> None:
    """The physics path: counts of today's sampler (here the abstract one; the sandbox's are the
    same cells) added to an expert-learner pair give today's collision table on that pair."""
    p = task.DEFAULT_PARAMS
    pol = truth(debris_mdp(p), W).policy
    res = bayes.run_sampling(
        bayes.InteractionSpace(p),
        bayes.AbstractSampler(p, p_collision=(0.9, 0.2, 0.95, 0.5, 0.1)),
        pol,
        np.random.default_rng(5),
        true_collision=0.5,
        config=bayes.SamplingConfig(episodes=300, every=300, tie="action"),
    )
    today = bayes.collision_table(res.counts, p)
    loc = D.local_model(p)
    team = TB.TeamCounts(loc, [(1, 0)], tie="action", pool_pairs=False)
    added = TB.from_interaction_counts(res.counts, loc, pol, team, (1, 0))
    assert added == res.counts.transitions > 0
    j = D.embed_pair(loc, p.expert_lane, p.learner_lane)
    nb = D.lift(D.lane_block(pol, p.expert_lane, loc), loc)
    assert np.allclose(team.table((1, 0), nb), today[j], atol=1e-12)


def test_pooling_across_pairs_learns_faster() -> None:
    """Every adjacent pair is the same picture: pooling a cell's counts over the pairs of a team
    of four gives a smaller error than each pair's own counts, with the same episodes."""
    prob = D.problem(parse_team("expert,learner,learner,learner"), W, loc=D.local_model())
    _, own = TB.learn_team(prob, seed=2, episodes=300, pool_pairs=False)
    _, pooled = TB.learn_team(prob, seed=2, episodes=300, pool_pairs=True)
    assert set(own.linf) == {(1, 0), (1, 2), (2, 1), (2, 3), (3, 2)}
    assert max(pooled.linf.values()) < min(own.linf.values())
    assert max(pooled.linf.values()) < 0.15


def test_learner_neighbour_collides_by_its_own_action() -> None:
    """Between learners either one's interaction action may collide: a goto next to a neighbour
    that extends still collides; next to one that moves away it never does."""
    loc = D.local_model()
    mask = D.pair_mask(loc)
    j0 = int(np.flatnonzero(mask)[0])
    rng = np.random.default_rng(0)
    for nb_action, learner, expect in (
        (task.EXTEND, True, 0.95),
        (task.GOTO_RED, True, 0.0),
        (task.EXTEND, False, 0.0),
    ):
        s = TB.PairSampler(loc, 0.95, learner_neighbour=learner)
        nb = np.full(mask.size, nb_action)
        hits = [s.episode(j0, nb, [task.GOTO_PICKUP], rng)[0][3] for _ in range(400)]
        assert np.mean(hits) == pytest.approx(expect, abs=0.05)


def test_best_response_from_learned_counts() -> None:
    """The decomposition plans with the learned counts: close to planning with the truth."""
    loc = D.local_model()
    prob = D.problem(parse_team("expert,learner,learner"), W, loc=loc)
    counts, _ = TB.learn_team(prob, seed=1, episodes=500)
    learned = D.decomposed_best_response(dataclasses.replace(prob, counts=counts))
    exact = D.decomposed_best_response(prob)
    assert learned.converged
    for i in (1, 2):
        assert np.mean(learned.table(i) != exact.table(i)) < 0.1
