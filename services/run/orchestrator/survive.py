"""What lets a run survive a failure (issue 25, docs/resilience.md): the lease its sessions use, the
trial it abandons and redoes, and the files that let ``apprentice run --resume DIR`` go on after its
orchestrator died.

In the output directory:

* ``run.json``: the options that decide a run's results (:func:`run_options`) and the command
  line; a resume with other options is refused (:func:`check_resume`);
* ``trials/trial_NNNN.msgpack``: each finished trial's record, written atomically when the trial
  ends (a temporary file, fsync, rename); a resume reads them back and runs only the rest;
* ``redone.jsonl``: one line per redone trial (trial, service, reason), flushed and fsynced when
  the trial is abandoned: metrics.json's ``redone``;
* ``progress.json``: the trials under way, so that a resume knows which one the dead orchestrator
  cut short (it is redone, and said so in ``redone`` with service ``orchestrator``).
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import os
import shlex
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

import msgspec

from protocols.errors import Failure
from protocols.service import UsageError
from protocols.session import Settings
from services.nodes.recorder.repair import TMP_SUFFIX, parts_of, repair_parts, repairs_of
from services.run.launcher.runtime import zenoh_setting

if TYPE_CHECKING:
    from services.run.launcher import Incident, Launcher

log = logging.getLogger("apprentice.run")
R = TypeVar("R")

LEASE_MS = 1500
"""zenoh's ``transport/link/tx/lease`` for every session of a run (zenoh's default: 10000 ms): a
session that sends nothing for this long (a frozen process, a cut link) is dropped and its tokens
vanish; the launcher then kills the process and the run redoes the trial."""
KEEP_ALIVE = 4
"""zenoh's ``transport/link/tx/keep_alive``: keep-alive messages per lease (one every 375 ms)."""

TICK_TIMEOUT_S = 2.0
"""The lockstep's ``tick_timeout`` (sim_host.host.HostOptions): a controller or observer that has not
answered a tick within this many wall seconds has missed it; the run then kills and restarts it."""

RUN_FILE = "run.json"
TRIALS_DIR = "trials"
REDONE_FILE = "redone.jsonl"
PROGRESS_FILE = "progress.json"
RESULT_KEYS = (
    *("seed", "trials", "phase", "n_debris", "sampler", "episodes", "tie", "active", "expert_weights"),
    *("control_dt", "physics_dt", "expert_limit_s", "team_limit_s", "settle_s", "idle_end_s", "table42_seeds"),
    *("observer_source", "camera"),
)
"""The run options a resume must share with the run it continues (:func:`run_options`)."""


def leased(settings: Settings) -> Settings:
    """``settings`` with the run's lease (:data:`LEASE_MS`, :data:`KEEP_ALIVE`) unless the deploy sets
    its own (``--cfg transport/link/tx/lease:3000``, or ``[zenoh.transport.link.tx] lease = 3000``).
    The launcher carries them into per-role deploys that set none (``with_liveness``)."""
    extra = copy.deepcopy(settings.passthrough)  # zenoh_config_json merges flat keys into its tables
    for key, value in (("transport/link/tx/lease", LEASE_MS), ("transport/link/tx/keep_alive", KEEP_ALIVE)):
        if zenoh_setting(extra, key) is None:
            extra[key] = value
    return replace(settings, passthrough=extra)


class TrialAbandoned(Failure, RuntimeError):
    """A service of the stack failed mid-trial and is being restarted: the trial is abandoned and redone."""

    def __init__(self, service: str, reason: str) -> None:
        super().__init__(f"{service}: {reason}")
        self.service = service
        self.reason = reason

    @classmethod
    def of(cls, incident: Incident) -> TrialAbandoned:
        return cls(incident.service, incident.reason)


@dataclass(frozen=True)
class Redo:
    """A trial that was abandoned and redone: metrics.json's ``redone`` entries."""

    trial: int
    service: str
    reason: str

    def as_json(self) -> dict[str, Any]:
        return {"trial": self.trial, "service": self.service, "reason": self.reason}


# ---------------------------------------------------------------- run.json and resume


