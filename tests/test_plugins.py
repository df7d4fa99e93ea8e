"""Agent plug-ins (``--agent package.module:factory``, the ``ditaeval.agents`` entry points):
the shipped agents through the plug-in path give the same records byte for byte, on one
process or several; a plug-in that breaks the protocol is one line and leaves no file."""

from __future__ import annotations

import json

import numpy as np
import plugin_agents
import pytest
from cli_checks import one_line_error
from typer.testing import CliRunner

from ditaeval.agents import plugins
from ditaeval.agents.base import DECISION_INDEX, StepResult
from ditaeval.cli import app
from ditaeval.errors import DitaevalError
from ditaeval.evaluate import processes

PER_SCENE = 12


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def run_args(data, out, agent, *extra):
    return ["run", "--split", "test", "--agent", agent, "--data-dir", data, "--per-scene", PER_SCENE,
            "--out", out, *extra]


def finished(result, folder):
    assert result.exit_code == 0, result.output + repr(result.exception)
    return (folder / "episodes.jsonl").read_bytes()


@pytest.mark.slow
@pytest.mark.parametrize("shipped, factory, kinds", [
    ("random", "random", ()),
    ("mjolnir-o", "mjolnir_o", ("policy",)),
    ("dita", "dita", ("policy", "judge")),
])
def test_shipped_agents_through_the_plugin_path_give_byte_identical_records(
        tmp_path, tiny_data, tiny_checkpoints, shipped, factory, kinds):
    given = {"policy": tiny_checkpoints["policy-largest"], "judge": tiny_checkpoints["judge"]}
    extra = [item for kind in kinds for item in (f"--{kind}", given[kind])]
    spec = f"ditaeval.agents.factories:{factory}"
    direct = finished(invoke(*run_args(tiny_data, tmp_path / "direct", shipped, *extra)), tmp_path / "direct")
    plugged = finished(invoke(*run_args(tiny_data, tmp_path / "plugged", spec, *extra)), tmp_path / "plugged")
    assert plugged == direct and len(direct.splitlines()) == PER_SCENE
    manifest = json.loads((tmp_path / "plugged" / "manifest.json").read_text())
    summary = json.loads((tmp_path / "plugged" / "summary.json").read_text())
    assert manifest["config"]["agent"] == summary["run"]["agent"] == spec
    assert summary["agent"] == shipped  # the records' agent: the object's name
    assert manifest["plugin"]["target"] == spec and manifest["plugin"]["module_sha256"]
    assert f"--agent {spec}" in manifest["command"]
    assert sorted(manifest["checkpoints"]) == sorted(kinds)


@pytest.mark.slow
def test_a_plugin_runs_on_several_processes_as_on_one(tmp_path, reference_data, monkeypatch):
    """The worker rebuilds the plug-in from its spec and options (AgentRecipe)."""
    monkeypatch.setattr(processes, "MIN_EPISODES_PER_PROCESS", 5)
    common = ("--agent-option", "stop_area=0.01")
    spec = "examples.hand_written_agent.agent:make_agent"
    one = finished(invoke(*run_args(reference_data, tmp_path / "one", spec, *common, "--jobs", 1)), tmp_path / "one")
    two = finished(invoke(*run_args(reference_data, tmp_path / "two", spec, *common, "--jobs", 2)), tmp_path / "two")
    assert one == two
    record = json.loads(one.splitlines()[0])
    assert record["agent"] == "scan-and-approach"


def test_the_factory_gets_the_runs_settings(tmp_path, reference_data, tiny_checkpoints):
    plugin_agents.SEEN.clear()
    out = tmp_path / "run"
    finished(invoke(*run_args(reference_data, out, "plugin_agents:recording", "--policy",
                              tiny_checkpoints["policy-largest"], "--threshold", 1.25, "--agent-option", "a=1",
                              "--agent-option", "b=x=y", "--batch-size", 4)), out)
    seen = plugin_agents.SEEN
    assert seen["num_slots"] == 4 and seen["threshold"] == 1.25 and seen["device"] == "cpu"
    assert seen["checkpoints"] == {"policy": tiny_checkpoints["policy-largest"]}
    assert seen["options"] == {"a": "1", "b": "x=y"}
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["config"]["agent_options"] == {"a": "1", "b": "x=y"} and "device" not in manifest["config"]
    assert "--agent-option a=1 --agent-option b=x=y" in manifest["command"]
    again = invoke(*run_args(reference_data, out, "plugin_agents:recording", "--policy",
                             tiny_checkpoints["policy-largest"], "--threshold", 1.25, "--agent-option", "a=2"))
    one_line_error(again, "other settings", "agent_options")  # the options decide the run


