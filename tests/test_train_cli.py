"""``ditaeval train`` end to end: smoke training, checkpoints that load, determinism, resume."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from cli_checks import training_files
from typer.testing import CliRunner

from ditaeval.cli import app
from ditaeval.errors import DitaevalError
from ditaeval.io import read_jsonl
from ditaeval.train.config import SMOKE
from ditaeval.train.resume import load_resume
from ditaeval.train.state import TrainOptions
from ditaeval.train.trainer import train

runner = CliRunner()
SCENE = "FloorPlan227"


def _real_args(reference_data: Path, cache_dir: Path) -> list[str]:
    """The one real scene serves as both training and validation scene."""
    return ["--agent", "mjolnir-o", "--preset", "smoke", "--data-dir", str(reference_data),
            "--cache-dir", str(cache_dir), "--train-scenes", SCENE, "--val-scenes", SCENE]


# The original A2C update, and PPO's epochs with every weight trained in bfloat16 GEMMs (2
# epochs, as the reduced preset). Every PPO minibatch trains the whole GCN, the suite's largest
# cost: its runs are half the smoke preset, validated often (a resume after the first goes on
# for more than one update).
CONFIGS = {"a2c": SMOKE, "ppo": SMOKE.with_overrides(algorithm="ppo", train_gcn=True, gcn_precision="auto",
                                                    ppo_epochs=2, total_episodes=32, val_interval_episodes=8)}


def _options(reference_data: Path, cache_dir: Path, out: Path, resume: bool = False, config=SMOKE):
    return TrainOptions(agent="mjolnir-o", config=config, out=out, seed=3, resume=resume,
                        command="test", data_dir=reference_data, cache_dir=cache_dir,
                        train_scenes=[SCENE], val_scenes=[SCENE])


def _stop_after_first_validation(event: dict) -> None:
    """A training's progress callback that interrupts it as a Ctrl-C would, once its first
    validation (and resume state) is saved."""
    if "validation" in event:
        raise KeyboardInterrupt


# One uninterrupted training per algorithm, shared by the tests that compare a rerun or a
# resumed run against it (read only); the group keeps its tests on one xdist worker.
@pytest.fixture(scope="module", params=[pytest.param(name, marks=pytest.mark.xdist_group(f"straight-{name}"))
                                        for name in CONFIGS])
def straight(request, reference_data, cache_dir, tmp_path_factory) -> tuple[str, Path]:
    out = tmp_path_factory.mktemp(f"straight-{request.param}") / "run"
    train(_options(reference_data, cache_dir, out, config=CONFIGS[request.param]))
    return request.param, out


@pytest.fixture(scope="module")
def cli_run(reference_data, cache_dir, tmp_path_factory) -> tuple[Path, str]:
    """A smoke training by the command line (read only): its folder and its output."""
    out = tmp_path_factory.mktemp("cli") / "mjolnir"
    result = runner.invoke(app, ["train", *_real_args(reference_data, cache_dir), "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out, result.output


@pytest.mark.slow
@pytest.mark.xdist_group("cli-run")
def test_smoke_training_writes_a_checkpoint_that_the_agents_and_run_load(
        cli_run, reference_data, cache_dir, tmp_path):
    out, output = cli_run
    assert "best val SR" in output

    from ditaeval.agents.mjolnir.checkpoint import load_policy
    from ditaeval.agents.registry import build_agent

    checkpoint = load_policy(out / "policy.safetensors")
    assert checkpoint.box_rule == "mean"  # mjolnir-o's default
    training = checkpoint.metadata["training"]
    assert training["command"].startswith("ditaeval train --agent mjolnir-o --preset smoke")
    assert training["seed"] == 0 and training["preset"] == "smoke"
    # The kept checkpoint is the best validation's: its step counts are that moment's.
    assert checkpoint.metadata["steps"]["episodes"] == checkpoint.metadata["validation"]["episodes"]
    assert 0.0 <= checkpoint.metadata["validation"]["sr"] <= 1.0
    assert checkpoint.metadata["relation_prior"]["source"]["scenes"] == [SCENE]
    assert build_agent("mjolnir-o", 4, policy=checkpoint).name == "mjolnir-o"

    summary = json.loads((out / "training.json").read_text())
    assert summary["wall_seconds"] > 0
    # The summary line says how many episodes ran and why when they pass the target.
    episodes = summary["steps"]["episodes"]
    assert f"trained mjolnir-o (smoke): {episodes} episodes" in output
    assert (f"({episodes - SMOKE.total_episodes} past the {SMOKE.total_episodes} asked"
            in output) == (episodes > SMOKE.total_episodes)
    train_log = read_jsonl(out / "logs" / "train.jsonl")
    assert [r["update"] for r in train_log] == list(range(1, len(train_log) + 1))
    assert (out / "logs" / "val_sr.png").is_file() and (out / "logs" / "train.csv").is_file()

    run_out = tmp_path / "run"
    evaluated = runner.invoke(app, ["run", "--agent", "mjolnir-o", "--policy",
                                    str(out / "policy.safetensors"), "--data-dir",
                                    str(reference_data), "--cache-dir", str(cache_dir),
                                    "--scenes", SCENE, "--per-scene", "2", "--out", str(run_out)])
    assert evaluated.exit_code == 0, evaluated.output
    assert len(read_jsonl(run_out / "episodes.jsonl")) == 2


@pytest.mark.slow
def test_ppo_logs_approx_kl_clip_fraction_and_explained_variance(reference_data, cache_dir, tmp_path):
    out = tmp_path / "ppo"
    result = runner.invoke(app, ["train", *_real_args(reference_data, cache_dir), "--set", "algorithm=ppo",
                                 "--set", "ppo_epochs=2", "--episodes", "32",
                                 "--set", "val_interval_episodes=16", "--out", str(out)])
    assert result.exit_code == 0, result.output
    lines = read_jsonl(out / "logs" / "train.jsonl")
    for line in lines:
        assert line["approx_kl"] >= -1e-7 and 0.0 <= line["clip_fraction"] <= 1.0
        assert line["explained_variance"] is None or line["explained_variance"] <= 1.0
    assert any(line["approx_kl"] > 0 for line in lines[1:])  # the policy moved away from its rollout's
    last = lines[-1]
    assert (f"last update ({last['update']}): approx-KL {last['approx_kl']:.4f}, clip fraction "
            f"{last['clip_fraction']:.3f}") in result.output


def test_explained_variance_is_one_minus_the_unexplained_share():
    from ditaeval.train.losses import explained_variance, variance_sums

    def ev(predicted, targets):
        return explained_variance(variance_sums(predicted, targets))

    targets = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert ev(targets, targets) == 1.0
    assert ev(torch.full((4,), 2.5), targets) == pytest.approx(0.0)
    assert ev(targets + torch.tensor([1.0, -1.0, 1.0, -1.0]), targets) == pytest.approx(1.0 - (4 / 3) / (5 / 3))
    assert ev(targets, torch.ones(4)) is None
    # Two processes' sums add up to the figure of all the columns.
    predicted = torch.tensor([0.5, 2.5, 2.0, 4.5])
    halves = variance_sums(predicted[:2], targets[:2]) + variance_sums(predicted[2:], targets[2:])
    assert explained_variance(halves) == pytest.approx(ev(predicted, targets), rel=1e-12)


@pytest.mark.slow
def test_same_seed_gives_identical_checkpoint_bytes(straight, reference_data, cache_dir, tmp_path):
    algorithm, first = straight
    out = tmp_path / "run"
    train(_options(reference_data, cache_dir, out, config=CONFIGS[algorithm]))
    assert training_files(out) == training_files(first)


@pytest.mark.slow
def test_resume_continues_an_interrupted_training_exactly(straight, reference_data, cache_dir, tmp_path):
    algorithm, straight = straight
    config = CONFIGS[algorithm]
    interrupted = tmp_path / "interrupted"
    with pytest.raises(KeyboardInterrupt):
        train(_options(reference_data, cache_dir, interrupted, config=config), _stop_after_first_validation)
    partial = read_jsonl(interrupted / "logs" / "val.jsonl")
    assert len(partial) == 1 and (interrupted / "resume.pt").is_file()
    assert len(read_jsonl(straight / "logs" / "train.jsonl")) >= partial[0]["update"] + 2  # 2+ updates to resume
    # A damaged training state is refused with one line (torch.load alone would load it).
    state = interrupted / "resume.pt"
    damaged = tmp_path / "damaged"
    damaged.mkdir()
    raw = bytearray(state.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    (damaged / "resume.pt").write_bytes(bytes(raw))
    with pytest.raises(DitaevalError, match="damaged"):
        load_resume(damaged / "resume.pt")
    # Work done after the checkpoint is dropped on resume: append a line a kill would leave.
    with open(interrupted / "logs" / "train.jsonl", "a") as handle:
        handle.write('{"update": 999')
    result = train(_options(reference_data, cache_dir, interrupted, resume=True, config=config))
    assert result.episodes >= config.total_episodes
    assert training_files(interrupted) == training_files(straight)
    assert not (interrupted / "resume.pt").exists()  # a finished training has nothing to resume


def test_train_refuses_bad_input_with_one_line(reference_data, cache_dir, tmp_path):
    base = _real_args(reference_data, cache_dir)
    missing = runner.invoke(app, ["train", *base, "--out", str(tmp_path / "none"), "--resume"])
    assert missing.exit_code == 2 and "no training state" in missing.output
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "other.txt").write_text("x")
    refused = runner.invoke(app, ["train", *base, "--out", str(busy)])
    assert refused.exit_code == 2 and "already holds files" in refused.output
    for flag, value in (("--agent", "oracle"), ("--preset", "huge"), ("--box", "median"),
                        ("--device", "tpu")):
        args = [a if a != "mjolnir-o" or flag != "--agent" else value for a in base]
        if flag != "--agent":
            args = [*base, flag, value]
        bad = runner.invoke(app, ["train", *args, "--out", str(tmp_path / flag.strip("-"))])
        assert bad.exit_code == 2, (flag, bad.output)
        assert "Traceback" not in bad.output


@pytest.mark.parametrize("option", ["--train-scenes", "--val-scenes"])
def test_train_refuses_a_scene_list_naming_no_scene(reference_data, cache_dir, tmp_path, option):
    args = _real_args(reference_data, cache_dir)
    args[args.index(option) + 1] = ",,"
    out = tmp_path / "train"
    result = runner.invoke(app, ["train", *args, "--out", str(out)])
    assert result.exit_code == 2, result.output
    assert result.stderr.strip().startswith(f"error: {option} ',,' names no scene"), result.stderr
    assert not out.exists()


@pytest.mark.slow
def test_resume_in_another_world_is_refused_in_one_line(tiny_data, cache_dir, tmp_path):
    out = tmp_path / "train"
    args = ["train", "--agent", "mjolnir-o", "--preset", "smoke", "--data-dir", str(tiny_data),
            "--cache-dir", str(cache_dir), "--train-scenes", SCENE, "--val-scenes", SCENE, "--out", str(out)]
    with pytest.raises(KeyboardInterrupt):
        train(TrainOptions(agent="mjolnir-o", config=SMOKE, out=out, command="test", data_dir=tiny_data,
                           cache_dir=cache_dir, train_scenes=[SCENE], val_scenes=[SCENE]),
              _stop_after_first_validation)
    state = (out / "resume.pt").read_bytes()
    for changed, fragment in ((["--val-scenes", "FloorPlan231"], "--val-scenes FloorPlan227, not FloorPlan231"),
                              (["--train-scenes", "FloorPlan231"], "--train-scenes FloorPlan227, not FloorPlan231"),
                              (["--data-dir", str(tmp_path)], "--data-dir")):
        flag = changed[0]
        moved = [*args[:args.index(flag)], *changed, *args[args.index(flag) + 2:]] if flag in args else args
        if flag == "--data-dir":  # another data folder with the same scene
            shutil.copytree(tiny_data / SCENE, tmp_path / SCENE)
        result = runner.invoke(app, [*moved, "--resume"])
        assert result.exit_code == 2, (flag, result.output)
        assert fragment in result.stderr and "resume with the same one" in result.stderr, result.stderr
        assert (out / "resume.pt").read_bytes() == state  # nothing was touched
    resumed = runner.invoke(app, [*args, "--resume"])
    assert resumed.exit_code == 0, resumed.output


@pytest.mark.slow
@pytest.mark.xdist_group("cli-run")
def test_init_from_starts_from_a_checkpoint_and_resumes_exactly(cli_run, reference_data, cache_dir, tmp_path):
    from ditaeval.agents.checkpoints import tensors_sha256
    from ditaeval.agents.mjolnir.checkpoint import load_policy

    first, _ = cli_run
    start = load_policy(first / "policy.safetensors")
    # At learning rate 0 the continuation keeps the weights it started from, bit for bit (a
    # short one: its length changes nothing).
    still = SMOKE.with_overrides(learning_rate=0.0, total_episodes=8, val_interval_episodes=8)
    frozen = tmp_path / "frozen"
    options = _options(reference_data, cache_dir, frozen, config=still)
    options.init_from = first
    train(options)
    kept = load_policy(frozen / "policy.safetensors")
    assert tensors_sha256(kept.model.state_dict()) == tensors_sha256(start.model.state_dict())
    record = kept.metadata["training"]["init_from"]
    assert record == {"path": first.as_posix(), "episodes": start.metadata["steps"]["episodes"],
                      "policy_sha256": tensors_sha256(start.model.state_dict())}
    # Seeded init instead: other weights.
    seeded = tmp_path / "seeded"
    train(_options(reference_data, cache_dir, seeded, config=still))
    assert tensors_sha256(load_policy(seeded / "policy.safetensors").model.state_dict()) != record["policy_sha256"]

    straight, interrupted = tmp_path / "straight", tmp_path / "interrupted"
    options = _options(reference_data, cache_dir, straight)
    options.init_from = first
    train(options)
    options = _options(reference_data, cache_dir, interrupted)
    options.init_from = first
    with pytest.raises(KeyboardInterrupt):
        train(options, _stop_after_first_validation)
    resumed = _options(reference_data, cache_dir, interrupted, resume=True)
    with pytest.raises(DitaevalError, match="--init-from"):  # resumed without its start
        train(resumed)
    resumed.init_from = first
    train(resumed)
    assert training_files(interrupted) == training_files(straight)
    assert load_policy(interrupted / "policy.safetensors").metadata["training"]["init_from"] == record


@pytest.mark.slow
@pytest.mark.xdist_group("cli-run")
def test_init_from_refuses_what_it_cannot_start_from(cli_run, reference_data, cache_dir, tmp_path):
    first, _ = cli_run
    cases = [("no policy.safetensors there", "mjolnir-o", ["--init-from", str(tmp_path / "nowhere")]),
             ("reads mean boxes, this run largest", "mjolnir-o", ["--init-from", str(first), "--box", "largest"]),
             ("no judge.safetensors there", "dita", ["--init-from", str(first), "--box", "mean"])]
    for message, agent, extra in cases:
        args = _real_args(reference_data, cache_dir)
        args[args.index("--agent") + 1] = agent
        if agent == "dita":  # the judge needs frame features: the built-in world has them
            args = [a for a in args if a != str(reference_data) and a != "--data-dir"]
            args = [("FloorPlan1" if a == SCENE else a) for a in args]
        out = tmp_path / message.split()[1]
        result = runner.invoke(app, ["train", *args, *extra, "--out", str(out)])
        assert result.exit_code == 2, result.output
        assert message in result.stderr and "Traceback" not in result.output
        assert len(result.stderr.strip().splitlines()) == 1