def run_options(cfg: Any) -> dict[str, Any]:
    """The options of ``cfg`` (a RunConfig) that decide its results, as JSON values."""
    out: dict[str, Any] = {}
    for k in RESULT_KEYS:
        v = getattr(cfg, k)
        out[k] = [float(x) for x in v] if k == "expert_weights" else v
    team = getattr(cfg, "team_spec", None)  # --team, where a run has one
    if team is not None:
        out["team"] = str(team)
    return out


def write_run_file(out: Path, cfg: Any, argv: Iterable[str] | None = None) -> None:
    """``run.json``: the run's options and its command line (atomically)."""
    doc = {"options": run_options(cfg), "argv": list(argv if argv is not None else sys.argv)}
    _atomic_write(out / RUN_FILE, json.dumps(doc, indent=1).encode())


def check_resume(out: Path, cfg: Any) -> None:
    """Refuse (UsageError, one line) a resume (``cfg.resume``) of ``out`` with options other than its run's."""
    if not getattr(cfg, "resume", False):
        return
    path = out / RUN_FILE
    try:
        doc = json.loads(path.read_text())
        old = doc["options"]
    except FileNotFoundError:
        raise UsageError(
            f"--resume {out}: no {RUN_FILE} there (not the output directory of an apprentice run)"
        ) from None
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise UsageError(f"--resume {out}: {path} is unreadable ({e})") from None
    new = run_options(cfg)
    for k in sorted(set(old) | set(new)):
        if old.get(k) != new.get(k):
            was = " ".join(shlex.quote(a) for a in doc.get("argv", [])) or "?"
            raise UsageError(
                f"--resume {out}: option {k} is {_show(new.get(k))}, the run's was {_show(old.get(k))} "
                f"(give the run's options: {was})"
            )


def _show(v: Any) -> str:
    if isinstance(v, list):
        return ",".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v)
    return "unset" if v is None else str(v)


# ---------------------------------------------------------------- trial records


def _enc_hook(obj: Any) -> Any:
    item = getattr(obj, "item", None)  # numpy scalars
    if callable(item):
        return item()
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    raise NotImplementedError(f"cannot store {type(obj).__name__}")


_ENCODER = msgspec.msgpack.Encoder(enc_hook=_enc_hook)


def trial_path(out: Path, trial: int) -> Path:
    return out / TRIALS_DIR / f"trial_{trial:04d}.msgpack"


def save_trial(out: Path, record: Any) -> None:
    """Write one finished trial's record (a TrialRecord) atomically."""
    _atomic_write(trial_path(out, record.trial), _ENCODER.encode(record))


def load_trials(out: Path, record_type: type, trials: int) -> dict[int, Any]:
    """The finished trials' records of ``out`` (trial -> record), of trials ``0 .. trials-1``; a file
    that does not decode is a UsageError naming it."""
    found: dict[int, Any] = {}
    dec: msgspec.msgpack.Decoder[Any] = msgspec.msgpack.Decoder(record_type)
    for t in range(trials):
        p = trial_path(out, t)
        if not p.exists():
            continue
        try:
            rec = dec.decode(p.read_bytes())
        except (OSError, msgspec.DecodeError, msgspec.ValidationError) as e:
            raise UsageError(f"--resume {out}: {p} does not decode ({e})") from None
        found[t] = rec
    return found


# ---------------------------------------------------------------- redone and progress


def note_redo(out: Path, redo: Redo) -> None:
    """Append ``redo`` to ``redone.jsonl`` (flushed and fsynced: a kill -9 after this keeps it)."""
    with open(out / REDONE_FILE, "a") as f:
        f.write(json.dumps(redo.as_json()) + "\n")
        f.flush()
        os.fsync(f.fileno())


def read_redone(out: Path) -> list[Redo]:
    """The redone trials ``redone.jsonl`` lists (a torn last line is left out)."""
    out_list: list[Redo] = []
    with contextlib.suppress(FileNotFoundError):
        for line in (out / REDONE_FILE).read_text().splitlines():
            with contextlib.suppress(ValueError, KeyError, TypeError):
                d = json.loads(line)
                out_list.append(Redo(int(d["trial"]), str(d["service"]), str(d["reason"])))
    return out_list


