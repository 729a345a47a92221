"""``apprentice bench wire``: the protocol layer against raw zenoh, and the recorder's lossless rate.

Three measurements in one run, every party its own OS process, all on a
loopback hub that this benchmark opens on a free port (namespace of its own):

1. **Throughput** of the 10-field ``Telemetry`` message publisher -> subscriber:
   through protocols (``Node.publisher().put(msg)``: stamp, sequence, encode;
   ``Node.subscribe(key, Telemetry, cb)``: decode and validate every field)
   against raw zenoh puts of the same bytes to a raw subscriber that only
   counts. Both publish as fast as they can for ``--seconds`` with congestion
   control BLOCK (so the slower side sets the pace); the rate is measured at
   the subscriber. ``throughput_ratio_vs_raw`` = protocol / raw (target >= 0.7).
   A third pair, for reference, does what any msgpack node must: the publisher
   packs the same header and fields with ``msgpack.packb`` per message, the
   subscriber unpacks every payload with ``msgpack.unpackb`` (no validation, no
   dataclass); ``throughput_ratio_vs_msgpack`` = protocol / that, the cost of
   validation and typed dispatch alone. A fourth run bounds what any subscriber
   that reads its payloads can reach: the raw publisher's bytes to a subscriber
   that only parses each one with msgspec (C) into a plain Struct of its 15 wire
   fields (:func:`wire_struct`: no checks, no dataclass, nothing else);
   ``parse_only_ratio_vs_raw`` = that / raw is the
   ceiling of ``throughput_ratio_vs_raw`` with this zenoh binding and Python
   (the protocol side must also encode at the publisher), and
   ``throughput_ratio_vs_parse_only`` = protocol / that (target >= 0.6), both
   from the same run.
2. **Round-trip latency** (ping-pong, express publishers): the benchmark
   process sends one message, an echo process sends it back, N times in
   sequence. Through protocols the echo decodes, validates and re-encodes;
   raw, it puts the same bytes back. ``latency_p50_us`` / ``raw_latency_p50_us``
   are round-trip medians. ``codec_encode_us`` / ``codec_decode_us`` are the
   in-process costs of one encode / validating decode of the same message
   (``publisher_encode_us``: a publisher's encoder; ``subscriber_decode_us``:
   what a subscription does per payload, the header read only when asked;
   ``validated_decode_us``: the type's one-pass validating decoder alone),
   which is most of what separates the two throughputs: the raw subscriber
   spends about a microsecond of Python per message.
   ``validated_vs_parse_only_decode_ratio`` = validated / parse-only decode
   (target <= 1.3), ``subscriber_vs_parse_only_decode_ratio`` the same for the
   subscription's whole decode.
3. **Recorder lossless rate**: a recorder process records a toy publisher of
   ~200-byte Telemetry messages at a ramp of offered rates (``--ramp``, each
   ``--ramp-seconds`` long, a fresh recorder per step; the toy publishes with
   congestion control DROP, so a recorder that cannot keep up loses messages
   rather than slowing the publisher). A step passes when every message is in
   the file with no gap, the rate received is at least 90 % of the rate
   offered, and the recorder's queue never held more than 0.5 s of traffic
   (its crash-safety bound). ``recorder_lossless_msgs_per_s`` is the received
   rate of the highest step that passed (the ramp stops at the first failure).

The worker roles run as ``python -m services.bench.wire --role ROLE ...``.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import msgpack
import msgspec
import zenoh

from protocols.codec import Header, encode, spec_of, to_dict
from protocols.keys import Keys
from protocols.messages import Telemetry
from protocols.node import Node
from protocols.service import EXIT_OK, UsageError, run_service, service_parser
from protocols.session import Settings
from services.bench.common import emit
from services.nodes.recorder.reader import scan
from services.run import procs

DEFAULT_RAMP = (10_000, 20_000, 30_000, 40_000, 50_000, 60_000, 80_000, 100_000, 120_000)
MESSAGE = Telemetry(tick=1, t=0.5, x=1.0, y=2.0, z=0.25, qx=0.0, qy=0.0, qz=0.3826834, qw=0.9238795, label="bench")


# ---------------------------------------------------------------- the benchmark (parent)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=3.0, help="length of each throughput run (default 3)")
    p.add_argument("--pings", type=int, default=2000, help="round trips per latency run (default 2000)")
    p.add_argument(
        "--ramp",
        default=",".join(str(r) for r in DEFAULT_RAMP),
        help="offered rates (msg/s) for the recorder, comma separated",
    )
    p.add_argument("--ramp-seconds", type=float, default=2.0, help="length of each ramp step (default 2)")
    p.add_argument("--size", type=int, default=200, help="recorder message size, bytes (default 200)")
    p.add_argument("--skip-recorder", action="store_true", help="only throughput and latency")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Bench:
    """The hub, the child processes, their logs."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        endpoint = f"tcp/127.0.0.1:{_free_port()}"
        self.ns = f"bench{os.getpid()}"
        self.keys = Keys(self.ns)
        self.hub = Node("bench-hub", Settings(namespace=self.ns, connect=(), listen=(endpoint,)))
        self.client = Settings(namespace=self.ns, connect=(endpoint,), listen=("tcp/127.0.0.1:0",))
        self.env = {
            "APPRENTICE_CONNECT": endpoint,
            "APPRENTICE_NS": self.ns,
            "APPRENTICE_LOG": "WARNING",
        }
        self.node = Node("bench", self.client)
        self.children: list[subprocess.Popen[bytes]] = []
        self._n = 0

    def spawn(self, argv: list[str], name: str) -> tuple[subprocess.Popen[bytes], Path]:
        self._n += 1
        log = self.workdir / f"{self._n:02d}-{name}.log"
        out = open(log, "wb")
        p = procs.spawn(argv, env=self.env, stdout=out, stderr=subprocess.STDOUT)
        out.close()
        self.children.append(p)
        return p, log

    def role(self, role: str, name: str, *args: str) -> tuple[subprocess.Popen[bytes], Path]:
        return self.spawn(procs.python_module("services.bench.wire", "--role", role, "--name", name, *args), name)

    def wait_ready(self, name: str, timeout: float = 30.0) -> None:
        key = self.keys.alive_service(name)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.node.alive(key, timeout=0.5):
                return
            time.sleep(0.05)
        raise RuntimeError(f"benchmark worker {name} did not become ready within {timeout:g} s")

    def close(self) -> None:
        for p in self.children:
            procs.stop(p)
        self.node.close()
        self.hub.close()


