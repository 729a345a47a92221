"""``apprentice bench repro``: same seed, same run (issue 15).

Runs ``apprentice run`` (its defaults: the tie of the sampler) three times in this process, each
a launch of its own:

* **first**: ``--trials N --seed S``;
* **second**: the same trials again, with a CPU hog beside them (``--hogs`` busy-loop child
  processes, each bounded in time and ended on every exit path) and ``--stacks-second`` stacks;
* **alone**: trial ``--alone`` by itself (``--trials 1 --seed S+alone``).

With ``--idle-expert`` the expert is one that stops early (weights :data:`IDLE_EXPERT`: one
delivery, then it stands still with debris left), so that its phases end ``idle``: by the sim's
``idle_end`` rule, at a tick of the simulation (sim_host/idle.py), which this compares too.

and compares digests of what they produced:

* ``first_vs_second``: every trial of the two launches;
* ``alone_vs_first``: trial ``--alone`` of the first launch against the alone launch.

Per trial, the digest covers metrics.json (the trial's entry of every per-trial list, without
wall-time fields) and the recording: for each recorded key, every message of the trial decoded
and normalised - the codec header (sequence number, send stamp, publisher id) and wall-clock
fields (``wall_s``, ``rtf``, the ``wall_s`` and ``rtf`` entries of a TrialResult) dropped, the
launch's counters made relative to the trial (``episode`` as its offset from the trial's first
sim episode, ``trial`` left out: a trial's episodes are numbered by the launch that runs it) -
and hashed in order. A message belongs to the trial of its ``trial`` field, else of its sim
``episode`` (the orchestrator's ``run/phase`` messages say which episodes each trial ran), else
(a ``RobotCmd``, the planner's counts) of the trial of the message received before it.

``--json`` prints ``identical`` (true only if every comparison is) and ``comparisons``, a list
of ``{name, identical, first_difference}``; ``first_difference`` names the trial and either the
metric or the recorded key, with the message's index, tick and sim time, of the earliest
difference (by sim episode and tick), or is null.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from protocols.camera import add_camera_arguments
from protocols.codec import decode
from protocols.errors import ProtocolError
from protocols.service import UsageError
from protocols.session import add_arguments as add_zenoh_arguments
from protocols.session import settings_from_args
from services.nodes.planner.bayes import TIES
from services.nodes.planner.pipeline import default_tie
from services.nodes.recorder.reader import iter_messages
from services.run import procs
from services.run.orchestrator.cli import _camera_options
from services.run.orchestrator.config import RunConfig, stack_config
from services.run.orchestrator.experiment import run_experiment

from .common import emit

WALL_FIELDS = frozenset({"wall_s", "rtf", "best_response_s"})
"""Fields (of messages and of metrics.json) that measure wall time, not the simulation."""
RUN_LISTS = frozenset({"seeds", "trial_wall_s", "observer_match_pct"})
"""Top-level per-trial lists of metrics.json."""


IDLE_EXPERT = (5.0, 5.0, -5.0, -5.0, -0.5)
"""An expert that stops early: one delivery, then idle with debris left (tests/test_other_experts.py's STOP)."""


def is_wall(name: str) -> bool:
    return name in WALL_FIELDS or "wall" in name or name.endswith("_rtf")


# ---------------------------------------------------------------- metrics


def trial_metrics(metrics: dict[str, Any], index: int) -> dict[str, Any]:
    """Trial ``index``'s entries of metrics.json's per-trial lists, wall-time fields left out."""
    out: dict[str, Any] = {}
    for name in sorted(RUN_LISTS - {"trial_wall_s", "seeds"}):
        if name in metrics:
            out[name] = metrics[name][index]
    for section in ("expert", "irl", "team", "bayes_adaptive"):
        sec = metrics.get(section)
        if not isinstance(sec, dict):
            continue
        for name, value in sorted(sec.items()):
            if is_wall(name) or not isinstance(value, list):
                continue
            if section == "bayes_adaptive" and not name.startswith("per_trial_"):
                continue  # table 4.2's columns: a function of the run's configuration, not of a trial
            out[f"{section}.{name}"] = value[index]
    return out


# ---------------------------------------------------------------- recordings


def plain(value: Any) -> Any:
    """A decoded message as JSON-able data: messages (msgspec Structs or dataclasses) as dicts,
    tuples as lists, bytes as hex."""
    names = getattr(value, "__struct_fields__", None)  # a msgspec Struct
    if names is not None:
        return {n: plain(getattr(value, n)) for n in names}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (tuple, list)):
        return [plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, bytes):
        return value.hex()
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    return value


