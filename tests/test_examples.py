"""The examples of examples/ as a user runs them: a hand-written agent through ``ditaeval run``
and every reader of run folders (view, compare, table, failures, report), and a PPO policy
trained with Stable-Baselines3 on ``ditaeval.gym`` evaluated through the plug-in path (the
stop-rule example runs in test_stop_rule_plugins.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from ditaeval.cli import app

ROOT = Path(__file__).resolve().parents[1]
AGENT = "examples.hand_written_agent.agent:make_agent"


def invoke(*args):
    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output + repr(result.exception)
    return result


@pytest.fixture(scope="module")
def runs(tmp_path_factory, reference_data):
    root = tmp_path_factory.mktemp("example-runs")
    for name, agent in (("hand", AGENT), ("random", "random")):
        invoke("run", "--agent", agent, "--data-dir", reference_data, "--per-scene", 20, "--out", root / name)
    return root


@pytest.mark.slow
def test_the_hand_written_agent_runs_and_every_reader_takes_its_run_folder(runs, tmp_path):
    records = [json.loads(line) for line in (runs / "hand" / "episodes.jsonl").read_text().splitlines()]
    assert len(records) == 20 and {r["agent"] for r in records} == {"scan-and-approach"}
    assert any(r["success"] for r in records)
    page = tmp_path / "episode.html"
    shown = invoke("view", "episode", 0, "--run", runs / "hand", "--export-html", page)
    assert "wrote" in shown.output and page.read_text().lstrip().lower().startswith("<!doctype html")
    compared = invoke("compare", runs / "random", runs / "hand")
    assert "scan-and-approach" in compared.output or AGENT in compared.output
    table = invoke("table", runs / "random", runs / "hand", "--against", runs / "random")
    assert "scan-and-approach" in table.output
    failures = invoke("failures", runs / "hand")
    assert "scan-and-approach" in failures.output and (runs / "hand" / "failures.md").is_file()
    invoke("report", runs / "hand", "--out", tmp_path / "report")
    assert AGENT in (tmp_path / "report" / "report.md").read_text() or "scan-and-approach" in (
        tmp_path / "report" / "report.md").read_text()


@pytest.mark.slow
def test_the_stop_area_option_reaches_the_agent(runs, reference_data, tmp_path):
    invoke("run", "--agent", AGENT, "--agent-option", "stop_area=0.5", "--data-dir", reference_data,
           "--per-scene", 20, "--out", tmp_path / "never")
    records = [json.loads(line) for line in (tmp_path / "never" / "episodes.jsonl").read_text().splitlines()]
    default = [json.loads(line) for line in (runs / "hand" / "episodes.jsonl").read_text().splitlines()]
    done = sum(r["ended_by"] == "done" for r in records)
    assert done < sum(r["ended_by"] == "done" for r in default)  # a box of half the frame is rarely met


def test_each_example_has_a_readme_with_its_command():
    for folder, command in (("hand_written_agent", AGENT), ("stop_rule", "examples.stop_rule.rule:make_rule"),
                            ("sb3_ppo", "examples.sb3_ppo.agent:make_agent")):
        text = (ROOT / "examples" / folder / "README.md").read_text()
        assert command in text, folder


@pytest.mark.slow
def test_a_ppo_policy_trained_on_the_gym_env_is_evaluated_through_the_plugin_path(tmp_path, tiny_data, cache_dir):
    pytest.importorskip("stable_baselines3")
    import torch
    from stable_baselines3 import PPO

    from ditaeval.gym import NavigationEnv
    from examples.sb3_ppo.train import train

    model_path = tmp_path / "ppo.zip"
    trained = train(model_path, timesteps=128, n_steps=64, data_dir=tiny_data, cache_dir=cache_dir, split=None,
                    scenes=["FloorPlan231"])
    assert trained["steps"] >= 128 and model_path.is_file()
    out = tmp_path / "run"
    invoke("run", "--agent", "examples.sb3_ppo.agent:make_agent", "--policy", model_path, "--data-dir", tiny_data,
           "--cache-dir", cache_dir, "--per-scene", 3, "--out", out)
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(records) == 3 and {r["agent"] for r in records} == {"sb3-ppo"}
    # The plug-in saw what the environment shows the policy: its first p_lambda is the model's.
    model = PPO.load(model_path, device="cpu")
    env = NavigationEnv(data_dir=tiny_data, cache_dir=cache_dir, per_scene=3)
    obs, _ = env.reset(seed=0)
    batch = {key: np.asarray(value)[None] for key, value in obs.items()}
    with torch.no_grad():
        probs = model.policy.get_distribution(model.policy.obs_to_tensor(batch)[0]).distribution.probs
    assert records[0]["steps"][0]["p_lambda"] == pytest.approx(float(probs[0, 5]), abs=1e-6)
