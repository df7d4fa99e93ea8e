"""The sweep machinery of the ablations: values, labels, best-value choice, resumable cells.

(The statistics the ablations use, Holm, AUC and calibration, are tested in
test_evaluate_stats.py.)
"""

from __future__ import annotations

import re

import pandas as pd
import pytest

from ditaeval.errors import DitaevalError
from ditaeval.evaluate.ablate_threshold import choose_best
from ditaeval.evaluate.cells import Cell, CellStore, run_cells
from ditaeval.evaluate.sweep_values import parse_values, value_label, with_reference
from ditaeval.io import read_jsonl


def test_parse_values_range_and_list():
    assert parse_values("1.0:2.0:0.1") == [1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7, 1.8, 1.9, 2.0]
    assert parse_values("1.5,1.0,1.25,1.5") == [1.0, 1.25, 1.5]
    assert parse_values("0,0.5,0.7,1,2") == [0.0, 0.5, 0.7, 1.0, 2.0]
    for bad in ("a,b", "1:2", "2:1:0.1", "1:2:0", ""):
        with pytest.raises(DitaevalError):
            parse_values(bad)


def test_the_reference_value_is_always_swept():
    assert with_reference([2.0, 1.0, 1.0000001], 1.5) == [1.0, 1.5, 2.0]
    assert with_reference([0.5], 0.0) == [0.0, 0.5]
    assert with_reference([1.5], 1.5) == [1.5]


def test_choose_best_ties():
    rows = pd.DataFrame({"value": [1.0, 1.4, 1.6, 2.0], "sr": [0.5, 0.6, 0.6, 0.6],
                         "spl": [0.2, 0.3, 0.3, 0.3]})
    assert choose_best(rows) == 1.4  # same SR, SPL, distance: the lower value
    rows.loc[3, "spl"] = 0.31
    assert choose_best(rows) == 2.0
    assert value_label(1.5) == "1.5" and value_label(0.1 + 0.2) == "0.3"


def summary_store(folder, sweep):
    """A store of plain records {"id", "v"} (as a sweep of trainings keeps its summaries)."""
    return CellStore(folder, sweep, reader=read_jsonl, identity=lambda record: (record["id"],))


def test_cells_are_reused_and_other_sweeps_refused(tmp_path):
    cells = [Cell(f"v={k}", "val", {"v": k}) for k in range(3)]
    calls = []

    def evaluate(cell, on_record):
        calls.append(cell.name)
        records = [{"id": i, "v": cell.settings["v"]} for i in range(2)]
        for record in records:
            on_record(record)
        return records

    def planned(cell):
        return [(0,), (1,)]

    store = summary_store(tmp_path, {"kind": "test", "seed": 0})
    first = run_cells(store, cells, planned, evaluate, "test")
    assert calls == ["v=0", "v=1", "v=2"]
    (tmp_path / "cells" / "v=1.jsonl").unlink()  # as if interrupted during that cell
    again = run_cells(summary_store(tmp_path, {"kind": "test", "seed": 0}), cells, planned, evaluate, "t")
    assert calls[3:] == ["v=1"] and again == first
    with pytest.raises(DitaevalError, match="other settings"):
        CellStore(tmp_path, {"kind": "test", "seed": 1})


def test_a_cell_of_other_records_than_planned_is_refused(tmp_path):
    cell = Cell("only", "val", {})
    store = summary_store(tmp_path, {"kind": "test"})
    store.save(cell, [{"id": 0}, {"id": 5}])

    def evaluate(cell, on_record):
        raise AssertionError("a finished cell must not be recomputed")

    path = tmp_path / "cells" / "only.jsonl"
    with pytest.raises(DitaevalError, match=re.escape(f"{path}: holds 2 records, the cell plans 3; delete the file")):
        run_cells(store, [cell], lambda c: [(0,), (1,), (2,)], evaluate, "t")
    with pytest.raises(DitaevalError, match=re.escape(f"{path}: line 2 is (5,), the cell plans (1,) there")):
        run_cells(store, [cell], lambda c: [(0,), (1,)], evaluate, "t")


def test_an_episode_cell_is_read_with_the_run_record_schema(tmp_path):
    cell = Cell("only", "val", {})
    store = CellStore(tmp_path, {"kind": "test"})  # episode records: run_folder's schema
    store.save(cell, [{"id": 0, "success": "yes", "spl": 5.0}])
    with pytest.raises(DitaevalError, match=r"only.jsonl: line 1: the episode record lacks 'key'; delete the file"):
        run_cells(store, [cell], lambda c: [(0, "FloorPlan1/0")], lambda c, r: [], "t")
    (tmp_path / "cells" / "only.jsonl").write_bytes(b"\xff\xfe[]\n")
    with pytest.raises(DitaevalError, match="line 1 is not UTF-8 text"):
        run_cells(store, [cell], lambda c: [(0, "FloorPlan1/0")], lambda c, r: [], "t")


def test_parse_values_refuses_infinite_huge_and_gappy_input():
    for bad, message in (("1:inf:1", "must be finite"), ("nan:2:0.1", "must be finite"),
                         ("1:2:0.0000001", "at most 1000"), ("1,,2", "empty entry"),
                         ("1,2,", "empty entry")):
        with pytest.raises(DitaevalError, match=message):
            parse_values(bad)
