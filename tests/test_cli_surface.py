"""The command line as a user meets it: help text, ``train --set``, the recorded provenance of
every shipped checkpoint, scene lists."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import pytest
import typer
from cli_checks import one_line_error
from typer.testing import CliRunner

from ditaeval.agents import registry
from ditaeval.agents.checkpoints import read_checkpoint
from ditaeval.cli import app
from ditaeval.train import commands as train_commands
from ditaeval.train import distributed
from ditaeval.train.config import preset

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ("dita", "mjolnir-o", "tdvn", "scene-prior", "savn", "mjolnir-r", "mjolnir-o+horizon", "dita+horizon")
runner = CliRunner()


def _command_paths(group: typer.main.TyperGroup, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every command of the ``ditaeval`` tree, as its words after ``ditaeval``."""
    import click

    paths = []
    for name, command in group.commands.items():
        if isinstance(command, click.Group):
            paths += [(*prefix, name)] + _command_paths(command, (*prefix, name))
        else:
            paths.append((*prefix, name))
    return paths


COMMANDS = _command_paths(typer.main.get_command(app))


@pytest.mark.parametrize("words", [(), *COMMANDS], ids=lambda words: " ".join(words) or "ditaeval")
def test_help_fits_80_columns_with_plain_usage_and_flags_without_a_value(words):
    result = runner.invoke(app, [*words, "--help"], env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert all(len(line) <= 80 for line in lines), max(lines, key=len)
    usage = next(line for line in lines if line.startswith("Usage:"))
    assert "{" not in usage and "}" not in usage, usage
    assert "<bool>" not in result.output and "…" not in result.output
    # click cuts a long first sentence in a command list with "..."; each reads whole.
    listed = result.output.split("Commands:")[1].splitlines() if "Commands:" in result.output else []
    assert not [line for line in listed if line.endswith("...")], result.output


def _parsed_training(monkeypatch, words: list[str]):
    """The ``TrainOptions`` that ``ditaeval train WORDS`` would train with (nothing runs)."""
    seen = []
    monkeypatch.setattr(train_commands, "_train_with_progress", seen.append)
    monkeypatch.setattr(distributed, "run_processes", lambda n, function, options, device: seen.append(options))
    result = runner.invoke(app, words)
    assert result.exit_code == 0, result.output
    return seen[0]


@pytest.mark.parametrize("agent", SHIPPED)
def test_every_shipped_checkpoint_records_a_ditaeval_train_command_that_gives_its_configuration(
        monkeypatch, agent):
    training = json.loads((ROOT / "checkpoints" / agent / "training.json").read_text())["training"]
    words = shlex.split(training["command"])
    assert words[:2] == ["ditaeval", "train"], training["command"]
    assert not any(word.startswith("/") for word in words), training["command"]
    for weights in (ROOT / "checkpoints" / agent).glob("*.safetensors"):  # the files record no machine's path
        recorded_command = read_checkpoint(weights)[1]["training"]["command"]
        assert not any(word.startswith("/") for word in shlex.split(recorded_command)), (weights, recorded_command)
    options = _parsed_training(monkeypatch, words[1:])
    assert options.agent == registry.paper_agent(agent) and options.seed == training["seed"]
    recorded = dict(training["config"])
    made = options.config.to_json()
    # reduced-72k was named reduced when the baselines were trained (their command_note).
    assert recorded.pop("preset") in (made.pop("preset"), "reduced")
    assert {field: made[field] for field in recorded} == recorded
    # Settings added since then are at their defaults: the training they describe is the same.
    base = preset(options.config.preset).to_json()
    assert {field: made[field] for field in made if field not in recorded} == {
        field: base[field] for field in made if field not in recorded}


def test_set_changes_typed_settings_and_the_command_records_them(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    options = _parsed_training(monkeypatch, [
        "train", "--agent", "mjolnir-o", "--preset", "smoke", "--set", "ppo_epochs=3",
        "--set", "lr_schedule=linear", "--set", "amsgrad=false", "--set", "learning_rate=2e-4",
        "--set", "scenes_per_room=none", "--out", str(tmp_path / "runs" / "x")])
    config = options.config
    assert (config.ppo_epochs, config.lr_schedule, config.amsgrad, config.learning_rate,
            config.scenes_per_room) == (3, "linear", False, 2e-4, None)
    assert options.command == ("ditaeval train --agent mjolnir-o --preset smoke --set ppo_epochs=3 "
                               "--set lr_schedule=linear --set amsgrad=false --set learning_rate=0.0002 "
                               "--set scenes_per_room=none --seed 0 --out runs/x")
    # The recorded command, typed again, gives the same options.
    again = _parsed_training(monkeypatch, shlex.split(options.command)[1:])
    assert again.config == config and again.command == options.command


@pytest.mark.parametrize(("setting", "fragments"), [
    ("ppo_epoch=2", ("no such training setting", "did you mean ppo_epochs")),
    ("ppo_epochs=two", ("ppo_epochs takes a whole number",)),
    ("learning_rate=nan", ("learning_rate takes a finite number",)),
    ("amsgrad=maybe", ("amsgrad takes true or false",)),
    ("scenes_per_room=x", ("a whole number or none",)),
    ("total_episodes=10", ("use --episodes",)),
    ("ppo_epochs", ("FIELD=VALUE",)),
    ("algorithm=sgd", ("unknown algorithm 'sgd'",)),
])
def test_set_refuses_what_it_cannot_take_in_one_line(tmp_path, setting, fragments):
    out = tmp_path / "train"
    one_line_error(runner.invoke(app, ["train", "--preset", "smoke", "--set", setting, "--out", str(out)]),
                   *fragments)
    assert not out.exists()


def test_scene_lists_read_the_same_comma_separated_or_repeated(monkeypatch, tmp_path):
    commas = _parsed_training(monkeypatch, ["train", "--preset", "smoke", "--train-scenes", "FloorPlan1,FloorPlan2",
                                            "--out", str(tmp_path / "a")])
    repeated = _parsed_training(monkeypatch, ["train", "--preset", "smoke", "--train-scenes", "FloorPlan1",
                                              "--train-scenes", "FloorPlan2", "--out", str(tmp_path / "a")])
    assert commas.train_scenes == repeated.train_scenes == ["FloorPlan1", "FloorPlan2"]
    assert commas.command == repeated.command and "--train-scenes FloorPlan1,FloorPlan2" in commas.command
