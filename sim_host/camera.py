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
Each draw of noise is seeded by (``--seed``, the world's seed, tick): a trial's frames depend on its own seed only.
"""

from __future__ import annotations

import argparse
import io
import queue
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from protocols import messages as m
from protocols.camera import (
    CameraError,
    CameraSpec,
    add_camera_arguments,
    intrinsics,
    optical_rotation,
    quaternion,
    spec_from_args,
    spec_from_json,
)
from protocols.codec import Header
from protocols.errors import exit_status
from protocols.node import Node, QueryFailed
from protocols.service import EXIT_FAILED, EXIT_OK, run_parsed, service_parser

if TYPE_CHECKING:
    from .world import RobotSpec, SimWorld

NEAR, FAR = 0.05, 30.0
LIGHT = (0.4, -0.3, 1.0)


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
        import pybullet as p  # here, not at import: a bad option is one line before pybullet prints its banner

        from .world import SimWorld

        self.world = SimWorld(list(self.robots))
        self.world.remove_debris()
        s = self.spec
        self.K = intrinsics(s.width, s.height, s.fov)
        self.R = optical_rotation(s.eye, s.target, s.up)
        self.proj = p.computeProjectionMatrixFOV(s.fov, s.width / s.height, NEAR, FAR, physicsClientId=self.world.cid)
        self._floor_rgb: np.ndarray | None = None
        self._floor_mask: np.ndarray | None = None
        self._drop_floor()

    def _drop_floor(self) -> None:
        """Draw the floor as a fill, not as geometry. TinyRenderer pays for a triangle by the pixels
        it covers, and the 12 m floor covers every pixel: it was 12 of 17 ms of a frame at 240 x 180
        (load 12). The floor is flat, lit alike everywhere: one colour. So it is rendered once, its
        colour read where the segmentation says floor, the body removed from this client (which
        only draws), and each frame fills the pixels where nothing was drawn with that colour: the
        same picture (tests/test_camera_render.py checks it pixel for pixel). Only for a camera
        whose every pixel looks down at the floor, inside its edges (the default one): a picture
        with the floor's edge or the horizon in it, or a floor of more than one colour, keeps the
        floor as geometry."""
        import pybullet as p

        s, cid = self.spec, self.world.cid
        rgb, _, seg = self._raw(np.asarray(s.eye, float), np.asarray(s.target, float), segmentation=True)
        assert seg is not None
        floor = rgb[seg == self.world.floor]
        if floor.size == 0 or len(np.unique(floor.reshape(-1, 3), axis=0)) != 1:
            return
        k = np.asarray(self.K, dtype=float).reshape(3, 3)
        vs, us = np.mgrid[0 : s.height, 0 : s.width]
        pix = np.stack([us.ravel() + 0.5, vs.ravel() + 0.5, np.ones(us.size)])
        rays = np.asarray(self.R, dtype=float) @ (np.linalg.inv(k) @ pix)
        eye = np.asarray(s.eye, dtype=float)
        down = rays[2] < -1e-9
        t = np.where(down, -eye[2] / np.where(down, rays[2], -1.0), np.inf)
        fx, fy = eye[0] + t * rays[0], eye[1] + t * rays[1]
        lo, hi = p.getAABB(self.world.floor, physicsClientId=cid)
        inset = 0.5 + 10.0 * s.jitter
        inside = down & (fx >= lo[0] + inset) & (fx <= hi[0] - inset) & (fy >= lo[1] + inset) & (fy <= hi[1] - inset)
        if not inside.all():  # the picture shows the floor's edge, or above it: the edge stays geometry
            return
        self._floor_rgb = floor.reshape(-1, 3)[0].copy()
        self._floor_mask = inside.reshape(s.height, s.width)
        p.removeBody(self.world.floor, physicsClientId=cid)

    def _raw(
        self, eye: np.ndarray, target: np.ndarray, *, segmentation: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """TinyRenderer's picture (H, W, 3), depth buffer (H, W; 1 where nothing was drawn) and,
        if asked, segmentation (body ids)."""
        import pybullet as p

        s = self.spec
        view = p.computeViewMatrix(eye.tolist(), target.tolist(), list(s.up), physicsClientId=self.world.cid)
        _, _, rgba, depth, seg = p.getCameraImage(
            s.width,
            s.height,
            view,
            self.proj,
            renderer=p.ER_TINY_RENDERER,
            lightDirection=list(LIGHT),
            shadow=0,
            flags=0 if segmentation else p.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.world.cid,
        )
        img = np.asarray(rgba, dtype=np.uint8).reshape(s.height, s.width, 4)[:, :, :3]
        d = np.asarray(depth, dtype=np.float32).reshape(s.height, s.width)
        return img, d, (np.asarray(seg).reshape(s.height, s.width) if segmentation else None)

    def close(self) -> None:
        self.world.close()

    def pose(self, snap: Snapshot) -> None:
        """Put robots and debris where the snapshot says."""
        import pybullet as p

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
        img, depth, _ = self._raw(eye, target)
        if self._floor_rgb is not None and self._floor_mask is not None:
            img = img.copy()
            img[(depth >= 1.0) & self._floor_mask] = self._floor_rgb
        if rng is not None and s.pixel_noise > 0:
            noisy = img.astype(np.float32) + rng.normal(0.0, s.pixel_noise, img.shape).astype(np.float32)
            img = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        return np.ascontiguousarray(img)

    def frame(self, tick: int, snap: Snapshot, every: int, episode: int, sim_time: float) -> m.CameraFrame:
        """The frame of ``tick`` showing ``snap`` (or dropped), its noise seeded by (seed, the world's seed, tick)."""
        s = self.spec
        # seeded by the world's seed, not the episode number: a trial's frames do not depend on the trials before
        rng = np.random.default_rng([s.seed & 0xFFFFFFFF, snap.world.seed & 0xFFFFFFFF, tick])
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


def render_offline(
    spec: CameraSpec, payloads: Sequence[bytes], control_dt: float, timing: dict[str, float] | None = None
) -> list[bytes]:
    """The frames the live camera would have published for these recorded payloads (RobotState of
    every robot, World, Clock, in recorded order), encoded as on the wire: the same frames, as a
    frame is a function of the states of its tick and the seeded noise only (module docstring).
    ``timing`` (if given) gets ``frames`` and ``frame_ms``: the mean wall time of a frame's render
    and encoding (what the live camera pays per frame)."""
    from protocols.codec import decode, encode

    from .world import RobotSpec

    msgs: list[object] = [decode(pl)[1] for pl in payloads]
    names = sorted({x.name for x in msgs if isinstance(x, m.RobotState)})
    firsts = {n: next(x for x in msgs if isinstance(x, m.RobotState) and x.name == n) for n in names}
    lanes = {n: 3 if firsts[n].x > 1.35 else (2 if firsts[n].x > 0.45 else 1) for n in names}
    renderer = Renderer(spec, [RobotSpec(n, lanes[n]) for n in names])
    every = spec.every(control_dt)
    out: list[bytes] = []
    spent = 0.0
    try:
        states: dict[tuple[int, int], dict[str, m.RobotState]] = {}
        world: m.World | None = None
        history: deque[Snapshot] = deque(maxlen=spec.latency + 1)
        episode = -1
        for x in msgs:
            if isinstance(x, m.RobotState):
                states.setdefault((x.episode, x.tick), {})[x.name] = x
            elif isinstance(x, m.World):
                world = x
            elif isinstance(x, m.Clock) and world is not None:
                st = states.pop((x.episode, x.tick), {})
                if len(st) < len(names) or world.episode != x.episode:
                    continue
                if x.episode != episode:
                    history.clear()
                    episode = x.episode
                history.append(Snapshot(x.tick, st, world))
                if x.tick % every == 0:
                    t0 = time.perf_counter()
                    frame = renderer.frame(x.tick, history[0], every, x.episode, x.sim_time)
                    spent += time.perf_counter() - t0
                    out.append(encode(frame, seq=len(out) + 1, stamp_ns=0, src="camera-offline"))
    finally:
        renderer.close()
    if timing is not None:
        timing["frames"] = len(out)
        timing["frame_ms"] = 1000.0 * spent / max(1, len(out))
    return out


def measure_cost(base: CameraSpec, sizes: Sequence[tuple[int, int]] = ((80, 60), (160, 120), (240, 180), (320, 240)),
                 n: int = 20) -> dict[str, object]:  # fmt: skip
    """Per resolution: render ms per frame, and ms and bytes per frame of each encoding, for a start
    of the default world (two robots, twelve debris) seen by ``base``'s camera."""
    import dataclasses

    from .world import RobotSpec, SimWorld, Start

    robots = [RobotSpec("expert", 3), RobotSpec("learner", 2)]
    out: dict[str, object] = {}
    with SimWorld(robots) as w:
        w.reset(0, starts=[Start("expert", 3, 6), Start("learner", 2, 5)])
        snap = Snapshot(0, {r.name: w.robot_state(r.name, 0, 1) for r in robots},
                        m.World(tick=0, sim_time=0.0, debris=w.debris_infos(), episode=1))  # fmt: skip
        for width, height in sizes:
            r = Renderer(dataclasses.replace(base, width=width, height=height), robots)
            try:
                img = r.render(snap)
                t0 = time.perf_counter()
                for _ in range(n):
                    img = r.render(snap)
                row: dict[str, float] = {"render_ms": 1000 * (time.perf_counter() - t0) / n}
                for enc in ("png", "jpeg", "rgb8"):
                    encode(img, enc)  # the first call loads the codec's plugin: not a frame's cost
                    t0 = time.perf_counter()
                    for _ in range(n):
                        data = encode(img, enc)
                    row[f"{enc}_ms"] = 1000 * (time.perf_counter() - t0) / n
                    row[f"{enc}_bytes"] = len(data)
                out[f"{width}x{height}"] = {k: round(v, 2) for k, v in row.items()}
            finally:
                r.close()
    return out


def build_parser() -> argparse.ArgumentParser:
    p = service_parser("camera", "A rendered camera: draws the world, publishes frames with calibration.")
    p.add_argument("--camera", default="overhead", help="the camera's name, its key chunk (default overhead)")
    add_camera_arguments(p)
    p.add_argument("--seed", type=int, default=0, help="seed of the camera's noise and drops")
    p.add_argument("--options", default="", help="every option at once, as JSON (the run passes this; overrides)")
    p.add_argument("--info-timeout", type=float, default=60.0, help="wait this long for sim/info (s)")
    p.add_argument(
        "--render-from",
        type=Path,
        help="offline: render the frames of recorded payloads (a msgpack array of RobotState, World and Clock"
        " payloads) into --out, with no session (apprentice bench perception)",
    )
    p.add_argument("--out", type=Path, help="with --render-from: where the frames go (a msgpack array of payloads)")
    p.add_argument("--control-dt", type=float, default=0.2, help="with --render-from: the run's control period")
    p.add_argument(
        "--cost",
        action="store_true",
        help="measure: ms per frame (render, each encoding) and bytes per frame at 80x60 .. 320x240, as JSON",
    )
    return p


def main(args: argparse.Namespace, node: Node, stop: threading.Event) -> int:
    # a bad option is a CameraError (a UsageError): one line, exit 2
    spec = spec_from_json(args.options) if args.options else spec_from_args(args, name=args.camera, seed=args.seed)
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
    from .world import RobotSpec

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


def cli(argv: Sequence[str] | None = None) -> int:
    """Parse, check the camera's options before any session opens (a bad one: one line, exit 2), run."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.options:
            spec_from_json(args.options)
        else:
            spec_from_args(args, name=args.camera, seed=args.seed)
    except CameraError as e:
        return exit_status(parser.prog, e)
    if args.render_from is not None:
        return _offline(parser.prog, args)
    if args.cost:
        import json

        print(json.dumps(measure_cost(spec_from_args(args, name=args.camera, seed=args.seed))))
        return 0
    return run_parsed("camera", parser.prog, main, args)


def _offline(prog: str, args: argparse.Namespace) -> int:
    import msgpack

    spec = spec_from_json(args.options) if args.options else spec_from_args(args, name=args.camera, seed=args.seed)
    if args.out is None:
        print(f"{prog}: error: --render-from needs --out", file=sys.stderr)
        return 2
    try:
        payloads = msgpack.unpackb(args.render_from.read_bytes())
    except (OSError, ValueError) as e:
        print(f"{prog}: error: --render-from {args.render_from}: {e}", file=sys.stderr)
        return 2
    timing: dict[str, float] = {}
    frames = render_offline(spec, payloads, args.control_dt, timing)
    args.out.write_bytes(msgpack.packb(frames))
    import json

    print(json.dumps(timing))  # render and encoding ms per frame: apprentice bench perception's cost curve
    return 0


if __name__ == "__main__":
    sys.exit(cli())
