"""``ditaeval run``, ``ditaeval compare`` and ``ditaeval report``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ditaeval.agents.shipped import AGENT_NAMES
from ditaeval.cliutil import BatchSize, CacheDir, DataDir, PerScene, Seed, Threshold, WorldSeed, user_errors
from ditaeval.errors import DitaevalError
from ditaeval.world.episodes import DEFAULT_PER_SCENE


@user_errors
def run_command(
    split: Annotated[str | None, typer.Option("--split", help="train, test or val.")] = "test",
    agent: Annotated[str, typer.Option("--agent", help=f"One of {', '.join(AGENT_NAMES)}.")] = "dita",
    policy: Annotated[Path | None, typer.Option(
        "--policy", help="Policy checkpoint (default: the shipped one in checkpoints/).")] = None,
    judge: Annotated[Path | None, typer.Option(
        "--judge", help="Judge checkpoint of dita (default: checkpoints/dita/judge.safetensors).")] = None,
    threshold: Threshold = 1.5,
    data_dir: DataDir = None,
    scenes: Annotated[list[str] | None, typer.Option("--scenes", help="Only these scenes.")] = None,
    per_scene: PerScene = DEFAULT_PER_SCENE,
    seed: Seed = 0,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Run folder (default runs/<agent>-<split>-s<seed>).")] = None,
    resume: Annotated[bool, typer.Option(
        "--resume", help="Finish an interrupted run in --out (or check a finished one).")] = False,
    batch_size: BatchSize = 256,
    cache_dir: CacheDir = None,
    world_seed: WorldSeed = 0,
    jobs: Annotated[int | None, typer.Option(
        "--jobs", help="Processes for the episodes (default: one per CPU, from 200 episodes "
                       "each; results do not depend on it).")] = None,
) -> None:
    """Evaluate an agent on a split: episodes.jsonl, summary.json, the paper's tables."""
    from ditaeval.evaluate.runner import RunConfig, run  # numpy, the world: after the options' checks

    config = RunConfig(split=split, agent=agent, threshold=threshold, scenes=scenes or None,
                       per_scene=per_scene, seed=seed,
                       data_dir=str(data_dir) if data_dir is not None else None,
                       world_seed=world_seed, policy=str(policy) if policy else None,
                       judge=str(judge) if judge else None)
    result = run(config, out=out, resume=resume, batch_size=batch_size, cache_dir=cache_dir, jobs=jobs)
    typer.echo((result.out / "tables.md").read_text(encoding="utf-8"))
    rate = result.new_episodes / result.seconds if result.seconds > 0 else float("nan")
    typer.echo(f"{result.episodes} episodes ({result.new_episodes} new) in {result.seconds:.1f} s "
               f"({rate:.1f} new episodes/s) -> {result.out}/")


@user_errors
def compare_command(
    run_a: Annotated[Path, typer.Argument(help="Run folder A (the baseline).")],
    run_b: Annotated[Path, typer.Argument(help="Run folder B.")],
    out: Annotated[Path | None, typer.Option("--out", help="Also write the markdown here.")] = None,
) -> None:
    """Paired comparison of two runs on their shared episodes (B minus A)."""
    from rich.console import Console
    from rich.table import Table

    from ditaeval.evaluate.report import compare_markdown, compare_runs
    from ditaeval.io import atomic_write_text

    comparison = compare_runs(run_a, run_b)
    table = Table("episodes", "n", "SR A", "SR B", "SR B-A [95% CI]", "McNemar p",
                  "SPL A", "SPL B", "SPL B-A [95% CI]",
                  title=f"{comparison['a']['label']} (A) vs {comparison['b']['label']} (B)")
    for row in comparison["rows"]:
        table.add_row(row["group"], str(row["n"]), f"{100 * row['sr_a']:.1f}",
                      f"{100 * row['sr_b']:.1f}", _diff_cell(row["sr_diff"]),
                      f"{row['mcnemar']['p_value']:.4g}", f"{100 * row['spl_a']:.1f}",
                      f"{100 * row['spl_b']:.1f}", _diff_cell(row["spl_diff"]))
    console = Console()
    console.print(table)
    for note in comparison["notes"]:
        console.print(note, markup=False)
    if out is not None:
        atomic_write_text(out, compare_markdown(comparison))
        console.print(f"written {out}", markup=False)


def _diff_cell(diff: dict) -> str:
    return (f"{100 * diff['difference']:+.1f} "
            f"[{100 * diff['low']:+.1f}, {100 * diff['high']:+.1f}]")


@user_errors
def report_command(
    run_dir: Annotated[Path, typer.Argument(help="A finished run folder.")],
    out: Annotated[Path | None, typer.Option(
        "--out", help="Report folder (default reports/<run folder name>).")] = None,
) -> None:
    """Markdown report of a run: the tables and figures (SR/SPL per room, L histogram)."""
    from ditaeval.evaluate.report import write_report

    if not run_dir.is_dir():
        raise DitaevalError(f"{run_dir}: no such run folder")
    folder = write_report(run_dir, out if out is not None else Path("reports") / run_dir.resolve().name)
    typer.echo(f"written {folder / 'report.md'}")



@user_errors
def table_command(
    runs: Annotated[list[Path], typer.Argument(help="Run folders, one row each, in this order.")],
    against: Annotated[Path | None, typer.Option(
        "--against", help="Reference run: every other row is paired against it (McNemar, Holm).")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Also write the markdown (and a .json beside it).")] = None,
) -> None:
    """Table 1 of several runs: SR / SPL with intervals, L >= 5, paired tests against --against."""
    from ditaeval.evaluate.method_table import method_rows, method_table_markdown, run_summary
    from ditaeval.io import atomic_write_json, atomic_write_text

    for folder in [*runs, *([against] if against else [])]:
        if not folder.is_dir():
            raise DitaevalError(f"{folder}: no such run folder")
    rows = method_rows(runs, against)
    markdown = method_table_markdown(rows, run_summary(against)["agent"] if against is not None else None)
    typer.echo(markdown)
    if out is not None:
        atomic_write_text(out, markdown)
        atomic_write_json(out.with_suffix(".json"), {"against": str(against) if against else None, "rows": rows})
        typer.echo(f"written {out}")
