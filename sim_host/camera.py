"""A rendered camera: ``python -m sim_host.camera [--camera overhead] [--width W --height H]
[--fov DEG] [--eye X,Y,Z] [--target X,Y,Z] [--up X,Y,Z] [--rate HZ] [--encoding png|jpeg|rgb8]
[--pixel-noise SIGMA] [--jitter M] [--drop P] [--latency TICKS] [--seed S]``

It draws the simulator's world with PyBullet's TinyRenderer (CPU) from a stated pose, field of
view, resolution and rate, and publishes each frame on ``<ns>/sensors/<camera>/image`` as a
:class:`~protocols.messages.CameraFrame` with its calibration (intrinsics ``K``, pose).

Where it lives. It is its own process, in sim_host's room: it rebuilds the scene in its own
PyBullet client (the same URDFs, :class:`~sim_host.world.SimWorld`) and, per frame, puts every
robot where its ``robots/<name>/state`` says and every debris where ``sim/world`` says (a held
ball at its holder's gripper). The *renderer* uses the world state to draw the picture; nothing
downstream reads anything but the picture (the observer's ``--source camera``). So the
simulator's tick does not pay for the render, which runs beside the controllers on another core.

Lockstep. A frame is a pure function of the states stamped with the tick it shows (and the
camera's seeded noise), never of when they arrive, so runs stay deterministic for their seed.
On ``Clock(tick=k)`` with ``k`` a multiple of ``every`` (= control rate / ``--rate``), once every
robot's ``RobotState(tick=k)`` and the ``World`` the clock names are in, it renders and publishes
the frame of tick ``k``. It takes part in the lockstep through its consumer: an observer with
``--source camera`` waits for the frame of each frame tick before it answers that tick, and
sim_host waits for the observer, so the sim never runs ahead of its camera. (With no such
observer - a camera only recorded - frames still show exactly tick ``k``; they may only arrive
later.)

What the camera does not see well, each an option (default 0: a perfect camera):
``--pixel-noise`` (Gaussian sigma, grey levels, per channel), ``--jitter`` (sigma, metres, of the
eye and target per frame; the calibration published stays the nominal one, as a shaken camera's
would), ``--drop`` (probability that a frame is lost: published with no image), ``--latency``
(the frame of tick ``k`` shows tick ``k - latency``), and a lower ``--width/--height``. The
learner occludes the expert when the pose puts it between them (``--eye`` low at the west wall,
for instance); seen from above (the default) both lanes are in view and nothing hides the expert.
Each draw of noise is seeded by (``--seed``, episode, tick).
"""

from __future__ import annotations

import argparse
import io
import math
import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from protocols import messages as m
from protocols.codec import Header
from protocols.errors import UsageError
from protocols.keys import check_chunk
from protocols.node import Node, QueryFailed
from protocols.service import EXIT_FAILED, EXIT_OK, run_service, service_parser
from protocols.task import WALL_X, WALL_Y

from . import layout as L
from .world import RobotSpec, SimWorld

ENCODINGS = ("png", "jpeg", "rgb8")
DEFAULT_EYE = (0.9, 2.0, 6.0)
"""Above the middle of the arena (walls X -0.5..2.3, Y -0.5..4.5), 6 m up: a ceiling camera."""
DEFAULT_TARGET = (0.9, 2.0, 0.0)
DEFAULT_UP = (-1.0, 0.0, 0.0)
"""Image up is world -X (lane 1 at the top), so the image's long side runs along the lanes (+Y right)."""
DEFAULT_FOV = 36.0
"""Vertical field of view (deg): from 6 m up, 3.9 m across the lanes and 5.2 m along them at 4:3."""
DEFAULT_SIZE = (240, 180)
DEFAULT_RATE = 10.0
"""Frames per sim second (10 Hz: every tick at the default control period of 0.1 s)."""
NEAR, FAR = 0.05, 30.0
EYE_LIMIT_XY = L.FLOOR_HALF
EYE_LIMIT_Z = 20.0
LIGHT = (0.4, -0.3, 1.0)


