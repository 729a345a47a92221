"""Base planning (real OMPL) and path following (a tiny kinematic unicycle), no simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocols.messages import Box
from robots.base_planner import MapPlanner, PlannerConfig, plan_base, quiet_ompl, seed_ompl
from robots.geometry import static_map
from robots.pursuit import Aligner, Localiser, NoiseConfig, PurePursuit

RADIUS = 0.177
INFLATION = RADIUS + 0.02
BOUNDS = (-0.5, 2.3, -0.5, 4.5)
BOXES = (
    Box(name="table", x=1.35, y=3.2, z=0.17, hx=0.10, hy=0.20, hz=0.17),
    Box(name="green_bin", x=1.35, y=1.6, z=0.11, hx=0.12, hy=0.16, hz=0.11),
    Box(name="red_bin", x=1.35, y=0.0, z=0.11, hx=0.12, hy=0.16, hz=0.11),
    Box(name="divider", x=0.45, y=2.0, z=0.2, hx=0.05, hy=1.2, hz=0.2, yaw=0.3),
    Box(name="floor_mat", x=1.0, y=1.0, z=0.0, hx=2.0, hy=2.0, hz=0.005),
    Box(name="shelf_overhead", x=1.8, y=2.4, z=1.5, hx=0.3, hy=0.3, hz=0.05),
)


@pytest.fixture(autouse=True, scope="module")
def _ompl() -> None:
    quiet_ompl()
    seed_ompl(11)


def clear_of_boxes(x: float, y: float, r: float) -> bool:
    """Independent check: the disc of radius r at (x, y) misses every box that
    stands on the floor below 0.45 m, and stays inside BOUNDS."""
    if not (BOUNDS[0] + r < x < BOUNDS[1] - r and BOUNDS[2] + r < y < BOUNDS[3] - r):
        return False
    for b in BOXES:
        if b.z + b.hz <= 0.01 or b.z - b.hz >= 0.45:
            continue
        rot = np.array([[math.cos(b.yaw), math.sin(b.yaw)], [-math.sin(b.yaw), math.cos(b.yaw)]])
        local = rot @ np.array([x - b.x, y - b.y])
        nearest = np.clip(local, [-b.hx, -b.hy], [b.hx, b.hy])
        if np.linalg.norm(local - nearest) <= r:
            return False
    return True


def test_checker_agrees_with_an_independent_disc_test(rng: np.random.Generator) -> None:
    """The fast validity checker against clear_of_boxes, on points near every edge and corner."""
    smap = static_map(BOXES, BOUNDS)
    for r in (0.0, 0.05, INFLATION):
        check = smap.checker(r)
        pts = rng.uniform([BOUNDS[0] - 0.1, BOUNDS[2] - 0.1], [BOUNDS[1] + 0.1, BOUNDS[3] + 0.1], size=(20000, 2))
        got = np.array([check(float(x), float(y)) for x, y in pts])
        want = np.array([clear_of_boxes(float(x), float(y), r) for x, y in pts])
        assert got.any() and not got.all()  # both sides of the test are exercised
        assert (got == want).all(), pts[got != want][:5]


def test_paths_clear_every_inflated_obstacle(rng: np.random.Generator) -> None:
    smap = static_map(BOXES, BOUNDS)
    assert {f.name for f in smap.obstacles} == {"table", "green_bin", "red_bin", "divider"}
    check = smap.checker(INFLATION)
    cfg = PlannerConfig(time_budget=0.2, step=0.05)
    planned = 0
    while planned < 12:
        s = (rng.uniform(*BOUNDS[:2]), rng.uniform(*BOUNDS[2:]), rng.uniform(-math.pi, math.pi))
        g = (rng.uniform(*BOUNDS[:2]), rng.uniform(*BOUNDS[2:]), rng.uniform(-math.pi, math.pi))
        if not (check(s[0], s[1]) and check(g[0], g[1])) or math.hypot(g[0] - s[0], g[1] - s[1]) < 1.5:
            continue
        res = plan_base(s, g, check, BOUNDS, cfg)
        assert res.ok, res.detail
        planned += 1
        p = res.path
        assert np.allclose(p[0, :2], s[:2]) and np.allclose(p[-1, :2], g[:2])
        steps = np.hypot(*np.diff(p[:, :2], axis=0).T)
        assert steps.max() <= cfg.step + 1e-6
        for x, y, _ in p:
            assert clear_of_boxes(x, y, INFLATION), (x, y)
    # lane 3 to the pickup station at row 5 - a path the expert uses every cycle
    res = plan_base((1.8, 0.0, math.pi / 2), (1.8, 3.2, math.pi), check, BOUNDS, cfg)
    assert res.ok and all(clear_of_boxes(x, y, INFLATION) for x, y, _ in res.path)


def test_unreachable_goal_is_a_clear_fast_failure() -> None:
    # a goal that is free itself but walled in on all four sides
    ring = (
        Box(name="n", x=1.0, y=3.5, z=0.2, hx=0.6, hy=0.05, hz=0.2),
        Box(name="s", x=1.0, y=2.1, z=0.2, hx=0.6, hy=0.05, hz=0.2),
        Box(name="w", x=0.4, y=2.8, z=0.2, hx=0.05, hy=0.75, hz=0.2),
        Box(name="e", x=1.6, y=2.8, z=0.2, hx=0.05, hy=0.75, hz=0.2),
    )
    smap = static_map(ring, BOUNDS)
    check = smap.checker(INFLATION)
    assert check(1.0, 2.8) and check(0.0, 0.0)
    budget = 0.1
    res = plan_base((0.0, 0.0, 0.0), (1.0, 2.8, 0.0), check, BOUNDS, PlannerConfig(time_budget=budget))
    assert not res.ok and len(res.path) == 0
    assert res.status in ("Timeout", "Approximate solution"), res.status
    assert "no path" in res.detail
    assert res.plan_s < 10 * budget + 1.0  # the budget holds: it does not hang
    # a goal inside an obstacle is refused before any planning
    res = plan_base((0.0, 0.0, 0.0), (1.35, 3.2, 0.0), static_map(BOXES, BOUNDS).checker(INFLATION), BOUNDS)
    assert (res.ok, res.status) == (False, "invalid_goal") and "collision" in res.detail
    res = plan_base((0.0, 0.0, 0.0), (5.0, 0.0, 0.0), check, BOUNDS)
    assert (res.ok, res.status) == (False, "invalid_goal") and "off the map" in res.detail


def test_map_planner_reuses_plans_and_relaxes_a_pinned_start() -> None:
    smap = static_map(BOXES, BOUNDS)
    mp = MapPlanner(smap.checker(INFLATION), smap.checker(RADIUS * 0.8), BOUNDS)
    goal = (1.8, 3.2, math.pi)
    a = mp((1.8, 1.6, math.pi / 2), goal)
    b = mp((1.82, 1.61, math.pi / 2), goal)
    assert a.ok and b.ok and b.status == "cached" and mp.stats["cache_hits"] == 1
    assert np.allclose(b.path[0, :2], (1.82, 1.61))
    # a base pushed to 0.17 m from the table: refused at full inflation, planned tight
    pinned = (1.35 + 0.10 + 0.17, 3.2, math.pi)
    assert not smap.checker(INFLATION)(*pinned[:2])
    c = mp(pinned, (1.8, 4.0, math.pi / 2))
    assert c.ok and mp.stats["tight"] == 1


def unicycle(path: np.ndarray, start: tuple[float, float, float], dt: float = 0.1, max_steps: int = 600):
    """Follow ``path`` from ``start`` with pure pursuit; returns the poses and the cross-track errors."""
    pp = PurePursuit(path)
    x, y, yaw = start
    poses, xtes = [], []
    for _ in range(max_steps):
        st = pp.step(x, y, yaw)
        xtes.append(st.cross_track)
        if st.done:
            return np.array(poses), np.array(xtes), True
        mid = yaw + 0.5 * st.w * dt
        x, y, yaw = x + st.v * dt * math.cos(mid), y + st.v * dt * math.sin(mid), yaw + st.w * dt
        poses.append((x, y, yaw))
    return np.array(poses), np.array(xtes), False


def test_pursuit_converges_on_a_straight_path() -> None:
    ys = np.linspace(0.0, 2.4, 49)
    path = np.stack([np.full_like(ys, 1.8), ys], axis=1)
    # start 6 cm off the line and 25 degrees off its heading
    poses, xtes, done = unicycle(path, (1.86, 0.0, math.pi / 2 + math.radians(25)))
    assert done
    assert math.hypot(poses[-1, 0] - 1.8, poses[-1, 1] - 2.4) < 0.03
    assert xtes[len(xtes) // 3 :].max() < 0.02  # settled onto the line


def test_pursuit_converges_on_a_curved_path() -> None:
    # a quarter circle of radius 0.8 m then a straight leg (a turn around a station)
    th = np.linspace(0.0, math.pi / 2, 40)
    arc = np.stack([0.8 * np.cos(th), 0.8 * np.sin(th)], axis=1)
    leg = np.stack([np.linspace(0.0, -1.0, 21), np.full(21, 0.8)], axis=1)[1:]
    path = np.vstack([arc, leg])
    poses, xtes, done = unicycle(path, (0.8, 0.0, math.pi / 2))
    assert done
    assert math.hypot(poses[-1, 0] + 1.0, poses[-1, 1] - 0.8) < 0.03
    assert xtes.max() < 0.06
    # it was a turn, not a shortcut: the robot passed near the arc's midpoint
    mid = np.array([0.8 * math.cos(math.pi / 4), 0.8 * math.sin(math.pi / 4)])
    assert np.min(np.hypot(*(poses[:, :2] - mid).T)) < 0.05


def test_pursuit_turns_in_place_when_the_path_is_behind() -> None:
    path = np.stack([np.full(20, 0.0), np.linspace(0.0, -1.0, 20)], axis=1)
    st = PurePursuit(path).step(0.0, 0.0, math.pi / 2)  # facing away from the path
    assert st.v == 0.0 and abs(st.w) > 0.5


def test_fine_alignment_reaches_the_station_pose() -> None:
    goal = (1.8, 3.2, math.pi)
    al = Aligner(goal)
    x, y, yaw = 1.83, 3.21, math.pi / 2 + 0.3  # 3 cm along, 1 cm aside, 60 degrees off
    for _ in range(300):
        v, w, done = al.step(x, y, yaw)
        if done:
            break
        mid = yaw + 0.05 * w
        x, y, yaw = x + 0.1 * v * math.cos(mid), y + 0.1 * v * math.sin(mid), yaw + 0.1 * w
    assert done
    along, lateral, eyaw = al.errors(x, y, yaw)
    assert abs(along) <= 0.015 and abs(eyaw) <= math.radians(2.0)
    assert abs(lateral) < 0.02  # alignment does not wander sideways


def test_localisation_noise_is_seeded_and_the_filter_reduces_it() -> None:
    noise = NoiseConfig(sigma_xy=0.01, sigma_yaw=math.radians(0.5))
    a = Localiser(noise, np.random.default_rng(5))
    b = Localiser(noise, np.random.default_rng(5))
    assert [a.measure(1.0, 2.0, 0.0) for _ in range(5)] == [b.measure(1.0, 2.0, 0.0) for _ in range(5)]
    loc = Localiser(noise, np.random.default_rng(6))
    raw, est = [], []
    for _ in range(2000):
        m = loc.measure(1.0, 2.0, 0.0)
        raw.append(m[0] - 1.0)
        est.append(loc.update(m, 0.0, 0.0, 0.1)[0] - 1.0)
    assert np.std(raw) == pytest.approx(0.01, rel=0.1)
    assert np.std(est[100:]) < 0.7 * np.std(raw)
    quiet = Localiser(NoiseConfig(0.0, 0.0), np.random.default_rng(0))
    assert quiet.measure(1.0, 2.0, 0.5) == (1.0, 2.0, 0.5)


def test_an_episode_s_noise_does_not_depend_on_the_ticks_before_it() -> None:
    """reset(seed) restarts the stream: how many ticks an earlier episode ran (the tail while a
    phase is stopped depends on timing) must not change the next episode's noise."""
    noise = NoiseConfig()
    short, long_ = Localiser(noise, np.random.default_rng(5)), Localiser(noise, np.random.default_rng(5))
    for loc, ticks in ((short, 3), (long_, 4)):
        for _ in range(ticks):
            loc.measure(1.0, 2.0, 0.0)
        loc.reset(7)
    assert [short.measure(1.0, 2.0, 0.0) for _ in range(5)] == [long_.measure(1.0, 2.0, 0.0) for _ in range(5)]
    other = Localiser(noise, np.random.default_rng(5))
    other.reset(8)  # another world seed, other noise
    fresh = Localiser(noise, np.random.default_rng(5))
    fresh.reset(7)
    assert fresh.measure(1.0, 2.0, 0.0) != other.measure(1.0, 2.0, 0.0)


