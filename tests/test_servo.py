"""The hand-coded ``servo`` agent: its logic, its checkpoint and its commands.

World: the real FloorPlan227 (test split) and the same scene named FloorPlan201 (a train
living room), so ``checkpoints calibrate-servo`` has a train split to read.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from ditaeval.agents.checkpoints import read_checkpoint
from ditaeval.agents.judge.stop_rules import horizon_index
from ditaeval.agents.mjolnir.checkpoint import load_policy
from ditaeval.agents.mjolnir.encoding import scene_box_features
from ditaeval.agents.servo.agent import ServoAgent, ServoConfig, _box_heading, _turns_toward
from ditaeval.agents.servo.checkpoint import fit_servo, load_servo, save_servo
from ditaeval.cli import app
from ditaeval.errors import DitaevalError
from ditaeval.evaluate.rollout import evaluate_episodes, evaluate_episodes_reference
from ditaeval.world.classes import CLASS_INDEX
from ditaeval.world.episodes import sample_episodes
from ditaeval.world.scene import DONE
from ditaeval.world.source import World

FILES = ("graph.json", "grid.json", "objects_bb.json", "visible_object_map.json")


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def servo_data(tmp_path_factory, reference_data):
    root = tmp_path_factory.mktemp("servo-data")
    for name in ("FloorPlan227", "FloorPlan201"):
        (root / name).mkdir()
        for file in FILES:
            (root / name / file).symlink_to(reference_data / "FloorPlan227" / file)
    return root


@pytest.fixture(scope="module")
def servo_file(servo_data, tmp_path_factory):
    path = tmp_path_factory.mktemp("servo") / "stop.safetensors"
    result = invoke("checkpoints", "calibrate-servo", "--data-dir", servo_data, "--out", path)
    assert result.exit_code == 0, result.output
    return path


@pytest.fixture(scope="module")
def world(servo_data):
    return World.open(servo_data)


def test_geometry_helpers():
    assert _turns_toward(0, 90) == 2 and _turns_toward(0, 270) == -2 and _turns_toward(315, 45) == 2
    assert _turns_toward(90, 90) == 0 and abs(_turns_toward(0, 180)) == 4
    assert _box_heading(0, 0.5) == 0
    assert _box_heading(0, 1.0) == 45  # the frame's edge: 45 degrees off (90-degree frame)
    assert _box_heading(0, 0.0) == 315 and _box_heading(90, 0.6) == 90


@pytest.mark.slow
def test_calibrate_command_writes_a_servo_checkpoint(servo_file, world):
    checkpoint = load_servo(servo_file)
    assert checkpoint.metadata["training"]["train_scenes"] == ["FloorPlan201"]
    assert checkpoint.metadata["kind"] == "servo" and checkpoint.config == ServoConfig()
    # The same calibration as fitting the train scene directly.
    direct = fit_servo([world.load("FloorPlan201")], servo_file.parent / "direct.safetensors")
    assert direct["calibration"] == checkpoint.metadata["calibration"]
    stops = np.isfinite(checkpoint.calibration.thresholds)
    assert stops.any() and (~stops).any()  # classes never seen in the train scene never stop


@pytest.mark.slow
def test_servo_checkpoint_round_trip_and_refusals(servo_file, tmp_path):
    checkpoint = load_servo(servo_file)
    again = tmp_path / "again.safetensors"
    save_servo(again, checkpoint.calibration, replace(checkpoint.config, scan_every=3))
    loaded = load_servo(again)
    assert np.array_equal(loaded.calibration.thresholds, checkpoint.calibration.thresholds)
    assert loaded.config.scan_every == 3
    with pytest.raises(DitaevalError, match="is a servo checkpoint, expected a policy"):
        load_policy(servo_file)
    # Thresholds that disagree with the recorded calibration (a hand-edited file whose
    # checksums were recomputed).
    from ditaeval.agents import checkpoints as module

    tensors, metadata = read_checkpoint(servo_file)
    tensors["area_threshold"] = tensors["area_threshold"] + 0.01
    forged = tmp_path / "forged.safetensors"
    module.write_checkpoint(forged, tensors, metadata)
    with pytest.raises(DitaevalError, match="thresholds and its calibration differ"):
        load_servo(forged)


def _records(world, agent, batch):
    specs = sample_episodes(world, ["FloorPlan227"], 30, seed=3)
    return specs, evaluate_episodes(world, specs, agent, batch)


@pytest.mark.slow
def test_done_only_at_the_calibrated_box_size(servo_file, world):
    checkpoint = load_servo(servo_file)
    specs, records = _records(world, ServoAgent(16, checkpoint.calibration, checkpoint.config), 16)
    scene = world.load("FloorPlan227")
    boxes = scene_box_features(scene, "largest")
    dones = 0
    for record in records:
        target = CLASS_INDEX[record["target"]]
        for step in record["steps"]:
            if step["action"] != DONE:
                continue
            dones += 1
            state = scene.state_id(step["state"])
            area = boxes.features(np.array([state]), np.array([target]))[0, 3]
            limit = checkpoint.calibration.thresholds[target, horizon_index(
                scene.state_horizon[[state]])[0]]
            assert step["detected"] and area >= limit
    assert dones > 0 and any(r["success"] for r in records)


@pytest.mark.slow
def test_batched_equals_batch_one_and_ignores_what_it_must_not_see(servo_file, world):
    checkpoint = load_servo(servo_file)

    def agent(slots):
        return ServoAgent(slots, checkpoint.calibration, checkpoint.config)

    specs, batched = _records(world, agent(7), 7)
    reference = evaluate_episodes_reference(world, specs, agent(1))
    assert [r["steps"] for r in batched] == [r["steps"] for r in reference]
    # Visibility and object positions are the simulator's, not a detector's: hiding them
    # changes no action.
    scene = world.load("FloorPlan227")
    hidden = World.open(world.root)
    blind = hidden.load("FloorPlan227")
    blind.visible = np.zeros_like(scene.visible)
    blind.instance_xyz = np.zeros_like(scene.instance_xyz)
    blind.__dict__.pop("visible_class", None)  # a cached_property
    blind_records = evaluate_episodes(hidden, specs, agent(7), 7)
    assert [[s["action"] for s in r["steps"]] for r in blind_records] == \
        [[s["action"] for s in r["steps"]] for r in batched]


@pytest.mark.slow
def test_run_agent_servo_through_the_cli(servo_data, servo_file, tmp_path):
    out = tmp_path / "run"
    result = invoke("run", "--split", "test", "--agent", "servo", "--judge", servo_file,
                    "--data-dir", servo_data, "--per-scene", 20, "--out", out)
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert "servo" in json.dumps(summary)
    assert invoke("run", "--split", "test", "--agent", "servo", "--policy", servo_file,
                  "--data-dir", servo_data, "--out", tmp_path / "bad").exit_code == 2
    wrong = invoke("run", "--split", "test", "--agent", "servo", "--judge", tmp_path / "none.safetensors",
                   "--data-dir", servo_data, "--out", tmp_path / "bad2")
    assert wrong.exit_code == 2 and "Traceback" not in wrong.output


def test_a_policy_file_is_not_a_servo_file(tiny_checkpoints):
    with pytest.raises(DitaevalError, match="expected a servo checkpoint"):
        load_servo(tiny_checkpoints["policy-largest"])


def test_servo_tensors_are_finite(servo_file):
    tensors, _ = read_checkpoint(servo_file)
    assert all(bool(torch.isfinite(t.double()).all()) for t in tensors.values())
