"""Success rate, SPL and the paper's tables, computed from episode records.

The per-episode figures come from the records themselves (``success``, ``length``,
``spl``, ``optimal_length``, ``ended_by``), so anyone can recompute a summary from
``episodes.jsonl``. SPL is step based (the original protocol): S * L / max(length, L).
Figures are fractions in [0, 1] in ``summary.json`` and percentages in the tables.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from ditaeval.evaluate.formatting import interval, percent
from ditaeval.evaluate.stats import (
    CONFIDENCE,
    DEFAULT_BOOTSTRAP_SEED,
    DEFAULT_RESAMPLES,
    hierarchical_bootstrap,
    wilson_interval,
)
from ditaeval.evaluate.termination import (
    TERMINATION_CATEGORIES,
    TERMINATION_LABELS,
    flat_metrics,
    termination_summary,
)
from ditaeval.world.classes import ROOM_LABELS

LONG_EPISODE = 5  # the paper's "L >= 5" columns
DIGITS = 6
TABLE2_ROOMS = ("Bathroom", "Bedroom", "Kitchen", "Living_Room")  # the paper's column order
OUTCOME_COLUMNS = ("id", "key", "scene", "room", "target", "optimal_length", "success",
                   "length", "spl", "ended_by")


def outcome_frame(records: list[dict]) -> pd.DataFrame:
    """One row per episode with the outcome columns (no steps), in record order."""
    frame = pd.DataFrame([{name: record[name] for name in OUTCOME_COLUMNS} for record in records],
                         columns=list(OUTCOME_COLUMNS))
    return frame.astype({"success": bool, "length": np.int64, "optimal_length": np.int64,
                         "spl": np.float64})


def spl_values(success: np.ndarray, length: np.ndarray, optimal: np.ndarray) -> np.ndarray:
    """float64 [n]: S * L / max(length, L) per episode."""
    optimal = np.asarray(optimal, dtype=np.float64)
    return np.asarray(success, dtype=np.float64) * optimal / np.maximum(length, optimal)


def _round(value: float) -> float | None:
    return None if value is None or math.isnan(value) else round(float(value), DIGITS)


def group_metrics(success: np.ndarray, spl: np.ndarray, length: np.ndarray, by_done: np.ndarray,
                  scenes: np.ndarray, resamples: int = DEFAULT_RESAMPLES,
                  seed: int = DEFAULT_BOOTSTRAP_SEED, confidence: float = CONFIDENCE) -> dict:
    """SR with its Wilson interval, SPL with its scene-then-episode bootstrap interval,
    mean episode length (steps) and the share of episodes ended by Done, for n episodes."""
    success = np.asarray(success, dtype=bool)
    n = int(len(success))
    if n == 0:
        return {"n": 0, "successes": 0, "sr": None, "sr_ci": [None, None], "spl": None,
                "spl_ci": [None, None], "mean_length": None, "done_share": None}
    spl = np.asarray(spl, dtype=np.float64)
    sr_low, sr_high = wilson_interval(int(success.sum()), n, confidence)
    spl_low, spl_high = hierarchical_bootstrap(spl, scenes, resamples, seed, confidence)
    return {
        "n": n, "successes": int(success.sum()),
        "sr": _round(success.mean()), "sr_ci": [_round(sr_low), _round(sr_high)],
        "spl": _round(spl.mean()), "spl_ci": [_round(spl_low), _round(spl_high)],
        "mean_length": _round(np.mean(length)), "done_share": _round(np.mean(by_done)),
    }


def summarize(records: list[dict], resamples: int = DEFAULT_RESAMPLES,
              seed: int = DEFAULT_BOOTSTRAP_SEED, confidence: float = CONFIDENCE) -> dict:
    """The figures of ``summary.json``: all episodes, L >= 5, per room, target and scene;
    ``termination`` holds the same groups' termination figures (``evaluate/termination.py``)."""
    frame = outcome_frame(records)

    def metrics_of(rows: pd.DataFrame) -> dict:
        return group_metrics(rows["success"].to_numpy(), rows["spl"].to_numpy(),
                             rows["length"].to_numpy(), (rows["ended_by"] == "done").to_numpy(),
                             rows["scene"].to_numpy(), resamples, seed, confidence)

    per_room = {room: metrics_of(rows) for room, rows in frame.groupby("room", sort=True)}
    rooms = [per_room[room] for room in TABLE2_ROOMS if room in per_room]
    agents = sorted({record["agent"] for record in records})
    return {
        "agent": agents[0] if len(agents) == 1 else agents,
        "episodes": int(len(frame)),
        "all": metrics_of(frame),
        f"L>={LONG_EPISODE}": metrics_of(frame[frame["optimal_length"] >= LONG_EPISODE]),
        "per_room": per_room,
        "per_target": {t: metrics_of(rows) for t, rows in frame.groupby("target", sort=True)},
        "per_scene": {s: metrics_of(rows) for s, rows in frame.groupby("scene", sort=True)},
        # Table 2's "Avg." column: the mean of the room figures, as in the paper.
        "room_average": {
            "rooms": len(rooms),
            "sr": _round(np.mean([m["sr"] for m in rooms])) if rooms else None,
            "spl": _round(np.mean([m["spl"] for m in rooms])) if rooms else None,
        },
        "intervals": {"sr": "wilson", "spl": "bootstrap: scenes, then episodes within scenes",
                      "resamples": resamples, "seed": seed, "confidence": confidence},
        "termination": termination_summary(records, LONG_EPISODE),
    }


