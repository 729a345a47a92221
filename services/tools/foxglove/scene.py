"""The top view of a run as plain data: what a tick looks like from above.

:class:`SceneState` keeps the newest of each message a picture needs (every robot's state and
skill, the world, the observer's estimate and inferred actions) and makes one :class:`Scene` per
clock tick: the floor grid and arena, the table, the bins, each debris in its colour where it is,
both robots with base, heading, arm and gripper, and text for what each robot does, what the
observer infers and what the learner's policy chose. The same :class:`Scene` becomes a
``foxglove.SceneUpdate`` (:mod:`services.tools.foxglove.sdk`) and a PNG (:mod:`services.tools.foxglove.render`),
so the picture in docs/foxglove.md is the data in the file.

Geometry comes from what is recorded (robot poses and joints, debris poses) and from
:mod:`protocols.task` (grid, station rows, footprints) - never from sim_host, which services may
not import.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from protocols import messages as m
from protocols import task
from protocols.keys import robot_kind

Rgba = tuple[float, float, float, float]
Point = tuple[float, float, float]

WORLD_FRAME = "world"
COLOURS: dict[str, Rgba] = {"red": (0.85, 0.12, 0.1, 1.0), "green": (0.1, 0.65, 0.15, 1.0)}
ROBOT_COLOURS: dict[str, Rgba] = {"expert": (0.15, 0.3, 0.75, 1.0), "learner": (0.9, 0.55, 0.1, 1.0)}
OTHER_ROBOT: Rgba = (0.4, 0.4, 0.4, 1.0)
TABLE_RGBA: Rgba = (0.55, 0.4, 0.25, 1.0)
GRID_RGBA: Rgba = (0.6, 0.6, 0.6, 1.0)
WALL_RGBA: Rgba = (0.2, 0.2, 0.2, 1.0)
TEXT_RGBA: Rgba = (0.05, 0.05, 0.05, 1.0)
BASE_DISC = 0.08
"""Height the base is drawn with (a top view needs only its footprint)."""
DEBRIS_DIAMETER = 2 * task.BALL_RADIUS


@dataclass(frozen=True, slots=True)
class Shape:
    """One primitive: ``cube``/``sphere``/``cylinder`` centred at (x, y, z) with size (sx, sy, sz)
    and yaw; ``line`` through ``points`` (a strip, or segment pairs with ``pairs``); ``arrow`` from
    (x, y, z) along yaw, ``sx`` long; ``text`` at (x, y, z)."""

    kind: str
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    sx: float = 0.0
    sy: float = 0.0
    sz: float = 0.0
    yaw: float = 0.0
    rgba: Rgba = TEXT_RGBA
    points: tuple[Point, ...] = ()
    pairs: bool = False
    text: str = ""


@dataclass(frozen=True, slots=True)
class Entity:
    id: str
    shapes: tuple[Shape, ...]


@dataclass(frozen=True, slots=True)
class Pose2:
    """A robot's base pose (for ``foxglove.FrameTransform``)."""

    name: str
    x: float
    y: float
    yaw: float


@dataclass(frozen=True, slots=True)
class Scene:
    """The top view at one tick."""

    tick: int
    sim_time: float
    episode: int
    entities: tuple[Entity, ...]
    poses: tuple[Pose2, ...]


def hand_text(state: tuple[int, ...]) -> str:
    """An MDP state in the task's words: (lane, row, hand, arm, empty)."""
    if len(state) != 5:
        return str(tuple(state))
    x, y, h, a, e = state
    return f"({x},{y},{task.HAND[h]},{task.ARM[a]},{'empty' if e else 'debris left'})"


