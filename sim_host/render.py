"""``python -m sim_host.render --out docs/world_top.png``: a top view of the world.

PyBullet's TinyRenderer (DIRECT mode, no display needed) looks straight down
from 30 m with a narrow field of view (near-orthographic: objects 0.4 m tall
look 1.3 % bigger than on the floor); matplotlib draws the image in world
metres with the lane and row grid, the stations and the robots labelled.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
import pybullet as p

from protocols.task import ROWS

from . import layout as L
from .world import RobotSpec, SimWorld, Start

EYE_Z = 30.0


def top_image(world: SimWorld, extent: tuple[float, float, float, float], px_per_m: float = 160.0) -> np.ndarray:
    """RGB image (H, W, 3) of the world seen from above over ``extent`` = (xmin, xmax, ymin, ymax)."""
    x0, x1, y0, y1 = extent
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    half_x, half_y = (x1 - x0) / 2, (y1 - y0) / 2
    width, height = round((x1 - x0) * px_per_m), round((y1 - y0) * px_per_m)
    view = p.computeViewMatrix([cx, cy, EYE_Z], [cx, cy, 0.0], [0.0, 1.0, 0.0], physicsClientId=world.cid)
    fov = math.degrees(2 * math.atan(half_y / EYE_Z))
    proj = p.computeProjectionMatrixFOV(fov, half_x / half_y, EYE_Z - 2.0, EYE_Z + 1.0, physicsClientId=world.cid)
    _, _, rgba, _, _ = p.getCameraImage(
        width,
        height,
        view,
        proj,
        renderer=p.ER_TINY_RENDERER,
        lightDirection=[0.4, -0.3, 1.0],
        shadow=0,
        physicsClientId=world.cid,
    )
    img = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)
    return img[:, :, :3]


def render(out: Path, *, seed: int = 0, at_stations: bool = True) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lay = L.DEFAULT_LAYOUT
    grid = lay.grid
    with SimWorld([RobotSpec("expert", 3), RobotSpec("learner", 2)]) as world:
        world.reset(seed, starts=[Start("expert", 3, 6), Start("learner", 2, 6)])
        if at_stations:  # the learner shown at the pickup table, the expert at its start
            world.teleport("learner", lay.station_pose(2, lay.params.pickup_row), L.REST_POSE, 1.0)
        x0, x1, y0, y1 = lay.bounds
        extent = (x0 - 0.15, x1 + 0.15, y0 - 0.15, y1 + 0.15)
        img = top_image(world, extent)
        robots = {n: (r.x, r.y, r.yaw) for n, r in world.robots.items()}
    fig, ax = plt.subplots(figsize=(6.8, 10.0), dpi=110)
    ax.imshow(img, extent=extent, origin="upper", interpolation="bilinear")
    for i, x in enumerate(grid.lane_x):
        ax.axvline(x, color="#3060c0", lw=0.8, ls="--", alpha=0.7)
        ax.text(x, extent[3] + 0.05, f"lane {i + 1}\nX={x:g}", ha="center", va="bottom", fontsize=8)
    for row in range(1, ROWS + 1):
        y = grid.row_y0 + (row - 1) * grid.row_spacing
        ax.axhline(y, color="#3060c0", lw=0.6, ls=":", alpha=0.7)
        ax.text(extent[1] + 0.05, y, f"row {row}\nY={y:.1f}", ha="left", va="center", fontsize=8)
    tx, ty = lay.table_xy
    ax.annotate(
        "table (row 5)",
        (tx, ty + L.TABLE_HALF[1]),
        (tx, ty + 0.45),
        ha="center",
        fontsize=8,
        arrowprops={"arrowstyle": "-", "lw": 0.6},
    )
    for colour in ("green", "red"):
        bx, by = lay.bin_xy(colour)
        ax.annotate(
            f"{colour} bin (row {grid.row_of(by)})",
            (bx, by + L.BIN_HALF[1]),
            (bx, by + 0.4),
            ha="center",
            fontsize=8,
            arrowprops={"arrowstyle": "-", "lw": 0.6},
        )
    for name, (x, y, yaw) in robots.items():
        ax.annotate(
            name,
            (x, y),
            (x + 0.25 * math.cos(yaw + 2.2), y + 0.3 * math.sin(yaw + 2.2) - 0.05),
            fontsize=9,
            fontweight="bold",
            ha="center",
        )
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel("X (m)")
    ax.set_ylabel("Y (m)")
    ax.set_title("apprentice world, top view (TinyRenderer)", fontsize=10, pad=28)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_host.render", description=__doc__.splitlines()[0])
    ap.add_argument(
        "--out",
        type=Path,
        default=Path("runs/world_top.png"),
        help="PNG to write (default runs/world_top.png, untracked; the README's figure is --out docs/world_top.png)",
    )
    ap.add_argument("--seed", type=int, default=0, help="debris placement (default 0)")
    ap.add_argument("--at-start", action="store_true", help="both robots at their start cells")
    args = ap.parse_args(argv)
    try:
        path = render(args.out, seed=args.seed, at_stations=not args.at_start)
    except OSError as e:
        print(f"{ap.prog}: error: cannot write {args.out} ({e.strerror})", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
