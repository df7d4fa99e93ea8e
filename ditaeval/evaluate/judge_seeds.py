"""DITA's termination decomposition over training seeds: several ``ablate judge`` folders.

``ditaeval ablate summary DIR...`` takes one finished ablation folder per DITA checkpoint, on
the same episodes. ``decomposition_scores`` gives each term on every test scene, so a term is
a score matrix seeds x scenes (``method_runs``' runs x tasks); ``seed_decomposition`` gives
its per-seed values, the mean over seeds and scenes with a 95% stratified bootstrap interval
(seeds resampled within each scene, as rliable) and the Student-t interval of the mean over
the per-seed values (the seeds as the sample: what "the judge beats the gate" for the method,
not one checkpoint, rests on).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ditaeval.errors import DitaevalError
from ditaeval.evaluate.ablate_judge import ARMS, DECOMPOSITION, REFERENCE, arm_cell, term_cell
from ditaeval.evaluate.cells import cell_path, check_planned, episode_identity, read_cell
from ditaeval.evaluate.formatting import fold, interval, percent
from ditaeval.evaluate.method_runs import METRICS, scene_scores
from ditaeval.evaluate.paired_tables import write_table_csv
from ditaeval.evaluate.stats import (
    DEFAULT_BOOTSTRAP_SEED,
    DEFAULT_RESAMPLES,
    aggregate_mean,
    seed_mean_interval,
    stratified_bootstrap,
)
from ditaeval.evaluate.terminal import markdown_table, text_table
from ditaeval.io import atomic_write_text
from ditaeval.schema import INT, OBJECT, POSITIVE, TEXT, one_of, read_json

SAME_EPISODES = ("split", "world", "episode_specs_sha256", "per_scene", "seed")
"""What the ablations summarised together must share (their ``sweep.json``)."""
JUDGE_SWEEP_FIELDS = {"ablation": one_of("judge"), "split": TEXT, "world": OBJECT,
                      "episode_specs_sha256": OBJECT, "per_scene": POSITIVE, "seed": INT}


def finished_ablation(folder: Path) -> tuple[dict, dict[str, list[dict]]]:
    """A finished judge ablation folder: its ``sweep.json`` and every arm's records."""
    folder = Path(folder)
    marker = folder / "sweep.json"
    if not marker.is_file():
        raise DitaevalError(f"{folder}: not an ablation folder (no sweep.json); make one with "
                            "`ditaeval ablate judge --out FOLDER`")
    sweep = read_json(marker, "a judge ablation's sweep record", "make the ablation again",
                      JUDGE_SWEEP_FIELDS)
    records: dict[str, list[dict]] = {}
    planned = None  # every arm must hold the episodes of the first
    for arm in ARMS:
        path = cell_path(folder, arm_cell(sweep["split"], arm))
        if not path.is_file():
            raise DitaevalError(f"{folder}: arm {arm} is not finished; finish it with `ditaeval ablate judge "
                                f"--resume --out {folder}` (and its other options)")
        records[arm] = read_cell(path)
        if planned is None:
            planned = [episode_identity(record) for record in records[arm]]
        check_planned(path, records[arm], planned)
    return sweep, records


def decomposition_scores(by_arm: dict[str, list[dict]], metric: str) -> dict[str, np.ndarray]:
    """term of ``DECOMPOSITION`` -> float [T]: the term on each test scene (sorted by name),
    from the arms' per-scene SR (or SPL: ``metric``); per scene the terms sum to 1."""
    per_arm = {arm: scene_scores(records, metric) for arm, records in by_arm.items()}
    scenes = per_arm[REFERENCE][0]
    if any(arm_scenes != scenes for arm_scenes, _ in per_arm.values()):
        raise DitaevalError("the arms of an ablation ran other scenes; make the ablation again")
    scores = {arm: values for arm, (_, values) in per_arm.items()}
    return {term: (scores[plus] if plus else 1.0) - (scores[minus] if minus else 0.0)
            for term, minus, plus in DECOMPOSITION}


def _check_same_episodes(sweeps: list[dict], folders: list[Path]) -> None:
    for sweep, folder in zip(sweeps[1:], folders[1:], strict=True):
        differing = [key for key in SAME_EPISODES if sweep.get(key) != sweeps[0].get(key)]
        if differing:
            raise DitaevalError(f"{folder} ran other episodes than {folders[0]} ({', '.join(differing)} "
                                "differ); summarise ablations of the same --split, --seed, --per-scene and scenes")
    for index, sweep in enumerate(sweeps):
        for earlier in range(index):
            if sweep.get("checkpoint_sha256") == sweeps[earlier].get("checkpoint_sha256"):
                raise DitaevalError(f"{folders[earlier]} and {folders[index]} hold the same checkpoints; give "
                                    "one ablation per training seed")


