"""``ditaeval world ...`` and ``ditaeval episodes``."""

from __future__ import annotations

import json
from typing import Annotated

import numpy as np
import typer

from ditaeval.cliutil import CacheDir, DataDir, Json, WorldSeed, user_errors
from ditaeval.world.classes import CLASS_INDEX, ROOM_TARGETS
from ditaeval.world.episodes import (
    DEFAULT_PER_SCENE,
    goal_states,
    optimal_lengths,
    sample_episodes,
    valid_starts,
)
from ditaeval.world.source import World

world_app = typer.Typer(no_args_is_help=True, help="Inspect, build and export scenes.")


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
    """States, grid points, edges, instances and per-target goal statistics of a scene."""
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
    scenes: Annotated[list[str] | None, typer.Option("--scenes", help="Only these scenes.")] = None,
    per_scene: Annotated[int, typer.Option("--per-scene", help="Episodes per scene.")] = DEFAULT_PER_SCENE,
    seed: Annotated[int, typer.Option("--seed", help="Episode seed.")] = 0,
    cache_dir: CacheDir = None, world_seed: WorldSeed = 0,
    as_json: Json = False,
) -> None:
    """List the seeded episodes of a split (one JSON object per line with --json)."""
    world = World.open(data_dir, cache_dir, world_seed)
    names = world.scene_names(split, scenes)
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
