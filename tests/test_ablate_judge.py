"""`ditaeval ablate judge` end to end on the tiny world of conftest.py, the box judge's
calibration on constructed pairs with known answers, and the fusion-fire count."""

from __future__ import annotations

import json
from itertools import product

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from ditaeval.agents.judge.stop_rules import AreaPairs, BoxCalibration, best_area_threshold, calibrate_box_thresholds
from ditaeval.cli import app
from ditaeval.evaluate.paired_tables import decision_rates
from ditaeval.world.classes import CLASS_INDEX

ARMS = ["policy", "gate", "judge", "judge-argmax", "box-judge", "oracle-judge", "oracle-stop"]
OUTPUTS = ("judge.md", "judge.csv", "judge_decomposition.csv", "judge.json", "judge.png",
           "box_judge.json", "sweep.json")


def invoke(*args, code=0):
    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == code, result.output + repr(result.exception)
    return result


def folder_bytes(out):
    files = {name: (out / name).read_bytes() for name in OUTPUTS}
    files.update({f"cells/{p.name}": p.read_bytes() for p in sorted((out / "cells").iterdir())})
    return files


@pytest.fixture(scope="module")
def ablation(tmp_path_factory, tiny_data, tiny_checkpoints, cache_dir):
    """The options of a small judge ablation and the folder of one uninterrupted run."""
    common = ["ablate", "judge", "--policy", tiny_checkpoints["policy-largest"], "--judge",
              tiny_checkpoints["judge"], "--data-dir", tiny_data, "--cache-dir", cache_dir,
              "--train-scenes", "FloorPlan231", "--per-scene", 3, "--seed", 1]
    out = tmp_path_factory.mktemp("judge") / "first"
    invoke(*common, "--out", out)
    return common, out


def cell(out, arm):
    return [json.loads(line) for line in (out / "cells" / f"test-arm={arm}.jsonl").open()]


@pytest.mark.slow
def test_every_arm_on_the_same_episodes_paired_against_the_judge(ablation):
    _, out = ablation
    table = pd.read_csv(out / "judge.csv")
    assert table["setting"].tolist() == ARMS and (table["n"] == 3).all()
    others = table[table["setting"] != "judge"]
    assert table.loc[table["setting"] == "judge", "holm_p"].isna().all()
    assert others["holm_p"].between(0, 1).all() and (others["holm_p"] >= others["mcnemar_p"] - 1e-12).all()
    for column in ("sr_low", "sr_high", "d_sr_low", "d_sr_high", "fused_per_1000_steps",
                   "sr_Living_Room", "sr_Living_Room_low"):
        assert table[column].notna().all(), column
    cells = {arm: cell(out, arm) for arm in ARMS}
    keys = {arm: [(r["key"], r["seed"], r["start"]) for r in records] for arm, records in cells.items()}
    assert all(k == keys["judge"] for k in keys.values())
    markdown = (out / "judge.md").read_text()
    assert all(f"| {arm}" in markdown for arm in ARMS) and "Holm p" in markdown
    assert "navigation gap" in markdown and "Living room SR" in markdown


@pytest.mark.slow
def test_each_arm_decides_done_as_described(ablation):
    _, out = ablation
    steps = {arm: [s for r in cell(out, arm) for s in r["steps"]] for arm in ARMS}
    assert {s["decision"] for s in steps["policy"]} == {"policy"}
    assert all(s["p_d"] is None for arm in ("policy", "oracle-stop") for s in steps[arm])
    for arm in ("gate", "judge", "judge-argmax", "box-judge", "oracle-judge"):
        assert all((s["p_d"] is None) == (not s["detected"]) for s in steps[arm]), arm
        assert any(s["detected"] for s in steps[arm]), arm
    assert all(s["p_d"] == 1.0 for s in steps["gate"] if s["detected"])
    assert all(s["p_d"] == float(s["visible"]) for s in steps["oracle-judge"] if s["detected"])
    assert {s["p_d"] for s in steps["box-judge"] if s["detected"]} <= {0.0, 1.0}
    for s in steps["judge-argmax"]:
        if s["decision"] in ("judge_stop", "judge_go"):
            assert (s["decision"] == "judge_stop") == (s["p_d"] >= 0.5)
    for record in cell(out, "oracle-stop"):
        visible = [s["visible"] for s in record["steps"]]
        done = [s["action"] == 5 for s in record["steps"]]
        assert done == visible[: len(done)] and (not any(visible[:-1]))
    agents = {arm: cell(out, arm)[0]["agent"] for arm in ARMS}
    assert agents == {"policy": "mjolnir-o", "gate": "dita+gate", "judge": "dita",
                      "judge-argmax": "dita+judge-argmax", "box-judge": "dita+box-judge",
                      "oracle-judge": "dita+oracle-judge", "oracle-stop": "mjolnir-o+oracle-stop"}


