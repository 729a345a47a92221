"""``apprentice router``: an in-process zenoh router that requires credentials and applies an ACL.

The router is a real process started from a deploy TOML; clients are real
sessions whose usrpwd and access-control sections come from deploy TOMLs
through ``protocols.session`` unchanged - so these are zenoh's own keys.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
from collections.abc import Callable
from pathlib import Path

import pytest
from conftest import ROOT, free_port, wait_for

from protocols.codec import Header
from protocols.messages import Telemetry
from protocols.node import Node
from protocols.session import DEFAULT_HUB, ConfigError, Settings, child_environment, load_settings, zenoh_config_json
from services.nodes.router import router_settings
from services.run import procs

Spawn = Callable[..., subprocess.Popen[bytes]]
ENV = {"PYTHONPATH": str(ROOT)}


def tele(i: int, label: str) -> Telemetry:
    return Telemetry(tick=i, t=0.0, x=0.0, y=0.0, z=0.0, qx=0.0, qy=0.0, qz=0.0, qw=1.0, label=label)


def router_toml(tmp_path: Path, ns: str, endpoint: str, *, acl: bool = True) -> Path:
    """A router deploy with a relative dictionary_file and (optionally) one deny rule for bob."""
    (tmp_path / "creds").mkdir(exist_ok=True)
    (tmp_path / "creds" / "users.txt").write_text("alice:wonderland\nbob:builder\n")
    text = f"""
namespace = "{ns}"
[zenoh]
mode = "router"
listen = ["{endpoint}"]
connect = []
multicast_scouting = false
[zenoh.transport.auth.usrpwd]
dictionary_file = "creds/users.txt"
"""
    if acl:
        text += f"""
[zenoh.access_control]
enabled = true
default_permission = "allow"
[[zenoh.access_control.rules]]
id = "no-locked-puts"
permission = "deny"
flows = ["ingress"]
messages = ["put"]
key_exprs = ["{ns}/toy/locked"]
[[zenoh.access_control.subjects]]
id = "builders"
usernames = ["bob"]
[[zenoh.access_control.policies]]
rules = ["no-locked-puts"]
subjects = ["builders"]
"""
    path = tmp_path / "router.toml"
    path.write_text(text)
    return path


def client_toml(tmp_path: Path, ns: str, endpoint: str, user: str | None, password: str | None) -> Path:
    text = f"""