def test_an_episode_plans_the_same_whatever_was_planned_before() -> None:
    """MapPlanner.new_episode empties the cache and reseeds OMPL: the same plans after it, however
    many were made before (issue 15.2); a free straight segment is planned without OMPL."""
    smap = static_map(BOXES, BOUNDS)
    around = ((0.0, 2.0, 0.0), (0.9, 2.0, 0.0))  # the divider stands between: RRTConnect plans it

    def episode(mp: MapPlanner) -> list[np.ndarray]:
        mp.new_episode(1234)
        res = [mp(s, g) for s, g in (around, around, ((1.8, 0.0, 1.57), (1.8, 0.8, 1.57)))]
        assert [r.status for r in res] == ["Exact solution", "cached", "direct"]
        return [r.path for r in res]

    fresh = MapPlanner(smap.checker(INFLATION), smap.checker(RADIUS * 0.8), BOUNDS)
    first = episode(fresh)
    busy = MapPlanner(smap.checker(INFLATION), smap.checker(RADIUS * 0.8), BOUNDS)
    for k in range(5):
        busy((0.0, 0.0, 0.0), (0.9 + 0.1 * k, 3.8, 0.0))
    assert busy.stats["plans"] == 5
    again = episode(busy)
    assert all(np.array_equal(a, b) for a, b in zip(first, again, strict=True))
    assert busy.stats["cache_hits"] == 1  # the second ask of an episode is cached, the first asks are not
    direct = plan_base((1.8, 0.0, 1.57), (1.8, 0.8, 1.57), smap.checker(INFLATION), BOUNDS)
    assert direct.ok and direct.status == "direct" and np.allclose(direct.path[:, 0], 1.8)
