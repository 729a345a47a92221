"""The expert's reward is an input of a run: only the expert and the evaluation know it.

``apprentice run --expert-weights``, the expert controller's ``--weights``, the recorder's
``--metadata``, ``apprentice export-mdp --expert-weights``, ``apprentice irl --true-weights`` and
``irl --from FILE.npz``; the planner learns without any truth and the orchestrator scores its
answer; the observer, the planner and the learner subscribe to nothing that carries the weights.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import subprocess
import typing
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import msgspec
import numpy as np
import pytest
from conftest import child_env

from protocols import messages as m
from protocols import task
from protocols.codec import decode, decode_header, encode
from protocols.keys import Keys
from protocols.session import Settings
from robots import controller
from services import cli
from services.nodes.observer.__main__ import Observer
from services.nodes.observer.watch import Watcher
from services.nodes.planner import __main__ as planner_main
from services.nodes.planner import export, measures, pipeline
from services.nodes.planner import mdp as M
from services.nodes.recorder import reader
from services.nodes.recorder.core import McapSink
from services.nodes.recorder.service import metadata_arg
from services.run import procs
from services.run.orchestrator import experiment, report

OTHER = (8.0, 12.0, -4.0, -9.0, -0.25)
"""An expert other than DESIGN.md's default (its signs, other magnitudes)."""
OTHER_ARG = "8,12,-4,-9,-0.25"
IDLE = (5.0, 5.0, -5.0, -5.0, -1.0)
"""An expert for whom sorting does not pay: it goes idle at once."""

BAD_WEIGHTS = [
    ("1,2,3", "got 3 value(s), need 5"),
    ("1,2,3,4,5,6", "got 6 value(s), need 5"),
    ("nan,1,1,1,1", "red_in_red is not a finite number"),
    ("1,1,1,1,inf", "action_penalty is not a finite number"),
    ("1,1,x,1,1", "expected 5 comma-separated numbers"),
]


def _error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    """Run ``apprentice ARGV`` in this process: exit 2 and exactly one error line, returned."""
    try:
        rc = cli.main(argv)
    except SystemExit as e:  # argparse's own errors: usage line + one error line
        rc = int(e.code or 0)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1, err
    return errors[0]


# ---------------------------------------------------------------- bad weight arguments