@pytest.mark.slow
def test_an_installed_entry_point_is_found_by_name(tmp_path, reference_data, monkeypatch):
    site = tmp_path / "site"
    info = site / "myagents-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: myagents\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[ditaeval.agents]\n"
                                           "handwritten = examples.hand_written_agent.agent:make_agent\n")
    monkeypatch.syspath_prepend(str(site))
    assert "handwritten" in plugins.installed_names()
    assert plugins.target_of("handwritten") == "examples.hand_written_agent.agent:make_agent"
    by_name = finished(invoke(*run_args(reference_data, tmp_path / "name", "handwritten")), tmp_path / "name")
    by_spec = finished(invoke(*run_args(reference_data, tmp_path / "spec",
                                        "examples.hand_written_agent.agent:make_agent")), tmp_path / "spec")
    assert by_name == by_spec
    unknown = invoke(*run_args(reference_data, tmp_path / "x", "runner"))
    one_line_error(unknown, "unknown agent 'runner'", "dita", "package.module:factory", "handwritten")
    assert not (tmp_path / "x").exists()


BROKEN = [
    ("no_such_module:make", "no module named 'no_such_module'"),
    ("plugin_agents:missing", "has no attribute 'missing'"),
    ("plugin_agents:SEEN", "not a callable factory"),
    ("plugin_agents:raises", "the factory raised RuntimeError: no weights here (at tests/plugin_agents.py:"),
    ("plugin_agents:returns_none", "returned None without name and reset and act"),
    ("plugin_agents:no_act", "without act"),
    ("plugin_agents:number_name", "its name is 7"),
    ("plugin_agents:act_raises", "act raised ZeroDivisionError"),
    ("plugin_agents:returns_dict", "act returned a dict, not a ditaeval.agents.base.StepResult"),
    ("plugin_agents:float_actions", "action of dtype float64"),
    ("plugin_agents:long_actions", "action of shape (2,) for 1 slots"),
    ("plugin_agents:list_actions", "action as a list"),
    ("plugin_agents:action_seven", "action 7 at row 0; it must be in 0..5"),
    ("plugin_agents:p_lambda_above_one", "p_lambda 1.5 at row 0"),
    ("plugin_agents:nan_fused", "p_d NaN at row 0 with decision fused"),
    ("a:b:c", "one colon"),
]


@pytest.mark.parametrize("spec, fragment", BROKEN, ids=[spec for spec, _ in BROKEN])
def test_a_plugin_that_breaks_the_protocol_is_one_line_before_any_file(tmp_path, reference_data, spec, fragment):
    out = tmp_path / "run"
    line = one_line_error(invoke(*run_args(reference_data, out, spec)), fragment)
    assert spec.split(":")[0] in line
    assert not out.exists()


def test_a_plugin_failing_mid_run_leaves_the_folder_as_it_was(tmp_path, reference_data, monkeypatch):
    from ditaeval.evaluate.runner import RunConfig, run

    out = tmp_path / "run"
    spec = "plugin_agents:flaky"
    monkeypatch.setattr(plugin_agents, "FAIL_AFTER", [8])  # past the preflight's 2 resets, within the run
    fresh = invoke(*run_args(reference_data, out, spec, "--batch-size", 2))
    assert fresh.exit_code == 2 and "Traceback" not in fresh.output
    last = fresh.stderr.strip().splitlines()[-1]  # after the progress bar of the episodes run
    assert last.startswith("error: agent plugin_agents:flaky: act gave action 9") and "nothing of this run" in last
    assert not out.exists()

    monkeypatch.setattr(plugin_agents, "FAIL_AFTER", [None])
    config = RunConfig(agent=spec, data_dir=str(reference_data), per_scene=PER_SCENE)

    def stop_after_two(record, seen=[]):  # noqa: B006 - a counter across calls
        seen.append(record)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(config, out=out, batch_size=2, progress=False, on_record=stop_after_two)
    before = {path.name: path.read_bytes() for path in out.iterdir()}
    assert len(before["episodes.jsonl"].splitlines()) >= 2
    monkeypatch.setattr(plugin_agents, "FAIL_AFTER", [PER_SCENE - 1])  # after records were appended
    appended = []
    with pytest.raises(plugins.PluginError, match="holds what it held before"):
        run(config, out=out, resume=True, batch_size=2, progress=False, on_record=appended.append)
    assert appended and {path.name: path.read_bytes() for path in out.iterdir()} == before
    monkeypatch.setattr(plugin_agents, "FAIL_AFTER", [None])
    result = run(config, out=out, resume=True, batch_size=2, progress=False)
    assert result.episodes == PER_SCENE


def test_a_plugin_failing_in_a_worker_process_leaves_no_file(tmp_path, reference_data, monkeypatch):
    monkeypatch.setattr(processes, "MIN_EPISODES_PER_PROCESS", 5)
    out = tmp_path / "run"
    result = invoke(*run_args(reference_data, out, "plugin_agents:flaky", "--agent-option", "in_worker=2",
                              "--jobs", 2))
    assert result.exit_code == 2 and "Traceback" not in result.output
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("error: an evaluation process failed: agent plugin_agents:flaky: act gave action 9")
    assert "nothing of this run was kept" in last and not out.exists()


