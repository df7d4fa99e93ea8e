"""The timing both training benchmarks read: the trainer's clocks after each PPO update.

Imported by ``bench_train.py`` and ``bench_train_baselines.py`` (run as scripts from the
repository root, this folder is on ``sys.path``).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from ditaeval.train.state import TrainOptions
from ditaeval.train.trainer import train


class _Enough(Exception):
    """Raised from the progress callback once enough updates are timed."""


def update_marks(updates: int | None = None, **options) -> list[tuple[float, float, int]]:
    """(wall s, CPU s, env steps) after every update of a training of ``TrainOptions(**options)``
    into a temporary folder; stopped after ``updates + 1`` updates when given (else the
    configured episodes)."""
    marks: list[tuple[float, float, int]] = []

    def progress(event: dict) -> None:
        if "env_steps" in event:
            marks.append((time.perf_counter(), time.process_time(), event["env_steps"]))
            if updates is not None and len(marks) > updates:
                raise _Enough

    with tempfile.TemporaryDirectory() as out:
        try:
            train(TrainOptions(out=Path(out) / "run", command="bench", **options), progress)
        except _Enough:
            pass
    if len(marks) < 2:
        raise SystemExit(f"the training made {len(marks)} update(s): give it more episodes to time")
    return marks


def rates(marks: list[tuple[float, float, int]]) -> tuple[float, float]:
    """(env-steps/s, CPU seconds per update) between the first and the last mark."""
    (wall0, cpu0, steps0), (wall1, cpu1, steps1) = marks[0], marks[-1]
    return (steps1 - steps0) / (wall1 - wall0), (cpu1 - cpu0) / (len(marks) - 1)
