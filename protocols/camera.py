"""A rendered camera's options: where it is, what it sees, how badly (``sim_host.camera``).

One home for the options, their defaults and their checks, shared by the camera process, the
observer's ``apprentice run --observer-source camera`` and ``apprentice bench perception`` (which
may not import sim_host). Pure Python: the pinhole's intrinsics and the optical frame too.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

from .errors import UsageError
from .keys import check_chunk
from .task import WALL_X, WALL_Y

MAX_FRAME_BYTES = 4 * 1024 * 1024
"""Largest encoded frame (protocols.messages.MAX_IMAGE_BYTES)."""
FLOOR_HALF = 6.0
"""Half side of the world's floor (m; sim_host.layout.FLOOR_HALF)."""

ENCODINGS = ("png", "jpeg", "rgb8")
DEFAULT_EYE = (0.9, 2.0, 6.0)
"""Above the middle of the arena (walls X -0.5..2.3, Y -0.5..4.5), 6 m up: a ceiling camera."""
DEFAULT_TARGET = (0.9, 2.0, 0.0)
DEFAULT_UP = (-1.0, 0.0, 0.0)
"""Image up is world -X (lane 1 at the top), so the image's long side runs along the lanes (+Y right)."""
DEFAULT_FOV = 36.0
"""Vertical field of view (deg): from 6 m up, 3.9 m across the lanes and 5.2 m along them at 4:3."""
DEFAULT_SIZE = (240, 180)
DEFAULT_RATE = 5.0
"""Frames per sim second (5 Hz: every tick at the run's control period of 0.2 s)."""
EYE_LIMIT_XY = FLOOR_HALF
EYE_LIMIT_Z = 20.0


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
    if spec.width * spec.height * 3 > MAX_FRAME_BYTES:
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
    fwd = _sub(spec.target, spec.eye)
    if _norm(fwd) < 1e-6:
        raise CameraError("--eye and --target are the same point")
    if _norm(_cross(fwd, spec.up)) < 1e-6 * _norm(fwd) * max(_norm(spec.up), 1e-12):
        raise CameraError("--up is parallel to the viewing direction (or zero)")


# ------------------------------------------------------------------ geometry (pure)


def intrinsics(width: int, height: int, fov_deg: float) -> tuple[float, ...]:
    """K, row-major, of a pinhole with vertical field of view ``fov_deg`` and square pixels; pixel
    (u, v) = (0, 0) is the top-left corner of the image (a pixel's centre is at u + 0.5)."""
    f = (height / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    return (f, 0.0, width / 2.0, 0.0, f, height / 2.0, 0.0, 0.0, 1.0)


Vec = tuple[float, float, float]


def _sub(a: Sequence[float], b: Sequence[float]) -> Vec:
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _cross(a: Sequence[float], b: Sequence[float]) -> Vec:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _norm(a: Sequence[float]) -> float:
    return math.sqrt(sum(c * c for c in a))


def _unit(a: Sequence[float]) -> Vec:
    n = _norm(a)
    return (a[0] / n, a[1] / n, a[2] / n)


def optical_rotation(eye: Sequence[float], target: Sequence[float], up: Sequence[float]) -> tuple[Vec, Vec, Vec]:
    """World-from-optical rotation as rows R[i][j] (its columns: x right, y down, z forward, in the world)."""
    z = _unit(_sub(target, eye))
    x = _unit(_cross(z, up))
    y = _cross(z, x)
    return ((x[0], y[0], z[0]), (x[1], y[1], z[1]), (x[2], y[2], z[2]))


def quaternion(rm: Sequence[Sequence[float]]) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix given as rows."""
    r = _Rows(rm)
    t = r[0, 0] + r[1, 1] + r[2, 2]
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


class _Rows:
    def __init__(self, rows: Sequence[Sequence[float]]) -> None:
        self.rows = rows

    def __getitem__(self, ij: tuple[int, int]) -> float:
        return float(self.rows[ij[0]][ij[1]])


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


def spec_to_json(spec: CameraSpec) -> str:
    """The spec as one JSON argument (``--options`` of the camera process, the run's manifest)."""
    return json.dumps({k: list(v) if isinstance(v, tuple) else v for k, v in asdict(spec).items()})


def spec_from_json(text: str) -> CameraSpec:
    """A checked spec from :func:`spec_to_json`'s text (CameraError if bad)."""
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as e:
        raise CameraError(f"--options: not JSON ({e})") from None
    if not isinstance(raw, dict):
        raise CameraError("--options: expected a JSON object of camera options")
    known = set(CameraSpec.__dataclass_fields__)
    bad = sorted(set(raw) - known)
    if bad:
        raise CameraError(f"--options: unknown camera option(s) {', '.join(bad)}")
    for k in ("eye", "target", "up"):
        if k in raw:
            v = raw[k]
            if not (isinstance(v, list) and len(v) == 3 and all(isinstance(c, int | float) for c in v)):
                raise CameraError(f"--options: {k} must be three numbers")
            raw[k] = (float(v[0]), float(v[1]), float(v[2]))
    try:
        return CameraSpec(**raw)
    except TypeError as e:
        raise CameraError(f"--options: {e}") from None
