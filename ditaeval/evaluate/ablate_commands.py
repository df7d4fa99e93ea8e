"""``ditaeval ablate threshold|box|gamma|judge|summary``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ditaeval.cliutil import (
    FOCAL_GAMMA_RANGE,
    MAX_PER_SCENE,
    THRESHOLD_RANGE,
    Address,
    App,
    BatchSize,
    CacheDir,
    DataDir,
    EngineName,
    PerScene,
    Seed,
    WorldSeed,
    count,
    number,
    scene_list,
    scenes_option,
    user_errors,
)
from ditaeval.errors import DitaevalError

ablate_app = App(no_args_is_help=True, help="Ablations on any checkpoints (paired, resumable).")


# -- ablate ---------------------------------------------------------------------------------------
Out = Annotated[Path | None, typer.Option("--out", help="Ablation folder (cells, tables, figures).")]
ValScenes = Annotated[list[str] | None, scenes_option(
    "--val-scenes", help="Scenes to choose on (default: the val split).")]
TestScenes = Annotated[list[str] | None, scenes_option(
    "--test-scenes", help="Scenes to report on (default: the test split).")]
TrainScenes = Annotated[list[str] | None, scenes_option(
    "--train-scenes", help="Scenes to collect training states in (default: the train split).")]


def _setup(per_scene: int, seed: int, data_dir, world_seed: int, val_scenes, test_scenes,
           batch_size: int, train_scenes=None, engine: str = "local", address: str | None = None):
    from ditaeval.evaluate.engines import Engine
    from ditaeval.evaluate.sweep import SweepSetup

    return SweepSetup(engine=Engine(engine, address), per_scene=per_scene, seed=seed,
                      data_dir=str(data_dir) if data_dir is not None else None, world_seed=world_seed,
                      val_scenes=_scene_tuple(val_scenes, "--val-scenes"),
                      test_scenes=_scene_tuple(test_scenes, "--test-scenes"),
                      train_scenes=_scene_tuple(train_scenes, "--train-scenes"), batch_size=batch_size)


def _scene_tuple(values: list[str] | None, flag: str) -> tuple[str, ...] | None:
    names = scene_list(values, flag)
    return tuple(names) if names else None


@ablate_app.command("threshold")
@user_errors
def threshold_command(
    values: Annotated[str, typer.Option(
        "--values", help="START:STOP:STEP (inclusive) or a comma list; 1.5 is always added.")] = "0.5:2.0:0.1",
    policy: Annotated[Path | None, typer.Option("--policy", help="Policy checkpoint (default: shipped dita).")] = None,
    judge: Annotated[Path | None, typer.Option("--judge", help="Judge checkpoint (default: shipped dita).")] = None,
    per_scene: PerScene = 25, seed: Seed = 0, out: Out = None, data_dir: DataDir = None,
    cache_dir: CacheDir = None,
    world_seed: WorldSeed = 0,
    val_scenes: ValScenes = None, test_scenes: TestScenes = None, batch_size: BatchSize = 256,
    engine: EngineName = "local", address: Address = None,
) -> None:
    """Sweep DITA's fusion threshold: choose on val.

    Every value runs on the same episodes; the one chosen on val is reported on test."""
    from ditaeval.evaluate.ablate_threshold import threshold_ablation
    from ditaeval.evaluate.cells import ablation_folder
    from ditaeval.evaluate.sweep_values import parse_values

    setup = _setup(per_scene, seed, data_dir, world_seed, val_scenes, test_scenes, batch_size,
                   engine=engine, address=address)
    out = out or Path("runs") / f"ablate-threshold-s{seed}"
    with ablation_folder(out):
        report = threshold_ablation(parse_values(values, bounds=THRESHOLD_RANGE), setup, out, policy, judge,
                                    cache_dir)
    typer.echo((Path(out) / "threshold.md").read_text(encoding="utf-8"))
    typer.echo(f"best on val: {report['best_on_val']:g} -> {out}/threshold.md, threshold.csv, "
               "threshold.png")


@ablate_app.command("box")
@user_errors
def box_command(
    policy_largest: Annotated[Path | None, typer.Option(
        "--policy-largest", help="Policy trained with the largest box (default: checkpoints/dita).")] = None,
    policy_mean: Annotated[Path | None, typer.Option(
        "--policy-mean", help="Policy trained with the mean box (default: checkpoints/mjolnir-o).")] = None,
    agent: Annotated[str, typer.Option(
        "--agent", help="mjolnir-o (policy alone) or dita (with --judge, which keeps its own rule).")] = "mjolnir-o",
    judge: Annotated[Path | None, typer.Option("--judge", help="Judge for --agent dita.")] = None,
    per_scene: PerScene = 25, seed: Seed = 0, out: Out = None, data_dir: DataDir = None,
    cache_dir: CacheDir = None,
    world_seed: WorldSeed = 0,
    test_scenes: TestScenes = None, batch_size: BatchSize = 256,
    engine: EngineName = "local", address: Address = None,
) -> None:
    """Largest vs mean box, each policy both ways.

    Each policy as trained and with the other rule, on the same episodes."""
    from ditaeval.evaluate.ablate_box import box_ablation
    from ditaeval.evaluate.cells import ablation_folder

    setup = _setup(per_scene, seed, data_dir, world_seed, None, test_scenes, batch_size,
                   engine=engine, address=address)
    out = out or Path("runs") / f"ablate-box-{agent}-s{seed}"
    with ablation_folder(out):
        box_ablation(setup, out, policy_largest, policy_mean, agent, judge, cache_dir)
    typer.echo((Path(out) / "box.md").read_text(encoding="utf-8"))
    typer.echo(f"-> {out}/box.md, box.csv, box.png")


@ablate_app.command("gamma")
@user_errors
def gamma_command(
    values: Annotated[str, typer.Option(
        "--values", help="Focal gammas: a comma list or START:STOP:STEP; 0 (cross entropy) is always added.")
    ] = "0,0.5,0.7,1,2",
    policy: Annotated[Path | None, typer.Option(
        "--policy", help="The frozen policy (default: the shipped dita policy).")] = None,
    epochs: Annotated[int, count("--epochs", help="Passes over the effective states per judge.",
                                 high=10_000)] = 20,
    judge_batch: Annotated[int, count("--judge-batch", help="Samples per update (paper: 64).",
                                      high=65_536)] = 64,
    learning_rate: Annotated[float, number("--learning-rate", help="Adam learning rate (0 .. 1).",
                                           low=0.0, high=1.0)] = 1e-4,
    area_scale: Annotated[str, typer.Option(
        "--area-scale", help="How the retrained judges read the box area: linear (the original) or "
                             "log (as judges trained with judge_area_scale=log).")] = "linear",
    box_geometry: Annotated[bool, typer.Option(
        "--box-geometry/--no-box-geometry", help="The retrained judges also read the box's width, height, "
                                                 "bottom edge and the horizon (as judges trained with "
                                                 "judge_box_geometry=true).")] = False,
    collect_per_scene: Annotated[int, count(
        "--collect-per-scene", help="Training episodes per scene run with the frozen policy.",
        high=MAX_PER_SCENE)] = 50,
    per_scene: PerScene = 25, seed: Seed = 0, out: Out = None, data_dir: DataDir = None,
    cache_dir: CacheDir = None,
    world_seed: WorldSeed = 0,
    train_scenes: TrainScenes = None,
    val_scenes: ValScenes = None, test_scenes: TestScenes = None, batch_size: BatchSize = 256,
    engine: EngineName = "local", address: Address = None,
) -> None:
    """Retrain the judge for each focal gamma.

    Only the judge, on cached effective states of the frozen policy; each is evaluated."""
    from ditaeval.agents.judge.network import AREA_SCALES
    from ditaeval.evaluate.ablate_gamma import JudgeTraining, gamma_ablation
    from ditaeval.evaluate.cells import ablation_folder
    from ditaeval.evaluate.sweep_values import parse_values

    if area_scale not in AREA_SCALES:
        raise DitaevalError(f"--area-scale must be one of {', '.join(AREA_SCALES)} (got {area_scale!r})")
    setup = _setup(per_scene, seed, data_dir, world_seed, val_scenes, test_scenes, batch_size, train_scenes,
                   engine=engine, address=address)
    training = JudgeTraining(epochs=epochs, batch=judge_batch, learning_rate=learning_rate, seed=seed,
                             area_scale=area_scale, box_geometry=box_geometry,
                             collect_per_scene=collect_per_scene)
    out = out or Path("runs") / f"ablate-gamma-s{seed}"
    with ablation_folder(out):
        gamma_ablation(parse_values(values, bounds=FOCAL_GAMMA_RANGE), setup, out, training, policy, cache_dir)
    typer.echo((Path(out) / "gamma.md").read_text(encoding="utf-8"))
    typer.echo(f"-> {out}/gamma.md, gamma.csv, gamma_reliability.csv, gamma.png")


@ablate_app.command("judge")
@user_errors
def judge_command(
    policy: Annotated[Path | None, typer.Option("--policy", help="Policy checkpoint (default: shipped dita).")] = None,
    judge: Annotated[Path | None, typer.Option("--judge", help="Judge checkpoint (default: shipped dita).")] = None,
    split: Annotated[str, typer.Option("--split", help="test or val: the episodes of every arm.")] = "test",
    per_scene: PerScene = 25, seed: Seed = 0, out: Out = None,
    resume: Annotated[bool, typer.Option(
        "--resume", help="Finish an interrupted ablation in --out (or reuse a finished one).")] = False,
    data_dir: DataDir = None, cache_dir: CacheDir = None,
    world_seed: WorldSeed = 0,
    train_scenes: Annotated[list[str] | None, scenes_option(
        "--train-scenes", help="Scenes the box judge is calibrated on (default: the train split).")] = None,
    val_scenes: Annotated[list[str] | None, scenes_option(
        "--val-scenes", help="Scenes of --split val (default: the val split).")] = None,
    test_scenes: TestScenes = None, batch_size: BatchSize = 256,
    engine: EngineName = "local", address: Address = None,
    arms: Annotated[list[str] | None, typer.Option(
        "--arm", metavar="NAME=SPEC", help="A plug-in stop rule as one more arm, SPEC its "
                                           "package.module:factory (repeatable; docs/PLUGINS.md).")] = None,
) -> None:
    """Decompose termination: DITA's stop rules.

    Termination arms on DITA's policy (policy, gate, judge, judge-argmax, box-judge,
    oracle-judge, oracle-stop, and each --arm), paired against judge, and the decomposition
    they imply."""
    from ditaeval.evaluate.ablate_judge import judge_ablation, parse_arms
    from ditaeval.evaluate.cells import ablation_folder

    plugin_arms = parse_arms(arms)
    setup = _setup(per_scene, seed, data_dir, world_seed, val_scenes, test_scenes, batch_size, train_scenes,
                   engine=engine, address=address)
    out = out or Path("runs") / f"ablate-judge-{split}-s{seed}"
    with ablation_folder(out):
        judge_ablation(setup, out, split, policy, judge, cache_dir, resume, plugin_arms)
    typer.echo((Path(out) / "judge.md").read_text(encoding="utf-8"))
    typer.echo(f"-> {out}/judge.md, judge.csv, judge_decomposition.csv, judge.png, box_judge.json")


@ablate_app.command("summary")
@user_errors
def summary_command(
    folders: Annotated[list[Path], typer.Argument(
        help="Finished `ablate judge` folders, one per DITA training seed, on the same episodes.")],
    out: Annotated[Path | None, typer.Option(
        "--out", help="Also write judge_seeds.md and judge_seeds.csv into this folder.")] = None,
) -> None:
    """Sum up judge ablations over training seeds.

    The termination decomposition of `ablate judge` (one folder per DITA checkpoint): each
    term per seed, its mean over seeds and scenes with a 95% stratified bootstrap interval,
    and the Student-t interval over the per-seed values."""
    from ditaeval.evaluate.formatting import fold, terminal_width
    from ditaeval.evaluate.judge_seeds import (
        seed_decomposition,
        seed_decomposition_note,
        seed_decomposition_text,
        write_seed_decomposition,
    )
    from ditaeval.evaluate.stats import DEFAULT_BOOTSTRAP_SEED, DEFAULT_RESAMPLES
    from ditaeval.io import check_output_file

    for folder in folders:
        if not folder.is_dir():
            raise DitaevalError(f"{folder}: no such ablation folder")
    if out is not None:  # not into one of the ablations, a run or a training
        for name in ("judge_seeds.md", "judge_seeds.csv"):
            check_output_file(out / name)
    rows = seed_decomposition(folders, DEFAULT_RESAMPLES, DEFAULT_BOOTSTRAP_SEED)
    note = seed_decomposition_note(len(folders), DEFAULT_RESAMPLES, DEFAULT_BOOTSTRAP_SEED)
    typer.echo(seed_decomposition_text(rows, note, terminal_width()), nl=False)
    if out is not None:
        write_seed_decomposition(out, rows, folders, note)
        typer.echo(fold(f"written judge_seeds.md and judge_seeds.csv in {out}", terminal_width()))
