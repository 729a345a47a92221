"""Key ownership, enforced: the key table, the zenoh ACL generated from it, and a real router.

The unit tests read ``protocols.keys.KEY_TABLE`` on their own and compare with
what zenoh's decision (``protocols.acl.decide``, zenoh's inclusion rule
evaluated with ``zenoh.KeyExpr``) makes of the generated rules, for every role
and every key, wildcards included. The integration tests start a real router
(``apprentice router --acl-namespace NS``) with generated credentials and
connect one client session per role.
"""

from __future__ import annotations

import json
import os
import stat
import time
import tomllib
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import zenoh
from conftest import ROOT, wait_for

from protocols import acl
from protocols.keys import (
    KEY_TABLE,
    OPS,
    OWNER_OP,
    QUERY_OP,
    ROBOTS,
    SUBSCRIBE_OP,
    Keys,
    KeyUse,
    roles,
    service_names,
)
from protocols.node import Node
from protocols.session import ConfigError, Settings, load_settings
from services.nodes.router import with_generated_acl
from services.tools import acl as acl_cli
from tests.teamutil import Inbox, acl_router, role_clients

NS = "lab"
KE = zenoh.KeyExpr

# ------------------------------------------------------------------ the table, read by the test

SAMPLE = {
    "worker": ["w1"],
    "target": ["expert", "learner"],
    "toy": ["toyA"],
    "bench": ["tp-raw"],
    "camera": ["overhead"],
}


def _concrete(pattern: str) -> str:
    return pattern.replace("$*", "2")


def owner_role(row: KeyUse, value: str) -> str | None:
    """The role an instance belongs to (``{robot}``: its controller; ``{service}``: its service names)."""
    if row.placeholder == "robot":
        return value if value in ROBOTS else None
    for role, names in service_names().items():
        if any(KE(f"x/{n}").includes(KE(f"x/{value}")) for n in names):
            return role
    return None


def entries_for(row: KeyUse, op: str) -> tuple[str, ...]:
    if op == OWNER_OP[row.kind]:
        return (row.owner,) if row.owner else ()
    if op == SUBSCRIBE_OP.get(row.kind):
        return row.subscribe
    if op == QUERY_OP.get(row.kind):
        return row.query
    return ()


def instance_of(row: KeyUse, probe: str) -> str | None:
    """The placeholder's chunk of a probe the row's wildcard includes (None: a wildcard chunk)."""
    chunk = row.expr(NS).split("/").index("*")
    value = probe.split("/")[chunk]
    return None if "*" in value else value


def table_allows(role: str, op: str, probe: str) -> bool:
    """What the table says: ``role`` may ``op`` on every key ``probe`` covers."""
    for row in KEY_TABLE:
        if not KE(row.expr(NS)).includes(KE(probe)):
            continue
        for entry in entries_for(row, op):
            if row.placeholder is None:
                ok = entry == role
            elif entry.startswith("{"):
                value = instance_of(row, probe)
                ok = value is not None and owner_role(row, value) == role
            else:
                name, _, only = entry.partition("@")
                ok = name == role and (not only or probe == row.expr(NS, only))
            if ok:
                return True
    return False


def probes() -> list[str]:
    out = {f"{NS}/**", f"{NS}/robots/**", f"{NS}/sim/*", f"{NS}/sim/**", f"{NS}/alive/**", f"{NS}/observer/**"}
    out |= {f"{NS}/planner/**", f"{NS}/robots/learner/*", f"{NS}/robots/expert/**", f"{NS}/run/*", "other/sim/clock"}
    for row in KEY_TABLE:
        out.add(row.expr(NS))
        ph = row.placeholder
        if ph == "robot":
            values = [*ROBOTS, "intruder"]
        elif ph == "service":
            values = [_concrete(n) for names in service_names().values() for n in names] + ["intruder"]
        elif ph is not None:
            values = SAMPLE[ph]
        else:
            values = []
        out |= {row.expr(NS, v) for v in values}
    return sorted(out)


@pytest.fixture(scope="module")
def rules() -> dict[str, Any]:
    return acl.access_control((NS,))


# ------------------------------------------------------------------ unit


