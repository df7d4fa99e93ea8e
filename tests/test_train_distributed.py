"""Training on 2 processes (torch.distributed, gloo): the single process's weights, judge and logs."""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import pytest
from cli_checks import one_line_error
from safetensors.torch import load_file
from typer.testing import CliRunner

from ditaeval.cli import app
from ditaeval.errors import DitaevalError
from ditaeval.io import read_jsonl
from ditaeval.train.config import SMOKE
from ditaeval.train.distributed import joined, run_processes
from ditaeval.train.state import TrainOptions
from ditaeval.train.trainer import train

# PPO with 4 minibatches of 2 of the 8 columns: some minibatches lie on one process only,
# so the other adds zeros for them. DITA: the judge learns, from both processes' samples,
# all along (a buffer of 2 fills within the 2 updates).
CONFIG = SMOKE.with_overrides(algorithm="ppo", ppo_epochs=1, total_episodes=12, judge_joint_fraction=1.0,
                              judge_buffer=2)


def _options(tiny_data: Path, cache_dir: Path, out: Path, config=CONFIG) -> TrainOptions:
    return TrainOptions(agent="dita", config=config, out=out, seed=1, command="test", data_dir=tiny_data,
                        cache_dir=cache_dir, train_scenes=["FloorPlan227"], val_scenes=["FloorPlan231"])


