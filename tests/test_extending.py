"""docs/extending.md, followed literally: a package of one's own adds a message type, a node, its
role and key, without editing apprentice.

The package's files are the code blocks of the guide that name a file (```` ```python
file=weather_station/messages.py ````), written into a temporary directory and installed there
with pip (``--target``, the package's entry points in its ``.dist-info``; the shared .venv is left
alone). Every process of the tests runs with that directory on ``PYTHONPATH`` and finds the
package only through its entry points: ``apprentice launch`` of the guide's manifest (the
recorder beside the package's node), ``apprentice topic echo`` and ``node list`` of it, the
recording read back with the mcap library (this test process does not know the type: the schema
is in the file), ``apprentice replay`` of it echoed again, and ``apprentice acl`` plus a real
router with the generated ACL, which lets the package's role put on its key and drops what a
session of another role puts there.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgspec
import pytest
from conftest import ROOT, free_port, wait_for
from mcap.reader import make_reader
from test_launcher import read_pids

from protocols.keys import QUERYABLE, TOPIC, KeyExtension, KeyExtensionError, KeyUse, check_extension
from protocols.node import Node
from protocols.session import Settings, load_settings
from services.run import procs

GUIDE = ROOT / "docs" / "extending.md"
KEY = "weather/roof/reading"
SCHEMA = "weather_station.Reading"
FILES = {
    "pyproject.toml",
    "weather.toml",
    "weather_station/__init__.py",
    "weather_station/messages.py",
    "weather_station/keys.py",
    "weather_station/node.py",
    "tests/test_weather.py",
}
Spawn = Callable[..., subprocess.Popen[bytes]]


class Package(msgspec.Struct, frozen=True):
    src: Path
    env: dict[str, str]


def guide_files(text: str) -> dict[str, str]:
    """The guide's code blocks that name a file: path -> content."""
    return {m[1]: m[2] for m in re.finditer(r"^```\w+ file=(\S+)\n(.*?)^```$", text, re.S | re.M)}


@pytest.fixture(scope="module")
def package(tmp_path_factory: pytest.TempPathFactory) -> Package:
    d = tmp_path_factory.mktemp("extending")
    src, site = d / "weather-station", d / "site"
    files = guide_files(GUIDE.read_text())
    assert set(files) == FILES, "the guide's files are not the package its tree shows"
    for name, text in files.items():
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        (src / name).write_text(text)
    pip = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation", "--no-index"]
    r = subprocess.run([*pip, "--target", str(site), str(src)], capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    [dist] = site.glob("weather_station-*.dist-info")
    assert "apprentice.messages" in (dist / "entry_points.txt").read_text()
    return Package(src, {"PYTHONPATH": f"{site}{os.pathsep}{ROOT}"})


def apprentice(package: Package, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    argv = procs.python_module("services.cli", *args)
    env = {**os.environ, **package.env}
    return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout, cwd=package.src)


def test_the_packages_own_test_passes(package: Package) -> None:
    argv = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests"]
    env = {**os.environ, **package.env}
    r = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=120, cwd=package.src)
    assert r.returncode == 0 and "3 passed" in r.stdout, r.stdout + r.stderr


