"""A process's Zenoh presence: one session, stamped publishers, validating
subscribers and queryables, liveliness tokens, and the bad-input ledger.

Every service in every room uses a :class:`Node`, so that the rules of
DESIGN.md hold everywhere: every message carries a per-publisher sequence
number and a send stamp; a malformed payload is logged once per key and
reason, counted, and dropped, and the process keeps running.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

import zenoh

from .codec import Header, decode, decoder, encode, encoder
from .errors import Failure, ProtocolError
from .keys import Keys, role_of_service
from .messages import NodeInfo
from .session import Settings, zenoh_config_json

log = logging.getLogger("apprentice.node")
_now = time.time_ns

M = TypeVar("M")
R = TypeVar("R")


class BadInputLedger:
    """Counts malformed payloads per (key, reason); logs the first of each."""

    def __init__(self, logger: logging.Logger) -> None:
        self._log = logger
        self._lock = threading.Lock()
        self.counts: Counter[tuple[str, str]] = Counter()

    def record(self, err: ProtocolError) -> None:
        k = (err.key, err.category)
        with self._lock:
            self.counts[k] += 1
            first = self.counts[k] == 1
        if first:
            self._log.warning("dropped malformed payload: %s", err)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def summary(self) -> dict[str, int]:
        with self._lock:
            return {f"{k} | {r}": n for (k, r), n in self.counts.items()}


class Pub:
    """A publisher that stamps each message with its sequence number and send time."""

    def __init__(self, node: Node, key: str, *, express: bool = False, reliable: bool = True) -> None:
        self.key = key
        self._node = node
        self._seq = 0
        self._lock = threading.Lock()
        self._pub = node.session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP,
            express=express,
        )
        self._put = self._pub.put
        self._encode = encoder(node.src)

    @property
    def seq(self) -> int:
        """Sequence number the next message will carry."""
        return self._seq

    def put(self, msg: Any) -> int:
        """Encode and publish; returns the sequence number used."""
        with self._lock:
            seq = self._seq
            self._seq = seq + 1
            self._put(self._encode(msg, seq, _now()))
        return seq

    @property
    def matching(self) -> bool:
        """Whether a subscriber matching this key is known now (wait on it before a finite burst)."""
        status = self._pub.matching_status  # a MatchingStatus (the stub says bool); it is always truthy
        return bool(getattr(status, "matching", status))

    def put_raw(self, payload: bytes) -> None:
        """Publish bytes as they are (replay)."""
        self._pub.put(payload)

    def close(self) -> None:
        try:
            self._pub.undeclare()
        except Exception:  # session already closed
            pass


class Node:
    """One Zenoh session for one process, with the project's conventions."""

    def __init__(self, name: str, settings: Settings, *, logger: logging.Logger | None = None) -> None:
        self.name = name
        self.settings = settings
        self.keys = Keys(settings.namespace)
        self.log = logger or logging.getLogger(f"apprentice.{name}")
        self.started_ns = time.time_ns()
        self.src = f"{name}:{os.getpid()}:{self.started_ns & 0xFFFFFF:06x}"
        self.bad = BadInputLedger(self.log)
        self.handler_failures: Counter[tuple[str, str]] = Counter()
        """(key, exception type) -> handler calls that raised (:meth:`_handler_failed`)."""
        self._failures_lock = threading.Lock()
        self.refusals: list[Callable[[], Mapping[str, int]]] = []
        """What this process refused as foreign so far, per key (protocols.sources); summed into
        :meth:`info`'s ``refused``, which the run collects at its end for metrics.json."""
        conf = zenoh.Config.from_json5(zenoh_config_json(settings))
        self.session = zenoh.open(conf)
        self._handles: list[Any] = []
        self._tokens: dict[str, Any] = {}
        self._publishes: list[str] = []
        self._info_declared = False
        self._closed = False

    # ------------------------------------------------------------ publish

    def publisher(self, key: str, *, express: bool = False, reliable: bool = True) -> Pub:
        p = Pub(self, key, express=express, reliable=reliable)
        self._handles.append(p)
        self._publishes.append(key)
        return p

    # ------------------------------------------------------------ subscribe

    def subscribe(
        self,
        key: str,
        cls: type[M] | None,
        callback: Callable[[str, Header, M], None],
    ) -> Any:
        """Validated subscription: ``callback(key, header, msg)`` for good payloads only.

        With ``cls`` given, payloads of any other type are refused as malformed; the header's
        sequence, stamp and source are decoded when the callback reads them (codec.decoder), and
        one that does not validate then counts as malformed too. Other exceptions raised by
        ``callback`` are logged and do not end the process.
        """

        put_kind = zenoh.SampleKind.PUT
        literal = key if not any(c in key for c in "*$") else ""  # no wildcard: every sample's key is this
        dec = decoder(cls)

        def on_sample(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            if not payload and sample.kind != put_kind:  # a DELETE, which carries nothing
                return
            k = literal or str(sample.key_expr)
            try:
                header, msg = dec(payload, k)
            except ProtocolError as e:
                self.bad.record(e)
                return
            try:
                callback(k, header, msg)
            except ProtocolError as e:  # the handler read a header field that does not validate
                self.bad.record(e)
            except Exception as e:
                self._handler_failed(k, e)

        sub = self.session.declare_subscriber(key, on_sample)
        self._handles.append(sub)
        return sub

    def subscribe_raw(self, key: str, callback: Callable[[zenoh.Sample], None]) -> Any:
        """Subscription to raw samples (recorder): no decoding here."""
        sub = self.session.declare_subscriber(key, callback)
        self._handles.append(sub)
        return sub

    # ------------------------------------------------------------ query

    def queryable(
        self,
        key: str,
        req_cls: type[M] | None,
        handler: Callable[..., Any],
        *,
        complete: bool = True,
        with_source: bool = False,
    ) -> Any:
        """``handler(key, request)`` returns a message to reply with (or raises).

        A malformed request payload is refused with a reply error naming the
        field; a handler exception becomes a reply error too. The queryable
        keeps serving. ``with_source``: ``handler(key, request, src)`` with the
        request header's source (``""`` without a request payload), for a
        queryable that serves one session only (sim_host's sim/control).

        A reply goes out on the queryable's own key when it has no wildcard, not on the query's:
        answers to a wildcard query (``nodes/*``) then keep their keys apart (zenoh consolidates
        replies by key) and stay inside what an ACL lets the owner reply on.
        """
        own = key if not any(c in key for c in "*$") else ""

        def on_query(query: zenoh.Query) -> None:
            k = str(query.key_expr)
            req: Any = None
            src = ""
            try:
                if req_cls is not None:
                    payload = query.payload.to_bytes() if query.payload is not None else b""
                    hdr, req = decode(payload, req_cls, key=k)
                    src = hdr.src
            except ProtocolError as e:
                self.bad.record(e)
                query.reply_err(str(e).encode())
                return
            try:
                reply = handler(k, req, src) if with_source else handler(k, req)
            except Exception as e:
                self._handler_failed(k, e)
                query.reply_err(f"{k}: {type(e).__name__}: {e}".encode())
                return
            if reply is not None:
                query.reply(own or k, encode(reply, stamp_ns=time.time_ns(), src=self.src))

        q = self.session.declare_queryable(key, on_query, complete=complete)
        self._handles.append(q)
        return q

    def query(
        self,
        key: str,
        request: Any | None,
        reply_cls: type[R],
        *,
        timeout: float = 10.0,
        every_queryable: bool = False,
    ) -> list[R]:
        """All valid replies to a query on ``key``; errors in replies raise QueryFailed.

        ``every_queryable``: ask every matching queryable, not zenoh's best match, and keep every
        reply (a wildcard over one queryable per service, e.g. ``nodes/*``: each answers on the
        query's key, so zenoh's default consolidation would keep only one)."""
        payload = encode(request, stamp_ns=time.time_ns(), src=self.src) if request is not None else None
        if every_queryable:
            replies = self.session.get(
                key,
                payload=payload,
                timeout=timeout,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
            )
        else:
            replies = self.session.get(key, payload=payload, timeout=timeout)
        out: list[R] = []
        errors: list[str] = []
        for r in replies:
            if r.ok is not None:
                k = str(r.ok.key_expr)
                try:
                    _, msg = decode(r.ok.payload.to_bytes(), reply_cls, key=k)
                except ProtocolError as e:
                    self.bad.record(e)
                    errors.append(str(e))
                    continue
                out.append(msg)
            elif r.err is not None:
                errors.append(r.err.payload.to_string())
        if not out and errors:
            raise QueryFailed(key, errors)
        return out

    def query_keyed(self, keys: list[str], reply_cls: type[R], *, timeout: float = 10.0) -> list[tuple[str, R]]:
        """(reply key, reply) of every matching queryable's valid answer to queries on ``keys`` (all
        sent at once, no request), each with the key it came on: sim_host.binding believes a claim
        only on the key that the key table gives its role. Undecodable answers count as bad input."""
        pending = [
            self.session.get(
                k, timeout=timeout, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE
            )
            for k in keys
        ]
        out: list[tuple[str, R]] = []
        for replies in pending:
            for r in replies:
                if r.ok is None:
                    continue
                k = str(r.ok.key_expr)
                try:
                    out.append((k, decode(r.ok.payload.to_bytes(), reply_cls, key=k)[1]))
                except ProtocolError as e:
                    self.bad.record(e)
        return out

    def query_one(self, key: str, request: Any | None, reply_cls: type[R], *, timeout: float = 10.0) -> R:
        out = self.query(key, request, reply_cls, timeout=timeout)
        if not out:
            raise QueryFailed(key, [f"no reply within {timeout:g} s (is the service running?)"])
        return out[0]

    # ------------------------------------------------------------ liveliness

    def declare_token(self, key: str) -> None:
        """Declare a liveliness token; ``<ns>/nodes/<name>`` (:meth:`info`) lists it before anyone can
        see it, so that whoever sees a token can ask who holds it (sim_host binds a robot to the
        session of its controller token's holder before that session's first command)."""
        if key not in self._tokens:
            self._answer_info()
            self._tokens[key] = None  # listed by info() from now on
            try:
                self._tokens[key] = self.session.liveliness().declare_token(key)
            except BaseException:
                del self._tokens[key]
                raise

    def undeclare_token(self, key: str) -> None:
        tok = self._tokens.pop(key, None)
        if tok is not None:
            tok.undeclare()

    def ready(self) -> None:
        """Say this service is ready (launcher readiness), and answer ``<ns>/nodes/<name>`` with
        who is behind the token (:meth:`info`): a token carries only its key, and ``apprentice
        node list`` wants the pid and host too."""
        self.declare_token(self.keys.alive_service(self.name))

    def _answer_info(self) -> None:
        """Answer ``<ns>/nodes/<name>`` from now on (once; not for a name that is no key chunk)."""
        if self._info_declared:
            return
        self._info_declared = True
        try:
            key = self.keys.node_info(self.name)
        except ValueError:
            return
        self.queryable(key, None, lambda _k, _r: self.info())

    def info(self) -> NodeInfo:
        """This process as a :class:`~protocols.messages.NodeInfo`."""
        return NodeInfo(
            name=self.name,
            role=role_of_service(self.name) or "",
            pid=os.getpid(),
            host=socket.gethostname()[:256],
            src=self.src[:128],
            started_ns=self.started_ns,
            tokens=tuple(self._tokens)[:64],
            publishes=tuple(dict.fromkeys(self._publishes))[:256],
            refused=self.refused(),
        )

    def refused(self) -> dict[str, int]:
        """The sum of :attr:`refusals` per key (the 256 largest)."""
        total: Counter[str] = Counter()
        for summary in list(self.refusals):
            for key, n in summary().items():
                if n:
                    total[key[:512]] += n
        return dict(total.most_common(256))

    def watch_liveliness(self, key: str, on_change: Callable[[str, bool], None]) -> Any:
        """``on_change(key, alive)`` for tokens matching ``key``, present ones included."""

        def cb(sample: zenoh.Sample) -> None:
            on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(key, cb, history=True)
        self._handles.append(sub)
        return sub

    def alive(self, key: str, *, timeout: float = 2.0) -> list[str]:
        """Keys of the liveliness tokens present now that match ``key``."""
        return [str(r.ok.key_expr) for r in self.session.liveliness().get(key, timeout=timeout) if r.ok is not None]

    def service_names(self, timeout: float) -> set[str]:
        """The names of the ``alive/service/<name>`` tokens present now (the ready services)."""
        prefix = self.keys.alive_service_all[:-1]
        return {
            k[len(prefix) :] for k in self.alive(self.keys.alive_service_all, timeout=timeout) if k.startswith(prefix)
        }

    def node_infos(self, names: set[str], timeout: float) -> list[NodeInfo]:
        """The answers of the services ``names`` on ``<ns>/nodes/<name>``, one query each.

        One query of ``nodes/*`` would be simpler, but a router with the generated ACL forwards a
        query to a service only where the service may answer every key it covers (zenoh matches by
        inclusion), and a service answers its own name only. A session that has just opened reaches
        the hub first and the other peers as gossip brings them, so a name that has not answered is
        asked again until ``timeout`` is up; one that never does (a service older than this
        queryable) is left out, and an answer that does not decode is counted as bad input."""
        found: dict[str, NodeInfo] = {}
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            pending = [
                self.session.get(self.keys.node_info(name), timeout=max(0.1, min(left, 0.5)))
                for name in sorted(names - set(found))
            ]
            for replies in pending:
                for r in replies:
                    if r.ok is None:
                        continue
                    try:
                        info = decode(r.ok.payload.to_bytes(), NodeInfo, key=str(r.ok.key_expr))[1]
                    except ProtocolError as e:
                        self.bad.record(e)
                        continue
                    found[info.name] = info
            if names <= set(found) or time.monotonic() >= deadline:
                return list(found.values())
            time.sleep(0.05)

    def _handler_failed(self, key: str, e: Exception) -> None:
        """A handler raised: its traceback is logged once per key and exception type, the rest only
        counted (:attr:`handler_failures`; one summary line at :meth:`close`) - a flood of inputs
        that make a handler fail must not grow the log per message."""
        k = (key, type(e).__name__)
        with self._failures_lock:
            self.handler_failures[k] += 1
            first = self.handler_failures[k] == 1
        if first:
            self.log.error("handler for %s failed (logged once per key and exception type; counted)", key, exc_info=e)

    # ------------------------------------------------------------ end

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self._failures_lock:
            failures = dict(self.handler_failures)
        for (key, kind), n in sorted(failures.items()):
            self.log.warning("handler for %s failed %d time(s) with %s", key, n, kind)
        for tok in list(self._tokens.values()):
            try:
                tok.undeclare()
            except Exception:
                pass
        self._tokens.clear()
        for h in reversed(self._handles):
            try:
                if isinstance(h, Pub):
                    h.close()
                else:
                    h.undeclare()
            except Exception:
                pass
        self._handles.clear()
        try:
            self.session.close()
        except Exception:
            pass

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class QueryFailed(Failure, RuntimeError):
    """A query got no valid reply; the message names the key and the errors."""

    def __init__(self, key: str, errors: list[str]) -> None:
        self.key = key
        self.errors = errors
        super().__init__(f"query {key} failed: {'; '.join(errors[:3])}")
