"""The cells of an ablation folder: resumable, atomic, one file per setting.

A cell's episode records go to ``cells/<cell>.jsonl``, written atomically when the cell is
done; a rerun reads finished cells back (through the run records' schema, checked to be
the episodes the cell plans) and evaluates the rest, so an interrupted sweep resumes where
it stopped. ``sweep.json`` pins what the cells were made from (the checkpoints' hashes, the
episodes, the settings); a folder made for another sweep is refused. ``ablation_folder``:
one writer, and a refused ablation leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

from ditaeval.errors import DitaevalError
from ditaeval.evaluate.engines import LOCAL, Engine, run_tasks
from ditaeval.evaluate.rollout import record_line
from ditaeval.evaluate.run_folder import read_records
from ditaeval.io import (
    LOCK_FILE,
    SWEEP,
    atomic_write_json,
    atomic_write_text,
    check_output_folder,
    dumps_json,
    exclusive_folder,
)
from ditaeval.schema import read_json


@dataclass(frozen=True)
class Cell:
    """One setting of an ablation, evaluated on ``split``'s episodes. ``name`` is its file."""

    name: str
    split: str
    settings: dict


def cell_path(out_dir: Path, cell: Cell) -> Path:
    """Where an ablation folder keeps a finished cell's records: ``cells/<cell name>.jsonl``."""
    return Path(out_dir) / "cells" / f"{cell.name}.jsonl"


CELL_REMEDY = "delete the file to compute the cell again"


def read_cell(path: Path) -> list[dict]:
    """The checked episode records of a cell file (the schema of a run's episodes.jsonl)."""
    return read_records(path, remedy=CELL_REMEDY)


def episode_identity(record: dict) -> tuple:
    """What makes an episode record the one its cell planned: its id and its key."""
    return record["id"], record["key"]


def spec_identities(specs) -> list[tuple]:
    """The identities (``episode_identity``) of the records ``specs`` make, in order."""
    return [(spec.id, spec.key) for spec in specs]


def check_planned(path: Path, records: list[dict], planned: list[tuple],
                  identity: Callable[[dict], tuple] = episode_identity) -> list[dict]:
    """``records`` (read from ``path``) if they are those ``planned`` (their identities, in
    order), else one line naming the file and the first difference."""
    found = [identity(record) for record in records]
    if found != planned:
        if len(found) != len(planned):
            difference = f"holds {len(found)} records, the cell plans {len(planned)}"
        else:
            line = next(n for n, (a, b) in enumerate(zip(found, planned, strict=True), 1) if a != b)
            difference = f"line {line} is {found[line - 1]}, the cell plans {planned[line - 1]} there"
        raise DitaevalError(f"{path}: {difference}; {CELL_REMEDY}")
    return records


@contextlib.contextmanager
def ablation_folder(out: Path) -> Iterator[Path]:
    """Hold ``out`` as the one writer of an ablation while the block runs. A refusal (a
    ``DitaevalError``) before the block finished any cell removes every file and folder the
    block made, so nothing is left behind and the corrected command starts clean; an
    interruption keeps them (``--resume`` goes on from there)."""
    out = check_output_folder(out, SWEEP)
    before = set(out.rglob("*")) if out.is_dir() else set()
    with exclusive_folder(out, "ablation"):
        try:
            yield out
        except DitaevalError:
            made = set(out.rglob("*")) - before
            if not any(path.parent.name == "cells" and path.is_file() for path in made):
                for path in sorted(made, key=lambda p: len(p.parts), reverse=True):  # files before folders
                    if path.is_dir():
                        with contextlib.suppress(OSError):  # a folder something else wrote into stays
                            path.rmdir()
                    elif path.name != LOCK_FILE:  # exclusive_folder removes its own lock
                        path.unlink(missing_ok=True)
            raise


class CellStore:
    """The ``cells/`` folder of an ablation. Refuses a folder made by another sweep.

    ``reader(path)`` reads a cell file with its schema (by default ``read_cell``);
    ``identity(record)`` is what pairs a record with what its cell planned (by default
    ``episode_identity``).
    """

    def __init__(self, out_dir: Path, sweep: dict, reader: Callable[[Path], list[dict]] = read_cell,
                 identity: Callable[[dict], tuple] = episode_identity):
        self.out_dir = Path(out_dir)
        self.folder = self.out_dir / "cells"
        self.reader, self.identity = reader, identity
        marker = self.out_dir / "sweep.json"
        if marker.is_file():
            existing = read_json(marker, "a sweep record", "delete the folder or choose another --out")
            if existing != json.loads(dumps_json(sweep)):
                raise DitaevalError(f"{self.out_dir} holds an ablation made with other settings "
                                    "or checkpoints; choose another --out or delete it")
        else:
            atomic_write_json(marker, sweep)

    def path(self, cell: Cell) -> Path:
        return cell_path(self.out_dir, cell)

    def done(self, cell: Cell) -> bool:
        return self.path(cell).is_file()

    def load(self, cell: Cell, planned: list[tuple]) -> list[dict]:
        """A finished cell's checked records, which must be those ``planned``."""
        path = self.path(cell)
        return check_planned(path, self.reader(path), planned, self.identity)

    def save(self, cell: Cell, records: list[dict]) -> None:
        """The records as ``episodes.jsonl`` lines of ``ditaeval run`` (same bytes)."""
        atomic_write_text(self.path(cell), "".join(record_line(r) + "\n" for r in records))


def progress(*columns):
    """A rich progress display with these columns, on stderr."""
    from rich.console import Console
    from rich.progress import Progress

    return Progress(*columns, console=Console(stderr=True))


def run_cells(store: CellStore, cells: list[Cell], planned: Callable[[Cell], list[tuple]],
              evaluate: Callable[[Cell, Callable[[dict], None]], list[dict]],
              description: str, engine: Engine = LOCAL) -> dict[str, list[dict]]:
    """Evaluate every unfinished cell (finished ones are read back and checked against
    ``planned(cell)``, the identities of the records it must hold), with a progress bar,
    on ``engine`` (``engines.py``: here, or one Ray task per cell).

    evaluate(cell, on_record) returns the cell's records in episode-id order and calls
    on_record once per finished episode (it moves the bar).
    Each finished cell is saved at once, so an interrupted sweep keeps it.
    """
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    todo = [cell for cell in cells if not store.done(cell)]
    results = {cell.name: store.load(cell, planned(cell)) for cell in cells if store.done(cell)}
    total = sum(len(planned(cell)) for cell in todo)
    with progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[cell]}"), TimeElapsedColumn(),
                  TimeRemainingColumn()) as bar:
        task = bar.add_task(description, total=max(total, 1), cell="")
        if not todo:
            bar.update(task, completed=1, cell=f"{len(cells)} cells reused")
        elif engine.name != "local":
            bar.update(task, cell=f"{len(todo)} cells on {engine.name}")

        def finished(cell: Cell, records: list[dict]) -> None:
            store.save(cell, records)
            results[cell.name] = records

        run_tasks(engine, todo, evaluate, finished, on_record=lambda _record: bar.advance(task),
                  started=lambda cell: bar.update(task, cell=cell.name))
    return results
