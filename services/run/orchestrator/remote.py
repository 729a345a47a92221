"""``apprentice run --stacks remote``: trials farmed to stacks that joined through the router.

A stack is the run's whole set of services (deploy/run.toml) in a namespace of its own,
``<ns>/stacks/<name>``, started on any host by its own launcher::

    apprentice run --config DEPLOY --print-manifest stack [run options] > stack.toml
    apprentice launch stack.toml --config DEPLOY --namespace <ns>/stacks/<name>

It announces itself by liveliness: the readiness tokens of its services
(``<ns>/stacks/<name>/alive/service/<service>``). The run watches
``<ns>/stacks/*/alive/service/*``; a stack has joined once every service of
the manifest is ready there, and from then on it is given the next trial not yet
done. When one of its tokens goes (a service died, the host went away) the
trial it was running is given to another stack, and the stack gets no more.
The run ends when every trial is done, or fails when no stack is left and none
joins within ``join_timeout`` seconds. The per-stack lockstep makes a trial's
results those of its seed, on whichever stack it ran.

Discovery watches ``<ns>/stacks/*/alive/service/*`` (``Keys.stack_services_all``;
the key table lets the orchestrator role watch it), so it works through a plain
router and through the secure one alike - the latter must guard every stack's
namespace too (``apprentice router --acl-namespace <ns> --acl-namespace
<ns>/stacks/NAME ...``), each stack's services running on their roles' deploys.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Any

from protocols.keys import Keys
from protocols.node import Node
from protocols.session import role_settings

from .config import RunConfig
from .errors import RunAborted
from .manifest import build_manifest
from .metrics import TrialRecord
from .trial import Experiment

log = logging.getLogger("apprentice.run")

JOIN_TIMEOUT_S = 120.0


@dataclass
class _Stack:
    name: str
    ns: str
    tokens: set[str] = field(default_factory=set)
    joined: bool = False
    lost: bool = False
    trials: list[int] = field(default_factory=list)


def stacks_prefix(cfg: RunConfig) -> str:
    return f"{cfg.settings.namespace}/stacks"


class _Farm:
    """The trials and the stacks of one remote run; the lock guards everything below it."""

    def __init__(self, cfg: RunConfig) -> None:
        self.cfg = cfg
        self.services = set(build_manifest(replace(cfg, hosts={}))["services"])
        self.prefix = stacks_prefix(cfg)
        self.changed = threading.Condition(threading.Lock())
        self.stacks: dict[str, _Stack] = {}
        self.pending = list(range(cfg.trials))
        self.records: dict[int, TrialRecord] = {}
        self.regiven: list[dict[str, Any]] = []
        self.workers: list[threading.Thread] = []

    def on_token(self, key: str, alive: bool) -> None:
        rest = key[len(self.prefix) + 1 :].split("/")  # <name>/alive/service/<service>
        if len(rest) != 4:
            return
        name, service = rest[0], rest[3]
        with self.changed:
            st = self.stacks.setdefault(name, _Stack(name, f"{self.prefix}/{name}"))
            (st.tokens.add if alive else st.tokens.discard)(service)
            if not alive and st.joined and service in self.services and not st.lost:
                st.lost = True
                log.warning("stack %s lost %s: its trials go to the other stacks", name, service)
            if alive and not st.joined and self.services <= st.tokens:
                st.joined = True
                log.info("stack %s joined", name)
                w = threading.Thread(target=self.work, args=(st,), name=f"stack-{name}", daemon=True)
                self.workers.append(w)
                w.start()
            self.changed.notify_all()

    def _next(self, st: _Stack) -> int | None:
        with self.changed:
            while not self.pending and len(self.records) < self.cfg.trials and not st.lost:
                self.changed.wait(0.2)  # another stack's trial may still come back
            if st.lost or not self.pending:
                return None
            t = self.pending.pop(0)
            st.trials.append(t)
            return t

    def work(self, st: _Stack) -> None:
        """Stack ``st``'s trials, one after the other, until none is left or the stack is lost."""
        cfg = self.cfg
        scfg = replace(cfg, settings=replace(cfg.settings, namespace=st.ns), hosts={}, phase_bars=False)
        session = Node("launcher", role_settings(cfg.settings, "orchestrator", namespace=st.ns), logger=log)

        def check() -> None:
            if st.lost:
                raise RunAborted(f"stack {st.name} lost a service", failed_service=st.name)

        try:
            exp = Experiment(scfg, session, check)
            while (t := self._next(st)) is not None:
                try:
                    rec = exp.trial(t)
                except Exception as e:
                    with self.changed:
                        self.pending.insert(0, t)
                        st.lost = True
                        self.regiven.append({"trial": t, "from": st.name, "why": str(e)})
                        self.changed.notify_all()
                    log.warning("trial %d on stack %s failed (%s): given to another stack", t, st.name, e)
                    return
                with self.changed:
                    self.records[t] = rec
                    self.changed.notify_all()
        finally:
            session.close()

    def wait_done(self, join_timeout: float) -> None:
        idle_since = time.monotonic()
        with self.changed:
            while len(self.records) < self.cfg.trials:
                if any(s.joined and not s.lost for s in self.stacks.values()):
                    idle_since = time.monotonic()
                elif time.monotonic() - idle_since > join_timeout:
                    raise RunAborted(
                        f"no stack under {self.prefix}/ to run trial(s) {sorted(self.pending)} for {join_timeout:g} s "
                        f"(start one with apprentice launch STACK.toml --namespace {self.prefix}/NAME)"
                    )
                self.changed.wait(0.2)


def run_remote(cfg: RunConfig, join_timeout: float = JOIN_TIMEOUT_S) -> tuple[dict[int, TrialRecord], dict[str, Any]]:
    """Run every trial on the stacks that join (module docstring); returns the records and what metrics.json
    says of the stacks: which trials each ran and which trials were given again."""
    farm = _Farm(cfg)
    node = Node("launcher", role_settings(cfg.settings, "orchestrator"), logger=log)
    try:
        node.watch_liveliness(Keys(cfg.settings.namespace).stack_services_all, farm.on_token)
        farm.wait_done(join_timeout)
    finally:
        node.close()
        for w in farm.workers:
            w.join(timeout=10)
    stacks = {s.name: s.trials for s in farm.stacks.values() if s.trials}
    return farm.records, {"remote_stacks": stacks, "trials_given_again": farm.regiven}


def run_remote_experiment(cfg: RunConfig) -> dict[str, Any]:
    """:func:`run_remote`, then metrics.json and report.md as ``run_experiment`` writes them."""
    import json

    from services.run.files import write_atomic
    from services.tools.jsonout import finite

    from .metrics import metrics_of
    from .report import render
    from .scoring import table_4_2

    cfg.out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    records, extra = run_remote(cfg)
    ordered = [records[t] for t in sorted(records)]
    table42 = table_4_2(cfg) if cfg.team and ordered else {}
    metrics = metrics_of(cfg, ordered, time.monotonic() - t0, table42)
    metrics.update(extra, stacks="remote")
    metrics = dict(finite(metrics))
    write_atomic(cfg.out / "metrics.json", json.dumps(metrics, indent=1, allow_nan=False))
    render(metrics, cfg.out)
    return metrics