def test_every_key_builder_is_a_row_of_the_table() -> None:
    keys = Keys(NS)
    rows = {row.builder: row for row in KEY_TABLE}
    skip = {"ns", "robot_of", "last_chunk"}
    members = [m for m in dir(Keys) if not m.startswith("_") and m not in skip]
    assert len(members) > 30
    for name in members:
        attr = getattr(keys, name)
        key = attr("x1") if callable(attr) else attr
        covering = [r for r in KEY_TABLE if KE(r.expr(NS)).intersects(KE(key))]
        assert covering, f"Keys.{name} ({key}) is in no row of KEY_TABLE"
        if name.endswith("_all") or name == "all":
            continue
        assert name in rows, f"Keys.{name} is not the builder of a row of KEY_TABLE"
        assert KE(rows[name].expr(NS)).includes(KE(key)), (name, key)
    assert all(row.kind in ("topic", "queryable", "token") for row in KEY_TABLE)


def test_the_generated_rules_allow_exactly_what_the_table_says(rules: dict[str, Any]) -> None:
    """Every role x every op x every key of the table (an instance of each, the row's wildcard,
    wildcards across rows): zenoh's decision on the generated rules equals the table's."""
    checked = 0
    for role in roles():
        for probe in probes():
            for op in OPS:
                want = table_allows(role, op, probe)
                got = [acl.decide(rules, role, flow, msg, probe) for flow, msg in acl.OP_MESSAGES[op]]
                if want:
                    assert all(got), (role, op, probe, got)
                else:  # what the session sends is refused at the router's door
                    ingress = [g for (flow, _), g in zip(acl.OP_MESSAGES[op], got, strict=True) if flow == acl.INGRESS]
                    assert not any(ingress), (role, op, probe, got)
                checked += 1
            assert not acl.decide(rules, role, acl.INGRESS, "delete", probe), (role, probe)  # no one deletes
    assert checked > 2000
    # no credentials, or a user name that is no role: nothing at all
    for user in (None, "mallory"):
        assert not any(acl.decide(rules, user, f, m, p) for p in probes() for f in acl.FLOWS for m in acl.MESSAGES)


def test_the_issues_constraints_hold_for_every_key(rules: dict[str, Any]) -> None:
    every = probes()
    # the expert subscribes to, and is sent, nothing of the learner, the observer or the planner
    foreign = [p for p in every if any(KE(p).intersects(KE(f"{NS}/{s}")) for s in ("robots/learner/**", "observer/**"))]
    foreign += [p for p in every if KE(p).intersects(KE(f"{NS}/planner/**"))]
    assert len(foreign) > 10
    for p in foreign:
        for flow, msg in [(acl.INGRESS, "declare_subscriber"), (acl.EGRESS, "put"), (acl.EGRESS, "reply")]:
            assert not acl.decide(rules, "expert", flow, msg, p), (flow, msg, p)
        for flow, msg in [(acl.INGRESS, "query"), (acl.EGRESS, "liveliness_token"), (acl.EGRESS, "query")]:
            assert not acl.decide(rules, "expert", flow, msg, p), (flow, msg, p)
    sent_to_expert = {p for p in every if acl.decide(rules, "expert", acl.EGRESS, "put", p)}
    assert sent_to_expert == {f"{NS}/sim/clock", f"{NS}/sim/world", f"{NS}/robots/expert/state"}
    # no session but robot R's controller puts robots/R/cmd; no one puts a wildcard over commands
    for role in roles():
        for robot in (*ROBOTS, "intruder"):
            key = Keys(NS).robot_cmd(robot)
            assert acl.decide(rules, role, acl.INGRESS, "put", key) == (role == robot), (role, key)
        for wild in (f"{NS}/robots/*/cmd", f"{NS}/**", f"{NS}/robots/**", f"{NS}/robots/learner/*", f"{NS}/*/*/cmd"):
            assert not acl.decide(rules, role, acl.INGRESS, "put", wild), (role, wild)
            assert not acl.decide(rules, role, acl.INGRESS, "delete", wild), (role, wild)
    # only the orchestrator uses sim/control and sim/reset; only the sim answers them
    for role in roles():
        for key in (Keys(NS).control, Keys(NS).reset):
            assert acl.decide(rules, role, acl.INGRESS, "query", key) == (role == "orchestrator"), (role, key)
            assert acl.decide(rules, role, acl.INGRESS, "declare_queryable", key) == (role == "sim"), (role, key)
            assert acl.decide(rules, role, acl.INGRESS, "reply", key) == (role == "sim"), (role, key)
        for wild in (f"{NS}/sim/*", f"{NS}/sim/**", f"{NS}/**"):
            assert not acl.decide(rules, role, acl.INGRESS, "query", wild), (role, wild)


