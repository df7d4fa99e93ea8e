"""The navigation screening's table (reports/navigation): one row per training, as markdown.

    python scripts/navigation_table.py NAME=FOLDER|NAME=OWN,ORACLE [...]

Each FOLDER holds ``own/`` (``ditaeval run --agent mjolnir-o --policy ...``) and ``oracle/``
(the same policy as ``mjolnir-o+oracle-stop``, after ``ditaeval failures``); OWN,ORACLE name
those two run folders (e.g. the shipped agent's runs of scripts/make_reports.sh). Columns: the
agent's own SR and SPL; its oracle-stop SR; of the oracle-stop failures, the share stuck on
an obstacle; and over every oracle-stop episode's steps, the blocked MoveAhead share, the
RotateLeft share of the turns and the distinct states per step (``evaluate/action_mix.py``).
The paired tests and the seed intervals are ``ditaeval table --method``'s
(scripts/navigation_screening.sh).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd

from ditaeval.evaluate.formatting import percent
from ditaeval.evaluate.run_folder import load_run, read_summary
from ditaeval.evaluate.terminal import markdown_table

HEADER = ["training", "SR %", "SPL %", "oracle-stop SR %", "stuck of its failures %", "blocked MoveAhead %",
          "RotateLeft of turns %", "distinct states / step"]


def run_folders(text: str) -> tuple[Path, Path]:
    """FOLDER -> (FOLDER/own, FOLDER/oracle); OWN,ORACLE -> (OWN, ORACLE)."""
    own, comma, oracle = text.partition(",")
    return (Path(own), Path(oracle)) if comma else (Path(text) / "own", Path(text) / "oracle")


def failure_measures(folder: Path) -> dict:
    """From a run's ``ditaeval failures`` files: ``failures`` and ``stuck`` (how many of them
    are stuck on an obstacle), and over every step of its episodes ``blocked_move_share``,
    ``rotate_left_of_turns`` and ``distinct_states_per_step`` (fractions; states per step)."""
    counts = pd.read_csv(folder / "failure_counts.csv")
    overall = counts[counts["room"] == "all"].set_index("category")["count"]
    mix = pd.read_csv(folder / "action_mix.csv")
    every_step = mix[(mix["group"] == "all") & (mix["scope"] == "all_steps")].iloc[0]
    return {"failures": int(overall.sum()), "stuck": int(overall.get("stuck_on_obstacle", 0)),
            **{name: float(every_step[name])
               for name in ("blocked_move_share", "rotate_left_of_turns", "distinct_states_per_step")}}


def stuck_share(measures: dict) -> str:
    """``75.9 (221 of 291)``: the stuck share of the failures, with the counts."""
    failures, stuck = measures["failures"], measures["stuck"]
    return f"{percent(stuck / failures if failures else None)} ({stuck} of {failures})"


def row(name: str, own_folder: Path, oracle_folder: Path) -> list[str]:
    own = read_summary(load_run(own_folder))["all"]
    oracle = read_summary(load_run(oracle_folder))["all"]
    measures = failure_measures(oracle_folder)
    return [name, percent(own["sr"]), percent(own["spl"]), percent(oracle["sr"]), stuck_share(measures),
            percent(measures["blocked_move_share"]), percent(measures["rotate_left_of_turns"]),
            f"{measures['distinct_states_per_step']:.2f}"]


def main() -> None:
    pairs = [argument.split("=", 1) for argument in sys.argv[1:]]
    if not pairs or any(len(pair) != 2 for pair in pairs):
        sys.exit(__doc__)
    print(markdown_table(HEADER, [row(name, *run_folders(folders)) for name, folders in pairs]), end="")


if __name__ == "__main__":
    main()
