"""The paper's Table 1 over several run folders: one row per method, and each method paired
against a reference run (DITA in the README) on their shared episodes.

Per row: SR and SPL over all episodes and over L >= 5 (the run's own intervals: Wilson for
SR, scene-then-episode bootstrap for SPL, from ``summary.json``), then the paired
comparison with the reference (``report.compare_runs``: SR difference with its paired
bootstrap interval, McNemar's exact p); ``holm_p`` adjusts those p-values for the number of
comparisons (Holm 1979). Small pure functions over the loaded runs.

With methods of several runs each (one per training seed, ``method_runs``):
``method_level_table`` gives every run's row (paired with the reference method's run of the
same position), each method's mean and IQM over seeds and scenes with stratified bootstrap
intervals, P(method > reference) and the difference of the means (``method_runs.improvement``).
``*_text``: the terminal's plain-text versions.
"""

from __future__ import annotations

from pathlib import Path

from ditaeval.evaluate.formatting import fold, p_value, percent, percent_interval, signed_interval
from ditaeval.evaluate.method_runs import (
    DIFFERENCE_NOTE,
    SEED_COUNT_NOTE,
    Method,
    bootstrap_settings,
    check_same_tasks,
    difference_sections,
    improvement,
    improvement_table,
    method_summary,
    one_seed_notes,
    seed_count_sections,
    summary_table,
)
from ditaeval.evaluate.report import compare_runs
from ditaeval.evaluate.run_folder import LONG_GROUP as LONG
from ditaeval.evaluate.run_folder import Run, load_run, read_summary
from ditaeval.evaluate.stats import holm_adjust
from ditaeval.evaluate.terminal import markdown_table, text_table


def _folder(run: Path | Run) -> Path:
    return run.folder if isinstance(run, Run) else Path(run)


def paired_rows(pairs: list[tuple[Path | Run, Path | Run | None]]) -> list[dict]:
    """One row per (run, reference) pair, in order: agent, n, SR/SPL with intervals (all,
    L >= 5), and against the reference (when given and not the run itself): the paired SR
    difference [95% CI], the episodes only one succeeded on, McNemar p and Holm-adjusted p
    (Holm over every row with a reference)."""
    rows = []
    for run, reference in pairs:
        run = run if isinstance(run, Run) else load_run(run)
        reference = reference if reference is None or isinstance(reference, Run) else load_run(reference)
        folder, summary = run.folder, read_summary(run)
        row = {"run": str(folder), "agent": summary["agent"], "n": summary["all"]["n"],
               **{f"{part}_{group}": summary[key][part] for group, key in (("all", "all"), ("long", LONG))
                  for part in ("sr", "sr_ci", "spl", "spl_ci")}}
        if reference is not None and _folder(reference).resolve() != folder.resolve():
            everything = compare_runs(reference, run, all_only=True)["rows"][0]
            if everything["n"] < max(row["n"], len(reference.records)):
                row["paired_note"] = (f"paired on the {everything['n']} episodes it shares with the reference "
                                      f"(it ran {row['n']}, the reference {len(reference.records)})")
            row.update(paired_n=everything["n"], d_sr=everything["sr_diff"],
                       only_reference=everything["mcnemar"]["a_only"], only_this=everything["mcnemar"]["b_only"],
                       mcnemar_p=everything["mcnemar"]["p_value"])
        rows.append(row)
    compared = [row for row in rows if "mcnemar_p" in row]
    for row, adjusted in zip(compared, holm_adjust([row["mcnemar_p"] for row in compared]), strict=True):
        row["holm_p"] = adjusted
    return rows


def method_rows(runs: list[Path], reference: Path | None = None) -> list[dict]:
    """``paired_rows`` of every run against ``reference`` (None: no paired columns)."""
    loaded = load_run(reference) if reference is not None else None
    return paired_rows([(folder, loaded) for folder in runs])


def method_table_cells(rows: list[dict], reference_agent: str | None,
                       labels: dict[str, str] | None = None) -> tuple[list[str], list[list[str]]]:
    """Headers and cells of ``paired_rows`` (a row's name: its ``label``, else ``labels`` of its
    agent, else the agent)."""
    labels = labels or {}
    versus = f" vs {reference_agent}" if reference_agent else ""
    headers = ["method", "SR [95% CI]", "SPL [95% CI]", "SR L>=5", "SPL L>=5", f"SR{versus} [95% CI]",
               "McNemar p (Holm)"]
    cells = []
    for row in rows:
        paired, test = "-", "-"
        if "mcnemar_p" in row:
            d = row["d_sr"]
            paired = signed_interval(d["difference"], d["low"], d["high"])
            test = f"{p_value(row['mcnemar_p'])} ({p_value(row['holm_p'])})"
        cells.append([row.get("label") or labels.get(row["agent"], row["agent"]),
                      percent_interval(row["sr_all"], row["sr_ci_all"]),
                      percent_interval(row["spl_all"], row["spl_ci_all"]),
                      percent(row["sr_long"]), percent(row["spl_long"]), paired, test])
    return headers, cells