class FakeNode:
    """Records what a service declares (the services' own code says what they use)."""

    def __init__(self, ns: str) -> None:
        self.keys = Keys(ns)
        self.uses: list[tuple[str, str]] = []

    def publisher(self, key: str, **_: Any) -> None:
        self.uses.append(("put", key))

    def subscribe(self, key: str, *_: Any) -> None:
        self.uses.append(("subscribe", key))

    def queryable(self, key: str, *_: Any, **__: Any) -> None:
        self.uses.append(("answer", key))

    def declare_token(self, key: str) -> None:
        self.uses.append(("token", key))

    def watch_liveliness(self, key: str, _cb: Any) -> None:
        self.uses.append(("watch", key))


def test_what_the_services_declare_is_what_the_table_grants(rules: dict[str, Any]) -> None:
    from robots.controller import subscription_keys as controller_subscriptions
    from services.nodes.observer.__main__ import Observer
    from services.nodes.planner.__main__ import subscription_keys as planner_subscriptions
    from services.run.orchestrator.monitor import PhaseMonitor

    k = Keys(NS)
    uses: list[tuple[str, str, str]] = []
    for robot in ROBOTS:
        uses += [(robot, "subscribe", key) for key in controller_subscriptions(k, robot, robot)]
        uses += [(robot, "put", k.robot_cmd(robot)), (robot, "put", k.robot_skill(robot))]
        uses += [(robot, "token", k.alive_controller(robot)), (robot, "query", k.info)]
    # the learner as an agent of an outside env (robots.agent, services.envs.sim_env)
    uses += [("learner", "subscribe", key) for key in controller_subscriptions(k, "learner", "agent")]
    uses += [("learner", "put", k.robot_decision("learner")), ("orchestrator", "put", k.robot_action("learner"))]
    env_keys = (k.robot_decision("learner"), k.robot_skill("learner"), k.mdp_state("expert"), k.clock, k.events)
    uses += [("orchestrator", "subscribe", key) for key in env_keys]
    uses += [("planner", "subscribe", key) for key in planner_subscriptions(k, "expert")]
    uses += [("planner", "query", k.sandbox("w1")), ("planner", "liveliness_query", k.alive_sandbox_all)]
    observer_node = FakeNode(NS)
    Observer(observer_node, SimpleNamespace(target="expert")).start()  # type: ignore[arg-type]
    uses += [("observer", op, key) for op, key in observer_node.uses]
    monitor_node = FakeNode(NS)
    PhaseMonitor(monitor_node, ROBOTS)  # type: ignore[arg-type]
    uses += [("orchestrator", op, key) for op, key in monitor_node.uses]
    uses += [("orchestrator", "query", key) for key in (k.control, k.reset, k.planner_request, k.trajectory("expert"))]
    uses += [("orchestrator", "watch", k.alive_service_all), ("orchestrator", "put", k.run_phase)]
    uses += [("sim", "subscribe", k.robot_cmd_all), ("sim", "watch", k.alive_controller_all)]
    uses += [("sim", "query", k.node_info_all)]  # who holds a controller token (sim_host's command check)
    uses += [("sim", op, key) for op, key in (("answer", k.info), ("answer", k.reset), ("answer", k.control))]
    uses += [("sandbox", "answer", k.sandbox("w1")), ("sandbox", "token", k.alive_sandbox("w1"))]
    uses += [("recorder", "subscribe", k.all), ("toy", "put", k.toy("toyA"))]
    uses += [(r, "token", k.alive_service(r)) for r in ("sim", "observer", "planner", "recorder", *ROBOTS)]
    uses += [("sandbox", "token", k.alive_service("sandbox3")), ("toy", "token", k.alive_service("toyA"))]
    assert {u[:2] for u in uses} >= {("observer", "put"), ("observer", "answer"), ("orchestrator", "subscribe")}
    for role, op, key in uses:
        assert table_allows(role, op, key), (role, op, key)
        assert all(acl.decide(rules, role, f, m, key) for f, m in acl.OP_MESSAGES[op]), (role, op, key)
    # and every such subscription is fed by the owner of each key it covers
    owners = {
        k.clock: "sim", k.world: "sim", k.robot_state("expert"): "sim", k.robot_state("learner"): "sim",
        k.mdp_state("expert"): "observer", k.trajectory("expert"): "observer", k.planner_policy: "planner",
        k.run_phase: "orchestrator", k.events: "sim", k.robot_cmd("learner"): "learner",
        k.robot_skill("expert"): "expert", k.toy("toyA"): "toy", k.planner_reward: "planner",
        k.robot_action("learner"): "orchestrator", k.robot_decision("learner"): "learner",
    }  # fmt: skip
    for sub_role, op, expr in uses:
        if op != "subscribe":
            continue
        for key, owner in owners.items():
            if KE(expr).intersects(KE(key)):
                assert acl.can_deliver(rules, owner, key, sub_role, expr), (owner, key, sub_role, expr)
    assert acl.can_query(rules, "orchestrator", k.control, "sim", k.control)
    assert acl.can_query(rules, "planner", k.sandbox("w7"), "sandbox", k.sandbox("w7"))
    assert not acl.can_query(rules, "learner", k.control, "sim", k.control)
    assert not acl.can_query(rules, "orchestrator", k.control, "learner", k.control)  # no impostor


