"""The machinery shared by every ablation (``ablate_threshold``, ``ablate_box``, ``ablate_gamma``).

An ablation is a set of *cells* (one setting each) evaluated on the same episode specs,
so the comparisons are paired: the same episode, with the same random stream, under each
setting. A cell's episode records go to ``cells/<cell>.jsonl`` in the ablation folder,
written atomically when the cell is done; a rerun reuses finished cells, so an interrupted
sweep resumes where it stopped. ``sweep.json`` pins what the cells were made from (the
checkpoints' hashes, the episodes, the settings); a folder made for another sweep is refused.

Here: value parsing and labels, ``Cell``, ``CellStore``, ``run_cells``, the paired table
against a reference setting and its markdown / CSV, how often a decision was taken
(``decision_rates``), ``SweepSetup`` and ``SweepEpisodes`` (the world and episodes of a
sweep), checkpoint hashes and the figure helpers.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ditaeval.agents.registry import check_frame_features
from ditaeval.errors import DitaevalError
from ditaeval.evaluate.engines import LOCAL, Engine, run_tasks
from ditaeval.evaluate.metrics import LONG_EPISODE, group_metrics, outcome_frame
from ditaeval.evaluate.rollout import evaluate_episodes, record_line
from ditaeval.evaluate.run_folder import read_records
from ditaeval.evaluate.stats import holm_adjust, mcnemar_exact, paired_bootstrap
from ditaeval.io import (
    LOCK_FILE,
    SWEEP,
    atomic_write_json,
    atomic_write_text,
    check_output_folder,
    dumps_json,
    exclusive_folder,
    sha256_bytes,
    sha256_file,
)
from ditaeval.schema import read_json
from ditaeval.world.build import build_missing
from ditaeval.world.episodes import sample_episodes
from ditaeval.world.source import World

VALUE_DIGITS = 6
MAX_VALUES = 1000  # a longer sweep is a typo in STEP, not an experiment to run for days


# -- values -------------------------------------------------------------------------------------
def _range_values(text: str, name: str) -> list[float]:
    """``START:STOP:STEP`` (inclusive) -> floats; ValueError where it is not three numbers."""
    parts = [float(p) for p in text.split(":")]
    if len(parts) != 3:
        raise ValueError
    start, stop, step = parts
    if not all(math.isfinite(p) for p in parts):
        raise DitaevalError(f"{name} {text!r}: START, STOP and STEP must be finite numbers")
    if step <= 0 or stop < start:
        raise DitaevalError(f"{name} {text!r}: a range START:STOP:STEP needs STEP > 0 "
                            "and STOP >= START")
    count = int(math.floor((stop - start) / step + 1e-9)) + 1
    if count > MAX_VALUES:
        raise DitaevalError(f"{name} {text!r}: {count} values; a sweep takes at most "
                            f"{MAX_VALUES}, use a larger STEP")
    return [start + k * step for k in range(count)]


def _list_values(text: str, name: str) -> list[float]:
    """``1.0,1.25,1.5`` -> floats; ValueError where an entry is not a number."""
    entries = text.split(",")
    if len(entries) > 1 and not all(entry.strip() for entry in entries):
        raise DitaevalError(f"{name} {text!r}: an empty entry in the comma list; "
                            "give numbers separated by single commas, e.g. 1.0,1.5,2.0")
    values = [float(p) for p in entries if p.strip()]
    if len(values) > MAX_VALUES:
        raise DitaevalError(f"{name} {text!r}: {len(values)} values; a sweep takes at "
                            f"most {MAX_VALUES}")
    return values


def parse_values(text: str, name: str = "--values", bounds: tuple[float, float] | None = None) -> list[float]:
    """``"1.0:2.0:0.1"`` (inclusive range) or ``"1.0,1.25,1.5"`` -> sorted unique floats, each
    within ``bounds`` (low, high) when given."""
    text = text.strip()
    try:
        values = _range_values(text, name) if ":" in text else _list_values(text, name)
    except ValueError:
        raise DitaevalError(f"{name} {text!r}: give START:STOP:STEP or a comma list of "
                            "numbers, e.g. 1.0:2.0:0.1 or 1.0,1.5,2.0") from None
    values = sorted({round(v, VALUE_DIGITS) for v in values})
    if not values or not all(math.isfinite(v) for v in values):
        raise DitaevalError(f"{name} {text!r}: no finite values")
    if bounds is not None and not bounds[0] <= values[0] <= values[-1] <= bounds[1]:
        raise DitaevalError(f"{name} {text!r}: every value must lie in {bounds[0]:g} .. {bounds[1]:g}")
    return values


def with_reference(values: list[float], reference: float) -> list[float]:
    """The sweep's values, rounded, unique, sorted, with its reference value added."""
    return sorted({round(float(v), VALUE_DIGITS) for v in values} | {reference})


