"""``ditaeval train``: train MJOLNIR-o or DITA (policy + judge) into a checkpoint folder."""

from __future__ import annotations

import contextlib
import difflib
import math
import shlex
import time
import typing
from pathlib import Path
from typing import Annotated

import typer

from ditaeval.cliutil import (
    FOCAL_GAMMA_RANGE,
    SEED_MAX,
    Address,
    App,
    CacheDir,
    DataDir,
    EngineName,
    Processes,
    Seed,
    WorldSeed,
    count,
    number,
    scene_list,
    scenes_option,
    user_errors,
)
from ditaeval.errors import DitaevalError
from ditaeval.io import portable_path
from ditaeval.train.config import PRESETS, SAVE_EVERY_SECONDS, preset

AgentOption = Annotated[str, typer.Option(
    "--agent", help="mjolnir-o, dita (policy + judge), or a baseline: tdvn, scene-prior, savn, mjolnir-r.")]
PresetOption = Annotated[str, typer.Option("--preset", help=f"One of {', '.join(PRESETS)}.")]
BoxOption = Annotated[str | None, typer.Option(
    "--box", help="Box rule: largest or mean (default: largest for dita, mean for mjolnir-o).")]
FocalGamma = Annotated[float | None, number(
    "--focal-gamma", help="Focal loss gamma of the judge (0 .. 10, default 0.7).", low=FOCAL_GAMMA_RANGE[0],
    high=FOCAL_GAMMA_RANGE[1])]
DeviceOption = Annotated[str, typer.Option("--device", help="cpu or cuda.")]
TotalEpisodes = Annotated[int | None, count(
    "--episodes", help="Training episodes instead of the preset's (its total_episodes).", low=1)]
DitaShaping = Annotated[bool, typer.Option("--dita-shaping", help="Add DITA's episode shaping to the rewards.")]
TrainScenes = Annotated[list[str] | None, scenes_option(
    "--train-scenes", help="Training scenes (default: the train split).")]
ValScenes = Annotated[list[str] | None, scenes_option(
    "--val-scenes", help="Validation scenes (default: the val split).")]
InitFrom = Annotated[Path | None, typer.Option(
    "--init-from", help="Start from this checkpoint folder's weights (e.g. checkpoints/dita), with a "
                        "fresh optimiser: a continuation of a finished training.")]
SAVE_EVERY_MAX = 86_400.0  # a day
SaveEvery = Annotated[float, number(
    "--save-every", help="Save the training state (resume.pt) this often between validations, in "
                         "seconds (0: after every update; the result does not depend on it).",
    low=0.0, high=SAVE_EVERY_MAX)]
Settings = Annotated[list[str] | None, typer.Option(
    "--set", help="Change one training setting of the preset, FIELD=VALUE (repeatable), e.g. "
                  "--set ppo_epochs=1 --set lr_schedule=linear; the fields are TrainConfig's "
                  "(ditaeval/train/config.py).", metavar="FIELD=VALUE")]
# Settings with an option of their own: --preset, --episodes, --focal-gamma, --dita-shaping.
OWN_OPTION = {"preset": "--preset", "total_episodes": "--episodes", "focal_gamma": "--focal-gamma",
              "dita_shaping": "--dita-shaping"}
TRUE_WORDS, FALSE_WORDS, NONE_WORDS = ("true", "yes", "1"), ("false", "no", "0"), ("none", "null")


def _typed_value(field: str, kind, text: str):
    """``text`` as a value of the ``TrainConfig`` field type ``kind`` (bool, int, float, str,
    or one of those or None), or a one-line error."""
    options = set(typing.get_args(kind)) or {kind}
    word = text.strip().lower()
    if type(None) in options and word in NONE_WORDS:
        return None
    base = next(option for option in options if option is not type(None))
    if base is bool:
        if word in TRUE_WORDS + FALSE_WORDS:
            return word in TRUE_WORDS
    else:
        try:
            value = base(text.strip())
        except ValueError:
            value = None
        if value is not None and not (base is float and not math.isfinite(value)):
            return value
    expected = {bool: "true or false", int: "a whole number", float: "a finite number",
                str: "a word"}[base] + (" or none" if type(None) in options else "")
    raise DitaevalError(f"--set {field}={text}: {field} takes {expected}")