namespace = "{ns}"
[zenoh]
mode = "client"
connect = ["{endpoint}"]
listen = []
multicast_scouting = false
"""
    if user is not None:
        text += f'[zenoh.transport.auth.usrpwd]\nuser = "{user}"\npassword = "{password}"\n'
    path = tmp_path / f"client-{user}-{password}.toml"
    path.write_text(text)
    return path


def start_router(spawn: Spawn, tmp_path: Path, config: Path) -> subprocess.Popen[bytes]:
    p = spawn(procs.python_module("services.nodes.router", "--config", str(config)), env=ENV, log="router.log")
    log = tmp_path / "router.log"
    assert wait_for(lambda: "listening on" in log.read_text() or p.poll() is not None, 60), log.read_text()
    assert p.poll() is None, log.read_text()
    return p


def test_router_refuses_wrong_credentials_and_enforces_the_acl(tmp_path: Path, namespace: str, spawn: Spawn) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    start_router(spawn, tmp_path, router_toml(tmp_path, namespace, endpoint))
    assert "credentials required, access control on" in (tmp_path / "router.log").read_text()

    def settings(user: str | None, password: str | None) -> Settings:
        return load_settings(client_toml(tmp_path, namespace, endpoint, user, password))

    # wrong password, unknown user, no credentials at all: the router refuses the session
    for user, password in (("alice", "wrong"), ("mallory", "wonderland"), (None, None)):
        with pytest.raises(Exception, match="Unable to connect"):
            Node("intruder", settings(user, password)).close()

    got: list[tuple[str, str, int]] = []
    arrived = threading.Event()

    def on_msg(key: str, _h: Header, msg: Telemetry) -> None:
        got.append((key.rsplit("/", 1)[-1], msg.label, msg.tick))
        if msg.label == "last":
            arrived.set()

    with Node("alice-sub", settings("alice", "wonderland")) as sub, Node("bob", settings("bob", "builder")) as bob:
        keys = sub.keys
        sub.subscribe(keys.toy("open"), Telemetry, on_msg)
        sub.subscribe(keys.toy("locked"), Telemetry, on_msg)
        with Node("alice-pub", settings("alice", "wonderland")) as alice:
            pub = alice.publisher(keys.toy("locked"))
            assert wait_for(lambda: pub.matching, 20)
            pub.put(tele(0, "alice"))  # right credentials: the message passes
            assert wait_for(lambda: ("locked", "alice", 0) in got, 20), got
        bob_locked = bob.publisher(keys.toy("locked"))
        bob_open = bob.publisher(keys.toy("open"))
        assert wait_for(lambda: bob_open.matching, 20)
        for i in range(3):
            bob_locked.put(tele(i, "bob"))  # denied by the ACL for bob
        bob_open.put(tele(0, "last"))  # same session and link, sent after: arrives after them
        assert arrived.wait(20), got
    assert got == [("locked", "alice", 0), ("open", "last", 0)]


@pytest.mark.parametrize("given", ["deploy file", "command line"])
def test_launcher_children_reach_a_router_with_the_launchers_credentials(
    tmp_path: Path, namespace: str, spawn: Spawn, given: str
) -> None:
    """No hub; the launcher and its toy connect to the router as clients with credentials,
    given either in a client-mode deploy file or only on the launcher's command line
    (``--mode client --connect ... --cfg transport/auth/usrpwd/...``), which the launcher must
    hand on to its children. The toy's token passing the router shows that it got them:
    without them the router refuses its session."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    start_router(spawn, tmp_path, router_toml(tmp_path, namespace, endpoint, acl=False))
    deploy = client_toml(tmp_path, namespace, endpoint, "alice", "wonderland")
    manifest = tmp_path / "m.toml"
    manifest.write_text('[services.toyR]\nmodule = "services.nodes.toy"\nargs = ["--rate", "10", "--count", "0"]\n')
    log_dir = tmp_path / "logs"
    if given == "deploy file":
        session_args = ["--config", str(deploy)]
    else:
        session_args = [
            "--hub", "none", "--mode", "client", "--connect", endpoint, "--namespace", namespace,
            "--cfg", 'transport/auth/usrpwd/user:"alice"', "--cfg", 'transport/auth/usrpwd/password:"wonderland"',
        ]  # fmt: skip
    la = spawn(
        procs.python_module("services.run.launcher", str(manifest), *session_args, "--log-dir", str(log_dir)),
        env=ENV,
        log="launcher.out",
    )

    def toy_ready() -> bool:
        try:
            return bool(json.loads((log_dir / "pids.json").read_text())["services"]["toyR"]["ready"])
        except (OSError, ValueError, KeyError):
            return False

    assert wait_for(lambda: toy_ready() or la.poll() is not None, 60), (tmp_path / "launcher.out").read_text()
    assert la.poll() is None
    out = (tmp_path / "launcher.out").read_text()
    assert "hub none" in out
    with Node("check", load_settings(deploy)) as node:
        assert node.alive(node.keys.alive_service("toyR"))
    la.send_signal(signal.SIGINT)
    assert la.wait(timeout=30) == 0


def run_router(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        procs.python_module("services.nodes.router", *args),
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, **ENV},
    )


