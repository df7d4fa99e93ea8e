"""Shared pieces of the command line: error handling and common options."""

from __future__ import annotations

import functools
import sys
from pathlib import Path
from typing import Annotated

import typer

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
        except KeyboardInterrupt:
            print("interrupted: finished work is saved; rerun with --resume where the command "
                  "has it", file=sys.stderr)
            raise typer.Exit(130) from None

    return wrapper


DataDir = Annotated[Path | None, typer.Option(
    "--data-dir", help="A thor_v1_offline_data folder; default: the built-in world.")]
CacheDir = Annotated[Path | None, typer.Option(
    "--cache-dir", help="Cache folder (default $DITAEVAL_CACHE, else the user cache dir).")]
WorldSeed = Annotated[int, typer.Option("--world-seed", help="Seed of the built-in world.")]
Json = Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")]
