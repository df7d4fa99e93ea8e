"""``ditaeval sweep train``: the same training once per seed, each seed a cell of a sweep.

The cells run on the sweep engines of ``evaluate/engines.py`` (here in turn, or one Ray
task per seed) and are stored by ``evaluate/cells.CellStore``: ``cells/seed=K.jsonl`` holds
the seed's summary once its training finished, ``seed-K/`` its checkpoints and logs. A rerun
skips finished seeds, resumes a seed stopped mid-way from its ``resume.pt`` and restarts
one stopped before its first save. On the local engine SIGTERM or Ctrl-C stops the seed in
training as it stops ``ditaeval train`` (after its update, with its state saved).
``train_sweep.md`` / ``.csv``: best and last validation SR per seed, with the mean over
seeds and its 95% t-interval.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from ditaeval.errors import DitaevalError
from ditaeval.evaluate.cells import Cell, CellStore, run_cells
from ditaeval.evaluate.engines import LOCAL, Engine
from ditaeval.io import SWEEP, atomic_write_text, check_output_folder, read_jsonl
from ditaeval.schema import COUNT, FRACTION, INT, OBJECT, TEXT, field_problem, is_fraction, read_json
from ditaeval.train.resume import RESUME_FILE
from ditaeval.train.state import TrainOptions
from ditaeval.train.stopping import Stopped

STOPPED_REMEDY = "what is trained is saved: rerun the same command to go on"


def seed_folder(out: Path, seed: int) -> Path:
    return Path(out) / f"seed-{seed}"


TRAINING_FIELDS = {"best_val_sr": FRACTION, "best_episodes": COUNT, "training": OBJECT, "steps": OBJECT}
STEPS_FIELDS = {"episodes": COUNT, "env_steps": COUNT, "updates": COUNT}
SUMMARY_CHECKS = {"seed": INT, "best_val_sr": FRACTION, "best_episodes": COUNT, "last_val_sr": FRACTION,
                  "episodes": COUNT, "env_steps": COUNT, "updates": COUNT}
SUMMARY_FIELDS = tuple(SUMMARY_CHECKS)  # the columns of train_sweep.csv


def finished_training(folder: Path, agent: str, seed: int) -> dict:
    """The checked ``training.json`` of a finished training of ``agent`` with ``seed``;
    another agent's or seed's training there is refused (one line)."""
    remedy = f"delete {folder} to train the seed again"
    record = read_json(folder / "training.json", "a training record", remedy, TRAINING_FIELDS)
    problem = (field_problem(record["steps"], STEPS_FIELDS, "steps.")
               or field_problem(record["training"], {"agent": TEXT, "seed": INT}, "training."))
    if problem is not None:
        raise DitaevalError(f"{folder / 'training.json'}: not a training record (it {problem}); {remedy}")
    made = (record["training"]["agent"], record["training"]["seed"])
    if made != (agent, seed):
        raise DitaevalError(f"{folder}: holds a training of {made[0]} with seed {made[1]}, this sweep "
                            f"trains {agent} with seed {seed}; move it away or {remedy}")
    return record


def train_seed(options: TrainOptions, stop_requested: Callable[[], str | None] | None = None) -> dict:
    """Train (or resume) one seed into ``options.out`` and return its summary (no wall time,
    so the summary is the same on every engine and machine). ``stop_requested``: as
    ``train``'s (a request stops the training after its update, with its state saved)."""
    from ditaeval.train.trainer import train

    folder = Path(options.out)
    if not (folder / "training.json").is_file():
        train(replace(options, resume=(folder / RESUME_FILE).is_file()), stop_requested=stop_requested)
    record = finished_training(folder, options.agent, options.seed)
    validations = read_jsonl(folder / "logs" / "val.jsonl")
    if not validations or not is_fraction(validations[-1].get("sr")):
        raise DitaevalError(f"{folder / 'logs' / 'val.jsonl'}: no validation record with an SR; delete "
                            f"{folder} to train the seed again")
    return {"seed": options.seed, "best_val_sr": record["best_val_sr"], "best_episodes": record["best_episodes"],
            "last_val_sr": validations[-1]["sr"], "episodes": record["steps"]["episodes"],
            "env_steps": record["steps"]["env_steps"], "updates": record["steps"]["updates"]}