# -- tables ------------------------------------------------------------------------------------
def _md_row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def table1_markdown(summaries: list[dict]) -> str:
    """Paper Table 1: rows = agents; SR and SPL (%) over all episodes and over L >= 5."""
    long_key = f"L>={LONG_EPISODE}"
    lines = [_md_row(["Agent", "SR (all)", "SPL (all)", f"SR (L>={LONG_EPISODE})",
                      f"SPL (L>={LONG_EPISODE})"]), _md_row(["---"] + ["---:"] * 4)]
    for summary in summaries:
        cells = [str(summary["agent"])]
        for group in ("all", long_key):
            m = summary[group]
            cells += [f"{percent(m['sr'])} {interval(m['sr_ci'])} (n={m['n']})",
                      f"{percent(m['spl'])} {interval(m['spl_ci'])} (n={m['n']})"]
        lines.append(_md_row(cells))
    return "\n".join(lines) + "\n"


def table2_markdown(summaries: list[dict]) -> str:
    """Paper Table 2: rows = agents; SR and SPL (%) per room type and their average."""
    rooms = [r for r in TABLE2_ROOMS if any(r in s["per_room"] for s in summaries)]
    header = ["Agent"]
    for room in rooms:
        header += [f"{ROOM_LABELS[room]} SR", f"{ROOM_LABELS[room]} SPL"]
    header += ["Avg. SR", "Avg. SPL"]
    lines = [_md_row(header), _md_row(["---"] + ["---:"] * (len(header) - 1))]
    for summary in summaries:
        cells = [str(summary["agent"])]
        for room in rooms:
            m = summary["per_room"].get(room)
            if m is None:
                cells += ["-", "-"]
                continue
            cells += [f"{percent(m['sr'])} {interval(m['sr_ci'])} (n={m['n']})",
                      f"{percent(m['spl'])} {interval(m['spl_ci'])} (n={m['n']})"]
        average = summary["room_average"]
        rooms_note = f"({average['rooms']} room{'s' if average['rooms'] != 1 else ''})"
        cells += [f"{percent(average['sr'])} {rooms_note}", f"{percent(average['spl'])} {rooms_note}"]
        lines.append(_md_row(cells))
    return "\n".join(lines) + "\n"


def _termination_groups(summary: dict) -> list[tuple[str, dict]]:
    """(label, termination figures): all episodes, then the rooms in Table 2's order."""
    termination = summary["termination"]
    return [("All", termination["all"])] + [(ROOM_LABELS[room], termination["per_room"][room])
                                            for room in TABLE2_ROOMS if room in termination["per_room"]]


def _percent(value: float | None) -> str:
    """A share with its percent sign: ``0.25`` -> ``25.0%``."""
    return "-" if value is None else f"{percent(value)}%"


def _count_share(section: dict) -> str:
    return "-" if section["share"] is None else f"{section['episodes']} ({_percent(section['share'])})"


def _steps_share(after: dict) -> str:
    if after["episodes"] == 0:
        return "-"
    return f"{after['mean_steps_to_end']:.1f} ({_percent(after['mean_share_of_length'])})"