class Progress:
    """``progress.json``: the trials under way and the newest sim episode any stack used (a resumed
    run's sims continue the numbering, so that a recording never names one episode twice). Shared
    by the stacks of a run; every change is written atomically."""

    def __init__(self, out: Path, episode: int = 0) -> None:
        self.out = out
        self.under_way: set[int] = set()
        self.episode = episode
        self._lock = threading.Lock()

    def start(self, trial: int) -> None:
        with self._lock:
            self.under_way.add(trial)
            self._write()

    def end(self, trial: int) -> None:
        with self._lock:
            self.under_way.discard(trial)
            self._write()

    def saw_episode(self, episode: int) -> None:
        with self._lock:
            if episode > self.episode:
                self.episode = episode
                self._write()

    def _write(self) -> None:
        doc = {"under_way": sorted(self.under_way), "episode": self.episode}
        _atomic_write(self.out / PROGRESS_FILE, json.dumps(doc).encode())


def read_progress(out: Path) -> list[int]:
    """The trials under way when ``progress.json`` was last written."""
    try:
        return [int(t) for t in json.loads((out / PROGRESS_FILE).read_text())["under_way"]]
    except (OSError, ValueError, KeyError, TypeError):
        return []


def read_episode(out: Path) -> int:
    """The newest sim episode ``progress.json`` names (0: none)."""
    try:
        return int(json.loads((out / PROGRESS_FILE).read_text())["episode"])
    except (OSError, ValueError, KeyError, TypeError):
        return 0


class Guard:
    """A stack's watch over its launcher's incidents: :meth:`check` raises :class:`TrialAbandoned` once
    per new failure of a service (one that the launcher respawns; one past its restart limit ends the
    launch, which the caller's own check reports first), and turns a participant that missed lockstep
    ticks (``stalled``) into a failure of its service."""

    def __init__(self, launcher: Launcher) -> None:
        self.launcher = launcher
        self.seen = len(launcher.incidents)
        self._stalls = 0
        self._episode = -1
        self._settled_episode = 0

    def check(self, stalled: list[str] | None = None, episode: int = -1) -> None:
        incidents = self.launcher.incidents
        if len(incidents) > self.seen:
            self.seen = len(incidents)
            raise TrialAbandoned.of(incidents[-1])
        if stalled is None or episode <= self._settled_episode:  # an abandoned attempt's late reports
            return
        if episode != self._episode:
            self._episode, self._stalls = episode, 0
        names = set(self.launcher.manifest.names)
        for entry in stalled[self._stalls :]:
            who, _, detail = entry.partition(": ")
            if who in names:
                self.launcher.fail(who, f"stopped answering the lockstep ({detail}, within {TICK_TIMEOUT_S:g} s)")
        self._stalls = len(stalled)

    def accept(self, rec: R, wait_s: float = 5.0) -> R:
        """``rec`` (a finished trial's TrialRecord) if no participant missed a lockstep tick in one of its
        phases; else the service that did is failed (killed, respawned) and :class:`TrialAbandoned` is
        raised, so that the trial is redone rather than kept with a robot held still.

        :meth:`check` runs while the trial waits and queries; a participant that hangs in a phase's last
        ticks (the settle time, say) is reported in the sim's events of the tick after, and the phase
        may be over before any check sees them: the final PhaseResult has them (``stalled``). Waits up to
        ``wait_s`` for the launcher's incident, so that the redo waits for the respawn."""
        stalled: list[tuple[str, str]] = []
        for phase in (getattr(rec, "expert", None), getattr(rec, "team", None)):
            if phase is None or not phase.stalled or phase.episode <= self._settled_episode:
                continue
            self.check(list(phase.stalled), phase.episode)  # fails the service unless done already
            stalled += [entry.partition(": ")[::2] for entry in phase.stalled]
        names = set(self.launcher.manifest.names)
        stalled = [(who, detail) for who, detail in stalled if who in names]
        if not stalled:
            return rec
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            self.check()  # raises TrialAbandoned once the failure is the launcher's incident
            time.sleep(0.05)
        who, detail = stalled[0]
        raise TrialAbandoned(who, f"stopped answering the lockstep ({detail}, within {TICK_TIMEOUT_S:g} s)")

    def settle(self, episode: int = 0) -> None:
        """Forget what happened so far (the stack is whole again), and what episodes up to ``episode``
        (an abandoned attempt's) still report."""
        self.seen = len(self.launcher.incidents)
        self._settled_episode = max(self._settled_episode, episode)


