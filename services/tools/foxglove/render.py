"""A :class:`~services.tools.foxglove.scene.Scene` drawn from above with matplotlib (a PNG).

What Foxglove's 3-D panel shows in top-down mode, for places where Foxglove cannot run (the
picture in docs/foxglove.md, a report): the same shapes, the same colours, the text beside them.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib import patches
from matplotlib.transforms import Affine2D

from protocols import task

from .scene import Scene


def render_png(scene: Scene, path: Path, *, title: str = "") -> None:
    fig, ax = plt.subplots(figsize=(6.4, 9.0), dpi=110)
    try:
        ax.set_aspect("equal")
        (x0, x1), (y0, y1) = task.WALL_X, task.WALL_Y
        xs = [x0, x1, *(p.x for p in scene.poses)]  # a parked robot waits outside the walls
        ys = [y0, y1, *(p.y for p in scene.poses)]
        ax.set_xlim(min(xs) - 0.4, max(xs) + 0.4)
        ax.set_ylim(min(ys) - 0.4, max(ys) + 0.9)
        # draw from the ground up: boxes and discs by height, text last
        layers = []
        for ent in scene.entities:
            for s in ent.shapes:
                top = s.z + s.sz / 2 if s.kind in ("cube", "cylinder") else s.z
                # from above, a ball in a bin or the gripper over a bin is seen: spheres over boxes
                layers.append((10.0 if s.kind == "text" else 5.0 + top if s.kind == "sphere" else top, s))
        for _, s in sorted(layers, key=lambda e: e[0]):
            rgba = s.rgba
            if s.kind == "cube":
                rect = patches.Rectangle((s.x - s.sx / 2, s.y - s.sy / 2), s.sx, s.sy, color=rgba, ec="k", lw=0.6)
                rect.set_transform(Affine2D().rotate_around(s.x, s.y, s.yaw) + ax.transData)
                ax.add_patch(rect)
            elif s.kind in ("cylinder", "sphere"):
                ax.add_patch(patches.Ellipse((s.x, s.y), s.sx, s.sy, color=rgba, ec="k", lw=0.4))
            elif s.kind == "line":
                pts = s.points
                segs = [pts[i : i + 2] for i in range(0, len(pts) - 1, 2)] if s.pairs else [pts]
                for seg in segs:
                    ax.plot([p[0] for p in seg], [p[1] for p in seg], color=rgba, lw=max(0.5, s.sx * 60))
            elif s.kind == "arrow":
                dx, dy = s.sx * math.cos(s.yaw), s.sx * math.sin(s.yaw)
                ax.arrow(s.x, s.y, dx, dy, width=0.015, head_width=0.06, length_includes_head=True, color=rgba)
            elif s.kind == "text":
                ax.text(s.x, s.y, s.text, fontsize=6.5, ha="center", va="bottom", color=rgba)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(title or f"top view, episode {scene.episode}, tick {scene.tick}", fontsize=9)
        fig.tight_layout()
        fig.savefig(path)
    finally:
        plt.close(fig)