@pytest.mark.parametrize(("value", "needle"), BAD_WEIGHTS)
def test_bad_weights_are_one_error_line_and_exit_2(
    value: str, needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    line = _error(capsys, ["run", "--out", str(tmp_path / "run"), f"--expert-weights={value}"])
    assert line.startswith("apprentice run: error: --expert-weights") and needle in line, line
    assert not (tmp_path / "run").exists()  # refused before anything was launched
    line = _error(capsys, ["irl", "--from", str(tmp_path / "x.mcap"), f"--true-weights={value}"])
    assert line.startswith("apprentice irl: error: --true-weights") and needle in line, line
    out = tmp_path / "x.npz"
    line = _error(capsys, ["export-mdp", "--out", str(out), f"--expert-weights={value}"])
    assert line.startswith("apprentice export-mdp: error: --expert-weights") and needle in line, line
    assert not out.exists()


def test_controller_refuses_bad_weights_with_exit_2(hub: Settings) -> None:
    env = {**os.environ, **child_env(hub)}
    base = ["--robot", "expert", "--role", "expert", "--print-subscriptions"]
    for value, needle in BAD_WEIGHTS[:3]:
        r = subprocess.run(
            procs.python_module("robots.controller", *base, f"--weights={value}"),
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert r.returncode == 2, (r.returncode, r.stderr)
        errors = [line for line in r.stderr.splitlines() if "error:" in line]
        assert len(errors) == 1 and "--weights" in errors[0] and needle in errors[0], r.stderr
        assert "Traceback" not in r.stderr
    args = controller.build_parser().parse_args(["--robot", "expert", "--role", "expert", "--weights=5,5,-5,-5,-1"])
    controller.check_args(args)
    assert args.weights == IDLE
    default = controller.build_parser().parse_args(["--robot", "expert", "--role", "expert"])
    controller.check_args(default)
    assert default.weights == task.TRUE_WEIGHTS


# ---------------------------------------------------------------- the run's manifest and metrics


def test_manifest_gives_the_weights_to_the_expert_and_the_recorder_only(tmp_path: Path) -> None:
    for phase in ("all", "expert"):
        cfg = experiment.RunConfig(out=tmp_path, phase=phase, expert_weights=OTHER, sampler="physics")
        services = experiment.build_manifest(cfg)["services"]
        text = task.format_weights(OTHER)
        assert services["expert"]["args"][-1] == f"--weights={text}"
        assert task.parse_weights(text) == OTHER
        for name, svc in services.items():
            flat = json.dumps(svc)
            if name != "expert":
                assert "--weights" not in flat, name
                assert text not in flat, name
            if name not in ("expert", "recorder"):
                assert "8.0, 12.0" not in flat and "apprentice.run" not in flat, f"{name} is told the weights: {flat}"
        # the recorder writes them into the recording, for the evaluation after the run
        rec = services["recorder"]["args"]
        name, values = metadata_arg(rec[rec.index("--metadata") + 1])
        assert name == "apprentice.run"
        assert json.loads(values["expert_weights"]) == list(OTHER)
        assert values["seed"] == "0" and values["phase"] == phase
        assert {"learner", "observer"} <= set(services) and ("planner" in services) == (phase == "all")


def test_metrics_and_report_name_the_weights(tmp_path: Path) -> None:
    cfg = experiment.RunConfig(out=tmp_path, phase="expert", expert_weights=OTHER)
    metrics = experiment.metrics_of(cfg, [], 1.0, {})
    assert metrics["expert_weights"] == list(OTHER) and metrics["features"] == list(task.FEATURES)
    text = report.render(metrics, tmp_path).read_text()
    head = "\n".join(text.splitlines()[:6])
    assert "Expert's reward weights: red_in_red 8, green_in_green 12, red_in_green -4" in head, head
    assert "action_penalty -0.25" in head
    old = {k: v for k, v in metrics.items() if k not in ("expert_weights", "features")}  # an older metrics.json
    assert "not recorded" in report.render(old, tmp_path).read_text()


# ---------------------------------------------------------------- the planner learns blind


class _Pub:
    def __init__(self) -> None:
        self.sent: list[Any] = []

    def put(self, msg: Any) -> None:
        self.sent.append(msg)


OBSERVER_SRC = "observer:1:test"


def _fake_node(ns: str = "apprentice") -> Any:
    """Enough of a Node for the planner: publishers that keep what is put, and an observer whose NodeInfo
    on its own key names ``OBSERVER_SRC`` (the planner takes trajectories from that session only)."""
    pubs: dict[str, _Pub] = {}
    keys = Keys(ns)
    observer = m.NodeInfo(name="observer", pid=1, host="test", src=OBSERVER_SRC)

    def query_keyed(wanted: list[str], _cls: type, timeout: float = 1.0) -> list[tuple[str, m.NodeInfo]]:
        return [(k, observer) for k in wanted if k == keys.node_info("observer")]

    return SimpleNamespace(
        keys=keys,
        publisher=lambda k: pubs.setdefault(k, _Pub()),
        log=logging.getLogger("test"),
        pubs=pubs,
        query_keyed=query_keyed,
    )


def test_planner_answers_irl_unscored_and_the_orchestrator_scores_it() -> None:
    params = dataclasses.replace(task.DEFAULT_PARAMS, true_weights=OTHER)
    truth_mdp = M.debris_mdp(params, lane=params.expert_lane)
    (demo,), (end,) = export.synthetic_demonstrations(truth_mdp, 1, seed=5, params=params)
    node = _fake_node()
    pl = planner_main.Planner(node, planner_main.build_parser().parse_args(["--no-auto"]))
    assert pl.mdp.true_weights is None  # the planner's MDP knows no reward
    assert pl.subscriptions == [node.keys.trajectory("expert")]
    steps = tuple(m.TrajectoryStep(state=task.state_of(s), action=task.ACTIONS[a]) for s, a in demo)
    traj = m.Trajectory(target="expert", steps=steps, complete=True, episode=3)
    pl.on_trajectory("k", SimpleNamespace(src="rogue:2:test"), traj)  # type: ignore[arg-type]
    assert pl.state.trajectories == {}  # not the observer's session: refused
    pl.on_trajectory("k", SimpleNamespace(src=OBSERVER_SRC), traj)  # type: ignore[arg-type]

    for cut in (0, 5):
        rep = pl.on_request("k", m.PlannerRequest(command="irl", max_debris=cut))
        assert isinstance(rep, m.IrlReply) and rep.ok, rep
        assert decode(encode(rep), m.IrlReply)[1] == rep  # 216 actions and the visited states fit the wire
        assert len(rep.policy) == task.N_STATES and rep.episode == 3 and rep.max_debris == cut
        assert list(rep.visited) == sorted({s for s, _ in M.cut_to_debris(truth_mdp, demo, cut)})
        assert len(rep.weights) == task.N_FEATURES and rep.n_steps == len(M.cut_to_debris(truth_mdp, demo, cut))
        # the orchestrator's scores are what learning with the truth would have measured
        scored = experiment.score_irl(truth_mdp, measures.truth(truth_mdp), rep)
        ref = pipeline.learn_reward(truth_mdp, [demo], ends=[end], max_debris=cut).figures()
        for k in ("policy_divergence_pct", "policy_divergence_visited_pct", "strict_divergence_pct", "ile"):
            assert scored[k] == pytest.approx(ref[k], abs=1e-9), k
        assert scored["ile_per_state_mean"] == pytest.approx(ref["ile_per_state_mean"], abs=1e-9)
        assert scored["weights"] == pytest.approx(ref["weights"])
    published = node.pubs[node.keys.planner_reward].sent
    assert len(published) == 1  # the full trajectory's estimate only
    est = published[0]
    assert isinstance(est, m.RewardEstimate)
    assert all(math.isnan(x) for x in (est.ile, est.policy_divergence_pct, est.strict_divergence_pct))
    assert "--no-evaluate" not in planner_main.build_parser().format_help()

    empty = planner_main.Planner(_fake_node(), planner_main.build_parser().parse_args(["--no-auto"]))
    no = empty.on_request("k", m.PlannerRequest(command="irl"))
    assert isinstance(no, m.IrlReply) and not no.ok and "no complete trajectory" in no.detail


# ---------------------------------------------------------------- nobody else hears the weights


def test_observer_planner_and_learner_subscribe_to_nothing_that_carries_the_weights() -> None:
    k = Keys("apprentice")
    observer = Observer(_fake_node(), Watcher("expert")).subscriptions
    planner = planner_main.subscription_keys(k, "expert")
    learner = controller.subscription_keys(k, "learner", "learner", "expert")
    expert = controller.subscription_keys(k, "expert", "expert")
    # what each may hear, and nothing more
    assert set(observer) == {k.clock, k.robot_state("expert"), k.world, k.run_phase}
    assert planner == [k.trajectory("expert")]
    assert set(learner) == {k.clock, k.robot_state("learner"), k.world, k.mdp_state("expert"), k.planner_policy}
    assert set(expert) == {k.clock, k.robot_state("expert"), k.world}
    # Only the expert controller holds the weights on the wire side; what it publishes (its cmd
    # and skill keys), the orchestrator's results and any wildcard reach none of the three.
    expert_out = {k.robot_cmd("expert"), k.robot_skill("expert"), k.run_result}
    for who, keys in (("observer", observer), ("planner", planner), ("learner", learner)):
        assert not expert_out & set(keys), f"the {who} hears {expert_out & set(keys)}"
        assert not any("*" in key for key in keys), f"the {who} subscribes to a wildcard: {keys}"
    # No message type has a field for the expert's weights: the only weights on the wire are the
    # planner's learned ones (RewardEstimate on planner/reward, IrlReply to the orchestrator).
    with_weights = {
        cls.__name__
        for cls in m.ALL_TYPES
        for f in msgspec.structs.fields(cls)
        if "weight" in f.name or "reward" in f.name or "truth" in f.name
    }
    assert with_weights == {"RewardEstimate", "IrlReply"}
    # and what the observer and the learner hear from the orchestrator and the observer never says them
    hints = {cls: typing.get_type_hints(cls) for cls in (m.RunPhase, m.MdpState, m.BestResponse, m.Trajectory)}
    assert all("weights" not in h for h in hints.values())


def _no_weights_in(value: Any, weights: tuple[float, ...], where: str) -> None:
    """Fail if ``value`` (a decoded msgpack payload) holds ``weights`` as numbers or as text."""
    texts = (task.format_weights(weights), ", ".join(repr(w) for w in weights), json.dumps(list(weights)))
    if isinstance(value, (list, tuple)):
        nums = [x for x in value if isinstance(x, (int, float)) and not isinstance(x, bool)]
        same = len(nums) == len(weights) == len(value) and all(a == b for a, b in zip(nums, weights, strict=True))
        assert not same, where
        for x in value:
            _no_weights_in(x, weights, where)
    elif isinstance(value, dict):
        for x in value.values():
            _no_weights_in(x, weights, where)
    elif isinstance(value, str):
        assert not any(t in value for t in texts), f"{where}: {value[:200]}"


def assert_recording_never_carries(path: Path, weights: tuple[float, ...]) -> int:
    """Every message of a recording (every key of the run) checked; returns how many."""
    import msgpack

    n = 0
    for msg in reader.iter_messages(path):
        _no_weights_in(msgpack.unpackb(msg.data, raw=False), weights, msg.key)
        n += 1
    return n


# ---------------------------------------------------------------- recording metadata


def test_recorder_metadata_records_and_the_offline_truth(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    name, values = metadata_arg('apprentice.run={"expert_weights": [8, 12, -4, -9, -0.25], "seed": 3, "phase": "x"}')
    assert name == "apprentice.run" and values == {
        "expert_weights": "[8, 12, -4, -9, -0.25]",
        "seed": "3",
        "phase": "x",
    }
    path = tmp_path / "r.mcap"
    sink = McapSink(path, metadata={"namespace": "ns"}, records={name: values})
    payload = encode(m.Clock(tick=1, sim_time=0.1, dt=0.1), seq=0, src="s")
    sink.write("ns/sim/clock", payload, 1_000, decode_header(payload))
    sink.close()
    assert reader.metadata(path, "apprentice.run") == values
    assert reader.metadata(path, "apprentice.recording") is not None
    assert reader.metadata(path, "nothing") is None
    for bad, needle in (("noequals", "NAME=JSON"), ("a.b={", "not JSON"), ("a.b=[1]", "JSON object")):
        line = _error(capsys, ["record", "-o", str(tmp_path / "x.mcap"), "--metadata", bad])
        assert "--metadata" in line and needle in line, line
    assert "writes that record itself" in _error(
        capsys, ["record", "-o", str(tmp_path / "x.mcap"), "--metadata", "apprentice.stats={}"]
    )


# ---------------------------------------------------------------- export-mdp -> irl --from FILE.npz


def _irl_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict[str, Any]:
    assert cli.main(["irl", *argv, "--json"]) == 0
    out: dict[str, Any] = json.loads(capsys.readouterr().out)
    return out


def test_export_mdp_of_another_expert_round_trips_through_irl(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "other.npz"
    argv = ["export-mdp", "--out", str(out), "--synthetic", "3", "--seed", "2", f"--expert-weights={OTHER_ARG}"]
    assert cli.main(argv) == 0
    assert "expert weights 8.0,12.0,-4.0,-9.0,-0.25" in capsys.readouterr().out
    with np.load(out) as z:
        assert z["true_weights"].tolist() == list(OTHER)
        assert z["traj_end"].tolist() == ["finished"] * 3 and z["traj_truncated"].tolist() == [False] * 3
        assert json.loads(str(z["params_json"]))["true_weights"] == list(OTHER)
    params = dataclasses.replace(task.DEFAULT_PARAMS, true_weights=OTHER)
    assert export.load(out)[1] == export.synthetic_trajectories(M.debris_mdp(params), 3, 2, params)

    res = _irl_json(capsys, "--from", str(out))
    assert res["truth"] == "file" and res["true_weights"] == list(OTHER) and res["source"] == "npz"
    mdp, d = export.load_demonstrations(out)
    ref = pipeline.learn_reward(mdp, d.trajectories, ends=d.ends, true_weights=OTHER).figures()
    for k in ("policy_divergence_pct", "policy_divergence_visited_pct", "strict_divergence_pct", "ile"):
        assert res[k] == pytest.approx(ref[k], abs=1e-9), k
    assert res["weights"] == pytest.approx(ref["weights"])
    # an argument overrides the file's truth
    arg = _irl_json(capsys, "--from", str(out), "--true-weights", "10,10,-10,-10,-0.5")
    assert arg["truth"] == "argument" and arg["true_weights"] == list(task.TRUE_WEIGHTS)
    for key in ("policy_divergence_pct", "policy_divergence_visited_pct", "ile", "weights"):
        assert arg[key] is not None, key
    assert arg["weights"] == res["weights"]

    # a cut to 5 sorts is a prefix, and says so in the file
    cut = tmp_path / "cut.npz"
    argv = ["export-mdp", "--out", str(cut), "--synthetic", "2", "--max-debris", "5", f"--expert-weights={OTHER_ARG}"]
    assert cli.main(argv) == 0
    capsys.readouterr()
    with np.load(cut) as z:
        assert z["traj_end"].tolist() == ["window"] * 2 and z["traj_truncated"].tolist() == [True] * 2
    assert _irl_json(capsys, "--from", str(cut))["truncated_trajectories"] == 2


def test_an_idle_expert_is_exported_as_idle(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "idle.npz"
    assert cli.main(["export-mdp", "--out", str(out), "--synthetic", "2", "--expert-weights=5,5,-5,-5,-1"]) == 0
    assert "2 idle" in capsys.readouterr().out
    _, d = export.load_demonstrations(out)
    assert d.ends == ["idle", "idle"] and d.truncated == [False, False] and d.true_weights == IDLE
    res = _irl_json(capsys, "--from", str(out))
    assert res["truth"] == "file" and res["truncated_trajectories"] == 0


def test_irl_from_trajectories_alone_has_no_truth_unless_given(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = M.debris_mdp()
    trajs, ends = export.synthetic_demonstrations(base, 2, seed=1)
    src = tmp_path / "demos.npz"
    np.savez(src, **M.pack_trajectories(trajs))  # the layout --save-trajectories writes
    res = _irl_json(capsys, "--from", str(src))
    assert res["truth"] == "none" and res["true_weights"] is None
    for key in ("policy_divergence_pct", "policy_divergence_visited_pct", "strict_divergence_pct", "ile"):
        assert res[key] is None, key
    assert len(res["weights"]) == 5 and res["steps"] == sum(len(t) for t in trajs)
    assert cli.main(["irl", "--from", str(src)]) == 0
    text = capsys.readouterr().out
    assert "no truth to score against" in text and "ILE" not in text and "policy divergence" not in text
    given = _irl_json(capsys, "--from", str(src), "--true-weights", "10,10,-10,-10,-0.5")
    assert given["truth"] == "argument" and given["ile"] is not None
    ref = pipeline.learn_reward(base, trajs, ends=ends, true_weights=task.TRUE_WEIGHTS).figures()
    assert given["policy_divergence_pct"] == pytest.approx(ref["policy_divergence_pct"], abs=1e-9)
    assert cli.main(["irl", "--from", str(src), "--true-weights", "10,10,-10,-10,-0.5"]) == 0
    assert "scored against     10.0,10.0,-10.0,-10.0,-0.5 (from the argument)" in capsys.readouterr().out


def test_npz_ends_are_read_back_and_checked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = M.debris_mdp()
    trajs, _ = export.synthetic_demonstrations(base, 2, seed=1)
    short = [t[:10] for t in trajs]  # debris left, last action not noop: guessed "window"
    flagged = tmp_path / "flagged.npz"
    np.savez(flagged, **M.pack_trajectories(short), traj_truncated=np.array([True, False]))
    d = export.read_demonstrations(flagged, base)
    assert d.ends == ["window", "window"] and d.truncated == [True, False] and d.true_weights is None
    ended = tmp_path / "ended.npz"
    np.savez(ended, **M.pack_trajectories(short), traj_end=np.array(["idle", "window"]))
    d = export.read_demonstrations(ended, base)
    assert d.ends == ["idle", "window"] and d.truncated == [False, True]
    assert export.read_trajectories(ended, base) == (short, [False, True])
    for name, arrays, needle in (
        ("unknown.npz", {"traj_end": np.array(["idle", "later"])}, "traj_end holds ['later']"),
        ("count.npz", {"traj_end": np.array(["idle"])}, "traj_end must be 2 strings"),
        ("numbers.npz", {"traj_end": np.array([1, 2])}, "traj_end must be 2 strings"),
        (
            "disagree.npz",
            {"traj_end": np.array(["idle", "window"]), "traj_truncated": np.array([True, True])},
            "traj_truncated disagrees with traj_end",
        ),
        ("weights.npz", {"true_weights": np.array([1.0, np.nan, 0, 0, 0])}, "green_in_green is not a finite"),
    ):
        bad = tmp_path / name
        np.savez(bad, **M.pack_trajectories(short), **arrays)
        line = _error(capsys, ["irl", "--from", str(bad)])
        assert f"--from {bad}" in line and needle in line, line
    assert "no such file" in _error(capsys, ["irl", "--from", str(tmp_path / "missing.npz")])


# ---------------------------------------------------------------- the weights reach the expert


@pytest.mark.integration
def test_an_expert_for_whom_sorting_does_not_pay_stays_idle(tmp_path: Path, namespace: str) -> None:
    """End to end: the run's weights are what the expert controller acts on (DESIGN.md's default
    sorts both debris, see test_run_integration), and the recording says whose they were."""
    from test_run_integration import run_cli

    out = tmp_path / "idle"
    argv = ["--phase", "expert", "--trials", "1", "--n-debris", "2", "--out", str(out), "--json"]
    r = run_cli([*argv, "--expert-weights=5,5,-5,-5,-1", "--expert-limit", "20"], tmp_path, namespace)
    assert r.returncode == 0, r.stderr[-3000:]
    metrics = json.loads(r.stdout.strip().splitlines()[-1])
    assert metrics["expert_weights"] == list(IDLE)
    assert metrics["expert"]["sorted_correct"] == [0] and metrics["expert"]["timed_out"] == [True]
    skill_key = Keys(namespace).robot_skill("expert")
    actions = {
        decode(msg.data, m.Skill)[1].action
        for msg in reader.iter_messages(out / "recording.mcap")
        if msg.key == skill_key
    }
    assert actions and actions <= {"noop", ""}, actions  # it never moved: sorting does not pay it
    meta = reader.metadata(out / "recording.mcap", "apprentice.run")
    assert meta is not None and json.loads(meta["expert_weights"]) == list(IDLE)
    assert assert_recording_never_carries(out / "recording.mcap", IDLE) > 0
