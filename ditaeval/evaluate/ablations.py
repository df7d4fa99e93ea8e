"""Ablations on any checkpoints: fusion threshold, box rule, focal gamma of the judge.

Every ablation is a set of *cells* (one setting each) evaluated on the same episode specs,
so the comparisons are paired: the same episode, with the same random stream, under each
setting. A cell's episode records go to ``cells/<cell>.jsonl`` in the ablation folder,
written atomically when the cell is done; a rerun reuses finished cells, so an interrupted
sweep resumes where it stopped. ``sweep.json`` pins what the cells were made from (the
checkpoints' hashes, the episodes, the settings); a folder made for another sweep is refused.

The small pure functions (value parsing, Holm's step-down correction, AUC, calibration)
are here too, each tested directly.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.stats import mannwhitneyu

from ditaeval.errors import DitaevalError
from ditaeval.io import atomic_write_json, atomic_write_text, dumps_json, read_jsonl

REFERENCE_THRESHOLD = 1.5  # the paper's fusion threshold (eq. 2)
VALUE_DIGITS = 6


# -- pure functions ---------------------------------------------------------------------------
def parse_values(text: str, name: str = "--values") -> list[float]:
    """``"1.0:2.0:0.1"`` (inclusive range) or ``"1.0,1.25,1.5"`` -> sorted unique floats."""
    text = text.strip()
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) != 3:
                raise ValueError
            start, stop, step = parts
            if step <= 0 or stop < start:
                raise DitaevalError(f"{name} {text!r}: a range START:STOP:STEP needs STEP > 0 "
                                    "and STOP >= START")
            count = int(math.floor((stop - start) / step + 1e-9)) + 1
            values = [start + k * step for k in range(count)]
        else:
            values = [float(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise DitaevalError(f"{name} {text!r}: give START:STOP:STEP or a comma list of "
                            "numbers, e.g. 1.0:2.0:0.1 or 1.0,1.5,2.0") from None
    values = sorted({round(v, VALUE_DIGITS) for v in values})
    if not values or not all(math.isfinite(v) for v in values):
        raise DitaevalError(f"{name} {text!r}: no finite values")
    return values


def holm_adjust(p_values: Sequence[float]) -> np.ndarray:
    """Holm's step-down adjusted p-values (family-wise error control), in input order.

    Sorted ascending p_(1) <= ... <= p_(m): adjusted p_(i) = max_{j <= i} min(1, (m - j + 1)
    p_(j)). Reject H_i at level alpha where the adjusted p-value is <= alpha.
    """
    p = np.asarray(p_values, dtype=np.float64)
    m = len(p)
    if m == 0:
        return p
    order = np.argsort(p, kind="stable")
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    adjusted = np.empty(m)
    adjusted[order] = np.maximum.accumulate(scaled)
    return adjusted


def auc_score(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve: P(score of a positive > score of a negative), ties 1/2.

    Computed from the Mann-Whitney U statistic; NaN when a class is absent.
    """
    scores = np.asarray(scores, dtype=np.float64)
    labels = np.asarray(labels, dtype=bool)
    positives, negatives = scores[labels], scores[~labels]
    if len(positives) == 0 or len(negatives) == 0:
        return float("nan")
    statistic = mannwhitneyu(positives, negatives, alternative="two-sided").statistic
    return float(statistic) / (len(positives) * len(negatives))


