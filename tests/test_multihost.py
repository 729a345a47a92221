"""A secure run across three "hosts": Linux network namespaces joined to the router's by veth pairs.

* router host (netns R): the shipped secure router, ``apprentice run`` (the orchestrator and the
  recorder), every router-host process a client of 10.77.0.1 on R's loopback;
* sim host (netns A, veth 10.77.1.0/24): the sim and the expert, under their own ``apprentice
  launch`` of the manifest the run prints for that host (``--print-manifest``);
* learner host (netns B, veth 10.77.2.0/24): the learner, the observer and the planner, likewise.

No process of one host can reach another's except through the router: each netns has its own
loopback, and A and B reach only R. Mid-team-phase the learner host's link is cut for a few
seconds, then restored. Needs root and ``ip`` (skipped otherwise, saying which); every
namespace and process is removed on every exit path.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import ROOT, wait_for

from protocols.codec import decode
from protocols.keys import Keys
from protocols.messages import Events, RobotCmd
from services.nodes.recorder.reader import iter_messages
from services.run import procs
from services.tools import acl as acl_cli
from services.tools import certs

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(os.geteuid() != 0, reason="network namespaces need root (ip netns add)"),
    pytest.mark.skipif(shutil.which("ip") is None, reason="no ip command (iproute2) for network namespaces"),
    pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed (apprentice certs)"),
]

ROUTER_IP = "10.77.0.1"
PORT = 7447
CUT_S = 3.0
"""How long the learner host's link is down: longer than sim_host's tick timeout (2 s), so the
lockstep sees an outage, and longer than the deploy's 1.5 s lease (docs/resilience.md), so the
learner's session is dropped and must rejoin by itself when the link is back."""
ENV = {"PYTHONPATH": str(ROOT)}


