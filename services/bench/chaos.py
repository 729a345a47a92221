"""``apprentice bench chaos``: a run that services die in gives the results of one they do not (issue 25).

It makes two runs of ``apprentice run --trials T --seed S`` on a small world, each a subprocess
with every service its own process:

* **clean**: undisturbed;
* **chaos**: ``--kills K`` failures, drawn from ``--seed``: each picks a target among the run's
  services and the orchestrator itself, a trial, and a delay into that trial (0.3 to 4 s); a
  service is killed (SIGKILL) or frozen (SIGSTOP), at random; the orchestrator is killed with
  SIGKILL (as a machine that lost power) and the run continued with ``apprentice run --resume``.

and compares them the way ``bench repro`` does (:func:`services.bench.repro.compare`): per trial,
metrics.json's entries without wall times, and every recorded key's messages, normalised; what
an abandoned attempt recorded is left out (the orchestrator marks it, ``run/phase`` trial failed).

``--json`` prints ``identical``, ``kills`` (each with target, how, trial, ``cost_s``),
``redone_trials`` (metrics.json's ``redone`` of the chaos run), ``max_kill_cost_s`` and
``first_difference`` (null when identical). A kill's cost is the wall time from the kill until the
stack is whole again - found, killed, its successor ready (the resumed run's services, for the
orchestrator) - after which the trial is redone: what the failure costs beyond the redone trial
(target: 3 s). The next failure strikes only once the stack is whole again.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from services.nodes.recorder.reader import McapFileError, scan
from services.nodes.recorder.repair import parts_of, repairs_of
from services.run.orchestrator.survive import PROGRESS_FILE, read_progress, trial_path

from .common import emit
from .repro import Launch, compare, trial_logs

SERVICES = ("sim", "expert", "learner", "observer", "planner", "recorder")
ORCHESTRATOR = "orchestrator"
TARGETS = (*SERVICES, ORCHESTRATOR)
COST_TARGET_S = 3.0
HANG_ENV, HANG_SIGNAL = "APPRENTICE_FAULT_HANG", signal.SIGUSR1
"""robots/hang.py's fault hook: its variable and its signal (services do not import robots; a test
checks that they agree)."""
SIGNALS = {"kill": signal.SIGKILL, "stop": signal.SIGSTOP, "hang": HANG_SIGNAL}
HANGS = ("expert", "learner")
"""The targets a ``hang`` failure may have: the controllers (robots/hang.py)."""
ROOT = Path(__file__).resolve().parents[2]


@dataclass
class Kill:
    """One failure of the chaos run: what, how, when (into which trial), and what it cost."""

    target: str
    how: str
    """``kill`` (SIGKILL), ``stop`` (SIGSTOP: frozen) or, for a controller, ``hang`` (SIGUSR1 with
    robots/hang.py's fault hook on: alive, its token there, but it answers no tick)."""
    trial: int
    delay_s: float
    hit_trial: int = -1
    """The trial under way when the signal was sent (the planned one, or a later one if it had ended)."""
    pid: int = 0
    at_s: float = 0.0
    """Wall s from the chaos run's start to the signal."""
    at_epoch: float = 0.0
    redone_s: float = float("nan")
    """Wall s from the signal until the trial it hit was finished (later failures in it included)."""
    cost_s: float = float("nan")
    """Wall s from the signal until the stack was whole again (the failure found, the process killed,
    its successor ready; for the orchestrator, the resumed run's services ready): what the failure
    costs beyond redoing the trial."""
    found_s: float = float("nan")
    """Wall s from the signal until the launcher found the failure (its exit, or its kill of a frozen or
    hung process); for the orchestrator, until the resumed run spawned its first service."""
    spawned_s: float = float("nan")
    """... until its successor was spawned (after the restart backoff and the old token's going)."""
    ready_s: float = float("nan")
    """... until its successor was ready (its start-up); for the orchestrator, the last service's."""


def plan(seed: int, trials: int, kills: int) -> list[Kill]:
    """``kills`` failures drawn from ``seed``, in the order they happen."""
    rng = random.Random(seed)
    out = []
    for _ in range(kills):
        target = rng.choice(TARGETS)
        how = "kill" if target == ORCHESTRATOR else rng.choice(("kill", "stop"))
        out.append(Kill(target, how, rng.randrange(trials), round(rng.uniform(0.3, 4.0), 2)))
    return sorted(out, key=lambda k: (k.trial, k.delay_s))


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _pids(out: Path) -> dict[str, Any]:
    try:
        doc: dict[str, Any] = json.loads((out / "logs" / "pids.json").read_text())
        return doc
    except (OSError, ValueError):
        return {}


def _ready_pid(out: Path, service: str) -> int | None:
    svc = _pids(out).get("services", {}).get(service, {})
    return int(svc["pid"]) if svc.get("ready") and svc.get("pid") else None


def _whole(out: Path) -> bool:
    """Every service of the run ready (pids.json)."""
    services = _pids(out).get("services", {})
    return bool(services) and all(s.get("ready") for s in services.values())


def _done(out: Path, trial: int) -> float | None:
    """When trial's record was last written (None: not yet)."""
    with contextlib.suppress(OSError):
        return trial_path(out, trial).stat().st_mtime
    return None


class Runner:
    """``apprentice run`` as a subprocess (and its resumes) in one output directory."""

    def __init__(self, out: Path, run_args: list[str], namespace: str, env: dict[str, str] | None = None) -> None:
        self.out = out
        self.env = {**os.environ, **env} if env else None
        self.argv = [sys.executable, "-m", "services.cli", "run", "--no-progress", "--namespace", namespace]
        self.argv += [*run_args, "--out", str(out)]
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0
        out.mkdir(parents=True, exist_ok=True)

    def start(self, *, resume: bool = False) -> None:
        argv = [*self.argv, "--hub", f"tcp/127.0.0.1:{_free_port()}"]
        if resume:
            argv += ["--resume", str(self.out)]
        self.starts += 1
        err = open(self.out.parent / f"{self.out.name}.stderr.{self.starts}", "wb")
        with err:
            self.proc = subprocess.Popen(
                argv, cwd=ROOT, env=self.env, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True
            )

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def kill(self) -> None:
        """SIGKILL the orchestrator (its services follow it: PR_SET_PDEATHSIG), and wait until they are gone."""
        assert self.proc is not None
        pids = _pids(self.out).get("all_pids", [])
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=30)
        from services.run import procs

        procs.wait_dead([int(p) for p in pids], timeout=20)

    def finish(self, timeout: float) -> int | None:
        assert self.proc is not None
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def cleanup(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)

    def stderr(self) -> str:
        parts = sorted(self.out.parent.glob(f"{self.out.name}.stderr.*"))
        return "".join(p.read_text(errors="replace") for p in parts)