def _settings(pairs: list[str] | None) -> dict:
    """The ``--set FIELD=VALUE`` pairs as ``TrainConfig`` overrides, typed and checked (an
    unknown field, a field with its own option, a field set twice or a value of the wrong
    type is a one-line error)."""
    from ditaeval.train.config import TrainConfig

    kinds = typing.get_type_hints(TrainConfig)
    settings = {}
    for pair in pairs or []:
        field, equals, text = pair.partition("=")
        field = field.strip()
        if not equals or not field:
            raise DitaevalError(f"--set {pair!r}: give FIELD=VALUE, e.g. --set ppo_epochs=1")
        if field in OWN_OPTION:
            raise DitaevalError(f"--set {field}: use {OWN_OPTION[field]} for it")
        if field not in kinds:
            close = difflib.get_close_matches(field, kinds, n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise DitaevalError(f"--set {field}: no such training setting{hint}; the settings are "
                                f"TrainConfig's fields in ditaeval/train/config.py")
        if field in settings:
            raise DitaevalError(f"--set {field} is given twice")
        settings[field] = _typed_value(field, kinds[field], text)
    return settings


def _command_line(pairs: list[tuple[str, object]]) -> str:
    """The command as it would be typed again (flags with a value given, in fixed order; a
    list value repeats its flag)."""
    words = ["ditaeval", "train"]
    for flag, value in pairs:
        if value is None or value is False:
            continue
        for one in value if isinstance(value, list) else [value]:
            words += [flag] if one is True else [flag, str(one)]
    return " ".join(shlex.quote(w) for w in words)


def _setting_text(value) -> str:
    """A setting's value as ``--set`` reads it back."""
    if isinstance(value, bool) or value is None:
        return str(value).lower()
    return str(value)


# The baselines whose originals (allenai/savn) reward success and steps only: MJOLNIR's parent
# shaping belongs to MJOLNIR-o, DITA and MJOLNIR-r.
UNSHAPED_AGENTS = ("tdvn", "scene-prior", "savn")


def _train_options(agent, preset_name, box, focal_gamma, seed, out, resume, device, dita_shaping,
                   train_scenes, val_scenes, data_dir, cache_dir, world_seed, processes=1, total_episodes=None,
                   init_from=None, settings=None, save_every=SAVE_EVERY_SECONDS):
    """The ``TrainOptions`` of ``ditaeval train``'s arguments (checked; the command line the
    checkpoints record)."""
    from ditaeval.train.state import AGENTS, TrainOptions

    if agent not in AGENTS:
        raise DitaevalError(f"unknown agent {agent!r} to train: use one of {', '.join(AGENTS)}")
    if box is not None and box not in ("largest", "mean"):
        raise DitaevalError(f"unknown box rule {box!r}: use largest or mean")
    if device not in ("cpu", "cuda"):
        raise DitaevalError(f"unknown device {device!r}: use cpu or cuda")
    typed_settings = _settings(settings)
    overrides = dict(typed_settings)
    if focal_gamma is not None:
        overrides["focal_gamma"] = focal_gamma
    if total_episodes is not None:
        overrides["total_episodes"] = total_episodes
    if dita_shaping:
        overrides["dita_shaping"] = True
    if agent in UNSHAPED_AGENTS:
        if overrides.get("parent_shaping"):
            raise DitaevalError(f"{agent} trains without parent shaping (as its original); "
                                f"leave --set parent_shaping out")
        overrides["parent_shaping"] = False
    config = preset(preset_name).with_overrides(**overrides)
    if out is None:
        if resume:
            raise DitaevalError("--resume needs --out, the folder of the training to continue")
        out = Path("runs") / f"train-{agent}-{preset_name}-seed{seed}-{time.strftime('%Y%m%d-%H%M%S')}"
    train_names = scene_list(train_scenes, "--train-scenes")
    val_names = scene_list(val_scenes, "--val-scenes")
    command = _command_line([
        ("--agent", agent), ("--preset", preset_name), ("--box", box),
        ("--focal-gamma", focal_gamma), ("--episodes", total_episodes),
        ("--set", [f"{field}={_setting_text(value)}" for field, value in typed_settings.items()]),
        ("--seed", seed), ("--out", portable_path(out)),
        ("--init-from", portable_path(init_from) if init_from is not None else None),
        ("--device", device if device != "cpu" else None), ("--dita-shaping", dita_shaping),
        ("--train-scenes", train_names and ",".join(train_names)),
        ("--val-scenes", val_names and ",".join(val_names)),
        ("--data-dir", data_dir and portable_path(data_dir)), ("--world-seed", world_seed or None),
        ("--nproc", processes if processes > 1 else None)])
    return TrainOptions(agent=agent, config=config, out=out, box_rule=box, seed=seed,
                        resume=resume, device=device, command=command,
                        data_dir=data_dir, cache_dir=cache_dir, world_seed=world_seed,
                        train_scenes=train_names, val_scenes=val_names, init_from=init_from,
                        save_every_seconds=save_every)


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
    settings: Settings = None,
    save_every: SaveEvery = SAVE_EVERY_SECONDS,
) -> None:
    """Train a policy (and DITA's judge); keep the best.

    Batched PPO or A2C; the kept checkpoint is the best by validation SR. SIGTERM or
    Ctrl-C stops it after the update under way with its state saved (--resume goes on).

    On several processes: --nproc N here, or torchrun --nproc_per_node N -m ditaeval train."""
    from ditaeval.train.distributed import launched_size, run_processes

    options = _train_options(agent, preset_name, box, focal_gamma, seed, out, resume, device, dita_shaping,
                             train_scenes, val_scenes, data_dir, cache_dir, world_seed, processes, total_episodes,
                             init_from, settings, save_every)
    if processes > 1 and launched_size() > 1:
        raise DitaevalError("--nproc under torchrun: torchrun starts the processes; leave --nproc out")
    if processes > 1:
        run_processes(processes, _train_with_progress, options, options.device)
    else:
        _train_with_progress(options)


