"""``apprentice bench failures``: how fast a run ends when one of its services dies, or at a Ctrl-C.

Its runs have ``--restarts 0``: the dead service is past its restart limit at once, so the run ends
(below the limit a run restarts the service and redoes the trial: ``bench chaos``).

For each service of the run (sim, expert, learner, observer, planner, recorder)
it starts ``apprentice run --trials 2`` on a small world as a subprocess,
waits until trial 0 is under way (the sim's log says the trial's reset), sends
the service's pid from ``logs/pids.json`` SIGKILL, and measures the wall time
until ``apprentice run`` has exited. ``sigint`` instead sends the run itself
one SIGINT while trial 1 is under way, ``sigint2`` two of them 0.2 s apart;
``sandbox1`` kills the sandbox worker of a physics-sampler run. ``--repeat N``
does each N times (fresh runs) and reports the slowest. Each case passes when the run ended
within the target (2 s), with a non-zero status, stderr naming the service
(or the interrupt), no traceback, and metrics.json saying ``failed_service``
and ``interrupted``. tests/test_failures.py runs the same function.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

from .common import emit

SERVICES = ("sim", "expert", "learner", "observer", "planner", "recorder")
SANDBOX = "sandbox1"
"""A physics sampler's sandbox worker (its run gets ``--sampler physics --workers 1``)."""
SIGNALS = ("sigint", "sigint2")
"""One Ctrl-C to the run, or two 0.2 s apart."""
TARGET_S = 2.0
ROOT = Path(__file__).resolve().parents[2]


@dataclass
class Case:
    """One kill (or SIGINT) and what the run did after it."""

    target: str
    end_s: float
    """Wall s from the signal to the exit of ``apprentice run`` (inf: it did not end)."""
    status: int | None
    names_it: bool
    """stderr names the killed service (``service NAME failed``) or the interrupt."""
    traceback: bool
    failed_service: str | None
    interrupted: int | None
    trials_finished: int
    metrics_written: bool
    stderr_tail: str

    @property
    def ok(self) -> bool:
        signalled = self.target in SIGNALS
        return (
            self.end_s <= TARGET_S
            and self.status not in (None, 0)
            and self.names_it
            and not self.traceback
            and self.metrics_written
            and self.failed_service == (None if signalled else self.target)
            and self.interrupted is not None
        )


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _pid_of(out: Path, service: str) -> int | None:
    try:
        doc = json.loads((out / "logs" / "pids.json").read_text())
    except (OSError, ValueError):
        return None
    svc = doc.get("services", {}).get(service, {})
    return int(svc["pid"]) if svc.get("ready") and svc.get("pid") else None


def _log_says(out: Path, text: str) -> bool:
    try:
        return text in (out / "logs" / "sim.log").read_text(errors="replace")
    except OSError:
        return False


