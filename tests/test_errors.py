"""One error root (issue 14, part 4): every error the code raises on purpose is an ApprenticeError,
bad input below UsageError (exit 2), run-time failures below Failure (exit 1), and one function
turns any of them into a command's single line and status."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import pytest

from protocols.errors import EXIT_FAILED, EXIT_USAGE, ApprenticeError, Failure, UsageError, exit_status

PACKAGES = ("protocols", "sim_host", "robots", "services")


def _modules() -> list[str]:
    names: list[str] = []
    for pkg in PACKAGES:
        mod = importlib.import_module(pkg)
        names.append(pkg)
        names += [m.name for m in pkgutil.walk_packages(mod.__path__, prefix=f"{pkg}.")]
    return names


def _our_exceptions() -> dict[str, type[BaseException]]:
    found: dict[str, type[BaseException]] = {}
    for name in _modules():
        mod = importlib.import_module(name)
        for obj in vars(mod).values():
            if inspect.isclass(obj) and issubclass(obj, BaseException) and obj.__module__.split(".")[0] in PACKAGES:
                found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return found


def test_every_error_of_the_code_is_below_the_root() -> None:
    errors = _our_exceptions()
    assert len(errors) >= 15, sorted(errors)  # the tree is found, not an empty walk
    stray = sorted(n for n, cls in errors.items() if not issubclass(cls, ApprenticeError))
    assert not stray, f"errors outside ApprenticeError: {stray}"
    both = sorted(n for n, cls in errors.items() if issubclass(cls, UsageError) and issubclass(cls, Failure))
    assert not both, f"errors that are both usage and failure: {both}"


@pytest.mark.parametrize(
    ("name", "kind"),
    [
        ("protocols.errors.ProtocolError", UsageError),
        ("protocols.session.ConfigError", UsageError),
        ("services.run.launcher.manifest.ManifestError", UsageError),
        ("services.nodes.recorder.reader.McapFileError", UsageError),
        ("services.nodes.planner.irl.TrajectoryError", UsageError),
        ("protocols.node.QueryFailed", Failure),
        ("services.run.orchestrator.errors.ExperimentError", Failure),
        ("services.run.launcher.runtime.LaunchFailed", Failure),
    ],
)
def test_each_error_has_the_exit_code_of_its_kind(name: str, kind: type[ApprenticeError]) -> None:
    cls = _our_exceptions()[name]
    assert issubclass(cls, kind)
    assert cls.exit_code == (EXIT_USAGE if kind is UsageError else EXIT_FAILED)  # type: ignore[attr-defined]


def test_exit_status_prints_one_line_and_maps_the_code(capsys: pytest.CaptureFixture[str]) -> None:
    from protocols.session import ConfigError

    assert exit_status("apprentice run", ConfigError("deploy.toml: zenoh.mode: must be peer or client")) == 2
    assert exit_status("apprentice run", Failure("service 'sim' exited with status -9")) == 1
    assert exit_status("apprentice run", KeyError("tick")) == 1
    err = capsys.readouterr().err.splitlines()
    assert err == [
        "apprentice run: error: deploy.toml: zenoh.mode: must be peer or client",
        "apprentice run: failed: service 'sim' exited with status -9",
        "apprentice run: failed: KeyError: 'tick'",
    ]