def _under_way(out: Path, trial: int) -> int | None:
    """The trial under way, once it is ``trial`` or a later one."""
    if not (out / PROGRESS_FILE).exists():
        return None
    now = [t for t in read_progress(out) if t >= trial]
    return min(now) if now else None


def _strike(r: Runner, k: Kill, t0: float, deadline: float) -> bool:
    """Wait for ``k``'s trial (or a later one), then its delay, then send its signal; False if the run
    ended first."""
    while True:
        if not r.alive() or time.monotonic() > deadline:
            return False
        hit = _under_way(r.out, k.trial)
        if hit is not None and _whole(r.out):  # not while the stack recovers from the failure before
            break
        time.sleep(0.05)
    time.sleep(k.delay_s)
    if not r.alive():
        return False
    k.hit_trial = _under_way(r.out, k.trial) or hit
    if k.target == ORCHESTRATOR:
        k.pid = r.proc.pid if r.proc is not None else 0
        k.at_s, k.at_epoch = time.monotonic() - t0, time.time()
        r.kill()
        r.start(resume=True)
        _recovered(r, lambda: _pids(r.out).get("launcher_pid") not in (None, k.pid) and _whole(r.out), deadline)
        k.cost_s = time.monotonic() - t0 - k.at_s
        _breakdown(r.out, k)
        return True
    services = _pids(r.out).get("services", {})
    if services and k.target not in services:  # not a service of this run (the planner of --phase expert)
        return False
    while time.monotonic() < deadline:
        pid = _ready_pid(r.out, k.target)
        if pid is not None:
            k.pid = pid
            k.at_s, k.at_epoch = time.monotonic() - t0, time.time()
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, SIGNALS[k.how])
            _recovered(r, _successor(r.out, k.target, pid), deadline)
            k.cost_s = time.monotonic() - t0 - k.at_s
            _breakdown(r.out, k)
            return True
        if not r.alive():
            return False
        time.sleep(0.05)
    return False


def _recovered(r: Runner, whole: Callable[[], bool], deadline: float) -> None:
    """Until the stack is whole again after a failure (``whole``), so that the next one strikes a trial
    that runs, not the recovery; or until the run ends."""
    while r.alive() and time.monotonic() < deadline and not whole():
        time.sleep(0.05)


