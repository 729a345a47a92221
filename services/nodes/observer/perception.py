"""What one camera frame shows of the watched robot, from its pixels alone (pure; numpy only).

The camera's frame carries its calibration (``K``, the optical centre and the world-from-optical
rotation); every pixel is back-projected onto a horizontal plane of known height, so distances
are measured in world metres whatever the resolution. Cues, each a colour the robot is drawn in
(no ground truth: the simulator's state is never read here):

* **base pose** - the pixels of the target's base colour (the expert is painted blue, the
  learner orange; ``sim_host/layout.py`` ``ROBOT_RGBA``), back-projected onto its top plate
  (``arm_mount`` height): their centroid is (x, y); the heading is the direction from it to the
  dark gripper pixels when the arm is out (else unknown: NaN);
* **arm** - the reach: the distance from the base centre to the farthest dark (gripper) pixel
  within ``search`` m. A closed arm folds over the base (reach about 0.15 m); an extended one
  reaches out about 0.4 m;
* **hand** - red or green ball pixels within ``hand_radius`` of the gripper, outside the table's
  footprint. A ball deep in an extended gripper is hidden by the fingers: the hand is then
  ``unseen`` and the belief (:mod:`.belief`) keeps what it knew;
* **table** - red or green ball pixels on the table's footprint (from ``sim/info``'s obstacles),
  away from the target's gripper (which hides what it hovers over; those pixels are ``unseen``).

A frame in which too few base pixels are seen (occluded, out of view) says so:
``Percept.visible`` is False, and every other cue is unseen.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

import numpy as np

from protocols import messages as m
from protocols.errors import UsageError

EXPERT_RGB = (0.15, 0.3, 0.75)
LEARNER_RGB = (0.9, 0.55, 0.1)
ROBOT_COLOURS = {"expert": EXPERT_RGB, "learner": LEARNER_RGB}
TABLE = (1.25, 1.45, 3.0, 3.4)
"""The default world's table footprint (xmin, xmax, ymin, ymax)."""
BINS = ((1.23, 1.47, -0.16, 0.16), (1.23, 1.47, 1.44, 1.76))
"""The default world's bins' footprints (red at row 1, green at row 3)."""
BALL_RGB = {"red": (0.85, 0.12, 0.1), "green": (0.1, 0.65, 0.15)}


class FrameError(UsageError, ValueError):
    """A frame that cannot be decoded (wrong size, bad data): bad input, under the one error root."""


def decode_image(f: m.CameraFrame) -> np.ndarray | None:
    """The (H, W, 3) uint8 picture of a frame; None for a dropped frame (no data)."""
    if not f.data:
        return None
    if len(f.K) != 9 or len(f.position) != 3 or len(f.orientation) != 4:
        raise FrameError("a frame's calibration needs K of 9, position of 3 and orientation of 4 numbers")
    if f.encoding == "rgb8":
        if len(f.data) != f.width * f.height * 3:
            raise FrameError(f"rgb8 frame of {len(f.data)} bytes, expected {f.width}x{f.height}x3")
        return np.frombuffer(f.data, dtype=np.uint8).reshape(f.height, f.width, 3)
    from PIL import Image

    try:
        img = np.asarray(Image.open(io.BytesIO(f.data)).convert("RGB"))
    except Exception as e:
        raise FrameError(f"{f.encoding} frame does not decode: {e}") from None
    if img.shape[:2] != (f.height, f.width):
        raise FrameError(f"frame is {img.shape[1]}x{img.shape[0]}, its header says {f.width}x{f.height}")
    return img


def rotation(q: tuple[float, ...]) -> np.ndarray:
    x, y, z, w = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def back_project(f: m.CameraFrame, us: np.ndarray, vs: np.ndarray, z: float) -> tuple[np.ndarray, np.ndarray]:
    """World (x, y) where the rays through pixel centres (us + 0.5, vs + 0.5) meet the plane at height ``z``."""
    k = np.asarray(f.K, dtype=float).reshape(3, 3)
    rays = np.linalg.inv(k) @ np.stack([us + 0.5, vs + 0.5, np.ones_like(us, dtype=float)])
    world = rotation(f.orientation) @ rays
    cx, cy, cz = f.position
    t = (z - cz) / np.where(np.abs(world[2]) < 1e-9, -1e-9, world[2])
    return cx + t * world[0], cy + t * world[1]


def colour_mask(img: np.ndarray, rgb: tuple[float, float, float], *, tol: float = 0.07) -> np.ndarray:
    """Pixels whose chromaticity (r, g, b over their sum) is within ``tol`` of ``rgb``'s, and not dark."""
    f = img.astype(np.float32)
    s = f.sum(axis=2)
    chroma = f / np.maximum(s, 1.0)[:, :, None]
    want = np.asarray(rgb, dtype=np.float32)
    want = want / want.sum()
    d = np.abs(chroma - want).max(axis=2)
    out: np.ndarray = (d < tol) & (s > 60.0)
    return out


