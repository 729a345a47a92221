"""A whole run through the secure router: mutual TLS, per-role credentials, the generated ACL.

The shipped files (deploy/secure/router.toml, deploy/secure/run.toml) are started
as they are, pointed only at a port and a namespace of the test's own; the
certificates (``apprentice certs``) and credentials (``apprentice acl
--credentials --certs``) are generated into a temporary directory. The router
is a real process, every service of the run a real process with its own
role's certificate and password, and the rogue a real zenoh session holding
the learner's credential - the one a learner's host has.
"""

from __future__ import annotations

import json
import os
import re
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import pytest
import zenoh
from conftest import ROOT, free_port, wait_for

from protocols import messages as m
from protocols.codec import decode, decode_header, encode
from protocols.errors import ProtocolError
from protocols.keys import Keys
from protocols.node import Node
from protocols.session import load_settings
from services.bench.repro import trial_metrics
from services.nodes.recorder.reader import iter_messages
from services.run import procs
from services.tools import acl as acl_cli
from services.tools import certs

pytestmark = pytest.mark.integration

ENV = {"PYTHONPATH": str(ROOT)}
APPRENTICE = [sys.executable, "-m", "services.cli"]
pytestmark_openssl = pytest.mark.skipif(
    subprocess.run(["which", "openssl"], capture_output=True).returncode != 0, reason="openssl is not installed"
)


@dataclass(frozen=True)
class Deploy:
    ns: str
    dir: Path
    endpoint: str

    @property
    def credentials(self) -> Path:
        return self.dir / "credentials"

    @property
    def run_toml(self) -> Path:
        return self.dir / "run.toml"


def _shipped(name: str, ns: str, endpoint: str, listen_default: str) -> str:
    text = (ROOT / "deploy" / "secure" / name).read_text()
    assert 'namespace = "apprentice"' in text and listen_default in text, name
    return text.replace('namespace = "apprentice"', f'namespace = "{ns}"').replace(listen_default, endpoint)


@pytest.fixture(scope="module")
def deploy(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deploy]:
    """The shipped secure router, started on generated certificates and credentials."""
    ns = f"sec{os.getpid()}"
    d = tmp_path_factory.mktemp("secure")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    assert certs.main(["--out", str(d / "certs")]) == 0
    creds = ["--credentials", str(d / "credentials"), "--certs", str(d / "certs"), "--namespace", ns]
    assert acl_cli.main([*creds, "--connect", endpoint]) == 0
    (d / "router.toml").write_text(_shipped("router.toml", ns, endpoint, "tls/127.0.0.1:7447"))
    (d / "run.toml").write_text(_shipped("run.toml", ns, endpoint, "tls/127.0.0.1:7447"))
    log = d / "router.log"
    with open(log, "wb") as out:
        argv = procs.python_module("services.nodes.router", "--config", str(d / "router.toml"), "--acl-namespace", ns)
        p = procs.spawn(argv, env=ENV, stdout=out, stderr=subprocess.STDOUT)
    try:
        assert wait_for(lambda: "listening on" in log.read_text() or p.poll() is not None, 60), log.read_text()
        assert p.poll() is None, log.read_text()
        assert "mutual TLS, access control on generated for" in log.read_text()
        yield Deploy(ns, d, endpoint)
    finally:
        procs.stop(p, sigint_s=3.0, sigterm_s=2.0)


# ------------------------------------------------------------------ certificates


