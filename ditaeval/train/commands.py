"""``ditaeval train``: train MJOLNIR-o or DITA (policy + judge) into a checkpoint folder."""

from __future__ import annotations

import shlex
import time
from pathlib import Path
from typing import Annotated

import typer

from ditaeval.cliutil import (
    SEED_MAX,
    Address,
    CacheDir,
    DataDir,
    EngineName,
    Processes,
    Seed,
    WorldSeed,
    count,
    number,
    user_errors,
)
from ditaeval.errors import DitaevalError
from ditaeval.train.config import PRESETS, preset

AgentOption = Annotated[str, typer.Option(
    "--agent", help="mjolnir-o, dita (policy + judge), or a baseline: tdvn, scene-prior, savn, mjolnir-r.")]
PresetOption = Annotated[str, typer.Option("--preset", help=f"One of {', '.join(PRESETS)}.")]
BoxOption = Annotated[str | None, typer.Option(
    "--box", help="Box rule: largest or mean (default: largest for dita, mean for mjolnir-o).")]
FocalGamma = Annotated[float | None, number(
    "--focal-gamma", help="Focal loss gamma of the judge (0 .. 10, default 0.7).", low=0.0, high=10.0)]
DeviceOption = Annotated[str, typer.Option("--device", help="cpu or cuda.")]
TotalEpisodes = Annotated[int | None, count(
    "--episodes", help="Training episodes instead of the preset's (its total_episodes).", low=1)]
DitaShaping = Annotated[bool, typer.Option("--dita-shaping", help="Add DITA's episode shaping to the rewards.")]
TrainScenes = Annotated[str | None, typer.Option(
    "--train-scenes", help="Comma-separated training scenes (default: the train split).")]
ValScenes = Annotated[str | None, typer.Option(
    "--val-scenes", help="Comma-separated validation scenes (default: the val split).")]
InitFrom = Annotated[Path | None, typer.Option(
    "--init-from", help="Start from this checkpoint folder's weights (e.g. checkpoints/dita), with a "
                        "fresh optimiser: a continuation of a finished training.")]


def _scene_list(value: str | None, option: str) -> list[str] | None:
    if value is None:
        return None
    names = [name.strip() for name in value.split(",") if name.strip()]
    if not names:  # an empty list would silently mean "the whole split"
        raise DitaevalError(f"{option} {value!r} names no scene; give comma-separated scenes, "
                            f"e.g. FloorPlan1,FloorPlan2, or leave the option out for the split")
    return names


def _command_line(pairs: list[tuple[str, object]]) -> str:
    """The command as it would be typed again (flags with a value given, in fixed order)."""
    words = ["ditaeval", "train"]
    for flag, value in pairs:
        if value is None or value is False:
            continue
        words += [flag] if value is True else [flag, str(value)]
    return " ".join(shlex.quote(w) for w in words)


# The baselines whose originals (allenai/savn) reward success and steps only: MJOLNIR's parent
# shaping belongs to MJOLNIR-o, DITA and MJOLNIR-r.
UNSHAPED_AGENTS = ("tdvn", "scene-prior", "savn")


def _train_options(agent, preset_name, box, focal_gamma, seed, out, resume, device, dita_shaping,
                   train_scenes, val_scenes, data_dir, cache_dir, world_seed, processes=1, total_episodes=None,
                   init_from=None):
    """The ``TrainOptions`` of ``ditaeval train``'s arguments (checked; the command line the
    checkpoints record)."""
    from ditaeval.train.state import AGENTS, TrainOptions

    if agent not in AGENTS:
        raise DitaevalError(f"unknown agent {agent!r} to train: use one of {', '.join(AGENTS)}")
    if box is not None and box not in ("largest", "mean"):
        raise DitaevalError(f"unknown box rule {box!r}: use largest or mean")
    if device not in ("cpu", "cuda"):
        raise DitaevalError(f"unknown device {device!r}: use cpu or cuda")
    overrides = {}
    if focal_gamma is not None:
        overrides["focal_gamma"] = focal_gamma
    if total_episodes is not None:
        overrides["total_episodes"] = total_episodes
    if dita_shaping:
        overrides["dita_shaping"] = True
    if agent in UNSHAPED_AGENTS:
        overrides["parent_shaping"] = False
    config = preset(preset_name).with_overrides(**overrides)
    if out is None:
        if resume:
            raise DitaevalError("--resume needs --out, the folder of the training to continue")
        out = Path("runs") / f"train-{agent}-{preset_name}-seed{seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    command = _command_line([
        ("--agent", agent), ("--preset", preset_name), ("--box", box),
        ("--focal-gamma", focal_gamma), ("--episodes", total_episodes), ("--seed", seed), ("--out", out.as_posix()),
        ("--init-from", init_from.as_posix() if init_from is not None else None),
        ("--device", device if device != "cpu" else None), ("--dita-shaping", dita_shaping),
        ("--train-scenes", train_scenes), ("--val-scenes", val_scenes),
        ("--data-dir", data_dir), ("--world-seed", world_seed or None),
        ("--nproc", processes if processes > 1 else None)])
    return TrainOptions(agent=agent, config=config, out=out, box_rule=box, seed=seed,
                        resume=resume, device=device, command=command,
                        data_dir=data_dir, cache_dir=cache_dir, world_seed=world_seed,
                        train_scenes=_scene_list(train_scenes, "--train-scenes"),
                        val_scenes=_scene_list(val_scenes, "--val-scenes"), init_from=init_from)


