"""The servo's checkpoint format: its calibrated stop thresholds and constants.

``fit_servo`` calibrates the thresholds on scenes and writes them; ``servo_agent`` makes
the agent from such a file.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ditaeval.agents.checkpoints import caller_sections, expect_classes, expect_kind, read_checkpoint, write_checkpoint
from ditaeval.agents.judge.stop_rules import BoxCalibration, calibrate_box_thresholds, detected_target_pairs
from ditaeval.agents.mjolnir.embeddings import class_list_hash
from ditaeval.agents.servo.agent import SERVO_BOX_RULE, ServoAgent, ServoConfig
from ditaeval.errors import DitaevalError
from ditaeval.world.classes import NUM_CLASSES
from ditaeval.world.scene import Scene


@dataclass
class ServoCheckpoint:
    """A loaded servo file: its stop calibration, its constants and its metadata."""

    calibration: BoxCalibration
    config: ServoConfig
    metadata: dict


def save_servo(path: str | Path, calibration: BoxCalibration, config: ServoConfig,
               metadata: dict | None = None) -> dict:
    """Write the servo's stop thresholds. Tensors: ``area_threshold`` float64 [N, H] (0 where
    the cell never stops) and ``stops`` uint8 [N, H]; the metadata keeps the readable
    calibration (per class and horizon: threshold, source, samples)."""
    never = np.isinf(calibration.thresholds)
    tensors = {"area_threshold": torch.from_numpy(np.where(never, 0.0, calibration.thresholds)),
               "stops": torch.from_numpy((~never).astype(np.uint8))}
    header = caller_sections(metadata)
    header.update(kind="servo", network="servo", config=asdict(config), box_rule=calibration.box_rule,
                  classes={"count": int(calibration.thresholds.shape[0]), "sha256": class_list_hash()},
                  calibration=calibration.to_json())
    return write_checkpoint(path, tensors, header)


def load_servo(path: str | Path, num_classes: int = NUM_CLASSES) -> ServoCheckpoint:
    tensors, metadata = read_checkpoint(path)
    expect_kind(path, metadata, "servo")
    expect_classes(path, metadata, num_classes)
    try:
        calibration = BoxCalibration.from_json(metadata["calibration"])
        config = ServoConfig(**metadata["config"])
        stops = tensors["stops"].numpy().astype(bool)
        thresholds = np.where(stops, tensors["area_threshold"].numpy(), np.inf)
    except (KeyError, TypeError, ValueError):
        raise DitaevalError(f"{path}: servo checkpoint without a readable calibration; make it again "
                            f"with `ditaeval checkpoints calibrate-servo`") from None
    if not np.array_equal(thresholds, calibration.thresholds):
        raise DitaevalError(f"{path}: corrupt servo checkpoint: its thresholds and its calibration differ")
    return ServoCheckpoint(calibration=calibration, config=config, metadata=metadata)


def servo_agent(num_slots: int, stop_file) -> ServoAgent:
    """The servo with the thresholds and constants of a servo checkpoint (a path)."""
    checkpoint = load_servo(stop_file)
    return ServoAgent(num_slots, checkpoint.calibration, checkpoint.config)


def fit_servo(scenes: list[Scene], out, config: ServoConfig = ServoConfig(),
              metadata: dict | None = None) -> dict:
    """Calibrate the stop thresholds on ``scenes`` (the train split's) and write them to
    ``out`` as a servo checkpoint; returns its metadata."""
    calibration = calibrate_box_thresholds(detected_target_pairs(scenes, SERVO_BOX_RULE), SERVO_BOX_RULE)
    return save_servo(out, calibration, config, metadata)
