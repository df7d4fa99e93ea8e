"""Reports of run folders: a markdown report with figures, and paired comparisons.

``compare_runs`` pairs the episodes of two runs by key (``scene/index``) where their specs
are identical, then tests success with McNemar's exact test and estimates SR and SPL
differences (B - A) with a paired scene-then-episode bootstrap. ``compare_methods`` compares
two methods of several runs each (one per training seed, ``method_runs``): each method's
per-run SR / SPL, mean and IQM with intervals, P(B > A) and B - A of the means, and the
per-checkpoint pairs (A's k-th run against B's k-th) through ``compare_runs``,
Holm-adjusted over the pairs.
``compare_text`` / ``compare_methods_text``: the terminal's versions (``terminal.text_table``).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ditaeval.errors import DitaevalError
from ditaeval.evaluate.action_mix import action_mix_table, mix_markdown
from ditaeval.evaluate.formatting import fold, interval, p_value, percent, signed_interval
from ditaeval.evaluate.method_runs import (
    DIFFERENCE_NOTE,
    SEED_COUNT_NOTE,
    SPEC_FIELDS,
    Method,
    bootstrap_settings,
    difference_sections,
    improvement,
    improvement_table,
    method_summary,
    one_seed_notes,
    run_pairs,
    seed_count_sections,
    summary_table,
)
from ditaeval.evaluate.metrics import (
    LONG_EPISODE,
    TABLE2_ROOMS,
    TERMINATION_NOTE,
    outcome_frame,
    summarize,
    table1_markdown,
    table2_markdown,
    termination_categories_markdown,
    termination_markdown,
)
from ditaeval.evaluate.run_folder import Run, load_run, world_difference
from ditaeval.evaluate.stats import holm_adjust, mcnemar_exact, paired_bootstrap
from ditaeval.evaluate.terminal import markdown_table, text_table
from ditaeval.io import atomic_write_bytes, atomic_write_text
from ditaeval.world.classes import ROOM_LABELS


def _label(run: Run) -> str:
    return f"{run.manifest['config']['agent']} ({run.name})"


def _loaded(run: Path | Run) -> Run:
    return run if isinstance(run, Run) else load_run(run)


# -- compare -------------------------------------------------------------------------------------
def compare_runs(run_a: Path | Run, run_b: Path | Run, all_only: bool = False) -> dict:
    """Paired comparison of two run folders (or loaded runs), B minus A; see the module
    docstring. ``all_only``: the row over all paired episodes alone (a table's paired
    column), without the L >= 5 and room rows' bootstraps."""
    loaded_a, loaded_b = _loaded(run_a), _loaded(run_b)
    by_key_b = {record["key"]: record for record in loaded_b.records}
    pairs, mismatched = [], 0
    for record in loaded_a.records:
        other = by_key_b.get(record["key"])
        if other is None:
            continue
        if any(record[name] != other[name] for name in SPEC_FIELDS):
            mismatched += 1
            continue
        pairs.append((record, other))
    if not pairs:
        raise DitaevalError(f"{loaded_a.folder} and {loaded_b.folder} share no episode (same scene, index and spec); "
                            f"compare runs made with the same --seed and scenes")
    difference = world_difference(loaded_a, loaded_b, {a["scene"] for a, _ in pairs})
    if difference is not None:
        raise DitaevalError(f"{loaded_a.folder} and {loaded_b.folder} were made on other data ({difference}); "
                            f"a paired comparison needs runs on the same world")
    resamples, seed = bootstrap_settings(loaded_a)
    frame_a = outcome_frame([a for a, _ in pairs])
    frame_b = outcome_frame([b for _, b in pairs])

    def row(group: str, mask: np.ndarray) -> dict:
        sa, sb = frame_a["success"].to_numpy()[mask], frame_b["success"].to_numpy()[mask]
        pa, pb = frame_a["spl"].to_numpy()[mask], frame_b["spl"].to_numpy()[mask]
        scenes = frame_a["scene"].to_numpy()[mask]
        test = mcnemar_exact(sa, sb)
        sr_diff = paired_bootstrap(sa, sb, scenes, resamples, seed)
        spl_diff = paired_bootstrap(pa, pb, scenes, resamples, seed)
        return {"group": group, "n": int(mask.sum()),
                "sr_a": float(sa.mean()), "sr_b": float(sb.mean()),
                "spl_a": float(pa.mean()), "spl_b": float(pb.mean()),
                "mcnemar": {"a_only": test.a_only, "b_only": test.b_only, "p_value": test.p_value},
                "sr_diff": {"difference": sr_diff.difference, "low": sr_diff.low, "high": sr_diff.high},
                "spl_diff": {"difference": spl_diff.difference, "low": spl_diff.low,
                             "high": spl_diff.high}}

    rows = [row("all", np.ones(len(pairs), dtype=bool))]
    long = frame_a["optimal_length"].to_numpy() >= LONG_EPISODE
    if long.any() and not all_only:
        rows.append(row(f"L>={LONG_EPISODE}", long))
    rooms = frame_a["room"].to_numpy()
    rows += [row(ROOM_LABELS[room], rooms == room) for room in TABLE2_ROOMS
             if (rooms == room).any() and not all_only]
    notes = [f"{len(pairs)} paired episodes; {len(loaded_a.records) - len(pairs) - mismatched} only in A, "
             f"{len(loaded_b.records) - len(pairs)} in B but not paired, {mismatched} with the same key "
             f"but another spec (left out)."]
    return {"a": {"folder": str(loaded_a.folder), "label": _label(loaded_a)},
            "b": {"folder": str(loaded_b.folder), "label": _label(loaded_b)},
            "rows": rows, "notes": notes, "bootstrap": {"resamples": resamples, "seed": seed}}