@user_errors
def train_command(
    agent: AgentOption = "dita",
    preset_name: PresetOption = "reduced",
    box: BoxOption = None,
    focal_gamma: FocalGamma = None,
    seed: Seed = 0,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Output folder (default: a new folder under runs/).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the training in --out.")] = False,
    device: DeviceOption = "cpu",
    dita_shaping: DitaShaping = False,
    train_scenes: TrainScenes = None,
    val_scenes: ValScenes = None,
    data_dir: DataDir = None, cache_dir: CacheDir = None, world_seed: WorldSeed = 0,
    processes: Processes = 1,
    total_episodes: TotalEpisodes = None,
    init_from: InitFrom = None,
) -> None:
    """Train a policy (and DITA's judge) with batched PPO or A2C; keep the best by validation SR.

    On several processes: --nproc N here, or torchrun --nproc_per_node N -m ditaeval train."""
    from ditaeval.train.distributed import launched_size, run_processes

    options = _train_options(agent, preset_name, box, focal_gamma, seed, out, resume, device, dita_shaping,
                             train_scenes, val_scenes, data_dir, cache_dir, world_seed, processes, total_episodes,
                             init_from)
    if processes > 1 and launched_size() > 1:
        raise DitaevalError("--nproc under torchrun: torchrun starts the processes; leave --nproc out")
    if processes > 1:
        run_processes(processes, _train_with_progress, options, options.device)
    else:
        _train_with_progress(options)


def _train_with_progress(options) -> None:
    """``train(options)``; the main process (rank 0) shows its progress and result."""
    from ditaeval.train.distributed import launched_rank
    from ditaeval.train.trainer import train

    if launched_rank() != 0:
        train(options)
        return
    config = options.config
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("[bold]train {task.fields[agent]}"), BarColumn(),
                  MofNCompleteColumn(), TextColumn("{task.fields[status]}"), TimeElapsedColumn(),
                  transient=False) as bar:
        task = bar.add_task("train", total=config.total_episodes, agent=options.agent, status="")
        best = {"sr": None}

        def progress(event: dict) -> None:
            if "validation" in event:
                sr = event["validation"]["sr"]
                best["sr"] = sr if best["sr"] is None else max(best["sr"], sr)
                bar.update(task, status=f"val SR {sr:.3f} (best {best['sr']:.3f})")
                return
            bar.update(task, completed=min(event["episodes"], config.total_episodes))

        result = train(options, progress)
    typer.echo(f"trained {options.agent} ({config.preset}): {result.episodes} episodes, "
               f"{result.env_steps} env steps, {result.wall_seconds:.1f} s; best val SR "
               f"{result.best_val_sr:.3f} at {result.best_episodes} episodes -> {result.out}")


MAX_SEEDS = 100
sweep_app = typer.Typer(no_args_is_help=True, help="Sweeps of trainings (one cell per seed; local or Ray).")


@sweep_app.command("train")
@user_errors
def sweep_train_command(
    agent: AgentOption = "dita",
    seeds: Annotated[str, typer.Option("--seeds", help="Comma-separated training seeds, e.g. 0,1,2.")] = "0,1,2",
    preset_name: PresetOption = "reduced",
    box: BoxOption = None,
    focal_gamma: FocalGamma = None,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Sweep folder (default runs/sweep-train-<agent>-<preset>).")] = None,
    device: DeviceOption = "cpu",
    dita_shaping: DitaShaping = False,
    train_scenes: TrainScenes = None,
    val_scenes: ValScenes = None,
    data_dir: DataDir = None, cache_dir: CacheDir = None, world_seed: WorldSeed = 0,
    engine: EngineName = "local",
    address: Address = None,
) -> None:
    """Train the same configuration once per seed; a rerun skips finished seeds and resumes
    interrupted ones. Writes seed-K/ (each a `ditaeval train` folder) and train_sweep.md/.csv."""
    from ditaeval.evaluate.engines import Engine

    chosen = Engine(engine, address)
    seed_list = _seed_list(seeds)
    out = out or Path("runs") / f"sweep-train-{agent}-{preset_name}"
    base = _train_options(agent, preset_name, box, focal_gamma, seed_list[0], out, False, device, dita_shaping,
                          train_scenes, val_scenes, data_dir, cache_dir, world_seed)

    def command_for(seed: int, folder: Path) -> str:
        return _train_options(agent, preset_name, box, focal_gamma, seed, folder, False, device, dita_shaping,
                              train_scenes, val_scenes, data_dir, cache_dir, world_seed).command

    from ditaeval.train.seed_sweep import seed_sweep

    seed_sweep(base, seed_list, out, command_for, chosen)
    typer.echo((out / "train_sweep.md").read_text(encoding="utf-8"))
    typer.echo(f"-> {out}/train_sweep.md, train_sweep.csv, seed-*/")


def _seed_list(text: str) -> list[int]:
    try:
        seeds = [int(part) for part in text.split(",")]
    except ValueError:
        raise DitaevalError(f"--seeds {text!r}: give comma-separated whole numbers, e.g. 0,1,2") from None
    if not seeds or len(set(seeds)) != len(seeds) or not all(0 <= s <= SEED_MAX for s in seeds):
        raise DitaevalError(f"--seeds {text!r}: distinct seeds in 0 .. {SEED_MAX}, e.g. 0,1,2")
    if len(seeds) > MAX_SEEDS:
        raise DitaevalError(f"--seeds: {len(seeds)} seeds; a sweep takes at most {MAX_SEEDS}")
    return seeds
