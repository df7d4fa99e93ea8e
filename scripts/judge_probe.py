"""Does the judge's input carry the distance information that decides whether Done succeeds?

The judge sees, for an *effective state* (the frozen policy chose Done with the target
detected), the target's box row (detected, centre x / y, area, cosine), the target's class
embedding, the state's frame feature and the number of target instances detected. Whether
Done succeeds is whether the target is visible: within 1.5 m. This script collects effective
states exactly as the gamma ablation does (``ablate_gamma.collect_effective_states``: the
shipped DITA policy alone, sampling P_con, training episodes of 30 steps; episode seed 0
for the train scenes, 1 for the val scenes) and measures, on the held-out val states, how
well P(stop) separates visible from not-visible targets for:

  (a) the judge architecture trained on the full judge input (``ablate_gamma.train_judge``:
      focal gamma 0.7, 20 epochs, buffers of 64, Adam 1e-4, seed 0);
  (b) the same with the frame features zeroed (box row + class embedding + count);
  (c) a logistic regression on box-only features: log area, width, height, bottom edge,
      centre x / y (of the largest target box, the judge's box rule), horizon one-hot,
      target-class one-hot;
  (d) the judge architecture on the frame features alone (box row, embedding and count
      zeroed);
  (e) the shipped judge (``checkpoints/dita/judge.safetensors``), as it is.

Diagnostic and reference rows: (a-log) / (b-log), as (a) / (b) with the box row's area
column fed as a standardised log area (is the box information there but hard for the
judge to use?); (c0) a logistic regression on the box as the judge's box row holds it
(log area, centre x / y, class one-hot: no width, height, bottom edge or horizon); the box
area alone as a score (no fitting). The judge-architecture models are trained with seeds
0, 1 and 2 (seed 0 gives the row, the other two the AUC range). Metrics
(``ditaeval.evaluate.stats``): ROC AUC of P(stop), accuracy / precision / recall of "stop"
at P(stop) >= 0.5, ECE over 10 bins; plus held-out AUC differences of chosen pairs with a
95% interval over val scenes resampled with replacement.

By default: all 80 train scenes x 100 episodes for fitting, all 20 val scenes x 200
episodes held out (the collection takes about a minute, the fits about five).
Writes reports/training/judge_probe.md and judge_probe.json. Run, one thread (about six minutes):

    OMP_NUM_THREADS=1 DITAEVAL_CACHE=/tmp/cache_base python scripts/judge_probe.py
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import minimize

from ditaeval.agents.judge.checkpoint import load_judge
from ditaeval.agents.judge.training import STOP
from ditaeval.agents.mjolnir.checkpoint import load_policy
from ditaeval.agents.registry import resolve_checkpoints
from ditaeval.evaluate.ablate_gamma import JudgeTraining, collect_effective_states, train_judge
from ditaeval.evaluate.paired_tables import json_number
from ditaeval.evaluate.stats import auc_score, expected_calibration_error, precision_recall
from ditaeval.io import atomic_write_json, atomic_write_text
from ditaeval.world.classes import CLASS_INDEX
from ditaeval.world.scene import FRAME_SIZE, HORIZONS
from ditaeval.world.source import World

FOCAL_GAMMA = 0.7  # the reduced preset's (and the shipped judge's) focal gamma
RETRAIN_SEEDS = (0, 1, 2)  # seed 0 gives the table's row; 1 and 2 the AUC range
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0
L2_PENALTY = 1e-3  # of the logistic regressions, on standardised features
REPORT = Path("reports/training/judge_probe")
# Held-out AUC differences with a scene-bootstrap interval: (first, second) = first - second.
CONTRASTS = (("a", "b"), ("a", "d"), ("b", "c0"), ("a", "c"), ("e", "c"), ("e", "a"),
             ("b-log", "b"), ("a-log", "b-log"), ("b-log", "c0"), ("c", "c0"))


# -- effective states and their boxes ----------------------------------------------------------
def collect_split(world: World, names: list[str], policy_path: Path, per_scene: int, seed: int,
                  training: JudgeTraining) -> dict[str, np.ndarray]:
    """The gamma ablation's effective states of ``names`` plus, per state, the target's class,
    the camera horizon, the largest target box (pixels) and whether the target is visible."""
    states = collect_effective_states(world, names, policy_path, per_scene, seed, training.collect_max_steps,
                                      batch_size=256, on_record=lambda _record: None)
    scene_of, target, horizon, visible, boxes = [], [], [], [], []
    for where in states["where"]:
        scene_name, *key, target_name = str(where).split("|")
        scene = world.load(scene_name)
        state = scene.state_id("|".join(key))
        klass = CLASS_INDEX[target_name]
        candidates = scene.boxes_of(state)[klass].astype(np.float64)  # detected: at least one box
        area = (candidates[:, 2] - candidates[:, 0]) * (candidates[:, 3] - candidates[:, 1])
        boxes.append(candidates[int(np.argmax(area))])  # largest, first on ties (the judge's rule)
        scene_of.append(scene_name)
        target.append(klass)
        horizon.append(int(scene.state_horizon[state]))
        visible.append(bool(scene.visible_class[state, klass]))
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    x1, y1, x2, y2 = boxes.T
    return {**states, "scene": np.asarray(scene_of, dtype=str), "target": np.asarray(target, dtype=np.int64),
            "horizon": np.asarray(horizon, dtype=np.int64), "visible": np.asarray(visible, dtype=bool),
            "area": (x2 - x1) * (y2 - y1), "width": x2 - x1, "height": y2 - y1, "bottom": y2,
            "centre_x": (x1 + x2) / 2, "centre_y": (y1 + y2) / 2}


def check_consistency(split: dict[str, np.ndarray]) -> dict[str, int]:
    """The label is "stop" exactly where the target is visible, and the box recomputed here is
    the judge input's box row; returns the mismatch counts (0 expected)."""
    should_stop = split["labels"] == STOP
    judge_area = split["inputs"][:, 3].astype(np.float64) * FRAME_SIZE * FRAME_SIZE
    return {"label_vs_visible": int((should_stop != split["visible"]).sum()),
            "box_area_vs_judge_input": int((np.abs(judge_area - split["area"]) > 0.5).sum())}


