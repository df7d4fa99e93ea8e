"""Shared pieces of the command line: error handling and common options.

Every numeric option of every command is declared here (``count``, ``number``, ``Seed``...):
its range and finiteness are checked while the arguments are parsed, before any heavy
import, so a wrong value is one line and exit code 2 within a fraction of a second.
"""

from __future__ import annotations

import functools
import re
import sys
from pathlib import Path
from typing import Annotated

import typer
from typer.core import TyperCommand, TyperGroup

from ditaeval.errors import DitaevalError


def user_errors(function):
    """Turn a ``DitaevalError`` (or an ``OSError`` of a path the user gave) into one line on
    stderr and exit code 2 (no traceback).

    Applied to every command, so the behaviour is the same under ``typer.testing``
    and the console script.
    """

    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        try:
            return function(*args, **kwargs)
        except DitaevalError as err:
            print(f"error: {err}", file=sys.stderr)
            raise typer.Exit(2) from None
        except OSError as err:  # a path that is a file, not a folder; no permission; disk full
            where = f"{err.filename}: " if err.filename is not None else ""
            print(f"error: {where}{err.strerror or err}; check the path and its permissions, "
                  f"then rerun", file=sys.stderr)
            raise typer.Exit(2) from None
        except KeyboardInterrupt as err:  # Ctrl-C; a training's own stop says where it stopped
            print(f"interrupted: {str(err) or 'finished work is saved; rerun with --resume where the command has it'}",
                  file=sys.stderr)
            raise typer.Exit(getattr(err, "exit_code", 130)) from None

    return wrapper


class OneLineUsageErrors(TyperGroup):
    """The top command group: an argument-parse error (unknown option, bad value, missing
    argument) is one line on stderr and exit code 2, like a ``DitaevalError``, instead of
    typer's multi-line box. Help output keeps typer's formatting."""

    def main(self, *args, standalone_mode: bool = True, **kwargs):
        if not standalone_mode:
            return super().main(*args, standalone_mode=False, **kwargs)
        try:
            code = super().main(*args, standalone_mode=False, **kwargs)
        except typer.TyperException as err:  # click's exceptions (typer vendors click)
            if type(err).__name__ == "NoArgsIsHelpError":  # the help is printed already (as typer)
                sys.exit(err.exit_code)
            ctx = getattr(err, "ctx", None)
            where = f" (see `{ctx.command_path} --help`)" if ctx is not None else ""
            print(f"error: {' '.join(err.format_message().split())}{where}", file=sys.stderr)
            sys.exit(err.exit_code)
        except typer.Abort:
            print("aborted", file=sys.stderr)
            sys.exit(1)
        # Not standalone, click returns a command's typer.Exit code instead of exiting.
        sys.exit(code if isinstance(code, int) else 0)


class PlainUsageCommand(TyperCommand):
    """A command whose usage line names its arguments in capitals (``RUN_A RUN_B``), as click
    and argparse do, instead of typer's ``{run_a}``."""

    def collect_usage_pieces(self, ctx) -> list[str]:
        return [re.sub(r"^\{(.+)\}", lambda match: match.group(1).upper(), piece)
                for piece in super().collect_usage_pieces(ctx)]


class App(typer.Typer):
    """``typer.Typer`` with the project's help: click's plain formatter (it wraps at the
    terminal's width, at most 80 columns, and never cuts an option name or a default, where
    the rich boxes did) and ``PlainUsageCommand`` usage lines."""

    def __init__(self, **kwargs):
        kwargs.setdefault("rich_markup_mode", None)
        super().__init__(**kwargs)

    def command(self, *args, cls=PlainUsageCommand, **kwargs):
        return super().command(*args, cls=cls, **kwargs)


# -- numeric options: range and finiteness, checked while parsing ------------------------------
SEED_MAX = 2**32 - 1
"""Seeds are one 32-bit word of a numpy SeedSequence: a larger one would alias a smaller one."""


