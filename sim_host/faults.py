"""The fault consequence model: what a robot-robot contact costs.

Every contact between two robots is classified by the links that touch:

* ``arm_arm`` - an arm link (anything above the base: pan, upper arm,
  forearm, wrist, fingers) of one robot touches an arm link of the other;
* ``arm_base`` - an arm link of one touches the base (body and plates) of the
  other;
* ``base_base`` - the two bases bump.

Each class has a :class:`Consequence`, applied to **both** robots once, when
the contact begins:

``drop_held``
    the debris each robot holds is let go (``fault`` event, detail
    ``dropped``); it falls wherever it is.
``jam_s``
    both arms are jammed for this many simulated seconds (``fault`` event,
    detail ``jammed``): arm and gripper commands are ignored and the arm
    holds where it is; ``RobotState.fault = "jammed"`` and ``fault_until``
    say until when. The bases still drive.
``lock_p``
    with this probability (drawn from the episode's seeded generator) the
    robots lock up for good (``fault`` event, detail ``locked``, then one
    ``trial_end`` event): nothing they are told moves them until the next
    reset. This is the thesis's "disastrous" run.

Defaults: arm-arm contacts drop held debris, jam both arms 3 s and lock with
p = 0.25; arm-base contacts drop and jam 3 s but never lock; base bumps cost
nothing but the contact event. The model is configured with
``--faults FILE.toml`` (tables ``[arm_arm]``, ``[arm_base]``, ``[base_base]``
with keys ``drop_held``, ``jam_s``, ``lock_p``; and ``enabled = false`` at the
top level to switch it off) and ``--fault CLASS.KEY=VALUE`` overrides, e.g.
``--fault arm_arm.lock_p=0``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from protocols.errors import UsageError
from protocols.session import read_toml

CONTACT_CLASSES = ("arm_arm", "arm_base", "base_base")


class FaultConfigError(UsageError, ValueError):
    """A fault configuration that cannot be used; the message names the file and key."""


@dataclass(frozen=True, slots=True)
class Consequence:
    """What one class of contact does to both robots."""

    drop_held: bool = False
    jam_s: float = 0.0
    lock_p: float = 0.0

    def __post_init__(self) -> None:
        if not self.jam_s >= 0.0:
            raise FaultConfigError(f"jam_s={self.jam_s} must be >= 0")
        if not 0.0 <= self.lock_p <= 1.0:
            raise FaultConfigError(f"lock_p={self.lock_p} is not a probability")


@dataclass(frozen=True, slots=True)
class Decision:
    """The outcome of one contact (after the lock draw)."""

    drop_held: bool
    jam_s: float
    lock: bool


@dataclass(frozen=True, slots=True)
class FaultModel:
    arm_arm: Consequence = Consequence(drop_held=True, jam_s=3.0, lock_p=0.25)
    arm_base: Consequence = Consequence(drop_held=True, jam_s=3.0, lock_p=0.0)
    base_base: Consequence = Consequence()
    enabled: bool = True

    def consequence(self, kind: str) -> Consequence:
        if kind not in CONTACT_CLASSES:
            raise ValueError(f"unknown contact class {kind!r}")
        return getattr(self, kind)  # type: ignore[no-any-return]

    def decide(self, kind: str, rng: np.random.Generator) -> Decision:
        """The consequence of a contact of class ``kind``; draws from ``rng`` only if lock_p > 0."""
        if not self.enabled:
            return Decision(False, 0.0, False)
        c = self.consequence(kind)
        lock = bool(c.lock_p > 0.0 and rng.random() < c.lock_p)
        return Decision(c.drop_held, c.jam_s, lock)

    # ---------------------------------------------------------- configuration

    @classmethod
    def from_dict(cls, raw: dict[str, Any], *, source: str = "<dict>") -> FaultModel:
        unknown = set(raw) - {*CONTACT_CLASSES, "enabled"}
        if unknown:
            raise FaultConfigError(
                f"{source}: unknown key(s) {sorted(unknown)}; expected enabled, {', '.join(CONTACT_CLASSES)}"
            )
        m = cls()
        if "enabled" in raw:
            if not isinstance(raw["enabled"], bool):
                raise FaultConfigError(f"{source}: enabled must be true or false")
            m = replace(m, enabled=raw["enabled"])
        for kind in CONTACT_CLASSES:
            table = raw.get(kind)
            if table is None:
                continue
            if not isinstance(table, dict):
                raise FaultConfigError(f"{source}: [{kind}] must be a table")
            for key, value in table.items():
                m = m.with_value(f"{kind}.{key}", value, source=source)
        return m

    @classmethod
    def from_toml(cls, path: str | Path) -> FaultModel:
        p = Path(path)
        raw = read_toml(p, "fault file", FaultConfigError)
        return cls.from_dict(raw, source=str(p))

    def with_value(self, dotted: str, value: Any, *, source: str = "--fault") -> FaultModel:
        """A copy with ``CLASS.KEY`` set to ``value`` (a string is parsed)."""
        if dotted == "enabled":
            return replace(self, enabled=_as_bool(value, f"{source}: enabled"))
        kind, _, key = dotted.partition(".")
        if kind not in CONTACT_CLASSES:
            raise FaultConfigError(
                f"{source}: {dotted!r}: unknown contact class {kind!r}; expected {', '.join(CONTACT_CLASSES)}"
            )
        names = [f.name for f in fields(Consequence)]
        if key not in names:
            raise FaultConfigError(f"{source}: {dotted!r}: unknown key {key!r}; expected {', '.join(names)}")
        where = f"{source}: {dotted}"
        v: Any = _as_bool(value, where) if key == "drop_held" else _as_float(value, where)
        try:
            c = replace(self.consequence(kind), **{key: v})
        except FaultConfigError as e:
            raise FaultConfigError(f"{where}: {e}") from None
        return replace(self, **{kind: c})  # type: ignore[arg-type]

    def with_overrides(self, items: list[str] | None) -> FaultModel:
        """Apply ``CLASS.KEY=VALUE`` strings (command line)."""
        m = self
        for item in items or []:
            if "=" not in item:
                raise FaultConfigError(f"--fault {item!r}: expected CLASS.KEY=VALUE")
            k, v = item.split("=", 1)
            m = m.with_value(k.strip(), v.strip(), source="--fault")
        return m

    def describe(self) -> str:
        if not self.enabled:
            return "faults off"
        return "; ".join(
            f"{k}: drop={c.drop_held} jam={c.jam_s:g}s lock_p={c.lock_p:g}"
            for k in CONTACT_CLASSES
            for c in (self.consequence(k),)
        )


def _as_bool(value: Any, where: str) -> bool:
    if isinstance(value, bool):
        return value
    if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
        return value.lower() in ("true", "1", "yes")
    raise FaultConfigError(f"{where}: {value!r} is not true or false")


def _as_float(value: Any, where: str) -> float:
    if isinstance(value, bool):
        raise FaultConfigError(f"{where}: {value!r} is not a number")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise FaultConfigError(f"{where}: {value!r} is not a number") from None


def contact_class(a_is_arm: bool, b_is_arm: bool) -> str:
    """Class of a contact between a link of one robot and a link of the other."""
    if a_is_arm and b_is_arm:
        return "arm_arm"
    if a_is_arm or b_is_arm:
        return "arm_base"
    return "base_base"


def worst_class(classes: set[str]) -> str:
    """The most consequential class among those touching at once."""
    for k in CONTACT_CLASSES:
        if k in classes:
            return k
    raise ValueError("no contact classes")
