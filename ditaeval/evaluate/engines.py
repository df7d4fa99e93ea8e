"""Where a sweep's independent cells run: here, one after another (``local``), or as Ray
tasks (``ray``, the optional extra ``pip install -e ".[ray]"``), one task per cell.

Both engines hand each finished cell's records to the same callback, which writes the
cell through the sweep's resumable store (``cells.CellStore``) in the driver, so the files
are the same bytes whichever engine made them, and a rerun reuses every finished cell.

Ray: without an address a local instance is started with this machine's CPUs (and shut
down at the end); with ``--address`` (``auto`` or ``HOST:PORT``) the cells run on that
cluster, whose workers must import ditaeval and read the same data and checkpoint paths.
Each task declares one CPU and runs torch on one thread, as the local engine does, so a
cell's episodes are the same numbers on either engine. A cell that fails is reported with
its error once the others have finished (and been saved).
"""

from __future__ import annotations

import os
import socket
from collections.abc import Callable
from dataclasses import dataclass

from ditaeval.errors import DitaevalError

ENGINES = ("local", "ray")
CELL_CPUS = 1  # the resources each Ray task declares


@dataclass(frozen=True)
class Engine:
    """name: ``local`` or ``ray``; address: a Ray cluster (None: start a local instance)."""

    name: str = "local"
    address: str | None = None

    def __post_init__(self):
        if self.name not in ENGINES:
            raise DitaevalError(f"unknown engine {self.name!r}: use one of {', '.join(ENGINES)}")
        if self.address is not None and self.name != "ray":
            raise DitaevalError("--address applies to --engine ray only")
        if self.address is not None:  # at once, before the command does any work
            _check_address(self.address)


LOCAL = Engine()


def run_tasks(engine: Engine, cells: list, evaluate: Callable, finished: Callable,
              on_record: Callable[[dict], None], started: Callable = lambda cell: None) -> None:
    """Evaluate every cell (``evaluate(cell, on_record) -> records``) and call
    ``finished(cell, records)`` for each, in the driver.

    local: in order, ``started(cell)`` before each, ``on_record`` as its episodes finish.
    ray: as the tasks finish, ``on_record`` for each record of a cell when it comes back.
    Raises one ``DitaevalError`` naming the cells that failed, after the others were handed
    to ``finished``.
    """
    if engine.name == "local":
        for cell in cells:
            started(cell)
            finished(cell, evaluate(cell, on_record))
        return
    failures = _run_on_ray(engine, cells, evaluate, finished, on_record)
    if failures:
        name, error = next(iter(failures.items()))
        raise DitaevalError(f"{len(failures)} of {len(cells)} cells failed on Ray (first: {name}: "
                            f"{error}); the other cells are saved: rerun the same command to retry "
                            f"only the failed ones")


def _evaluate_cell(evaluate: Callable, cell) -> list[dict]:
    """The body of a Ray task: one cell on one torch thread (as the local engine)."""
    import torch

    torch.set_num_threads(1)
    return evaluate(cell, lambda _record: None)


def _ray():
    try:
        import ray
    except ImportError:
        raise DitaevalError('--engine ray needs Ray: pip install -e ".[ray]" (or pip install ray)') from None
    return ray


ADDRESS_TIMEOUT_SECONDS = 5.0


def _check_address(address: str) -> None:
    """A one-line error, within ``ADDRESS_TIMEOUT_SECONDS``, when nothing answers at
    ``HOST:PORT`` (``ray.init`` would retry for minutes); ``auto`` is left to Ray."""
    if address == "auto":
        return
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise DitaevalError(f"--address {address!r}: give auto or HOST:PORT (e.g. 127.0.0.1:6379)")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=ADDRESS_TIMEOUT_SECONDS).close()
    except OSError as err:
        raise DitaevalError(f"--address {address}: no Ray cluster answers there ({err.strerror or err}); "
                            f"start one (ray start --head) or run with --engine local") from None


def _run_on_ray(engine: Engine, cells: list, evaluate: Callable, finished: Callable,
                on_record: Callable[[dict], None]) -> dict[str, str]:
    ray = _ray()
    started_here = not ray.is_initialized()
    if started_here:
        try:
            if engine.address is None:
                ray.init(num_cpus=os.cpu_count() or 1, include_dashboard=False, log_to_driver=False,
                         configure_logging=False)
            else:
                ray.init(address=engine.address, log_to_driver=False, configure_logging=False)
        except (ConnectionError, ValueError, RuntimeError) as err:
            where = engine.address or "a local instance"
            raise DitaevalError(f"cannot start Ray ({where}): {str(err).splitlines()[0][:160]}; "
                                f"check --address, or run with --engine local") from None
    try:
        task = ray.remote(num_cpus=CELL_CPUS)(_evaluate_cell)
        shared = ray.put(evaluate)  # serialised once, read by every task
        pending = {task.remote(shared, cell): cell for cell in cells}
        failures: dict[str, str] = {}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            cell = pending.pop(ready[0])
            try:
                records = ray.get(ready[0])
            except ray.exceptions.RayError as err:
                failures[cell.name] = _first_line(err)
                continue
            for record in records:
                on_record(record)
            finished(cell, records)
        return failures
    finally:
        if started_here:
            ray.shutdown()


def _first_line(error: Exception) -> str:
    """The failing task's own exception, in one line (Ray wraps it with its traceback)."""
    cause = getattr(error, "cause", None)
    if cause is not None:
        return f"{type(cause).__name__}: {str(cause).splitlines()[0] if str(cause) else ''}"[:200]
    lines = [line for line in str(error).splitlines() if line.strip()]
    return (lines[-1] if lines else type(error).__name__)[:200]
