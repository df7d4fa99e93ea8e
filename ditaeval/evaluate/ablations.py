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
MAX_VALUES = 1000  # a longer sweep is a typo in STEP, not an experiment to run for days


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
            if not all(math.isfinite(p) for p in parts):
                raise DitaevalError(f"{name} {text!r}: START, STOP and STEP must be finite numbers")
            if step <= 0 or stop < start:
                raise DitaevalError(f"{name} {text!r}: a range START:STOP:STEP needs STEP > 0 "
                                    "and STOP >= START")
            count = int(math.floor((stop - start) / step + 1e-9)) + 1
            if count > MAX_VALUES:
                raise DitaevalError(f"{name} {text!r}: {count} values; a sweep takes at most "
                                    f"{MAX_VALUES}, use a larger STEP")
            values = [start + k * step for k in range(count)]
        else:
            entries = text.split(",")
            if len(entries) > 1 and not all(entry.strip() for entry in entries):
                raise DitaevalError(f"{name} {text!r}: an empty entry in the comma list; "
                                    "give numbers separated by single commas, e.g. 1.0,1.5,2.0")
            values = [float(p) for p in entries if p.strip()]
            if len(values) > MAX_VALUES:
                raise DitaevalError(f"{name} {text!r}: {len(values)} values; a sweep takes at "
                                    f"most {MAX_VALUES}")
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
        """The records as ``episodes.jsonl`` lines of ``ditaeval run`` (same bytes)."""
        from ditaeval.evaluate.runner import record_line

        atomic_write_text(self.path(cell), "".join(record_line(r) + "\n" for r in records))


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
            if len(results[cell.name]) != episodes_per_cell(cell):
                raise DitaevalError(f"{store.path(cell)} holds {len(results[cell.name])} episodes, "
                                    f"the cell has {episodes_per_cell(cell)}; delete the file to "
                                    "recompute it")
    total = sum(episodes_per_cell(cell) for cell in todo)
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[cell]}"), TimeElapsedColumn(), TimeRemainingColumn())
    from rich.console import Console

    with Progress(*columns, console=Console(stderr=True), transient=False) as progress:
        task = progress.add_task(description, total=max(total, 1), cell="")
        if not todo:
            progress.update(task, completed=1, cell=f"{len(cells)} cells reused")
        for cell in todo:
            progress.update(task, cell=cell.name)
            records = evaluate(cell, lambda _record: progress.advance(task))
            store.save(cell, records)
            results[cell.name] = records
    return results


# -- paired tables ----------------------------------------------------------------------------
def _fraction(value) -> float:
    return float("nan") if value is None else float(value)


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
    from ditaeval.evaluate.metrics import LONG_EPISODE, group_metrics, outcome_frame
    from ditaeval.evaluate.stats import mcnemar_exact, paired_bootstrap

    frames = {label: outcome_frame(records) for label, records in results.items()}
    base = frames[reference]
    rows = []
    for label, frame in frames.items():
        if frame["key"].tolist() != base["key"].tolist():
            raise DitaevalError(f"setting {label} ran other episodes than {reference}; "
                                "a paired comparison needs the same episodes")
        row: dict = {"setting": label}
        long = frame["optimal_length"].to_numpy() >= LONG_EPISODE
        for suffix, mask in (("", np.ones(len(frame), dtype=bool)), ("_long", long)):
            part = frame[mask]
            m = group_metrics(part["success"].to_numpy(), part["spl"].to_numpy(),
                              part["length"].to_numpy(), (part["ended_by"] == "done").to_numpy(),
                              part["scene"].to_numpy(), resamples, bootstrap_seed)
            row[f"n{suffix}"] = m["n"]
            for metric in ("sr", "spl"):
                row[f"{metric}{suffix}"] = _fraction(m[metric])
                row[f"{metric}{suffix}_low"] = _fraction(m[f"{metric}_ci"][0])
                row[f"{metric}{suffix}_high"] = _fraction(m[f"{metric}_ci"][1])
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