COMPARE_HEADERS = ["episodes", "n", "SR A", "SR B", "SR B-A [95% CI]", "only A / only B", "McNemar p",
                   "SPL A", "SPL B", "SPL B-A [95% CI]"]


def _difference(diff: dict) -> str:
    """A paired difference of fractions in points with its interval, e.g. ``+12.5 [+3.0, +22.0]``."""
    return signed_interval(diff["difference"], diff["low"], diff["high"])


def compare_cells(comparison: dict) -> list[list[str]]:
    """The cells of ``compare_runs``' rows under ``COMPARE_HEADERS``."""
    return [[row["group"], str(row["n"]), percent(row["sr_a"]), percent(row["sr_b"]),
             _difference(row["sr_diff"]), f"{row['mcnemar']['a_only']} / {row['mcnemar']['b_only']}",
             p_value(row["mcnemar"]["p_value"], 4), percent(row["spl_a"]), percent(row["spl_b"]),
             _difference(row["spl_diff"])] for row in comparison["rows"]]


def _compare_note(bootstrap: dict) -> str:
    return (f"Differences are B - A in percentage points with 95% paired bootstrap intervals (scenes, then "
            f"episodes; {bootstrap['resamples']} resamples, seed {bootstrap['seed']}); McNemar: exact "
            f"two-sided test on the episodes where exactly one run succeeded.")


def compare_markdown(comparison: dict) -> str:
    a, b = comparison["a"]["label"], comparison["b"]["label"]
    lines = [f"# {b} vs {a}", "",
             f"A = `{comparison['a']['folder']}`, B = `{comparison['b']['folder']}`. "
             + _compare_note(comparison["bootstrap"]), "",
             markdown_table(COMPARE_HEADERS, compare_cells(comparison)).rstrip("\n")]
    lines += [""] + comparison["notes"]
    return "\n".join(lines) + "\n"


def compare_text(comparison: dict, width: int) -> str:
    """``compare_markdown``'s content as plain text of at most ``width`` columns."""
    a, b = comparison["a"]["label"], comparison["b"]["label"]
    parts = [fold(f"{a} (A) vs {b} (B)", width), text_table(COMPARE_HEADERS, compare_cells(comparison), width),
             *(fold(note, width) for note in [_compare_note(comparison["bootstrap"]), *comparison["notes"]])]
    return "\n\n".join(parts) + "\n"


# -- compare methods (several runs each, one per training seed) ----------------------------------
PAIR_HEADERS = ["pair (A / B)", "n", "SR A", "SR B", "SR B-A [95% CI]", "only A / only B", "McNemar p",
                "Holm p", "SPL B-A [95% CI]"]