def dark_mask(img: np.ndarray, *, level: float = 70.0, grey: float = 30.0) -> np.ndarray:
    """Dark grey or black pixels (the gripper): dim and without colour (a shaded base is dim but blue)."""
    f = img.astype(np.float32)
    out: np.ndarray = (f.mean(axis=2) < level) & (f.max(axis=2) - f.min(axis=2) < grey)
    return out


@dataclass(frozen=True, slots=True)
class Scene:
    """What perception knows of the static world (from ``sim/info``) and of the target's look."""

    target_rgb: tuple[float, float, float] = EXPERT_RGB
    plate_z: float = 0.41
    """Height of the base's top plate (``RobotInfo.arm_mount`` z)."""
    table: tuple[float, float, float, float] = TABLE
    """The table's footprint xmin, xmax, ymin, ymax."""
    table_z: float = 0.34
    bins: tuple[tuple[float, float, float, float], ...] = BINS
    """The bins' footprints (a bin is the colour of its balls: a ball over it cannot be told apart)."""
    bin_z: float = 0.22
    gripper_z: float = 0.4
    min_base_px_m2: float = 0.03
    """Fewer base pixels than this area (m², about a third of the top plate) and the robot is not visible."""
    search: float = 0.5
    extended_reach: float = 0.3
    hand_radius: float = 0.09
    base_radius: float = 0.177
    min_ball_px: int = 1
    """Ball pixels by the gripper that make a colour claim (at 240 x 180 a carried ball often shows one:
    asking for 2 dropped the default camera from 95 % to 36 % of the actions)."""

    @staticmethod
    def of(info: m.WorldInfo, target: str) -> Scene:
        rgb = ROBOT_COLOURS.get(target, EXPERT_RGB)
        plate = next((r.arm_mount[2] for r in info.robots if r.name == target and len(r.arm_mount) == 3), 0.41)
        table = next(
            ((b.x - b.hx, b.x + b.hx, b.y - b.hy, b.y + b.hy) for b in info.obstacles if b.name == "table"), TABLE
        )
        bins = tuple(
            (b.x - b.hx, b.x + b.hx, b.y - b.hy, b.y + b.hy) for b in info.obstacles if b.name.endswith("_bin")
        )
        return Scene(
            target_rgb=rgb, plate_z=plate, table=table, table_z=info.table_z, bins=bins or BINS, bin_z=info.bin_rim_z
        )


def base_centre(xs: np.ndarray, ys: np.ndarray, eye: tuple[float, ...], radius: float) -> tuple[float, float]:
    """The centre of a round base of ``radius`` from its pixels back-projected onto its top plate.

    The camera also sees the side of the base that faces it, and a side pixel back-projected at
    the plate's height lands between the base and the camera's foot: the plain centroid is pulled
    toward the camera (8 cm in a corner of the arena). The plate's far edge is not: the centre is
    ``radius`` in from the farthest pixel along the line from the camera's foot, and midway
    between the extremes across it."""
    cx, cy = float(xs.mean()), float(ys.mean())
    ux, uy = cx - eye[0], cy - eye[1]
    n = math.hypot(ux, uy)
    if n < 0.05:  # right below the camera: no side is seen
        return cx, cy
    ux, uy = ux / n, uy / n
    radial = (xs - eye[0]) * ux + (ys - eye[1]) * uy
    across = (xs - eye[0]) * -uy + (ys - eye[1]) * ux
    r = float(radial.max()) - radius
    a = (float(across.max()) + float(across.min())) / 2
    return eye[0] + r * ux - a * uy, eye[1] + r * uy + a * ux


@dataclass(frozen=True, slots=True)
class Percept:
    """One frame's estimate of the target (NaN / None / -1: not seen)."""

    visible: bool
    x: float = math.nan
    y: float = math.nan
    yaw: float = math.nan
    reach: float = math.nan
    """Base centre to the farthest gripper pixel, m (NaN: no gripper pixel seen)."""
    hand: str | None = None
    """'red', 'green', 'none' or None (unseen)."""
    table_balls: int = -1
    """Ball pixels' worth of debris seen on the table (-1: unseen); 0 is an empty table."""
    base_area: float = 0.0


@dataclass(frozen=True)
class _Geometry:
    """Per-pixel world coordinates of one calibration on the scene's planes (computed once)."""

    plate: tuple[np.ndarray, np.ndarray]
    gripper: tuple[np.ndarray, np.ndarray]
    table: tuple[np.ndarray, np.ndarray]
    on_table: np.ndarray
    on_bin: np.ndarray
    pix_area: float


_GEOMETRY: dict[tuple[object, ...], _Geometry] = {}


