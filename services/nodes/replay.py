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

A replay can be steered while it runs: it answers ``<ns>/replay/control``
(``<ns>`` = the namespace it publishes into, so ``--to-namespace``'s) with a
:class:`~protocols.messages.ReplayStatus` for each
:class:`~protocols.messages.ReplayControl` - ``pause``, ``resume``, ``seek T``
(to T seconds of recording time after the window's start; paused stays
paused), ``rate R`` (from the next message on), ``step N`` (while paused: the
next N messages at once, then paused again; the answer comes once they are
out) and ``status``; ``apprentice replay-ctl`` asks it. ``--start-paused``
waits for subscribers, then holds before the first message until resumed or
stepped; ``--stay`` holds at the end (state ``ended``) instead of exiting, so
that a seek can play it again. A replay also declares ``alive/service/replay``
and answers ``<ns>/nodes/replay`` like every service (``apprentice node
list``).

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
from protocols.messages import Clock, ReplayControl, ReplayStatus
from protocols.node import Node
from protocols.service import EXIT_FAILED, EXIT_OK, UsageError, setup_logging
from protocols.session import add_arguments as add_session_arguments
from protocols.session import require_hub, settings_from_args
from services.nodes.recorder.filters import KeyFilter
from services.nodes.recorder.reader import FileInfo, iter_merged, recording_files, scan
from services.tools.introspect import live_run_on_hub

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
    p.add_argument(
        "--start-paused",
        action="store_true",
        help="hold before the first message until resumed or stepped (apprentice replay-ctl; default: play)",
    )
    p.add_argument(
        "--stay",
        action="store_true",
        help="at the end, hold (state 'ended') until a seek or Ctrl-C instead of exiting (default: exit)",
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
        self.end = self.t0
        """Recording time of the window's last message (set once the window has been read)."""

    def out_key(self, key: str) -> str:
        """The key a recorded key goes out on (``--to-namespace``)."""
        prefix = self.recorded_ns + "/"
        if self.out_ns != self.recorded_ns and key.startswith(prefix):
            return self.out_ns + "/" + key[len(prefix) :]
        return key

    def in_window(self, t: int) -> bool:
        return t >= self.t0 and (self.t1 is None or t < self.t1)


def _events(plan: Plan, start: int = 0, grid: int | None = None) -> Iterator[tuple[int, str, bytes]]:
    """(log_time, key, payload) of the selected messages in receive-time order; key "" = synthetic tick.

    From recording time ``start`` on (a seek); synthetic ticks fall on ``grid`` + k periods
    (the pass's first message; by default the first message from ``start`` on)."""
    next_tick: int | None = None
    for i, m in iter_merged([info.path for info in plan.infos]):
        key = plan.selected[i].get(m.channel.id)
        if key is None or m.log_time < start or not plan.in_window(m.log_time):
            continue
        if plan.synth_clock:
            if next_tick is None:
                g = m.log_time if grid is None else grid
                next_tick = g + -(-(m.log_time - g) // plan.clock_period_ns) * plan.clock_period_ns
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
    total = 0
    last = plan.t0
    for t, key, _p in _events(plan):
        if key:
            total += 1
            last = t
    plan.end = last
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
    require_hub(settings)  # NoHub: one line naming the endpoint and how to start a hub, exit 1
    node = Node("replay", settings, logger=log)
    try:
        return _replay(args, node, plan, total, stop)
    finally:
        node.close()


class Refused(UsageError):
    """A control request that cannot be done now (the reply error says why)."""


class Steering:
    """What the control queryable sets and the playing loop obeys, under one condition variable.

    Every change of pause, rate or position bumps ``generation``: the loop then takes the next
    message as its new time origin, so that a resume or a new rate never tries to catch up with
    the time spent paused or played at the old rate."""

    def __init__(self, plan: Plan, total: int, *, paused: bool, rate: float) -> None:
        self.cond = threading.Condition()
        self.plan = plan
        self.total = total
        self.paused = paused
        self.rate = rate
        self.steps = 0
        self.seek_to: int | None = None
        self.generation = 0
        self.state = "waiting"
        self.position = plan.t0
        self.next_key = ""
        self.sent = 0
        self.passes = 0
        self.finished = False
        """The replay is over (a signal, or the end without --stay/--loop): no request waits any more."""

    def status(self, refused: str = "") -> ReplayStatus:
        with self.cond:
            return ReplayStatus(
                ok=not refused,
                detail=refused[:4096],
                state=self.state,
                position_s=max(0.0, (self.position - self.plan.t0) / 1e9),
                duration_s=max(0.0, (self.plan.end - self.plan.t0) / 1e9),
                rate=self.rate,
                sent=self.sent,
                total=self.total,
                next_key=self.next_key[:512],
                passes=self.passes,
            )

    def handle(self, _key: str, req: ReplayControl | None) -> ReplayStatus:
        """One control request (the queryable's handler); one that cannot be done now changes
        nothing and is answered ``ok=False`` with the reason."""
        try:
            return self._apply(req)
        except Refused as e:
            return self.status(str(e))

    def _apply(self, req: ReplayControl | None) -> ReplayStatus:
        if req is None:
            raise Refused("a control request needs a ReplayControl payload")
        with self.cond:
            if req.op == "status":
                return self.status()
            {"pause": self._pause, "resume": self._resume, "rate": self._rate, "seek": self._seek, "step": self._step}[
                req.op
            ](req)
            self.generation += 1
            self.cond.notify_all()
            if req.op in ("step", "seek"):  # answer once the messages are out / the seek is taken
                self._settle(self.generation)
            elif req.op in ("pause", "resume"):  # answer with the state after the request, not before it
                self._settle_state(self.generation, "paused" if req.op == "pause" else "playing")
        return self.status()

    def _settle_state(self, gen: int, want: str, timeout: float = 5.0) -> None:
        """Wait (holding the condition) until the playing loop has taken the pause or resume (it sets
        ``state`` at its next message), the replay has ended or is not playing yet, or another request."""
        deadline = time.monotonic() + timeout
        while self.state != want and self.state in ("playing", "paused") and self.generation == gen:
            left = deadline - time.monotonic()
            if left <= 0 or self.finished:
                return
            self.cond.wait(left)

    def _pause(self, _req: ReplayControl) -> None:
        self.paused = True

    def _resume(self, _req: ReplayControl) -> None:
        self.paused, self.steps = False, 0

    def _rate(self, req: ReplayControl) -> None:
        self.rate = req.rate

    def _seek(self, req: ReplayControl) -> None:
        duration = (self.plan.end - self.plan.t0) / 1e9
        if req.time > duration:
            raise Refused(f"seek {req.time:g}: beyond the end of the replayed window ({duration:.3f} s)")
        self.seek_to = self.position = self.plan.t0 + round(req.time * 1e9)
        self.next_key = ""

    def _step(self, req: ReplayControl) -> None:
        if self.state == "ended":
            raise Refused("step: the replay is at its end (seek first)")
        if not self.paused:
            raise Refused(f"step: the replay is {self.state}, not paused (pause it first)")
        self.steps += req.count

    def _settle(self, gen: int, timeout: float = 5.0) -> None:
        """Wait (holding the condition) until the steps are sent and the seek taken, or another request."""
        deadline = time.monotonic() + timeout
        while (self.steps or self.seek_to is not None) and self.generation == gen and not self.finished:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            self.cond.wait(left)


NEXT, SEEK, STOP = 0, 1, 2


class Player:
    """The playing loop: passes over the window, each message held by the :class:`Steering`."""

    def __init__(
        self, args: argparse.Namespace, node: Node, plan: Plan, steer: Steering, stop: threading.Event
    ) -> None:
        self.args, self.plan, self.steer, self.stop = args, plan, steer, stop
        self.by_topic: dict[str, Any] = {
            key: node.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            for key in plan.keys
        }
        self.clock_pub = node.publisher(plan.clock_key) if plan.synth_clock else None
        self.tick = 0
        self.grid: int | None = None
        self.bar: Any = None
        self.heard: set[str] = set()
        """Keys whose publisher matched a subscriber at some look (twice a second while playing)."""
        self._looked = 0.0

    def look(self) -> None:
        """Which keys someone hears now (zenoh's matching status); at most twice a second."""
        now = time.monotonic()
        if now - self._looked < 0.5:
            return
        self._looked = now
        self.heard.update(k for k, p in self.by_topic.items() if k not in self.heard and _matching(p))

    def wait_for_subscribers(self) -> None:
        deadline = time.monotonic() + self.args.wait
        while time.monotonic() < deadline and not self.stop.is_set():
            if all(_matching(p) for p in self.by_topic.values()) and (
                self.clock_pub is None or self.clock_pub.matching
            ):
                break
            time.sleep(0.01)
        self.stop.wait(SETTLE_S)  # a peer that has just joined can lose a first burst to route changes

    def run(self) -> None:
        """Passes until the end (``--loop``: until a signal; ``--stay``: hold there for a seek)."""
        steer, cond = self.steer, self.steer.cond
        start, new_pass = 0, True
        while not self.stop.is_set():
            if new_pass:
                with cond:
                    steer.passes += 1
                self.bar.reset(total=steer.total)
                self.grid = None
            outcome = self.play(start)
            if outcome == STOP or self.stop.is_set():
                return
            if outcome == SEEK:
                start, new_pass = self.take_seek(), False
                continue
            start, new_pass = 0, True
            if self.args.loop:
                continue
            if not self.args.stay or not self.hold_at_end():
                return
            start, new_pass = self.take_seek(), False

    def take_seek(self) -> int:
        with self.steer.cond:
            start, self.steer.seek_to = self.steer.seek_to or self.plan.t0, None
            self.steer.position = start
            self.steer.cond.notify_all()
        return start

    def hold_at_end(self) -> bool:
        """``--stay``: state 'ended' until a seek (True) or a signal (False)."""
        steer = self.steer
        with steer.cond:
            steer.state, steer.position, steer.next_key = "ended", self.plan.end, ""
            steer.cond.notify_all()
            while steer.seek_to is None and not self.stop.is_set():
                steer.cond.wait(0.25)
            return steer.seek_to is not None and not self.stop.is_set()

    def play(self, start: int) -> int:
        """One run through the window from recording time ``start``: NEXT at its end, else SEEK or STOP."""
        steer, cond = self.steer, self.steer.cond
        wall0, log0, gen0 = -1.0, 0, -1
        for log_time, key, payload in _events(self.plan, start, self.grid):
            if self.grid is None:
                self.grid = log_time
            outcome, stepping = _gate(steer, self.stop, log_time, key)
            if outcome != NEXT:
                return outcome
            with cond:
                if steer.generation != gen0 or wall0 < 0:  # a new time origin after any control request
                    gen0, wall0, log0 = steer.generation, time.monotonic(), log_time
                rate = steer.rate
            if not stepping and rate > 0:
                outcome, changed = _wait_due(steer, self.stop, wall0 + (log_time - log0) / 1e9 / rate, gen0)
                if outcome == NEXT and changed:  # paused, seeked or a new rate meanwhile: ask the gate again
                    outcome, stepping = _gate(steer, self.stop, log_time, key)
                    with cond:
                        gen0, wall0, log0, rate = steer.generation, time.monotonic(), log_time, steer.rate
                if outcome != NEXT:
                    return outcome
            self.send(log_time, key, payload, rate, stepping)
        return NEXT

    def send(self, log_time: int, key: str, payload: bytes, rate: float, stepping: bool) -> None:
        if not key:
            assert self.clock_pub is not None and self.grid is not None
            self.tick = round((log_time - self.grid) / self.plan.clock_period_ns)
            period = self.plan.clock_period_ns / 1e9
            self.clock_pub.put(Clock(tick=self.tick, sim_time=(log_time - self.grid) / 1e9, dt=period, rtf=rate))
            self.tick += 1
            return
        self.by_topic[key].put(payload)
        self.look()
        self.bar.update(1)
        with self.steer.cond:
            self.steer.sent += 1
            self.steer.position = log_time
            if stepping and self.steer.steps > 0:
                self.steer.steps -= 1
            self.steer.cond.notify_all()


def _matching(pub: Any) -> bool:
    """Whether a subscriber matches the publisher now. zenoh's ``matching_status`` is a MatchingStatus,
    always truthy (its stub says bool): the answer is its ``matching``."""
    status = pub.matching_status
    return bool(getattr(status, "matching", status))


def _replay(args: argparse.Namespace, node: Node, plan: Plan, total: int, stop: threading.Event) -> int:
    steer = Steering(plan, total, paused=args.start_paused, rate=args.rate)
    player = Player(args, node, plan, steer, stop)
    node.queryable(Keys(plan.out_ns).replay_control, ReplayControl, steer.handle)
    node.ready()
    player.wait_for_subscribers()
    began = time.monotonic()
    player.bar = tqdm(
        total=total,
        unit="msg",
        file=sys.stderr,
        disable=args.no_progress,
        mininterval=0.5,
        desc="replay",
        dynamic_ncols=True,
    )
    try:
        player.run()
    finally:
        player.bar.close()
        with steer.cond:
            steer.state, steer.finished = "ended", True
            steer.cond.notify_all()
    stop.wait(0.2)  # let the last batch leave before the session closes
    player._looked = 0.0
    player.look()
    wall = time.monotonic() - began
    passes = steer.passes
    if steer.sent and not player.heard:  # not a success: the messages went nowhere
        print(
            f"apprentice replay: failed: sent {steer.sent} messages on {len(player.by_topic)} keys in {wall:.2f} s, "
            "but no subscriber matched any of them: nothing heard them (start the listener first, or give "
            f"--wait S to wait for one){live_run_on_hub(node.settings)}",
            file=sys.stderr,
            flush=True,
        )
        return EXIT_FAILED
    print(
        f"replayed {steer.sent} messages on {len(player.by_topic)} keys in {wall:.2f} s"
        + (f" ({passes} passes)" if passes > 1 else "")
        + (f", {player.tick} synthesized clock ticks" if plan.synth_clock else "")
        + _source(plan)
        + (f", {plan.recorded_ns} -> {plan.out_ns}" if plan.out_ns != plan.recorded_ns else ""),
        flush=True,
    )
    return EXIT_OK


def _gate(steer: Steering, stop: threading.Event, log_time: int, key: str) -> tuple[int, bool]:
    """Hold while paused with no step to do; (NEXT, stepping) once the message may go, else SEEK or STOP."""
    with steer.cond:
        while True:
            if stop.is_set():
                return STOP, False
            if steer.seek_to is not None:
                return SEEK, False
            if not steer.paused:
                steer.state = "playing"
                return NEXT, False
            if steer.steps > 0:  # a step (synthetic ticks before the stepped message go with it)
                return NEXT, True
            steer.state, steer.position, steer.next_key = "paused", log_time, key
            steer.cond.notify_all()
            steer.cond.wait(0.25)


def _wait_due(steer: Steering, stop: threading.Event, due: float, gen0: int) -> tuple[int, bool]:
    """Wait until wall time ``due``; (NEXT, whether a control request came meanwhile), or STOP."""
    with steer.cond:
        while True:
            if stop.is_set():
                return STOP, False
            if steer.generation != gen0:
                return NEXT, True
            left = due - time.monotonic()
            if left <= 0.005:
                break
            steer.cond.wait(min(left - 0.004, 0.25))
    if left > 0:
        time.sleep(left)
    return NEXT, False


def _source(plan: Plan) -> str:
    n = len(plan.infos)
    cut = sum(1 for i in plan.infos if i.truncated)
    if n == 1:
        return " from a truncated file" if cut else ""
    return f" from {n} files" + (f" ({cut} truncated)" if cut else "")
