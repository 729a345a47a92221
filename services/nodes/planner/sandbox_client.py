"""The physics sampler: episodes run by sim_host sandbox workers over Zenoh.

Workers announce themselves with liveliness tokens ``<ns>/alive/sandbox/<w>``
and serve ``<ns>/sim/sandbox/<w>``. :class:`PhysicsSampler` implements
:class:`services.nodes.planner.bayes.Sampler` (one episode at a time) and
:meth:`PhysicsSampler.sample_batch`, which keeps one query in flight per
worker so that sampling scales with the number of workers (processes or
hosts). A worker that dies or freezes mid-batch loses no episode: the query that got no
answer is redone on another live worker, or on its successor (the launcher respawns it under
the same name), and an episode's steps depend only on its request's seed.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from protocols import messages as m
from protocols.errors import Failure
from protocols.node import Node, QueryFailed
from protocols.task import ACTIONS, action_index

from .bayes import Step

log = logging.getLogger("apprentice.planner.sandbox")


class NoWorkers(Failure, RuntimeError):
    """No sandbox worker answered; the message says how to start one."""


class PhysicsSampler:
    """Sampler whose episodes are run in PyBullet by sandbox workers."""

    def __init__(
        self,
        node: Node,
        *,
        timeout: float = 30.0,
        wait_workers: float = 30.0,
        min_workers: int = 1,
        redo_s: float = 120.0,
    ) -> None:
        self.node = node
        self.timeout = timeout
        self.redo_s = max(redo_s, timeout)
        """How long an episode that got no answer is retried on the live workers (a worker's respawn)."""
        self._workers: list[str] = []
        self._lock = threading.Lock()
        self._next = 0
        self.episodes = 0
        self.wall_s = 0.0
        deadline = time.monotonic() + wait_workers
        while True:
            self.refresh()
            if len(self._workers) >= min_workers or time.monotonic() >= deadline:
                break
            time.sleep(0.2)
        if not self._workers:
            raise NoWorkers(
                f"no sandbox worker on {node.keys.alive_sandbox_all} within {wait_workers:g} s; "
                "start one with 'python -m sim_host.sandbox --worker w1'"
            )

    @property
    def workers(self) -> list[str]:
        return list(self._workers)

    def refresh(self) -> None:
        names = sorted(self.node.keys.last_chunk(k) for k in self.node.alive(self.node.keys.alive_sandbox_all))
        with self._lock:
            self._workers = names

    def _request(
        self, start: Sequence[int], expert_policy: np.ndarray, learner_actions: Sequence[int], seed: int
    ) -> m.SandboxRequest:
        return m.SandboxRequest(
            start=tuple(int(v) for v in start),
            expert_policy=bytes(np.asarray(expert_policy, dtype=np.uint8)),
            learner_actions=tuple(ACTIONS[int(a)] for a in learner_actions),
            seed=seed,
        )

    def _run(self, worker: str, req: m.SandboxRequest) -> list[Step]:
        t0 = time.perf_counter()
        rep = self.node.query_one(self.node.keys.sandbox(worker), req, m.SandboxReply, timeout=self.timeout)
        with self._lock:
            self.episodes += 1
            self.wall_s += time.perf_counter() - t0
        return [
            Step(
                tuple(st.state),
                action_index(st.expert_action),
                action_index(st.learner_action),
                tuple(st.next_state),
                st.collision,
            )
            for st in rep.steps
        ]

    def _pick(self) -> str:
        with self._lock:
            w = self._workers[self._next % len(self._workers)]
            self._next += 1
            return w

    def sample_episode(
        self,
        start_joint_state: Sequence[int],
        expert_policy: np.ndarray,
        learner_actions: Sequence[int],
        rng: np.random.Generator,
    ) -> list[Step]:
        req = self._request(start_joint_state, expert_policy, learner_actions, int(rng.integers(2**31)))
        for _attempt in range(3):
            try:
                return self._run(self._pick(), req)
            except QueryFailed:
                self.refresh()
                if not self._workers:
                    break
        raise NoWorkers("sandbox workers stopped answering")

    def sample_batch(
        self,
        episodes: Sequence[tuple[Sequence[int], Sequence[int]]],
        expert_policy: np.ndarray,
        rng: np.random.Generator,
    ) -> list[list[Step]]:
        """Run ``episodes`` = [(start, learner_actions)] with one query in flight per worker;
        results come back in the order given."""
        reqs = [self._request(s, expert_policy, acts, int(rng.integers(2**31))) for s, acts in episodes]
        workers = self.workers
        with ThreadPoolExecutor(max_workers=max(1, len(workers))) as pool:
            futures = [pool.submit(self._run_redo, workers[i % len(workers)], r) for i, r in enumerate(reqs)]
            return [f.result() for f in futures]

    def _run_redo(self, worker: str, req: m.SandboxRequest) -> list[Step]:
        """``req`` on ``worker``; if it gets no answer (the worker died or froze mid-batch), on another
        live worker or on its successor under the same name, until ``redo_s`` has passed. An episode's
        steps depend only on its request (its seed), so the redone episode equals the lost one."""
        deadline = time.monotonic() + self.redo_s
        while True:
            try:
                return self._run(worker, req)
            except QueryFailed as e:
                if time.monotonic() > deadline:
                    raise NoWorkers(f"sandbox workers stopped answering for {self.redo_s:g} s: {e}") from None
                log.warning("sandbox %s: %s; redoing the episode on another worker", worker, e)
                time.sleep(0.1)
                self.refresh()
                with self._lock:
                    live = list(self._workers)
                if live:
                    worker = live[(live.index(worker) + 1) % len(live)] if worker in live else live[0]