def value_label(value: float) -> str:
    """A file-name-safe, exact label of a value: 1.5 -> '1.5', 0.25 -> '0.25'."""
    return repr(round(float(value), VALUE_DIGITS))


# -- cells: resumable, atomic, one file per setting -------------------------------------------
@dataclass(frozen=True)
class Cell:
    """One setting of an ablation, evaluated on ``split``'s episodes. ``name`` is its file."""

    name: str
    split: str
    settings: dict


def cell_path(out_dir: Path, cell: Cell) -> Path:
    """Where an ablation folder keeps a finished cell's records: ``cells/<cell name>.jsonl``."""
    return Path(out_dir) / "cells" / f"{cell.name}.jsonl"


CELL_REMEDY = "delete the file to compute the cell again"


def read_cell(path: Path) -> list[dict]:
    """The checked episode records of a cell file (the schema of a run's episodes.jsonl)."""
    return read_records(path, remedy=CELL_REMEDY)


def episode_identity(record: dict) -> tuple:
    """What makes an episode record the one its cell planned: its id and its key."""
    return record["id"], record["key"]


def spec_identities(specs) -> list[tuple]:
    """The identities (``episode_identity``) of the records ``specs`` make, in order."""
    return [(spec.id, spec.key) for spec in specs]


def check_planned(path: Path, records: list[dict], planned: list[tuple],
                  identity: Callable[[dict], tuple] = episode_identity) -> list[dict]:
    """``records`` (read from ``path``) if they are those ``planned`` (their identities, in
    order), else one line naming the file and the first difference."""
    found = [identity(record) for record in records]
    if found != planned:
        if len(found) != len(planned):
            difference = f"holds {len(found)} records, the cell plans {len(planned)}"
        else:
            line = next(n for n, (a, b) in enumerate(zip(found, planned, strict=True), 1) if a != b)
            difference = f"line {line} is {found[line - 1]}, the cell plans {planned[line - 1]} there"
        raise DitaevalError(f"{path}: {difference}; {CELL_REMEDY}")
    return records


@contextlib.contextmanager
def ablation_folder(out: Path) -> Iterator[Path]:
    """Hold ``out`` as the one writer of an ablation while the block runs. A refusal (a
    ``DitaevalError``) before the block finished any cell removes every file and folder the
    block made, so nothing is left behind and the corrected command starts clean; an
    interruption keeps them (``--resume`` goes on from there)."""
    out = check_output_folder(out, SWEEP)
    before = set(out.rglob("*")) if out.is_dir() else set()
    with exclusive_folder(out, "ablation"):
        try:
            yield out
        except DitaevalError:
            made = set(out.rglob("*")) - before
            if not any(path.parent.name == "cells" and path.is_file() for path in made):
                for path in sorted(made, key=lambda p: len(p.parts), reverse=True):  # files before folders
                    if path.is_dir():
                        with contextlib.suppress(OSError):  # a folder something else wrote into stays
                            path.rmdir()
                    elif path.name != LOCK_FILE:  # exclusive_folder removes its own lock
                        path.unlink(missing_ok=True)
            raise


class CellStore:
    """The ``cells/`` folder of an ablation. Refuses a folder made by another sweep.

    ``reader(path)`` reads a cell file with its schema (by default ``read_cell``);
    ``identity(record)`` is what pairs a record with what its cell planned (by default
    ``episode_identity``).
    """

    def __init__(self, out_dir: Path, sweep: dict, reader: Callable[[Path], list[dict]] = read_cell,
                 identity: Callable[[dict], tuple] = episode_identity):
        self.out_dir = Path(out_dir)
        self.folder = self.out_dir / "cells"
        self.reader, self.identity = reader, identity
        marker = self.out_dir / "sweep.json"
        if marker.is_file():
            existing = read_json(marker, "a sweep record", "delete the folder or choose another --out")
            if existing != json.loads(dumps_json(sweep)):
                raise DitaevalError(f"{self.out_dir} holds an ablation made with other settings "
                                    "or checkpoints; choose another --out or delete it")
        else:
            atomic_write_json(marker, sweep)

    def path(self, cell: Cell) -> Path:
        return cell_path(self.out_dir, cell)

    def done(self, cell: Cell) -> bool:
        return self.path(cell).is_file()

    def load(self, cell: Cell, planned: list[tuple]) -> list[dict]:
        """A finished cell's checked records, which must be those ``planned``."""
        path = self.path(cell)
        return check_planned(path, self.reader(path), planned, self.identity)

    def save(self, cell: Cell, records: list[dict]) -> None:
        """The records as ``episodes.jsonl`` lines of ``ditaeval run`` (same bytes)."""
        atomic_write_text(self.path(cell), "".join(record_line(r) + "\n" for r in records))


