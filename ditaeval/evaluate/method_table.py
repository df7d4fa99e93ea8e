"""The paper's Table 1 over several run folders: one row per method, and each method paired
against a reference run (DITA in the README) on their shared episodes.

Per row: SR and SPL over all episodes and over L >= 5 (the run's own intervals: Wilson for
SR, scene-then-episode bootstrap for SPL, from ``summary.json``), then the paired
comparison with the reference (``report.compare_runs``: SR difference with its paired
bootstrap interval, McNemar's exact p); ``holm_p`` adjusts those p-values for the number of
comparisons (Holm 1979). Small pure functions over the loaded runs.
"""

from __future__ import annotations

import json
from pathlib import Path

from ditaeval.errors import DitaevalError
from ditaeval.evaluate.report import compare_runs
from ditaeval.evaluate.stats import holm_adjust

LONG = "L>=5"


def run_summary(folder: Path) -> dict:
    """A finished run's ``summary.json``."""
    path = Path(folder) / "summary.json"
    if not path.is_file():
        raise DitaevalError(f"{folder}: no summary.json; finish the run first (ditaeval run ... --resume)")
    return json.loads(path.read_text(encoding="utf-8"))


def method_rows(runs: list[Path], reference: Path | None = None) -> list[dict]:
    """One row per run (in order): agent, n, SR/SPL with intervals (all, L >= 5), and
    against ``reference`` (when given and not the run itself): the paired SR difference
    [95% CI], the episodes only one succeeded on, McNemar p and Holm-adjusted p."""
    rows = []
    for folder in runs:
        summary = run_summary(folder)
        row = {"run": str(folder), "agent": summary["agent"], "n": summary["all"]["n"],
               **{f"{part}_{group}": summary[key][part] for group, key in (("all", "all"), ("long", LONG))
                  for part in ("sr", "sr_ci", "spl", "spl_ci")}}
        if reference is not None and Path(folder).resolve() != Path(reference).resolve():
            everything = compare_runs(Path(reference), Path(folder))["rows"][0]
            row.update(paired_n=everything["n"], d_sr=everything["sr_diff"],
                       only_reference=everything["mcnemar"]["a_only"], only_this=everything["mcnemar"]["b_only"],
                       mcnemar_p=everything["mcnemar"]["p_value"])
        rows.append(row)
    compared = [row for row in rows if "mcnemar_p" in row]
    for row, adjusted in zip(compared, holm_adjust([row["mcnemar_p"] for row in compared]), strict=True):
        row["holm_p"] = adjusted
    return rows


def _percent(value: float, interval: list[float]) -> str:
    return f"{100 * value:.1f} [{100 * interval[0]:.1f}, {100 * interval[1]:.1f}]"


def method_table_markdown(rows: list[dict], reference_agent: str | None, labels: dict[str, str] | None = None) -> str:
    """The markdown table of ``method_rows`` (``labels``: agent -> the row's name)."""
    labels = labels or {}
    versus = f" vs {reference_agent}" if reference_agent else ""
    lines = [f"| method | SR [95% CI] | SPL [95% CI] | SR L>=5 | SPL L>=5 | SR{versus} [95% CI] "
             f"| McNemar p (Holm) |", "|---|---:|---:|---:|---:|---:|---:|"]
    for row in rows:
        paired, test = "-", "-"
        if "mcnemar_p" in row:
            d = row["d_sr"]
            paired = (f"{100 * d['difference']:+.1f} [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}]")
            test = f"{row['mcnemar_p']:.2g} ({row['holm_p']:.2g})"
        lines.append(f"| {labels.get(row['agent'], row['agent'])} | {_percent(row['sr_all'], row['sr_ci_all'])} "
                     f"| {_percent(row['spl_all'], row['spl_ci_all'])} | {100 * row['sr_long']:.1f} "
                     f"| {100 * row['spl_long']:.1f} | {paired} | {test} |")
    return "\n".join(lines) + "\n"
