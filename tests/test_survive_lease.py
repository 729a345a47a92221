"""The run's zenoh lease on every session, per-role deploys included (issue 25, docs/resilience.md).

``apprentice run`` gives its sessions a 1.5 s lease (zenoh's default is 10 s), so that a frozen or
cut-off service's liveliness token goes within 2 s. A run on per-role deploys (deploy/secure/run.toml:
each service opens its session from its role's file, written by ``apprentice acl --credentials``)
used to get zenoh's 10 s there: the launcher now carries the lease into each role's resolved deploy
that sets none, and the shipped deploys of the secure and multi-host recipes set it themselves.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import ROOT

from protocols.session import Settings, load_settings, zenoh_config_json
from services.run.launcher import Launcher, manifest_from_dict
from services.run.launcher.runtime import LIVENESS_KEYS, with_liveness, zenoh_setting
from services.run.orchestrator.config import RunConfig
from services.run.orchestrator.manifest import build_manifest
from services.run.orchestrator.survive import KEEP_ALIVE, LEASE_MS, leased
from services.tools import acl as acl_cli

LEASE, KEEP = LIVENESS_KEYS


def _tx(s: Settings) -> dict[str, object]:
    """What zenoh is handed: ``transport/link/tx`` of the session's JSON configuration."""
    tx: dict[str, object] = json.loads(zenoh_config_json(s)).get("transport", {}).get("link", {}).get("tx", {})
    return tx


def test_a_setting_is_found_flat_or_in_tables() -> None:
    assert zenoh_setting({LEASE: 1}, LEASE) == 1
    assert zenoh_setting({"transport": {"link": {"tx": {"lease": 2}}}}, LEASE) == 2
    assert zenoh_setting({"transport/link": {"tx": {"lease": 3}}}, LEASE) == 3
    assert zenoh_setting({"transport": {"auth": {}}}, LEASE) is None
    assert zenoh_setting({"transport": {"link": {"tx": 7}}}, LEASE) is None


def test_the_runs_lease_yields_to_the_deploys_own_in_either_form(tmp_path: Path) -> None:
    assert _tx(leased(Settings())) == {"lease": LEASE_MS, "keep_alive": KEEP_ALIVE}
    assert _tx(leased(Settings(passthrough={LEASE: 3000}))) == {"lease": 3000, "keep_alive": KEEP_ALIVE}
    deploy = tmp_path / "d.toml"  # the deploy's [zenoh] section: before, the run's 1500 overrode it
    deploy.write_text('namespace = "x"\n[zenoh]\nmode = "peer"\n[zenoh.transport.link.tx]\nlease = 3000\n')
    assert _tx(leased(load_settings(deploy))) == {"lease": 3000, "keep_alive": KEEP_ALIVE}


def test_a_role_deploy_gets_the_launchs_liveness_unless_it_sets_its_own() -> None:
    launch = leased(Settings())
    role = Settings(passthrough={"transport": {"auth": {"usrpwd": {"user": "expert", "password": "p"}}}})
    got = with_liveness(role, launch)
    assert _tx(got) == {"lease": LEASE_MS, "keep_alive": KEEP_ALIVE}
    assert got.passthrough["transport"]["auth"] == role.passthrough["transport"]["auth"]  # its own credentials
    assert role.passthrough == {"transport": {"auth": {"usrpwd": {"user": "expert", "password": "p"}}}}  # a copy
    own = Settings(passthrough={"transport": {"link": {"tx": {"lease": 4000}}}})
    assert _tx(with_liveness(own, launch)) == {"lease": 4000, "keep_alive": KEEP_ALIVE}
    assert _tx(with_liveness(role, Settings())) == {}  # nothing to carry: zenoh's defaults


@pytest.mark.parametrize("deploy", ["secure/run.toml", "client.toml"])
def test_the_shipped_deploys_of_the_secure_and_multi_host_recipes_set_the_lease(deploy: str) -> None:
    s = load_settings(ROOT / "deploy" / deploy)
    assert (zenoh_setting(s.passthrough, LEASE), zenoh_setting(s.passthrough, KEEP)) == (LEASE_MS, KEEP_ALIVE)


def test_every_service_of_a_run_on_per_role_deploys_opens_its_session_with_the_lease(tmp_path: Path) -> None:
    """The generator's role deploys (``apprentice acl --credentials``) set no lease; a run on the shipped
    deploy/secure/run.toml (its roles directory pointed at them) resolves each service's deploy file
    (``logs/config/<service>.toml``, what the service opens) with the run's lease and keep-alive."""
    creds = tmp_path / "credentials"
    assert acl_cli.main(["--credentials", str(creds), "--namespace", "apprentice"]) == 0
    assert zenoh_setting(load_settings(creds / "expert.toml").passthrough, LEASE) is None
    run_toml = tmp_path / "run.toml"
    run_toml.write_text((ROOT / "deploy" / "secure" / "run.toml").read_text())  # roles = "credentials", beside it
    without = tmp_path / "without.toml"  # the same, but for its lease: the run's own then
    without.write_text(run_toml.read_text().split("[zenoh.transport.link.tx]")[0])
    for deploy in (run_toml, without):
        settings = leased(load_settings(deploy))
        assert settings.roles == str(creds)
        cfg = RunConfig(out=tmp_path / "run", trials=1, n_debris=2, episodes=200, settings=settings)
        manifest = manifest_from_dict(build_manifest(cfg), source="deploy/run.toml")
        la = Launcher(manifest, settings, log_dir=tmp_path / deploy.stem / "logs")
        specs = [s for s in manifest.services if s.is_local]
        assert {s.name for s in specs} >= {"sim", "expert", "learner", "observer", "planner", "recorder"}
        for spec in specs:
            resolved = load_settings(la.child_config(spec))
            assert _tx(resolved) == {"lease": LEASE_MS, "keep_alive": KEEP_ALIVE}, (deploy.name, spec.name)
            usrpwd = resolved.passthrough["transport"]["auth"]["usrpwd"]
            assert usrpwd["user"] == spec.role, spec.name  # the role's own credentials, not the launch's