class CameraError(UsageError, ValueError):
    """A bad camera option: one line naming the option, exit 2."""


@dataclass(frozen=True, slots=True)
class CameraSpec:
    """Where the camera is, what it sees and how badly (module docstring)."""

    name: str = "overhead"
    width: int = DEFAULT_SIZE[0]
    height: int = DEFAULT_SIZE[1]
    fov: float = DEFAULT_FOV
    eye: tuple[float, float, float] = DEFAULT_EYE
    target: tuple[float, float, float] = DEFAULT_TARGET
    up: tuple[float, float, float] = DEFAULT_UP
    rate: float = DEFAULT_RATE
    encoding: str = "png"
    jpeg_quality: int = 90
    pixel_noise: float = 0.0
    jitter: float = 0.0
    drop: float = 0.0
    latency: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        check(self)

    def every(self, control_dt: float) -> int:
        """Ticks between frames at ``control_dt`` (the rate rounded to a whole number of ticks, >= 1)."""
        return max(1, round(1.0 / (self.rate * control_dt)))

    def options(self) -> dict[str, object]:
        """The options as the run's metadata records them."""
        return {
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "fov_deg": self.fov,
            "eye": list(self.eye),
            "target": list(self.target),
            "up": list(self.up),
            "rate_hz": self.rate,
            "encoding": self.encoding,
            "pixel_noise": self.pixel_noise,
            "jitter_m": self.jitter,
            "drop": self.drop,
            "latency_ticks": self.latency,
            "seed": self.seed,
        }


def check(spec: CameraSpec) -> None:
    """Raise :class:`CameraError` naming the first bad option."""
    try:
        check_chunk(spec.name, "camera")
    except ValueError as e:
        raise CameraError(f"--camera: {e}") from None
    for opt, v in (("--width", spec.width), ("--height", spec.height)):
        if not 1 <= v <= 4096:
            raise CameraError(f"{opt} {v}: a resolution must be 1..4096 pixels")
    if spec.width * spec.height * 3 > m.MAX_IMAGE_BYTES:
        raise CameraError(f"--width x --height {spec.width}x{spec.height}: larger than a frame may be")
    if not 1.0 <= spec.fov <= 150.0:
        raise CameraError(f"--fov {spec.fov:g}: the field of view must be 1..150 degrees")
    check_noise(spec)


def check_noise(spec: CameraSpec) -> None:
    """Raise :class:`CameraError` naming a bad rate, encoding or noise option."""
    if not (math.isfinite(spec.rate) and spec.rate > 0):
        raise CameraError(f"--rate {spec.rate:g}: the frame rate must be > 0 frames per sim second")
    if spec.encoding not in ENCODINGS:
        raise CameraError(f"--encoding {spec.encoding!r}: one of {', '.join(ENCODINGS)}")
    if not 1 <= spec.jpeg_quality <= 100:
        raise CameraError(f"--jpeg-quality {spec.jpeg_quality}: 1..100")
    for opt, v in (("--pixel-noise", spec.pixel_noise), ("--jitter", spec.jitter)):
        if not (math.isfinite(v) and v >= 0):
            raise CameraError(f"{opt} {v:g}: must be >= 0")
    if not 0.0 <= spec.drop < 1.0:
        raise CameraError(f"--drop {spec.drop:g}: a frame-drop rate must be in [0, 1)")
    if spec.latency < 0:
        raise CameraError(f"--latency {spec.latency}: must be >= 0 ticks")
    check_pose(spec)