def normalise(d: dict[str, Any], first_episode: int) -> dict[str, Any]:
    """Without wall-clock fields (at any depth) and the launch's counters (module docstring)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if is_wall(k) or k == "trial":
            continue
        if k == "episode" and isinstance(v, int) and v > 0:
            v = v - first_episode
        elif isinstance(v, dict):
            v = normalise(v, first_episode)
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            v = [normalise(x, first_episode) for x in v]
        out[k] = v
    return out


@dataclass
class KeyLog:
    """One recorded key of one trial: its normalised messages in order."""

    messages: list[str] = field(default_factory=list)
    where: list[tuple[int, int, float]] = field(default_factory=list)
    """(relative episode, tick, sim time) of each message (-1 where it has none)."""

    def digest(self) -> str:
        h = hashlib.sha256()
        for msg in self.messages:
            h.update(msg.encode())
            h.update(b"\n")
        return h.hexdigest()


@dataclass
class TrialLog:
    keys: dict[str, KeyLog] = field(default_factory=dict)
    first_episode: int = 0
    malformed: int = 0


def _decoded(paths: Iterable[Path]) -> Iterator[tuple[str, Any]]:
    for path in paths:
        for msg in iter_messages(path):
            obj: Any
            try:
                _, obj = decode(msg.data, None, key=msg.key)
            except ProtocolError:
                yield msg.key, None
                continue
            yield msg.key, obj


def trial_logs(paths: Iterable[Path], namespace: str, first_trial: int = 0) -> dict[int, TrialLog]:
    """Every trial's recorded keys (module docstring), by trial index (``first_trial`` added, for a
    launch whose trial 0 is trial ``first_trial`` of another)."""
    paths = list(paths)
    prefix = namespace + "/"
    episode_trial, abandoned = _episodes(paths)
    first_ep: dict[int, int] = {}
    for ep, t in episode_trial.items():
        first_ep[t] = min(ep, first_ep.get(t, ep))
    logs: dict[int, TrialLog] = {}
    current: int | None = None
    deferred: list[tuple[str, Any]] = []
    for key, obj in _decoded(paths):
        if _of_abandoned(obj, abandoned):  # what an abandoned attempt left is not its trial's
            if _abandons(obj):
                logs.pop(obj.trial + first_trial, None)
            current, deferred = None, []
            continue
        trial = _named_trial(obj, episode_trial)
        if trial is None and (deferred or (type(obj).__name__ == "RobotCmd" and obj.tick == 0)):
            # an answer to an episode's first tick: the recorder may log it just before that tick's
            # Clock (another subscription's thread), so it is of the trial of the next message that names
            # one; and so is every unnamed message after it until then (a loaded recorder may log the
            # answer to tick 1 before tick 1's Clock too), in the order recorded
            deferred.append((key, obj))
            continue
        if trial is not None:
            for dkey, dobj in deferred:
                _add(logs, trial + first_trial, first_ep.get(trial, 0), dkey, dobj, prefix)
            deferred = []
        if trial is None:
            trial = current
        if trial is None:
            continue  # before the first trial (the simulator's start-up snapshot), or of an abandoned attempt
        current = trial
        _add(logs, trial + first_trial, first_ep.get(trial, 0), key, obj, prefix)
    if current is not None:
        for dkey, dobj in deferred:
            _add(logs, current + first_trial, first_ep.get(current, 0), dkey, dobj, prefix)
    return logs


def _episodes(paths: list[Path]) -> tuple[dict[int, int], set[int]]:
    """Which sim episodes each trial ran (run/phase), and those of abandoned attempts, left out: a
    trial that a failure cut short is marked ``run/phase`` trial failed before its redo, and every
    episode it had run by then is abandoned."""
    episode_trial: dict[int, int] = {}
    abandoned: set[int] = set()
    for _key, obj in _decoded(paths):
        if type(obj).__name__ != "RunPhase":
            continue
        if _abandons(obj):
            abandoned |= {ep for ep, t in episode_trial.items() if t == obj.trial}
            episode_trial = {ep: t for ep, t in episode_trial.items() if t != obj.trial}
        elif obj.status == "failed" and obj.episode > 0:
            abandoned.add(obj.episode)
        elif obj.episode > 0 and obj.episode not in abandoned:
            episode_trial.setdefault(obj.episode, obj.trial)
    return episode_trial, abandoned


def _of_abandoned(obj: Any, abandoned: set[int]) -> bool:
    """Whether ``obj`` is an abandoned attempt's: a message of one of its episodes, or a mark of one."""
    if obj is None:
        return False
    failed_phase = type(obj).__name__ == "RunPhase" and obj.status == "failed"
    return failed_phase or getattr(obj, "episode", 0) in abandoned


