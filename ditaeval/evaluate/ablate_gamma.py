"""Ablation of the judge's focal gamma (paper eq. 1): only the judge is retrained per gamma.

Effective states of the frozen policy are collected once and cached in
``effective_states/``; each gamma's judge is trained on them and kept in ``judges/``; DITA
with each judge is one cell on the test episodes.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from ditaeval.agents.judge.checkpoint import load_judge, save_judge
from ditaeval.agents.judge.network import Judge, JudgeConfig
from ditaeval.agents.judge.training import GO_ON, STOP, JudgeBuffer, judge_update
from ditaeval.agents.mjolnir.checkpoint import PolicyCheckpoint, load_policy
from ditaeval.agents.mjolnir.encoding import ObservationEncoder
from ditaeval.agents.registry import build_agent, resolve_checkpoints
from ditaeval.errors import DitaevalError
from ditaeval.evaluate.cells import Cell, CellStore, progress, run_cells, spec_identities
from ditaeval.evaluate.failures import save_figure
from ditaeval.evaluate.paired_tables import json_number, paired_table, table_markdown, write_table_csv
from ditaeval.evaluate.rollout import evaluate_episodes
from ditaeval.evaluate.stats import auc_score, expected_calibration_error, precision_recall, reliability_bins
from ditaeval.evaluate.sweep import SweepEpisodes, SweepSetup, checkpoint_hashes
from ditaeval.evaluate.sweep_figures import percent_with_errors, pyplot
from ditaeval.evaluate.sweep_values import value_label, with_reference
from ditaeval.io import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    dumps_json,
    portable_path,
    sha256_bytes,
)
from ditaeval.schema import read_npz
from ditaeval.world.classes import CLASS_INDEX
from ditaeval.world.episodes import sample_episodes

REFERENCE_GAMMA = 0.0  # cross entropy
JUDGE_METRICS = ("samples", "positives", "updates", "precision", "recall", "auc", "ece")


@dataclass(frozen=True)
class JudgeTraining:
    """How each judge of the gamma ablation is trained on the cached effective states.

    Every gamma starts from the same initial weights (``torch.manual_seed(seed)``) and sees
    the samples in the same order (one permutation per epoch from ``default_rng(seed)``),
    in full buffers of ``batch`` (the paper's 64; a last partial buffer waits, as in
    training), one focal-loss Adam update per buffer: only gamma differs.
    """

    epochs: int = 20
    batch: int = 64
    learning_rate: float = 1e-4
    seed: int = 0
    collect_per_scene: int = 50  # episodes per scene collected with the frozen policy
    collect_max_steps: int = 30  # the original training episode length
    area_scale: str = "linear"  # how the judges read the box area (JudgeConfig.area_scale)
    box_geometry: bool = False  # the judges also read the box's shape and the horizon (JudgeConfig)

    def collect_settings(self) -> dict:
        """What the cached effective states depend on (their judge inputs: box_geometry)."""
        return {"collect_per_scene": self.collect_per_scene, "collect_max_steps": self.collect_max_steps,
                "box_geometry": self.box_geometry}

    def judge_settings(self) -> dict:
        """What a trained judge depends on besides gamma and the states."""
        return {"epochs": self.epochs, "batch": self.batch, "learning_rate": self.learning_rate,
                "seed": self.seed, "area_scale": self.area_scale, "box_geometry": self.box_geometry}

    def judge_key(self) -> str:
        """8 hex digits naming the judge settings: other settings, other judges and cells."""
        return sha256_bytes(dumps_json(self.judge_settings()).encode())[:8]


def frozen_policy_episodes(world, names: list[str], policy: PolicyCheckpoint, per_scene: int,
                           seed: int, max_steps: int, batch_size: int,
                           on_record: Callable[[dict], None] | None = None) -> list[dict]:
    """The records of training-style episodes of a frozen policy in ``names``: valid starts
    (``per_scene`` per scene from ``seed``), ``max_steps`` actions, the policy alone sampling
    P_con, as in training."""
    specs = [replace(spec, max_steps=max_steps)
             for spec in sample_episodes(world, names, per_scene, seed)]
    slots = max(1, min(batch_size, len(specs)))
    return evaluate_episodes(world, specs, build_agent("mjolnir-o", slots, policy=policy), slots,
                             on_record)


def collect_effective_states(world, names: list[str], policy_path: Path, per_scene: int,
                             seed: int, max_steps: int, batch_size: int,
                             on_record: Callable[[dict], None], box_geometry: bool = False) -> dict[str, np.ndarray]:
    """Effective states of the frozen policy in ``names`` (``frozen_policy_episodes``): where
    it chose Done with the target detected. Label 0 ("stop") where the Done succeeded
    (target visible: the reward >= 4.0 of training), else 1 ("go on").

    Returns inputs float32 [n, C + E + F + 1] (``ObservationEncoder.judge_input`` with
    ``box_geometry``), labels int64 [n], and the (scene, state, target) of each sample as
    strings.
    """
    policy = load_policy(policy_path)
    records = frozen_policy_episodes(world, names, policy, per_scene, seed, max_steps, batch_size,
                                     on_record)
    encoder = ObservationEncoder(policy.embeddings, policy.box_rule)
    width = JudgeConfig(embed_dim=encoder.embed_dim, frame_dim=encoder.frame_dim(world.load(names[0])),
                        box_geometry=box_geometry).input_dim
    chosen = [r for r in records if r["ended_by"] == "done" and r["steps"][-1]["detected"]]
    inputs, labels, where = [], [], []
    for record in chosen:
        scene = world.load(record["scene"])
        state = scene.state_id(record["steps"][-1]["state"])
        inputs.append(encoder.judge_input(scene, [state], [CLASS_INDEX[record["target"]]], box_geometry))
        labels.append(STOP if record["steps"][-1]["visible"] else GO_ON)
        where.append(f"{record['scene']}|{record['steps'][-1]['state']}|{record['target']}")
    return {"inputs": np.concatenate(inputs) if inputs else np.zeros((0, width), np.float32),
            "labels": np.asarray(labels, dtype=np.int64), "where": np.asarray(where, dtype=str),
            "episodes": np.asarray(len(records))}


EFFECTIVE_STATE_ARRAYS = {"inputs": "f", "labels": "i", "where": "U"}
"""The arrays of ``effective_states/<split>.npz`` and their dtype kinds (``schema.read_npz``)."""


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def train_judge(inputs: np.ndarray, labels: np.ndarray, embed_dim: int, frame_dim: int, gamma: float,
                training: JudgeTraining) -> tuple[Judge, list[float]]:
    """A judge trained from scratch on (inputs, labels) with focal gamma; (judge, losses)."""
    torch.manual_seed(training.seed)
    judge = Judge(JudgeConfig(embed_dim=embed_dim, frame_dim=frame_dim, area_scale=training.area_scale,
                              box_geometry=training.box_geometry))
    optimizer = torch.optim.Adam(judge.parameters(), lr=training.learning_rate)
    rng = np.random.default_rng(training.seed)
    losses = []
    for _ in range(training.epochs):
        order = rng.permutation(len(labels))
        buffer = JudgeBuffer(training.batch, judge.config.input_dim)
        for batch_inputs, batch_labels in buffer.add(inputs[order], labels[order]):
            losses.append(judge_update(judge, optimizer, batch_inputs, batch_labels, gamma)["loss"])
    return judge.eval(), losses


def judge_quality(judge, inputs: np.ndarray, labels: np.ndarray, bins: int = 10) -> dict:
    """Precision, recall (of "stop", predicted where P(stop) >= 0.5), AUC and ECE of
    P(stop) on held-out samples; plus the reliability bins."""
    with torch.no_grad():
        p_stop = judge(torch.from_numpy(np.ascontiguousarray(inputs)))[:, 0].double().numpy()
    should_stop = np.asarray(labels) == STOP
    precision, recall = precision_recall(p_stop >= 0.5, should_stop)
    return {"samples": int(len(labels)), "positives": int(should_stop.sum()),
            "precision": precision, "recall": recall, "auc": auc_score(p_stop, should_stop),
            "ece": expected_calibration_error(p_stop, should_stop, bins),
            "reliability": reliability_bins(p_stop, should_stop, bins)}


def judge_path(out: Path, gamma: float, training: JudgeTraining) -> Path:
    """Where the judge of one gamma and one set of judge settings is kept."""
    return Path(out) / "judges" / f"gamma={value_label(gamma)}-{training.judge_key()}.safetensors"


def _effective_states(out: Path, world, collect: dict[str, list[str]], policy_path: Path,
                      setup: SweepSetup, training: JudgeTraining, bar) -> dict[str, dict]:
    """The effective states of each split of ``collect`` (train, val), collected once and
    cached in ``effective_states/<split>.npz``; refuses fewer than one judge batch to train on."""
    samples = {}
    for split, names in collect.items():
        path = out / "effective_states" / f"{split}.npz"
        if not path.is_file():
            task = bar.add_task(f"effective states ({split})", total=len(names) * training.collect_per_scene)
            arrays = collect_effective_states(
                world, names, policy_path, training.collect_per_scene,
                setup.seed + (0 if split == "train" else 1), training.collect_max_steps,
                setup.batch_size, lambda _r, task=task: bar.advance(task), training.box_geometry)
            _save_npz(path, arrays)
        samples[split] = read_npz(path, EFFECTIVE_STATE_ARRAYS, f"delete {path} to collect the states again")
    found = len(samples["train"]["labels"])
    if found < training.batch:
        raise DitaevalError(f"the frozen policy chose Done with the target detected only {found} "
                            f"times in the training scenes, fewer than one judge batch "
                            f"({training.batch}); raise --collect-per-scene or lower --judge-batch")
    return samples


def _judges(out: Path, values: list[float], samples: dict[str, dict], policy: PolicyCheckpoint,
            frame_dim: int, training: JudgeTraining, bar) -> dict[float, dict]:
    """One judge per gamma, trained on the train states (cached in ``judges/``), and its
    quality on the val states (``judge_quality`` plus its number of updates)."""
    quality = {}
    task = bar.add_task("judges", total=len(values))
    for gamma in values:
        path = judge_path(out, gamma, training)
        if not path.is_file():
            judge, losses = train_judge(samples["train"]["inputs"], samples["train"]["labels"],
                                        policy.embeddings.shape[1], frame_dim, gamma, training)
            path.parent.mkdir(parents=True, exist_ok=True)
            save_judge(path, judge, policy.embeddings, policy.box_rule,
                       metadata={"ablation": {"focal_gamma": gamma, "updates": len(losses),
                                              "final_loss": losses[-1] if losses else None,
                                              "training": training.judge_settings()}})
        loaded = load_judge(path)
        made = loaded.metadata.get("ablation")
        wanted = {"focal_gamma": gamma, "training": training.judge_settings()}
        if not isinstance(made, dict) or {key: made.get(key) for key in wanted} != json.loads(dumps_json(wanted)):
            raise DitaevalError(f"{path}: a judge trained with other settings than focal gamma {gamma} and "
                                f"these judge settings; delete it to train it again")
        quality[gamma] = judge_quality(loaded.model, samples["val"]["inputs"], samples["val"]["labels"])
        quality[gamma]["updates"] = loaded.metadata["ablation"]["updates"]
        bar.advance(task)
    return quality


def gamma_ablation(values: list[float], setup: SweepSetup, out: Path, training: JudgeTraining,
                   policy: Path | None = None, cache_dir: Path | None = None) -> dict:
    """Retrain only the judge for each focal gamma, then evaluate policy + judge (DITA).

    Effective states are collected once with the frozen policy from the training scenes
    (judge training) and the val scenes (held-out judge metrics), cached in
    ``effective_states/``; each gamma's judge is saved in ``judges/``; each evaluation on
    the test episodes is a cell. gamma = 0 (cross entropy) is the reference of the paired
    tests and is always included. Writes gamma.md, gamma.csv, gamma.json, gamma.png.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn

    policy_path = Path(policy) if policy else resolve_checkpoints("dita")["policy"]
    if not policy_path.is_file():
        raise DitaevalError(f"{policy_path}: no such policy checkpoint")
    values = with_reference(values, REFERENCE_GAMMA)
    if min(values) < 0:
        raise DitaevalError(f"--values: focal gamma must be >= 0 (got {min(values)})")
    episodes = SweepEpisodes(setup, ("test",), cache_dir, frame_features=True)
    collect = {split: episodes.scene_names(split, frame_features=True) for split in ("train", "val")}
    policy_checkpoint = load_policy(policy_path)
    out = Path(out)
    store = CellStore(out, {"ablation": "gamma", "agent": "dita",
                            "checkpoint_sha256": checkpoint_hashes({"policy": policy_path}),
                            "collect": training.collect_settings(),
                            "collect_scenes": collect, **episodes.fingerprint()})
    with progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn()) as bar:
        samples = _effective_states(out, episodes.world, collect, policy_path, setup, training, bar)
        frame_dim = episodes.world.load(collect["train"][0]).frame_features.dim
        quality = _judges(out, values, samples, policy_checkpoint, frame_dim, training, bar)

    key = training.judge_key()
    cells = [Cell(f"test-gamma={value_label(g)}-{key}", "test", {"gamma": g}) for g in values]

    def evaluate(cell: Cell, on_record):
        path = judge_path(out, cell.settings["gamma"], training)
        return episodes.evaluate("test", lambda slots: build_agent(
            "dita", slots, policy=policy_path, judge=path), on_record)

    results = run_cells(store, cells, lambda cell: spec_identities(episodes.specs["test"]), evaluate, "gamma sweep",
                        engine=setup.engine)
    table = paired_table({value_label(c.settings["gamma"]): results[c.name] for c in cells},
                         value_label(REFERENCE_GAMMA), setup.bootstrap_resamples, setup.bootstrap_seed)
    table.insert(0, "gamma", values)
    for name in JUDGE_METRICS:
        table.insert(len(table.columns), f"judge_{name}", [quality[g][name] for g in values])
    write_table_csv(out / "gamma.csv", table)
    reliability = pd.concat([quality[g]["reliability"].assign(gamma=g) for g in values], ignore_index=True)
    write_table_csv(out / "gamma_reliability.csv", reliability)
    report = gamma_report(table, values, samples, len(episodes.specs["test"]), policy_path, training)
    atomic_write_json(out / "gamma.json", report)
    save_figure(gamma_figure(table, quality), out / "gamma.png")
    atomic_write_text(out / "gamma.md", gamma_markdown(table, report))
    return report


