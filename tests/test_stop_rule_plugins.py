"""Stop-rule plug-ins: ``ditaeval ablate judge --arm NAME=package.module:factory`` runs one more
arm beside the seven, on the same episodes and random streams, into the table and the
decomposition; a broken rule is one line before anything is written."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from cli_checks import one_line_error
from typer.testing import CliRunner

from ditaeval.agents.judge.stop_rule_plugins import PluginStopRule, check_p_stop, load_stop_rule, stop_inputs
from ditaeval.agents.mjolnir.encoding import ObservationEncoder, scene_box_features
from ditaeval.agents.plugins import PluginError
from ditaeval.cli import app
from ditaeval.evaluate.ablate_judge import DECOMPOSITION, parse_arms
from ditaeval.world.classes import CLASS_INDEX, NUM_CLASSES
from ditaeval.world.scene import NUM_ACTIONS

ARMS = ["policy", "gate", "judge", "judge-argmax", "box-judge", "oracle-judge", "oracle-stop"]
RULE = "examples.stop_rule.rule:make_rule"


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def cell(out, arm):
    return [json.loads(line) for line in (out / "cells" / f"test-arm={arm}.jsonl").open()]


@pytest.fixture(scope="module")
def common(tiny_data, tiny_checkpoints, cache_dir):
    return ["ablate", "judge", "--policy", tiny_checkpoints["policy-largest"], "--judge", tiny_checkpoints["judge"],
            "--data-dir", tiny_data, "--cache-dir", cache_dir, "--train-scenes", "FloorPlan231",
            "--per-scene", 3, "--seed", 1]


@pytest.fixture(scope="module")
def seven(tmp_path_factory, common):
    """A finished ablation of the seven arms."""
    out = tmp_path_factory.mktemp("rule") / "seven"
    result = invoke(*common, "--out", out)
    assert result.exit_code == 0, result.output
    return out


@pytest.mark.slow
def test_a_plugin_arm_joins_a_finished_ablation_on_the_same_episodes(seven, common, tmp_path):
    out = tmp_path / "eight"
    out.mkdir()
    for item in seven.iterdir():  # the finished seven, copied: --resume reuses their cells
        if item.is_dir():
            (out / item.name).mkdir()
            for file in item.iterdir():
                (out / item.name / file.name).write_bytes(file.read_bytes())
        else:
            (out / item.name).write_bytes(item.read_bytes())
    before = {arm: (out / "cells" / f"test-arm={arm}.jsonl").stat().st_mtime_ns for arm in ARMS}
    result = invoke(*common, "--out", out, "--resume", "--arm", f"box-size={RULE}")
    assert result.exit_code == 0, result.output
    assert {arm: (out / "cells" / f"test-arm={arm}.jsonl").stat().st_mtime_ns for arm in ARMS} == before
    assert json.loads((out / "plugin_arms.json").read_text()) == {"box-size": RULE}

    table = pd.read_csv(out / "judge.csv")
    assert table["setting"].tolist() == [*ARMS, "box-size"] and (table["n"] == 3).all()
    records = {arm: cell(out, arm) for arm in [*ARMS, "box-size"]}
    keys = {arm: [(r["key"], r["seed"], r["start"]) for r in rows] for arm, rows in records.items()}
    assert all(k == keys["judge"] for k in keys.values())
    assert {r["agent"] for r in records["box-size"]} == {"dita+box-size"}
    steps = [s for r in records["box-size"] for s in r["steps"]]
    assert all((s["p_d"] is None) == (not s["detected"]) for s in steps) and any(s["detected"] for s in steps)
    report = json.loads((out / "judge.json").read_text())
    assert report["arms"]["box-size"]["description"].endswith(RULE)
    markdown = (out / "judge.md").read_text()
    assert "| box-size |" in markdown and "With a plug-in stop rule in the judge's place" in markdown
    assert "Holm-corrected over the seven other arms" in markdown

    parts = pd.read_csv(out / "judge_decomposition.csv").set_index("term")
    base = [term for term, _, _ in DECOMPOSITION]
    assert parts.index.tolist() == [*base, "box-size over the gate", "remaining termination gap after box-size"]
    assert parts.loc[base, "sr"].sum() == pytest.approx(1.0, abs=1e-5)
    swapped = [base[0], base[1], "box-size over the gate", "remaining termination gap after box-size", *base[4:]]
    assert parts.loc[swapped, "sr"].sum() == pytest.approx(1.0, abs=1e-5)  # it in the judge's place
    rows = table.set_index("setting")
    gain = rows.loc["box-size", "sr"] - rows.loc["gate", "sr"]
    assert parts.loc["box-size over the gate", "sr"] == pytest.approx(gain, abs=1e-6)
    # Everything else is what the seven gave (the pairing is on the same episodes, Holm aside).
    old = pd.read_csv(seven / "judge.csv").set_index("setting")
    np.testing.assert_allclose(rows.loc[ARMS, ["sr", "spl", "d_sr"]], old.loc[ARMS, ["sr", "spl", "d_sr"]])


@pytest.mark.slow
def test_the_plugin_arm_reads_the_box_and_its_p_d_is_the_rules(seven, common, tmp_path, tiny_data, cache_dir):
    from ditaeval.world.source import World

    out = tmp_path / "one"
    result = invoke(*common, "--out", out, "--arm", f"box-size={RULE}")
    assert result.exit_code == 0, result.output
    scene = World.open(tiny_data, cache_dir).load("FloorPlan227")
    boxes = scene_box_features(scene, "largest")
    for record in cell(out, "box-size"):
        target = CLASS_INDEX[record["target"]]
        for step in record["steps"]:
            if step["detected"]:
                area = boxes.features(np.array([scene.state_id(step["state"])]), np.array([target]))[0, 3]
                assert step["p_d"] == pytest.approx(min(float(area) / 0.02, 1.0), abs=1e-6)
    judge_cell = "cells/test-arm=judge.jsonl"
    assert (out / judge_cell).read_bytes() == (seven / judge_cell).read_bytes()


@pytest.mark.parametrize("arm, fragment", [
    ("x=no_such_module:make", "no module named 'no_such_module'"),
    ("x=plugin_agents:rule_without_p_stop", "without name and p_stop"),
    ("x=plugin_agents:rule_list", "returned a list"),
    ("x=plugin_agents:rule_nan", "returned nan at row 0"),
    ("x=plugin_agents:rule_short", "returned shape (3,) for 2 rows"),
    ("x=plugin_agents:rule_ints", "returned dtype int64"),
    ("gate=plugin_agents:always_stop", "--arm gate: an arm of the ablation"),
    ("Big=plugin_agents:always_stop", "NAME is lower-case"),
    ("x", "give NAME=package.module:factory"),
    ("x=unknown-rule", "no installed ditaeval.stop_rules entry point"),
])
def test_a_broken_stop_rule_is_one_line_before_anything_is_written(common, tmp_path, arm, fragment):
    out = tmp_path / "judge"
    one_line_error(invoke(*common, "--out", out, "--arm", arm), fragment)
    assert not out.exists()


@pytest.mark.slow
def test_an_arm_name_keeps_its_spec(seven, common, tmp_path):
    out = tmp_path / "kept"
    assert invoke(*common, "--out", out, "--arm", "stop=plugin_agents:always_stop").exit_code == 0
    one_line_error(invoke(*common, "--out", out, "--resume", "--arm", f"stop={RULE}"),
                   "arm stop was made with plugin_agents:always_stop")
    one_line_error(invoke(*common, "--out", out, "--arm", "a=plugin_agents:always_stop", "--arm",
                          "a=plugin_agents:always_stop"), "--arm a: given twice")


# -- the pieces --------------------------------------------------------------------------------
def test_stop_inputs_hold_the_targets_box_the_policy_and_the_frame(tiny_data, cache_dir):
    from ditaeval.agents.mjolnir.embeddings import builtin_embeddings
    from ditaeval.world.source import World

    scene = World.open(tiny_data, cache_dir).load("FloorPlan227")
    target = int(np.flatnonzero(scene.detected.any(axis=0))[0])
    states = np.flatnonzero(scene.detected[:, target])[:5]
    order = np.array([3, 0, 4, 1, 2])[: len(states)]
    p_con = np.random.default_rng(0).dirichlet(np.ones(NUM_ACTIONS), len(states))
    groups = [(scene, order, states, np.full(len(states), target))]
    inputs = stop_inputs(groups, len(states), p_con, "largest", 1.5)
    context = ObservationEncoder(builtin_embeddings(), "largest").context(scene, states, np.full(len(states), target))
    row = context[:, target]  # [b, x, y, area, cos] of each state, in the order of `states`
    np.testing.assert_array_equal(inputs.states[order], states)
    np.testing.assert_allclose(inputs.box[order, :2], row[:, 1:3])
    np.testing.assert_allclose(inputs.box_area[order], row[:, 3])
    np.testing.assert_allclose(inputs.box[order, 2] * inputs.box[order, 3], row[:, 3], rtol=1e-5)
    np.testing.assert_array_equal(inputs.frame_features[order], scene.frame_features.get(states))
    np.testing.assert_array_equal(inputs.horizon[order], scene.state_horizon[states])
    assert (inputs.instances >= 1).all() and inputs.scenes == ("FloorPlan227",) * len(states)
    np.testing.assert_array_equal(inputs.p_lambda, p_con[:, 5])
    assert inputs.threshold == 1.5 and inputs.targets.max() < NUM_CLASSES
    rule = PluginStopRule(load_stop_rule("plugin_agents:always_stop"), "plugin_agents:always_stop", "largest", 1.5)
    assert rule.stop_probability(groups, len(states), p_con).tolist() == [1.0] * len(states)


def test_check_p_stop_takes_probabilities_or_decisions():
    assert check_p_stop(np.array([0.0, 0.25, 1.0]), 3, "r").tolist() == [0.0, 0.25, 1.0]
    assert check_p_stop(np.array([True, False]), 2, "r").tolist() == [1.0, 0.0]
    assert check_p_stop(np.zeros(0), 0, "r").shape == (0,)
    for bad, fragment in ((np.array([1.5]), "1.5 at row 0"), (np.array([-np.inf]), "-inf at row 0"),
                          (np.array(["a"]), "dtype <U1"), (0.5, "a float")):
        with pytest.raises(PluginError, match=fragment):
            check_p_stop(bad, 1, "r")


def test_parse_arms():
    assert parse_arms(["a=m:f", "b-2=pkg.mod:g"]) == {"a": "m:f", "b-2": "pkg.mod:g"}
    assert parse_arms(None) == {}
