"""``apprentice replay FILE [FILE ...]``: republish a recording byte-for-byte with its timing.

FILE is one MCAP file, or a split recording by the name it was recorded
under (``run.mcap`` for the recorder's run_000.mcap, run_001.mcap, ...), or
several files, which are replayed as one recording in receive-time order
(the parts of a split set one after another; recordings made side by side
interleaved).

Every recorded payload goes out unchanged (a raw put, no re-encoding) on the
key it was recorded on, at its recorded receive time (log_time) relative to
the first replayed message, scaled by ``--rate`` (2 = twice as fast; 0 = as
fast as the subscribers take it). Payloads that were recorded as malformed
are replayed too: a replay reproduces the traffic, bad input included.

Options: ``--keys`` / ``--exclude`` (zenoh key expressions) pick channels;
``--start-offset S`` skips the first S seconds of the recording and
``--duration S`` stops S seconds after that; ``--loop`` starts again at the
end until interrupted; ``--wait S`` waits up to S seconds for subscribers to
match before the first message, then 0.3 s more while the peer mesh forms
(so that a short file is not sent into the void).

``--clock`` publishes ``<ns>/sim/clock`` (``<ns>`` = the namespace the file
was recorded in, from its ``apprentice.recording`` metadata, else the session
namespace): if the recording holds Clock messages on that key they are
re-emitted as recorded, whatever ``--keys`` / ``--exclude`` say; if it holds
none, Clock messages are synthesized at ``--clock-hz`` (default 10, the
control period) over the replayed span, with ``tick`` counting from 0 (on every pass of ``--loop``) and
``sim_time`` = recording time since the first replayed message, stamped and
numbered by this process's own publisher.

``--to-namespace NS`` publishes every key of the recorded namespace under NS
instead (``<rec>/robot/expert/state`` -> ``NS/robot/expert/state``; the
clock as well); payloads stay byte-for-byte as recorded, and ``--keys`` /
``--exclude`` still match the recorded keys.

A truncated recording (``kill -9`` of the recorder) is replayed up to its last
complete record, with a warning that says so. A file that cannot be read is
one error line and exit code 2.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import zenoh
from tqdm import tqdm

from protocols.keys import Keys, check_namespace
from protocols.messages import Clock
from protocols.node import Node
from protocols.service import EXIT_OK, UsageError, setup_logging
from protocols.session import add_arguments as add_session_arguments
from protocols.session import settings_from_args

from .recorder.filters import KeyFilter
from .recorder.reader import FileInfo, iter_merged, recording_files, scan

CLOCK_SCHEMA = "apprentice.Clock"
SETTLE_S = 0.3


def _number(lo: float, what: str, *, strict: bool = False) -> Any:
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{what} must be a number, not {text!r}") from None
        if v < lo or (strict and v == lo) or v != v:
            raise argparse.ArgumentTypeError(f"{what} must be {'>' if strict else '>='} {lo:g}, not {text}")
        return v

    return conv


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "file",
        metavar="FILE",
        nargs="+",
        help="MCAP recording: a file, a split set by its recorded name (run.mcap for run_000.mcap, "
        "run_001.mcap, ...), or several files, replayed as one in time order",
    )
    p.add_argument(
        "--rate", type=_number(0, "--rate"), default=1.0, help="time scale (default 1; 0: as fast as possible)"
    )
    p.add_argument("--loop", action="store_true", help="start again at the end, until interrupted")
    p.add_argument("--keys", action="append", default=[], metavar="EXPR", help="replay only these keys")
    p.add_argument("--exclude", action="append", default=[], metavar="EXPR", help="leave these keys out")
    p.add_argument("--start-offset", type=_number(0, "--start-offset"), default=0.0, metavar="S", help="skip S seconds")
    p.add_argument("--duration", type=_number(0, "--duration", strict=True), metavar="S", help="replay S seconds")
    p.add_argument("--clock", action="store_true", help="publish <ns>/sim/clock from the recording")
    p.add_argument(
        "--to-namespace",
        type=_namespace,
        metavar="NS",
        help="publish the recorded namespace's keys under NS instead (payloads unchanged)",
    )
    p.add_argument(
        "--clock-hz",
        type=_number(0, "--clock-hz", strict=True),
        default=10.0,
        metavar="HZ",
        help="rate of synthesized Clock messages when none were recorded (default 10)",
    )
    p.add_argument(
        "--wait", type=_number(0, "--wait"), default=1.0, metavar="S", help="wait for subscribers (default 1 s)"
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_session_arguments(p)
    p.add_argument("--log-level", default=None, help="DEBUG, INFO, WARNING (default $APPRENTICE_LOG or INFO)")


def _namespace(text: str) -> str:
    try:
        return check_namespace(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--to-namespace {text!r}: {e}") from None


def recorded_namespace(info: FileInfo) -> str | None:
    ns = info.metadata.get("apprentice.recording", {}).get("namespace")
    try:
        return Keys(ns).ns if ns else None
    except ValueError:
        return None


class Plan:
    """Which channels of which files go out, in which window of recording time, and the clock."""

    def __init__(self, infos: list[FileInfo], args: argparse.Namespace, session_ns: str) -> None:
        self.infos = infos
        filt = KeyFilter(args.keys, args.exclude)
        ns = next((n for n in map(recorded_namespace, infos) if n), None) or session_ns
        self.recorded_ns = ns
        self.out_ns = args.to_namespace or ns
        recorded_clock_key = Keys(ns).clock
        self.clock_key = Keys(self.out_ns).clock
        # per file: channel id -> key it goes out on, for the channels that go out
        self.selected: list[dict[int, str]] = []
        recorded_clock = False
        for info in infos:
            sel = {cid: self.out_key(ch.topic) for cid, ch in info.channels.items() if filt(ch.topic)}
            clock = {
                cid: self.clock_key
                for cid, ch in info.channels.items()
                if ch.topic == recorded_clock_key and ch.schema_name == CLOCK_SCHEMA
            }
            recorded_clock = recorded_clock or bool(clock)
            if args.clock:
                sel.update(clock)
            self.selected.append(sel)
        self.keys = sorted({k for sel in self.selected for k in sel.values()})
        self.synth_clock = bool(args.clock) and not recorded_clock
        starts = [i.start_ns for i in infos if i.message_count]
        self.t0 = (min(starts) if starts else 0) + int(args.start_offset * 1e9)
        self.t1 = self.t0 + int(args.duration * 1e9) if args.duration is not None else None
        self.clock_period_ns = int(1e9 / args.clock_hz)

    def out_key(self, key: str) -> str:
        """The key a recorded key goes out on (``--to-namespace``)."""
        prefix = self.recorded_ns + "/"
        if self.out_ns != self.recorded_ns and key.startswith(prefix):
            return self.out_ns + "/" + key[len(prefix) :]
        return key

    def in_window(self, t: int) -> bool:
        return t >= self.t0 and (self.t1 is None or t < self.t1)


def _events(plan: Plan) -> Iterator[tuple[int, str, bytes]]:
    """(log_time, key, payload) of the selected messages in receive-time order; key "" = synthetic tick."""
    next_tick: int | None = None
    for i, m in iter_merged([info.path for info in plan.infos]):
        key = plan.selected[i].get(m.channel.id)
        if key is None or not plan.in_window(m.log_time):
            continue
        if plan.synth_clock:
            if next_tick is None:
                next_tick = m.log_time
            while next_tick <= m.log_time:
                yield next_tick, "", b""
                next_tick += plan.clock_period_ns
        yield m.log_time, key, m.data


def run(args: argparse.Namespace) -> int:
    log = setup_logging("replay", getattr(args, "log_level", None))
    files = recording_files(args.file)  # McapFileError: one line, exit 2
    infos = [scan(f) for f in files]
    for info in infos:
        if info.truncated:
            log.warning(
                "%s is truncated (%s): replaying the %d messages it holds",
                info.path,
                info.truncation,
                info.message_count,
            )
    if len(infos) > 1:
        log.info("replaying %d files as one recording: %s", len(infos), ", ".join(i.path for i in infos))
    settings = settings_from_args(args)
    plan = Plan(infos, args, settings.namespace)
    total = sum(1 for _t, key, _p in _events(plan) if key)
    if total == 0:
        recorded = sum(i.message_count for i in infos)
        raise UsageError(
            f"{' '.join(args.file)}: no messages to replay ({recorded} recorded; none match "
            "--keys/--exclude and the --start-offset/--duration window)"
        )
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    node = Node("replay", settings, logger=log)
    try:
        return _replay(args, node, plan, total, stop)
    finally:
        node.close()


def _replay(args: argparse.Namespace, node: Node, plan: Plan, total: int, stop: threading.Event) -> int:
    by_topic: dict[str, Any] = {
        key: node.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK) for key in plan.keys
    }
    clock_pub = node.publisher(plan.clock_key) if plan.synth_clock else None
    deadline = time.monotonic() + args.wait
    while time.monotonic() < deadline and not stop.is_set():
        if all(p.matching_status for p in by_topic.values()) and (clock_pub is None or clock_pub.matching):
            break
        time.sleep(0.01)
    stop.wait(SETTLE_S)  # a peer that has just joined can lose a first burst to route changes
    rate = args.rate
    sent = 0
    passes = 0
    tick = 0
    began = time.monotonic()
    bar = tqdm(
        total=total,
        unit="msg",
        file=sys.stderr,
        disable=args.no_progress,
        mininterval=0.5,
        desc="replay",
        dynamic_ncols=True,
    )
    try:
        while not stop.is_set():
            passes += 1
            bar.reset(total=total)
            wall0 = -1.0
            log0 = 0
            tick = 0
            for log_time, key, payload in _events(plan):
                if stop.is_set():
                    break
                if wall0 < 0:
                    wall0 = time.monotonic()
                    log0 = log_time
                if rate > 0:
                    wait = wall0 + (log_time - log0) / 1e9 / rate - time.monotonic()
                    if wait > 0.02:
                        if stop.wait(wait - 0.005):
                            break
                        wait = wall0 + (log_time - log0) / 1e9 / rate - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                if not key:
                    assert clock_pub is not None
                    clock_pub.put(
                        Clock(
                            tick=tick,
                            sim_time=(log_time - log0) / 1e9,
                            dt=plan.clock_period_ns / 1e9,
                            rtf=rate,
                        )
                    )
                    tick += 1
                    continue
                by_topic[key].put(payload)
                sent += 1
                bar.update(1)
            if not args.loop:
                break
    finally:
        bar.close()
    stop.wait(0.2)  # let the last batch leave before the session closes
    wall = time.monotonic() - began
    print(
        f"replayed {sent} messages on {len(by_topic)} keys in {wall:.2f} s"
        + (f" ({passes} passes)" if passes > 1 else "")
        + (f", {tick} synthesized clock ticks" if plan.synth_clock else "")
        + _source(plan)
        + (f", {plan.recorded_ns} -> {plan.out_ns}" if plan.out_ns != plan.recorded_ns else ""),
        flush=True,
    )
    return EXIT_OK


def _source(plan: Plan) -> str:
    n = len(plan.infos)
    cut = sum(1 for i in plan.infos if i.truncated)
    if n == 1:
        return " from a truncated file" if cut else ""
    return f" from {n} files" + (f" ({cut} truncated)" if cut else "")
