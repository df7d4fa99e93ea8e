"""The paired table of an ablation: per setting SR and SPL with 95% intervals (all, L >= 5),
the paired difference with a reference setting on the same episodes, McNemar and Holm;
its markdown and CSV, and how often a decision was taken (``decision_rates``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from ditaeval.errors import DitaevalError
from ditaeval.evaluate.formatting import interval, p_value, percent
from ditaeval.evaluate.metrics import LONG_EPISODE, group_metrics, outcome_frame
from ditaeval.evaluate.stats import holm_adjust, mcnemar_exact, paired_bootstrap
from ditaeval.evaluate.sweep_values import VALUE_DIGITS
from ditaeval.io import (
    atomic_write_text,
)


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
                 f"{percent(row['sr'])} {interval((row['sr_low'], row['sr_high']))}",
                 f"{percent(row['spl'])} {interval((row['spl_low'], row['spl_high']))}",
                 str(row["n_long"]),
                 f"{percent(row['sr_long'])} {interval((row['sr_long_low'], row['sr_long_high']))}",
                 f"{percent(row['spl_long'])} {interval((row['spl_long_low'], row['spl_long_high']))}",
                 f"{percent(row['d_sr'])} {interval((row['d_sr_low'], row['d_sr_high']))}",
                 f"{percent(row['d_spl'])} {interval((row['d_spl_low'], row['d_spl_high']))}",
                 p_value(row["mcnemar_p"], 3), p_value(row["holm_p"], 3), *(cell(row) for _, cell in extra)]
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


def write_table_csv(path: Path, table: pd.DataFrame) -> None:
    atomic_write_text(path, table.to_csv(index=False, float_format="%.6f", lineterminator="\n"))


def json_number(value):
    """A table cell as JSON: ints stay ints, floats rounded, NaN -> null."""
    if isinstance(value, int | np.integer):
        return int(value)
    value = float(value)
    return None if np.isnan(value) else round(value, VALUE_DIGITS)
