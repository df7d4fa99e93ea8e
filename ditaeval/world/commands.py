"""``ditaeval world ...`` and ``ditaeval episodes``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from ditaeval.cliutil import (
    App,
    CacheDir,
    DataDir,
    Json,
    PerScene,
    Scenes,
    Seed,
    WorldSeed,
    scene_list,
    scenes_option,
    user_errors,
)
from ditaeval.world.build import build_builtin
from ditaeval.world.classes import CLASS_INDEX, ROOM_TARGETS
from ditaeval.world.episodes import (
    DEFAULT_PER_SCENE,
    goal_states,
    optimal_lengths,
    sample_episodes,
    valid_starts,
)
from ditaeval.world.source import World

world_app = App(no_args_is_help=True, help="Inspect, build and export scenes.")


def scene_info(scene) -> dict:
    """Summary statistics of one scene (``world info``)."""
    graph = scene.graph()
    targets = {}
    for target in ROOM_TARGETS[scene.room]:
        klass = CLASS_INDEX[target]
        starts = valid_starts(scene, klass)
        lengths = optimal_lengths(scene, klass)[starts]
        targets[target] = {
            "goal_states": int(len(goal_states(scene, klass))),
            "reachable_starts": int(len(starts)),
            "mean_optimal_length": round(float(lengths.mean()), 3) if len(lengths) else None,
            "share_L_ge_5": round(float((lengths >= 5).mean()), 4) if len(lengths) else None,
        }
    types = sorted({oid.split("|")[0] for oid in scene.object_ids})
    return {
        "scene": scene.name, "room": scene.room, "states": scene.num_states,
        "grid_points": int(len(scene.grid_xyz)), "edges": graph.number_of_edges(),
        "instances": scene.num_instances, "types": types,
        "frame_features": scene.frame_features.dim if scene.frame_features else None,
        "targets": targets,
    }


@world_app.command("info")
@user_errors
def info_command(scene: Annotated[str, typer.Option("--scene", help="Scene name, e.g. FloorPlan227.")],
                 data_dir: DataDir = None, cache_dir: CacheDir = None, world_seed: WorldSeed = 0,
                 as_json: Json = False) -> None:
    """Statistics of one scene.

    States, grid points, edges, instances and per-target goal statistics."""
    world = World.open(data_dir, cache_dir, world_seed)
    info = scene_info(world.load(world.scene_names(scenes=[scene])[0]))
    if as_json:
        typer.echo(json.dumps(info, sort_keys=True))
        return
    from rich.console import Console
    from rich.table import Table

    console = Console()
    console.print(f"[bold]{info['scene']}[/] ({info['room']}): {info['states']} states, "
                  f"{info['grid_points']} grid points, {info['edges']} edges, "
                  f"{info['instances']} instances of {len(info['types'])} types")
    table = Table("target", "goal states", "reachable starts", "mean L", "share L>=5")
    for target, row in info["targets"].items():
        table.add_row(target, str(row["goal_states"]), str(row["reachable_starts"]),
                      str(row["mean_optimal_length"]), str(row["share_L_ge_5"]))
    console.print(table)


@user_errors
def episodes_command(
    split: Annotated[str, typer.Option("--split", help="train, test or val.")] = "test",
    data_dir: DataDir = None,
    scenes: Scenes = None,
    per_scene: PerScene = DEFAULT_PER_SCENE,
    seed: Seed = 0,
    cache_dir: CacheDir = None, world_seed: WorldSeed = 0,
    as_json: Json = False,
) -> None:
    """List the seeded episodes of a split.

    One JSON object per line with --json."""
    world = World.open(data_dir, cache_dir, world_seed)
    names = world.scene_names(split, scene_list(scenes))
    specs = sample_episodes(world, names, per_scene, seed)
    if as_json:
        for spec in specs:
            typer.echo(json.dumps(spec.to_json(), sort_keys=True))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table("id", "scene", "room", "target", "start", "L", "max steps")
    for spec in specs:
        table.add_row(str(spec.id), spec.scene, spec.room, spec.target, spec.start,
                      str(spec.optimal_length), str(spec.max_steps))
    Console().print(table)
    lengths = np.array([s.optimal_length for s in specs])
    typer.echo(f"{len(specs)} episodes, mean L {lengths.mean():.2f}, L>=5: {(lengths >= 5).mean():.1%}")


# --- built-in world: build, export, compare (issue 3) --------------------------------------------

@world_app.command("build")
@user_errors
def build_command(
    split: Annotated[str | None, typer.Option("--split", help="train, test or val (default: all 140).")] = None,
    scenes: Scenes = None,
    jobs: Annotated[int | None, typer.Option(
        "--jobs", help="Parallel build processes (default: one per CPU).")] = None,
    cache_dir: CacheDir = None, world_seed: WorldSeed = 0,
) -> None:
    """Generate built-in scenes into the cache.

    A second run is a cache hit."""
    import time

    world = World.open(None, cache_dir, world_seed)
    names = world.scene_names(split, scene_list(scenes))
    start = time.perf_counter()
    seconds = build_builtin(world, names, jobs)
    built = [n for n, s in seconds.items() if s > 0]
    typer.echo(f"{len(names)} scenes ready in {time.perf_counter() - start:.1f} s "
               f"({len(built)} built, {len(names) - len(built)} cached) under {world.root}")


@world_app.command("export")
@user_errors
def export_command(
    scene: Annotated[str, typer.Option("--scene", help="Built-in scene, e.g. FloorPlan227.")],
    out: Annotated[Path, typer.Option("--out", help="Folder to write; the scene lands in OUT/NAME.")],
    cache_dir: CacheDir = None, world_seed: WorldSeed = 0,
) -> None:
    """Copy a built-in scene out in the offline format.

    It lands in OUT/NAME; read it back with --data-dir OUT."""
    import shutil

    from ditaeval.errors import DitaevalError
    from ditaeval.world.builtin import ensure_scene
    from ditaeval.world.builtin.generate import COMPLETE_MARKER

    world = World.open(None, cache_dir, world_seed)
    name = world.scene_names(scenes=[scene])[0]
    source = ensure_scene(name, world_seed, world.scene_folder(name))
    target = Path(out) / name
    if target.exists():
        raise DitaevalError(f"{target} exists; remove it or choose another --out")
    temporary = Path(out) / f".{name}.export-tmp"
    shutil.rmtree(temporary, ignore_errors=True)
    try:
        shutil.copytree(source, temporary, ignore=shutil.ignore_patterns(COMPLETE_MARKER))
        temporary.rename(target)
    except OSError as err:
        shutil.rmtree(temporary, ignore_errors=True)
        raise DitaevalError(f"{out}: cannot write the export ({err})") from None
    typer.echo(f"wrote {target} (read it with --data-dir {out})")


@world_app.command("compare")
@user_errors
def compare_command(
    reference: Annotated[Path, typer.Option("--reference", help="A thor_v1_offline_data folder.")],
    scene: Annotated[str | None, typer.Option("--scene", help="Reference scene (default: its first).")] = None,
    split: Annotated[str, typer.Option("--split", help="Built-in scenes of this split.")] = "test",
    builtin_scenes: Annotated[list[str] | None, scenes_option(
        "--builtin-scenes", help="Only these built-in scenes (default: the split's scenes of the room).")] = None,
    jobs: Annotated[int | None, typer.Option(
        "--jobs", help="Parallel build processes (default: one per CPU).")] = None,
    cache_dir: CacheDir = None, world_seed: WorldSeed = 0, as_json: Json = False,
) -> None:
    """Built-in scenes beside a real scene of their room.

    Realism statistics of built-in scenes beside a real scene of the same room type."""
    from ditaeval.errors import DitaevalError
    from ditaeval.world.builtin.stats import realism
    from ditaeval.world.classes import room_of

    real = World.open(reference, cache_dir)
    real_name = real.scene_names(scenes=[scene] if scene else None)[0]
    real_scene = real.load(real_name)
    builtin = World.open(None, cache_dir, world_seed)
    names = builtin.scene_names(split, scene_list(builtin_scenes, "--builtin-scenes"))
    if not builtin_scenes:
        names = [n for n in names if room_of(n) == real_scene.room]
    if not names or any(room_of(n) != real_scene.room for n in names):
        raise DitaevalError(f"compare built-in scenes of the {real_scene.room} room type with {real_name}")
    build_builtin(builtin, names, jobs, progress=not as_json)
    ours = realism([builtin.load(n) for n in names])
    theirs = realism([real_scene])
    if as_json:
        typer.echo(json.dumps({"builtin": ours, "reference": theirs, "reference_scene": real_name,
                               "builtin_scenes": names}, sort_keys=True))
        return
    from rich.console import Console
    from rich.table import Table

    def show(value) -> str:
        if isinstance(value, float):
            return f"{value:.4g}"
        return "-" if value is None else str(value)

    table = Table("statistic", f"built-in ({len(names)} {real_scene.room} scenes)", f"{real_name}",
                  title="Realism: built-in world vs real data")
    for key in ("reachable_points", "states", "share_more_types_than_visible"):
        table.add_row(key, show(ours[key]), show(theirs[key]))
    for degree in sorted(set(ours["out_degree"]) | set(theirs["out_degree"])):
        table.add_row(f"share out-degree {degree}", show(ours["out_degree"].get(degree)),
                      show(theirs["out_degree"].get(degree)))
    for target, row in ours["targets"].items():
        other = theirs["targets"][target]
        for key in ("visible_median_area", "not_visible_median_area", "area_ratio", "share_L_ge_5", "mean_L"):
            table.add_row(f"{target} {key}", show(row[key]), show(other[key]))
    Console().print(table)
