"""Paper eq. 2 on constructed inputs, and the relation prior's rule."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ditaeval.agents.base import DECISION_INDEX, DECISIONS
from ditaeval.agents.judge.control import fused_control
from ditaeval.agents.mjolnir.relations import RelationPrior
from ditaeval.world.classes import CLASS_INDEX, NUM_CLASSES
from ditaeval.world.scene import DONE

P_CON = np.array([0.1, 0.1, 0.1, 0.1, 0.1, 0.5])  # P_sub = uniform over the five moves


def decide(p_d, detected, u, threshold=1.5, p_con=P_CON):
    rows = len(p_d)
    return fused_control(np.tile(p_con, (rows, 1)), np.array(p_d, dtype=float), np.array(detected),
                         np.array(u, dtype=float), threshold)


def names(result):
    return [DECISIONS[d] for d in result.decision]


def test_each_branch_of_eq2():
    result = decide(p_d=[1.0, 0.6, 0.6, np.nan, 0.3],
                    detected=[True, True, True, False, True],
                    u=[[0.5, 0.99, 0.0], [0.5, 0.99, 0.1], [0.7, 0.99, 0.1], [0.0, 0.99, 0.1],
                       [0.2, 0.15, 0.95]])
    assert names(result) == ["fused", "judge_stop", "judge_go", "undetected", "judge_stop"]
    # fused: Done; judge_stop: the P_con sample (u1 = 0.99 -> Done, u1 = 0.15 -> RotateLeft)
    assert result.action.tolist() == [DONE, DONE, 0, 0, 1]
    # policy_action is always the P_con sample with u1
    assert result.policy_action.tolist() == [DONE, DONE, DONE, DONE, 1]


def test_go_on_and_undetected_never_take_done():
    rng = np.random.default_rng(0)
    u = rng.random((500, 3))
    u[:, 0] = np.maximum(u[:, 0], 0.5)  # the judge (p_d = 0.4) always says "go on"
    for detected in (True, False):
        result = decide(np.full(500, 0.4), np.full(500, detected), u)
        assert not (result.action == DONE).any()
        assert set(names(result)) == {"judge_go" if detected else "undetected"}
        counts = np.bincount(result.action, minlength=5)
        assert counts.min() > 60  # P_sub spreads over the five moves


def test_threshold_is_a_parameter():
    u = [[0.99, 0.0, 0.0]] * 2
    low = decide([0.5, 0.5], [True, False], u, threshold=0.9)
    high = decide([0.5, 0.5], [True, False], u, threshold=1.5)
    assert names(low) == ["fused", "undetected"] and names(high) == ["judge_go", "undetected"]
    assert low.action[0] == DONE and high.action[0] != DONE
    assert low.decision.dtype == np.int8 and DECISION_INDEX["fused"] == low.decision[0]


def test_threshold_boundary_is_inclusive():
    p_con = np.array([0.1, 0.1, 0.1, 0.1, 0.1, 0.5])
    result = decide([1.0], [True], [[0.99, 0.0, 0.0]], threshold=1.5, p_con=p_con)
    assert names(result) == ["fused"]


def test_argmax_judge_stops_iff_p_d_reaches_one_half_whatever_u0():
    p_d = [0.49, 0.5, 0.9, 0.2]
    for u0 in (0.0, 0.3, 0.99):
        u = [[u0, 0.99, 0.0]] * 4
        result = fused_control(np.tile(P_CON, (4, 1)), np.array(p_d), np.ones(4, dtype=bool),
                               np.array(u), threshold=1.5, judge_draw="argmax")
        assert names(result) == ["judge_go", "judge_stop", "judge_stop", "judge_go"]
        assert result.action.tolist() == [0, DONE, DONE, 0]  # judge_stop samples P_con (u1 = 0.99)
    # sampled: the same p_d give a decision that follows u0; the fusion rule applies to both
    sampled = decide([0.49, 0.49], [True, True], [[0.1, 0.0, 0.0], [0.9, 0.0, 0.0]])
    assert names(sampled) == ["judge_stop", "judge_go"]
    fused = fused_control(np.tile(P_CON, (1, 1)), np.array([1.0]), np.array([True]),
                          np.array([[0.0, 0.0, 0.0]]), judge_draw="argmax")
    assert names(fused) == ["fused"]
    with pytest.raises(ValueError, match="judge_draw"):
        fused_control(np.tile(P_CON, (1, 1)), np.array([1.0]), np.array([True]),
                      np.array([[0.0, 0.0, 0.0]]), judge_draw="median")


# -- relation prior ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def scene(reference_data, cache_dir):
    from ditaeval.world.cache import load_scene

    return load_scene(reference_data / "FloorPlan227", cache_dir)


def test_relation_prior_rule_on_the_real_scene(scene):
    prior = RelationPrior.from_scenes([scene], min_share=0.2, min_count=5)
    detected = scene.detected.astype(np.int64)
    joint = detected.T @ detected
    counts = np.diag(joint)
    i, j = CLASS_INDEX["Television"], CLASS_INDEX["Sofa"]
    expected = joint[i, j] >= 5 and joint[i, j] >= 0.2 * max(counts[i], counts[j])
    assert prior.adjacency[i, j] == float(expected)
    assert prior.adjacency.shape == (NUM_CLASSES, NUM_CLASSES)
    np.testing.assert_array_equal(prior.adjacency, prior.adjacency.T)
    assert np.all(np.diag(prior.adjacency) == 1)
    never = np.flatnonzero(counts == 0)
    assert prior.adjacency[never[0]].sum() == 1  # only its self loop
    table = prior.c2p["Living_Room"]["Television"]
    assert 0 < len(table) <= 3
    for parent, probability in table.items():
        k = CLASS_INDEX[parent]
        assert probability == pytest.approx(joint[i, k] / joint[i, i], abs=1e-6)
    assert list(table.values()) == sorted(table.values(), reverse=True)


def test_relation_prior_pools_scenes_and_round_trips(scene):
    twin = dataclasses.replace(scene, name="FloorPlan226", _cache={})
    pooled = RelationPrior.from_scenes([scene, twin])
    single = RelationPrior.from_scenes([scene])
    np.testing.assert_array_equal(pooled.adjacency, single.adjacency)  # shares are unchanged
    assert pooled.source["scenes"] == ["FloorPlan226", "FloorPlan227"]
    restored = RelationPrior.from_metadata(pooled.to_metadata(), pooled.adjacency)
    assert restored.c2p == pooled.c2p and restored.source == pooled.source


def test_relation_prior_from_original_files(tmp_path):
    import json

    import torch

    matrix = (np.random.default_rng(0).random((NUM_CLASSES, NUM_CLASSES)) < 0.1).astype(np.float32)
    torch.save(torch.from_numpy(matrix), tmp_path / "adjmat.dat")
    (tmp_path / "c2p_prob.json").write_text(json.dumps({"Kitchen": {"Mug": {"Sink": 0.4}}}))
    prior = RelationPrior.from_files(tmp_path / "adjmat.dat", tmp_path / "c2p_prob.json")
    np.testing.assert_array_equal(prior.adjacency, matrix)
    assert prior.c2p["Kitchen"]["Mug"]["Sink"] == 0.4
    torch.save(torch.zeros(3, 3), tmp_path / "bad.dat")
    from ditaeval.errors import DitaevalError

    with pytest.raises(DitaevalError, match="shape"):
        RelationPrior.from_files(tmp_path / "bad.dat")


def test_networks_run_on_one_thread_during_evaluation():
    import torch

    from ditaeval.agents.mjolnir.agent import one_thread

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with one_thread():
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