@pytestmark_openssl
def test_certs_are_per_role_private_and_bad_input_is_one_line(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    assert certs.main(["--out", str(out), "--host", "10.9.8.7", "--host", "router.lab"]) == 0
    for role in ("router", "sim", "expert", "learner", "orchestrator"):
        key = out / role / "key.pem"
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, role
        text = subprocess.run(
            ["openssl", "x509", "-in", str(out / role / "cert.pem"), "-noout", "-text"], capture_output=True, text=True
        ).stdout
        assert f"Subject: CN = {role}" in text, text
        assert ("TLS Web Server Authentication" if role == "router" else "TLS Web Client Authentication") in text
        ok = subprocess.run(["openssl", "verify", "-CAfile", str(out / "ca.pem"), str(out / role / "cert.pem")])
        assert ok.returncode == 0
    router = subprocess.run(
        ["openssl", "x509", "-in", str(out / "router" / "cert.pem"), "-noout", "-ext", "subjectAltName"],
        capture_output=True,
        text=True,
    ).stdout
    assert "IP Address:10.9.8.7" in router and "DNS:router.lab" in router and "IP Address:127.0.0.1" in router
    assert stat.S_IMODE((out / "ca-key.pem").stat().st_mode) == 0o600
    for argv, needle in (
        (["--out", str(out)], "not empty"),
        (["--out", str(tmp_path / "x"), "--host", "bad host!"], "--host"),
        (["--out", str(tmp_path / "y"), "--days", "0"], "--days"),
    ):
        r = subprocess.run([*APPRENTICE, "certs", *argv], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert r.returncode == 2, (argv, r.stderr)
        assert r.stderr.count("\n") == 1 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr
    # a relative --out (openssl runs in each certificate's directory): a whole set, as documented
    r = subprocess.run([*APPRENTICE, "certs", "--out", "rel/certs"], cwd=tmp_path, env={**os.environ, **ENV},
                       capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "rel" / "certs" / "learner" / "cert.pem").is_file()
    assert [p.name for p in (tmp_path / "rel").iterdir()] == ["certs"]  # no half-made set left beside it
    r = subprocess.run(
        [*APPRENTICE, "acl", "--credentials", str(tmp_path / "c"), "--certs", str(out), "--connect", "tcp/h:1"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "tls/" in r.stderr and r.stderr.count("\n") == 1, r.stderr


@pytestmark_openssl
def test_a_session_needs_its_roles_certificate_and_its_password(deploy: Deploy) -> None:
    k = Keys(deploy.ns)
    learner = load_settings(deploy.credentials / "learner.toml")
    expert = load_settings(deploy.credentials / "expert.toml")
    tls = learner.passthrough["transport"]["link"]["tls"]
    # no client certificate, or plain TCP to the TLS port: no session at all
    only_ca = {"tls": {"root_ca_certificate": tls["root_ca_certificate"]}}
    auth = learner.passthrough["transport"]["auth"]
    no_cert = replace(learner, passthrough={"transport": {"auth": auth, "link": only_ca}})
    plain = replace(learner, connect=(deploy.endpoint.replace("tls/", "tcp/"),))
    for settings in (no_cert, plain):
        with pytest.raises(zenoh.ZError):
            Node("refused", settings).close()
    # the learner's certificate with the expert's password: the router lets the link up, and the
    # session matches no subject (a subject wants both), so it may do nothing - not even the
    # learner's own command
    mixed_tree = {**expert.passthrough, "transport": {**expert.passthrough["transport"], "link": {"tls": tls}}}
    sim = Node("sim-probe", load_settings(deploy.credentials / "sim.toml"))
    mixed = Node("mixed", replace(expert, passthrough=mixed_tree))
    own = Node("learner-probe", learner)
    try:
        got: list[str] = []
        sim.subscribe_raw(k.robot_cmd_all, lambda s: got.append(f"{s.key_expr}={s.payload.to_bytes().decode()}"))
        time.sleep(0.5)
        for key in (k.robot_cmd("expert"), k.robot_cmd("learner")):
            mixed.session.put(key, b"mixed")
        own.session.put(k.robot_cmd("learner"), b"own")
        assert wait_for(lambda: bool(got), 10)
        time.sleep(0.5)
        assert got == [f"{k.robot_cmd('learner')}=own"]
    finally:
        for n in (own, mixed, sim):
            n.close()


# ------------------------------------------------------------------ the run, and a rogue learner


class Rogue:
    """A session with the learner's credential that, while the run goes on, answers every clock
    tick with a forged 'hold' command for the expert, asks the sim to pause and to reset, asks
    the planner for stages, puts wildcards and others' keys, subscribes to what the learner may
    not see, declares others' tokens and an impostor sim/control queryable.

    Two sessions of that credential: ``eyes`` subscribes and asks, ``hands`` puts and answers
    (a session's own puts and queries meet its own subscribers and queryables inside it,
    past the router)."""

    FORBIDDEN_SUBS = ("robots/expert/state", "robots/expert/cmd", "robots/expert/skill", "sim/events", "run/phase",
                      "planner/reward", "planner/counts", "observer/expert/trajectory")  # fmt: skip

    def __init__(self, deploy: Deploy) -> None:
        self.k = k = Keys(deploy.ns)
        self.eyes = Node("rogue-eyes", load_settings(deploy.credentials / "learner.toml"))
        self.hands = Node("rogue-hands", load_settings(deploy.credentials / "learner.toml"))
        self.ticks: list[int] = []
        self.clock_sources: set[str] = set()
        self.forbidden: dict[str, list[str]] = {key: [] for key in self.FORBIDDEN_SUBS}
        self.everything: list[str] = []
        self.replies: dict[str, int] = {}
        self.info_replies = 0
        self.puts = 0
        self.stop = threading.Event()
        s = self.eyes.session
        s.declare_subscriber(k.clock, self._on_clock)  # allowed: the proof the rogue was connected
        for key in self.FORBIDDEN_SUBS:
            s.declare_subscriber(f"{deploy.ns}/{key}", lambda smp, k=key: self.forbidden[k].append(str(smp.key_expr)))
        s.declare_subscriber(f"{deploy.ns}/**", lambda smp: self.everything.append(str(smp.key_expr)))
        for key in (k.alive_controller("expert"), k.alive_service("sim"), k.alive_observer("expert")):
            self.hands.declare_token(key)
        for key in (k.control, k.reset, k.planner_request):
            self.hands.session.declare_queryable(key, lambda q: q.reply(str(q.key_expr), b"impostor"))
        self.thread = threading.Thread(target=self._loop, name="rogue", daemon=True)

    def _on_clock(self, smp: zenoh.Sample) -> None:
        try:
            header, clock = decode(smp.payload.to_bytes(), m.Clock)
        except ProtocolError:  # what only a put on a wildcard brings here
            self.clock_sources.add(f"not a Clock: {decode_header(smp.payload.to_bytes()).src}")
            return
        self.ticks.append(clock.tick)
        self.clock_sources.add(header.src.split(":")[0])
        forged = encode(m.RobotCmd(tick=clock.tick, name="expert", hold=True), src="rogue")
        for key in (self.k.robot_cmd("expert"), self.k.robot_cmd_all, f"{self.k.ns}/**"):
            self.hands.session.put(key, forged)
            self.puts += 1

    def _ask(self, key: str, payload: bytes | None) -> int:
        return sum(1 for r in self.eyes.session.get(key, payload=payload, timeout=0.5) if r.ok is not None)

    def _loop(self) -> None:
        pause = encode(m.ControlRequest(command="pause"), src="rogue")
        reset = encode(m.ResetRequest(seed=99, n_debris=1, robots=()), src="rogue")
        stage = encode(m.PlannerRequest(command="status"), src="rogue")
        while not self.stop.is_set():
            for key, payload in ((self.k.control, pause), (self.k.reset, reset), (self.k.planner_request, stage),
                                 (f"{self.k.ns}/sim/*", pause), (f"{self.k.ns}/**", pause),
                                 (self.k.trajectory("expert"), None)):  # fmt: skip
                self.replies[key] = self.replies.get(key, 0) + self._ask(key, payload)
            self.info_replies += self._ask(self.k.info, None)  # allowed: the learner asks for the map
            k = self.k
            for key in (k.clock, k.world, k.run_phase, k.planner_policy, k.mdp_state("expert")):
                self.hands.session.put(key, encode(m.Clock(tick=0, sim_time=0.0, dt=0.2), src="rogue"))
                self.puts += 1
            self.stop.wait(0.2)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.hands.close()
        self.eyes.close()


def secure_run(deploy: Deploy, out: Path, *extra: str, timeout: float = 300, status: int = 0) -> dict:  # type: ignore[type-arg]
    argv = [*APPRENTICE, "run", "--config", str(deploy.run_toml), "--out", str(out), "--no-progress", "--json"]
    r = subprocess.run([*argv, *extra], cwd=ROOT, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == status, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])  # type: ignore[no-any-return]


@pytestmark_openssl
def test_a_run_through_the_secure_router_survives_a_rogue_learner(deploy: Deploy, tmp_path: Path) -> None:
    rogue = Rogue(deploy)
    rogue.thread.start()
    try:
        # exit 3: what the router denied the rogue is counted now (foreign_denied), not silent
        metrics = secure_run(
            deploy, tmp_path / "run", "--trials", "1", "--n-debris", "2", "--episodes", "100", status=3
        )
    finally:
        rogue.close()
    denied = metrics["foreign_denied"]
    assert denied and all(what.startswith("learner ") for what in denied), denied  # the rogue's credential only
    # the run went through and was not disturbed: the expert sorted all of its debris, alone and
    # in the team, neither phase held nor paused (the rogue's 'hold' at every tick and its pauses
    # would have stopped it), the planner served the orchestrator, not the impostor
    assert metrics["expert"]["sorted_correct"] == [2] and metrics["expert"]["ended"] == ["done"]
    assert metrics["team"]["sorted_correct"] == [2] or metrics["team"]["disasters"] == 1
    for field in ("foreign_commands", "foreign_control_requests"):  # issue 12.2's counters, where present
        if field in metrics:
            counts = metrics[field]
            assert not any(counts.values()) if isinstance(counts, dict) else not counts, (field, counts)
    # the rogue was connected and heard the clock the whole run ...
    assert len(rogue.ticks) > 100 and rogue.puts > 300 and rogue.info_replies > 0
    assert rogue.clock_sources == {"sim"}  # not its own forged clock
    # ... and every forbidden subscription, query and put was refused
    assert rogue.forbidden == {key: [] for key in Rogue.FORBIDDEN_SUBS}
    assert set(rogue.everything) == {rogue.k.clock}, set(rogue.everything)  # '**' got only what clock got
    assert rogue.replies and all(n == 0 for n in rogue.replies.values()), rogue.replies
    # nothing the rogue put reached the recorder, a subscriber of everything
    n = 0
    for msg in iter_messages(tmp_path / "run" / "recording.mcap"):
        n += 1
        assert not decode_header(msg.data).src.startswith("rogue"), msg.key
    assert n > 1000
    # every service ran on its own role's deploy, resolved into a file of its own
    configs = tmp_path / "run" / "logs" / "config"
    for svc in ("sim", "expert", "learner", "observer", "planner", "recorder"):
        resolved = load_settings(configs / f"{svc}.toml")
        assert resolved.passthrough["transport"]["auth"]["usrpwd"]["user"] == svc
        assert resolved.passthrough["transport"]["link"]["tls"]["connect_certificate"].endswith(f"{svc}/cert.pem")
        assert stat.S_IMODE((configs / f"{svc}.toml").stat().st_mode) == 0o600
    # the sim bound each robot to the session that holds its controller token (by that session's
    # NodeInfo, through the ACL), not to whichever session commanded it first
    sim_log = (tmp_path / "run" / "logs" / "sim.log").read_text()
    for robot in ("expert", "learner"):
        assert re.search(
            rf"controller of {robot}: session {robot}:\S+ \(its NodeInfo on \S+/nodes/{robot} or \S+/nodes/controller_"
            rf"{robot} names the token\)",
            sim_log,
        )
    assert "no NodeInfo names" not in sim_log


@pytestmark_openssl
@pytest.mark.expensive
@pytest.mark.parametrize("weights", ["10,10,-10,-10,-0.5", "8,2,-9.6,-9.8,-0.41"], ids=["default", "discarding"])
def test_the_secure_runs_results_equal_the_embedded_defaults(deploy: Deploy, tmp_path: Path, weights: str) -> None:
    """Same seed, same trials: through the router and on the embedded default (peers on loopback),
    for DESIGN's expert and for one that discards its greens (the README's other expert)."""
    args = ["--trials", "2", "--n-debris", "3", "--episodes", "200", "--seed", "3", f"--expert-weights={weights}"]
    secure = secure_run(deploy, tmp_path / "secure", *args, timeout=900)
    hub = f"tcp/127.0.0.1:{free_port()}"
    r = subprocess.run(
        [*APPRENTICE, "run", "--hub", hub, "--namespace", f"emb{os.getpid()}", "--out", str(tmp_path / "emb"),
         "--no-progress", "--json", *args],
        cwd=ROOT, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    embedded = json.loads(r.stdout.strip().splitlines()[-1])
    for t in range(2):
        a, b = trial_metrics(secure, t), trial_metrics(embedded, t)
        for phase in ("expert", "team"):
            if a[f"{phase}.ended"] == b[f"{phase}.ended"] == "idle":
                # A phase that ends idle (this expert stops with greens left) ends when the
                # orchestrator's pause reaches the sim, not at a tick a stop rule fixes (README,
                # Determinism): its end, and the skill reports up to it, may differ by a tick or two.
                ends = a.pop(f"{phase}.ended_at_s"), b.pop(f"{phase}.ended_at_s")
                assert abs(ends[0] - ends[1]) <= 1.0, (t, phase, ends)
                a.pop(f"{phase}.skills"), b.pop(f"{phase}.skills")
        assert a == b, t


@pytestmark_openssl
def test_under_a_roles_deploy_a_service_without_a_role_fails_saying_so(deploy: Deploy, tmp_path: Path) -> None:
    """It would get the launcher's deploy, which holds no one's credentials: refused before it starts."""
    from services.run.launcher import Launcher, manifest_from_dict
    from services.run.launcher.runtime import FAILED

    manifest = manifest_from_dict({"services": {
        "ok": {"command": [sys.executable, "-c", "pass"], "readiness": "none", "role": "toy", "required": False},
        "nameless": {"command": [sys.executable, "-c", "pass"], "readiness": "none"},
    }})  # fmt: skip
    la = Launcher(manifest, load_settings(deploy.run_toml), log_dir=tmp_path / "logs")
    la.start()
    try:
        assert la.wait(timeout=60) == 1
    finally:
        la.stop(timeout=30)
    st = la.status()
    assert st["nameless"].state == FAILED and "no role" in st["nameless"].reason, st["nameless"]
    assert st["ok"].pids  # it ran, on its role's deploy resolved into a file of its own
    assert (
        load_settings(tmp_path / "logs" / "config" / "ok.toml").passthrough["transport"]["auth"]["usrpwd"]["user"]
        == "toy"
    )


def test_under_mutual_tls_the_generated_subjects_want_the_roles_certificate_and_password() -> None:
    """protocols.acl.decide, as the real router above decides: a subject listing both a user name and
    a certificate common name matches a session only when both are the role's."""
    from protocols import acl

    rules = acl.access_control(["lab"], cert_common_names=True)
    assert all(s["cert_common_names"] == s["usernames"] == [s["id"]] for s in rules["subjects"])
    put = ("ingress", "put", "lab/robots/learner/cmd")
    assert acl.decide(rules, "learner", *put, cert_common_name="learner")
    for user, cn in (("learner", None), ("learner", "expert"), ("expert", "learner"), (None, "learner")):
        assert not acl.decide(rules, user, *put, cert_common_name=cn), (user, cn)
    plain = acl.access_control(["lab"])
    assert "cert_common_names" not in plain["subjects"][0] and acl.decide(plain, "learner", *put)
