"""Does the judge's training data limit it? Judges retrained on a frozen DITA policy's states.

``python scripts/judge_data_probe.py CHECKPOINT_DIR OUT [--per-scene 25] [--epochs 20]
[--learning-rate 1e-4] [--box-geometry]``

The frozen policy (CHECKPOINT_DIR/policy.safetensors) runs training-style episodes (30
actions, P_con sampled, no judge) in the train and val scenes. Two judge data sets come
from the same episodes, labelled as the trainer labels them (``stop`` where a Done
succeeds: the target visible):

- ``done``: the paper's effective states, where the policy chose Done with the target
  detected (what ``ditaeval train`` feeds the judge);
- ``detected``: every step with the target detected (where eq. 2 consults the judge at
  evaluation).

One judge is trained on each (``ablate_gamma.train_judge``: focal gamma 0.7, buffers of 64,
Adam at ``--learning-rate``, log box area; the larger set gets proportionally fewer whole
epochs, rounded), and, as a reference of what the judge's inputs carry, a logistic
regression on the box columns of the same inputs (log area, centre x / y, with
``--box-geometry`` also log width, log height, bottom edge, horizon) plus the target class;
both are scored on the val scenes' states of both kinds (precision and recall of ``stop``
at P(stop) >= 0.5, ROC AUC, ECE) and saved as OUT/judge-{done,detected}.safetensors, to be
evaluated with ``ditaeval run --split test --agent dita --judge ...``. ``--box-geometry``:
the judges also read the box's width, height, bottom edge and the horizon
(``JudgeConfig.box_geometry``).
Writes OUT/summary.json.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from judge_probe import fit_logistic  # noqa: E402  (scripts/: the same reference fit)

from ditaeval.agents.judge.checkpoint import save_judge
from ditaeval.agents.judge.network import ONE_PIXEL_AREA, ONE_PIXEL_SIDE  # noqa: E402
from ditaeval.agents.judge.training import GO_ON, STOP  # noqa: E402
from ditaeval.agents.mjolnir.checkpoint import load_policy  # noqa: E402
from ditaeval.agents.mjolnir.encoding import ObservationEncoder  # noqa: E402
from ditaeval.evaluate.ablate_gamma import (  # noqa: E402
    JudgeTraining,
    frozen_policy_episodes,
    judge_quality,
    train_judge,
)
from ditaeval.evaluate.stats import auc_score  # noqa: E402
from ditaeval.world.classes import CLASS_INDEX  # noqa: E402
from ditaeval.world.source import World  # noqa: E402

SEEDS = {"train": 777, "val": 778}  # episode seeds of the collections (not the val split's 12345)
METRICS = ("samples", "positives", "precision", "recall", "auc", "ece")


def collect(world: World, policy, encoder: ObservationEncoder, split: str, per_scene: int,
            box_geometry: bool) -> dict:
    """{"done": (inputs, labels), "detected": (inputs, labels)} of the policy's episodes in ``split``."""
    records = frozen_policy_episodes(world, world.scene_names(split), policy, per_scene, SEEDS[split],
                                     max_steps=30, batch_size=128)
    sets: dict[str, tuple[list, list, list]] = {"done": ([], [], []), "detected": ([], [], [])}
    for record in records:
        scene = world.load(record["scene"])
        target = CLASS_INDEX[record["target"]]
        last = len(record["steps"]) - 1
        for index, step in enumerate(record["steps"]):
            if not step["detected"]:
                continue
            row = encoder.judge_input(scene, [scene.state_id(step["state"])], [target], box_geometry)
            label = STOP if step["visible"] else GO_ON
            names = ["detected"] + (["done"] if index == last and record["ended_by"] == "done" else [])
            for name in names:
                sets[name][0].append(row)
                sets[name][1].append(label)
                sets[name][2].append(target)
    return {name: (np.concatenate(rows), np.asarray(labels, dtype=np.int64), np.asarray(classes))
            for name, (rows, labels, classes) in sets.items()}


def box_columns(inputs: np.ndarray, classes: np.ndarray, box_geometry: bool, known: np.ndarray) -> np.ndarray:
    """float64 [n, k]: the logistic reference's features, read from judge inputs [n, C + ...]:
    log area, centre x / y (+ log width, log height, bottom edge, horizon), class one-hot
    over ``known``."""
    columns = [np.log(np.maximum(inputs[:, 3], ONE_PIXEL_AREA)), inputs[:, 1], inputs[:, 2]]
    if box_geometry:
        columns += [np.log(np.maximum(inputs[:, 5], ONE_PIXEL_SIDE)), np.log(np.maximum(inputs[:, 6], ONE_PIXEL_SIDE)),
                    inputs[:, 7], inputs[:, 8]]
    return np.column_stack([*columns, classes[:, None] == known[None, :]]).astype(np.float64)


def logistic_reference(data: dict, name: str, box_geometry: bool) -> dict:
    """Held-out AUC of the logistic regression fitted on the train set ``name``."""
    inputs, labels, classes = data["train"][name]
    known = np.unique(classes)
    predict = fit_logistic(box_columns(inputs, classes, box_geometry, known), labels == STOP)
    return {kind: auc_score(predict(box_columns(data["val"][kind][0], data["val"][kind][2], box_geometry, known)),
                            data["val"][kind][1] == STOP)
            for kind in ("done", "detected")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--per-scene", type=int, default=25)
    parser.add_argument("--epochs", type=int, default=20, help="epochs over the done set")
    parser.add_argument("--learning-rate", type=float, default=1e-4, help="the judges' Adam learning rate")
    parser.add_argument("--box-geometry", action="store_true", help="judges read the box shape and horizon")
    args = parser.parse_args()
    torch.set_num_threads(1)
    world = World.open(None)  # the built-in world, in the default cache (DITAEVAL_CACHE)
    policy = load_policy(args.checkpoint / "policy.safetensors")
    encoder = ObservationEncoder(policy.embeddings, policy.box_rule)
    data = {split: collect(world, policy, encoder, split, args.per_scene, args.box_geometry) for split in SEEDS}
    frame_dim = world.load(world.scene_names("train")[0]).frame_features.dim
    done_samples = len(data["train"]["done"][1])
    args.out.mkdir(parents=True, exist_ok=True)
    summary = {"policy": str(args.checkpoint / "policy.safetensors"), "per_scene": args.per_scene,
               "learning_rate": args.learning_rate, "box_geometry": args.box_geometry}
    for name in ("done", "detected"):
        inputs, labels, _ = data["train"][name]
        epochs = max(1, round(args.epochs * done_samples / len(labels)))
        start = time.process_time()
        judge, losses = train_judge(inputs, labels, policy.embeddings.shape[1], frame_dim, 0.7,
                                    JudgeTraining(epochs=epochs, learning_rate=args.learning_rate, area_scale="log",
                                                  box_geometry=args.box_geometry))
        val = {kind: {key: judge_quality(judge, *data["val"][kind][:2])[key] for key in METRICS}
               for kind in ("done", "detected")}
        summary[name] = {"train_samples": int(len(labels)), "train_positives": int((labels == STOP).sum()),
                         "epochs": epochs, "updates": len(losses),
                         "cpu_seconds": round(time.process_time() - start, 1), "val": val,
                         "logistic_val_auc": logistic_reference(data, name, args.box_geometry)}
        save_judge(args.out / f"judge-{name}.safetensors", judge, policy.embeddings, policy.box_rule,
                   metadata={"judge_data_probe": summary[name]})
        print(name, json.dumps(summary[name]), flush=True)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")


if __name__ == "__main__":
    main()