def read_seed_cell(path: Path) -> list[dict]:
    """The checked seed summaries of a ``cells/seed=K.jsonl``."""
    remedy = "delete the file to read the seed's training again"
    records = read_jsonl(path)
    for number, record in enumerate(records, start=1):
        problem = (field_problem(record, SUMMARY_CHECKS) if isinstance(record, dict)
                   else "is not a JSON object")
        if problem is not None:
            raise DitaevalError(f"{path}: line {number}: not a seed summary (it {problem}); {remedy}")
    return records


def seed_sweep(base: TrainOptions, seeds: list[int], out: Path, command_for: Callable[[int, Path], str],
               engine: Engine = LOCAL, stop_requested: Callable[[], str | None] | None = None) -> pd.DataFrame:
    """Train ``base`` once per seed (``base.seed``, ``base.out`` and ``base.command`` are
    replaced; ``command_for(seed, folder)`` is the single-training command each records);
    write ``train_sweep.md`` / ``.csv`` under ``out`` and return the per-seed table.

    ``stop_requested`` (the local engine only: a Ray task is another process): a request
    stops the seed in training after its update, with its state saved, and raises
    ``Stopped``; the same sweep run again goes on from there."""
    if stop_requested is not None and engine.name != "local":
        raise ValueError("stop_requested applies to the local engine only")
    check_output_folder(out, SWEEP)  # not into a run's or a training's folder
    store = CellStore(out, {"sweep": "train", "agent": base.agent, "box_rule": base.box,
                            "config": base.config.to_json(), "data_dir": str(base.data_dir or ""),
                            "world_seed": base.world_seed, "train_scenes": base.train_scenes,
                            "val_scenes": base.val_scenes},
                      reader=read_seed_cell, identity=lambda summary: (summary["seed"],))
    cells = [Cell(f"seed={seed}", "train", {"seed": seed}) for seed in seeds]

    def evaluate(cell: Cell, on_record) -> list[dict]:
        seed = cell.settings["seed"]
        folder = seed_folder(out, seed)
        asked = stop_requested() if stop_requested is not None else None
        if asked is not None:  # asked between seeds, or in the last update of the one before
            raise Stopped(f"stopped by {asked} before seed {seed}", asked, STOPPED_REMEDY)
        try:
            summary = train_seed(replace(base, seed=seed, out=folder, command=command_for(seed, folder)),
                                 stop_requested)
        except Stopped as stop:
            raise Stopped(f"seed {seed} {stop.where}", stop.signal_name, STOPPED_REMEDY) from None
        on_record(summary)
        return [summary]

    results = run_cells(store, cells, lambda cell: [(cell.settings["seed"],)], evaluate,
                        f"train {base.agent} x {len(seeds)} seeds", engine=engine)
    table = pd.DataFrame([results[cell.name][0] for cell in cells], columns=list(SUMMARY_FIELDS))
    write_sweep_tables(table, base, out)
    return table


def mean_interval(values: np.ndarray) -> tuple[float, float, float]:
    """Mean and 95% t-interval over seeds (NaN interval below two seeds)."""
    values = np.asarray(values, dtype=np.float64)
    mean = float(values.mean())
    if len(values) < 2:
        return mean, math.nan, math.nan
    if np.all(values == values[0]):  # no spread: the t-interval is the point itself
        return mean, mean, mean
    low, high = stats.t.interval(0.95, len(values) - 1, loc=mean, scale=stats.sem(values))
    return mean, float(low), float(high)


def write_sweep_tables(table: pd.DataFrame, base: TrainOptions, out: Path) -> None:
    table.to_csv(Path(out) / "train_sweep.csv", index=False, float_format="%.6g")
    lines = [f"# {base.agent}, preset {base.config.preset}: {len(table)} training seeds", "",
             "Validation SR (percent) of each seed's training; the mean over seeds with its 95% "
             "t-interval.", "", "| seed | best val SR | at episodes | last val SR | episodes | env steps |",
             "|---:|---:|---:|---:|---:|---:|"]
    for row in table.itertuples():
        lines.append(f"| {row.seed} | {100 * row.best_val_sr:.1f} | {row.best_episodes} | "
                     f"{100 * row.last_val_sr:.1f} | {row.episodes} | {row.env_steps} |")
    for column, label in (("best_val_sr", "best"), ("last_val_sr", "last")):
        mean, low, high = mean_interval(table[column].to_numpy())
        bounds = "" if math.isnan(low) else f" [{100 * low:.1f}, {100 * high:.1f}]"
        lines.append(f"\nMean {label} val SR: {100 * mean:.1f}{bounds} over {len(table)} seeds.")
    atomic_write_text(Path(out) / "train_sweep.md", "\n".join(lines) + "\n")