def ip(*args: str) -> None:
    r = subprocess.run(["ip", *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")


@dataclass(frozen=True)
class Hosts:
    r: str
    a: str
    b: str
    cut_dev: str
    """The router's end of the learner host's veth."""


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    tag = f"ap{os.getpid() % 100000}"
    h = Hosts(f"{tag}r", f"{tag}a", f"{tag}b", f"{tag}rb")
    made: list[str] = []
    try:
        for ns in (h.r, h.a, h.b):
            ip("netns", "add", ns)
            made.append(ns)
            ip("-n", ns, "link", "set", "lo", "up")
        ip("-n", h.r, "addr", "add", f"{ROUTER_IP}/32", "dev", "lo")
        for side, ns, net in (("a", h.a, "10.77.1"), ("b", h.b, "10.77.2")):
            r_end, h_end = f"{tag}r{side}", f"{tag}{side}r"
            ip("link", "add", r_end, "type", "veth", "peer", "name", h_end)
            ip("link", "set", r_end, "netns", h.r)
            ip("link", "set", h_end, "netns", ns)
            ip("-n", h.r, "addr", "add", f"{net}.1/24", "dev", r_end)
            ip("-n", ns, "addr", "add", f"{net}.2/24", "dev", h_end)
            ip("-n", h.r, "link", "set", r_end, "up")
            ip("-n", ns, "link", "set", h_end, "up")
            ip("-n", ns, "route", "add", "default", "via", f"{net}.1")
        yield h
    finally:
        for ns in reversed(made):  # its veth ends go with it
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def in_ns(ns: str, *argv: str) -> list[str]:
    return ["ip", "netns", "exec", ns, *argv]


class Procs:
    """Processes of the test, stopped (SIGINT, then harder) in reverse order on every exit path."""

    def __init__(self, d: Path) -> None:
        self.d = d
        self.started: list[tuple[str, subprocess.Popen[bytes]]] = []

    def start(self, name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        with open(self.d / f"{name}.out", "wb") as out:
            p = procs.spawn(argv, env=ENV, stdout=out, stderr=subprocess.STDOUT, cwd=str(ROOT))
        self.started.append((name, p))
        return p

    def log(self, name: str) -> str:
        return (self.d / f"{name}.out").read_text(errors="replace")

    def stop_all(self) -> None:
        for _, p in reversed(self.started):
            procs.stop(p, sigint_s=15.0, sigterm_s=5.0)


def test_a_secure_run_across_hosts_survives_a_cut_of_the_learner_hosts_link(hosts: Hosts, tmp_path: Path) -> None:
    ns = f"mh{os.getpid()}"
    endpoint = f"tls/{ROUTER_IP}:{PORT}"
    assert certs.main(["--out", str(tmp_path / "certs"), "--host", ROUTER_IP]) == 0
    creds = ["--credentials", str(tmp_path / "credentials"), "--certs", str(tmp_path / "certs")]
    assert acl_cli.main([*creds, "--namespace", ns, "--connect", endpoint]) == 0
    # the shipped secure files as they are, but for the namespace and the router's address
    for name in ("router.toml", "run.toml"):
        text = (ROOT / "deploy" / "secure" / name).read_text()
        text = text.replace('namespace = "apprentice"', f'namespace = "{ns}"')
        (tmp_path / name).write_text(text.replace("tls/127.0.0.1:7447", endpoint))
    host_file = ROOT / "deploy" / "hosts.example.toml"
    out = tmp_path / "run"
    run_args = ["--config", str(tmp_path / "run.toml"), "--hosts", str(host_file), "--out", str(out),
                "--trials", "1", "--n-debris", "6", "--episodes", "100", "--team-limit", "400"]  # fmt: skip
    cli = [sys.executable, "-m", "services.cli"]
    ps = Procs(tmp_path)
    try:
        router = ps.start("router", in_ns(hosts.r, *cli, "router", "--config", str(tmp_path / "router.toml"),
                                          "--acl-namespace", ns))  # fmt: skip
        assert wait_for(lambda: "listening on" in ps.log("router") or router.poll() is not None, 60), ps.log("router")
        for host, netns in (("simhost", hosts.a), ("learnerhost", hosts.b)):
            manifest = tmp_path / f"{host}.toml"
            r = subprocess.run([*cli, "run", *run_args, "--print-manifest", host], cwd=ROOT, capture_output=True,
                               text=True, timeout=60)  # fmt: skip
            assert r.returncode == 0, r.stderr
            manifest.write_text(r.stdout)
            ps.start(host, in_ns(netns, *cli, "launch", str(manifest), "--config", str(tmp_path / "run.toml"),
                                 "--skip-remote", "--role", "operator", "--log-dir", str(tmp_path / f"logs_{host}"),
                                 "--quiet"))  # fmt: skip
        # a watcher on the router's host (the operator role may subscribe to everything): when
        # does the team phase start
        watch = ps.start("watch", in_ns(hosts.r, *cli, "topic", "echo", "run/phase", "--json", "--config",
                                        str(tmp_path / "credentials" / "operator.toml")))  # fmt: skip
        run = ps.start("run", in_ns(hosts.r, *cli, "run", *run_args, "--json", "--no-progress"))
        cut_at: list[float] = []

        def team_started() -> bool:
            return any('"team"' in line and '"started"' in line for line in ps.log("watch").splitlines())

        def cut() -> None:
            if not wait_for(lambda: team_started() or run.poll() is not None, 300):
                return
            time.sleep(0.3)  # inside the team phase: its first ticks
            if run.poll() is not None:
                return
            cut_at.append(time.monotonic())
            ip("-n", hosts.r, "link", "set", hosts.cut_dev, "down")
            time.sleep(CUT_S)
            ip("-n", hosts.r, "link", "set", hosts.cut_dev, "up")

        cutter = threading.Thread(target=cut, daemon=True)
        cutter.start()
        rc = run.wait(timeout=600)
        cutter.join(30)
        run_log = ps.log("run")
        sim_log = (tmp_path / "logs_simhost" / "sim.log").read_text()
        assert rc == 0, run_log[-3000:]
        assert cut_at, f"the team phase was never seen starting: {ps.log('watch')[-2000:]}"
        assert watch.poll() is None
    finally:
        ps.stop_all()
    metrics = json.loads(run_log.strip().splitlines()[-1])
    # the expert sorted all of its debris alone; the team finished the table
    assert metrics["expert"]["sorted_correct"] == [6] and metrics["expert"]["ended"] == ["done"]
    assert metrics["team"]["ended"] == ["done"], metrics["team"]
    keys = Keys(ns)
    timeout_ticks: list[int] = []
    learner_ticks: list[int] = []
    for msg in iter_messages(out / "recording.mcap"):
        if msg.key == keys.events:
            _, ev = decode(msg.data, Events)
            if any(e.kind == "controller_timeout" and "learner" in e.robots for e in ev.events):
                timeout_ticks.append(ev.tick)
        elif msg.key == keys.robot_cmd("learner"):
            learner_ticks.append(decode(msg.data, RobotCmd)[1].tick)
    # the sim held the learner still while its controller missed ticks, and said so ...
    assert timeout_ticks, "no controller_timeout of the learner in sim/events"
    # ... and the learner resumed: it answered ticks after the outage, in the same session
    assert sum(1 for t in learner_ticks if t > max(timeout_ticks)) > 5, (timeout_ticks, learner_ticks[-5:])
    assert "missed tick" in sim_log
    # the lease dropped the learner's session during the cut; it rejoined on its own once the link was back
    gone = sim_log.rfind("controller learner gone")
    assert gone < 0 or sim_log.find("controller learner alive", gone) > gone, sim_log[-3000:]
    # the recorder, on the router's host, says per key what it received and missed; the learner
    # host's keys are there (it publishes in answer to ticks, so an outage without ticks loses none)
    table = (out / "logs" / "recorder.log").read_text()
    rows = {line.split()[0]: line.split()[1:] for line in table.splitlines() if line.startswith(f"  {ns}/")}
    for key in (keys.robot_cmd("learner"), keys.mdp_state("expert")):
        assert key in rows and int(rows[key][1]) > 0, (key, table[-2000:])
    # nothing crashed: no traceback anywhere, every launcher ended by its signal, not a failure
    for log in [*out.joinpath("logs").glob("*.log"), *tmp_path.glob("logs_*/*.log"), *tmp_path.glob("*.out")]:
        assert "Traceback" not in log.read_text(errors="replace"), log