def test_the_acl_covers_every_namespace_given_and_no_other() -> None:
    two = acl.access_control(("a", "b/c"))
    for ns in ("a", "b/c"):
        assert acl.decide(two, "learner", acl.INGRESS, "put", Keys(ns).robot_cmd("learner"))
        assert not acl.decide(two, "learner", acl.INGRESS, "put", Keys(ns).robot_cmd("expert"))
    assert not acl.decide(two, "learner", acl.INGRESS, "put", Keys("b").robot_cmd("learner"))
    assert not acl.decide(two, "recorder", acl.INGRESS, "declare_subscriber", "**")
    assert acl.decide(two, "recorder", acl.INGRESS, "declare_subscriber", "b/c/**")


def test_the_doc_shows_the_table_and_the_formats_agree(capsys: pytest.CaptureFixture[str]) -> None:
    doc = (ROOT / "docs" / "interfaces.md").read_text()
    assert acl.doc_with_table(doc) == doc, "docs/interfaces.md: run apprentice acl --update-doc docs/interfaces.md"
    assert acl_cli.main(["--markdown"]) == 0
    assert capsys.readouterr().out in doc
    want = acl.access_control(("lab", "lab2"))
    assert acl_cli.main(["--namespace", "lab", "--namespace", "lab2"]) == 0
    text = capsys.readouterr().out
    assert json.loads(text) == {"access_control": want}
    zenoh.Config.from_json5(text)  # zenoh takes it as it is
    assert acl_cli.main(["--namespace", "lab", "--ns", "lab2", "--format", "toml"]) == 0
    assert tomllib.loads(capsys.readouterr().out) == {"zenoh": {"access_control": want}}
    ac = want
    assert ac["default_permission"] == "deny" and ac["enabled"] is True
    assert {r["permission"] for r in ac["rules"]} == {"allow"}
    assert {m for r in ac["rules"] for m in r["messages"]} <= set(acl.MESSAGES)
    assert [s["usernames"] for s in ac["subjects"]] == [[r] for r in roles()]
    assert acl_cli.main(["--decide", "learner", "ingress", "put", "apprentice/robots/*/cmd"]) == 1
    assert capsys.readouterr().out.startswith("deny:")
    assert acl_cli.main(["--decide", "learner", "ingress", "put", "apprentice/robots/learner/cmd"]) == 0
    assert acl_cli.main(["--namespace", "a/*"]) == 2
    assert "--namespace" in capsys.readouterr().err


def test_credentials_are_random_private_and_per_role(tmp_path: Path) -> None:
    d = tmp_path / "creds"
    assert acl_cli.main(["--credentials", str(d), "--namespace", NS, "--connect", "tcp/10.0.0.1:7447"]) == 0
    users = dict(line.split(":", 1) for line in (d / "users.txt").read_text().splitlines())
    assert list(users) == list(roles()) and len(set(users.values())) == len(users)
    assert all(len(p) >= 20 for p in users.values())
    for role, password in users.items():
        path = d / f"{role}.toml"
        assert stat.S_IMODE(path.stat().st_mode) == 0o600
        s = load_settings(path)
        assert (s.mode, s.connect, s.namespace) == ("client", ("tcp/10.0.0.1:7447",), NS)
        assert s.passthrough["transport"]["auth"]["usrpwd"] == {"user": role, "password": password}
    assert stat.S_IMODE((d / "users.txt").stat().st_mode) == 0o600
    assert acl_cli.main(["--credentials", str(d), "--namespace", NS]) == 2  # no silent overwrite
    assert (d / "users.txt").read_text().count(":") == len(users)
    assert acl_cli.main(["--credentials", str(d), "--namespace", NS, "--force"]) == 0
    again = dict(line.split(":", 1) for line in (d / "users.txt").read_text().splitlines())
    assert all(again[r] != users[r] for r in users)