def _abandons(obj: Any) -> bool:
    """Whether ``obj`` is the orchestrator's mark of an abandoned trial (``run/phase`` trial failed)."""
    return type(obj).__name__ == "RunPhase" and obj.phase == "trial" and obj.status == "failed"


def _named_trial(obj: Any, episode_trial: dict[int, int]) -> int | None:
    """The trial a message names: its ``trial`` field, else that of its sim ``episode``."""
    if obj is None:
        return None
    if hasattr(obj, "trial"):
        return int(obj.trial)
    ep = getattr(obj, "episode", 0)
    return episode_trial[ep] if ep in episode_trial else None


def _add(logs: dict[int, TrialLog], index: int, first_episode: int, key: str, obj: Any, prefix: str) -> None:
    """Append one recorded message to trial ``index``'s log of its key."""
    log = logs.setdefault(index, TrialLog(first_episode=first_episode))
    k = key[len(prefix) :] if key.startswith(prefix) else key
    kl = log.keys.setdefault(k, KeyLog())
    if obj is None:
        log.malformed += 1
        kl.messages.append("<malformed>")
        kl.where.append((-1, -1, -1.0))
        return
    d = normalise(plain(obj), log.first_episode)
    d["_type"] = type(obj).__name__
    kl.messages.append(json.dumps(d, sort_keys=True, separators=(",", ":")))
    kl.where.append((int(d.get("episode", -1)), int(d.get("tick", -1)), float(d.get("sim_time", -1.0))))


# ---------------------------------------------------------------- comparing


def _first_key_difference(a: TrialLog, b: TrialLog) -> dict[str, Any] | None:
    best: tuple[tuple[int, int], dict[str, Any]] | None = None
    for key in sorted(set(a.keys) | set(b.keys)):
        ka, kb = a.keys.get(key, KeyLog()), b.keys.get(key, KeyLog())
        if ka.messages == kb.messages:
            continue
        i = next(
            (j for j, (x, y) in enumerate(zip(ka.messages, kb.messages, strict=False)) if x != y),
            min(len(ka.messages), len(kb.messages)),
        )
        src = ka if i < len(ka.messages) else kb
        ep, tick, sim_time = src.where[i]
        diff: dict[str, Any] = {
            "key": key,
            "index": i,
            "episode": ep,
            "tick": tick,
            "sim_time": sim_time,
            "messages": [len(ka.messages), len(kb.messages)],
        }
        if i < len(ka.messages) and i < len(kb.messages):
            x, y = json.loads(ka.messages[i]), json.loads(kb.messages[i])
            fields = sorted(f for f in set(x) | set(y) if x.get(f) != y.get(f))
            diff["fields"] = {f: [_short(x.get(f)), _short(y.get(f))] for f in fields[:4]}
        rank = (ep if ep >= 0 else 1 << 30, tick if tick >= 0 else 1 << 30)
        if best is None or rank < best[0]:
            best = (rank, diff)
    return best[1] if best is not None else None


def _short(v: Any) -> Any:
    text = json.dumps(v)
    return v if len(text) <= 200 else text[:200] + "..."


@dataclass
class Launch:
    """What one launch produced."""

    name: str
    metrics: dict[str, Any]
    logs: dict[int, TrialLog]
    first_trial: int
    wall_s: float = 0.0

    def trials(self) -> list[int]:
        return [self.first_trial + i for i in range(int(self.metrics.get("trials", 0)))]

    def trial_metrics(self, trial: int) -> dict[str, Any]:
        return trial_metrics(self.metrics, trial - self.first_trial)


