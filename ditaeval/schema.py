"""Checked reading of the files ditaeval writes: one set of field checks, one error type.

Every reader of a record (a run's manifest and episodes, an ablation's cells and
``sweep.json``, a training's ``training.json``, a judge-ablation cache) checks what it
reads against a table of fields (name -> ``Check``) before any number of it reaches a
table. What fails is a one-line ``DitaevalError`` that names the file (and line), what is
wrong in it and what to do: never a traceback, never a number.
"""

from __future__ import annotations

import json
import math
import os
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ditaeval.errors import DitaevalError

Check = tuple[Callable[[object], bool], str]
"""(accepts the value, what is expected, as a phrase for the error)."""


def _is_number(value: object) -> bool:  # bool is an int in Python, not a number in a record
    return type(value) in (int, float) and math.isfinite(value)


def is_fraction(value: object) -> bool:
    """A finite number in [0, 1]."""
    return _is_number(value) and 0 <= value <= 1


INT: Check = (lambda v: type(v) is int, "an integer")
COUNT: Check = (lambda v: type(v) is int and v >= 0, "an integer >= 0")
POSITIVE: Check = (lambda v: type(v) is int and v >= 1, "an integer >= 1")
NUMBER: Check = (_is_number, "a finite number")
FRACTION: Check = (is_fraction, "a number in [0, 1]")
TEXT: Check = (lambda v: type(v) is str, "a string")
BOOL: Check = (lambda v: type(v) is bool, "true or false")
OBJECT: Check = (lambda v: isinstance(v, dict), "an object")
LIST: Check = (lambda v: isinstance(v, list), "a list")
PROBABILITY: Check = (lambda v: v is None or is_fraction(v), "null or a number in [0, 1]")


def one_of(*values: object) -> Check:
    """A check that accepts exactly these values."""
    return (lambda v: v in values, " or ".join(json.dumps(value) for value in values))


def field_problem(values: dict, fields: dict[str, Check], prefix: str = "") -> str | None:
    """What is wrong with ``values`` against ``fields``, or None (``prefix`` names the
    object, e.g. ``"config."``). Extra fields are allowed."""
    for name, (accepts, expected) in fields.items():
        if name not in values:
            return f"lacks {prefix + name!r}"
        if not accepts(values[name]):
            return f"{prefix + name!r} is {json.dumps(values[name])[:40]}, not {expected}"
    return None


def read_json(path: str | os.PathLike, what: str, remedy: str,
              fields: dict[str, Check] | None = None) -> dict:
    """The JSON object in ``path``, checked against ``fields``; else one line: ``path``
    is missing, not UTF-8, not JSON, not an object or not ``what`` (a phrase such as
    "a training record"), then ``remedy``."""
    path = Path(path)
    try:
        value = json.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise DitaevalError(f"{path}: no such file; {remedy}") from None
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise DitaevalError(f"{path}: not valid JSON text, the file is damaged; {remedy}") from None
    if not isinstance(value, dict):
        raise DitaevalError(f"{path}: not {what} (a JSON object); {remedy}")
    problem = field_problem(value, fields or {})
    if problem is not None:
        raise DitaevalError(f"{path}: not {what} (it {problem}); {remedy}")
    return value


def read_npz(path: str | os.PathLike, arrays: dict[str, str], remedy: str) -> dict[str, np.ndarray]:
    """The arrays of an ``.npz`` cache, each named in ``arrays`` (name -> numpy dtype kind:
    "f" float, "i" integer, "b" bool) and all of one length; else one line naming the
    file and ``remedy``. No code runs on load (``allow_pickle=False``)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            loaded = {name: data[name] for name in data.files}
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError):
        raise DitaevalError(f"{path}: not a readable .npz archive (cut off or damaged); {remedy}") from None
    for name, kind in arrays.items():
        if name not in loaded:
            raise DitaevalError(f"{path}: lacks the array {name!r}; {remedy}")
        if loaded[name].dtype.kind != kind or loaded[name].ndim == 0:
            raise DitaevalError(f"{path}: the array {name!r} is {loaded[name].dtype} of shape "
                                f"{loaded[name].shape}, not the expected kind; {remedy}")
    lengths = {len(loaded[name]) for name in arrays}
    if len(lengths) > 1:
        raise DitaevalError(f"{path}: its arrays have different lengths {sorted(lengths)}; {remedy}")
    return loaded