def test_the_router_flag_needs_credentials_and_no_acl_of_its_own(tmp_path: Path) -> None:
    plain = Settings(mode="router", passthrough={"transport": {"auth": {"usrpwd": {"dictionary_file": "u.txt"}}}})
    s = with_generated_acl(plain, ["lab"])
    assert s.passthrough["access_control"] == acl.access_control(("lab",))
    with pytest.raises(ConfigError, match="dictionary_file"):
        with_generated_acl(Settings(mode="router"), ["lab"])
    with pytest.raises(ConfigError, match="access_control"):
        with_generated_acl(s, ["lab"])
    with pytest.raises(ConfigError, match="--acl-namespace"):
        with_generated_acl(plain, ["a/**"])
    secure = load_settings(ROOT / "deploy" / "secure" / "router.toml")
    assert secure.mode == "router" and "access_control" not in secure.passthrough
    dict_file = Path(secure.passthrough["transport"]["auth"]["usrpwd"]["dictionary_file"])
    assert dict_file == ROOT / "deploy" / "secure" / "credentials" / "users.txt"


# ------------------------------------------------------------------ a real router


@pytest.fixture(scope="module")
def secure(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    """A router with generated credentials and ``--acl-namespace`` (namespace of its own); yields
    (namespace, credentials dir) - tests/teamutil.py's :func:`acl_router`, which the team's ACL test
    shares."""
    ns = f"acl{os.getpid()}"
    with acl_router(tmp_path_factory.mktemp("secure"), ns) as creds:
        yield ns, creds


Client = Callable[[str], Node]


@pytest.fixture
def client(secure: tuple[str, Path]) -> Iterator[Client]:
    """``client(role)``: a session of that role (its generated client deploy); all closed at the end."""
    with role_clients(secure[1]) as open_role:
        yield open_role


def test_the_router_refuses_another_robots_commands_and_wildcard_puts(secure: tuple[str, Path], client: Client) -> None:
    ns, _ = secure
    k = Keys(ns)
    sim, learner = client("sim"), client("learner")
    cmds = Inbox(sim, k.robot_cmd_all)  # the sim's subscription, as the sim role
    own = learner.session.declare_publisher(k.robot_cmd("learner"))
    wild = (k.robot_cmd("expert"), k.robot_cmd_all, f"{ns}/**", f"{ns}/robots/expert/*", f"{ns}/robots/**")
    forged = {key: learner.session.declare_publisher(key) for key in wild}
    # the learner's session knows of the sim's subscriber for every one of them: what it puts
    # is sent to the router, and the router must drop it
    assert wait_for(lambda: own.matching_status.matching and all(p.matching_status.matching for p in forged.values()))
    for key, pub in forged.items():
        pub.put(f"forged {key}".encode())
    own.delete()  # no one deletes
    own.put(b"own")  # same session and link, sent last: arrives after anything sent before it
    assert wait_for(lambda: b"own" in cmds.payloads(), 10), cmds.got
    time.sleep(0.3)
    assert cmds.got == [(k.robot_cmd("learner"), "PUT", b"own")]
    for pub in (own, *forged.values()):
        pub.undeclare()


def test_the_router_refuses_queries_outside_the_table(secure: tuple[str, Path], client: Client) -> None:
    ns, _ = secure
    k = Keys(ns)
    sim, learner, orchestrator, planner = client("sim"), client("learner"), client("orchestrator"), client("planner")
    impostor = client("learner")  # a session of its own: a session's own queryables answer it locally
    for key in (k.control, k.reset):
        sim.session.declare_queryable(key, lambda q: q.reply(str(q.key_expr), b"sim"))
        impostor.session.declare_queryable(key, lambda q: q.reply(str(q.key_expr), b"impostor"))

    def ask(node: Node, key: str, timeout: float = 1.0) -> list[bytes]:
        return [r.ok.payload.to_bytes() for r in node.session.get(key, timeout=timeout) if r.ok is not None]

    assert wait_for(lambda: ask(orchestrator, k.control) == [b"sim"], 10)
    assert ask(orchestrator, k.reset) == [b"sim"]  # the impostor's queryable never got in
    t0 = time.monotonic()
    for node in (learner, planner):
        for key in (k.control, k.reset, f"{ns}/sim/*", f"{ns}/**"):
            assert ask(node, key) == [], (node.name, key)
    assert ask(orchestrator, f"{ns}/sim/*") == [] and ask(orchestrator, f"{ns}/**") == []
    assert time.monotonic() - t0 < 15


def test_the_expert_receives_nothing_of_learner_observer_planner(secure: tuple[str, Path], client: Client) -> None:
    ns, _ = secure
    k = Keys(ns)
    sim, learner, observer, planner, expert = (client(r) for r in ("sim", "learner", "observer", "planner", "expert"))
    prying = {e: Inbox(expert, e) for e in (k.robot_state("learner"), f"{ns}/robots/learner/**", f"{ns}/observer/**",
                                            f"{ns}/planner/**", k.robot_state_all, f"{ns}/**")}  # fmt: skip
    own_state = Inbox(expert, k.robot_state("expert"))
    # the learner's own subscriptions: proof that the data went through the router
    learner_gets = [Inbox(learner, e) for e in (k.robot_state("learner"), k.mdp_state("expert"), k.planner_policy)]
    pubs = [
        (sim.session.declare_publisher(k.robot_state("learner")), b"learner state"),
        (observer.session.declare_publisher(k.mdp_state("expert")), b"mdp_state"),
        (planner.session.declare_publisher(k.planner_policy), b"policy"),
    ]
    assert wait_for(lambda: all(p.matching_status.matching for p, _ in pubs))
    for p, payload in pubs:
        p.put(payload)
    learner.session.put(k.robot_cmd("learner"), b"learner cmd")
    sim.session.put(k.robot_state_all, b"every state")  # the sim's own keys, as a wildcard
    state = sim.session.declare_publisher(k.robot_state("expert"))
    assert wait_for(lambda: state.matching_status.matching)
    state.put(b"expert state")
    assert wait_for(lambda: all(box.payloads() for box in learner_gets) and own_state.payloads(), 10)
    time.sleep(0.3)
    assert [box.payloads() for box in learner_gets] == [[b"learner state"], [b"mdp_state"], [b"policy"]]
    assert own_state.payloads() == [b"expert state"]  # not the wildcard put
    # a sample the session may receive goes to each of its subscribers that matches it, the
    # refused ones too (zenoh matches locally); nothing else reaches the expert's session
    got = {(key, payload) for box in (*prying.values(), own_state) for key, _, payload in box.got}
    assert got == {(k.robot_state("expert"), b"expert state")}, got
    assert prying[k.robot_state("learner")].got == prying[f"{ns}/observer/**"].got == []
    assert prying[f"{ns}/planner/**"].got == prying[f"{ns}/robots/learner/**"].got == []


def test_liveliness_tokens_only_of_ones_own(secure: tuple[str, Path], client: Client) -> None:
    ns, _ = secure
    k = Keys(ns)
    sim, orchestrator, learner = client("sim"), client("orchestrator"), client("learner")
    seen: list[str] = []
    sim.watch_liveliness(k.alive_controller_all, lambda key, alive: seen.append(key) if alive else None)
    learner.declare_token(k.alive_controller("expert"))  # forged, declared first
    learner.declare_token(k.alive_service("sim"))  # forged
    learner.declare_token(k.alive_controller("learner"))
    learner.ready()  # alive/service/learner-N: not a name of the learner role
    learner.declare_token(k.alive_service("learner"))
    assert wait_for(lambda: k.alive_controller("learner") in seen, 10)
    time.sleep(0.3)
    assert seen == [k.alive_controller("learner")]
    # the router's own token is declared inside the router, past no rule
    assert sorted(orchestrator.alive(k.alive_service_all)) == [k.alive_service("learner"), k.alive_service("router")]
    # the learner may not ask: it hears of its own tokens only (its session answers them itself)
    own = {k.alive_service("sim"), k.alive_service("learner"), k.alive_service(learner.name)}
    assert set(learner.alive(k.alive_service_all)) == own