def compare(name: str, a: Launch, b: Launch, trials: Iterable[int]) -> dict[str, Any]:
    """``{name, identical, first_difference, ...}`` of ``trials`` in two launches."""
    first: dict[str, Any] | None = None
    digests: dict[str, list[str]] = {}
    n_keys = 0
    for t in trials:
        ma, mb = a.trial_metrics(t), b.trial_metrics(t)
        da = _digest(json.dumps(ma, sort_keys=True))
        db = _digest(json.dumps(mb, sort_keys=True))
        la, lb = a.logs.get(t, TrialLog()), b.logs.get(t, TrialLog())
        ka = {k: v.digest() for k, v in la.keys.items()}
        kb = {k: v.digest() for k, v in lb.keys.items()}
        n_keys = max(n_keys, len(ka), len(kb))
        digests[f"trial {t}"] = [
            _digest(da + json.dumps(ka, sort_keys=True)),
            _digest(db + json.dumps(kb, sort_keys=True)),
        ]
        if first is not None:
            continue
        met = [m for m in sorted(set(ma) | set(mb)) if ma.get(m) != mb.get(m)]
        if not ka or not kb:
            first = {"trial": t, "key": "", "detail": f"nothing recorded in {a.name if not ka else b.name}"}
        elif ka != kb:
            first = {"trial": t, **(_first_key_difference(la, lb) or {})}
        elif met:
            first = {"trial": t, "metric": met[0], "values": [_short(ma.get(met[0])), _short(mb.get(met[0]))]}
        if first is not None and met:
            first["metrics"] = met[:8]
    return {
        "name": name,
        "identical": first is None,
        "first_difference": first,
        "launches": [a.name, b.name],
        "trials": list(trials),
        "keys_compared": n_keys,
        "digests": digests,
    }