def _pct(value: float) -> str:
    return "-" if value is None or np.isnan(value) else f"{100 * value:.1f}"


def _interval(low: float, high: float) -> str:
    return "-" if np.isnan(low) else f"[{100 * low:.1f}, {100 * high:.1f}]"


def _p(value: float) -> str:
    return "-" if np.isnan(value) else f"{value:.3g}"


def table_markdown(table: pd.DataFrame, setting_name: str, reference: str) -> str:
    """A paired table as markdown: percentages with 95% intervals, n, tests vs reference."""
    header = [setting_name, "n", "SR", "SPL", "n (L>=5)", "SR (L>=5)", "SPL (L>=5)",
              f"ΔSR vs {reference}", f"ΔSPL vs {reference}", "McNemar p", "Holm p"]
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
    for row in table.to_dict("records"):
        mark = " (ref)" if row["setting"] == reference else ""
        cells = [f"{row['setting']}{mark}", str(row["n"]),
                 f"{_pct(row['sr'])} {_interval(row['sr_low'], row['sr_high'])}",
                 f"{_pct(row['spl'])} {_interval(row['spl_low'], row['spl_high'])}",
                 str(row["n_long"]),
                 f"{_pct(row['sr_long'])} {_interval(row['sr_long_low'], row['sr_long_high'])}",
                 f"{_pct(row['spl_long'])} {_interval(row['spl_long_low'], row['spl_long_high'])}",
                 f"{_pct(row['d_sr'])} {_interval(row['d_sr_low'], row['d_sr_high'])}",
                 f"{_pct(row['d_spl'])} {_interval(row['d_spl_low'], row['d_spl_high'])}",
                 _p(row["mcnemar_p"]), _p(row["holm_p"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_table_csv(path: Path, table: pd.DataFrame) -> None:
    atomic_write_text(path, table.to_csv(index=False, float_format="%.6f", lineterminator="\n"))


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


class Episodes:
    """The world and the episode specs of each split of a sweep, loaded once."""

    def __init__(self, setup: SweepSetup, splits: tuple[str, ...], cache_dir: Path | None,
                 frame_features: bool):
        from ditaeval.world.episodes import sample_episodes
        from ditaeval.world.source import World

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
        from ditaeval.evaluate.runner import check_frame_features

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
        if frame_features:
            check_frame_features("dita", self.world, names)
        return names

    def fingerprint(self) -> dict:
        """What the episodes are made of (for ``sweep.json``)."""
        from ditaeval.io import sha256_bytes

        every = sorted({name for names in self.names.values() for name in names})
        world = {k: v for k, v in self.world.describe(every).items() if k != "path"}
        hashes = {split: sha256_bytes("\n".join(json.dumps(s.to_json(), sort_keys=True)
                                                for s in specs).encode())
                  for split, specs in self.specs.items()}
        return {"world": world, "episode_specs_sha256": hashes,
                "per_scene": self.setup.per_scene, "seed": self.setup.seed}

    def evaluate(self, split: str, agent_factory: Callable[[int], object],
                 on_record: Callable[[dict], None]) -> list[dict]:
        from ditaeval.evaluate.runner import evaluate_episodes

        specs = self.specs[split]
        slots = max(1, min(self.setup.batch_size, len(specs)))
        return evaluate_episodes(self.world, specs, agent_factory(slots), slots, on_record)


def checkpoint_hashes(checkpoints: dict[str, Path]) -> dict[str, str]:
    from ditaeval.io import sha256_file

    return {kind: sha256_file(path) for kind, path in sorted(checkpoints.items())}


# -- threshold ----------------------------------------------------------------------------------
def threshold_ablation(values: list[float], setup: SweepSetup, out: Path, policy: Path | None = None,
                       judge: Path | None = None, cache_dir: Path | None = None) -> dict:
    """Sweep DITA's fusion threshold (paper eq. 2) on the same val and test episodes.

    Each value is one cell per split; 1.5 is always evaluated (the reference of the paired
    tests). The best value is chosen on val (highest SR, then SPL, then nearest 1.5) and
    reported on test. Writes threshold.md, threshold.csv, threshold.json, threshold.png.
    Returns the content of threshold.json.
    """
    from ditaeval.evaluate.runner import make_agent, resolve_checkpoints

    checkpoints = resolve_checkpoints("dita", policy, judge)
    values = sorted({round(float(v), VALUE_DIGITS) for v in values} | {REFERENCE_THRESHOLD})
    episodes = Episodes(setup, ("val", "test"), cache_dir, frame_features=True)
    store = CellStore(out, {"ablation": "threshold", "agent": "dita",
                            "checkpoint_sha256": checkpoint_hashes(checkpoints),
                            **episodes.fingerprint()})
    cells = [Cell(f"{split}-threshold={value_label(v)}", split, {"threshold": v})
             for split in ("val", "test") for v in values]

    def evaluate(cell: Cell, on_record):
        threshold = cell.settings["threshold"]
        return episodes.evaluate(cell.split, lambda slots: make_agent("dita", slots, checkpoints,
                                                                       threshold), on_record)

    results = run_cells(store, cells, lambda cell: len(episodes.specs[cell.split]), evaluate,
                        "threshold sweep")
    reference = value_label(REFERENCE_THRESHOLD)
    tables = {}
    for split in ("val", "test"):
        by_value = {value_label(v): results[f"{split}-threshold={value_label(v)}"] for v in values}
        table = paired_table(by_value, reference, setup.bootstrap_resamples, setup.bootstrap_seed)
        table.insert(0, "split", split)
        table.insert(1, "threshold", values)
        tables[split] = table
    best = choose_best(tables["val"].rename(columns={"threshold": "value"}))
    test_best = tables["test"][tables["test"]["threshold"] == best].iloc[0]
    test_ref = tables["test"][tables["test"]["threshold"] == REFERENCE_THRESHOLD].iloc[0]
    combined = pd.concat([tables["val"], tables["test"]], ignore_index=True)
    report = {
        "ablation": "threshold", "values": values, "reference": REFERENCE_THRESHOLD,
        "best_on_val": best,
        "test_at_best": {k: _json_number(test_best[k]) for k in ("n", "sr", "sr_low", "sr_high",
                                                                "spl", "spl_low", "spl_high",
                                                                "d_sr", "mcnemar_p", "holm_p")},
        "test_at_reference": {k: _json_number(test_ref[k]) for k in ("n", "sr", "sr_low", "sr_high",
                                                                    "spl", "spl_low", "spl_high")},
        "episodes": {split: len(specs) for split, specs in episodes.specs.items()},
        "checkpoints": {kind: str(path) for kind, path in checkpoints.items()},
    }
    out = Path(out)
    write_table_csv(out / "threshold.csv", combined)
    atomic_write_json(out / "threshold.json", report)
    from ditaeval.evaluate.failures import save_figure

    save_figure(threshold_figure(tables, best), out / "threshold.png")
    atomic_write_text(out / "threshold.md", threshold_markdown(tables, report))
    return report


def _json_number(value):
    """A table cell as JSON: ints stay ints, floats rounded, NaN -> null."""
    if isinstance(value, int | np.integer):
        return int(value)
    value = float(value)
    return None if np.isnan(value) else round(value, VALUE_DIGITS)


def threshold_markdown(tables: dict[str, pd.DataFrame], report: dict) -> str:
    best = report["best_on_val"]
    at_best, at_ref = report["test_at_best"], report["test_at_reference"]
    lines = ["# Ablation: DITA's fusion threshold (paper eq. 2)", "",
             "Done is forced when the target is detected and p_d + p_lambda >= threshold. "
             "Every threshold runs the same episodes with the same random streams, so the "
             "comparisons with 1.5 are paired: McNemar's exact test on success (Holm-corrected "
             "over the thresholds), paired scene-then-episode bootstrap for the differences. "
             "Percent, 95% intervals (SR: Wilson; SPL: bootstrap over scenes, then episodes).", "",
             f"**Chosen on val: threshold {best:g}.** On test it gives SR {_pct(at_best['sr'])} "
             f"{_interval(_nan(at_best['sr_low']), _nan(at_best['sr_high']))}, "
             f"SPL {_pct(at_best['spl'])} {_interval(_nan(at_best['spl_low']), _nan(at_best['spl_high']))}"
             f" (n={at_best['n']}); at 1.5: SR {_pct(at_ref['sr'])}, SPL {_pct(at_ref['spl'])}.", ""]
    for split, table in tables.items():
        lines += [f"## {split}", "", table_markdown(table.assign(setting=table["threshold"].map(
            value_label)), "threshold", value_label(REFERENCE_THRESHOLD)), ""]
    lines += ["![SR and SPL against the threshold](threshold.png)", ""]
    return "\n".join(lines)


def _nan(value) -> float:
    return float("nan") if value is None else float(value)


def threshold_figure(tables: dict[str, pd.DataFrame], best: float):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for axis, metric, title in ((axes[0], "sr", "success rate"), (axes[1], "spl", "SPL")):
        for split, table in tables.items():
            x = table["threshold"].to_numpy()
            y = table[metric].to_numpy() * 100
            low = y - table[f"{metric}_low"].to_numpy() * 100
            high = table[f"{metric}_high"].to_numpy() * 100 - y
            axis.errorbar(x, y, yerr=[low, high], marker="o", capsize=3, label=split)
        axis.axvline(REFERENCE_THRESHOLD, color="grey", linestyle=":", label="1.5 (paper)")
        axis.axvline(best, color="black", linestyle="--", label=f"best on val ({best:g})")
        axis.set_xlabel("fusion threshold")
        axis.set_ylabel(f"{title} (%)")
        axis.set_title(f"{title} vs threshold (95% intervals)")
        axis.legend(fontsize=8)
    figure.tight_layout()
    return figure


# -- box rule -----------------------------------------------------------------------------------
BOX_ROLES = ("largest", "mean")


def box_agent(agent: str, slots: int, policy_path: Path, eval_rule: str, judge_path: Path | None,
              threshold: float = REFERENCE_THRESHOLD):
    """``agent`` (mjolnir-o or dita) whose *policy* encoder uses ``eval_rule``; a dita judge
    keeps the box rule it was trained with, so only the policy's input changes."""
    from ditaeval.agents.agents import DitaAgent, PolicyAgent
    from ditaeval.agents.checkpoints import load_judge, load_policy
    from ditaeval.agents.embeddings import embedding_hash
    from ditaeval.agents.encoding import ObservationEncoder

    policy = load_policy(policy_path)
    encoder = ObservationEncoder(policy.embeddings, eval_rule)
    if agent == "mjolnir-o":
        return PolicyAgent(slots, policy.model, encoder)
    judge = load_judge(judge_path, embedding_sha256=embedding_hash(policy.embeddings))
    judge_encoder = ObservationEncoder(policy.embeddings, judge.metadata["box_rule"])
    return DitaAgent(slots, policy.model, encoder, judge.model, judge_encoder, threshold)


def box_ablation(setup: SweepSetup, out: Path, policy_largest: Path | None = None,
                 policy_mean: Path | None = None, agent: str = "mjolnir-o", judge: Path | None = None,
                 cache_dir: Path | None = None) -> dict:
    """Largest vs mean box, as trained and swapped at evaluation, on the same test episodes.

    policy_largest / policy_mean: policies trained with each rule (default: the shipped
    checkpoints/dita and checkpoints/mjolnir-o policies); each must record its rule.
    Four cells: (trained rule, evaluation rule). The reference of the paired tests is
    the largest-box policy as trained. Writes box.md, box.csv, box.json, box.png.
    """
    from ditaeval.agents.checkpoints import load_policy
    from ditaeval.evaluate.runner import resolve_checkpoints

    if agent not in ("mjolnir-o", "dita"):
        raise DitaevalError(f"--agent {agent!r}: the box ablation runs mjolnir-o (policy alone) "
                            "or dita (policy + judge)")
    policies = {"largest": policy_largest or resolve_checkpoints("dita")["policy"],
                "mean": policy_mean or resolve_checkpoints("mjolnir-o")["policy"]}
    for rule, path in policies.items():
        recorded = load_policy(path).box_rule
        if recorded != rule:
            raise DitaevalError(f"{path}: trained with the {recorded} box, given as the {rule}-box "
                                f"policy; pass it as --policy-{recorded}")
    checkpoints = {f"policy_{rule}": Path(path) for rule, path in policies.items()}
    if agent == "dita":
        checkpoints["judge"] = Path(judge) if judge else resolve_checkpoints("dita")["judge"]
    episodes = Episodes(setup, ("test",), cache_dir, frame_features=agent == "dita")
    store = CellStore(out, {"ablation": "box", "agent": agent,
                            "checkpoint_sha256": checkpoint_hashes(checkpoints),
                            **episodes.fingerprint()})
    combos = [(trained, evaluated) for trained in BOX_ROLES for evaluated in BOX_ROLES]
    cells = [Cell(f"test-trained={t}-eval={e}", "test", {"trained": t, "evaluated": e})
             for t, e in combos]

    def evaluate(cell: Cell, on_record):
        path = policies[cell.settings["trained"]]
        return episodes.evaluate("test", lambda slots: box_agent(
            agent, slots, path, cell.settings["evaluated"], checkpoints.get("judge")), on_record)

    results = run_cells(store, cells, lambda cell: len(episodes.specs["test"]), evaluate, "box ablation")
    labels = {cell.name: f"{cell.settings['trained']} / {cell.settings['evaluated']}" for cell in cells}
    table = paired_table({labels[c.name]: results[c.name] for c in cells}, "largest / largest",
                         setup.bootstrap_resamples, setup.bootstrap_seed)
    table.insert(1, "trained", [t for t, _ in combos])
    table.insert(2, "evaluated", [e for _, e in combos])
    table.insert(3, "use", ["as trained" if t == e else "swapped" for t, e in combos])
    out = Path(out)
    write_table_csv(out / "box.csv", table)
    report = {"ablation": "box", "agent": agent, "episodes": len(episodes.specs["test"]),
              "checkpoints": {k: str(v) for k, v in checkpoints.items()},
              "rows": [{k: row[k] if isinstance(row[k], str) else _json_number(row[k])
                        for k in ("setting", "use", "n", "sr", "sr_low", "sr_high", "spl", "spl_low",
                                  "spl_high", "d_sr", "mcnemar_p", "holm_p")}
                       for row in table.to_dict("records")]}
    atomic_write_json(out / "box.json", report)
    from ditaeval.evaluate.failures import save_figure

    save_figure(bars_figure(table, "policy trained with / box at evaluation",
                            "box rule: as trained and swapped"), out / "box.png")
    atomic_write_text(out / "box.md", "\n".join([
        f"# Ablation: largest vs mean box ({agent})", "",
        "Rows: the box rule the policy was trained with / the rule its encoder uses at "
        "evaluation; `swapped` rows use the other rule than in training. `mean / largest` is "
        "the mismatch of the original release (DITA's encoder with largest boxes running "
        "MJOLNIR-o weights trained with mean boxes). Same episodes and "
        "random streams in every row; tests against the largest-box policy as trained "
        "(McNemar exact, Holm-corrected; paired bootstrap differences). Percent, 95% intervals.",
        "", table_markdown(table.assign(setting=[f"{s} ({u})" for s, u in zip(
            table["setting"], table["use"], strict=True)]), "trained / evaluated",
            "largest / largest (as trained)"), "![box ablation](box.png)", ""]))
    return report


def bars_figure(table: pd.DataFrame, xlabel: str, title: str):
    """SR and SPL per setting as bars with 95% intervals."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    x = np.arange(len(table))
    for axis, metric, name in ((axes[0], "sr", "success rate"), (axes[1], "spl", "SPL")):
        y = table[metric].to_numpy() * 100
        error = [y - table[f"{metric}_low"].to_numpy() * 100, table[f"{metric}_high"].to_numpy() * 100 - y]
        axis.bar(x, y, yerr=error, capsize=4, color="tab:blue")
        axis.set_xticks(x, table["setting"].tolist(), rotation=15, fontsize=8)
        axis.set_xlabel(xlabel)
        axis.set_ylabel(f"{name} (%)")
        axis.set_title(f"{title}: {name}", fontsize=10)
    figure.tight_layout()
    return figure


# -- focal gamma of the judge -------------------------------------------------------------------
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

    def collect_settings(self) -> dict:
        """What the cached effective states depend on."""
        return {"collect_per_scene": self.collect_per_scene, "collect_max_steps": self.collect_max_steps}

    def judge_settings(self) -> dict:
        """What a trained judge depends on besides gamma and the states."""
        return {"epochs": self.epochs, "batch": self.batch, "learning_rate": self.learning_rate,
                "seed": self.seed}

    def judge_key(self) -> str:
        """8 hex digits naming the judge settings: other settings, other judges and cells."""
        from ditaeval.io import sha256_bytes

        return sha256_bytes(dumps_json(self.judge_settings()).encode())[:8]


def collect_effective_states(episodes_world, names: list[str], policy_path: Path, per_scene: int,
                             seed: int, max_steps: int, batch_size: int,
                             on_record: Callable[[dict], None]) -> dict[str, np.ndarray]:
    """Effective states of the frozen policy in ``names``: where it chose Done with the target
    detected (training episodes: valid starts, ``max_steps`` actions, the policy alone
    sampling P_con, as in training). Label 0 ("stop") where the Done succeeded (target
    visible: the reward >= 4.0 of training), else 1 ("go on").

    Returns inputs float32 [n, 5 + E + F + 1], labels int64 [n], and the (scene, state,
    target) of each sample as strings.
    """
    from dataclasses import replace

    from ditaeval.agents.agents import build_agent
    from ditaeval.agents.checkpoints import load_policy
    from ditaeval.agents.encoding import ObservationEncoder
    from ditaeval.evaluate.runner import evaluate_episodes
    from ditaeval.train.judge_training import GO_ON, STOP
    from ditaeval.world.classes import CLASS_INDEX
    from ditaeval.world.episodes import sample_episodes

    world = episodes_world
    specs = [replace(spec, max_steps=max_steps)
             for spec in sample_episodes(world, names, per_scene, seed)]
    policy = load_policy(policy_path)
    slots = max(1, min(batch_size, len(specs)))
    records = evaluate_episodes(world, specs, build_agent("mjolnir-o", slots, policy=policy), slots,
                                on_record)
    encoder = ObservationEncoder(policy.embeddings, policy.box_rule)
    width = 5 + encoder.embed_dim + encoder.frame_dim(world.load(names[0])) + 1
    chosen = [r for r in records if r["ended_by"] == "done" and r["steps"][-1]["detected"]]
    inputs, labels, where = [], [], []
    for record in chosen:
        scene = world.load(record["scene"])
        state = scene.state_id(record["steps"][-1]["state"])
        inputs.append(encoder.judge_input(scene, [state], [CLASS_INDEX[record["target"]]]))
        labels.append(STOP if record["steps"][-1]["visible"] else GO_ON)
        where.append(f"{record['scene']}|{record['steps'][-1]['state']}|{record['target']}")
    return {"inputs": np.concatenate(inputs) if inputs else np.zeros((0, width), np.float32),
            "labels": np.asarray(labels, dtype=np.int64), "where": np.asarray(where, dtype=str),
            "episodes": np.asarray(len(records))}


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    import io

    from ditaeval.io import atomic_write_bytes

    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(path, buffer.getvalue())


def train_judge(inputs: np.ndarray, labels: np.ndarray, embed_dim: int, frame_dim: int, gamma: float,
                training: JudgeTraining):
    """A judge trained from scratch on (inputs, labels) with focal gamma; (judge, losses)."""
    import torch

    from ditaeval.agents.networks import Judge, JudgeConfig
    from ditaeval.train.judge_training import JudgeBuffer, judge_update

    torch.manual_seed(training.seed)
    judge = Judge(JudgeConfig(embed_dim=embed_dim, frame_dim=frame_dim))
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
    import torch

    from ditaeval.train.judge_training import STOP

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


def gamma_ablation(values: list[float], setup: SweepSetup, out: Path, training: JudgeTraining,
                   policy: Path | None = None, cache_dir: Path | None = None) -> dict:
    """Retrain only the judge for each focal gamma, then evaluate policy + judge (DITA).

    Effective states are collected once with the frozen policy from the training scenes
    (judge training) and the val scenes (held-out judge metrics), cached in
    ``effective_states/``; each gamma's judge is saved in ``judges/``; each evaluation on
    the test episodes is a cell. gamma = 0 (cross entropy) is the reference of the paired
    tests and is always included. Writes gamma.md, gamma.csv, gamma.json, gamma.png.
    """
    from ditaeval.agents.agents import build_agent
    from ditaeval.agents.checkpoints import load_policy, save_judge
    from ditaeval.evaluate.runner import resolve_checkpoints

    policy_path = Path(policy) if policy else resolve_checkpoints("dita")["policy"]
    if not policy_path.is_file():
        raise DitaevalError(f"{policy_path}: no such policy checkpoint")
    values = sorted({round(float(v), VALUE_DIGITS) for v in values} | {0.0})
    if min(values) < 0:
        raise DitaevalError(f"--values: focal gamma must be >= 0 (got {min(values)})")
    episodes = Episodes(setup, ("test",), cache_dir, frame_features=True)
    world = episodes.world
    collect = {split: episodes.scene_names(split, frame_features=True) for split in ("train", "val")}
    policy_checkpoint = load_policy(policy_path)
    out = Path(out)
    store = CellStore(out, {"ablation": "gamma", "agent": "dita",
                            "checkpoint_sha256": checkpoint_hashes({"policy": policy_path}),
                            "collect": training.collect_settings(),
                            "collect_scenes": collect, **episodes.fingerprint()})

    # 1. effective states, once (cached)
    samples = {}
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn())
    with Progress(*columns, console=Console(stderr=True)) as progress:
        for split, names in collect.items():
            path = out / "effective_states" / f"{split}.npz"
            if not path.is_file():
                total = len(names) * training.collect_per_scene
                task = progress.add_task(f"effective states ({split})", total=total)
                arrays = collect_effective_states(
                    world, names, policy_path, training.collect_per_scene,
                    setup.seed + (0 if split == "train" else 1), training.collect_max_steps,
                    setup.batch_size, lambda _r, task=task: progress.advance(task))
                _save_npz(path, arrays)
            with np.load(path) as data:
                samples[split] = {name: data[name] for name in data.files}
        found = len(samples["train"]["labels"])
        if found < training.batch:
            raise DitaevalError(f"the frozen policy chose Done with the target detected only {found} "
                                f"times in the training scenes, fewer than one judge batch "
                                f"({training.batch}); raise --collect-per-scene or lower --judge-batch")
        # 2. one judge per gamma (cached)
        frame_dim = world.load(collect["train"][0]).frame_features.dim
        quality = {}
        task = progress.add_task("judges", total=len(values))
        for gamma in values:
            path = judge_path(out, gamma, training)
            if not path.is_file():
                judge, losses = train_judge(samples["train"]["inputs"], samples["train"]["labels"],
                                            policy_checkpoint.embeddings.shape[1], frame_dim, gamma,
                                            training)
                path.parent.mkdir(parents=True, exist_ok=True)
                save_judge(path, judge, policy_checkpoint.embeddings, policy_checkpoint.box_rule,
                           metadata={"ablation": {"focal_gamma": gamma, "updates": len(losses),
                                                  "final_loss": losses[-1] if losses else None,
                                                  "training": training.judge_settings()}})
            from ditaeval.agents.checkpoints import load_judge

            loaded = load_judge(path)
            quality[gamma] = judge_quality(loaded.model, samples["val"]["inputs"], samples["val"]["labels"])
            quality[gamma]["updates"] = loaded.metadata["ablation"]["updates"]
            progress.advance(task)

    # 3. evaluation cells
    key = training.judge_key()
    cells = [Cell(f"test-gamma={value_label(g)}-{key}", "test", {"gamma": g}) for g in values]

    def evaluate(cell: Cell, on_record):
        path = judge_path(out, cell.settings["gamma"], training)
        return episodes.evaluate("test", lambda slots: build_agent(
            "dita", slots, policy=policy_path, judge=path), on_record)

    results = run_cells(store, cells, lambda cell: len(episodes.specs["test"]), evaluate, "gamma sweep")
    table = paired_table({value_label(c.settings["gamma"]): results[c.name] for c in cells},
                         value_label(0.0), setup.bootstrap_resamples, setup.bootstrap_seed)
    table.insert(0, "gamma", values)
    for name in ("samples", "positives", "updates", "precision", "recall", "auc", "ece"):
        table.insert(len(table.columns), f"judge_{name}", [quality[g][name] for g in values])
    write_table_csv(out / "gamma.csv", table)
    reliability = pd.concat([quality[g]["reliability"].assign(gamma=g) for g in values], ignore_index=True)
    write_table_csv(out / "gamma_reliability.csv", reliability)
    report = {"ablation": "gamma", "values": values, "reference": 0.0,
              "train_samples": int(len(samples["train"]["labels"])),
              "train_positives": int((samples["train"]["labels"] == 0).sum()),
              "heldout_samples": int(len(samples["val"]["labels"])),
              "episodes": len(episodes.specs["test"]), "policy": str(policy_path),
              "judge_settings": training.judge_settings(), "judge_key": key,
              "rows": [{k: _json_number(row[k]) for k in (
                  "gamma", "judge_precision", "judge_recall", "judge_auc", "judge_ece", "n", "sr",
                  "sr_low", "sr_high", "spl", "spl_low", "spl_high", "d_sr", "mcnemar_p", "holm_p")}
                  for row in table.to_dict("records")]}
    atomic_write_json(out / "gamma.json", report)
    from ditaeval.evaluate.failures import save_figure

    save_figure(gamma_figure(table, quality), out / "gamma.png")
    atomic_write_text(out / "gamma.md", gamma_markdown(table, report))
    return report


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
              table_markdown(table, "gamma", value_label(0.0)), "![gamma ablation](gamma.png)", ""]
    return "\n".join(lines)


def _fmt(value) -> str:
    return "-" if value is None or (isinstance(value, float) and np.isnan(value)) else f"{value:.3f}"


def gamma_figure(table: pd.DataFrame, quality: dict):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 3, figsize=(14, 4))
    x = table["gamma"].to_numpy()
    for metric, name in (("sr", "SR"), ("spl", "SPL")):
        y = table[metric].to_numpy() * 100
        axes[0].errorbar(x, y, yerr=[y - table[f"{metric}_low"].to_numpy() * 100,
                                     table[f"{metric}_high"].to_numpy() * 100 - y],
                         marker="o", capsize=3, label=name)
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