def _successor(out: Path, target: str, pid: int) -> Callable[[], bool]:
    """Whether ``target`` has a successor of ``pid`` that is ready, and the stack is whole."""
    return lambda: _ready_pid(out, target) not in (None, pid) and _whole(out)


def _breakdown(out: Path, k: Kill) -> None:
    """``k``'s found / spawned / ready times, from the launcher's timeline (pids.json), read as soon as
    the stack is whole again (a resume's new launcher starts a new timeline). For the orchestrator:
    the resumed run's first spawn, and its last service's readiness."""
    until = k.at_epoch + k.cost_s + 0.5
    after = [
        e
        for e in _pids(out).get("timeline", [])
        if isinstance(e, dict) and k.at_epoch <= float(e.get("t", 0.0)) <= until
    ]
    if k.target == ORCHESTRATOR:
        spawned = [float(e["t"]) for e in after if e["what"] == "spawned"]
        ready = [float(e["t"]) for e in after if e["what"] == "ready"]
        if spawned:
            k.found_s = k.spawned_s = min(spawned) - k.at_epoch
        if ready:
            k.ready_s = max(ready) - k.at_epoch
        return
    mine = [e for e in after if e.get("service") == k.target]
    for field, whats in (("found_s", ("found", "exited")), ("spawned_s", ("spawned",)), ("ready_s", ("ready",))):
        hit = [float(e["t"]) for e in mine if e["what"] in whats]
        if hit:
            setattr(k, field, min(hit) - k.at_epoch)


def _parts(out: Path) -> list[dict[str, Any]]:
    """The chaos run's recording parts: whether each has its footer, and for one that a recorder killed
    with SIGKILL left without it, how many messages its repair recovered (services/nodes/recorder/repair.py)."""
    found = []
    for p in parts_of(out / "recording.mcap"):
        try:
            finished = scan(p).finished
        except McapFileError:
            finished = False
        rec = repairs_of(p)
        recovered = int(rec["messages_recovered"]) if rec else None
        found.append({"part": p.name, "finished": finished, "repaired_messages": recovered})
    return found


def _launch(name: str, out: Path, namespace: str) -> Launch:
    metrics: dict[str, Any] = {}
    with contextlib.suppress(OSError, ValueError):
        metrics = json.loads((out / "metrics.json").read_text())
    parts = sorted(out.glob("recording*.mcap"), key=lambda p: p.stat().st_mtime)
    logs = trial_logs(parts, namespace) if parts else {}
    return Launch(name, metrics, logs, 0)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--trials", type=int, default=10, help="trials of each run (default 10)")
    p.add_argument("--kills", type=int, default=5, help="failures in the chaos run (default 5)")
    p.add_argument("--seed", type=int, default=0, help="seed of the runs' trial 0, and of the failures (default 0)")
    p.add_argument("--n-debris", type=int, default=2, help="debris per trial, 1..64 (default 2)")
    p.add_argument("--episodes", type=int, default=200, help="sampled episodes per trial, >= 100 (default 200)")
    p.add_argument(
        "--phase", choices=("all", "expert"), default="all", help="the runs' --phase (expert: shorter trials)"
    )
    p.add_argument("--out", type=Path, default=None, help="keep the runs' outputs here (default: a temp dir)")
    p.add_argument("--timeout", type=float, default=1800.0, help="wall s allowed for each run (default 1800)")
    p.add_argument(
        "--standby",
        action="store_true",
        help="both runs with a warm standby per service (APPRENTICE_STANDBY=1: a respawn skips its imports)",
    )