class _Driver(Protocol):
    """What :func:`recover` needs of an Experiment."""

    def control(self, command: str) -> Any: ...
    def phase(self, trial: int, phase: str, status: str, episode: int = 0, detail: str = "") -> None: ...


def recover(
    exp: _Driver,
    guard: Guard,
    trial: int,
    episodes: list[tuple[str, int]],
    err: TrialAbandoned,
    wait_whole: Callable[[], None],
    out: Path,
) -> Redo:
    """Abandon ``trial`` after ``err``: note the redo (``redone.jsonl``), pause the clock (a sim that
    survived runs on), wait until the stack is whole again (``wait_whole``: every service ready; it
    raises when a service is past its restart limit), then mark the abandoned attempt in the run's
    messages - each of its phases' episodes ``failed``, and the trial ``failed`` - so that the
    recording says what replay and offline IRL must leave out. Returns the redo's record."""
    redo = Redo(trial, err.service, err.reason)
    note_redo(out, redo)
    log.warning(
        "trial %d abandoned: %s failed (%s); redoing it once the stack is whole", trial, err.service, err.reason
    )
    with contextlib.suppress(Exception):  # the sim may be the one that died
        exp.control("pause")
    wait_whole()
    guard.settle(max((ep for _, ep in episodes), default=0))
    detail = f"abandoned: {err.service} failed ({err.reason}); the trial is redone"
    for phase, ep in episodes:
        exp.phase(trial, phase, "failed", ep, detail)
    exp.phase(trial, "trial", "failed", 0, detail)
    return redo


def mark_cut_short(exp: _Driver, trials: Iterable[int]) -> None:
    """A resumed run: the trials its dead orchestrator cut short are marked abandoned in the recording."""
    for t in trials:
        exp.phase(
            t, "trial", "failed", 0, "abandoned: the orchestrator ended mid-trial; the trial is redone (--resume)"
        )


def clear_run_files(out: Path) -> None:
    """A fresh (not resumed) run in ``out``: an earlier run's trial records and redo notes go."""
    for p in (out / TRIALS_DIR).glob("trial_*.msgpack"):
        p.unlink(missing_ok=True)
    for name in (REDONE_FILE, PROGRESS_FILE, RUN_FILE):
        (out / name).unlink(missing_ok=True)


def clear_recordings(out: Path, recording: str) -> None:
    """A fresh run: an earlier run's recording and its restarted recorders' parts (``<stem>.rN.mcap``)
    go, so that the recorder's ``--keep-existing`` names only this run's parts."""
    stem, suffix = os.path.splitext(recording)
    (out / recording).unlink(missing_ok=True)
    for p in out.glob(f"{stem}.r*{suffix}"):
        if p.name[len(stem) + 2 : -len(suffix) or None].isdigit():
            p.unlink(missing_ok=True)
    for p in out.glob(f"{stem}*{suffix}{TMP_SUFFIX}"):  # a repair cut short
        p.unlink(missing_ok=True)


def repair_recordings(out: Path, recording: str) -> list[dict[str, Any]]:
    """The run's recording parts (``recording.mcap``, ``recording.rN.mcap``) that lack their MCAP footer
    (a recorder killed with SIGKILL, and none restarted after it to repair them), rewritten complete and
    indexed (services/nodes/recorder/repair.py); one entry per part repaired (path, messages recovered,
    bytes, why it was cut), for metrics.json. Meant for the run's end; a restarted recorder does the
    same for its predecessors' parts while it records."""
    return [r.as_json() for r in repair_parts(parts_of(out / recording), by="orchestrator")]


def recording_repairs(out: Path, recording: str) -> list[dict[str, str]]:
    """What the ``apprentice.repair`` records of the run's recording parts say (the part's file name
    added): which parts were repaired, by whom, and how many messages were recovered."""
    found = []
    for p in parts_of(out / recording):
        rec = repairs_of(p)
        if rec is not None:
            found.append({"part": p.name, **rec})
    return found


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    with contextlib.suppress(OSError):
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