def compare_methods(a: Method, b: Method) -> dict:
    """Method B against method A: ``method_summary`` of each, P(B > A) and B - A (``improvement``) and
    the per-checkpoint pairs (``run_pairs``: ``compare_runs`` over all episodes, Holm-adjusted
    over the pairs). The bootstrap settings are those of A's first run."""
    resamples, seed = bootstrap_settings(a.runs[0])
    pairs = []
    for run_a, run_b in run_pairs(a, b):
        everything = compare_runs(run_a, run_b, all_only=True)["rows"][0]
        pairs.append({"a": str(run_a.folder), "b": str(run_b.folder),
                      "label": f"{run_a.name} / {run_b.name}", **everything})
    for pair, adjusted in zip(pairs, holm_adjust([p["mcnemar"]["p_value"] for p in pairs]), strict=True):
        pair["holm_p"] = float(adjusted)
    unpaired = abs(len(a.runs) - len(b.runs))
    return {"a": method_summary(a, resamples, seed), "b": method_summary(b, resamples, seed),
            "improvement": improvement(b, a, resamples, seed), "pairs": pairs,
            "bootstrap": {"resamples": resamples, "seed": seed},
            "notes": [f"{len(pairs)} per-checkpoint pairs (A's k-th run with B's k-th, as listed)"
                      + (f"; {unpaired} run(s) without a partner left out of the pairs." if unpaired else ".")]}


def _pair_cells(comparison: dict) -> list[list[str]]:
    return [[pair["label"], str(pair["n"]), percent(pair["sr_a"]), percent(pair["sr_b"]),
             _difference(pair["sr_diff"]), f"{pair['mcnemar']['a_only']} / {pair['mcnemar']['b_only']}",
             p_value(pair["mcnemar"]["p_value"], 4), p_value(pair["holm_p"], 4), _difference(pair["spl_diff"])]
            for pair in comparison["pairs"]]


def _methods_note(comparison: dict) -> str:
    a, b, bootstrap = comparison["a"], comparison["b"], comparison["bootstrap"]
    return (f"A = {a['method']} ({len(a['runs'])} runs), B = {b['method']} ({len(b['runs'])} runs), one per "
            f"training seed, on {a['scenes']} test scenes. Mean and IQM over the runs x scenes matrix "
            f"of per-scene SR (SPL), P(B > A): per scene the share of run pairs where B's score beats A's "
            f"(ties 1/2), averaged over scenes; 95% stratified bootstrap intervals (runs resampled "
            f"within each scene; {bootstrap['resamples']} resamples, seed {bootstrap['seed']})."
            + f" {DIFFERENCE_NOTE}"
            + (f" {SEED_COUNT_NOTE}" if seed_count_sections([a, b]) else "")
            + "".join(f" {note}" for note in one_seed_notes([a, b])))


def _method_sections(comparison: dict) -> list[tuple[str, list[str], list[list[str]]]]:
    """(title, headers, rows) of each table of ``compare_methods``."""
    summaries = [comparison["a"], comparison["b"]]
    return [("Methods over training seeds", *summary_table(summaries)),
            ("Probability of improvement", *improvement_table([comparison["improvement"]])),
            *difference_sections([comparison["improvement"]]),
            *seed_count_sections(summaries),
            ("Per-checkpoint pairs (all episodes)", PAIR_HEADERS, _pair_cells(comparison))]


def compare_methods_markdown(comparison: dict) -> str:
    a, b = comparison["a"]["method"], comparison["b"]["method"]
    lines = [f"# {b} vs {a} over training seeds", "", _methods_note(comparison), "",
             f"Per-checkpoint pairs: {_compare_note(comparison['bootstrap'])} Holm over the pairs.", ""]
    for title, headers, rows in _method_sections(comparison):
        lines += [f"## {title}", "", markdown_table(headers, rows)]
    lines += comparison["notes"]
    return "\n".join(lines) + "\n"


def compare_methods_text(comparison: dict, width: int) -> str:
    """``compare_methods_markdown``'s content as plain text of at most ``width`` columns."""
    parts = [fold(_methods_note(comparison), width)]
    for title, headers, rows in _method_sections(comparison):
        parts += [fold(title, width), text_table(headers, rows, width)]
    parts += [fold(note, width) for note in comparison["notes"]]
    return "\n\n".join(parts) + "\n"


# -- report --------------------------------------------------------------------------------------
def _png_bytes(figure) -> bytes:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=120, metadata={"Software": None})
    return buffer.getvalue()


