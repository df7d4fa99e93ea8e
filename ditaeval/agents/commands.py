"""``ditaeval checkpoints inspect|import``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from ditaeval.cliutil import App, CacheDir, DataDir, Json, WorldSeed, user_errors

checkpoints_app = App(no_args_is_help=True,
                              help="Inspect checkpoints; import the original .dat weights.")


@checkpoints_app.command("inspect")
@user_errors
def inspect_command(path: Annotated[Path, typer.Argument(help="A .safetensors checkpoint.")],
                    as_json: Json = False) -> None:
    """Check a checkpoint and print its metadata.

    Checks its format and checksums first."""
    from ditaeval.agents.checkpoints import inspect_checkpoint

    info = inspect_checkpoint(path)
    if as_json:
        typer.echo(json.dumps(info, sort_keys=True))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{path} ({info['kind']}, {info['network']})", show_header=False)
    table.add_column("field", style="bold")
    table.add_column("value", overflow="fold")
    for key in sorted(info):
        if key in ("tensors", "path"):
            continue
        value = info[key]
        if key == "relation_prior":
            value = {k: v for k, v in value.items() if k != "c2p"} | {
                "c2p_children": sum(len(children) for children in value.get("c2p", {}).values())}
        if key == "calibration":  # per class and horizon: summarised, `--json` has it all
            value = {k: v for k, v in value.items() if k != "classes"} | {"classes": len(value["classes"])}
        table.add_row(key, value if isinstance(value, str) else json.dumps(value, sort_keys=True))
    table.add_row("tensors", f"{len(info['tensors'])} "
                  f"({sum(_numel(shape) for _, shape in info['tensors'].values()):,} values)")
    Console().print(table)


def _numel(shape: list[int]) -> int:
    count = 1
    for size in shape:
        count *= size
    return count


@checkpoints_app.command("import")
@user_errors
def import_command(
    source: Annotated[Path, typer.Argument(help="The original torch-saved .dat state dict.")],
    kind: Annotated[str, typer.Option(
        "--from", help="What the file holds: mjolnir-o, judge, tdvn, scene-prior, savn or mjolnir-r.")],
    out: Annotated[Path, typer.Option("--out", help="The .safetensors checkpoint to write.")],
    box_rule: Annotated[str | None, typer.Option(
        "--box-rule", help="largest or mean; default: mean for mjolnir-o and mjolnir-r, largest for judge "
                           "(the other baselines read no boxes).")] = None,
    glove: Annotated[Path | None, typer.Option(
        "--glove", help="glove_thorv1_300.hdf5: the class embeddings a judge's or a baseline's inputs "
                        "use.")] = None,
    c2p: Annotated[Path | None, typer.Option(
        "--c2p", help="c2p_prob.json to record with an imported policy.")] = None,
    as_json: Json = False,
) -> None:
    """Convert the original .dat weights.

    Loaded with weights_only=True; nothing else is accepted."""
    from ditaeval.agents.importing import import_original
    from ditaeval.agents.mjolnir.embeddings import glove_embeddings
    from ditaeval.agents.mjolnir.relations import RelationPrior
    from ditaeval.io import check_output_file

    check_output_file(out)
    embeddings = glove_embeddings(glove) if glove is not None else None
    table = RelationPrior.from_files_c2p(c2p) if c2p is not None else None
    header = import_original(kind, source, out, box_rule=box_rule, embeddings=embeddings, c2p=table)
    summary = {"out": str(out), "kind": header["kind"], "config": header["config"],
               "box_rule": header["box_rule"], "tensors_sha256": header["tensors_sha256"]}
    typer.echo(json.dumps(summary, sort_keys=True) if as_json
               else f"wrote {out} ({header['kind']}, box rule {header['box_rule']})")


@checkpoints_app.command("calibrate-servo")
@user_errors
def calibrate_servo_command(
    out: Annotated[Path, typer.Option("--out", help="The servo checkpoint to write "
                                                   "(shipped: checkpoints/servo/stop.safetensors).")],
    data_dir: DataDir = None,
    cache_dir: CacheDir = None,
    world_seed: WorldSeed = 0,
    as_json: Json = False,
) -> None:
    """Fit the servo agent's stop thresholds.

    On the train split (no other split is read): per target class and camera horizon, the
    box area that maximises TP + TN - 5 FP for "the target is visible" over every state
    where it is detected."""
    from rich.progress import track

    from ditaeval.agents.servo.checkpoint import fit_servo
    from ditaeval.io import check_output_file
    from ditaeval.world.source import World

    check_output_file(out)
    world = World.open(data_dir, cache_dir, world_seed)
    names = world.scene_names("train")
    scenes = [world.load(name) for name in track(names, description="train scenes",
                                                 console=_stderr_console())]
    command = " ".join(["ditaeval checkpoints calibrate-servo", "--out", str(out)]
                       + (["--data-dir", str(data_dir)] if data_dir is not None else [])
                       + (["--world-seed", str(world_seed)] if world_seed else []))
    header = fit_servo(scenes, out, metadata={"training": {
        "command": command, "split": "train", "train_scenes": names, "world": world.describe_short()}})
    calibration = header["calibration"]
    summary = {"out": str(out), "pairs": calibration["samples"], "classes": len(calibration["classes"]),
               "tensors_sha256": header["tensors_sha256"]}
    typer.echo(json.dumps(summary, sort_keys=True) if as_json
               else f"wrote {out}: stop thresholds of {summary['classes']} classes from "
                    f"{summary['pairs']} (state, target) pairs of {len(names)} train scenes")


def _stderr_console():
    from rich.console import Console

    return Console(stderr=True)