def progress(*columns):
    """A rich progress display with these columns, on stderr."""
    from rich.console import Console
    from rich.progress import Progress

    return Progress(*columns, console=Console(stderr=True))


def run_cells(store: CellStore, cells: list[Cell], planned: Callable[[Cell], list[tuple]],
              evaluate: Callable[[Cell, Callable[[dict], None]], list[dict]],
              description: str, engine: Engine = LOCAL) -> dict[str, list[dict]]:
    """Evaluate every unfinished cell (finished ones are read back and checked against
    ``planned(cell)``, the identities of the records it must hold), with a progress bar,
    on ``engine`` (``engines.py``: here, or one Ray task per cell).

    evaluate(cell, on_record) returns the cell's records in episode-id order and calls
    on_record once per finished episode (it moves the bar).
    Each finished cell is saved at once, so an interrupted sweep keeps it.
    """
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    todo = [cell for cell in cells if not store.done(cell)]
    results = {cell.name: store.load(cell, planned(cell)) for cell in cells if store.done(cell)}
    total = sum(len(planned(cell)) for cell in todo)
    with progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[cell]}"), TimeElapsedColumn(),
                  TimeRemainingColumn()) as bar:
        task = bar.add_task(description, total=max(total, 1), cell="")
        if not todo:
            bar.update(task, completed=1, cell=f"{len(cells)} cells reused")
        elif engine.name != "local":
            bar.update(task, cell=f"{len(todo)} cells on {engine.name}")

        def finished(cell: Cell, records: list[dict]) -> None:
            store.save(cell, records)
            results[cell.name] = records

        run_tasks(engine, todo, evaluate, finished, on_record=lambda _record: bar.advance(task),
                  started=lambda cell: bar.update(task, cell=cell.name))
    return results


# -- paired tables ----------------------------------------------------------------------------
def none_to_nan(value) -> float:
    """A rounded metric as float: None (nothing to measure) -> NaN."""
    return float("nan") if value is None else float(value)


def _metric_columns(frame: pd.DataFrame, resamples: int, bootstrap_seed: int) -> dict:
    """n, SR and SPL with 95% intervals, over all episodes and those with L >= 5 (``_long``)."""
    row: dict = {}
    long = frame["optimal_length"].to_numpy() >= LONG_EPISODE
    for suffix, mask in (("", np.ones(len(frame), dtype=bool)), ("_long", long)):
        part = frame[mask]
        m = group_metrics(part["success"].to_numpy(), part["spl"].to_numpy(),
                          part["length"].to_numpy(), (part["ended_by"] == "done").to_numpy(),
                          part["scene"].to_numpy(), resamples, bootstrap_seed)
        row[f"n{suffix}"] = m["n"]
        for metric in ("sr", "spl"):
            row[f"{metric}{suffix}"] = none_to_nan(m[metric])
            row[f"{metric}{suffix}_low"] = none_to_nan(m[f"{metric}_ci"][0])
            row[f"{metric}{suffix}_high"] = none_to_nan(m[f"{metric}_ci"][1])
    return row


def paired_table(results: dict[str, list[dict]], reference: str, resamples: int = 2000,
                 bootstrap_seed: int = 0) -> pd.DataFrame:
    """One row per setting: SR and SPL (all, L >= 5) with 95% intervals, and the paired
    comparison with ``reference`` on the same episodes.

    results: setting label -> records of the same episodes (same ids, in id order).
    Columns: setting, n, sr, sr_low, sr_high, spl, spl_low, spl_high, n_long, sr_long, ...,
    d_sr, d_sr_low, d_sr_high, d_spl, d_spl_low, d_spl_high (B minus reference, paired
    scene-then-episode bootstrap), mcnemar_p (exact) and holm_p (Holm over the settings
    other than the reference; NaN on the reference row).
    """
    frames = {label: outcome_frame(records) for label, records in results.items()}
    base = frames[reference]
    rows = []
    for label, frame in frames.items():
        if frame["key"].tolist() != base["key"].tolist():
            raise DitaevalError(f"setting {label} ran other episodes than {reference}; "
                                "a paired comparison needs the same episodes")
        row = {"setting": label, **_metric_columns(frame, resamples, bootstrap_seed)}
        scenes = frame["scene"].to_numpy()
        for metric, column in (("sr", "success"), ("spl", "spl")):
            diff = paired_bootstrap(base[column].to_numpy(np.float64), frame[column].to_numpy(np.float64),
                                    scenes, resamples, bootstrap_seed)
            row[f"d_{metric}"], row[f"d_{metric}_low"], row[f"d_{metric}_high"] = (
                diff.difference, diff.low, diff.high)
        test = mcnemar_exact(base["success"].to_numpy(), frame["success"].to_numpy())
        row["ref_only"], row["setting_only"] = test.a_only, test.b_only
        row["mcnemar_p"] = float("nan") if label == reference else test.p_value
        rows.append(row)
    table = pd.DataFrame(rows)
    others = table["setting"] != reference
    table["holm_p"] = np.nan
    table.loc[others, "holm_p"] = holm_adjust(table.loc[others, "mcnemar_p"].to_numpy())
    return table