def check_pose(spec: CameraSpec) -> None:
    """Raise :class:`CameraError` unless the camera is in the world and looks at the arena."""
    ex, ey, ez = spec.eye
    if not all(math.isfinite(c) for c in (*spec.eye, *spec.target, *spec.up)):
        raise CameraError("--eye/--target/--up: coordinates must be finite")
    if abs(ex) > EYE_LIMIT_XY or abs(ey) > EYE_LIMIT_XY or not 0.05 <= ez <= EYE_LIMIT_Z:
        raise CameraError(
            f"--eye {ex:g},{ey:g},{ez:g}: outside the world (|x|, |y| <= {EYE_LIMIT_XY:g} m over the floor,"
            f" 0.05 <= z <= {EYE_LIMIT_Z:g} m)"
        )
    tx, ty, tz = spec.target
    if not (WALL_X[0] <= tx <= WALL_X[1] and WALL_Y[0] <= ty <= WALL_Y[1] and 0.0 <= tz <= 2.0):
        raise CameraError(
            f"--target {tx:g},{ty:g},{tz:g}: the camera must look at a point of the arena"
            f" (X {WALL_X[0]:g}..{WALL_X[1]:g}, Y {WALL_Y[0]:g}..{WALL_Y[1]:g}, z 0..2 m)"
        )
    fwd = np.subtract(spec.target, spec.eye)
    if np.linalg.norm(fwd) < 1e-6:
        raise CameraError("--eye and --target are the same point")
    if np.linalg.norm(np.cross(fwd, spec.up)) < 1e-6 * np.linalg.norm(fwd) * max(np.linalg.norm(spec.up), 1e-12):
        raise CameraError("--up is parallel to the viewing direction (or zero)")


# ------------------------------------------------------------------ geometry (pure)


