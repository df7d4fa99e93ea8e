"""``ditaeval failures RUN``: one failure category per failed episode of a run."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from ditaeval.cliutil import CacheDir, DataDir, Json, count, number, user_errors
from ditaeval.errors import DitaevalError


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
    """Give every failed episode of RUN one failure category; counts per room and agent.

    Writes failures.md, failures.csv (one row per failed episode), failure_counts.csv and
    failures.png into RUN.
    """
    from ditaeval.evaluate.failures import (
        CATEGORY_LABELS,
        DEFAULT_NARROW_GOAL_POSITIONS,
        DEFAULT_STUCK_SHARE,
        FAILURE_CATEGORIES,
        categorize_records,
        category_counts,
        examples,
        goal_regions,
        write_failure_report,
    )
    from ditaeval.evaluate.run_folder import load_run
    from ditaeval.world.classes import ROOM_LABELS

    if narrow_goal_positions is None:
        narrow_goal_positions = DEFAULT_NARROW_GOAL_POSITIONS
    if stuck_share is None:
        stuck_share = DEFAULT_STUCK_SHARE
    loaded = load_run(run)
    records = list(loaded.records)
    world = loaded.open_world(data_dir, cache_dir)  # the same scenes as the run's, or refused
    failures = categorize_records(records, goal_regions(world, records), narrow_goal_positions, stuck_share)
    summary_path = loaded.folder / "summary.json"
    if summary_path.is_file():
        try:
            overall = json.loads(summary_path.read_text(encoding="utf-8"))["all"]
            expected = int(overall["n"]) - int(overall["successes"])
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            raise DitaevalError(f"{summary_path} is not a ditaeval summary; rerun "
                                "`ditaeval run --resume` to rewrite it") from None
        if expected != len(failures):
            raise DitaevalError(f"{summary_path} counts {expected} failures, episodes.jsonl "
                                f"{len(failures)}; rerun `ditaeval run --resume` to refresh it")
    counts = category_counts(failures)
    paths = write_failure_report(loaded.folder, failures, counts, loaded.name, narrow_goal_positions,
                                 stuck_share)
    if as_json:
        typer.echo(json.dumps({"failures": len(failures), "counts": counts.to_dict("records"),
                               "examples": examples(failures, examples_per_category),
                               "files": [str(p) for p in paths]}, sort_keys=True))
        return
    from rich.console import Console
    from rich.table import Table

    console = Console()
    console.print(f"[bold]{len(failures)}[/] failed episodes of {len(records)} in {run}")
    for agent in sorted(counts["agent"].unique()):
        part = counts[counts["agent"] == agent]
        rooms = list(dict.fromkeys(part["room"]))
        table = Table("category (in decision order)", *(ROOM_LABELS.get(r, r) for r in rooms),
                      "example ids", title=f"failure categories: {agent}")
        of_agent = failures[failures["agent"] == agent]
        sample = examples(of_agent, examples_per_category)
        for category in FAILURE_CATEGORIES:
            cells = []
            for room in rooms:
                row = part[(part["room"] == room) & (part["category"] == category)].iloc[0]
                cells.append(f"{row['count']} ({100 * row['share']:.1f}%)")
            table.add_row(category, *cells, ", ".join(map(str, sample[category])) or "-")
        console.print(table)
    for position, category in enumerate(FAILURE_CATEGORIES, start=1):
        console.print(f"[dim]{position}. {category}: {CATEGORY_LABELS[category]}[/]")
    console.print(f"open one with `ditaeval view episode ID --run {run}`; wrote "
                  + ", ".join(p.name for p in paths) + f" in {run}")