def _train_with_progress(options) -> None:
    """``train(options)``; the main process (rank 0) shows its progress and result. SIGTERM
    and Ctrl-C ask the training to stop at the end of its update (``stopping.py``)."""
    from ditaeval.train.distributed import launched_rank
    from ditaeval.train.stopping import StopSignals
    from ditaeval.train.trainer import train

    with StopSignals(quiet=launched_rank() != 0) as stop_requested:  # rank 0 prints the notice
        if launched_rank() != 0:
            train(options, stop_requested=stop_requested)
            return
        _train_rank0(options, stop_requested)


def _train_rank0(options, stop_requested) -> None:
    """``train`` with its progress bar, then its result line."""
    from ditaeval.train.trainer import train

    config = options.config
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("[bold]train {task.fields[agent]}"), BarColumn(),
                  MofNCompleteColumn(), TextColumn("{task.fields[status]}"), TimeElapsedColumn(),
                  transient=False) as bar:
        task = bar.add_task("train", total=config.total_episodes, agent=options.agent, status="")
        best = {"sr": None}
        last_update: dict = {}

        def progress(event: dict) -> None:
            if "update" in event:
                last_update.update(event)
            if "validation" in event:
                sr = event["validation"]["sr"]
                best["sr"] = sr if best["sr"] is None else max(best["sr"], sr)
                bar.update(task, status=f"val SR {sr:.3f} (best {best['sr']:.3f})")
                return
            # The bar grows past the target with the last update (see the summary line).
            bar.update(task, total=max(config.total_episodes, event["episodes"]), completed=event["episodes"])

        result = train(options, progress, stop_requested)
    past = result.episodes - config.total_episodes
    why = (f" ({past} past the {config.total_episodes} asked: training stops after the rollout "
           f"that reaches them, {config.rollout_steps} steps in each of {config.num_envs} environments)"
           if past > 0 else "")
    typer.echo(f"trained {options.agent} ({config.preset}): {result.episodes} episodes{why}, "
               f"{result.env_steps} env steps, {result.wall_seconds:.1f} s; best val SR "
               f"{result.best_val_sr:.3f} at {result.best_episodes} episodes -> {result.out}")
    if last_update:
        typer.echo(_update_health(last_update))


def _update_health(line: dict) -> str:
    """What PPO users read first, of the last update (``logs/train.jsonl`` has every one)."""
    def shown(name: str, digits: int) -> str:
        value = line.get(name)
        return "-" if value is None else f"{value:.{digits}f}"

    return (f"last update ({line['update']}): approx-KL {shown('approx_kl', 4)}, clip fraction "
            f"{shown('clip_fraction', 3)}, explained variance {shown('explained_variance', 3)}, entropy "
            f"{shown('entropy', 3)} (every update: logs/train.jsonl)")


MAX_SEEDS = 100
sweep_app = App(no_args_is_help=True, help="Sweeps of trainings (one cell per seed; local or Ray).")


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
    total_episodes: TotalEpisodes = None,
    settings: Settings = None,
    save_every: SaveEvery = SAVE_EVERY_SECONDS,
) -> None:
    """Train the same configuration once per seed.

    A rerun skips finished seeds and resumes interrupted ones. Writes seed-K/ (each a
    `ditaeval train` folder) and train_sweep.md/.csv. On the local engine SIGTERM or a first
    Ctrl-C stops the seed in training after its update, with its state saved; a second stops
    at once."""
    from ditaeval.evaluate.engines import Engine
    from ditaeval.train.stopping import StopSignals

    chosen = Engine(engine, address)
    seed_list = _seed_list(seeds)
    out = out or Path("runs") / f"sweep-train-{agent}-{preset_name}"

    def options_for(seed: int, folder: Path):
        return _train_options(agent, preset_name, box, focal_gamma, seed, folder, False, device, dita_shaping,
                              train_scenes, val_scenes, data_dir, cache_dir, world_seed,
                              total_episodes=total_episodes, settings=settings, save_every=save_every)

    base = options_for(seed_list[0], out)

    def command_for(seed: int, folder: Path) -> str:
        return options_for(seed, folder).command

    from ditaeval.train.seed_sweep import seed_sweep

    # A Ray task is another process: a stop there keeps its last save (--save-every).
    with StopSignals() if chosen.name == "local" else contextlib.nullcontext() as stop_requested:
        seed_sweep(base, seed_list, out, command_for, chosen, stop_requested)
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
