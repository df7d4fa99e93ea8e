"""``ditaeval failures RUN``: one failure category per failed episode of a run, and how
each agent moves (``action_mix.py``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from ditaeval.cliutil import CacheDir, DataDir, Json, count, number, user_errors


@user_errors
def failures_command(
    run: Annotated[Path, typer.Argument(help="A run folder made by `ditaeval run`.")],
    narrow_goal_positions: Annotated[int | None, count(
        "--narrow-goal-positions", low=0,
        help="A goal region covering at most this many grid positions counts as narrow "
             "(needs_precise_path); default 20 (1.25 m^2).")] = None,
    stuck_share: Annotated[float | None, number(
        "--stuck-share", low=0.0, high=1.0,
        help="A run-out episode whose MoveAhead actions after first sight were blocked at "
             "least this often is stuck_on_obstacle (0 .. 1); default 0.5.")] = None,
    examples_per_category: Annotated[int, count("--examples", help="Example ids per category.", low=0)] = 5,
    data_dir: DataDir = None, cache_dir: CacheDir = None, as_json: Json = False,
) -> None:
    """Sort failed episodes into failure categories.

    Every failed episode of RUN gets one failure category; counts per room and agent.

    Prints, per agent, how it moves too: its action mix (all steps, after first sight), the
    RotateLeft share of its turns, distinct states per step, blocked MoveAhead share. Writes
    failures.md, failures.csv (one row per failed episode), failure_counts.csv,
    action_mix.csv and failures.png into RUN.
    """
    from ditaeval.evaluate.action_mix import action_mix_table, json_rows
    from ditaeval.evaluate.failures import (
        DEFAULT_NARROW_GOAL_POSITIONS,
        DEFAULT_STUCK_SHARE,
        categorize_records,
        category_counts,
        examples,
        goal_regions,
        write_failure_report,
    )
    from ditaeval.evaluate.run_folder import SUMMARY_FILE, load_run, read_summary

    if narrow_goal_positions is None:
        narrow_goal_positions = DEFAULT_NARROW_GOAL_POSITIONS
    if stuck_share is None:
        stuck_share = DEFAULT_STUCK_SHARE
    loaded = load_run(run)
    if (loaded.folder / SUMMARY_FILE).is_file():
        read_summary(loaded)  # a summary of other episodes than episodes.jsonl is refused
    records = list(loaded.records)
    world = loaded.open_world(data_dir, cache_dir)  # the same scenes as the run's, or refused
    failures = categorize_records(records, goal_regions(world, records), narrow_goal_positions, stuck_share)
    counts = category_counts(failures)
    mix = action_mix_table(records)
    paths = write_failure_report(loaded.folder, failures, counts, mix, loaded.name, narrow_goal_positions,
                                 stuck_share)
    if as_json:
        typer.echo(json.dumps({"failures": len(failures), "counts": counts.to_dict("records"),
                               "examples": examples(failures, examples_per_category),
                               "action_mix": json_rows(mix), "files": [str(p) for p in paths]},
                              sort_keys=True))
        return
    from ditaeval.evaluate.formatting import terminal_width

    typer.echo(report_text(run, len(records), failures, counts, mix, examples_per_category, paths,
                           terminal_width()))


def report_text(run: Path, episodes: int, failures, counts, mix, examples_per_category: int,
                paths: list[Path], width: int) -> str:
    """The terminal report, lines of at most ``width`` columns that never split a number
    (``terminal.text_table``, ``formatting.fold``): per agent its categories per room, example
    ids and how it moves (``action_mix.mix_cells``), then the decision order."""
    from ditaeval.evaluate.action_mix import mix_cells
    from ditaeval.evaluate.failures import CATEGORY_LABELS, FAILURE_CATEGORIES, category_cells, examples
    from ditaeval.evaluate.formatting import fold
    from ditaeval.evaluate.terminal import text_table

    blocks = [fold(f"{len(failures)} failed episodes of {episodes} in {run}", width)]
    for agent in sorted(mix["agent"].unique()):
        if agent in set(counts["agent"]):
            blocks += ["", f"failure categories: {agent}", text_table(*category_cells(counts, agent), width)]
            sample = examples(failures[failures["agent"] == agent], examples_per_category)
            blocks += [fold(f"examples of {category}: {', '.join(map(str, ids))}", width)
                       for category, ids in sample.items() if ids]
        blocks += ["", f"how {agent} moves", text_table(*mix_cells(mix, agent), width)]
    blocks += [""] + [fold(f"{position}. {category}: {CATEGORY_LABELS[category]}", width)
               for position, category in enumerate(FAILURE_CATEGORIES, start=1)]
    blocks.append(fold(f"open one with `ditaeval view episode ID --run {run}`; wrote "
                       + ", ".join(p.name for p in paths) + f" in {run}", width))
    return "\n".join(blocks)