def chaos(
    base: Path,
    *,
    trials: int,
    seed: int,
    kills: list[Kill],
    run_args: tuple[str, ...] = ("--n-debris", "2", "--episodes", "200"),
    timeout: float = 1800.0,
    env: dict[str, str] | None = None,
    standby: bool = False,
) -> dict[str, Any]:
    """A clean run and a run with ``kills`` in ``base``/clean and ``base``/chaos; the figures (module
    docstring). ``env``: more environment for the chaos run's processes (a fault hook's variable)."""
    argv = ["--trials", str(trials), "--seed", str(seed), *run_args]
    tag = f"chaos{os.getpid()}_{base.name}"
    both = {"APPRENTICE_STANDBY": "1"} if standby else {}  # services/run/launcher/runtime.py, ENV_STANDBY
    clean = Runner(base / "clean", argv, f"{tag}c", both or None)
    hangs = [k for k in kills if k.how == "hang"]
    if any(k.target not in HANGS for k in hangs):
        raise ValueError(f"a hang needs a controller ({', '.join(HANGS)}): {hangs}")
    chaos = Runner(
        base / "chaos", argv, f"{tag}x", {**both, **({HANG_ENV: "1"} if hangs else {}), **(env or {})} or None
    )
    chaos.argv += ["--restarts", str(max(3, len(kills)))]  # the failures may all hit one service
    try:
        t_clean = time.monotonic()
        clean.start()
        clean_status = clean.finish(timeout)
        clean_wall = time.monotonic() - t_clean
        t0 = time.monotonic()
        deadline = t0 + timeout
        chaos.start()
        struck = [k for k in kills if _strike(chaos, k, t0, deadline)]
        chaos_status = chaos.finish(max(1.0, deadline - time.monotonic()))
        chaos_wall = time.monotonic() - t0
    finally:
        clean.cleanup()
        chaos.cleanup()
    a, b = _launch("clean", clean.out, f"{tag}c"), _launch("chaos", chaos.out, f"{tag}x")
    cmp = compare("clean_vs_chaos", a, b, list(range(trials)))
    clean_trial_wall = a.metrics.get("trial_wall_s", [])
    for k in struck:
        done = _done(chaos.out, k.hit_trial)
        if done is not None and 0 <= k.hit_trial < len(clean_trial_wall):
            k.redone_s = done - k.at_epoch
    parts = _parts(chaos.out)
    redone = b.metrics.get("redone", [])
    costs = [k.cost_s for k in struck if k.cost_s == k.cost_s]
    figures: dict[str, Any] = {
        "identical": bool(cmp["identical"]) and clean_status == 0 and chaos_status == 0,
        "kills": [asdict(k) for k in struck],
        "kills_planned": len(kills),
        "redone_trials": sorted({int(r["trial"]) for r in redone}),
        "redone": redone,
        "max_kill_cost_s": max(costs) if costs else 0.0,
        "cost_target_s": COST_TARGET_S,
        "first_difference": cmp["first_difference"],
        "recording_parts": parts,
        "unfinished_parts": [p["part"] for p in parts if not p["finished"]],
        "status": {"clean": clean_status, "chaos": chaos_status},
        "wall_s": {"clean": clean_wall, "chaos": chaos_wall},
        "trials": trials,
        "seed": seed,
        "resumes": chaos.starts - 1,
        "namespaces": {"clean": f"{tag}c", "chaos": f"{tag}x"},
        "metrics": {"clean": a.metrics, "chaos": b.metrics},
    }
    if chaos_status != 0 or clean_status != 0:
        figures["stderr_tail"] = {"clean": clean.stderr()[-600:], "chaos": chaos.stderr()[-600:]}
    return figures


def run(args: argparse.Namespace) -> int:
    if args.trials < 1 or args.kills < 0 or not 1 <= args.n_debris <= 64 or args.episodes < 100:
        print(
            "apprentice bench chaos: error: --trials must be >= 1, --kills >= 0, --n-debris in 1..64, "
            "--episodes >= 100",
            file=sys.stderr,
        )
        return 2
    run_args = ("--n-debris", str(args.n_debris), "--episodes", str(args.episodes), "--phase", args.phase)
    kills = plan(args.seed, args.trials, args.kills)
    with tempfile.TemporaryDirectory(prefix="apprentice-bench-chaos-") as tmp:
        figures = chaos(
            args.out or Path(tmp),
            trials=args.trials,
            seed=args.seed,
            kills=kills,
            run_args=run_args,
            timeout=args.timeout,
            standby=args.standby,
        )
    figures.pop("metrics")
    figures.update(n_debris=args.n_debris, episodes=args.episodes, phase=args.phase, standby=args.standby)
    if args.json:
        emit(figures, as_json=True, title="")
    else:
        print(f"bench chaos: {args.trials} trial(s) from seed {args.seed}, {len(figures['kills'])} failure(s)")
        for k in figures["kills"]:
            print(
                f"  {k['how']} {k['target']} in trial {k['hit_trial']} at {k['at_s']:.1f} s: cost {k['cost_s']:.2f} s"
            )
        print(f"  redone trials: {figures['redone_trials']}; max kill cost {figures['max_kill_cost_s']:.2f} s")
        print(f"  identical: {str(figures['identical']).lower()}")
        if figures["first_difference"] is not None:
            print(f"  first difference: {json.dumps(figures['first_difference'])}")
    return 0 if figures["identical"] else 1