# -- feature sets ------------------------------------------------------------------------------
@dataclass(frozen=True)
class Layout:
    """Column ranges of the judge input: box row 0:5, embedding 5:5+E, frame, count (last)."""

    embed_dim: int
    frame_dim: int

    @property
    def frame(self) -> slice:
        return slice(5 + self.embed_dim, 5 + self.embed_dim + self.frame_dim)

    def without_frame(self, inputs: np.ndarray) -> np.ndarray:
        out = inputs.copy()
        out[:, self.frame] = 0.0
        return out

    def frame_only(self, inputs: np.ndarray) -> np.ndarray:
        out = np.zeros_like(inputs)
        out[:, self.frame] = inputs[:, self.frame]
        return out


def log_area_view(train_inputs: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """A diagnostic view of the judge input: the box row's area (a fraction of the frame, mostly
    far below 0.1) replaced by its log, standardised with the train states' mean and sd."""
    floor = 1.0 / FRAME_SIZE**2  # one pixel: a box can be zero pixels wide
    train_log = np.log(np.maximum(train_inputs[:, 3], floor))
    mean, std = float(train_log.mean()), float(train_log.std())

    def view(inputs: np.ndarray) -> np.ndarray:
        out = inputs.copy()
        out[:, 3] = (np.log(np.maximum(inputs[:, 3], floor)) - mean) / std
        return out

    return view


def box_features(split: dict[str, np.ndarray], classes: np.ndarray, full: bool) -> np.ndarray:
    """float64 [n, k] for the logistic regressions. ``full``: log area, width, height, bottom
    edge, centre x / y (frame fractions), horizon one-hot, class one-hot; else the box as the
    judge's box row holds it: log area, centre x / y, class one-hot."""
    scale = float(FRAME_SIZE)
    log_area = np.log(np.maximum(split["area"], 1.0) / scale**2)
    centre = [split["centre_x"] / scale, split["centre_y"] / scale]
    class_hot = [(split["target"] == c).astype(np.float64) for c in classes]
    if not full:
        return np.column_stack([log_area, *centre, *class_hot])
    shape = [split["width"] / scale, split["height"] / scale, split["bottom"] / scale]
    horizon_hot = [(split["horizon"] == h).astype(np.float64) for h in HORIZONS]
    return np.column_stack([log_area, *shape, *centre, *horizon_hot, *class_hot])


def fit_logistic(features: np.ndarray, should_stop: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """L2-penalised logistic regression of "stop" (L-BFGS, standardised features, free
    intercept); returns features -> P(stop)."""
    mean = features.mean(axis=0)
    std = np.where(features.std(axis=0) > 0, features.std(axis=0), 1.0)
    x = np.column_stack([(features - mean) / std, np.ones(len(features))])
    y = should_stop.astype(np.float64)

    def loss_and_grad(w: np.ndarray) -> tuple[float, np.ndarray]:
        z = x @ w
        p = 1.0 / (1.0 + np.exp(-z))
        penalty = L2_PENALTY * np.r_[w[:-1], 0.0]
        loss = np.mean(np.logaddexp(0.0, z) - y * z) + 0.5 * float(penalty @ w)
        return loss, x.T @ (p - y) / len(y) + penalty

    result = minimize(loss_and_grad, np.zeros(x.shape[1]), jac=True, method="L-BFGS-B",
                      options={"maxiter": 5000})
    weights = result.x

    def predict(new: np.ndarray) -> np.ndarray:
        z = np.column_stack([(new - mean) / std, np.ones(len(new))]) @ weights
        return 1.0 / (1.0 + np.exp(-z))

    return predict


def judge_p_stop(judge: torch.nn.Module, inputs: np.ndarray) -> np.ndarray:
    """P(stop) of a judge (as ``ablate_gamma.judge_quality`` reads it)."""
    with torch.no_grad():
        return judge(torch.from_numpy(np.ascontiguousarray(inputs)))[:, 0].double().numpy()


# -- metrics -----------------------------------------------------------------------------------
def metrics(p_stop: np.ndarray, should_stop: np.ndarray) -> dict[str, float]:
    """AUC, accuracy / precision / recall of "stop" at P(stop) >= 0.5, ECE (10 bins)."""
    predicted = p_stop >= 0.5
    precision, recall = precision_recall(predicted, should_stop)
    return {"auc": auc_score(p_stop, should_stop), "accuracy": float((predicted == should_stop).mean()),
            "precision": precision, "recall": recall,
            "ece": expected_calibration_error(p_stop, should_stop, 10)}


def auc_difference_interval(scores: np.ndarray, reference: np.ndarray, should_stop: np.ndarray,
                            scenes: np.ndarray) -> tuple[float, float]:
    """95% interval of AUC(scores) - AUC(reference) over val scenes resampled with replacement
    (all of a drawn scene's states, both scores on the same resample)."""
    names, index = np.unique(scenes, return_inverse=True)
    members = [np.flatnonzero(index == i) for i in range(len(names))]
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    differences = []
    for _ in range(BOOTSTRAP_RESAMPLES):
        rows = np.concatenate([members[i] for i in rng.integers(0, len(names), len(names))])
        differences.append(auc_score(scores[rows], should_stop[rows])
                           - auc_score(reference[rows], should_stop[rows]))
    low, high = np.nanpercentile(differences, [2.5, 97.5])
    return float(low), float(high)


def _shown_path(path: Path) -> str:
    """``path`` relative to the working folder where it lies inside it."""
    path = Path(path).resolve()
    return str(path.relative_to(Path.cwd())) if path.is_relative_to(Path.cwd()) else str(path)


def _finite(value):
    """JSON-safe: NaN -> None, tuples -> lists, recursively."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return json_number(value) if isinstance(value, float) else value


# -- the probe ---------------------------------------------------------------------------------
def run_probe(args: argparse.Namespace, command: str) -> dict:
    torch.set_num_threads(1)
    started = time.perf_counter()
    checkpoints = resolve_checkpoints("dita")
    world = World.open(None, None, 0)
    training = JudgeTraining()  # the gamma ablation's defaults: 20 epochs, 64, 1e-4, seed 0, 30 steps
    names = {"train": world.scene_names("train"), "val": world.scene_names("val")}
    if args.train_scenes:
        names["train"] = names["train"][:args.train_scenes]
    per_scene = {"train": args.train_per_scene, "val": args.val_per_scene}
    splits = {}
    for offset, split in enumerate(("train", "val")):  # episode seeds as the ablation: train 0, val 1
        splits[split] = collect_split(world, names[split], checkpoints["policy"], per_scene[split],
                                      training.seed + offset, training)
        print(f"{split}: {len(splits[split]['labels'])} effective states from "
              f"{int(splits[split]['episodes'])} episodes ({time.perf_counter() - started:.0f} s)", flush=True)
    train, val = splits["train"], splits["val"]
    stop_train, stop_val = train["labels"] == STOP, val["labels"] == STOP

    policy = load_policy(checkpoints["policy"])
    layout = Layout(policy.embeddings.shape[1], world.load(names["train"][0]).frame_features.dim)
    log_area = log_area_view(train["inputs"])
    variants = {"a": ("judge architecture, full judge input", lambda x: x),
                "b": ("judge architecture, frame features zeroed", layout.without_frame),
                "d": ("judge architecture, frame features only", layout.frame_only),
                "a-log": ("diagnostic: as (a), box area fed as standardised log area", log_area),
                "b-log": ("diagnostic: as (b), box area fed as standardised log area",
                          lambda x: layout.without_frame(log_area(x)))}
    val_scores, train_scores, seed_aucs = {}, {}, {}
    for key, (label, view) in variants.items():
        seed_aucs[key] = []
        for seed in RETRAIN_SEEDS:
            judge, _losses = train_judge(view(train["inputs"]), train["labels"], layout.embed_dim,
                                         layout.frame_dim, FOCAL_GAMMA, replace(training, seed=seed))
            p_val = judge_p_stop(judge, view(val["inputs"]))
            seed_aucs[key].append(auc_score(p_val, stop_val))
            if seed == RETRAIN_SEEDS[0]:
                val_scores[key], train_scores[key] = p_val, judge_p_stop(judge, view(train["inputs"]))
        print(f"({key}) {label}: AUC {seed_aucs[key]} ({time.perf_counter() - started:.0f} s)", flush=True)

    classes = np.unique(train["target"])
    for key, full in (("c", True), ("c0", False)):
        predict = fit_logistic(box_features(train, classes, full), stop_train)
        val_scores[key] = predict(box_features(val, classes, full))
        train_scores[key] = predict(box_features(train, classes, full))
    shipped = load_judge(checkpoints["judge"], frame_dim=layout.frame_dim).model
    val_scores["e"], train_scores["e"] = judge_p_stop(shipped, val["inputs"]), judge_p_stop(shipped, train["inputs"])

    labels = {key: label for key, (label, _view) in variants.items()}
    labels.update(c="logistic regression, box-only features (+ horizon, class)",
                  e="shipped judge (checkpoints/dita/judge.safetensors)",
                  c0="reference: logistic regression, the judge's box row (log area, centre) + class",
                  area="reference: target box area alone (no fit)")
    val_scores["area"], train_scores["area"] = val["area"], train["area"]
    rows = []
    for key in ("a", "b", "c", "d", "e", "a-log", "b-log", "c0", "area"):
        row = {"key": key, "model": labels[key], "seed_aucs": seed_aucs.get(key),
               "train_auc": auc_score(train_scores[key], stop_train)}
        row.update(metrics(val_scores[key], stop_val) if key != "area"
                   else {"auc": auc_score(val_scores[key], stop_val)})
        rows.append(row)
    contrasts = []
    for first, second in CONTRASTS:
        difference = auc_score(val_scores[first], stop_val) - auc_score(val_scores[second], stop_val)
        contrasts.append({"first": first, "second": second, "auc_difference": difference,
                          "interval": auc_difference_interval(val_scores[first], val_scores[second], stop_val,
                                                              val["scene"])})

    return {"command": command, "wall_seconds": round(time.perf_counter() - started, 1),
            "world": world.describe(names["train"] + names["val"]),
            "policy": _shown_path(checkpoints["policy"]), "judge": _shown_path(checkpoints["judge"]),
            "collection": {"per_scene": per_scene, "episode_seeds": {"train": training.seed, "val": training.seed + 1},
                           "max_steps": training.collect_max_steps, "scenes": names,
                           "episodes": {s: int(splits[s]["episodes"]) for s in splits}},
            "samples": {s: int(len(splits[s]["labels"])) for s in splits},
            "positive_share": {s: float((splits[s]["labels"] == STOP).mean()) for s in splits},
            "detected_at_horizon_30_share": {s: float((splits[s]["horizon"] == 30).mean()) for s in splits},
            "consistency_mismatches": {s: check_consistency(splits[s]) for s in splits},
            "zero_area_boxes": {s: int((splits[s]["area"] == 0).sum()) for s in splits},
            "judge_training": {**training.judge_settings(), "focal_gamma": FOCAL_GAMMA,
                               "retrain_seeds": list(RETRAIN_SEEDS)},
            "logistic_l2_penalty": L2_PENALTY,
            "bootstrap": {"resamples": BOOTSTRAP_RESAMPLES, "seed": BOOTSTRAP_SEED, "unit": "val scene"},
            "rows": rows, "contrasts": contrasts}


def _number(value) -> str:
    return "-" if value is None or (isinstance(value, float) and np.isnan(value)) else f"{value:.3f}"


def _scenes(names: list[str]) -> str:
    return f"{len(names)} ({names[0]} ... {names[-1]})" if len(names) > 3 else ", ".join(names)


def markdown(report: dict) -> str:
    collection, samples, share = report["collection"], report["samples"], report["positive_share"]
    lines = ["# Does the judge's input carry the distance information?", "",
             f"Command: `{report['command']}` ({report['wall_seconds']:.0f} s, one thread).", "",
             f"Effective states of the frozen DITA policy ({report['policy']}), collected as the gamma "
             f"ablation does ({collection['max_steps']}-step training episodes, the policy alone): "
             f"train {samples['train']} states ({share['train']:.1%} 'stop' = target visible) from "
             f"{collection['episodes']['train']} episodes ({collection['per_scene']['train']} per scene, "
             f"episode seed {collection['episode_seeds']['train']}) in the train scenes "
             f"{_scenes(collection['scenes']['train'])}; held out {samples['val']} states "
             f"({share['val']:.1%} 'stop') from {collection['episodes']['val']} episodes "
             f"({collection['per_scene']['val']} per scene, seed {collection['episode_seeds']['val']}) in the "
             f"val scenes {_scenes(collection['scenes']['val'])}. Label and visibility mismatches: "
             f"{report['consistency_mismatches']}.", "",
             "Metrics on the held-out states: ROC AUC of P(stop); accuracy, precision and recall of "
             "'stop' at P(stop) >= 0.5; ECE over 10 bins. Train AUC: on the fitting states. "
             "Judge-architecture rows: `ablate_gamma.train_judge` (focal gamma 0.7, 20 epochs, "
             "buffers of 64, Adam 1e-4) with seed 0; the seeds column gives the held-out AUC with "
             "seeds 0, 1, 2.", "",
             "| | model | AUC | accuracy | precision | recall | ECE | train AUC | AUC, seeds 0/1/2 |",
             "|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for row in report["rows"]:
        seeds = "-" if not row["seed_aucs"] else " / ".join(f"{a:.3f}" for a in row["seed_aucs"])
        lines.append(f"| {row['key']} | {row['model']} | {_number(row['auc'])} | {_number(row.get('accuracy'))} | "
                     f"{_number(row.get('precision'))} | {_number(row.get('recall'))} | {_number(row.get('ece'))} | "
                     f"{_number(row['train_auc'])} | {seeds} |")
    lines += ["", "Held-out AUC differences (seed-0 models), 95% intervals over val scenes resampled "
              f"with replacement ({report['bootstrap']['resamples']} resamples):", "",
              "| contrast | ΔAUC | 95% interval |", "|---|---:|---|"]
    for contrast in report["contrasts"]:
        low, high = contrast["interval"]
        lines.append(f"| ({contrast['first']}) - ({contrast['second']}) | {contrast['auc_difference']:+.3f} | "
                     f"[{low:+.3f}, {high:+.3f}] |")
    lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-per-scene", type=int, default=100, help="episodes per train scene")
    parser.add_argument("--val-per-scene", type=int, default=200, help="episodes per val scene")
    parser.add_argument("--train-scenes", type=int, default=None,
                        help="use only the first N train scenes (default: all)")
    parser.add_argument("--out", type=Path, default=REPORT, help="report path without suffix")
    args = parser.parse_args()
    command = " ".join(["python", "scripts/judge_probe.py", *sys.argv[1:]])
    report = run_probe(args, command)
    text = markdown(report)
    print(text)
    atomic_write_text(args.out.with_suffix(".md"), text)
    atomic_write_json(args.out.with_suffix(".json"), _finite(report))


if __name__ == "__main__":
    main()
