"""Building the built-in world's scenes on every core, with one progress bar.

``build_builtin(world, names, jobs=None)`` generates the named scenes that are not built
yet, one process per core by default (``default_jobs``), and parses each into the binary
cache in the same worker, so the caller then loads every scene in milliseconds. Each scene
is generated from (name, world seed) alone, so the files do not depend on ``jobs``.
Commands call it before their first ``World.load`` (which would build one scene at a time).
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from ditaeval.errors import DitaevalError
from ditaeval.lifetime import exit_with_parent
from ditaeval.world.source import World


def default_jobs() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _build_one(args: tuple[str, int, str, str]) -> tuple[str, float, bool]:
    """Worker: build one built-in scene and parse it into the binary cache.

    Returns (name, seconds, whether it was built rather than found complete).
    """
    from ditaeval.world.builtin import build_into, written_features
    from ditaeval.world.builtin.generate import is_complete
    from ditaeval.world.cache import load_scene

    name, world_seed, folder, cache_dir = args
    start = time.perf_counter()
    cached = is_complete(Path(folder))
    built = build_into(name, world_seed, Path(folder))
    load_scene(folder, cache_dir, written_features(built) if built else None)
    return name, time.perf_counter() - start, not cached


def build_builtin(world: World, names: list[str], jobs: int | None = None,
                  progress: bool = True) -> dict[str, float]:
    """Build the named built-in scenes in ``jobs`` processes (default: every CPU) and parse
    them into the cache; one progress bar over the scenes.

    Returns the seconds each scene took to build (0 for a cache hit).
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    if world.kind != "builtin":
        raise DitaevalError("`world build` builds the built-in world; drop --data-dir")
    jobs = default_jobs() if jobs is None else jobs
    if jobs < 1:
        raise DitaevalError(f"--jobs must be at least 1 (got {jobs})")
    tasks = [(name, world.world_seed, str(world.scene_folder(name)), str(world.cache_dir)) for name in names]
    seconds: dict[str, float] = {}
    columns = (TextColumn("[bold]building[/] {task.fields[scene]}"), BarColumn(), MofNCompleteColumn(),
               TimeElapsedColumn())
    with Progress(*columns, disable=not progress, transient=False) as bar:
        task = bar.add_task("build", total=len(tasks), scene="")

        def done(name: str, took: float, built: bool) -> None:
            seconds[name] = took if built else 0.0
            bar.update(task, advance=1, scene=name)

        if jobs == 1 or len(tasks) <= 1:
            for item in tasks:
                done(*_build_one(item))
        else:
            _build_in_processes(tasks, min(jobs, len(tasks)), done)
    return seconds


def _build_in_processes(tasks: list[tuple[str, int, str, str]], jobs: int, done) -> None:
    """Run ``_build_one`` over ``tasks`` in ``jobs`` processes, each on one BLAS thread (the
    cores are the parallelism), calling ``done`` as each scene finishes."""
    env_threads = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        with ProcessPoolExecutor(max_workers=jobs, initializer=exit_with_parent) as pool:
            futures = [pool.submit(_build_one, item) for item in tasks]
            for future in as_completed(futures):
                done(*future.result())
    finally:
        if env_threads is None:
            os.environ.pop("OMP_NUM_THREADS", None)
        else:
            os.environ["OMP_NUM_THREADS"] = env_threads


def build_missing(world: World, names: list[str], progress: bool = True) -> None:
    """Before a command loads ``names``: build the built-in ones not built yet on every core
    (nothing for a folder of offline data, or when every scene is there)."""
    if world.kind != "builtin":
        return
    from ditaeval.world.builtin.generate import is_complete

    missing = [name for name in names if not is_complete(world.scene_folder(name))]
    if missing:
        build_builtin(world, missing, progress=progress)