def room_figure(summary: dict):
    """Bars of SR and SPL (%) per room type with their 95% intervals and episode counts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rooms = [room for room in TABLE2_ROOMS if room in summary["per_room"]]
    groups = [("All", summary["all"])] + [(ROOM_LABELS[r], summary["per_room"][r]) for r in rooms]
    x = np.arange(len(groups))
    figure, axis = plt.subplots(figsize=(7, 3.6))
    for shift, metric, color in ((-0.2, "sr", "#4C72B0"), (0.2, "spl", "#DD8452")):
        values = np.array([100 * m[metric] for _, m in groups])
        low = np.array([100 * m[f"{metric}_ci"][0] for _, m in groups])
        high = np.array([100 * m[f"{metric}_ci"][1] for _, m in groups])
        axis.bar(x + shift, values, width=0.4, color=color, label=metric.upper(),
                 yerr=np.vstack([values - low, high - values]), capsize=3)
    axis.set_xticks(x, [f"{name}\nn={m['n']}" for name, m in groups])
    axis.set_ylabel("%")
    axis.set_ylim(0, 105)
    axis.set_title(f"{summary['agent']}: SR and SPL with 95% intervals")
    axis.legend(frameon=False)
    figure.tight_layout()
    return figure


def length_figure(records: list[dict]):
    """Histogram of the optimal length L, successes and failures side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frame = outcome_frame(records)
    lengths = frame["optimal_length"].to_numpy()
    success = frame["success"].to_numpy()
    edges = np.arange(lengths.min(), lengths.max() + 2) - 0.5
    figure, axis = plt.subplots(figsize=(7, 3.4))
    axis.hist([lengths[success], lengths[~success]], bins=edges, color=["#55A868", "#C44E52"],
              label=[f"success (n={int(success.sum())})", f"failure (n={int((~success).sum())})"])
    axis.set_xlabel("optimal length L (steps, Done included)")
    axis.set_ylabel("episodes")
    axis.legend(frameon=False)
    figure.tight_layout()
    return figure


def write_report(run_dir: Path, out: Path) -> Path:
    """Write ``out/report.md`` with ``out/sr_spl_by_room.png`` and ``out/length_by_outcome.png``:
    Table 1 and 2, by room, by optimal length, by target, termination, and how the agent moves
    (``action_mix``: its action mix, turn balance, distinct states per step, blocked moves)."""
    import matplotlib.pyplot as plt

    run = load_run(run_dir)
    records = list(run.records)
    resamples, seed = bootstrap_settings(run)
    summary = summarize(records, resamples, seed)
    out = Path(out)
    for name, figure in (("sr_spl_by_room.png", room_figure(summary)),
                         ("length_by_outcome.png", length_figure(records))):
        atomic_write_bytes(out / name, _png_bytes(figure))
        plt.close(figure)
    world = run.manifest["world"]
    lines = [f"# Evaluation report: {summary['agent']} ({run.name})", "",
             f"- command: `{run.manifest['command']}`",
             f"- episodes: {summary['episodes']} in {len(summary['per_scene'])} scenes; data: "
             f"{world['kind']} (hash {world['hash'][:12]})"]
    for kind, checkpoint in sorted(run.checkpoints.items()):
        lines.append(f"- {kind} checkpoint: `{checkpoint.path}` (sha256 {checkpoint.sha256[:12]})")
    overall = summary["all"]
    lines += [f"- mean episode length {overall['mean_length']:.2f} steps; "
              f"{percent(overall['done_share'])}% of episodes ended by Done", "",
              "Percent. SR intervals: Wilson 95%; SPL intervals: 95% bootstrap over scenes, then "
              "episodes within scenes; n = episodes.", "",
              "## Table 1", "", table1_markdown([summary]),
              "## Table 2", "", table2_markdown([summary]),
              "## By room", "", "![SR and SPL by room](sr_spl_by_room.png)", "",
              "## Optimal length by outcome", "", "![L by outcome](length_by_outcome.png)", "",
              "## By target", "", "| target | n | SR [95% CI] | SPL [95% CI] | mean length |",
              "|---|---:|---:|---:|---:|"]
    for target, m in summary["per_target"].items():
        lines.append(f"| {target} | {m['n']} | {percent(m['sr'])} {interval(m['sr_ci'])} | "
                     f"{percent(m['spl'])} {interval(m['spl_ci'])} | {m['mean_length']:.1f} |")
    lines += ["", "## Termination", "", TERMINATION_NOTE, "", termination_markdown([summary]),
              "Each episode in one category (the first that applies, in this order):", "",
              termination_categories_markdown(summary),
              *mix_markdown(action_mix_table(records), "`ditaeval failures` writes them to action_mix.csv")]
    atomic_write_text(out / "report.md", "\n".join(lines))
    return out
