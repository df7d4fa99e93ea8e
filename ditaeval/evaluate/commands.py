"""``ditaeval run``, ``ditaeval compare`` and ``ditaeval report``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ditaeval.agents.registry import AGENT_NAMES
from ditaeval.cliutil import (
    BatchSize,
    CacheDir,
    DataDir,
    PerScene,
    Scenes,
    Seed,
    Threshold,
    WorldSeed,
    scene_list,
    user_errors,
)
from ditaeval.errors import DitaevalError
from ditaeval.world.episodes import DEFAULT_PER_SCENE


@user_errors
def run_command(
    split: Annotated[str | None, typer.Option("--split", help="train, test or val.")] = "test",
    agent: Annotated[str, typer.Option("--agent", help=f"One of {', '.join(AGENT_NAMES)}; or a plug-in: "
                                                       "package.module:factory, or the name of an installed "
                                                       "ditaeval.agents entry point (docs/PLUGINS.md).")] = "dita",
    policy: Annotated[Path | None, typer.Option(
        "--policy", help="Policy checkpoint (default: the shipped one in checkpoints/).")] = None,
    judge: Annotated[Path | None, typer.Option(
        "--judge", help="Judge checkpoint of dita (default: checkpoints/dita/judge.safetensors).")] = None,
    threshold: Threshold = 1.5,
    agent_options: Annotated[list[str] | None, typer.Option(
        "--agent-option", metavar="KEY=VALUE",
        help="Handed to a plug-in's factory in its options (repeatable).")] = None,
    device: Annotated[str, typer.Option(
        "--device", help="Device handed to a plug-in's factory (cpu, cuda, cuda:N, mps); the shipped "
                         "agents run on cpu.")] = "cpu",
    data_dir: DataDir = None,
    scenes: Scenes = None,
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
    """Evaluate an agent on a split, with the paper's tables.

    Writes episodes.jsonl, summary.json, tables.md and tables.csv into the run folder; a
    finished folder with the same settings prints its results again."""
    from ditaeval.agents.plugins import check_device, parse_options
    from ditaeval.evaluate.formatting import fold, run_summary_lines
    from ditaeval.evaluate.runner import RunConfig, run  # numpy, the world: after the options' checks

    config = RunConfig(split=split, agent=agent, threshold=threshold, scenes=scene_list(scenes),
                       per_scene=per_scene, seed=seed,
                       data_dir=str(data_dir) if data_dir is not None else None,
                       world_seed=world_seed, policy=str(policy) if policy else None,
                       judge=str(judge) if judge else None,
                       agent_options=parse_options(agent_options), device=check_device(device))
    result = run(config, out=out, resume=resume, batch_size=batch_size, cache_dir=cache_dir, jobs=jobs)
    typer.echo(fold("\n".join(run_summary_lines(result.summary, result.title))))
    if result.already_complete:
        done = f"{result.out} was already complete ({result.episodes} episodes, same settings); nothing was run."
    else:
        rate = result.new_episodes / result.seconds if result.seconds > 0 else float("nan")
        done = (f"{result.episodes} episodes ({result.new_episodes} new) in {result.seconds:.1f} s "
                f"({rate:.1f} new episodes/s).")
    typer.echo(fold(done))
    typer.echo(fold(f"Full tables (Table 1, Table 2, termination): {result.out / 'tables.md'}; "
                    f"tables.csv, summary.json and episodes.jsonl beside it."))


MethodSpecs = Annotated[list[str] | None, typer.Option(
    "--method", help="NAME=RUN[,RUN...]: a method as its run folders, one per training seed "
                     "(repeatable; the runs share their episodes).")]


def _loaded_methods(specs: list[str]) -> list:
    """The methods of ``--method`` options (``method_runs.load_method``); names unique."""
    from ditaeval.evaluate.method_runs import load_method, parse_method

    parsed = [parse_method(spec) for spec in specs]
    names = [name for name, _ in parsed]
    if len(set(names)) != len(names):
        raise DitaevalError(f"--method names must differ (got {', '.join(names)})")
    for _, folders in parsed:
        _require_folders(folders)
    return [load_method(name, folders) for name, folders in parsed]


def _require_folders(folders: list[Path]) -> None:
    for folder in folders:
        if not folder.is_dir():
            raise DitaevalError(f"{folder}: no such run folder")


@user_errors
def compare_command(
    run_a: Annotated[Path | None, typer.Argument(metavar="RUN_A", help="Run folder A (the baseline).")] = None,
    run_b: Annotated[Path | None, typer.Argument(metavar="RUN_B", help="Run folder B.")] = None,
    methods: MethodSpecs = None,
    out: Annotated[Path | None, typer.Option("--out", help="Also write the markdown here.")] = None,
) -> None:
    """Compare two runs, or two methods over training seeds.

    Two runs: paired on their shared episodes (B minus A; McNemar, paired bootstrap). Two
    methods (--method A=... --method B=..., a run per training seed each): each one's SR / SPL
    per seed, mean and IQM over seeds and scenes, P(B > A), B - A of the means (bootstrap and
    Welch t over seeds), and the per-seed pairs."""
    from ditaeval.evaluate.formatting import fold, terminal_width
    from ditaeval.evaluate.report import (
        compare_markdown,
        compare_methods,
        compare_methods_markdown,
        compare_methods_text,
        compare_runs,
        compare_text,
    )
    from ditaeval.io import atomic_write_text, check_output_file

    if out is not None:
        check_output_file(out)
    if methods:
        if run_a is not None:
            raise DitaevalError("give two run folders or two --method options, not both")
        if len(methods) != 2:
            raise DitaevalError(f"compare takes two --method options, A then B (got {len(methods)})")
        comparison = compare_methods(*_loaded_methods(methods))
        text, markdown = compare_methods_text(comparison, terminal_width()), compare_methods_markdown(comparison)
    else:
        if run_a is None or run_b is None:
            raise DitaevalError("give two run folders (A B) or two --method NAME=RUN[,RUN...] options")
        comparison = compare_runs(run_a, run_b)
        text, markdown = compare_text(comparison, terminal_width()), compare_markdown(comparison)
    typer.echo(text, nl=False)
    if out is not None:
        atomic_write_text(out, markdown)
        typer.echo(fold(f"written {out}", terminal_width()))


@user_errors
def report_command(
    run_dir: Annotated[Path, typer.Argument(help="A finished run folder.")],
    out: Annotated[Path | None, typer.Option(
        "--out", help="Report folder (default reports/<run folder name>).")] = None,
) -> None:
    """Write a markdown report of a run, with figures.

    The tables and figures: SR/SPL per room, the optimal-length histogram, per target."""
    from ditaeval.evaluate.report import write_report
    from ditaeval.io import check_output_file

    if not run_dir.is_dir():
        raise DitaevalError(f"{run_dir}: no such run folder")
    out = out if out is not None else Path("reports") / run_dir.resolve().name
    if out.exists() and not out.is_dir():
        raise DitaevalError(f"--out {out}: is not a folder; give the report folder to write")
    check_output_file(out / "report.md")  # not inside a run, training or ablation folder
    folder = write_report(run_dir, out)
    typer.echo(f"written {folder / 'report.md'}")



@user_errors
def table_command(
    runs: Annotated[list[Path] | None, typer.Argument(
        metavar="RUN", help="Run folders, one row each, in this order.")] = None,
    methods: MethodSpecs = None,
    against: Annotated[str | None, typer.Option(
        "--against", help="Reference run: every other row is paired against it (McNemar, Holm); with "
                          "--method, a method's NAME (run k paired with its run k, and P(method > it)).")] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Also write the markdown (and the figures as X.json beside it: X must not end in .json).")
    ] = None,
) -> None:
    """Table 1 over runs, or over methods of several seeds.

    Runs: SR / SPL with intervals, L >= 5, paired tests against --against. Methods (--method
    NAME=RUN,RUN,...): every seed's row, then each method's mean and IQM over seeds and scenes,
    P(method > --against) and the difference of the means (bootstrap and Welch t over seeds)."""
    from ditaeval.evaluate.formatting import fold, terminal_width
    from ditaeval.io import atomic_write_json, atomic_write_text, check_output_file

    if out is not None and out.suffix.lower() == ".json":
        raise DitaevalError(f"--out {out}: the markdown's name must not end in .json (the figures go to "
                            f"{out.stem}.json beside it); use e.g. {out.with_suffix('.md')}")
    if out is not None:
        check_output_file(out)
        check_output_file(out.with_suffix(".json"), "--out (its .json)")
    if runs and methods:
        raise DitaevalError("give run folders or --method options, not both (a single run is a method "
                            "of one run: --method NAME=RUN)")
    if not runs and not methods:
        raise DitaevalError("give run folders or --method NAME=RUN[,RUN...] options")
    text, markdown, figures = _methods_table(methods, against) if methods else _runs_table(runs, against)
    typer.echo(text, nl=False)
    if out is not None:
        atomic_write_text(out, markdown)
        atomic_write_json(out.with_suffix(".json"), figures)
        typer.echo(fold(f"written {out} and {out.with_suffix('.json')}", terminal_width()))


def _runs_table(runs: list[Path], against: str | None) -> tuple[str, str, dict]:
    """Terminal text, markdown and JSON of Table 1 over single runs (``method_table.method_rows``)."""
    from ditaeval.evaluate.formatting import terminal_width
    from ditaeval.evaluate.method_table import method_rows, method_table_markdown, method_table_text
    from ditaeval.evaluate.run_folder import read_manifest

    reference = Path(against) if against is not None else None
    _require_folders([*runs, *([reference] if reference else [])])
    rows = method_rows(runs, reference)
    reference_agent = read_manifest(reference / "manifest.json")["config"]["agent"] if reference else None
    return (method_table_text(rows, reference_agent, terminal_width()), method_table_markdown(rows, reference_agent),
            {"against": str(reference) if reference else None, "rows": rows})


def _methods_table(specs: list[str], against: str | None) -> tuple[str, str, dict]:
    """Terminal text, markdown and JSON of Table 1 over methods (``method_table.method_level_table``)."""
    from ditaeval.evaluate.formatting import terminal_width
    from ditaeval.evaluate.method_table import method_level_markdown, method_level_table, method_level_text

    methods = _loaded_methods(specs)
    names = [method.name for method in methods]
    if against is not None and against not in names:
        raise DitaevalError(f"with --method, --against names one of the methods ({', '.join(names)}; "
                            f"got {against!r})")
    table = method_level_table(methods, against)
    return method_level_text(table, terminal_width()), method_level_markdown(table), table
