"""Every dimension of the simulated world, in one place (metres, kg, radians).

Pure Python: the URDF generator (:mod:`sim_host.urdfgen`), the world builder
(:mod:`sim_host.world`), the renderer and the ``sim/info`` reply all read
these numbers, so the picture, the physics and what the controllers are told
always agree.

Frames: world z up, yaw counter-clockwise from +X. The grid (lanes, rows,
station X) is :class:`protocols.task.Grid`.

Where the numbers come from
---------------------------
* **TurtleBot 2 base** (Kobuki + plates): footprint diameter 354 mm
  (radius 0.177 m), height with the standard plate stack about 0.40 m,
  mass about 6.3 kg, top speed 0.7 m/s. The base is one collision cylinder
  (1 cm ground clearance). In the simulator it rides on a planar joint chain
  (``robot_planar.urdf``: prismatic X, prismatic Y, yaw) whose velocity motors
  realise the differential drive's commanded forward speed and yaw rate - a
  velocity-driven base, not wheel friction; the wheels are visual only.
* **PhantomX Pincher-like arm**: the Pincher's joint structure (shoulder pan,
  shoulder lift, elbow flex, wrist flex, a two-finger gripper), its joint
  speed (AX-12: about 1.5 rad/s loaded) and its proportions
  (upper arm = forearm, gripper about 0.6 of a link), but links scaled 1.6x
  (Pincher: 0.105 m upper arm and forearm): the MDP's grid puts the station
  islands 0.45 m from the lane centres, beyond a real Pincher's 0.3 m reach.
  The fingers are prismatic, 0..30 mm each (opening 0..60 mm; the Pincher's
  is 0..35 mm), closing on 40 mm balls.
* **Stations** (sized for this layout): a pickup table 0.20 x 0.40 m, top at
  0.34 m; bins 0.24 x 0.32 m, rim at 0.22 m. Islands are 0.20-0.24 m wide in X,
  so a robot in lane 2 or 3 passes beside them with 0.15 m of clearance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from protocols import task

# the footprints (table, bins, base, walls) live in protocols, where the Foxglove top view reads them too
from protocols.task import BALL_RADIUS as BALL_RADIUS
from protocols.task import BASE_RADIUS as BASE_RADIUS
from protocols.task import BIN_HALF as BIN_HALF
from protocols.task import BIN_RIM as BIN_RIM
from protocols.task import (
    DEFAULT_GRID,
    DEFAULT_PARAMS,
    Grid,
    TaskParams,
    team_grid,
)
from protocols.task import TABLE_HALF as TABLE_HALF
from protocols.task import TABLE_TOP as TABLE_TOP
from protocols.task import WALL_X as WALL_X
from protocols.task import WALL_Y as WALL_Y

# ---------------------------------------------------------------- robot base (TurtleBot 2)

BASE_HEIGHT = 0.41
"""Top of the top plate above the floor."""
GROUND_CLEARANCE = 0.01
"""The base's collision cylinder starts this far above the floor (it never touches it)."""
BASE_MASS = 6.3
BASE_COM_Z = 0.12
"""Centre of mass height (the heavy Kobuki is at the bottom)."""
PLATE_Z = (0.15, 0.27, BASE_HEIGHT - 0.005)
"""Heights of the three plates' centres (visual only)."""
BASE_MAX_FORCE = 150.0
"""N, the planar drive's X/Y velocity motors (a robot pushes another with at most this)."""
BASE_MAX_TORQUE = 30.0
"""N m, the yaw velocity motor."""
PLANAR_JOINTS = ("base_x", "base_y", "base_yaw")
WHEEL_RADIUS = 0.035
WHEEL_SEPARATION = 0.23

# ---------------------------------------------------------------- arm (PhantomX Pincher-like)

ARM_MOUNT = (0.12, 0.0, BASE_HEIGHT)
"""Arm base (the pan joint's origin) in the robot frame."""
PAN_HEIGHT = 0.05
"""Pan joint to shoulder-lift axis."""
UPPER_ARM = 0.17
"""Shoulder-lift axis to elbow axis."""
FOREARM = 0.17
"""Elbow axis to wrist axis."""
GRIPPER_LENGTH = 0.10
"""Wrist axis to the grasp point (link ``gripper_center``)."""
PALM_LENGTH = 0.05
"""Wrist axis to the finger roots."""
FINGER_LENGTH = 0.06
FINGER_TRAVEL = 0.03
"""Travel of each prismatic finger (0 closed .. 0.03 open)."""
LINK_WIDTH = 0.03
ARM_LINK_MASS = 0.08
FINGER_MASS = 0.02

