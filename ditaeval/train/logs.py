"""Training logs (JSONL, appended per update and fsynced) and the figures made from them.

Files under ``<out>/logs/``: ``train.jsonl`` (one line per update), ``judge.jsonl`` (one
line per judge update), ``val.jsonl`` (one line per validation); the same as CSV
(pandas), ``judge_loss.png`` (paper Fig. 5: loss smoothed with factor 0.8) and
``val_sr.png`` (paper Fig. 6: validation SR over training episodes).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ditaeval.io import append_line, atomic_write_bytes, atomic_write_text, read_jsonl

LOGS = ("train", "judge", "val")
SMOOTHING = 0.8  # paper Fig. 5


def log_dir(out: Path) -> Path:
    return Path(out) / "logs"


def _path(out: Path, name: str) -> Path:
    return log_dir(out) / f"{name}.jsonl"


def start(out: Path) -> None:
    log_dir(out).mkdir(parents=True, exist_ok=True)
    for name in LOGS:
        atomic_write_text(_path(out, name), "")


def truncate(out: Path, updates: int, judge_updates: int) -> None:
    """Drop what was logged after the resume point: the lines of updates after ``updates``,
    the judge's after its ``judge_updates``-th (a judge line carries the update before its
    own, so the update count alone would keep those of the update that was cut off)."""
    log_dir(out).mkdir(parents=True, exist_ok=True)
    for name in LOGS:
        path = _path(out, name)
        records = read_jsonl(path) if path.is_file() else []
        if name == "judge":
            kept = [r for r in records if r["judge_update"] <= judge_updates]
        else:
            kept = [r for r in records if r["update"] <= updates]
        atomic_write_text(path, "".join(_line(r) + "\n" for r in kept))


def _line(record: dict) -> str:
    return json.dumps(record, sort_keys=True, separators=(",", ":"))


def train_line(out: Path, record: dict) -> None:
    append_line(_path(out, "train"), _line(record))


def judge_line(out: Path, record: dict) -> None:
    append_line(_path(out, "judge"), _line(record))


def val_line(out: Path, record: dict) -> None:
    append_line(_path(out, "val"), _line(record))


def read(out: Path, name: str) -> list[dict]:
    path = _path(out, name)
    return read_jsonl(path) if path.is_file() else []


def smooth(values: Sequence[float], factor: float = SMOOTHING) -> np.ndarray:
    """Exponential moving average as TensorBoard draws it: s_t = f s_(t-1) + (1 - f) x_t,
    debiased so the first points are not pulled to zero."""
    values = np.asarray(values, dtype=np.float64)
    out = np.empty_like(values)
    running = 0.0
    for index, value in enumerate(values):
        running = factor * running + (1.0 - factor) * value
        out[index] = running / (1.0 - factor ** (index + 1))
    return out


def _save_figure(figure, path: Path) -> None:
    import io

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=120, metadata={"Software": None})
    atomic_write_bytes(path, buffer.getvalue())


def write_tables_and_figures(out: Path) -> None:
    """CSV copies of the logs and the two figures (rewritten at every checkpoint)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    folder = log_dir(out)
    for name in LOGS:
        records = read(out, name)
        atomic_write_text(folder / f"{name}.csv", pd.DataFrame(records).to_csv(index=False))
    judge = read(out, "judge")
    if judge:
        figure, axis = plt.subplots(figsize=(6, 3.5))
        x = [r["judge_update"] for r in judge]
        loss = [r["loss"] for r in judge]
        axis.plot(x, loss, color="0.8", linewidth=0.8, label="loss")
        axis.plot(x, smooth(loss), color="C0", label=f"smoothed ({SMOOTHING})")
        axis.set_xlabel("judge update (64 samples each)")
        axis.set_ylabel("focal loss")
        axis.set_title("Judge training loss")
        axis.legend()
        figure.tight_layout()
        _save_figure(figure, folder / "judge_loss.png")
        plt.close(figure)
    plot_validation([out], folder / "val_sr.png")


def validation_curves(runs: Sequence[Path], offsets: Sequence[int] | None = None
                      ) -> list[tuple[list[int], list[float]]]:
    """Per run (its ``logs/val.jsonl``): training episodes and validation SR of each
    validation; ``offsets``: episodes trained before each run (a continuation's
    ``--init-from`` checkpoint), added to its episodes so it lines up where it started."""
    curves = []
    for index, run in enumerate(runs):
        records = read(Path(run), "val")
        offset = offsets[index] if offsets else 0
        curves.append(([offset + r["episodes"] for r in records], [r["sr"] for r in records]))
    return curves


def plot_validation(runs: Sequence[Path], path: Path, labels: Sequence[str] | None = None,
                    offsets: Sequence[int] | None = None) -> None:
    """Validation SR over training episodes, one line per run (e.g. per seed; Fig. 6);
    ``offsets`` as ``validation_curves``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 3.5))
    drawn = False
    for index, (episodes, sr) in enumerate(validation_curves(runs, offsets)):
        if not episodes:
            continue
        label = labels[index] if labels else Path(runs[index]).name
        axis.plot(episodes, sr, marker="o", markersize=3, label=label)
        drawn = True
    if not drawn:
        plt.close(figure)
        return
    axis.set_xlabel("training episodes")
    axis.set_ylabel("validation SR")
    axis.set_ylim(0, 1)
    axis.set_title("Validation success rate")
    axis.legend()
    figure.tight_layout()
    _save_figure(figure, Path(path))
    plt.close(figure)