def gamma_report(table: pd.DataFrame, values: list[float], samples: dict[str, dict], episodes: int,
                 policy_path: Path, training: JudgeTraining) -> dict:
    """The content of gamma.json."""
    return {"ablation": "gamma", "values": values, "reference": REFERENCE_GAMMA,
            "train_samples": int(len(samples["train"]["labels"])),
            "train_positives": int((samples["train"]["labels"] == STOP).sum()),
            "heldout_samples": int(len(samples["val"]["labels"])),
            "episodes": episodes, "policy": portable_path(policy_path),
            "judge_settings": training.judge_settings(), "judge_key": training.judge_key(),
            "rows": [{k: json_number(row[k]) for k in (
                "gamma", "judge_precision", "judge_recall", "judge_auc", "judge_ece", "n", "sr",
                "sr_low", "sr_high", "spl", "spl_low", "spl_high", "d_sr", "mcnemar_p", "holm_p")}
                for row in table.to_dict("records")]}


def _fmt(value) -> str:
    return "-" if value is None or (isinstance(value, float) and np.isnan(value)) else f"{value:.3f}"


def gamma_markdown(table: pd.DataFrame, report: dict) -> str:
    lines = ["# Ablation: focal gamma of the judge (paper eq. 1)", "",
             f"Effective states of the frozen policy ({report['policy']}): "
             f"{report['train_samples']} from the training scenes ({report['train_positives']} "
             f"'stop'), used to retrain only the judge for each gamma; {report['heldout_samples']} "
             "from the val scenes for the judge metrics (precision and recall of 'stop' at "
             "P(stop) >= 0.5, ROC AUC, expected calibration error over 10 bins). gamma = 0 is "
             "cross entropy and the reference of the paired tests on the test episodes.", "",
             "| gamma | updates | precision | recall | AUC | ECE |", "|---:|---:|---:|---:|---:|---:|"]
    for row in table.to_dict("records"):
        lines.append(f"| {row['gamma']:g} | {row['judge_updates']} | {_fmt(row['judge_precision'])} | "
                     f"{_fmt(row['judge_recall'])} | {_fmt(row['judge_auc'])} | {_fmt(row['judge_ece'])} |")
    lines += ["", "## DITA with each judge, test episodes", "",
              table_markdown(table, "gamma", value_label(REFERENCE_GAMMA)), "![gamma ablation](gamma.png)", ""]
    return "\n".join(lines)


