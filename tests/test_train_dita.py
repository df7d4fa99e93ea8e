"""``ditaeval train`` for DITA on the built-in world: policy + judge checkpoints that load."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from ditaeval.cli import app
from ditaeval.io import read_jsonl
from ditaeval.train.config import SMOKE

runner = CliRunner()
# Two built-in scenes keep the test fast: one kitchen to train on, one val kitchen.
SCENES = ["--train-scenes", "FloorPlan1", "--val-scenes", "FloorPlan31"]


@pytest.mark.slow
def test_smoke_dita_trains_policy_and_judge_and_run_loads_them(cache_dir, tmp_path):
    out = tmp_path / "dita"
    result = runner.invoke(app, ["train", "--preset", "smoke", *SCENES, "--seed", "1", "--episodes", "32",
                                 "--focal-gamma", "0.5", "--cache-dir", str(cache_dir),
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output

    from ditaeval.agents.judge.checkpoint import load_judge
    from ditaeval.agents.mjolnir.checkpoint import load_policy

    policy = load_policy(out / "policy.safetensors")
    judge = load_judge(out / "judge.safetensors", embedding_sha256=policy.metadata["embedding_sha256"])
    assert policy.box_rule == "largest" and judge.metadata["box_rule"] == "largest"
    training = policy.metadata["training"]
    assert training["agent"] == "dita" and training["config"]["focal_gamma"] == 0.5
    assert training["val_scenes"] == ["FloorPlan31"]  # validation never on test scenes
    assert judge.metadata["steps"] == policy.metadata["steps"]

    judge_log = read_jsonl(out / "logs" / "judge.jsonl")
    assert judge_log, "the smoke run should fill the judge's buffer at least once"
    for line in judge_log:
        assert line["samples"] == SMOKE.judge_buffer and 0 <= line["positives"] <= SMOKE.judge_buffer
        assert 0.0 <= line["accuracy"] <= 1.0 and line["loss"] >= 0.0
    assert (out / "logs" / "judge_loss.png").is_file()

    run_out = tmp_path / "run"
    evaluated = runner.invoke(app, ["run", "--agent", "dita", "--policy", str(out / "policy.safetensors"),
                                    "--judge", str(out / "judge.safetensors"), "--scenes", "FloorPlan31",
                                    "--per-scene", "2", "--cache-dir", str(cache_dir),
                                    "--out", str(run_out)])
    assert evaluated.exit_code == 0, evaluated.output
    assert len(read_jsonl(run_out / "episodes.jsonl")) == 2


@pytest.mark.slow
def test_dita_judge_with_box_geometry_trains_saves_and_evaluates(cache_dir, tmp_path):
    """judge_box_geometry: the trainer feeds the judge the 4 geometry columns, the checkpoint
    records it, and evaluation reads the judge the same way."""
    from ditaeval.agents.judge.checkpoint import load_judge
    from ditaeval.train.state import TrainOptions
    from ditaeval.train.trainer import train

    out = tmp_path / "dita-geometry"
    config = SMOKE.with_overrides(judge_box_geometry=True, judge_area_scale="log", judge_joint_fraction=1.0,
                                  total_episodes=24)  # a few judge updates: what they read is tested
    train(TrainOptions(agent="dita", config=config, out=out, seed=1, command="test", cache_dir=cache_dir,
                       train_scenes=["FloorPlan1"], val_scenes=["FloorPlan31"]))
    judge = load_judge(out / "judge.safetensors").model
    assert judge.config.box_geometry and judge.context_branch[0].in_features == 9
    assert read_jsonl(out / "logs" / "judge.jsonl"), "the judge should have learned from its samples"
    run_out = tmp_path / "run"
    evaluated = runner.invoke(app, ["run", "--agent", "dita", "--policy", str(out / "policy.safetensors"),
                                    "--judge", str(out / "judge.safetensors"), "--scenes", "FloorPlan31",
                                    "--per-scene", "2", "--cache-dir", str(cache_dir), "--out", str(run_out)])
    assert evaluated.exit_code == 0, evaluated.output
    assert len(read_jsonl(run_out / "episodes.jsonl")) == 2