def seed_decomposition(folders: list[Path], resamples: int = DEFAULT_RESAMPLES,
                       seed: int = DEFAULT_BOOTSTRAP_SEED) -> list[dict]:
    """One row per term of ``DECOMPOSITION``: term, formula, and per metric (sr, spl) the
    per-seed values (``<metric>_seeds``: each folder's mean over scenes), the mean over seeds
    and scenes and its 95% stratified bootstrap interval (``<metric>``, ``_low``, ``_high``),
    and the t interval of the mean over the per-seed values (``<metric>_t_low``, ``_t_high``;
    ``stats.seed_mean_interval``; None for one seed)."""
    folders = [Path(folder) for folder in folders]
    loaded = [finished_ablation(folder) for folder in folders]
    _check_same_episodes([sweep for sweep, _ in loaded], folders)
    rows = [{"term": term, "formula": f"{plus or '100'} - {minus or '0'}"} for term, minus, plus in DECOMPOSITION]
    for metric in METRICS:
        per_seed = [decomposition_scores(by_arm, metric) for _, by_arm in loaded]
        for row in rows:
            matrix = np.stack([scores[row["term"]] for scores in per_seed])  # [seeds, scenes]
            estimate = stratified_bootstrap(aggregate_mean, (matrix,), resamples, seed)
            per_seed_values = matrix.mean(axis=1)
            over_seeds = seed_mean_interval(per_seed_values) if len(per_seed_values) > 1 else None
            row.update({f"{metric}_seeds": [float(v) for v in per_seed_values],
                        metric: estimate.value, f"{metric}_low": estimate.low, f"{metric}_high": estimate.high,
                        f"{metric}_t_low": None if over_seeds is None else over_seeds.low,
                        f"{metric}_t_high": None if over_seeds is None else over_seeds.high})
    return rows


SEED_HEADERS = ["term", "arms", "SR per seed", "SR mean [95% CI]", "SR [t over seeds]",
                "SPL per seed", "SPL mean [95% CI]", "SPL [t over seeds]"]


def _t_cell(row: dict, metric: str) -> str:
    return interval((row[f"{metric}_t_low"], row[f"{metric}_t_high"]))  # "-" for one seed


def seed_decomposition_cells(rows: list[dict]) -> list[list[str]]:
    """``seed_decomposition``'s rows as cells under ``SEED_HEADERS`` (points)."""
    return [[row["term"], row["formula"], *(cell for metric in METRICS for cell in (
        " ".join(percent(value) for value in row[f"{metric}_seeds"]), term_cell(row, metric), _t_cell(row, metric)))]
            for row in rows]


def seed_decomposition_note(seeds: int, resamples: int, seed: int) -> str:
    return (f"How DITA terminates over {seeds} training seed(s), one ablation folder each (seeds in the "
            f"order given), in SR / SPL points; the rows sum to 100. Per seed: the term's mean over the "
            f"test scenes; the mean over seeds and scenes with a 95% stratified bootstrap interval (seeds "
            f"resampled within each scene; {resamples} resamples, seed {seed}); t over seeds: the 95% "
            f"Student-t interval of the mean of the per-seed values (n - 1 degrees of freedom), which "
            f"takes the seeds as the sample and so widens with few of them (- for one seed); neither "
            f"is clipped to the range a term can take.")


def seed_decomposition_markdown(rows: list[dict], folders: list[Path], note: str) -> str:
    return "\n".join(["# How DITA terminates, over training seeds", "", note, "",
                      *(f"- seed {index}: `{folder}`" for index, folder in enumerate(folders)), "",
                      markdown_table(SEED_HEADERS, seed_decomposition_cells(rows))])


def seed_decomposition_text(rows: list[dict], note: str, width: int) -> str:
    return text_table(SEED_HEADERS, seed_decomposition_cells(rows), width) + "\n\n" + fold(note, width) + "\n"


def seed_decomposition_frame(rows: list[dict]) -> pd.DataFrame:
    """``seed_decomposition``'s rows with the per-seed values as columns ``sr_seed_0``, ..."""
    flat = []
    for row in rows:
        item = {key: value for key, value in row.items() if not key.endswith("_seeds")}
        for metric in METRICS:
            item.update({f"{metric}_seed_{index}": value for index, value in enumerate(row[f"{metric}_seeds"])})
        flat.append(item)
    return pd.DataFrame(flat)


def write_seed_decomposition(out: Path, rows: list[dict], folders: list[Path], note: str) -> None:
    """``out/judge_seeds.md`` and ``out/judge_seeds.csv``."""
    atomic_write_text(Path(out) / "judge_seeds.md", seed_decomposition_markdown(rows, folders, note))
    write_table_csv(Path(out) / "judge_seeds.csv", seed_decomposition_frame(rows))
