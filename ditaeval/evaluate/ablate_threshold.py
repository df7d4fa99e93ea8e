"""Ablation of DITA's fusion threshold (paper eq. 2): chosen on val, reported on test."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from ditaeval.agents.judge.control import DEFAULT_THRESHOLD
from ditaeval.agents.registry import make_agent, resolve_checkpoints
from ditaeval.evaluate.cells import Cell, CellStore, run_cells, spec_identities
from ditaeval.evaluate.failures import save_figure
from ditaeval.evaluate.formatting import interval, per_thousand, percent
from ditaeval.evaluate.paired_tables import (
    add_decision_rates,
    json_number,
    none_to_nan,
    paired_table,
    table_markdown,
    write_table_csv,
)
from ditaeval.evaluate.sweep import SweepEpisodes, SweepSetup, checkpoint_hashes
from ditaeval.evaluate.sweep_figures import percent_with_errors, pyplot
from ditaeval.evaluate.sweep_values import value_label, with_reference
from ditaeval.io import atomic_write_json, atomic_write_text

REFERENCE_THRESHOLD = DEFAULT_THRESHOLD  # the paper's 1.5: the reference of the paired tests
SPLITS = ("val", "test")
FUSION_COLUMNS = (("fused / 1000 steps", lambda row: per_thousand(row["fused_per_1000_steps"])),
                  ("ended by fusion (%)", lambda row: percent(row["fused_per_episode"])))


def choose_best(rows: pd.DataFrame, reference: float = REFERENCE_THRESHOLD) -> float:
    """The value with the highest SR; ties: higher SPL, then nearer ``reference``, then lower."""
    ranked = rows.assign(_distance=(rows["value"] - reference).abs()).sort_values(
        ["sr", "spl", "_distance", "value"], ascending=[False, False, True, True], kind="stable")
    return float(ranked.iloc[0]["value"])


def threshold_ablation(values: list[float], setup: SweepSetup, out: Path, policy: Path | None = None,
                       judge: Path | None = None, cache_dir: Path | None = None) -> dict:
    """Sweep DITA's fusion threshold (paper eq. 2) on the same val and test episodes.

    Each value is one cell per split; 1.5 is always evaluated (the reference of the paired
    tests). The best value is chosen on val (highest SR, then SPL, then nearest 1.5) and
    reported on test. Writes threshold.md, threshold.csv, threshold.json, threshold.png.
    Returns the content of threshold.json.
    """
    checkpoints = resolve_checkpoints("dita", policy, judge)
    make_agent("dita", 1, checkpoints, REFERENCE_THRESHOLD)  # broken checkpoints fail before any file
    values = with_reference(values, REFERENCE_THRESHOLD)
    episodes = SweepEpisodes(setup, SPLITS, cache_dir, frame_features=True)
    store = CellStore(out, {"ablation": "threshold", "agent": "dita",
                            "checkpoint_sha256": checkpoint_hashes(checkpoints),
                            **episodes.fingerprint()})
    cells = [Cell(f"{split}-threshold={value_label(v)}", split, {"threshold": v})
             for split in SPLITS for v in values]

    def evaluate(cell: Cell, on_record):
        threshold = cell.settings["threshold"]
        return episodes.evaluate(cell.split, lambda slots: make_agent("dita", slots, checkpoints,
                                                                       threshold), on_record)

    results = run_cells(store, cells, lambda cell: spec_identities(episodes.specs[cell.split]), evaluate,
                        "threshold sweep", engine=setup.engine)
    tables = {}
    for split in SPLITS:
        by_value = {value_label(v): results[f"{split}-threshold={value_label(v)}"] for v in values}
        table = add_decision_rates(paired_table(by_value, value_label(REFERENCE_THRESHOLD),
                                                setup.bootstrap_resamples, setup.bootstrap_seed),
                                   by_value, "fused")
        table.insert(0, "split", split)
        table.insert(1, "threshold", values)
        tables[split] = table
    best = choose_best(tables["val"].rename(columns={"threshold": "value"}))
    report = threshold_report(tables, values, best, episodes, checkpoints)
    out = Path(out)
    write_table_csv(out / "threshold.csv", pd.concat([tables["val"], tables["test"]], ignore_index=True))
    atomic_write_json(out / "threshold.json", report)
    save_figure(threshold_figure(tables, best), out / "threshold.png")
    atomic_write_text(out / "threshold.md", threshold_markdown(tables, report))
    return report


def threshold_report(tables: dict[str, pd.DataFrame], values: list[float], best: float,
                     episodes: SweepEpisodes, checkpoints: dict[str, Path]) -> dict:
    """The content of threshold.json: the value chosen on val and test at it and at 1.5."""
    test = tables["test"]
    test_best = test[test["threshold"] == best].iloc[0]
    test_ref = test[test["threshold"] == REFERENCE_THRESHOLD].iloc[0]
    return {
        "ablation": "threshold", "values": values, "reference": REFERENCE_THRESHOLD,
        "best_on_val": best,
        "test_at_best": {k: json_number(test_best[k]) for k in ("n", "sr", "sr_low", "sr_high",
                                                               "spl", "spl_low", "spl_high",
                                                               "d_sr", "mcnemar_p", "holm_p")},
        "test_at_reference": {k: json_number(test_ref[k]) for k in ("n", "sr", "sr_low", "sr_high",
                                                                   "spl", "spl_low", "spl_high")},
        "episodes": {split: len(specs) for split, specs in episodes.specs.items()},
        "checkpoints": {kind: str(path) for kind, path in checkpoints.items()},
    }


def threshold_markdown(tables: dict[str, pd.DataFrame], report: dict) -> str:
    best = report["best_on_val"]
    at_best, at_ref = report["test_at_best"], report["test_at_reference"]
    lines = ["# Ablation: DITA's fusion threshold (paper eq. 2)", "",
             "Done is forced when the target is detected and p_d + p_lambda >= threshold. "
             "Every threshold runs the same episodes with the same random streams, so the "
             "comparisons with 1.5 are paired: McNemar's exact test on success (Holm-corrected "
             "over the thresholds), paired scene-then-episode bootstrap for the differences. "
             "Percent, 95% intervals (SR: Wilson; SPL: bootstrap over scenes, then episodes). "
             "`fused / 1000 steps`: how often the fusion rule fired (decision `fused`); "
             "`ended by fusion`: the share of episodes it ended (it takes Done).", "",
             f"**Chosen on val: threshold {best:g}.** On test it gives SR {percent(at_best['sr'])} "
             f"{interval((none_to_nan(at_best['sr_low']), none_to_nan(at_best['sr_high'])))}, "
             f"SPL {percent(at_best['spl'])} "
             f"{interval((none_to_nan(at_best['spl_low']), none_to_nan(at_best['spl_high'])))}"
             f" (n={at_best['n']}); at 1.5: SR {percent(at_ref['sr'])}, SPL {percent(at_ref['spl'])}.", ""]
    for split, table in tables.items():
        lines += [f"## {split}", "", table_markdown(table.assign(setting=table["threshold"].map(
            value_label)), "threshold", value_label(REFERENCE_THRESHOLD), FUSION_COLUMNS), ""]
    lines += ["![SR and SPL against the threshold](threshold.png)", ""]
    return "\n".join(lines)


def threshold_figure(tables: dict[str, pd.DataFrame], best: float):
    """SR and SPL against the threshold, one line per split, with 95% intervals."""
    plt = pyplot()
    figure, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for axis, metric, title in ((axes[0], "sr", "success rate"), (axes[1], "spl", "SPL")):
        for split, table in tables.items():
            y, error = percent_with_errors(table, metric)
            axis.errorbar(table["threshold"].to_numpy(), y, yerr=error, marker="o", capsize=3, label=split)
        axis.axvline(REFERENCE_THRESHOLD, color="grey", linestyle=":", label="1.5 (paper)")
        axis.axvline(best, color="black", linestyle="--", label=f"best on val ({best:g})")
        axis.set_xlabel("fusion threshold")
        axis.set_ylabel(f"{title} (%)")
        axis.set_title(f"{title} vs threshold (95% intervals)")
        axis.legend(fontsize=8)
    figure.tight_layout()
    return figure