PAN_LIMITS = (-2.6, 2.6)
LIFT_LIMITS = (-1.0, 2.0)
ELBOW_LIMITS = (-0.5, 2.7)
WRIST_LIMITS = (-1.9, 1.9)
ARM_LIMITS = (PAN_LIMITS, LIFT_LIMITS, ELBOW_LIMITS, WRIST_LIMITS)
"""Joint limits in the order of protocols.task.ARM_JOINTS. Zero is the arm
pointing straight up; positive lift, elbow and wrist bend forward and down."""
ARM_MAX_VELOCITY = 1.5
"""rad/s, position-controlled."""
ARM_MAX_FORCE = (6.0, 8.0, 6.0, 3.0)
"""N m per joint (pan, lift, elbow, wrist)."""
FINGER_MAX_VELOCITY = 0.1
FINGER_MAX_FORCE = 10.0

REST_POSE = (0.0, -0.8, 2.6, 1.3)
"""The 'closed' arm of a reset: folded over the base (the gripper stays inside the
footprint, 3 cm above the top plate), shoulder lift below ARM_EXTENDED_LIFT."""

FINGER_JOINTS = ("gripper_finger_left", "gripper_finger_right")
GRIPPER_CENTER = "gripper_center"
BASE_LINK = "base_link"
ARM_LINKS = (
    "arm_shoulder_pan_link",
    "arm_shoulder_lift_link",
    "arm_elbow_flex_link",
    "arm_wrist_flex_link",
    "gripper_finger_left_link",
    "gripper_finger_right_link",
    GRIPPER_CENTER,
)
"""Links that count as 'arm' for the fault model (everything but the base)."""
GRIPPER_LINKS = ("arm_wrist_flex_link", "gripper_finger_left_link", "gripper_finger_right_link")
"""Links that never collide with debris (a grasp is a constraint, not friction)."""

# ---------------------------------------------------------------- debris

BALL_MASS = 0.03
MAX_DEBRIS = task.MAX_DEBRIS
"""Table capacity: two columns of six slots (protocols.task holds it, so the CLI checks it at the door)."""
BALL_COLUMN_OFFSET = 0.04
"""Each column's distance from the table's centre line (X)."""
BALL_SPACING = 0.05
"""Slot spacing along a column (Y)."""

# ---------------------------------------------------------------- stations

TABLE_THICKNESS = 0.03
BIN_WALL = 0.01

# ---------------------------------------------------------------- arena

WALL_HEIGHT = 0.30
WALL_THICKNESS = 0.05
FLOOR_HALF = 6.0
"""The floor is larger than the walled arena: inactive robots park outside it."""
PARK_X = -1.5
PARK_ROW_Y0 = 4.0
PARK_SPACING = 1.0

COLOURS_RGBA = {
    "red": (0.85, 0.12, 0.1, 1.0),
    "green": (0.1, 0.65, 0.15, 1.0),
}
ROBOT_RGBA = {
    "expert": (0.15, 0.3, 0.75, 1.0),
    "learner": (0.9, 0.55, 0.1, 1.0),
}
DEFAULT_ROBOT_RGBA = (0.4, 0.4, 0.4, 1.0)


substeps = task.substeps  # physics steps per control period (protocols.task, so the CLI checks it at the door)


@dataclass(frozen=True, slots=True)
class BoxSpec:
    """A static box: centre, half extents, yaw (for OMPL and for the world)."""

    name: str
    x: float
    y: float
    z: float
    hx: float
    hy: float
    hz: float
    yaw: float = 0.0