def test_options_and_device_are_for_plugins(tmp_path, reference_data):
    one_line_error(invoke(*run_args(reference_data, tmp_path / "a", "random", "--agent-option", "x=1")),
                   "--agent-option x=... applies to plug-in agents")
    one_line_error(invoke(*run_args(reference_data, tmp_path / "b", "random", "--device", "cuda")),
                   "agent random evaluates on cpu")
    one_line_error(invoke(*run_args(reference_data, tmp_path / "c", "plugin_agents:recording", "--agent-option",
                                    "novalue")), "give KEY=VALUE")
    one_line_error(invoke(*run_args(reference_data, tmp_path / "d", "plugin_agents:recording", "--agent-option",
                                    "k=1", "--agent-option", "k=2")), "k is given twice")
    one_line_error(invoke(*run_args(reference_data, tmp_path / "e", "plugin_agents:recording", "--device", "tpu")),
                   "--device 'tpu'")
    assert not any((tmp_path / name).exists() for name in "abcde")


# -- the checks themselves ---------------------------------------------------------------------
def step(batch=3, **fields):
    base = {"action": np.zeros(batch, dtype=np.int64), "p_lambda": np.full(batch, 0.2),
            "p_d": np.full(batch, np.nan), "decision": np.full(batch, DECISION_INDEX["policy"], dtype=np.int8),
            "policy_action": np.zeros(batch, dtype=np.int64)}
    return StepResult(**{**base, **fields})


def test_check_step_accepts_the_shipped_shapes_and_names_the_first_bad_row():
    assert plugins.check_step(step(), 3, "x") is not None
    plugins.check_step(step(p_lambda=np.full(3, np.nan), policy_action=np.full(3, -1)), 3, "x")  # no policy
    plugins.check_step(step(decision=np.full(3, DECISION_INDEX["fused"], dtype=np.int64), p_d=np.ones(3)), 3, "x")
    plugins.check_step(step(batch=0), 0, "x")
    with pytest.raises(plugins.PluginError, match="action 6 at row 2"):
        plugins.check_step(step(action=np.array([0, 5, 6])), 3, "x")
    with pytest.raises(plugins.PluginError, match="decision 9 at row 1"):
        plugins.check_step(step(decision=np.array([0, 9, 0])), 3, "x")
    with pytest.raises(plugins.PluginError, match="policy_action -2 at row 0"):
        plugins.check_step(step(policy_action=np.array([-2, 0, 0])), 3, "x")
    with pytest.raises(plugins.PluginError, match="p_d inf at row 1"):
        plugins.check_step(step(p_d=np.array([np.nan, np.inf, 0.5])), 3, "x")
    with pytest.raises(plugins.PluginError, match="p_lambda NaN at row 1 with decision undetected"):
        plugins.check_step(step(decision=np.array([0, DECISION_INDEX["undetected"], 0]),
                                p_lambda=np.array([0.1, np.nan, 0.1])), 3, "x")
    with pytest.raises(plugins.PluginError, match="p_lambda NaN at row 0 beside rows with a probability"):
        plugins.check_step(step(p_lambda=np.array([np.nan, 0.1, 0.1])), 3, "x")
    with pytest.raises(plugins.PluginError, match="decision of dtype bool"):
        plugins.check_step(step(decision=np.zeros(3, dtype=bool)), 3, "x")


def test_a_checked_agent_refuses_a_policy_that_turns_nan():
    agent = plugins.make_plugin_agent("plugin_agents:nan_after_first_step", 2, {}, 1.5)
    slots, states, uniforms = np.arange(2), np.zeros(2, dtype=np.int64), np.full((2, 3), 0.5)
    agent.act(slots, states, uniforms)
    with pytest.raises(plugins.PluginError, match="NaN at every row after giving probabilities"):
        agent.act(slots, states, uniforms)
    scripted = plugins.make_plugin_agent("plugin_agents:scripted", 2, {}, 1.5)
    for _ in range(2):  # never a probability: a scripted policy, as the servo
        assert scripted.act(slots, states, uniforms).action.tolist() == [2, 2]


def test_parse_options_and_device():
    assert plugins.parse_options(["a=1", "b.c=", "d=e=f"]) == {"a": "1", "b.c": "", "d": "e=f"}
    assert plugins.parse_options(None) == {}
    for bad in (["=1"], ["1a=2"], ["a"]):
        with pytest.raises(DitaevalError, match="KEY=VALUE"):
            plugins.parse_options(bad)
    assert [plugins.check_device(d) for d in ("cpu", "cuda", "cuda:1", "mps")] == ["cpu", "cuda", "cuda:1", "mps"]
    with pytest.raises(DitaevalError, match="--device"):
        plugins.check_device("cuda:x")