@pytest.mark.slow
def test_the_decomposition_sums_to_100_and_uses_the_paired_differences(ablation):
    _, out = ablation
    parts = pd.read_csv(out / "judge_decomposition.csv")
    assert parts["term"].tolist() == ["policy alone", "gain from the gate", "judge over the gate",
                                      "remaining termination gap", "eq. 2 vs stopping at first sight",
                                      "navigation gap"]
    assert parts["sr"].sum() == pytest.approx(1.0, abs=1e-5)
    table = pd.read_csv(out / "judge.csv").set_index("setting")
    assert parts.loc[3, "sr"] == pytest.approx(table.loc["oracle-judge", "d_sr"], abs=1e-6)
    assert parts.loc[2, "sr"] == pytest.approx(-table.loc["gate", "d_sr"], abs=1e-6)
    assert parts.loc[5, "sr"] == pytest.approx(1 - table.loc["oracle-stop", "sr"], abs=1e-6)
    assert (parts["sr_interval"].iloc[1:5] == "paired bootstrap").all()


@pytest.mark.slow
def test_judge_arm_equals_ditaeval_run_and_reruns_are_byte_identical(ablation, tmp_path, tiny_data,
                                                                     tiny_checkpoints, cache_dir):
    common, out = ablation
    run_dir = tmp_path / "run"
    invoke("run", "--split", "test", "--agent", "dita", "--policy", tiny_checkpoints["policy-largest"],
           "--judge", tiny_checkpoints["judge"], "--data-dir", tiny_data, "--cache-dir", cache_dir,
           "--per-scene", 3, "--seed", 1, "--out", run_dir)
    assert (run_dir / "episodes.jsonl").read_bytes() == (out / "cells" / "test-arm=judge.jsonl").read_bytes()
    second = tmp_path / "second"
    invoke(*common, "--out", second, "--batch-size", 2)  # the batch size changes nothing
    assert folder_bytes(second) == folder_bytes(out)
    refused = invoke(*common, "--out", second, code=2)
    assert "--resume" in refused.stderr and len(refused.stderr.strip().splitlines()) == 1
    before = (second / "cells" / "test-arm=gate.jsonl").stat().st_mtime_ns
    invoke(*common, "--out", second, "--resume")  # reuses everything
    assert (second / "cells" / "test-arm=gate.jsonl").stat().st_mtime_ns == before
    assert folder_bytes(second) == folder_bytes(out)


@pytest.mark.slow
def test_an_interrupted_ablation_resumes_to_identical_files(ablation, tmp_path, monkeypatch):
    from ditaeval.evaluate.cells import CellStore

    common, out = ablation
    save = CellStore.save
    saved = []

    def save_then_interrupt(self, cell, records):
        if len(saved) == 3:
            raise KeyboardInterrupt  # Ctrl-C while the fourth cell finishes
        saved.append(cell.name)
        save(self, cell, records)

    monkeypatch.setattr(CellStore, "save", save_then_interrupt)
    half = tmp_path / "half"
    interrupted = invoke(*common, "--out", half, code=130)
    assert "interrupted" in interrupted.stderr
    assert len(list((half / "cells").iterdir())) == 3 and not (half / "judge.md").exists()
    monkeypatch.setattr(CellStore, "save", save)
    invoke(*common, "--out", half, "--resume")
    assert folder_bytes(half) == folder_bytes(out)


@pytest.mark.slow
def test_summary_of_one_ablation_is_its_decomposition(ablation, tmp_path):
    """`ablate summary` of the one real folder: one seed on one test scene, so each term's
    per-seed value and mean are judge_decomposition.csv's, and the seed interval is a point."""
    _, out = ablation
    invoke("ablate", "summary", out, "--out", tmp_path)
    parts = pd.read_csv(out / "judge_decomposition.csv")
    seeds = pd.read_csv(tmp_path / "judge_seeds.csv")
    assert seeds["term"].tolist() == parts["term"].tolist()
    for metric in ("sr", "spl"):
        np.testing.assert_allclose(seeds[f"{metric}_seed_0"], parts[metric], atol=2e-6)
        np.testing.assert_allclose(seeds[metric], parts[metric], atol=2e-6)
        np.testing.assert_allclose(seeds[f"{metric}_low"], seeds[f"{metric}_high"], atol=1e-12)


def test_bad_split_is_one_line(tmp_path):
    result = CliRunner().invoke(app, ["ablate", "judge", "--split", "train", "--out", str(tmp_path / "j")])
    assert result.exit_code == 2 and result.stderr.startswith("error: --split")
    assert not (tmp_path / "j").exists()


# -- the box judge's calibration ------------------------------------------------------------------
def brute_force_threshold(area, visible, cost):
    """The literal objective over every candidate; ties: the highest threshold."""
    best = None
    for t in sorted({*area.tolist(), np.inf}, reverse=True):
        stop = area >= t
        score = (stop & visible).sum() + (~stop & ~visible).sum() - cost * (stop & ~visible).sum()
        if best is None or score > best[0]:
            best = (score, t)
    return best[1]