@dataclass(frozen=True, slots=True)
class Layout:
    """The world's layout on a grid: stations, debris slots, walls.

    Today's world has one station island (``grid.station_x``); a team's world
    (:func:`team_layout`) has one per pair of adjacent lanes (``grid.island_x``), each with a
    pickup table, a green and a red bin. Island 0 is today's; its boxes keep today's names
    (``table``, ``green_bin``, ``red_bin``), island ``i > 0`` adds ``_{i+1}`` (``table_2``)."""

    grid: Grid = DEFAULT_GRID
    params: TaskParams = DEFAULT_PARAMS

    def station_xy(self, row: int, island: int = 0) -> tuple[float, float]:
        return (self.grid.island_x[island], self.grid.row_y0 + (row - 1) * self.grid.row_spacing)

    @property
    def n_islands(self) -> int:
        return len(self.grid.island_x)

    @property
    def table_xy(self) -> tuple[float, float]:
        return self.station_xy(self.params.pickup_row)

    def table_xy_of(self, island: int) -> tuple[float, float]:
        return self.station_xy(self.params.pickup_row, island)

    def bin_xy(self, colour: str, island: int = 0) -> tuple[float, float]:
        if colour == "red":
            return self.station_xy(self.params.red_row, island)
        if colour == "green":
            return self.station_xy(self.params.green_row, island)
        raise ValueError(f"unknown bin colour {colour!r}")

    def debris_slots(self, island: int = 0) -> list[tuple[float, float, float]]:
        """Ball centres on an island's table: two columns either side of its centre line."""
        tx, ty = self.table_xy_of(island)
        n_per = MAX_DEBRIS // 2
        out = []
        for side in (-1.0, 1.0):
            for i in range(n_per):
                y = ty + (i - (n_per - 1) / 2) * BALL_SPACING
                out.append((tx + side * BALL_COLUMN_OFFSET, y, TABLE_TOP + BALL_RADIUS))
        return out

    def islands_of(self, lane: int) -> tuple[int, ...]:
        """Indices of the islands a robot in ``lane`` reaches (home first)."""
        xs = self.grid.island_x
        return tuple(xs.index(x) for x in self.grid.islands_of(lane))

    def station_pose(self, lane: int, row: int) -> tuple[float, float, float]:
        """(x, y, yaw) of a robot at its station: the lane centre, facing its home island."""
        x, y = self.grid.center(lane, row)
        return (x, y, self.grid.facing_station(lane))

    def start_pose(self, lane: int, row: int) -> tuple[float, float, float]:
        """(x, y, yaw) of a robot's start cell: facing +Y."""
        x, y = self.grid.center(lane, row)
        return (x, y, math.pi / 2)

    def park_pose(self, index: int) -> tuple[float, float, float]:
        """Where inactive robot number ``index`` waits, outside the walls."""
        return (PARK_X, PARK_ROW_Y0 - index * PARK_SPACING, math.pi / 2)

    @staticmethod
    def island_suffix(island: int) -> str:
        return "" if island == 0 else f"_{island + 1}"

    def obstacles(self) -> list[BoxSpec]:
        """Walls, tables and bins as boxes (z = box centre)."""
        out = []
        for i in range(self.n_islands):
            sfx = self.island_suffix(i)
            tx, ty = self.table_xy_of(i)
            out.append(BoxSpec(f"table{sfx}", tx, ty, TABLE_TOP / 2, TABLE_HALF[0], TABLE_HALF[1], TABLE_TOP / 2))
            for colour in ("green", "red"):
                bx, by = self.bin_xy(colour, i)
                out.append(BoxSpec(f"{colour}_bin{sfx}", bx, by, BIN_RIM / 2, BIN_HALF[0], BIN_HALF[1], BIN_RIM / 2))
        x0, x1 = self.grid.walls_x
        y0, y1 = WALL_Y
        t = WALL_THICKNESS / 2
        h = WALL_HEIGHT / 2
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        hx, hy = (x1 - x0) / 2 + 2 * t, (y1 - y0) / 2
        out += [
            BoxSpec("wall_south", cx, y0 - t, h, hx, t, h),
            BoxSpec("wall_north", cx, y1 + t, h, hx, t, h),
            BoxSpec("wall_west", x0 - t, cy, h, t, hy, h),
            BoxSpec("wall_east", x1 + t, cy, h, t, hy, h),
        ]
        return out

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """xmin, xmax, ymin, ymax inside the walls."""
        x0, x1 = self.grid.walls_x
        return (x0, x1, WALL_Y[0], WALL_Y[1])

    @property
    def is_default(self) -> bool:
        """Today's world: three lanes, one island (its assets are the committed ones)."""
        return self.grid.lane_x == DEFAULT_GRID.lane_x and self.grid.island_x == DEFAULT_GRID.island_x


def team_layout(lanes: int, occupied: Sequence[int], params: TaskParams = DEFAULT_PARAMS) -> Layout:
    """The layout of a world of ``lanes`` lanes whose robots are in the lanes ``occupied``
    (:func:`protocols.task.team_grid`: an island between adjacent robots); today's layout for
    today's two robots."""
    grid = team_grid(lanes, occupied)
    if grid == DEFAULT_GRID and params == DEFAULT_PARAMS:
        return DEFAULT_LAYOUT
    return Layout(grid=grid, params=params)


DEFAULT_LAYOUT = Layout()