def recorded(path: Path, key: str) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(the key's JSON Schema, its messages as plain maps), read with the mcap library alone."""
    schema: dict[str, Any] = {}
    messages: list[dict[str, Any]] = []
    with open(path, "rb") as f:
        for sch, channel, message in make_reader(f).iter_messages(topics=[key]):
            assert sch is not None and sch.name == SCHEMA and channel.message_encoding == "msgpack"
            schema = json.loads(sch.data)
            messages.append(msgspec.msgpack.decode(message.data))
    return schema, messages


def echo(package: Package, hub: str, ns: str, count: int) -> subprocess.Popen[str]:
    argv = procs.python_module(
        "services.cli", "topic", "echo", KEY, "--json", "--count", str(count), "--connect", hub, "--namespace", ns
    )
    env = {**os.environ, **package.env}
    return subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(p: subprocess.Popen[str], timeout: float = 60) -> list[dict[str, Any]]:
    try:
        out, err = p.communicate(timeout=timeout)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 0, err
    return [json.loads(line) for line in out.splitlines()]


def test_launched_beside_the_recorder_echoed_recorded_and_replayed(
    package: Package, spawn: Spawn, tmp_path: Path, namespace: str, hub: Settings
) -> None:
    log_dir = tmp_path / "launch"
    launch_hub = f"tcp/127.0.0.1:{free_port()}"
    manifest = package.src / "weather.toml"
    argv = procs.python_module(
        "services.cli",
        "launch",
        str(manifest),
        "--log-dir",
        str(log_dir),
        "--hub",
        launch_hub,
        "--namespace",
        namespace,
    )
    launcher = spawn(argv, env=package.env, log="launcher.out")

    def ready() -> bool:
        svcs = read_pids(log_dir).get("services", {})
        return set(svcs) == {"recorder", "weather"} and all(s.get("state") == "ready" for s in svcs.values())

    assert wait_for(ready, timeout=90), (tmp_path / "launcher.out").read_text()

    live = finish(echo(package, launch_hub, namespace, 3))
    assert [m["key"] for m in live] == [f"{namespace}/{KEY}"] * 3
    assert all(m["schema"] == SCHEMA and m["version"] == 1 and m["msg"]["station"] == "roof" for m in live)
    ns = [m["msg"]["n"] for m in live]
    assert ns == list(range(ns[0], ns[0] + 3))  # consecutive, decoded by the package's schema

    r = apprentice(package, "node", "list", "--json", "--connect", launch_hub, "--namespace", namespace)
    assert r.returncode == 0, r.stderr
    assert {n["name"]: n["role"] for n in json.loads(r.stdout)} == {"recorder": "recorder", "weather": "weather"}

    assert procs.stop(launcher, sigint_s=30.0, sigterm_s=5.0) == 0, (tmp_path / "launcher.out").read_text()
    rec = log_dir / "weather.mcap"
    schema, messages = recorded(rec, f"{namespace}/{KEY}")
    assert schema["title"] == SCHEMA and schema["properties"]["wind_ms"]["maximum"] == 100.0
    assert len(messages) >= 3 and all(m["_schema"] == SCHEMA for m in messages)
    assert [m["n"] for m in messages] == list(range(messages[0]["n"], messages[0]["n"] + len(messages)))
    without = Package(package.src, {"PYTHONPATH": str(ROOT)})  # the schema is in the file
    r = apprentice(without, "info", str(rec))
    assert r.returncode == 0 and f"{namespace}/{KEY}" in r.stdout and SCHEMA in r.stdout, r.stdout + r.stderr

    # the replay, on a hub of its own now that the launch is gone, heard by a new echo
    replay_hub = hub.connect[0]
    listener = echo(package, replay_hub, namespace, 3)
    r = apprentice(
        package, "replay", str(rec), "--rate", "0", "--wait", "30", "--no-progress",
        "--connect", replay_hub, "--namespace", namespace, timeout=90,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    again = finish(listener)
    assert [m["msg"] for m in again] == [{k: v for k, v in m.items() if not k.startswith("_")} for m in messages[:3]]
    assert all(m["schema"] == SCHEMA for m in again)


@pytest.fixture
def router(package: Package, spawn: Spawn, tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """A router applying the ACL generated with the package installed; (namespace, credentials)."""
    ns = f"ext{os.getpid()}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    creds = tmp_path / "creds"
    r = apprentice(package, "acl", "--credentials", str(creds), "--namespace", ns, "--connect", endpoint)
    assert r.returncode == 0, r.stderr
    assert (creds / "weather.toml").is_file() and "weather:" in (creds / "users.txt").read_text()
    (tmp_path / "router.toml").write_text(
        f'namespace = "{ns}"\n[zenoh]\nmode = "router"\nlisten = ["{endpoint}"]\nconnect = []\n'
        '[zenoh.transport.auth.usrpwd]\ndictionary_file = "creds/users.txt"\n'
    )
    argv = procs.python_module(
        "services.cli", "router", "--config", str(tmp_path / "router.toml"), "--acl-namespace", ns
    )
    p = spawn(argv, env=package.env, log="router.log")
    log = tmp_path / "router.log"
    assert wait_for(lambda: "listening on" in log.read_text() or p.poll() is not None, 60), log.read_text()
    assert p.poll() is None and f"access control on generated for {ns}" in log.read_text(), log.read_text()
    yield ns, creds


def test_the_generated_acl_lets_only_the_packages_role_put_on_its_key(
    package: Package, spawn: Spawn, router: tuple[str, Path]
) -> None:
    """The package's node on its role's generated deploy: it declares its service token and its
    readings reach the operator through the router; a learner's session that puts on the same key
    is dropped by the router."""
    ns, creds = router
    key = f"{ns}/{KEY}"
    opened = [Node(f"{role}-x", load_settings(creds / f"{role}.toml")) for role in ("operator", "learner")]
    try:
        operator, learner = opened
        got: list[bytes] = []
        operator.subscribe_raw(f"{ns}/weather/**", lambda s: got.append(s.payload.to_bytes()))
        node = procs.python_module(
            "weather_station.node", "--config", str(creds / "weather.toml"), "--name", "weather", "--rate", "20"
        )
        spawn(node, env=package.env, log="weather.log")
        assert wait_for(lambda: operator.alive(f"{ns}/alive/service/weather") != [], 60)
        assert wait_for(lambda: len(got) >= 3, 30), got
        assert all(b"weather_station.Reading" in p for p in got)  # the node's own, through the router
        own_key = f"{ns}/robots/learner/cmd"
        own_got: list[bytes] = []
        operator.subscribe_raw(own_key, lambda s: own_got.append(s.payload.to_bytes()))
        forged, own = learner.session.declare_publisher(key), learner.session.declare_publisher(own_key)
        # the learner's session knows of the operator's subscribers: what it puts goes to the
        # router, and the router must drop the put on the package's key
        assert wait_for(lambda: forged.matching_status.matching and own.matching_status.matching, 20)
        for _ in range(5):
            forged.put(b"forged")
        own.put(b"own")  # same session and link, sent last: arrives after anything sent before it
        assert wait_for(lambda: own_got == [b"own"], 20), own_got
        time.sleep(0.3)
        assert b"forged" not in got
        for pub in (forged, own):
            pub.undeclare()
    finally:
        for n in reversed(opened):
            n.close()


def test_the_key_is_the_packages_in_the_generated_rules(package: Package) -> None:
    decide = ("acl", "--decide")
    for role, verdict in (("weather", "allow"), ("learner", "deny"), ("operator", "deny")):
        r = apprentice(package, *decide, role, "ingress", "put", f"apprentice/{KEY}")
        assert r.stdout.startswith(f"{verdict}: "), r.stdout + r.stderr
    r = apprentice(package, *decide, "operator", "ingress", "declare_subscriber", f"apprentice/{KEY}")
    assert r.stdout.startswith("allow: "), r.stdout + r.stderr


OWN = {"weather": "a weather station"}


@pytest.mark.parametrize(
    ("rows", "roles", "refused"),
    [
        ((KeyUse("robots/{robot}/cmd", "x", TOPIC, "weather"),), OWN, "owns nothing"),  # a key of the table
        ((KeyUse("sim/clock", "x", TOPIC, None, subscribe=("learner",)),), OWN, "owns nothing"),  # grants another
        ((KeyUse("robots/weather/cmd", "x", TOPIC, "weather"),), OWN, "a chunk of its own"),  # the table's first chunk
        ((KeyUse("weather/*", "x", TOPIC, "weather"),), OWN, "no wildcard"),
        ((KeyUse("weather/a", "x", TOPIC, "sim"),), OWN, "not one of the package's roles"),  # owned by a core role
        ((KeyUse("weather/a", "x", "stream", "weather"),), OWN, "kind 'stream'"),
        ((KeyUse("sim/clock", "x", QUERYABLE, None, query=("weather",)),), OWN, "another kind"),
        ((), {"sim": "a second sim"}, "exists already"),
        ((), {"learner": "a robot"}, "exists already"),
        ((), {"a/b": "two chunks"}, "not a valid key chunk"),
    ],
)
def test_an_extension_can_only_add_to_the_table(rows: tuple[KeyUse, ...], roles: dict[str, str], refused: str) -> None:
    with pytest.raises(KeyExtensionError, match=refused):
        check_extension("entry point x", KeyExtension(roles=roles, rows=rows), {"sim", "expert", "learner"}, set())


def test_an_extension_may_let_its_own_roles_read_the_tables_keys() -> None:
    rows = (
        KeyUse("sim/clock", "clock", TOPIC, None, subscribe=("weather",)),
        KeyUse("sim/info", "info", QUERYABLE, None, query=("weather",)),
        KeyUse("weather/{station}/reading", "reading", TOPIC, "weather", subscribe=("orchestrator", "operator")),
    )
    check_extension("entry point x", KeyExtension(roles=OWN, rows=rows), {"sim", "expert", "learner"}, set())
    with pytest.raises(KeyExtensionError, match="exists already"):  # a second package's role of the same name
        check_extension("entry point y", KeyExtension(roles=OWN, rows=()), {"sim"}, {"weather"})


def test_a_broken_package_is_one_error_line_naming_its_entry_point(tmp_path: Path) -> None:
    """An installed package whose entry points do not import: the commands that need its rows
    refuse in one line naming the entry point; the tree's own services keep their roles."""
    dist = tmp_path / "site" / "broken-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(
        "[apprentice.keys]\nbroken = broken_missing.keys:EXTENSION\n"
        "[apprentice.messages]\nbroken = broken_missing.messages\n"
    )
    broken = Package(tmp_path, {"PYTHONPATH": f"{tmp_path / 'site'}{os.pathsep}{ROOT}"})
    r = apprentice(broken, "acl")
    assert r.returncode == 2 and r.stdout == "", r.stdout
    assert r.stderr.splitlines() == [
        "apprentice acl: error: entry point apprentice.keys broken = broken_missing.keys:EXTENSION: "
        "ModuleNotFoundError: No module named 'broken_missing'"
    ]
    script = (
        "from protocols.codec import encode, decode; from protocols.errors import ProtocolError;"
        "from protocols.keys import role_of_service; from protocols.messages import Clock;"
        "p = encode(Clock(tick=1, sim_time=0.2, dt=0.2)).replace(b'apprentice.Clock', b'broken.Reading00');"
        "print(role_of_service('sim'), role_of_service('toyA'))\n"
        "try: decode(p, key='k')\nexcept ProtocolError as e: print(e)"
    )
    env = {**os.environ, **broken.env}
    r2 = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=60)
    assert r2.returncode == 0, r2.stderr
    roles, refusal = r2.stdout.splitlines()
    assert roles == "sim toy"
    assert "unknown schema" in refusal and "entry point apprentice.messages broken = broken_missing.messages" in refusal