def test_best_area_threshold_known_answers():
    area = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7])
    visible = np.array([False, True, True, True, False, True, True])
    assert best_area_threshold(area, visible) == 0.6  # a false stop costs 5: stay above 0.5
    assert best_area_threshold(area, visible, false_stop_cost=0) == 0.2  # TP + TN alone
    assert best_area_threshold(area, np.zeros(7, bool)) == np.inf  # never stop
    assert best_area_threshold(area, np.ones(7, bool)) == 0.1  # always stop
    tie = np.array([False, False, True, False, True, True])
    assert best_area_threshold(area[:6], tie, false_stop_cost=0) == 0.5  # 0.3 scores the same
    rng = np.random.default_rng(0)
    for cost in (0, 1, 5):
        area = rng.integers(0, 12, 60) / 12.0  # with repeated values
        visible = rng.random(60) < area
        assert best_area_threshold(area, visible, cost) == brute_force_threshold(area, visible, cost)


def test_calibration_falls_back_to_the_class_then_the_global_threshold():
    mug, vase, sofa, tv = (CLASS_INDEX[n] for n in ("Mug", "Vase", "Sofa", "Television"))
    # Mug, horizon 0: 25 pairs, visible iff area >= 0.20 -> its own cell: 0.20.
    # Mug, horizon 30: 5 pairs (too few), invisible at 0.20-0.24 -> the Mug's pooled 30: 0.25.
    # Sofa, horizon 0: 40 pairs, visible iff area >= 0.50 -> 0.50; it also sets the global.
    # Vase: 10 pairs (too few; alone 0.004) -> global; Television: never seen -> global.
    groups = [(mug, 0, np.arange(1, 26) / 100, np.arange(1, 26) >= 20),
              (mug, 30, np.arange(20, 25) / 100, np.zeros(5, bool)),
              (sofa, 0, np.arange(41, 81) / 100, np.arange(41, 81) >= 50),
              (vase, 0, np.arange(1, 11) / 1000, np.arange(1, 11) >= 4)]
    pairs = AreaPairs(*(np.concatenate(parts) for parts in zip(*(
        (np.full(len(a), c), np.full(len(a), h), a, v) for c, h, a, v in groups), strict=True)))
    calibration = calibrate_box_thresholds(pairs, "largest", min_samples=20)
    t = calibration.thresholds
    assert t[mug].tolist() == pytest.approx([0.20, 0.25]) and calibration.global_threshold == 0.50
    assert t[sofa, 0] == 0.50 and t[sofa, 1] == 0.50  # horizon 30 unseen: the Sofa's pooled
    assert t[vase].tolist() == [0.50, 0.50] and t[tv].tolist() == [0.50, 0.50]
    assert best_area_threshold(groups[3][2], groups[3][3]) == 0.004  # what the Vase's few say
    assert [calibration.sources[c, k] for c, k in ((mug, 0), (mug, 1), (sofa, 1), (vase, 0), (tv, 0))] == [
        "cell", "class", "class", "global", "global"]
    assert calibration.samples[mug].tolist() == [25, 5] and calibration.positives[mug].tolist() == [6, 0]
    restored = BoxCalibration.from_json(json.loads(json.dumps(calibration.to_json())))
    np.testing.assert_array_equal(restored.thresholds, calibration.thresholds)
    assert (restored.sources == calibration.sources).all()


# -- how often the fusion rule fired ----------------------------------------------------------------
def test_decision_rates_count_fusion_fires():
    def record(decisions):
        return {"steps": [{"decision": d} for d in decisions]}

    records = [record(["undetected", "judge_go", "fused"]), record(["undetected"] * 6 + ["judge_stop"]),
               record(["fused"])]
    rates = decision_rates(records, "fused")
    assert rates == {"steps": 11, "fused": 2, "fused_per_1000_steps": pytest.approx(2000 / 11),
                     "fused_per_episode": pytest.approx(2 / 3)}
    assert decision_rates(records, "judge_go")["judge_go"] == 1
    empty = decision_rates([], "fused")
    assert empty["steps"] == 0 and np.isnan(empty["fused_per_1000_steps"])


@pytest.mark.slow
def test_threshold_sweep_reports_fusion_fires_per_cell(tmp_path, tiny_data, tiny_checkpoints, cache_dir):
    out = tmp_path / "sweep"
    invoke("ablate", "threshold", "--values", "0.5,2.0", "--policy", tiny_checkpoints["policy-largest"],
           "--judge", tiny_checkpoints["judge"], "--data-dir", tiny_data, "--cache-dir", cache_dir,
           "--per-scene", 2, "--seed", 1, "--out", out)
    table = pd.read_csv(out / "threshold.csv")
    for split, value in product(("val", "test"), (0.5, 1.5, 2.0)):
        row = table[(table["split"] == split) & (table["threshold"] == value)].iloc[0]
        records = [json.loads(line) for line in
                   (out / "cells" / f"{split}-threshold={value!r}.jsonl").open()]
        expected = decision_rates(records, "fused")
        assert row["fused"] == expected["fused"] and row["steps"] == expected["steps"]
        assert row["fused_per_1000_steps"] == pytest.approx(expected["fused_per_1000_steps"], abs=1e-6)
    low, high = (table[(table["split"] == "test") & (table["threshold"] == v)].iloc[0] for v in (0.5, 2.0))
    assert low["fused"] > 0 and high["fused"] == 0  # p_d + p_lambda never reaches 2
    assert "fused / 1000 steps" in (out / "threshold.md").read_text()
