"""The team spec (protocols.team) and the single-robot MDP of W lanes (protocols.task / mdp)."""

from __future__ import annotations

import numpy as np
import pytest

from protocols import mdp as M
from protocols import task
from protocols.errors import UsageError
from protocols.team import DEFAULT, MAX_ROBOTS, TeamError, parse_team, team_of


def test_default_team_is_todays_lanes() -> None:
    t = parse_team("expert,learner")
    assert t == DEFAULT and t.lanes == task.LANES == 3
    assert [(r.name, r.role, r.lane) for r in t.robots] == [
        ("expert", "expert", task.DEFAULT_PARAMS.expert_lane),
        ("learner", "learner", task.DEFAULT_PARAMS.learner_lane),
    ]
    assert t.pairs() == ((0, 1),) and t.text() == "expert,learner"


def test_lane_order_names_and_adjacency() -> None:
    t = parse_team(" learner, Expert ,learner")
    assert t.lanes == 3 and [r.lane for r in t.robots] == [3, 2, 1]
    assert t.names == ("learner1", "expert", "learner2")
    assert t.pairs() == ((0, 1), (1, 2)) and t.neighbours(1) == (0, 2) and t.neighbours(0) == (1,)
    assert not t.adjacent(0, 2) and t.learners == (0, 2) and t.experts == (1,)
    four = parse_team("expert,learner,learner,learner")
    assert four.lanes == 4 and [r.lane for r in four.robots] == [4, 3, 2, 1]
    assert four.pairs() == ((0, 1), (1, 2), (2, 3))
    wide = parse_team("expert,learner", lanes=5)
    assert [r.lane for r in wide.robots] == [5, 4]
    assert parse_team("expert,expert").names == ("expert1", "expert2")  # experts alone: the baseline
    assert parse_team("expert").learners == ()


@pytest.mark.parametrize(
    ("text", "lanes", "needle"),
    [
        ("expert,pilot", None, "robot 2 has unknown role 'pilot'"),
        ("expert,learner,learner,learner", 3, "4 robots do not fit in 3 lanes"),
        ("learner,learner", None, "a learner has no expert to learn from"),
        (",".join(["expert"] * (MAX_ROBOTS + 1)), None, f"more than the supported team size {MAX_ROBOTS}"),
        ("", None, "no robots"),
        ("expert,,learner", None, "empty role"),
    ],
)
def test_bad_team_one_clear_error(text: str, lanes: int | None, needle: str) -> None:
    with pytest.raises(TeamError) as e:
        parse_team(text, lanes=lanes)
    msg = str(e.value)
    assert needle in msg and "\n" not in msg
    assert isinstance(e.value, UsageError) and e.value.exit_code == 2


def test_team_of_rejects_unknown_role_before_lanes() -> None:
    with pytest.raises(TeamError, match="unknown role 'boss'"):
        team_of(["boss"] * 9)


def test_w3_mdp_is_todays_model() -> None:
    a = M.debris_mdp()
    b = M.debris_mdp(lanes=3)
    assert (a.T != b.T).nnz == 0 and np.array_equal(a.phi, b.phi) and np.array_equal(a.p0, b.p0)
    assert task.n_states(3) == task.N_STATES and task.n_robot_parts(3) == task.N_ROBOT_PART


def test_w_lane_mdp_extends_todays_and_keeps_lanes() -> None:
    w = 5
    big = M.debris_mdp(lanes=w, lane=5)
    small = M.debris_mdp()
    S3, S, A = task.N_STATES, task.n_states(w), task.N_ACTIONS
    assert big.n_states == S == w * 72
    T = big.T.tocsr()
    # today's states keep their indices and dynamics; no action moves a robot to another lane
    assert (T[: S3 * A, :S3] != small.T).nnz == 0 and T[: S3 * A, S3:].nnz == 0
    lane = big.states[:, 0]
    rows, cols = T.nonzero()
    assert np.array_equal(lane[rows // A], lane[cols])
    # every lane's model is the same model: lane 5's block equals lane 1's
    blk = 72
    l1 = T[: blk * A, :blk]
    l5 = T[4 * blk * A : 5 * blk * A, 4 * blk : 5 * blk]
    assert (l1 != l5).nnz == 0
    assert big.p0[task.state_index(task.start_state(5), lanes=w)] == 1.0
    with pytest.raises(ValueError, match=r"x=6 is out of range 1\.\.5"):
        task.state_index((6, 1, 0, 0, 0), lanes=w)
    with pytest.raises(ValueError, match=r"x=4 is out of range 1\.\.3"):
        task.state_index((4, 1, 0, 0, 0))