def reliability_bins(probs: np.ndarray, labels: np.ndarray, bins: int = 10) -> pd.DataFrame:
    """Equal-width bins of predicted P(positive): count, mean prediction, observed rate.

    A probability of exactly 1 goes into the last bin. Empty bins have NaN means.
    """
    probs = np.asarray(probs, dtype=np.float64)
    labels = np.asarray(labels, dtype=np.float64)
    index = np.minimum((probs * bins).astype(np.int64), bins - 1)
    count = np.bincount(index, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        confidence = np.bincount(index, weights=probs, minlength=bins) / count
        observed = np.bincount(index, weights=labels, minlength=bins) / count
    edges = np.linspace(0.0, 1.0, bins + 1)
    return pd.DataFrame({"low": edges[:-1], "high": edges[1:], "count": count,
                         "mean_prob": confidence, "observed": observed})


def expected_calibration_error(probs: np.ndarray, labels: np.ndarray, bins: int = 10) -> float:
    """ECE: sum over bins of (bin share) * |observed rate - mean prediction|; NaN if empty."""
    table = reliability_bins(probs, labels, bins)
    total = table["count"].sum()
    if total == 0:
        return float("nan")
    used = table[table["count"] > 0]
    return float((used["count"] / total * (used["observed"] - used["mean_prob"]).abs()).sum())


def precision_recall(predicted: np.ndarray, labels: np.ndarray) -> tuple[float, float]:
    """Precision and recall of the positive class; NaN where undefined (0 / 0)."""
    predicted = np.asarray(predicted, dtype=bool)
    labels = np.asarray(labels, dtype=bool)
    true_positive = int((predicted & labels).sum())
    precision = true_positive / int(predicted.sum()) if predicted.any() else float("nan")
    recall = true_positive / int(labels.sum()) if labels.any() else float("nan")
    return precision, recall


def choose_best(rows: pd.DataFrame, reference: float = REFERENCE_THRESHOLD) -> float:
    """The value with the highest SR; ties: higher SPL, then nearer ``reference``, then lower."""
    ranked = rows.assign(_distance=(rows["value"] - reference).abs()).sort_values(
        ["sr", "spl", "_distance", "value"], ascending=[False, False, True, True], kind="stable")
    return float(ranked.iloc[0]["value"])


# -- cells: resumable, atomic, one file per setting -------------------------------------------
@dataclass(frozen=True)
class Cell:
    """One setting of an ablation, evaluated on ``split``'s episodes. ``name`` is its file."""

    name: str
    split: str
    settings: dict


def value_label(value: float) -> str:
    """A file-name-safe, exact label of a value: 1.5 -> '1.5', 0.25 -> '0.25'."""
    return repr(round(float(value), VALUE_DIGITS))


class CellStore:
    """The ``cells/`` folder of an ablation. Refuses a folder made by another sweep."""

    def __init__(self, out_dir: Path, sweep: dict):
        self.out_dir = Path(out_dir)
        self.folder = self.out_dir / "cells"
        marker = self.out_dir / "sweep.json"
        if marker.is_file():
            try:
                existing = json.loads(marker.read_text(encoding="utf-8"))
            except json.JSONDecodeError:
                raise DitaevalError(f"{marker} is corrupt; delete the folder or choose another "
                                    "--out") from None
            if existing != json.loads(dumps_json(sweep)):
                raise DitaevalError(f"{self.out_dir} holds an ablation made with other settings "
                                    "or checkpoints; choose another --out or delete it")
        else:
            atomic_write_json(marker, sweep)

    def path(self, cell: Cell) -> Path:
        return self.folder / f"{cell.name}.jsonl"

    def done(self, cell: Cell) -> bool:
        return self.path(cell).is_file()

    def load(self, cell: Cell) -> list[dict]:
        return read_jsonl(self.path(cell))

    def save(self, cell: Cell, records: list[dict]) -> None:
        text = "".join(json.dumps(r, sort_keys=True, ensure_ascii=False) + "\n" for r in records)
        atomic_write_text(self.path(cell), text)


def run_cells(store: CellStore, cells: list[Cell], episodes_per_cell: Callable[[Cell], int],
              evaluate: Callable[[Cell, Callable[[dict], None]], list[dict]],
              description: str) -> dict[str, list[dict]]:
    """Evaluate every unfinished cell (finished ones are read back), with a progress bar.

    evaluate(cell, on_record) returns the cell's records in episode-id order and calls
    on_record once per finished episode (it moves the bar).
    """
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    results: dict[str, list[dict]] = {}
    todo = [cell for cell in cells if not store.done(cell)]
    for cell in cells:
        if store.done(cell):
            results[cell.name] = store.load(cell)
    total = sum(episodes_per_cell(cell) for cell in todo)
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[cell]}"), TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, transient=False) as progress:
        task = progress.add_task(description, total=max(total, 1), cell="")
        if not todo:
            progress.update(task, completed=1, cell=f"{len(cells)} cells reused")
        for cell in todo:
            progress.update(task, cell=cell.name)
            records = evaluate(cell, lambda _record: progress.advance(task))
            store.save(cell, records)
            results[cell.name] = records
    return results