def run_case(
    target: str,
    out: Path,
    *,
    namespace: str,
    run_args: tuple[str, ...] = ("--n-debris", "2", "--episodes", "200"),
    start_timeout: float = 120.0,
    end_timeout: float = 60.0,
) -> Case:
    """Start ``apprentice run --trials 2 RUN_ARGS`` in ``out``, kill ``target`` (a service name, or
    ``sigint``/``sigint2``) mid-trial, and measure the time to its end (``sandbox1``: with the
    physics sampler, one worker)."""
    seed, trials = 0, 2
    if target == SANDBOX:
        run_args = (*run_args, "--sampler", "physics", "--workers", "1")
    argv = [sys.executable, "-m", "services.cli", "run", "--hub", f"tcp/127.0.0.1:{_free_port()}"]
    argv += ["--namespace", namespace, "--no-progress", "--trials", str(trials), "--seed", str(seed)]
    argv += ["--restarts", "0"]  # the first failure ends the run (a service past its restart limit)
    argv += [*run_args, "--out", str(out)]
    err_path = out.parent / f"{out.name}.stderr"
    out.mkdir(parents=True, exist_ok=True)
    with open(err_path, "w") as err:
        proc = subprocess.Popen(
            argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True
        )  # own process group: the cleanup below kills all of it
        try:
            trial = 1 if target in SIGNALS else 0
            deadline = time.monotonic() + start_timeout
            pid: int | None = None
            while time.monotonic() < deadline and proc.poll() is None:
                if _log_says(out, f"reset: seed {seed + trial},"):
                    pid = proc.pid if target in SIGNALS else _pid_of(out, target)
                    if pid is not None:
                        break
                time.sleep(0.05)
            if pid is None:
                last = err_path.read_text(errors="replace").strip().splitlines()[-1:] or [""]
                raise RuntimeError(f"{target}: trial {trial} never got under way (status {proc.poll()}): {last[0]}")
            time.sleep(0.5)  # into the trial's expert phase
            t0 = time.monotonic()
            os.kill(pid, signal.SIGINT if target in SIGNALS else signal.SIGKILL)
            if target == "sigint2":  # a second Ctrl-C while the first is being served
                time.sleep(0.2)
                os.kill(pid, signal.SIGINT)
            try:
                status: int | None = proc.wait(timeout=end_timeout)
                end_s = time.monotonic() - t0
            except subprocess.TimeoutExpired:
                status, end_s = None, float("inf")
        finally:
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
    stderr = err_path.read_text(errors="replace")
    metrics: dict[str, Any] = {}
    with contextlib.suppress(OSError, ValueError):
        metrics = json.loads((out / "metrics.json").read_text())
    names = "interrupted (SIGINT)" if target in SIGNALS else f"service {target} failed"
    return Case(
        target=target,
        end_s=end_s,
        status=status,
        names_it=names in stderr,
        traceback="Traceback" in stderr,
        failed_service=metrics.get("failed_service"),
        interrupted=metrics.get("interrupted"),
        trials_finished=int(metrics.get("trials", 0)),
        metrics_written=bool(metrics),
        stderr_tail=stderr[-1500:],
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--services",
        default=",".join((*SERVICES, *SIGNALS)),
        help="comma-separated services to kill, and/or 'sigint' (one Ctrl-C to the run), 'sigint2' (two), "
        f"'{SANDBOX}' (a sandbox worker of a physics-sampler run); default: the six services, sigint and sigint2",
    )
    p.add_argument("--repeat", type=int, default=1, help="kill each so many times, in fresh runs (default 1)")
    p.add_argument(
        "--n-debris", type=int, default=2, help="debris per trial, 1..64 (a small world keeps it fast; default 2)"
    )
    p.add_argument("--episodes", type=int, default=200, help="sampled episodes per trial, >= 100 (default 200)")


def run(args: argparse.Namespace) -> int:
    targets = [t.strip() for t in args.services.split(",") if t.strip()]
    for t in targets:
        if t not in (*SERVICES, *SIGNALS, SANDBOX):
            print(f"apprentice bench failures: error: --services: unknown {t!r}", file=sys.stderr)
            return 2
    if not 1 <= args.n_debris <= 64 or args.episodes < 100 or args.repeat < 1:
        print(
            "apprentice bench failures: error: --n-debris must be in 1..64, --episodes >= 100, --repeat >= 1",
            file=sys.stderr,
        )
        return 2
    run_args = ("--n-debris", str(args.n_debris), "--episodes", str(args.episodes))
    cases: list[Case] = []
    with TemporaryDirectory(prefix="bench-failures-") as tmp:
        for i in range(args.repeat):
            for t in targets:
                ns = f"benchfail{os.getpid()}_{t}_{i}"
                try:
                    c = run_case(t, Path(tmp) / f"{t}_{i}", namespace=ns, run_args=run_args)
                except RuntimeError as e:  # the run never got under way; its stderr says why
                    print(f"apprentice bench failures: failed: {e}", file=sys.stderr)
                    return 1
                cases.append(c)
                if not args.json:
                    print(f"  {t:<9} ended in {c.end_s:.2f} s, status {c.status}, ok {c.ok}", flush=True)
    figures: dict[str, Any] = {
        "target_s": TARGET_S,
        "end_s": {t: max(c.end_s for c in cases if c.target == t) for t in targets},
        "end_s_each": {t: [c.end_s for c in cases if c.target == t] for t in targets},
        "max_end_s": max((c.end_s for c in cases), default=0.0),
        "all_ok": all(c.ok for c in cases),
        "cases": [{**asdict(c), "ok": c.ok, "stderr_tail": c.stderr_tail[-300:]} for c in cases],
    }
    emit(
        figures if args.json else {k: v for k, v in figures.items() if k != "cases"},
        as_json=args.json,
        title="failures: wall s from kill -9 of a service (or a SIGINT) to the end of apprentice run",
    )
    return 0 if figures["all_ok"] else 1