def _last_json(log: Path) -> dict[str, Any]:
    for line in reversed(log.read_text(errors="replace").splitlines()):
        if line.startswith("{"):
            out: dict[str, Any] = json.loads(line)
            return out
    raise RuntimeError(f"no result in {log}:\n{log.read_text(errors='replace')[-2000:]}")


def throughput(b: Bench, kind: str, seconds: float, *, pub_kind: str = "") -> dict[str, Any]:
    pub_kind = pub_kind or kind
    key = b.keys.bench(f"tp-{kind}")
    sub, sub_log = b.role(f"sub-{kind}", f"sub-{kind}", "--key", key)
    b.wait_ready(f"sub-{kind}")
    pub, pub_log = b.role(f"pub-{pub_kind}", f"pub-{pub_kind}", "--key", key, "--seconds", str(seconds))
    if pub.wait(timeout=seconds + 60) != 0:
        raise RuntimeError(f"publisher failed: {pub_log.read_text()[-2000:]}")
    time.sleep(0.5)
    procs.stop(sub)
    r = _last_json(sub_log)
    sent = _last_json(pub_log)
    span = (r["last_ns"] - r["first_ns"]) / 1e9
    rate = (r["count"] - 1) / span if span > 0 else 0.0
    return {"msgs_per_s": rate, "received": r["count"], "sent": sent["sent"], "bad": r.get("bad", 0)}


