"""The values an ablation sweeps: ``START:STOP:STEP`` or a comma list (``parse_values``),
the reference value always among them (``with_reference``) and each value's label.
"""

from __future__ import annotations

import math

from ditaeval.errors import DitaevalError

VALUE_DIGITS = 6


MAX_VALUES = 1000  # a longer sweep is a typo in STEP, not an experiment to run for days


def _range_values(text: str, name: str) -> list[float]:
    """``START:STOP:STEP`` (inclusive) -> floats; ValueError where it is not three numbers."""
    parts = [float(p) for p in text.split(":")]
    if len(parts) != 3:
        raise ValueError
    start, stop, step = parts
    if not all(math.isfinite(p) for p in parts):
        raise DitaevalError(f"{name} {text!r}: START, STOP and STEP must be finite numbers")
    if step <= 0 or stop < start:
        raise DitaevalError(f"{name} {text!r}: a range START:STOP:STEP needs STEP > 0 "
                            "and STOP >= START")
    count = int(math.floor((stop - start) / step + 1e-9)) + 1
    if count > MAX_VALUES:
        raise DitaevalError(f"{name} {text!r}: {count} values; a sweep takes at most "
                            f"{MAX_VALUES}, use a larger STEP")
    return [start + k * step for k in range(count)]


def _list_values(text: str, name: str) -> list[float]:
    """``1.0,1.25,1.5`` -> floats; ValueError where an entry is not a number."""
    entries = text.split(",")
    if len(entries) > 1 and not all(entry.strip() for entry in entries):
        raise DitaevalError(f"{name} {text!r}: an empty entry in the comma list; "
                            "give numbers separated by single commas, e.g. 1.0,1.5,2.0")
    values = [float(p) for p in entries if p.strip()]
    if len(values) > MAX_VALUES:
        raise DitaevalError(f"{name} {text!r}: {len(values)} values; a sweep takes at "
                            f"most {MAX_VALUES}")
    return values


def parse_values(text: str, name: str = "--values", bounds: tuple[float, float] | None = None) -> list[float]:
    """``"1.0:2.0:0.1"`` (inclusive range) or ``"1.0,1.25,1.5"`` -> sorted unique floats, each
    within ``bounds`` (low, high) when given."""
    text = text.strip()
    try:
        values = _range_values(text, name) if ":" in text else _list_values(text, name)
    except ValueError:
        raise DitaevalError(f"{name} {text!r}: give START:STOP:STEP or a comma list of "
                            "numbers, e.g. 1.0:2.0:0.1 or 1.0,1.5,2.0") from None
    values = sorted({round(v, VALUE_DIGITS) for v in values})
    if not values or not all(math.isfinite(v) for v in values):
        raise DitaevalError(f"{name} {text!r}: no finite values")
    if bounds is not None and not bounds[0] <= values[0] <= values[-1] <= bounds[1]:
        raise DitaevalError(f"{name} {text!r}: every value must lie in {bounds[0]:g} .. {bounds[1]:g}")
    return values


def with_reference(values: list[float], reference: float) -> list[float]:
    """The sweep's values, rounded, unique, sorted, with its reference value added."""
    return sorted({round(float(v), VALUE_DIGITS) for v in values} | {reference})


def value_label(value: float) -> str:
    """A file-name-safe, exact label of a value: 1.5 -> '1.5', 0.25 -> '0.25'."""
    return repr(round(float(value), VALUE_DIGITS))