def _number(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def termination_markdown(summaries: list[dict]) -> str:
    """Termination: rows = (agent, all episodes or a room); counts with percent of episodes."""
    lines = [_md_row(["Agent", "Group", "n", "ever detected", "ever visible", "SR if visible",
                      "after first sight", "after first visible", "policy Done / ep.",
                      "Done / ep.", "Done on nothing", "Done too far", "judge vetoes",
                      "fused Done"]), _md_row(["---", "---"] + ["---:"] * 12)]
    for summary in summaries:
        for label, m in _termination_groups(summary):
            vetoes, calls = m["judge_vetoes"], m["done_calls"]
            lines.append(_md_row([
                str(summary["agent"]), label, str(m["n"]), _count_share(m["ever_detected"]),
                _count_share(m["ever_visible"]), _percent(m["ever_visible"]["sr"]),
                _steps_share(m["after_first_detected"]), _steps_share(m["after_first_visible"]),
                _number(calls["policy_done_per_episode"]), _number(calls["done_taken_per_episode"]),
                _count_share(m["done_on_nothing"]), _count_share(m["done_too_far"]),
                "-" if vetoes["share"] is None else
                f"{vetoes['steps']} in {vetoes['episodes']} ({_percent(vetoes['share'])})",
                _count_share(m["fused_done"])]))
    return "\n".join(lines) + "\n"


TERMINATION_NOTE = (
    "Episodes (percent of the row's n episodes) unless noted, read from the steps (a step's "
    "state is the one before its action). Ever detected / visible: at some step. First sight = "
    "the first step with the target detected; \"after\" = the mean number of steps from that "
    "step to the end, Done included (mean share of the episode length), over the episodes where "
    "it happened. Policy Done = steps where the policy's own draw was Done (- without a "
    "policy); Done on nothing = Done with the target neither detected nor visible; Done too far = Done with the "
    "target detected but not visible; judge vetoes = steps where the policy drew Done and the "
    "judge said go on (steps in episodes); fused Done = Done by p_d + p_lambda >= threshold.")


def termination_categories_markdown(summary: dict) -> str:
    """Episodes per termination category (count and percent), all episodes and per room."""
    groups = _termination_groups(summary)
    lines = [_md_row(["category", "meaning"] + [label for label, _ in groups]),
             _md_row(["---", "---"] + ["---:"] * len(groups))]
    for category in TERMINATION_CATEGORIES:
        cells = [f"{m['categories'][category]} ({_percent(m['categories'][category] / m['n'])})"
                 if m["n"] else "-" for _, m in groups]
        lines.append(_md_row([category, TERMINATION_LABELS[category]] + cells))
    return "\n".join(lines) + "\n"


def tables_markdown(summaries: list[dict], title: str) -> str:
    """``tables.md``: both tables, percentages with 95% intervals and episode counts, then
    the termination table."""
    return (f"# {title}\n\n"
            "Percent. SR intervals: Wilson 95%; SPL intervals: 95% bootstrap over scenes, then "
            "episodes within scenes; n = episodes.\n\n"
            "## Table 1: all episodes and episodes with optimal length L >= 5\n\n"
            f"{table1_markdown(summaries)}\n"
            "## Table 2: by room type (Avg. = mean of the room figures)\n\n"
            f"{table2_markdown(summaries)}\n"
            "## Termination\n\n"
            f"{TERMINATION_NOTE}\n\n"
            f"{termination_markdown(summaries)}")


def tables_frame(summaries: list[dict]) -> pd.DataFrame:
    """``tables.csv``: long form, one row per (agent, group, metric), fractions; the rows of
    table ``termination`` (after Tables 1 and 2) have no interval, n = the episodes the
    figure is over."""
    rows = []
    for summary in summaries:
        groups = [("table1", "all", summary["all"]),
                  ("table1", f"L>={LONG_EPISODE}", summary[f"L>={LONG_EPISODE}"])]
        groups += [("table2", room, summary["per_room"][room]) for room in TABLE2_ROOMS
                   if room in summary["per_room"]]
        for table, group, m in groups:
            for metric in ("sr", "spl"):
                rows.append({"table": table, "agent": str(summary["agent"]), "group": group,
                             "metric": metric, "value": m[metric], "ci_low": m[f"{metric}_ci"][0],
                             "ci_high": m[f"{metric}_ci"][1], "n": m["n"]})
        average = summary["room_average"]
        for metric in ("sr", "spl"):
            rows.append({"table": "table2", "agent": str(summary["agent"]), "group": "Avg.",
                         "metric": metric, "value": average[metric], "ci_low": None,
                         "ci_high": None, "n": summary["episodes"]})
        termination = summary["termination"]
        groups = [("all", termination["all"]), (f"L>={LONG_EPISODE}", termination[f"L>={LONG_EPISODE}"])]
        groups += [(room, termination["per_room"][room]) for room in TABLE2_ROOMS
                   if room in termination["per_room"]]
        for group, m in groups:
            rows += [{"table": "termination", "agent": str(summary["agent"]), "group": group,
                      "metric": metric, "value": value, "ci_low": None, "ci_high": None, "n": n}
                     for metric, value, n in flat_metrics(m)]
    return pd.DataFrame(rows, columns=["table", "agent", "group", "metric", "value", "ci_low",
                                       "ci_high", "n"])


def tables_csv(summaries: list[dict]) -> str:
    return tables_frame(summaries).to_csv(index=False, float_format="%.6f", lineterminator="\n")
