"""``ditaeval train``: train MJOLNIR-o or DITA (policy + judge) into a checkpoint folder."""

from __future__ import annotations

import shlex
import time
from pathlib import Path
from typing import Annotated

import typer

from ditaeval.cliutil import CacheDir, DataDir, Seed, WorldSeed, number, user_errors
from ditaeval.errors import DitaevalError
from ditaeval.train.config import PRESETS, preset

AgentOption = Annotated[str, typer.Option("--agent", help="mjolnir-o or dita (policy + judge).")]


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


@user_errors
def train_command(
    agent: AgentOption = "dita",
    preset_name: Annotated[str, typer.Option("--preset", help=f"One of {', '.join(PRESETS)}.")] = "reduced",
    box: Annotated[str | None, typer.Option(
        "--box", help="Box rule: largest or mean (default: largest for dita, mean for mjolnir-o).")] = None,
    focal_gamma: Annotated[float | None, number(
        "--focal-gamma", help="Focal loss gamma of the judge (0 .. 10, default 0.7).", low=0.0, high=10.0)] = None,
    seed: Seed = 0,
    out: Annotated[Path | None, typer.Option(
        "--out", help="Output folder (default: a new folder under runs/).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the training in --out.")] = False,
    device: Annotated[str, typer.Option("--device", help="cpu or cuda.")] = "cpu",
    dita_shaping: Annotated[bool, typer.Option(
        "--dita-shaping", help="Add DITA's episode shaping to the rewards.")] = False,
    train_scenes: Annotated[str | None, typer.Option(
        "--train-scenes", help="Comma-separated training scenes (default: the train split).")] = None,
    val_scenes: Annotated[str | None, typer.Option(
        "--val-scenes", help="Comma-separated validation scenes (default: the val split).")] = None,
    data_dir: DataDir = None, cache_dir: CacheDir = None, world_seed: WorldSeed = 0,
) -> None:
    """Train a policy (and DITA's judge) with batched A2C; keep the best by validation SR."""
    from ditaeval.train.state import AGENTS, TrainOptions
    from ditaeval.train.trainer import train

    if agent not in AGENTS:
        raise DitaevalError(f"unknown agent {agent!r} to train: use one of {', '.join(AGENTS)}")
    if box is not None and box not in ("largest", "mean"):
        raise DitaevalError(f"unknown box rule {box!r}: use largest or mean")
    if device not in ("cpu", "cuda"):
        raise DitaevalError(f"unknown device {device!r}: use cpu or cuda")
    overrides = {}
    if focal_gamma is not None:
        overrides["focal_gamma"] = focal_gamma
    if dita_shaping:
        overrides["dita_shaping"] = True
    config = preset(preset_name).with_overrides(**overrides)
    if out is None:
        if resume:
            raise DitaevalError("--resume needs --out, the folder of the training to continue")
        out = Path("runs") / f"train-{agent}-{preset_name}-seed{seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    command = _command_line([
        ("--agent", agent), ("--preset", preset_name), ("--box", box),
        ("--focal-gamma", focal_gamma), ("--seed", seed), ("--out", out.as_posix()),
        ("--device", device if device != "cpu" else None), ("--dita-shaping", dita_shaping),
        ("--train-scenes", train_scenes), ("--val-scenes", val_scenes),
        ("--data-dir", data_dir), ("--world-seed", world_seed or None)])
    options = TrainOptions(agent=agent, config=config, out=out, box_rule=box, seed=seed,
                           resume=resume, device=device, command=command,
                           data_dir=data_dir, cache_dir=cache_dir, world_seed=world_seed,
                           train_scenes=_scene_list(train_scenes, "--train-scenes"),
                           val_scenes=_scene_list(val_scenes, "--val-scenes"))
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("[bold]train {task.fields[agent]}"), BarColumn(),
                  MofNCompleteColumn(), TextColumn("{task.fields[status]}"), TimeElapsedColumn(),
                  transient=False) as bar:
        task = bar.add_task("train", total=config.total_episodes, agent=agent, status="")
        best = {"sr": None}

        def progress(event: dict) -> None:
            if "validation" in event:
                sr = event["validation"]["sr"]
                best["sr"] = sr if best["sr"] is None else max(best["sr"], sr)
                bar.update(task, status=f"val SR {sr:.3f} (best {best['sr']:.3f})")
                return
            bar.update(task, completed=min(event["episodes"], config.total_episodes))

        result = train(options, progress)
    typer.echo(f"trained {agent} ({config.preset}): {result.episodes} episodes, "
               f"{result.env_steps} env steps, {result.wall_seconds:.1f} s; best val SR "
               f"{result.best_val_sr:.3f} at {result.best_episodes} episodes -> {result.out}")
