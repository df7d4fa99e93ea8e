"""The ablations' pure functions: values, Holm, AUC, calibration, best-value choice, cells."""

from __future__ import annotations

import itertools

import numpy as np
import pandas as pd
import pytest

from ditaeval.errors import DitaevalError
from ditaeval.evaluate.ablations import (
    Cell,
    CellStore,
    auc_score,
    choose_best,
    expected_calibration_error,
    holm_adjust,
    parse_values,
    precision_recall,
    reliability_bins,
    run_cells,
    value_label,
)


def test_parse_values_range_and_list():
    assert parse_values("1.0:2.0:0.1") == [1.0, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7, 1.8, 1.9, 2.0]
    assert parse_values("1.5,1.0,1.25,1.5") == [1.0, 1.25, 1.5]
    assert parse_values("0,0.5,0.7,1,2") == [0.0, 0.5, 0.7, 1.0, 2.0]
    for bad in ("a,b", "1:2", "2:1:0.1", "1:2:0", ""):
        with pytest.raises(DitaevalError):
            parse_values(bad)


def test_holm_by_hand():
    adjusted = holm_adjust([0.01, 0.04, 0.03, 0.005])
    np.testing.assert_allclose(adjusted, [0.03, 0.06, 0.06, 0.02])
    np.testing.assert_allclose(holm_adjust([0.5, 0.9]), [1.0, 1.0])
    assert len(holm_adjust([])) == 0


def test_holm_is_between_raw_and_bonferroni():
    rng = np.random.default_rng(0)
    p = rng.random(12) ** 3
    adjusted = holm_adjust(p)
    assert np.all(adjusted >= p - 1e-12)
    assert np.all(adjusted <= np.minimum(1, len(p) * p) + 1e-12)
    order = np.argsort(p)
    assert np.all(np.diff(adjusted[order]) >= -1e-12)  # monotone in the raw p-values


def test_auc_equals_pairwise_count():
    rng = np.random.default_rng(1)
    scores = np.round(rng.random(40), 1)  # ties on purpose
    labels = rng.random(40) < 0.4
    pairs = list(itertools.product(scores[labels], scores[~labels]))
    expected = np.mean([1.0 if a > b else 0.5 if a == b else 0.0 for a, b in pairs])
    assert auc_score(scores, labels) == pytest.approx(expected)
    assert auc_score([0.9, 0.8, 0.1], [True, True, False]) == 1.0
    assert np.isnan(auc_score([0.1, 0.2], [True, True]))


def test_calibration_by_hand():
    probs = np.array([0.05, 0.05, 0.95, 0.95, 1.0])
    labels = np.array([0, 1, 1, 1, 1])
    table = reliability_bins(probs, labels, bins=10)
    assert table["count"].tolist() == [2, 0, 0, 0, 0, 0, 0, 0, 0, 3]
    # bin 0: |0.5 - 0.05| * 2/5; bin 9: |1 - (0.95+0.95+1)/3| * 3/5
    expected = 0.45 * 2 / 5 + abs(1 - 2.9 / 3) * 3 / 5
    assert expected_calibration_error(probs, labels, bins=10) == pytest.approx(expected)
    assert expected_calibration_error(np.array([0.3, 0.7]), np.array([0, 1]), bins=2) == pytest.approx(0.3)


def test_precision_recall():
    assert precision_recall([1, 1, 0, 0], [1, 0, 1, 0]) == (0.5, 0.5)
    precision, recall = precision_recall([0, 0], [1, 0])
    assert np.isnan(precision) and recall == 0.0


def test_choose_best_ties():
    rows = pd.DataFrame({"value": [1.0, 1.4, 1.6, 2.0], "sr": [0.5, 0.6, 0.6, 0.6],
                         "spl": [0.2, 0.3, 0.3, 0.3]})
    assert choose_best(rows) == 1.4  # same SR, SPL, distance: the lower value
    rows.loc[3, "spl"] = 0.31
    assert choose_best(rows) == 2.0
    assert value_label(1.5) == "1.5" and value_label(0.1 + 0.2) == "0.3"


def test_cells_are_reused_and_other_sweeps_refused(tmp_path):
    cells = [Cell(f"v={k}", "val", {"v": k}) for k in range(3)]
    calls = []

    def evaluate(cell, on_record):
        calls.append(cell.name)
        records = [{"id": i, "v": cell.settings["v"]} for i in range(2)]
        for record in records:
            on_record(record)
        return records

    store = CellStore(tmp_path, {"kind": "test", "seed": 0})
    first = run_cells(store, cells, lambda cell: 2, evaluate, "test")
    assert calls == ["v=0", "v=1", "v=2"]
    (tmp_path / "cells" / "v=1.jsonl").unlink()  # as if interrupted during that cell
    again = run_cells(CellStore(tmp_path, {"kind": "test", "seed": 0}), cells, lambda c: 2, evaluate, "t")
    assert calls[3:] == ["v=1"] and again == first
    with pytest.raises(DitaevalError, match="other settings"):
        CellStore(tmp_path, {"kind": "test", "seed": 1})


def test_a_damaged_cell_file_is_refused(tmp_path):
    cell = Cell("only", "val", {})
    store = CellStore(tmp_path, {"kind": "test"})
    store.save(cell, [{"id": 0}])

    def evaluate(cell, on_record):
        raise AssertionError("a finished cell must not be recomputed")

    with pytest.raises(DitaevalError, match="delete the file"):
        run_cells(store, [cell], lambda c: 2, evaluate, "t")


def test_parse_values_refuses_infinite_huge_and_gappy_input():
    for bad, message in (("1:inf:1", "must be finite"), ("nan:2:0.1", "must be finite"),
                         ("1:2:0.0000001", "at most 1000"), ("1,,2", "empty entry"),
                         ("1,2,", "empty entry")):
        with pytest.raises(DitaevalError, match=message):
            parse_values(bad)