def intrinsics(width: int, height: int, fov_deg: float) -> tuple[float, ...]:
    """K, row-major, of a pinhole with vertical field of view ``fov_deg`` and square pixels; pixel
    (u, v) = (0, 0) is the top-left corner of the image (a pixel's centre is at u + 0.5)."""
    f = (height / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return (f, 0.0, width / 2.0, 0.0, f, height / 2.0, 0.0, 0.0, 1.0)


def optical_rotation(eye: Sequence[float], target: Sequence[float], up: Sequence[float]) -> np.ndarray:
    """World-from-optical rotation R (columns: x right, y down, z forward in world coordinates)."""
    z = np.subtract(target, eye).astype(float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix."""
    t = float(np.trace(r))
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        w, x, y, z = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
    return (float(x), float(y), float(z), float(w))


def encode(rgb: np.ndarray, encoding: str, jpeg_quality: int = 90) -> bytes:
    """An (H, W, 3) uint8 image as PNG, JPEG (Pillow) or raw rgb8 bytes."""
    if encoding == "rgb8":
        return np.ascontiguousarray(rgb, dtype=np.uint8).tobytes()
    from PIL import Image

    buf = io.BytesIO()
    img = Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8), "RGB")
    if encoding == "png":
        img.save(buf, format="PNG", compress_level=1)
    else:
        img.save(buf, format="JPEG", quality=jpeg_quality)
    return buf.getvalue()


# ------------------------------------------------------------------ the renderer


@dataclass
class Snapshot:
    """What the renderer draws one tick from: every robot's state and the debris."""

    tick: int
    states: dict[str, m.RobotState]
    world: m.World


@dataclass
class Renderer:
    """The scene in its own PyBullet client, posed per frame from a :class:`Snapshot`."""

    spec: CameraSpec
    robots: Sequence[RobotSpec]
    world: SimWorld = field(init=False)
    _debris_sig: tuple[tuple[int, str], ...] = ()

    def __post_init__(self) -> None:
        self.world = SimWorld(list(self.robots))
        self.world.remove_debris()
        s = self.spec
        self.K = intrinsics(s.width, s.height, s.fov)
        self.R = optical_rotation(s.eye, s.target, s.up)
        self.proj = p.computeProjectionMatrixFOV(s.fov, s.width / s.height, NEAR, FAR, physicsClientId=self.world.cid)

    def close(self) -> None:
        self.world.close()

    def pose(self, snap: Snapshot) -> None:
        """Put robots and debris where the snapshot says."""
        w = self.world
        for name, st in snap.states.items():
            if name in w.robots and len(st.joints) == 4:
                w.teleport(name, (st.x, st.y, st.yaw), st.joints, st.gripper)
        sig = tuple((d.id, d.colour) for d in snap.world.debris)
        if sig != self._debris_sig:
            w.remove_debris()
            for d in sorted(snap.world.debris, key=lambda d: d.id):
                w.add_debris(d.colour, (d.x, d.y, d.z))
            self._debris_sig = sig
        for i, d in enumerate(sorted(snap.world.debris, key=lambda d: d.id)):
            pos = (d.x, d.y, d.z)
            if d.where == "held" and d.holder in w.robots:
                pos = w.grasp_point(d.holder)
            p.resetBasePositionAndOrientation(w.debris[i].body, pos, (0, 0, 0, 1), physicsClientId=w.cid)

    def render(self, snap: Snapshot, rng: np.random.Generator | None = None) -> np.ndarray:
        """The (H, W, 3) uint8 picture of ``snap`` (with jitter and pixel noise from ``rng``)."""
        s = self.spec
        self.pose(snap)
        eye, target = np.array(s.eye, float), np.array(s.target, float)
        if rng is not None and s.jitter > 0:
            eye = eye + rng.normal(0.0, s.jitter, 3)
            target = target + rng.normal(0.0, s.jitter, 3)
        view = p.computeViewMatrix(eye.tolist(), target.tolist(), list(s.up), physicsClientId=self.world.cid)
        _, _, rgba, _, _ = p.getCameraImage(
            s.width,
            s.height,
            view,
            self.proj,
            renderer=p.ER_TINY_RENDERER,
            lightDirection=list(LIGHT),
            shadow=0,
            physicsClientId=self.world.cid,
        )
        img = np.asarray(rgba, dtype=np.uint8).reshape(s.height, s.width, 4)[:, :, :3]
        if rng is not None and s.pixel_noise > 0:
            noisy = img.astype(np.float32) + rng.normal(0.0, s.pixel_noise, img.shape).astype(np.float32)
            img = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        return np.ascontiguousarray(img)

    def frame(self, tick: int, snap: Snapshot, every: int, episode: int, sim_time: float) -> m.CameraFrame:
        """The frame of ``tick`` showing ``snap`` (or dropped), its noise seeded by (seed, episode, tick)."""
        s = self.spec
        rng = np.random.default_rng([s.seed & 0xFFFFFFFF, episode, tick])
        dropped = s.drop > 0 and float(rng.random()) < s.drop
        data = b"" if dropped else encode(self.render(snap, rng), s.encoding, s.jpeg_quality)
        return m.CameraFrame(
            tick=tick,
            sim_time=sim_time,
            episode=episode,
            camera=s.name,
            captured_tick=snap.tick,
            every=every,
            width=s.width,
            height=s.height,
            encoding=s.encoding,  # type: ignore[arg-type]
            data=data,
            K=self.K,
            position=tuple(float(c) for c in s.eye),
            orientation=quaternion(self.R),
        )


# ------------------------------------------------------------------ the process


class Camera:
    """Subscriptions in, frames out (module docstring); renders on its own thread."""

    def __init__(self, node: Node, renderer: Renderer, names: Sequence[str], control_dt: float) -> None:
        self.node = node
        self.renderer = renderer
        self.names = tuple(names)
        self.every = renderer.spec.every(control_dt)
        self.pub = node.publisher(node.keys.camera_image(renderer.spec.name))
        self.lock = threading.Lock()
        self._states: dict[tuple[int, int], dict[str, m.RobotState]] = {}
        self._world: m.World | None = None
        self._clocks: deque[m.Clock] = deque()
        self._history: deque[Snapshot] = deque(maxlen=renderer.spec.latency + 1)
        self._history_episode = -1
        self._jobs: queue.Queue[tuple[m.Clock, Snapshot] | None] = queue.Queue()
        self.frames = 0
        self.render_s = 0.0

    def start(self) -> None:
        k = self.node.keys
        self.node.subscribe(k.clock, m.Clock, self.on_clock)
        for n in self.names:
            self.node.subscribe(k.robot_state(n), m.RobotState, self.on_state)
        self.node.subscribe(k.world, m.World, self.on_world)

    def on_clock(self, _k: str, _h: Header, c: m.Clock) -> None:
        with self.lock:
            self._clocks.append(c)
            self._advance()

    def on_state(self, _k: str, _h: Header, s: m.RobotState) -> None:
        with self.lock:
            self._states.setdefault((s.episode, s.tick), {})[s.name] = s
            self._advance()

    def on_world(self, _k: str, _h: Header, w: m.World) -> None:
        with self.lock:
            if self._world is None or (w.episode, w.tick) >= (self._world.episode, self._world.tick):
                self._world = w
            self._advance()

    def _advance(self) -> None:
        """(Under ``lock``.) Take every clock whose states and World are in, in order."""
        while self._clocks:
            c = self._clocks[0]
            states = self._states.get((c.episode, c.tick), {})
            w = self._world
            if len(states) < len(self.names) or w is None or w.episode != c.episode or w.tick < c.world_tick:
                if w is not None and (w.episode, 0) > (c.episode, 0):
                    self._clocks.popleft()  # a clock of an episode that is over
                    continue
                return
            self._clocks.popleft()
            if c.episode != self._history_episode:
                self._history.clear()
                self._history_episode = c.episode
            self._history.append(Snapshot(c.tick, dict(states), w))
            for key in [key for key in self._states if key <= (c.episode, c.tick)]:
                del self._states[key]
            if c.tick % self.every == 0:
                self._jobs.put((c, self._history[0]))

    def run(self, stop: threading.Event) -> None:
        """Render and publish until ``stop`` (on the calling thread: PyBullet is used here only)."""
        while not stop.is_set():
            try:
                job = self._jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            if job is None:
                return
            c, snap = job
            t0 = time.perf_counter()
            frame = self.renderer.frame(c.tick, snap, self.every, c.episode, c.sim_time)
            self.render_s += time.perf_counter() - t0
            self.pub.put(frame)
            self.frames += 1


def _triple(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected X,Y,Z in metres") from None
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"{text!r}: expected three numbers X,Y,Z")
    return (parts[0], parts[1], parts[2])


def add_camera_arguments(p: argparse.ArgumentParser, prefix: str = "") -> None:
    """The camera's options (``prefix`` 'camera-' for ``apprentice run``)."""
    d = CameraSpec()
    pre = f"--{prefix}"
    p.add_argument(f"{pre}width", dest=f"{prefix.replace('-', '_')}width", type=int, default=d.width,
                   help=f"image width, pixels (default {d.width})")  # fmt: skip
    p.add_argument(f"{pre}height", dest=f"{prefix.replace('-', '_')}height", type=int, default=d.height,
                   help=f"image height, pixels (default {d.height})")  # fmt: skip
    p.add_argument(f"{pre}fov", dest=f"{prefix.replace('-', '_')}fov", type=float, default=d.fov,
                   help=f"vertical field of view, degrees (default {d.fov:g})")  # fmt: skip
    p.add_argument(f"{pre}eye", dest=f"{prefix.replace('-', '_')}eye", type=_triple, default=d.eye,
                   help="optical centre X,Y,Z in the world, m (default 0.9,2,6: above the work area)")  # fmt: skip
    p.add_argument(f"{pre}target", dest=f"{prefix.replace('-', '_')}target", type=_triple, default=d.target,
                   help="the point looked at, X,Y,Z (default 0.9,2,0)")  # fmt: skip
    p.add_argument(f"{pre}up", dest=f"{prefix.replace('-', '_')}up", type=_triple, default=d.up,
                   help="the world direction that is up in the image (default -1,0,0)")  # fmt: skip
    p.add_argument(f"{pre}rate", dest=f"{prefix.replace('-', '_')}rate", type=float, default=d.rate,
                   help=f"frames per sim second, rounded to whole ticks (default {d.rate:g})")  # fmt: skip
    p.add_argument(f"{pre}encoding", dest=f"{prefix.replace('-', '_')}encoding", default=d.encoding,
                   help="png (lossless, default), jpeg or rgb8 (raw)")  # fmt: skip
    p.add_argument(f"{pre}pixel-noise", dest=f"{prefix.replace('-', '_')}pixel_noise", type=float, default=0.0,
                   help="Gaussian pixel noise, sigma in grey levels (default 0)")  # fmt: skip
    p.add_argument(f"{pre}jitter", dest=f"{prefix.replace('-', '_')}jitter", type=float, default=0.0,
                   help="camera shake: sigma (m) of eye and target per frame (default 0)")  # fmt: skip
    p.add_argument(f"{pre}drop", dest=f"{prefix.replace('-', '_')}drop", type=float, default=0.0,
                   help="probability that a frame is dropped (default 0)")  # fmt: skip
    p.add_argument(f"{pre}latency", dest=f"{prefix.replace('-', '_')}latency", type=int, default=0,
                   help="the frame of tick k shows tick k - LATENCY (default 0)")  # fmt: skip


def spec_from_args(args: argparse.Namespace, prefix: str = "", *, name: str = "overhead", seed: int = 0) -> CameraSpec:
    """A checked :class:`CameraSpec` from :func:`add_camera_arguments`' options (CameraError if bad)."""
    a = prefix.replace("-", "_")
    return CameraSpec(
        name=name,
        width=getattr(args, f"{a}width"),
        height=getattr(args, f"{a}height"),
        fov=getattr(args, f"{a}fov"),
        eye=getattr(args, f"{a}eye"),
        target=getattr(args, f"{a}target"),
        up=getattr(args, f"{a}up"),
        rate=getattr(args, f"{a}rate"),
        encoding=getattr(args, f"{a}encoding"),
        pixel_noise=getattr(args, f"{a}pixel_noise"),
        jitter=getattr(args, f"{a}jitter"),
        drop=getattr(args, f"{a}drop"),
        latency=getattr(args, f"{a}latency"),
        seed=seed,
    )


def build_parser() -> argparse.ArgumentParser:
    p = service_parser("camera", "A rendered camera: draws the world, publishes frames with calibration.")
    p.add_argument("--camera", default="overhead", help="the camera's name, its key chunk (default overhead)")
    add_camera_arguments(p)
    p.add_argument("--seed", type=int, default=0, help="seed of the camera's noise and drops")
    p.add_argument("--info-timeout", type=float, default=60.0, help="wait this long for sim/info (s)")
    return p


def main(args: argparse.Namespace, node: Node, stop: threading.Event) -> int:
    spec = spec_from_args(args, name=args.camera, seed=args.seed)  # CameraError: exit 2, one line
    info: m.WorldInfo | None = None
    waited = 0.0
    while info is None and not stop.is_set() and waited < args.info_timeout:
        try:
            info = node.query_one(node.keys.info, None, m.WorldInfo, timeout=2.0)
        except QueryFailed:
            waited += 2.0
            stop.wait(0.2)
    if info is None:
        if stop.is_set():
            return EXIT_OK
        node.log.error("no reply from %s within %.0f s: is sim_host running?", node.keys.info, args.info_timeout)
        return EXIT_FAILED
    renderer = Renderer(spec, [RobotSpec(r.name, r.lane) for r in info.robots])
    try:
        cam = Camera(node, renderer, [r.name for r in info.robots], info.control_dt)
        cam.start()
        node.log.info(
            "camera %s: %dx%d, fov %g deg, eye %s, a frame every %d ticks, %s; noise %s",
            spec.name,
            spec.width,
            spec.height,
            spec.fov,
            spec.eye,
            cam.every,
            spec.encoding,
            {k: v for k, v in spec.options().items() if k in ("pixel_noise", "jitter_m", "drop", "latency_ticks")},
        )
        node.ready()
        cam.run(stop)
        node.log.info("published %d frames, %.2f ms a frame", cam.frames, 1000 * cam.render_s / max(1, cam.frames))
    finally:
        renderer.close()
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(run_service("camera", build_parser(), main))
