"""The navigation study's goal (reports/navigation/README.md, "The goal") checked on test runs.

    python scripts/navigation_goal.py ORACLE_STOP_RUN AGENT_RUN SHIPPED_ORACLE_STOP_RUN

ORACLE_STOP_RUN: the lever's MJOLNIR-o with the oracle stop; AGENT_RUN: the lever's DITA;
SHIPPED_ORACLE_STOP_RUN: the shipped MJOLNIR-o + oracle stop, whose stuck share is the one to
halve. Each folder after ``ditaeval failures``. Prints one markdown row per goal: the run's
agent, the goal, what the run measures and whether it meets it. The SR and SPL goals are
read on the point estimates (their 95% intervals beside them).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # navigation_table, beside this script

from navigation_table import failure_measures, stuck_share  # noqa: E402

from ditaeval.evaluate.formatting import percent, percent_interval  # noqa: E402
from ditaeval.evaluate.run_folder import load_run, read_summary  # noqa: E402
from ditaeval.evaluate.terminal import markdown_table  # noqa: E402

HEADER = ["run", "goal", "measured %", "met"]
ORACLE_STOP_SR, AGENT_SR, AGENT_SPL = 0.80, 0.70, 0.25
MIN_TURN_SHARE = 0.10  # each turning direction, of the turns


def at_least(summary: dict, metric: str, target: float) -> tuple[str, str, str, bool]:
    """(agent, goal, measured, met) of ``metric`` (sr or spl) over the run's episodes."""
    group = summary["all"]
    return (summary["agent"], f"{metric.upper()} >= {percent(target)}",
            percent_interval(group[metric], group[f"{metric}_ci"]), group[metric] >= target)


def both_turns(agent: str, measures: dict) -> tuple[str, str, str, bool]:
    left = measures["rotate_left_of_turns"]
    return (agent, f"each turn >= {percent(MIN_TURN_SHARE)} of the turns", f"RotateLeft {percent(left)}",
            MIN_TURN_SHARE <= left <= 1 - MIN_TURN_SHARE)


def goals(oracle_folder: Path, agent_folder: Path, shipped_folder: Path) -> list[tuple[str, str, str, bool]]:
    """(agent, goal, measured, met) for each goal."""
    oracle, agent = (read_summary(load_run(folder)) for folder in (oracle_folder, agent_folder))
    lever, shipped = failure_measures(oracle_folder), failure_measures(shipped_folder)
    shipped_share = shipped["stuck"] / shipped["failures"]
    lever_share = lever["stuck"] / lever["failures"] if lever["failures"] else 0.0
    halved = (oracle["agent"], f"stuck share of the failures <= {percent(shipped_share / 2)} (half of the "
                               f"shipped {stuck_share(shipped)})", stuck_share(lever), lever_share <= shipped_share / 2)
    return [at_least(oracle, "sr", ORACLE_STOP_SR), at_least(agent, "sr", AGENT_SR), at_least(agent, "spl", AGENT_SPL),
            halved, both_turns(oracle["agent"], lever), both_turns(agent["agent"], failure_measures(agent_folder))]


def main() -> None:
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    rows = [[agent, goal, measured, "yes" if met else "no"]
            for agent, goal, measured, met in goals(*map(Path, sys.argv[1:]))]
    print(markdown_table(HEADER, rows), end="")


if __name__ == "__main__":
    main()