def gamma_figure(table: pd.DataFrame, quality: dict):
    """DITA's SR and SPL, the judge's held-out metrics and its reliability, against gamma."""
    plt = pyplot()
    figure, axes = plt.subplots(1, 3, figsize=(14, 4))
    x = table["gamma"].to_numpy()
    for metric, name in (("sr", "SR"), ("spl", "SPL")):
        y, error = percent_with_errors(table, metric)
        axes[0].errorbar(x, y, yerr=error, marker="o", capsize=3, label=name)
    axes[0].set_xlabel("focal gamma")
    axes[0].set_ylabel("%")
    axes[0].set_title("DITA on test (95% intervals)")
    axes[0].legend()
    for column, name in (("judge_precision", "precision"), ("judge_recall", "recall"),
                         ("judge_auc", "AUC"), ("judge_ece", "ECE")):
        axes[1].plot(x, table[column].to_numpy(dtype=float), marker="o", label=name)
    axes[1].set_xlabel("focal gamma")
    axes[1].set_title("judge on held-out effective states")
    axes[1].legend(fontsize=8)
    axes[2].plot([0, 1], [0, 1], color="grey", linestyle=":")
    for gamma, q in quality.items():
        bins = q["reliability"]
        used = bins[bins["count"] > 0]
        axes[2].plot(used["mean_prob"], used["observed"], marker="o", label=f"gamma {gamma:g}")
    axes[2].set_xlabel("predicted P(stop)")
    axes[2].set_ylabel("observed share that should stop")
    axes[2].set_title("reliability (held-out)")
    axes[2].legend(fontsize=8)
    figure.tight_layout()
    return figure