def latency(b: Bench, kind: str, pings: int) -> dict[str, float]:
    ping, pong = b.keys.bench(f"ping-{kind}"), b.keys.bench(f"pong-{kind}")
    echo, _log = b.role(f"echo-{kind}", f"echo-{kind}", "--key", ping, "--reply", pong)
    b.wait_ready(f"echo-{kind}")
    node = b.node
    got = threading.Event()
    want: list[Any] = [None]
    warm = min(200, pings // 5)
    rtts: list[float] = []
    if kind == "proto":
        pub = node.publisher(ping, express=True)

        def on_pong(_k: str, _h: Header, msg: Telemetry) -> None:
            if msg.tick == want[0]:
                got.set()

        sub = node.subscribe(pong, Telemetry, on_pong)
        _wait_match(lambda: pub.matching)
        for i in range(warm + pings):
            want[0] = i
            got.clear()
            t0 = time.perf_counter_ns()
            pub.put(_msg(i))
            if got.wait(2.0) and i >= warm:
                rtts.append((time.perf_counter_ns() - t0) / 1e3)
        pub.close()
    else:
        payloads = [encode(_msg(i), seq=i, stamp_ns=time.time_ns(), src="bench") for i in range(warm + pings)]
        raw_pub = node.session.declare_publisher(ping, congestion_control=zenoh.CongestionControl.BLOCK, express=True)

        def on_raw(sample: zenoh.Sample) -> None:
            if sample.payload.to_bytes() == want[0]:
                got.set()

        sub = node.subscribe_raw(pong, on_raw)
        _wait_match(lambda: bool(raw_pub.matching_status))
        for i, p in enumerate(payloads):
            want[0] = p
            got.clear()
            t0 = time.perf_counter_ns()
            raw_pub.put(p)
            if got.wait(2.0) and i >= warm:
                rtts.append((time.perf_counter_ns() - t0) / 1e3)
        raw_pub.undeclare()
    sub.undeclare()
    procs.stop(echo)
    if len(rtts) < pings * 0.99:
        raise RuntimeError(f"{kind} ping-pong: only {len(rtts)} of {pings} replies")
    rtts.sort()
    return {
        "p50_us": statistics.median(rtts),
        "p99_us": rtts[min(len(rtts) - 1, int(0.99 * len(rtts)))],
        "mean_us": statistics.fmean(rtts),
    }


def _wait_match(pred: Any, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise RuntimeError("no matching subscriber")
        time.sleep(0.01)
    time.sleep(0.3)


def _msg(i: int) -> Telemetry:
    return msgspec.structs.replace(MESSAGE, tick=i, label="p")


def wire_struct() -> type:
    """A msgspec Struct of Telemetry's wire map, header keys included, plain types, no checks:
    the fastest reading of every field of a payload there is here (C, typed, no dict)."""
    hints = typing.get_type_hints(Telemetry)  # without extras: the plain types, no constraints
    header = [("schema", str), ("v", int), ("seq", int), ("stamp", int), ("src", str)]
    return msgspec.defstruct(
        "TelemetryWire",
        header + [(name, hints[name]) for name in Telemetry.__struct_fields__],
        rename={name: "_" + name for name, _ in header},
        gc=False,
    )


def codec_costs(n: int = 20_000, rounds: int = 5) -> dict[str, float]:
    """In-process cost of one Telemetry encode (``encode``, and the per-publisher ``encoder``
    ``Pub.put`` uses), validating decode (``decode``; the per-type ``decoder`` subscribers use,
    header and message; the message's own one-pass validating decoder) and parse-only read,
    microseconds: the best of ``rounds`` interleaved rounds, so that the ratios compare like with
    like on a loaded machine."""
    from protocols.codec import decode, decoder, encoder

    payload = encode(MESSAGE, seq=123456, stamp_ns=time.time_ns(), src="bench:12345:abcdef")
    parse: Callable[[bytes], Any] = msgspec.msgpack.Decoder(wire_struct()).decode
    typed = decoder(Telemetry)  # what Node.subscribe decodes with
    validated = spec_of(Telemetry).decode
    publish = encoder("bench:12345:abcdef")
    best: dict[str, float] = {}
    for _ in range(rounds):
        for name, fn in (
            ("codec_encode_us", lambda: encode(MESSAGE, seq=123456, stamp_ns=1, src="bench:12345:abcdef")),
            ("publisher_encode_us", lambda: publish(MESSAGE, 123456, 1)),
            ("codec_decode_us", lambda: decode(payload, Telemetry)),
            ("subscriber_decode_us", lambda: typed(payload, "")),
            ("validated_decode_us", lambda: validated(payload)),
            ("parse_only_us", lambda: parse(payload)),
        ):
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            best[name] = min(best.get(name, float("inf")), (time.perf_counter() - t0) / n * 1e6)
    out = {k: round(v, 3) for k, v in best.items()}
    out["validated_vs_parse_only_decode_ratio"] = round(best["validated_decode_us"] / best["parse_only_us"], 3)
    out["subscriber_vs_parse_only_decode_ratio"] = round(best["subscriber_decode_us"] / best["parse_only_us"], 3)
    return out


def recorder_step(b: Bench, rate: int, seconds: float, size: int, step: int) -> dict[str, Any]:
    out = b.workdir / f"ramp{step}.mcap"
    name = f"rec{step}"
    toy_name = f"ramp{step}"
    key = b.keys.toy(toy_name)
    rec, rec_log = b.spawn(
        procs.python_module("services.nodes.recorder", "-o", str(out), "--name", name, "--json", "--keys", key), name
    )
    b.wait_ready(name)
    count = int(rate * seconds)
    toy, toy_log = b.spawn(
        procs.python_module(
            "services.nodes.toy", "--name", toy_name, "--rate", str(rate), "--count", str(count),
            "--size", str(size), "--drop", "--exit", "--settle", "0.5",
        ),
        toy_name,
    )  # fmt: skip
    if toy.wait(timeout=seconds + 60) != 0:
        raise RuntimeError(f"toy publisher failed: {toy_log.read_text()[-2000:]}")
    time.sleep(0.3)
    procs.stop(rec, sigint_s=30.0)
    summary = _last_json(rec_log)
    row = summary["keys"].get(key, {"received": 0, "missing": 0})
    info = scan(out)
    ch = next((c for c in info.channels.values() if c.topic == key), None)
    recv_rate = 0.0
    if ch is not None and ch.count > 1 and ch.last_ns > ch.first_ns:
        recv_rate = (ch.count - 1) / ((ch.last_ns - ch.first_ns) / 1e9)
    in_file = ch.count if ch is not None else 0
    backlog_s = summary["max_backlog"] / rate
    ok = (
        row["received"] == count
        and in_file == count
        and row["missing"] == 0
        and recv_rate >= 0.9 * rate
        and backlog_s <= 0.5
    )
    out.unlink(missing_ok=True)
    return {
        "offered_msgs_per_s": rate,
        "received_msgs_per_s": round(recv_rate, 1),
        "sent": count,
        "received": row["received"],
        "in_file": in_file,
        "missing": row["missing"],
        "max_backlog": summary["max_backlog"],
        "ok": ok,
    }


def run(args: argparse.Namespace) -> int:
    try:
        ramp = [int(r) for r in str(args.ramp).split(",") if r.strip()]
    except ValueError:
        raise UsageError(f"--ramp {args.ramp!r}: expected comma-separated integers") from None
    if args.seconds <= 0 or args.ramp_seconds <= 0 or args.pings < 10 or any(r <= 0 for r in ramp):
        raise UsageError("--seconds and --ramp-seconds must be > 0, --pings >= 10, --ramp rates > 0")
    figures: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-wire-") as tmp:
        b = Bench(Path(tmp))
        try:
            print("throughput ...", file=sys.stderr, flush=True)
            raw = throughput(b, "raw", args.seconds)
            proto = throughput(b, "proto", args.seconds)
            packed = throughput(b, "msgpack", args.seconds)
            parsed = throughput(b, "parse", args.seconds, pub_kind="raw")
            print("latency ...", file=sys.stderr, flush=True)
            lat_raw = latency(b, "raw", args.pings)
            lat = latency(b, "proto", args.pings)
            figures.update(
                {
                    "message_bytes": len(encode(MESSAGE, seq=123456, stamp_ns=time.time_ns(), src="x" * 24)),
                    "throughput_seconds": args.seconds,
                    "proto_msgs_per_s": round(proto["msgs_per_s"], 1),
                    "raw_msgs_per_s": round(raw["msgs_per_s"], 1),
                    "throughput_ratio_vs_raw": round(proto["msgs_per_s"] / raw["msgs_per_s"], 4),
                    "msgpack_msgs_per_s": round(packed["msgs_per_s"], 1),
                    "throughput_ratio_vs_msgpack": round(proto["msgs_per_s"] / packed["msgs_per_s"], 4),
                    "parse_only_msgs_per_s": round(parsed["msgs_per_s"], 1),
                    "parse_only_ratio_vs_raw": round(parsed["msgs_per_s"] / raw["msgs_per_s"], 4),
                    "throughput_ratio_vs_parse_only": round(proto["msgs_per_s"] / parsed["msgs_per_s"], 4),
                    "proto_received": proto["received"],
                    "latency_p50_us": round(lat["p50_us"], 1),
                    "latency_p99_us": round(lat["p99_us"], 1),
                    "raw_latency_p50_us": round(lat_raw["p50_us"], 1),
                    "raw_latency_p99_us": round(lat_raw["p99_us"], 1),
                    "latency_ratio_vs_raw": round(lat["p50_us"] / lat_raw["p50_us"], 3),
                    "pings": args.pings,
                    **codec_costs(),
                }
            )
            if not args.skip_recorder:
                steps = []
                best = 0.0
                for i, rate in enumerate(ramp):
                    print(f"recorder at {rate} msg/s ...", file=sys.stderr, flush=True)
                    s = recorder_step(b, rate, args.ramp_seconds, args.size, i)
                    steps.append(s)
                    if not s["ok"]:
                        break
                    best = max(best, s["received_msgs_per_s"])
                figures["recorder_lossless_msgs_per_s"] = round(best, 1)
                figures["recorder_message_bytes"] = args.size
                figures["recorder_ramp"] = steps
        finally:
            b.close()
    emit(figures, as_json=args.json, title="wire: protocols vs raw zenoh; recorder lossless rate")
    return EXIT_OK


# ---------------------------------------------------------------- worker roles (children)


def _role_parser() -> argparse.ArgumentParser:
    p = service_parser("python -m services.bench.wire", "a worker of apprentice bench wire")
    p.add_argument(
        "--role",
        required=True,
        choices=[f"{side}-{kind}" for side in ("sub", "pub") for kind in ("proto", "raw", "msgpack")]
        + ["sub-parse", "echo-proto", "echo-raw"],
    )
    p.add_argument("--key", required=True)
    p.add_argument("--reply", default="")
    p.add_argument("--seconds", type=float, default=3.0)
    return p


def _role_main(args: argparse.Namespace, node: Node, stop: threading.Event) -> int:
    if args.role.startswith("sub-"):
        return _subscriber(args, node, stop)
    if args.role.startswith("pub-"):
        return _publisher(args, node, stop)
    return _echo(args, node, stop)


def _subscriber(args: argparse.Namespace, node: Node, stop: threading.Event) -> int:
    """Count what arrives until stopped, then print the count and the first and last arrival."""
    role = args.role
    n = [0, 0, 0]  # count, first, last (monotonic ns)
    clock = time.monotonic_ns
    # The counting is written out in each callback on purpose: a shared helper would add a
    # Python call to every message, a visible share of the raw side's ~0.8 us.

    if role == "sub-proto":

        def on_msg(_k: str, _h: Header, _m: Telemetry) -> None:
            t = clock()
            if n[0] == 0:
                n[1] = t
            n[0] += 1
            n[2] = t

        node.subscribe(args.key, Telemetry, on_msg)
    elif role == "sub-parse":
        parse: Callable[[bytes], Any] = msgspec.msgpack.Decoder(wire_struct()).decode

        def on_parsed(s: zenoh.Sample) -> None:
            parse(s.payload.to_bytes())
            t = clock()
            if n[0] == 0:
                n[1] = t
            n[0] += 1
            n[2] = t

        node.subscribe_raw(args.key, on_parsed)
    elif role == "sub-msgpack":
        unpackb = msgpack.unpackb

        def on_packed(s: zenoh.Sample) -> None:
            unpackb(s.payload.to_bytes())
            t = clock()
            if n[0] == 0:
                n[1] = t
            n[0] += 1
            n[2] = t

        node.subscribe_raw(args.key, on_packed)
    else:

        def on_sample(_s: zenoh.Sample) -> None:
            t = clock()
            if n[0] == 0:
                n[1] = t
            n[0] += 1
            n[2] = t

        node.subscribe_raw(args.key, on_sample)
    node.ready()
    stop.wait()
    print(json.dumps({"count": n[0], "first_ns": n[1], "last_ns": n[2], "bad": node.bad.total}), flush=True)
    return EXIT_OK


def _publisher(args: argparse.Namespace, node: Node, stop: threading.Event) -> int:
    """Put as fast as the session takes it for ``--seconds``, then print how many went out."""
    role = args.role
    sent = 0
    if role == "pub-proto":
        pub = node.publisher(args.key)
        _wait_match(lambda: pub.matching)
        put: Any = pub.put
        item: Any = MESSAGE
    elif role == "pub-msgpack":
        plain = node.session.declare_publisher(args.key, congestion_control=zenoh.CongestionControl.BLOCK)
        _wait_match(lambda: bool(plain.matching_status))
        packb, now, src, fields = msgpack.packb, time.time_ns, node.src, to_dict(MESSAGE)
        counter = iter(range(1 << 62))
        spec = spec_of(Telemetry)
        head = {"_schema": spec.schema, "_v": spec.version}

        def put_packed(m: dict[str, Any]) -> None:
            plain.put(packb({**head, "_seq": next(counter), "_stamp": now(), "_src": src, **m}))

        put, item = put_packed, fields
    else:
        raw = node.session.declare_publisher(args.key, congestion_control=zenoh.CongestionControl.BLOCK)
        _wait_match(lambda: bool(raw.matching_status))
        put = raw.put
        item = encode(MESSAGE, seq=1, stamp_ns=time.time_ns(), src=node.src)
    end = time.monotonic() + args.seconds
    mono = time.monotonic
    while not stop.is_set():
        for _ in range(1000):
            put(item)
        sent += 1000
        if mono() >= end:
            break
    time.sleep(0.3)
    print(json.dumps({"sent": sent}), flush=True)
    return EXIT_OK


def _echo(args: argparse.Namespace, node: Node, stop: threading.Event) -> int:
    """Send every message on ``--key`` straight back on ``--reply`` (the round-trip's far side)."""
    role = args.role
    if role == "echo-proto":
        back = node.publisher(args.reply, express=True)
        node.subscribe(args.key, Telemetry, lambda _k, _h, m: _ignore(back.put(m)))
    else:
        raw_back = node.session.declare_publisher(
            args.reply, congestion_control=zenoh.CongestionControl.BLOCK, express=True
        )
        node.subscribe_raw(args.key, lambda s: raw_back.put(s.payload))
    node.ready()
    stop.wait()
    return EXIT_OK


def _ignore(_value: object) -> None:
    """Drop a return value (a callback must return None)."""


def main(argv: Sequence[str] | None = None) -> int:
    return run_service("bench-worker", _role_parser(), _role_main, argv)


if __name__ == "__main__":
    sys.exit(main())