def _geometry(f: m.CameraFrame, scene: Scene) -> _Geometry:
    key = (f.width, f.height, f.K, f.position, f.orientation, scene)
    g = _GEOMETRY.get(key)
    if g is not None:
        return g
    vs, us = np.mgrid[0 : f.height, 0 : f.width]
    us_f, vs_f = us.ravel().astype(float), vs.ravel().astype(float)
    tbx, tby = back_project(f, us_f, vs_f, scene.table_z + 0.02)
    tx0, tx1, ty0, ty1 = scene.table
    bbx, bby = back_project(f, us_f, vs_f, scene.bin_z)
    on_bin = np.zeros(us_f.shape, dtype=bool)
    for x0, x1, y0, y1 in scene.bins:
        on_bin |= (bbx >= x0) & (bbx <= x1) & (bby >= y0) & (bby <= y1)
    k = np.asarray(f.K).reshape(3, 3)
    depth = abs(f.position[2] - scene.plate_z)  # the area one pixel covers on the plate: (depth / f)²
    g = _Geometry(
        plate=back_project(f, us_f, vs_f, scene.plate_z),
        gripper=back_project(f, us_f, vs_f, scene.gripper_z),
        table=(tbx, tby),
        on_table=(tbx >= tx0) & (tbx <= tx1) & (tby >= ty0) & (tby <= ty1),
        on_bin=on_bin,
        pix_area=(depth / k[0, 0]) * (depth / k[1, 1]),
    )
    if len(_GEOMETRY) > 64:  # a jittering camera's calibration stays nominal; many cameras are few
        _GEOMETRY.clear()
    _GEOMETRY[key] = g
    return g


def perceive(img: np.ndarray, f: m.CameraFrame, scene: Scene) -> Percept:
    """The target as this picture shows it (module docstring)."""
    geo = _geometry(f, scene)
    px, py = geo.plate
    gx, gy = geo.gripper
    tbx, tby = geo.table
    flat = img.reshape(-1, 3)
    r, g, b = (flat[:, i].astype(np.float32) for i in range(3))  # per channel: numpy reduces a short axis slowly
    total = r + g + b
    inv = 1.0 / np.maximum(total, 1.0)
    chroma = (r * inv, g * inv, b * inv)
    base = np.flatnonzero(_chroma_near(chroma, total, scene.target_rgb, 0.07))
    area = float(base.size) * geo.pix_area
    if area < scene.min_base_px_m2:
        return Percept(visible=False, base_area=area)
    bx, by = base_centre(px[base], py[base], f.position, scene.base_radius)
    grey = (total < 210.0) & (np.maximum(np.maximum(r, g), b) - np.minimum(np.minimum(r, g), b) < 30.0)
    dark = np.flatnonzero(grey)
    dist = np.hypot(gx[dark] - bx, gy[dark] - by)
    dark, dist = dark[dist < scene.search], dist[dist < scene.search]
    reach, yaw, tip = math.nan, math.nan, None
    if dark.size:
        i = int(np.argmax(dist))
        reach = float(dist[i])
        tip = (float(gx[dark[i]]), float(gy[dark[i]]))
        yaw = math.atan2(tip[1] - by, tip[0] - bx) if reach > scene.extended_reach else math.nan
    balls = {c: np.flatnonzero(_chroma_near(chroma, total, rgb, 0.12)) for c, rgb in BALL_RGB.items()}
    hand: str | None = None
    hidden: set[int] = set()
    if tip is not None:
        counts = {}
        for c, idx in balls.items():
            near = idx[np.hypot(gx[idx] - tip[0], gy[idx] - tip[1]) < scene.hand_radius]
            counts[c] = int((~geo.on_table[near] & ~geo.on_bin[near]).sum())
        if reach > scene.extended_reach:  # an extended gripper hides what it hovers over
            cand = np.flatnonzero(geo.on_table)
            hidden = set(cand[np.hypot(tbx[cand] - tip[0], tby[cand] - tip[1]) < scene.hand_radius + 0.03].tolist())
        best = max(counts, key=lambda c: counts[c])
        if counts[best] >= scene.min_ball_px:
            hand = best
        elif reach <= scene.extended_reach:
            around = np.hypot(gx - tip[0], gy - tip[1]) < scene.hand_radius
            if not (around & (geo.on_table | geo.on_bin)).any():
                hand = "none"  # a folded gripper away from table and bins, and no ball in it: weak evidence
    table_px = sum(int(sum(1 for i in idx[geo.on_table[idx]].tolist() if i not in hidden)) for idx in balls.values())
    occluded_table = bool(hidden)
    table_balls = table_px if (table_px > 0 or not occluded_table) else -1
    return Percept(visible=True, x=bx, y=by, yaw=yaw, reach=reach, hand=hand, table_balls=table_balls, base_area=area)


def _chroma_near(
    chroma: tuple[np.ndarray, np.ndarray, np.ndarray], total: np.ndarray, rgb: tuple[float, float, float], tol: float
) -> np.ndarray:
    """Pixels whose chromaticity is within ``tol`` of ``rgb``'s in every channel, and not dark."""
    s = sum(rgb)
    out: np.ndarray = total > 60.0
    for ch, want in zip(chroma, rgb, strict=True):
        out &= np.abs(ch - want / s) < tol
    return out
