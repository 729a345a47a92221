"""The camera draws its floor as a fill (sim_host/camera.py ``Renderer._drop_floor``): the same
picture, pixel for pixel, as the floor drawn as geometry, from above and from a low side camera,
with the robots, the balls and a ball in hand; and a floor fill never reaches past the floor."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from protocols import messages as m
from protocols.camera import CameraSpec
from sim_host import camera as C

SIDE = CameraSpec(eye=(-0.45, 3.2, 0.55), target=(1.8, 3.2, 0.35), up=(0.0, 0.0, 1.0), fov=30.0)
HORIZON = CameraSpec(eye=(0.9, -0.4, 0.6), target=(0.9, 4.4, 0.7), up=(0.0, 0.0, 1.0), fov=60.0)
FILLED = (CameraSpec(), CameraSpec(width=160, height=120), CameraSpec(jitter=0.03))
"""Cameras that see nothing but floor around the scene: the floor is a fill. The others keep it."""


def _snapshots() -> list[C.Snapshot]:
    from sim_host import layout as L
    from sim_host.world import RobotSpec, SimWorld, Start

    robots = [RobotSpec("expert", 3), RobotSpec("learner", 2)]
    out = []
    with SimWorld(robots) as w:
        w.reset(3, 6, [Start("expert", 3, 5), Start("learner", 2, 3)])
        for tick, arm in enumerate((L.REST_POSE, (0.0, 0.9, 1.1, 1.1))):
            w.teleport("expert", L.DEFAULT_LAYOUT.station_pose(3, 5), arm, 1.0)
            world = m.World(tick=tick, sim_time=0.2 * tick, debris=w.debris_infos(), episode=1)
            out.append(C.Snapshot(tick, {n: w.robot_state(n, tick, 1) for n in ("expert", "learner")}, world))
    return out


def _render(spec: CameraSpec, snaps: list[C.Snapshot], *, fill: bool, monkeypatch: Any) -> list[np.ndarray]:
    from sim_host.world import RobotSpec

    with monkeypatch.context() as mp:
        if not fill:
            mp.setattr(C.Renderer, "_drop_floor", lambda self: None)
        r = C.Renderer(spec, [RobotSpec("expert", 3), RobotSpec("learner", 2)])
    try:
        assert (r._floor_rgb is not None) == (fill and spec in FILLED)
        return [r.render(s) for s in snaps]
    finally:
        r.close()


@pytest.mark.parametrize("spec", [*FILLED, SIDE, HORIZON])
def test_the_floor_as_a_fill_is_the_same_picture(spec: CameraSpec, monkeypatch: Any) -> None:
    snaps = _snapshots()
    drawn = _render(spec, snaps, fill=False, monkeypatch=monkeypatch)
    filled = _render(spec, snaps, fill=True, monkeypatch=monkeypatch)
    for a, b in zip(drawn, filled, strict=True):
        assert a.shape == b.shape == (spec.height, spec.width, 3)
        assert int((a != b).any(axis=2).sum()) == 0
    # the picture is not trivially equal: the floor, the robots and the balls are in it
    assert len(np.unique(drawn[0].reshape(-1, 3), axis=0)) > 20