def paired_notes(rows: list[dict], labels: dict[str, str] | None = None) -> str:
    """A line per row paired on fewer episodes than it or the reference ran (else "")."""
    labels = labels or {}
    notes = [f"Note: {row.get('label') or labels.get(row['agent'], row['agent'])} is "
             f"{row['paired_note']}." for row in rows if "paired_note" in row]
    return "".join(f"\n{note}\n" for note in notes)


def method_table_markdown(rows: list[dict], reference_agent: str | None, labels: dict[str, str] | None = None) -> str:
    """The markdown table of ``method_rows`` (``labels``: agent -> the row's name)."""
    return markdown_table(*method_table_cells(rows, reference_agent, labels)) + paired_notes(rows, labels)


def method_table_text(rows: list[dict], reference_agent: str | None, width: int) -> str:
    """``method_table_markdown`` as plain text of at most ``width`` columns."""
    notes = paired_notes(rows)
    return text_table(*method_table_cells(rows, reference_agent), width) + "\n" + (
        fold(notes, width) + "\n" if notes else "")


# -- methods of several runs (one per training seed) ---------------------------------------------
def method_level_table(methods: list[Method], reference: str | None = None) -> dict:
    """Table 1 over methods: every run's row (``paired_rows``: run k of a method against run k
    of the ``reference`` method, as listed; none past the reference's last run), each method's
    ``method_summary`` and ``improvement`` over the reference (P(method > reference), the
    difference of the means). The methods must share the test scenes; the bootstrap settings
    are those of the first method's first run."""
    check_same_tasks(methods)
    by_name = {method.name: method for method in methods}
    against = by_name[reference] if reference is not None else None
    resamples, seed = bootstrap_settings(methods[0].runs[0])
    pairs, names = [], []
    for method in methods:
        for index, run in enumerate(method.runs):
            partner = None
            if against is not None and method is not against and index < len(against.runs):
                partner = against.runs[index]
            pairs.append((run, partner))
            names.append((method.name, run.name, partner))
    rows = paired_rows(pairs)
    for row, (method, run, partner) in zip(rows, names, strict=True):
        row.update(method=method, label=f"{method} {run}", against_run=str(partner.folder) if partner else None)
    return {"against": reference, "scenes": len(methods[0].scenes),
            "bootstrap": {"resamples": resamples, "seed": seed}, "rows": rows,
            "methods": [method_summary(method, resamples, seed) for method in methods],
            "improvement": [improvement(method, against, resamples, seed) for method in methods
                            if against is not None and method is not against]}


def _method_level_notes(table: dict) -> list[str]:
    bootstrap = table["bootstrap"]
    notes = [f"Mean and IQM over the runs x {table['scenes']} test scenes matrix of per-scene SR (SPL), "
             f"with 95% stratified bootstrap intervals (runs resampled within each scene; "
             f"{bootstrap['resamples']} resamples, seed {bootstrap['seed']})."]
    if table["against"] is not None:
        notes.append(f"Rows: run k of a method paired against run k of {table['against']} (as listed) on "
                     f"their shared episodes, McNemar p Holm-adjusted over the pairs. P(X > Y): per scene "
                     f"the share of run pairs where X's score beats Y's (ties 1/2), averaged over scenes.")
    if table["improvement"]:
        notes.append(DIFFERENCE_NOTE)
    if seed_count_sections(table["methods"]):
        notes.append(SEED_COUNT_NOTE)
    return notes + one_seed_notes(table["methods"])


def _method_level_sections(table: dict) -> list[tuple[str, list[str], list[list[str]]]]:
    sections = [("Runs (one per training seed)", *method_table_cells(table["rows"], table["against"])),
                ("Methods over training seeds", *summary_table(table["methods"]))]
    if table["improvement"]:
        sections.append((f"Probability of improvement over {table['against']}",
                         *improvement_table(table["improvement"])))
    return sections + difference_sections(table["improvement"]) + seed_count_sections(table["methods"])


def method_level_markdown(table: dict) -> str:
    """``method_level_table`` as markdown: the notes, then a section per table."""
    lines = [" ".join(_method_level_notes(table)), ""]
    for title, headers, rows in _method_level_sections(table):
        lines += [f"## {title}", "", markdown_table(headers, rows)]
    return "\n".join(lines)


def method_level_text(table: dict, width: int) -> str:
    """``method_level_markdown``'s content as plain text of at most ``width`` columns."""
    parts = []
    for title, headers, rows in _method_level_sections(table):
        parts += [fold(title, width), text_table(headers, rows, width)]
    parts += [fold(note, width) for note in _method_level_notes(table)]
    return "\n\n".join(parts) + "\n"