def _digest(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# ---------------------------------------------------------------- running


@contextmanager
def cpu_hogs(n: int, seconds: float) -> Iterator[list[int]]:
    """``n`` busy-loop child processes, each ending by itself after ``seconds`` and ended (with its
    process group) when the block exits, whatever the exit; yields their pids."""
    code = f"import time\nt = time.monotonic() + {float(seconds)!r}\nwhile time.monotonic() < t:\n    pass\n"
    hogs = []
    try:
        for _ in range(n):
            hogs.append(procs.spawn([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        yield [p.pid for p in hogs]
    finally:
        for p in hogs:
            procs.stop(p, sigint_s=0.5, sigterm_s=1.0)


def launch(name: str, cfg: RunConfig, first_trial: int = 0) -> Launch:
    t0 = time.monotonic()
    metrics = run_experiment(cfg)
    wall = time.monotonic() - t0
    logs: dict[int, TrialLog] = {}
    for k in range(min(cfg.stacks, cfg.trials)):  # each stack records its trials under its own namespace
        sk = stack_config(cfg, k)
        path = cfg.out / sk.recording
        if path.exists():
            logs.update(trial_logs([path], sk.settings.namespace, first_trial))
    return Launch(name, metrics, logs, first_trial, wall)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trials", type=int, default=6, help="trials of the two full launches (default 6)")
    p.add_argument("--seed", type=int, default=0, help="seed of trial 0 (default 0)")
    p.add_argument(
        "--alone", type=int, default=None, help="the trial run again alone (default 4, or the last of fewer trials)"
    )
    p.add_argument("--sampler", choices=("abstract", "physics"), default="abstract")
    p.add_argument(
        "--tie", choices=TIES, default=None, help="cells sharing a Dirichlet (default: apprentice run's, by sampler)"
    )
    p.add_argument("--n-debris", type=int, default=12, help="debris on the table (default 12)")
    p.add_argument("--episodes", type=int, default=1000, help="sampled episodes per trial (default 1000)")
    p.add_argument("--workers", type=int, default=2, help="sandbox workers of the physics sampler (default 2)")
    p.add_argument("--hogs", type=int, default=1, help="busy-loop processes beside the second launch (default 1)")
    p.add_argument("--hog-limit", type=float, default=3600.0, help="a hog ends by itself after this many s")
    p.add_argument("--stacks-second", type=int, default=1, help="stacks of the second launch (default 1)")
    p.add_argument("--table42-seeds", type=int, default=1, help="seeds of table 4.2 in each launch (default 1)")
    p.add_argument("--hub", default="tcp/127.0.0.1:7487", help="endpoint the launches' services meet at")
    p.add_argument("--out", type=Path, default=None, help="keep the launches' outputs here (default: a temp dir)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bars")
    p.add_argument(
        "--idle-expert",
        action="store_true",
        help=f"an expert that stops early (weights {','.join(f'{w:g}' for w in IDLE_EXPERT)}): its phases end idle",
    )
    p.add_argument(
        "--observer-source",
        choices=("state", "camera"),
        default="state",
        help="what the observer sees, as apprentice run's (default state; camera: docs/camera.md)",
    )
    add_camera_arguments(p, "camera-")
    add_zenoh_arguments(p)


def check(args: argparse.Namespace) -> None:
    if args.trials < 1:
        raise UsageError("--trials must be >= 1")
    if args.alone is None:
        args.alone = min(4, args.trials - 1)  # --seed 4 --trials 1 against trial 4 of --seed 0 --trials 6
    if not 0 <= args.alone < args.trials:
        raise UsageError(f"--alone {args.alone}: must be a trial of the launch, 0..{args.trials - 1}")
    if args.hogs < 0 or args.hog_limit <= 0:
        raise UsageError("--hogs must be >= 0 and --hog-limit > 0")
    if not 1 <= args.stacks_second <= 8:
        raise UsageError("--stacks-second must be in 1..8")
    if args.n_debris < 1 or args.episodes < 1:
        raise UsageError("--n-debris and --episodes must be >= 1")
    _camera_options(args)  # a bad camera option: one line, exit 2, before any launch


def run(args: argparse.Namespace) -> int:
    check(args)
    with tempfile.TemporaryDirectory(prefix="apprentice-bench-repro-") as tmp:
        base = args.out or Path(tmp)
        cfg = RunConfig(
            out=base / "first",
            trials=args.trials,
            seed=args.seed,
            sampler=args.sampler,
            tie=args.tie or default_tie(args.sampler),  # apprentice run's defaults: its trials are the ones compared
            n_debris=args.n_debris,
            episodes=args.episodes,
            workers=args.workers,
            hub=args.hub,
            progress=args.progress and not args.json,
            table42_seeds=args.table42_seeds,
            settings=settings_from_args(args),
        )
        if args.idle_expert:
            cfg = replace(cfg, expert_weights=IDLE_EXPERT)
        if args.observer_source == "camera":
            cfg = replace(cfg, observer_source="camera", camera=_camera_options(args))
        first = launch("first", cfg)
        with cpu_hogs(args.hogs, args.hog_limit) as hogs:
            second = launch("second", replace(cfg, out=base / "second", stacks=args.stacks_second))
        alone = launch(
            "alone",
            replace(cfg, out=base / "alone", trials=1, seed=args.seed + args.alone),
            first_trial=args.alone,
        )
        comparisons = [
            compare("first_vs_second", first, second, first.trials()),
            compare("alone_vs_first", alone, first, [args.alone]),
        ]
    figures = {
        "identical": all(c["identical"] for c in comparisons),
        "comparisons": comparisons,
        "trials": args.trials,
        "seed": args.seed,
        "alone": args.alone,
        "sampler": args.sampler,
        "tie": args.tie or default_tie(args.sampler),
        "n_debris": args.n_debris,
        "episodes": args.episodes,
        "expert_weights": list(cfg.expert_weights),
        "observer_source": args.observer_source,
        "second": {"hogs": len(hogs), "hog_pids": hogs, "stacks": args.stacks_second},
        "wall_s": {"first": first.wall_s, "second": second.wall_s, "alone": alone.wall_s},
    }
    if args.json:
        emit(figures, as_json=True, title="")
    else:
        print(f"bench repro: {args.trials} trial(s) from seed {args.seed}, trial {args.alone} alone; {args.sampler}")
        for c in comparisons:
            print(f"  {c['name']}: identical {str(c['identical']).lower()}")
            if c["first_difference"] is not None:
                print(f"    first difference: {json.dumps(c['first_difference'])}")
        print(f"  identical: {str(figures['identical']).lower()}")
    sys.stdout.flush()
    return 0