def test_router_bad_config_is_one_line_and_exit_2(tmp_path: Path, namespace: str) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    no_dict = router_toml(tmp_path, namespace, endpoint, acl=False)
    (tmp_path / "creds" / "users.txt").unlink()
    bad_acl = tmp_path / "bad_acl.toml"
    bad_acl.write_text(
        f'[zenoh]\nmode = "router"\nlisten = ["{endpoint}"]\n[zenoh.access_control]\nenabled = true\nbogus = 1\n'
    )
    cases = [
        (("--config", str(no_dict)), "dictionary_file"),
        (("--config", str(bad_acl)), "unknown field `bogus`"),
        (("--config", str(tmp_path / "nope.toml")), "deploy file not found"),
        (("--mode", "sideways"), "--mode"),
    ]
    for args, what in cases:
        r = run_router(*args)
        assert r.returncode == 2, (args, r.stderr)
        lines = r.stderr.strip().splitlines()
        if args[0] == "--config":
            assert len(lines) == 1, r.stderr  # one line: what and where
        assert "error:" in lines[-1] and what in lines[-1] and "Traceback" not in r.stderr, r.stderr


def test_router_listens_where_its_clients_connect() -> None:
    embedded = Settings()
    assert router_settings(embedded, explicit_listen=False).listen == (DEFAULT_HUB,)
    assert router_settings(embedded, explicit_listen=False).connect == ()
    assert router_settings(embedded, explicit_listen=False).mode == "router"
    client = load_settings(ROOT / "deploy" / "client.toml")
    assert router_settings(client, explicit_listen=False).listen == client.connect
    router = load_settings(ROOT / "deploy" / "router.toml")
    r = router_settings(router, explicit_listen=False)
    assert r.listen == ("tcp/0.0.0.0:7447",) and r.mode == "router"
    dict_file = Path(r.passthrough["transport"]["auth"]["usrpwd"]["dictionary_file"])
    assert dict_file == ROOT / "deploy" / "credentials" / "users.txt" and dict_file.is_file()
    acl = load_settings(ROOT / "deploy" / "acl-example.toml")
    assert acl.passthrough["access_control"]["enabled"] is True


def test_child_environment_gives_a_child_the_parents_session(monkeypatch: pytest.MonkeyPatch) -> None:
    """What the launcher resolved (file, --mode, --cfg) is what a child's load_settings gives back:
    the deploy file it is handed says peer and has no credentials; the overrides win."""
    parent = load_settings(ROOT / "deploy" / "local.toml").with_overrides(
        mode="client",
        namespace="lab7",
        cfg=['transport/auth/usrpwd/user:"alice"', "scouting/delay:250"],
    )
    for k in ("APPRENTICE_DEPLOY", "APPRENTICE_CONNECT", "APPRENTICE_NS", "APPRENTICE_MODE", "APPRENTICE_ZENOH"):
        monkeypatch.delenv(k, raising=False)
    assert load_settings(ROOT / "deploy" / "local.toml").mode == "peer"
    for k, v in child_environment(parent).items():
        monkeypatch.setenv(k, v)
    child = load_settings()
    assert os.environ["APPRENTICE_DEPLOY"] == str((ROOT / "deploy" / "local.toml").resolve())
    assert (child.mode, child.connect, child.namespace) == ("client", parent.connect, "lab7")
    tree = json.loads(zenoh_config_json(child))
    assert tree["mode"] == "client" and tree["transport"]["auth"]["usrpwd"]["user"] == "alice"
    assert child.passthrough == parent.passthrough
    assert json.loads(zenoh_config_json(child)) == json.loads(zenoh_config_json(parent))

    for var, value, needle in (
        ("APPRENTICE_ZENOH", "{not json", "$APPRENTICE_ZENOH: not valid JSON"),
        ("APPRENTICE_ZENOH", "[1, 2]", "$APPRENTICE_ZENOH: expected a JSON object"),
        ("APPRENTICE_MODE", "sideways", "$APPRENTICE_MODE: expected one of peer, client, router"),
        ("APPRENTICE_NS", "a/*", "$APPRENTICE_NS:"),
    ):
        with monkeypatch.context() as m:
            m.setenv(var, value)
            with pytest.raises(ConfigError) as err:
                load_settings()
            assert str(err.value).startswith(needle), err.value