def pct(value: float) -> str:
    """A fraction as a percentage with one decimal; '-' for None or NaN."""
    return "-" if value is None or np.isnan(value) else f"{100 * value:.1f}"


def interval(low: float, high: float) -> str:
    """An interval of fractions as ``[low, high]`` in percent; '-' when undefined."""
    return "-" if np.isnan(low) else f"[{100 * low:.1f}, {100 * high:.1f}]"


def _p(value: float) -> str:
    return "-" if np.isnan(value) else f"{value:.3g}"


def table_markdown(table: pd.DataFrame, setting_name: str, reference: str,
                   extra: tuple[tuple[str, Callable[[dict], str]], ...] = ()) -> str:
    """A paired table as markdown: percentages with 95% intervals, n, tests vs reference.

    extra: (header, cell of a row) columns appended at the right.
    """
    header = [setting_name, "n", "SR", "SPL", "n (L>=5)", "SR (L>=5)", "SPL (L>=5)",
              f"ΔSR vs {reference}", f"ΔSPL vs {reference}", "McNemar p", "Holm p",
              *(name for name, _ in extra)]
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
    for row in table.to_dict("records"):
        mark = " (ref)" if row["setting"] == reference else ""
        cells = [f"{row['setting']}{mark}", str(row["n"]),
                 f"{pct(row['sr'])} {interval(row['sr_low'], row['sr_high'])}",
                 f"{pct(row['spl'])} {interval(row['spl_low'], row['spl_high'])}",
                 str(row["n_long"]),
                 f"{pct(row['sr_long'])} {interval(row['sr_long_low'], row['sr_long_high'])}",
                 f"{pct(row['spl_long'])} {interval(row['spl_long_low'], row['spl_long_high'])}",
                 f"{pct(row['d_sr'])} {interval(row['d_sr_low'], row['d_sr_high'])}",
                 f"{pct(row['d_spl'])} {interval(row['d_spl_low'], row['d_spl_high'])}",
                 _p(row["mcnemar_p"]), _p(row["holm_p"]), *(cell(row) for _, cell in extra)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def decision_rates(records: list[dict], decision: str = "fused") -> dict:
    """How often the steps of ``records`` took ``decision`` (``agents.base.DECISIONS``).

    steps: steps in all; ``<decision>``: steps that took it; ``<decision>_per_1000_steps``;
    ``<decision>_per_episode`` (for ``fused``, which ends the episode with Done: the share of
    episodes the fusion rule ended). NaN where there is nothing to count.
    """
    steps = sum(len(record["steps"]) for record in records)
    count = sum(step["decision"] == decision for record in records for step in record["steps"])
    return {"steps": steps, decision: count,
            f"{decision}_per_1000_steps": 1000.0 * count / steps if steps else float("nan"),
            f"{decision}_per_episode": count / len(records) if records else float("nan")}


def add_decision_rates(table: pd.DataFrame, results: dict[str, list[dict]],
                       decision: str = "fused") -> pd.DataFrame:
    """``table`` (a row per setting) with the ``decision_rates`` columns of each setting."""
    rates = pd.DataFrame([decision_rates(results[label], decision) for label in table["setting"]],
                         index=table.index)
    return pd.concat([table, rates], axis=1)


def per_thousand(value: float) -> str:
    """A rate per 1000 steps with one decimal; '-' for NaN."""
    return "-" if np.isnan(value) else f"{value:.1f}"


def write_table_csv(path: Path, table: pd.DataFrame) -> None:
    atomic_write_text(path, table.to_csv(index=False, float_format="%.6f", lineterminator="\n"))


def json_number(value):
    """A table cell as JSON: ints stay ints, floats rounded, NaN -> null."""
    if isinstance(value, int | np.integer):
        return int(value)
    value = float(value)
    return None if np.isnan(value) else round(value, VALUE_DIGITS)


# -- the shared setup of every ablation -------------------------------------------------------
@dataclass(frozen=True)
class SweepSetup:
    """World, episodes and statistics shared by every ablation (paired by construction).

    train_scenes / val_scenes / test_scenes: None = every scene of that split of the world.
    """

    per_scene: int = 25
    seed: int = 0
    data_dir: str | None = None
    world_seed: int = 0
    val_scenes: tuple[str, ...] | None = None
    test_scenes: tuple[str, ...] | None = None
    train_scenes: tuple[str, ...] | None = None
    batch_size: int = 256
    bootstrap_resamples: int = 2000
    bootstrap_seed: int = 0
    engine: Engine = LOCAL  # where the cells run; not part of what they are (sweep.json)


class SweepEpisodes:
    """The world of a sweep and the episode specs of each of its splits, sampled once."""

    def __init__(self, setup: SweepSetup, splits: tuple[str, ...], cache_dir: Path | None,
                 frame_features: bool):
        self.setup = setup
        self.world = World.open(setup.data_dir, cache_dir, setup.world_seed)
        self.names: dict[str, list[str]] = {}
        self.specs = {}
        for split in splits:
            names = self.scene_names(split, frame_features)
            self.names[split] = names
            self.specs[split] = sample_episodes(self.world, names, setup.per_scene, setup.seed)

    def scene_names(self, split: str, frame_features: bool) -> list[str]:
        """The scenes standing for ``split`` (the --SPLIT-scenes option, else the split)."""
        scenes = {"train": self.setup.train_scenes, "val": self.setup.val_scenes,
                  "test": self.setup.test_scenes}[split]
        if scenes:
            names = self.world.scene_names(None, list(scenes))
        else:
            try:
                names = self.world.scene_names(split)
            except DitaevalError:
                raise DitaevalError(f"{self.world.describe_short()} holds no scene of the {split} "
                                    f"split; name the scenes to use with --{split}-scenes") from None
        build_missing(self.world, names)  # on every core, before the first load
        if frame_features:
            check_frame_features("dita", self.world, names)
        return names

    def fingerprint(self) -> dict:
        """What the episodes are made of (for ``sweep.json``)."""
        every = sorted({name for names in self.names.values() for name in names})
        world = {k: v for k, v in self.world.describe(every).items() if k != "path"}
        hashes = {split: sha256_bytes("\n".join(json.dumps(s.to_json(), sort_keys=True)
                                                for s in specs).encode())
                  for split, specs in self.specs.items()}
        return {"world": world, "episode_specs_sha256": hashes,
                "per_scene": self.setup.per_scene, "seed": self.setup.seed}

    def evaluate(self, split: str, agent_factory: Callable[[int], object],
                 on_record: Callable[[dict], None]) -> list[dict]:
        """The records of ``split``'s episodes under the agent ``agent_factory(slots)``."""
        specs = self.specs[split]
        slots = max(1, min(self.setup.batch_size, len(specs)))
        return evaluate_episodes(self.world, specs, agent_factory(slots), slots, on_record)


def checkpoint_hashes(checkpoints: dict[str, Path]) -> dict[str, str]:
    """kind -> sha256 of each checkpoint file (for ``sweep.json``)."""
    return {kind: sha256_file(path) for kind, path in sorted(checkpoints.items())}


# -- figures ----------------------------------------------------------------------------------
def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def bars_figure(table: pd.DataFrame, xlabel: str, title: str):
    """SR and SPL per setting as bars with 95% intervals."""
    plt = pyplot()
    figure, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    x = np.arange(len(table))
    for axis, metric, name in ((axes[0], "sr", "success rate"), (axes[1], "spl", "SPL")):
        y, error = percent_with_errors(table, metric)
        axis.bar(x, y, yerr=error, capsize=4, color="tab:blue")
        axis.set_xticks(x, table["setting"].tolist(), rotation=15, fontsize=8)
        axis.set_xlabel(xlabel)
        axis.set_ylabel(f"{name} (%)")
        axis.set_title(f"{title}: {name}", fontsize=10)
    figure.tight_layout()
    return figure


def percent_with_errors(table: pd.DataFrame, metric: str) -> tuple[np.ndarray, list[np.ndarray]]:
    """``table[metric]`` in percent and the matplotlib ``yerr`` of its 95% interval."""
    y = table[metric].to_numpy() * 100
    return y, [y - table[f"{metric}_low"].to_numpy() * 100, table[f"{metric}_high"].to_numpy() * 100 - y]