@dataclass
class SceneState:
    """The newest message of each kind the top view draws; :meth:`scene` makes the picture."""

    grid: task.Grid = field(default_factory=lambda: task.DEFAULT_GRID)
    params: task.TaskParams = field(default_factory=lambda: task.DEFAULT_PARAMS)
    robots: dict[str, m.RobotState] = field(default_factory=dict)
    skills: dict[str, m.Skill] = field(default_factory=dict)
    world: m.World | None = None
    mdp: dict[str, m.MdpState] = field(default_factory=dict)
    inferred: dict[str, m.TrajectoryStep] = field(default_factory=dict)
    clock: m.Clock | None = None

    lanes_seen: set[int] = field(default_factory=set)
    """Lanes a robot has been seen in (at a lane's centre) this episode: a team's world is drawn from
    them (:func:`protocols.task.team_grid`: its lanes and its islands; today's grid for today's robots)."""
    episode: int = -1

    def _see_lane(self, s: m.RobotState) -> None:
        if s.episode != self.episode:
            self.episode, self.lanes_seen = s.episode, set()
        lane = round(s.x / task.LANE_SPACING) + 1
        if lane >= 1 and abs(s.x - (lane - 1) * task.LANE_SPACING) < 0.2 and lane not in self.lanes_seen:
            self.lanes_seen.add(lane)
            if lane > task.LANES or len(self.lanes_seen) > 1 or self.grid != task.DEFAULT_GRID:
                self.grid = task.team_grid(max(task.LANES, *self.lanes_seen), sorted(self.lanes_seen))

    def feed(self, msg: object) -> bool:
        """Keep ``msg`` if the picture needs it; True when it was a clock tick (time to draw)."""
        if isinstance(msg, m.RobotState):
            self.robots[msg.name] = msg
            self._see_lane(msg)
        elif isinstance(msg, m.Clock):
            self.clock = msg
            return True
        elif isinstance(msg, m.World):
            self.world = msg
        elif isinstance(msg, m.Skill):
            self.skills[msg.name] = msg
        elif isinstance(msg, m.MdpState):
            self.mdp[msg.target] = msg
        elif isinstance(msg, m.Trajectory) and msg.steps:
            self.inferred[msg.target] = msg.steps[-1]
        return False

    # ---------------------------------------------------------------- static

    def station_xy(self, row: int, island: float | None = None) -> tuple[float, float]:
        x = self.grid.station_x if island is None else island
        return (x, self.grid.row_y0 + (row - 1) * self.grid.row_spacing)

    def static_entities(self) -> list[Entity]:
        """Floor grid and walls, table, bins: the same every tick."""
        g = self.grid
        half = g.row_spacing / 2
        y0, y1 = g.row_y0 - half, g.row_y0 + (task.ROWS - 1) * g.row_spacing + half
        xs = [g.lane_x[0] - half, *((a + b) / 2 for a, b in zip(g.lane_x, g.lane_x[1:], strict=False))]
        xs.append(g.lane_x[-1] + half)
        segs: list[Point] = []
        for x in xs:
            segs += [(x, y0, 0.0), (x, y1, 0.0)]
        for r in range(task.ROWS + 1):
            y = y0 + r * g.row_spacing
            segs += [(xs[0], y, 0.0), (xs[-1], y, 0.0)]
        (wx0, wx1), (wy0, wy1) = g.walls_x, task.WALL_Y
        walls = ((wx0, wy0, 0.0), (wx1, wy0, 0.0), (wx1, wy1, 0.0), (wx0, wy1, 0.0), (wx0, wy0, 0.0))
        labels = [
            Shape("text", x, y0 - 0.15, 0.0, sz=0.12, text=f"lane {i + 1}", rgba=GRID_RGBA)
            for i, x in enumerate(g.lane_x)
        ]
        floor = Entity(
            "floor",
            (
                Shape("line", points=tuple(segs), pairs=True, sx=0.01, rgba=GRID_RGBA),
                Shape("line", points=walls, sx=0.03, rgba=WALL_RGBA),
                *labels,
            ),
        )
        out = [floor]
        for i, isl in enumerate(g.island_x):  # today's one island keeps its entities' names
            sfx = "" if i == 0 else f"_{i + 1}"
            tx, ty = self.station_xy(self.params.pickup_row, isl)
            th = task.TABLE_HALF
            table = Entity(
                f"table{sfx}",
                (
                    Shape("cube", tx, ty, task.TABLE_TOP / 2, 2 * th[0], 2 * th[1], task.TABLE_TOP, rgba=TABLE_RGBA),
                    Shape("text", tx, ty + th[1] + 0.1, task.TABLE_TOP, sz=0.1, text="table"),
                ),
            )
            out.append(table)
            bh = task.BIN_HALF
            for colour, row in (("red", self.params.red_row), ("green", self.params.green_row)):
                bx, by = self.station_xy(row, isl)
                cr, cg, cb, _ = COLOURS[colour]
                tint: Rgba = (0.6 + 0.4 * cr, 0.6 + 0.4 * cg, 0.6 + 0.4 * cb, 0.5)
                out.append(
                    Entity(
                        f"{colour}_bin{sfx}",
                        (
                            Shape("cube", bx, by, task.BIN_RIM / 2, 2 * bh[0], 2 * bh[1], task.BIN_RIM, rgba=tint),
                            Shape("text", bx, by + bh[1] + 0.1, task.BIN_RIM, sz=0.1, text=f"{colour} bin"),
                        ),
                    )
                )
        return out

    # ---------------------------------------------------------------- per tick

    def reach(self, lane: int) -> float:
        """How far an extended arm reaches from the lane centre: to the station islands."""
        lane = min(max(lane, 1), len(self.grid.lane_x))
        return abs(self.grid.lane_x[lane - 1] - self.grid.home_island(lane))

    def robot_entity(self, s: m.RobotState) -> Entity:
        colour = ROBOT_COLOURS.get(s.name) or ROBOT_COLOURS.get(robot_kind(s.name) or "", OTHER_ROBOT)
        r = task.BASE_RADIUS
        shapes = [
            Shape("cylinder", s.x, s.y, BASE_DISC / 2, 2 * r, 2 * r, BASE_DISC, rgba=colour),
            Shape("arrow", s.x, s.y, BASE_DISC + 0.01, sx=r, yaw=s.yaw, rgba=(1.0, 1.0, 1.0, 1.0)),
        ]
        extended = len(s.joints) >= 2 and task.arm_state(s.joints) == task.ARM_EXTENDED
        pan = s.joints[0] if s.joints else 0.0
        length = self.reach(self.grid.lane_of(s.x)) if extended else 0.3 * r
        a = s.yaw + pan
        tip = (s.x + length * math.cos(a), s.y + length * math.sin(a), BASE_DISC + 0.05)
        shapes.append(Shape("line", points=((s.x, s.y, BASE_DISC + 0.05), tip), sx=0.03, rgba=(0.15, 0.15, 0.15, 1.0)))
        g = max(0.0, min(1.0, s.gripper))
        grip: Rgba = (0.2 + 0.7 * g, 0.2 + 0.7 * g, 0.2 + 0.7 * g, 1.0)  # light: open, dark: closed
        shapes.append(Shape("sphere", *tip, 0.06 + 0.04 * g, 0.06 + 0.04 * g, 0.04, rgba=grip))
        text = self.robot_text(s, extended)
        shapes.append(Shape("text", s.x, s.y + r + 0.12, BASE_DISC + 0.3, sz=0.1, text=text))
        return Entity(f"robot/{s.name}", tuple(shapes))

    def robot_text(self, s: m.RobotState, extended: bool) -> str:
        lines = [f"{s.name}: arm {'extended' if extended else 'closed'}, gripper {s.gripper:.2f}"]
        if s.held >= 0:
            lines[0] += f", holds #{s.held}"
        if s.fault:
            lines[0] += f", {s.fault}"
        sk = self.skills.get(s.name)
        if sk is not None and sk.action:
            who = "policy" if robot_kind(s.name) == "learner" else "skill"
            lines.append(f"{who}: {sk.action} ({sk.status})")
        est = self.mdp.get(s.name)
        if est is not None:
            step = self.inferred.get(s.name)
            seen = f", did {step.action}" if step is not None else ""
            lines.append(f"observer: {hand_text(tuple(est.state))}{seen}")
        return "\n".join(lines)

    def debris_entity(self, w: m.World) -> Entity:
        shapes = [
            Shape("sphere", d.x, d.y, d.z, DEBRIS_DIAMETER, DEBRIS_DIAMETER, DEBRIS_DIAMETER, rgba=COLOURS[d.colour])
            for d in w.debris
        ]
        return Entity("debris", tuple(shapes))

    def status_entity(self, c: m.Clock) -> Entity:
        where: dict[str, int] = {}
        for d in self.world.debris if self.world is not None else ():
            where[d.where] = where.get(d.where, 0) + 1
        counts = ", ".join(f"{k.replace('_', ' ')} {n}" for k, n in sorted(where.items()))
        text = f"episode {c.episode}  tick {c.tick}  t {c.sim_time:.1f} s  RTF {c.rtf:.1f}\n{counts}"
        x = (self.grid.walls_x[0] + self.grid.walls_x[1]) / 2
        return Entity("status", (Shape("text", x, task.WALL_Y[1] + 0.3, 0.0, sz=0.14, text=text),))

    def scene(self) -> Scene:
        """The picture of the newest tick (what :meth:`feed` has kept)."""
        c = self.clock or m.Clock(tick=0, sim_time=0.0, dt=0.0)
        ents = self.static_entities()
        if self.world is not None:
            ents.append(self.debris_entity(self.world))
        ents += [self.robot_entity(s) for _, s in sorted(self.robots.items())]
        ents.append(self.status_entity(c))
        poses = tuple(Pose2(s.name, s.x, s.y, s.yaw) for _, s in sorted(self.robots.items()))
        return Scene(c.tick, c.sim_time, c.episode, tuple(ents), poses)
