"""A team's world: W lanes, an island between adjacent robots, N robots in one lockstep.

The unit tests build team layouts and worlds in PyBullet; the integration test runs sim_host with
``--team expert,expert,expert`` and one controller process per robot over real Zenoh: three
experts, each unaware of the others, sort the debris dealt round the two tables, the middle one
picking from both.
"""

from __future__ import annotations

import subprocess
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import pytest

from protocols import task
from protocols.node import Node
from protocols.session import Settings
from protocols.team import parse_team
from services.run import procs
from sim_host import layout as L
from sim_host.world import RobotSpec, SimWorld, Start, WorldError
from tests.conftest import child_env, wait_for
from tests.teamutil import TeamWatch, log_tails, reset_team, start_clock


def test_team_grid_puts_an_island_between_adjacent_robots() -> None:
    assert task.team_grid(3, (3, 2)) == task.DEFAULT_GRID  # today's world
    assert task.team_grid(3, (3,)) == task.DEFAULT_GRID  # the expert alone: the island beside it
    g = task.team_grid(4, (4, 3, 2, 1))
    assert g.lane_x == (0.0, 0.9, 1.8, 2.7) and g.island_x == (2.25, 1.35, 0.45)
    assert [g.islands_of(lane) for lane in (1, 2, 3, 4)] == [(0.45,), (1.35, 0.45), (2.25, 1.35), (2.25,)]
    assert g.walls_x == (-0.5, 3.2)
    # every robot of every supported team reaches an island, and adjacent robots share one
    teams = ("expert", "expert,expert", "expert,learner,learner", "learner,expert,learner")
    for text in (*teams, "expert,learner,learner,learner", "expert,learner,expert"):
        team = parse_team(text)
        g = task.team_grid(team.lanes, [r.lane for r in team.robots])
        for r in team.robots:
            assert g.islands_of(r.lane), (text, r)
        for i, k in team.pairs():
            assert set(g.islands_of(team.robots[i].lane)) & set(g.islands_of(team.robots[k].lane)), (text, i, k)
    with pytest.raises(ValueError, match="lane 5"):
        task.team_grid(4, (5,))


def test_a_team_world_deals_the_debris_round_the_reached_tables() -> None:
    lay = L.team_layout(4, (4, 3, 2, 1))
    names = [b.name for b in lay.obstacles()]
    assert names[:3] == ["table", "green_bin", "red_bin"] and "table_3" in names and "red_bin_3" in names
    specs = [RobotSpec("expert", 4), RobotSpec("learner1", 3), RobotSpec("learner2", 2), RobotSpec("learner3", 1)]
    with SimWorld(specs, layout=lay) as w:
        w.reset(1, 12)
        by_table = Counter((min(lay.grid.island_x, key=lambda x: abs(x - d.x)), d.colour) for d in w.debris_infos())
        assert by_table == {(x, c): 2 for x in lay.grid.island_x for c in ("red", "green")}
        assert len(w._pairs) == 6  # every pair of active robots is checked for contacts
        # the expert alone (the others parked): every debris on the table it reaches
        w.reset(1, 12, starts=[Start("expert", 4, 6)])
        assert {min(lay.grid.island_x, key=lambda x: abs(x - d.x)) for d in w.debris_infos()} == {2.25}
        assert w.active_islands() == [0] and not w._pairs
    with pytest.raises(WorldError, match=r"lanes 1\.\.3"):
        SimWorld(specs[:1])
    with SimWorld([RobotSpec("expert", 3)]) as w, pytest.raises(WorldError, match=r"the tables hold 0\.\.12"):
        w.reset(0, 13)


@pytest.mark.integration
@pytest.mark.expensive  # ~35 s; tests/test_team_run.py keeps a three-robot lockstep in make test
def test_three_experts_sort_in_one_lockstep(
    hub: Settings, spawn: Callable[..., subprocess.Popen[bytes]], tmp_path: Path
) -> None:
    team = parse_team("expert,expert,expert")
    names = team.names
    node = Node("test_watch", hub)
    k = node.keys
    watch = TeamWatch(node, names)
    env = child_env(hub)
    n_debris = 4
    try:
        # no fault consequences: experts unaware of each other touch at a shared table, and a hard
        # lock would end the episode; this test is about N robots in one lockstep
        argv = procs.python_module("sim_host", "--team", team.text(), "--n-debris", str(n_debris), "--no-faults")
        spawn(argv, env=env, log="sim.log")
        for n in names:
            argv = procs.python_module("robots.controller", "--robot", n, "--role", "expert", "--seed", "1")
            spawn(argv, env=env, log=f"{n}.log")

        def logs() -> str:
            return log_tails(tmp_path, ("sim.log", *(f"{n}.log" for n in names)), 1200)

        assert wait_for(lambda: len(node.alive(k.alive_controller_all, timeout=0.5)) == 3, 90), logs()
        episode = reset_team(node, team, n_debris)
        start_clock(node)
        assert wait_for(lambda: watch.all_idle(episode), 180), logs()
        mine = watch.events_of(episode)
        sorted_ = [e for e in mine if e.kind == "sorted"]
        assert len(sorted_) == n_debris and all(e.correct for e in sorted_), mine
        assert not [e for e in mine if e.kind == "controller_timeout"]
        # every robot took part: each one's skills ran in this episode
        assert watch.all_took_part(episode)
    finally:
        node.close()
