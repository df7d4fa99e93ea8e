"""How figures read: percent, interval and p-value cells, and the terminal summary of a run.

Figures are fractions in [0, 1] in the results files; every table and terminal line shows
them as percent with one decimal through these cells, so a number looks the same wherever
it is printed. Terminal output is made of short lines (at most ``TERMINAL_WIDTH`` columns)
that are folded only at spaces, so no number is ever split over two lines.
"""

from __future__ import annotations

import math
import shutil
import textwrap

from ditaeval.world.classes import ROOM_LABELS

TERMINAL_WIDTH = 80


def _missing(value) -> bool:
    """None (nothing to measure) or NaN (a statistic of no episodes)."""
    return value is None or (isinstance(value, float) and math.isnan(value))


def percent(value: float | None) -> str:
    """``0.575`` -> ``57.5``; ``None`` or NaN (no episodes) -> ``-``."""
    return "-" if _missing(value) else f"{100 * value:.1f}"


def interval(bounds) -> str:
    """``[0.544, 0.605]`` -> ``[54.4, 60.5]`` (``-`` when there is none: None or NaN bounds)."""
    if bounds is None or _missing(bounds[0]):
        return "-"
    return f"[{100 * bounds[0]:.1f}, {100 * bounds[1]:.1f}]"


def percent_interval(value: float | None, bounds) -> str:
    """``57.5 [54.4, 60.5]``."""
    return percent(value) if value is None else f"{percent(value)} {interval(bounds)}"


def signed_interval(difference: float, low: float, high: float) -> str:
    """A difference of fractions with its interval in points: ``+1.7 [-2.1, +5.6]``."""
    return f"{100 * difference:+.1f} [{100 * low:+.1f}, {100 * high:+.1f}]"


def p_value(p: float, digits: int = 2) -> str:
    """``digits`` significant digits, in the e-notation Python gives small values (``3e-06``);
    ``-`` for NaN (no test: the reference row)."""
    return "-" if _missing(p) else f"{p:.{digits}g}"


def per_thousand(value: float) -> str:
    """A rate per 1000 steps with one decimal; ``-`` for NaN."""
    return "-" if _missing(value) else f"{value:.1f}"


def terminal_width() -> int:
    """The width to fold terminal output to: the terminal's (``COLUMNS`` first), at most 120
    and at least 40."""
    return max(40, min(120, shutil.get_terminal_size((TERMINAL_WIDTH, 24)).columns))


def fold(text: str, width: int | None = None, indent: str = "  ") -> str:
    """``text`` with each line longer than ``width`` folded at spaces (continuations
    indented); a single word longer than the width (a long path) stays whole."""
    width = width or terminal_width()
    lines = []
    for line in text.splitlines():
        if len(line) <= width:
            lines.append(line)
            continue
        lines += textwrap.wrap(line, width, subsequent_indent=indent, break_long_words=False,
                               break_on_hyphens=False)
    return "\n".join(lines)


def run_summary_lines(summary: dict, title: str) -> list[str]:
    """A run's results in a few short lines: SR and SPL with their intervals over all
    episodes, L >= 5 and each room (one line each), the room average, and how episodes
    ended. Each line is at most 60 columns wide."""
    def row(label: str, group: dict) -> str:
        return (f"{label:<12} {group['n']:>5}  {percent_interval(group['sr'], group['sr_ci']):<18}  "
                f"{percent_interval(group['spl'], group['spl_ci'])}")

    long_key = next(key for key in summary if key.startswith("L>="))
    lines = [title, f"{'':<12} {'n':>5}  {'SR [95% CI]':<18}  SPL [95% CI]",
             row("all", summary["all"]), row(long_key.replace(">=", " >= "), summary[long_key])]
    lines += [row(ROOM_LABELS.get(room, room), group) for room, group in summary["per_room"].items()]
    average = summary["room_average"]
    if average["rooms"] > 1:
        lines.append(f"{'room average':<12} {'':>5}  {percent(average['sr']):<18}  {percent(average['spl'])}")
    everything = summary["all"]
    if everything["n"]:
        lines.append(f"ended by Done {percent(everything['done_share'])}%, "
                     f"mean length {everything['mean_length']:.1f} steps")
    return lines