def check_seed(seed: int, name: str) -> int:
    """``seed`` if it is a 32-bit seed (0 .. SEED_MAX), else a one-line error naming ``name``.

    For code paths that do not come through an option (a configuration, a manifest)."""
    if not 0 <= int(seed) <= SEED_MAX:
        raise DitaevalError(f"{name} {seed} does not fit in 32 bits: use 0 .. {SEED_MAX}")
    return int(seed)


def number(*decls: str, help: str, low: float, high: float):
    """A float option in [low, high]. Both bounds are required: the range check refuses NaN
    (it fails every comparison) and +-inf, so what passes is finite."""
    return typer.Option(*decls, help=help, min=low, max=high)


def count(*decls: str, help: str, low: int = 1, high: int | None = None):
    """An integer option in [low, high] (high optional)."""
    return typer.Option(*decls, help=help, min=low, max=high)


Seed = Annotated[int, count("--seed", help="Episode seed (0 .. 2^32 - 1).", low=0, high=SEED_MAX)]
WorldSeed = Annotated[int, count("--world-seed", help="Seed of the built-in world (0 .. 2^32 - 1).",
                                 low=0, high=SEED_MAX)]
MAX_PER_SCENE = 10_000
PerScene = Annotated[int, count("--per-scene", help=f"Episodes per scene (1 .. {MAX_PER_SCENE}).",
                                high=MAX_PER_SCENE)]
BatchSize = Annotated[int, count("--batch-size", help="Episodes stepped together (results do not "
                                                      "depend on it).", high=65_536)]
MAX_PROCESSES = 1024
Processes = Annotated[int, count("--nproc", help="Training processes on this machine, joined by torch.distributed "
                                            f"(1 .. {MAX_PROCESSES}; they split the episodes).",
                                 high=MAX_PROCESSES)]
# One range per quantity, for every command that takes it (an option or a sweep's values).
THRESHOLD_RANGE = (0.0, 2.0)  # p_d + p_lambda lies in 0 .. 2
FOCAL_GAMMA_RANGE = (0.0, 10.0)
Threshold = Annotated[float, number("--threshold", help="dita: Done when detected and p_d + p_lambda "
                                                        ">= this (0 .. 2).", low=THRESHOLD_RANGE[0],
                                    high=THRESHOLD_RANGE[1])]


DataDir = Annotated[Path | None, typer.Option(
    "--data-dir", help="A thor_v1_offline_data folder; default: the built-in world.")]
CacheDir = Annotated[Path | None, typer.Option(
    "--cache-dir", help="Cache folder (default $DITAEVAL_CACHE, else the user cache dir).")]
Json = Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")]
EngineName = Annotated[str, typer.Option(
    "--engine", help="Where a sweep's cells run: local (here, in turn) or ray (one Ray task per cell).")]
Address = Annotated[str | None, typer.Option(
    "--address", help="Ray cluster to run the cells on (auto or HOST:PORT; default: a local "
                      "instance with this machine's CPUs).")]


# -- scene lists: one form in every command ------------------------------------------------------
def scenes_option(flag: str, help: str):
    """A scene-list option: comma-separated names, and the flag may repeat (``--scenes A,B``
    is ``--scenes A --scenes B``); read it with ``scene_list``."""
    return typer.Option(flag, help=f"{help} Comma-separated; the flag may repeat.", metavar="SCENES")


Scenes = Annotated[list[str] | None, scenes_option("--scenes", help="Only these scenes.")]


def scene_list(values: list[str] | None, flag: str = "--scenes") -> list[str] | None:
    """The scene names of a scene-list option (``None``: the option was not given)."""
    if values is None:
        return None
    names = [name.strip() for value in values for name in value.split(",") if name.strip()]
    if not names:  # an empty list would silently mean "the whole split"
        raise DitaevalError(f"{flag} {','.join(values)!r} names no scene; give comma-separated scenes, "
                            f"e.g. FloorPlan1,FloorPlan2, or leave the option out for the split")
    return names