@pytest.mark.slow
def test_two_processes_train_the_single_process_weights(tiny_data, cache_dir, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    train(_options(tiny_data, cache_dir, one))
    run_processes(2, train, _options(tiny_data, cache_dir, two), "cpu")

    lines_one, lines_two = read_jsonl(one / "logs" / "train.jsonl"), read_jsonl(two / "logs" / "train.jsonl")
    assert len(lines_one) == len(lines_two) >= 2  # updates
    for line_one, line_two in zip(lines_one, lines_two, strict=True):
        assert line_one.keys() == line_two.keys()
        for name, value in line_one.items():  # counts exactly, losses to float rounding
            assert line_two[name] == pytest.approx(value, rel=1e-5, abs=1e-6), name
    assert read_jsonl(two / "logs" / "judge.jsonl"), "the judge should have learned at least once"
    assert read_jsonl(one / "logs" / "judge.jsonl") == read_jsonl(two / "logs" / "judge.jsonl")
    for name in ("policy.safetensors", "judge.safetensors"):
        weights_one, weights_two = load_file(one / name), load_file(two / name)
        assert weights_one.keys() == weights_two.keys()
        for key, tensor in weights_one.items():
            assert (tensor - weights_two[key]).abs().max() <= 1e-5, (name, key)
    assert json.loads((two / "training.json").read_text())["processes"] == 2


def test_episodes_that_do_not_split_over_the_processes_are_one_error(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")  # as torchrun sets it; refused before joining a group
    monkeypatch.setenv("RANK", "1")
    with pytest.raises(DitaevalError, match=r"^7 training episodes do not split evenly over 2 processes: "
                                            r"use a process count that divides them \(1, 7\)$"):
        with joined("cpu", 7):
            pass


def test_nproc_refuses_a_folder_in_use_in_one_line(tmp_path):
    out = tmp_path / "used"
    out.mkdir()
    (out / "notes.txt").write_text("not a training")
    result = CliRunner().invoke(app, ["train", "--preset", "smoke", "--nproc", "2", "--out", str(out)])
    one_line_error(result, f"{out} already holds files")


# SAVN: every column adapts its own weights; PPO over 12-step rollouts (inner steps at 6 and
# 12 steps into an episode, so some windows straddle two rollouts).
SAVN_CONFIG = SMOKE.with_overrides(algorithm="ppo", ppo_epochs=1, rollout_steps=12, total_episodes=40,
                                   parent_shaping=False)


def _savn_options(cache_dir: Path, out: Path) -> TrainOptions:
    return TrainOptions(agent="savn", config=SAVN_CONFIG, out=out, seed=2, command="test", cache_dir=cache_dir,
                        train_scenes=["FloorPlan1"], val_scenes=["FloorPlan21"])


@pytest.mark.slow
def test_savn_trains_on_two_processes_as_on_one(cache_dir, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    train(_savn_options(cache_dir, one))
    run_processes(2, train, _savn_options(cache_dir, two), "cpu")
    lines_one, lines_two = read_jsonl(one / "logs" / "train.jsonl"), read_jsonl(two / "logs" / "train.jsonl")
    assert len(lines_one) == len(lines_two) >= 2
    for line_one, line_two in zip(lines_one, lines_two, strict=True):
        for name, value in line_one.items():
            assert line_two[name] == pytest.approx(value, rel=1e-5, abs=1e-6), name
    weights_one, weights_two = load_file(one / "policy.safetensors"), load_file(two / "policy.safetensors")
    for key, tensor in weights_one.items():
        assert (tensor - weights_two[key]).abs().max() <= 1e-5, key


@pytest.mark.slow
def test_savn_columns_split_into_blocks_and_join_back(cache_dir):
    import torch

    from ditaeval.train.rollout import collect_rollout
    from ditaeval.train.state import Counters, build_learner, build_setup

    options = _savn_options(cache_dir, Path("unused"))
    torch.manual_seed(0)
    setup = build_setup(options)
    learner = build_learner(options, setup)
    learner.episodes.start(learner.episodes.rows, learner.rng)
    collect_rollout(setup, learner, Counters(), SAVN_CONFIG, False)  # adaptations and windows to split
    forward = learner.forward
    assert forward.episodes.adaptations.any()
    blocks = [forward.block(0, 3), forward.block(3, 8)]
    assert [block.num_envs for block in blocks] == [3, 5]
    joined = forward.joined([block.state() for block in blocks])
    want, got = forward.state(), joined.state()
    assert len(want["window"]) == len(got["window"]) > 0
    for a, b in zip(want["episodes"].values(), got["episodes"].values(), strict=True):
        assert torch.equal(a, b)
    for a, b in zip([t for step in want["window"] for t in step], [t for step in got["window"] for t in step],
                    strict=True):
        assert torch.equal(a, b)
    assert all(torch.equal(a, b) for a, b in zip(want["window_memory"], got["window_memory"], strict=True))


@pytest.mark.slow
def test_savn_stopped_on_two_processes_resumes_on_one_as_if_never_stopped(cache_dir, tmp_path):
    """The resume state of a 2-process SAVN run joins both processes' adaptations: resumed on
    one process, the training ends where an uninterrupted one does."""
    config = SAVN_CONFIG.with_overrides(total_episodes=60, val_interval_episodes=20)
    whole, stopped = tmp_path / "whole", tmp_path / "stopped"

    def options(out: Path, resume: bool = False) -> TrainOptions:
        return dataclasses.replace(_savn_options(cache_dir, out), config=config, resume=resume)

    train(options(whole))
    seen = []

    def stop_after_the_first_validation(event: dict) -> None:
        # Every process gets the update lines (rank 0 also the validations'); the first
        # validation ran after the update that reached 20 episodes, so the next line comes
        # after it.
        if "validation" in event:
            return
        seen.append(event["episodes"] >= 20)
        if sum(seen) == 2:
            raise DitaevalError("stopped by the test")

    with pytest.raises(DitaevalError, match="stopped by the test"):
        run_processes(2, functools.partial(train, progress=stop_after_the_first_validation), options(stopped),
                      "cpu")
    assert (stopped / "resume.pt").is_file()
    train(options(stopped, resume=True))
    weights_whole, weights_stopped = load_file(whole / "policy.safetensors"), load_file(stopped / "policy.safetensors")
    for key, tensor in weights_whole.items():
        assert (tensor - weights_stopped[key]).abs().max() <= 1e-5, key
    assert len(read_jsonl(whole / "logs" / "train.jsonl")) == len(read_jsonl(stopped / "logs" / "train.jsonl"))
