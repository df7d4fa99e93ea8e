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

from ditaeval.evaluate.stats import (
    CONFIDENCE,
    DEFAULT_BOOTSTRAP_SEED,
    DEFAULT_RESAMPLES,
    hierarchical_bootstrap,
    wilson_interval,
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
    """The figures of ``summary.json``: all episodes, L >= 5, per room, target and scene."""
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
    }


# -- tables ------------------------------------------------------------------------------------
def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def _ci(interval: list) -> str:
    if interval[0] is None:
        return "-"
    return f"[{100 * interval[0]:.1f}, {100 * interval[1]:.1f}]"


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
            cells += [f"{_pct(m['sr'])} {_ci(m['sr_ci'])} (n={m['n']})",
                      f"{_pct(m['spl'])} {_ci(m['spl_ci'])} (n={m['n']})"]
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
            cells += [f"{_pct(m['sr'])} {_ci(m['sr_ci'])} (n={m['n']})",
                      f"{_pct(m['spl'])} {_ci(m['spl_ci'])} (n={m['n']})"]
        average = summary["room_average"]
        rooms_note = f"({average['rooms']} room{'s' if average['rooms'] != 1 else ''})"
        cells += [f"{_pct(average['sr'])} {rooms_note}", f"{_pct(average['spl'])} {rooms_note}"]
        lines.append(_md_row(cells))
    return "\n".join(lines) + "\n"


def tables_markdown(summaries: list[dict], title: str) -> str:
    """``tables.md``: both tables, percentages with 95% intervals and episode counts."""
    return (f"# {title}\n\n"
            "Percent. SR intervals: Wilson 95%; SPL intervals: 95% bootstrap over scenes, then "
            "episodes within scenes; n = episodes.\n\n"
            "## Table 1: all episodes and episodes with optimal length L >= 5\n\n"
            f"{table1_markdown(summaries)}\n"
            "## Table 2: by room type (Avg. = mean of the room figures)\n\n"
            f"{table2_markdown(summaries)}")


def tables_frame(summaries: list[dict]) -> pd.DataFrame:
    """``tables.csv``: long form, one row per (agent, group, metric), fractions."""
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
    return pd.DataFrame(rows, columns=["table", "agent", "group", "metric", "value", "ci_low",
                                       "ci_high", "n"])


def tables_csv(summaries: list[dict]) -> str:
    return tables_frame(summaries).to_csv(index=False, float_format="%.6f", lineterminator="\n")
