"""The agents through the batched Agent interface, on the real FloorPlan227 scene."""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest
import torch

from ditaeval.agents.base import DECISION_INDEX, DECISIONS
from ditaeval.agents.judge.checkpoint import save_judge
from ditaeval.agents.judge.network import Judge, JudgeConfig
from ditaeval.agents.mjolnir.checkpoint import load_policy, save_policy
from ditaeval.agents.mjolnir.embeddings import builtin_embeddings
from ditaeval.agents.mjolnir.networks import MjolnirConfig, MjolnirO
from ditaeval.agents.mjolnir.relations import RelationPrior
from ditaeval.agents.registry import build_agent
from ditaeval.errors import DitaevalError
from ditaeval.world.episodes import scene_episodes
from ditaeval.world.scene import DONE, FrameFeatures

FRAME_DIM = 16


@pytest.fixture(scope="module")
def scene(reference_data, cache_dir, tmp_path_factory):
    """FloorPlan227 plus small synthetic frame features (the sample has none)."""
    from ditaeval.world.cache import load_scene

    real = load_scene(reference_data / "FloorPlan227", cache_dir)
    path = tmp_path_factory.mktemp("frames") / "frame_features.hdf5"
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as handle:
        for key in real.state_keys:
            handle[key] = rng.standard_normal(FRAME_DIM).astype(np.float32)
    copy = dataclasses.replace(real, _cache={})
    copy.frame_features = FrameFeatures(path, real.state_keys, FRAME_DIM)
    return copy


@pytest.fixture(scope="module")
def episodes(scene):
    return scene_episodes(scene, 6, seed=5)


@pytest.fixture(scope="module")
def networks():
    torch.manual_seed(0)
    embeddings = builtin_embeddings()
    adjacency = np.eye(len(embeddings), dtype=np.float32)
    policy = MjolnirO(MjolnirConfig(embed_dim=embeddings.shape[1]), embeddings, adjacency)
    with torch.no_grad():  # make Done likely enough that every branch is taken
        policy.actor_linear.bias[DONE] += 1.5
    judge = Judge(JudgeConfig(embed_dim=embeddings.shape[1], frame_dim=FRAME_DIM))
    return policy, judge


def run(agent, scene, episodes, steps, slots=None, seed=0):
    """Step the episodes together for a few steps; returns per-step StepResults and states."""
    slots = np.arange(len(episodes)) if slots is None else np.asarray(slots)
    agent.reset(slots, episodes, [scene] * len(episodes))
    states = np.array([scene.state_id(spec.start) for spec in episodes])
    draws = [np.random.default_rng([seed, spec.seed & 0xFFFF]).random((steps, 3)) for spec in episodes]
    history = []
    for t in range(steps):
        uniforms = np.stack([d[t] for d in draws])
        result = agent.act(slots, states, uniforms)
        history.append((states.copy(), result))
        states = scene.next_state[states, result.action].astype(np.int64)
    return history


@pytest.mark.slow
def test_oracle_reaches_every_goal_in_optimal_length(scene, episodes):
    agent = build_agent("oracle", 8)
    slots = np.array([7, 2, 0, 5, 1, 3])
    agent.reset(slots, episodes, [scene] * len(episodes))
    states = np.array([scene.state_id(spec.start) for spec in episodes])
    lengths = np.zeros(len(episodes), dtype=int)
    active = np.ones(len(episodes), dtype=bool)
    for _ in range(max(spec.optimal_length for spec in episodes)):
        rows = np.flatnonzero(active)
        result = agent.act(slots[rows], states[rows], np.zeros((len(rows), 3)))
        assert set(result.decision.tolist()) == {DECISION_INDEX["oracle"]}
        lengths[rows] += 1
        done = result.action == DONE
        for row, spec in zip(rows[done], np.array(episodes, dtype=object)[rows[done]], strict=True):
            assert scene.visible_class[states[row], agent.table.targets[slots[row]]], spec
        active[rows[done]] = False
        states[rows[~done]] = scene.next_state[states[rows[~done]], result.action[~done]]
    assert not active.any()
    assert lengths.tolist() == [spec.optimal_length for spec in episodes]


@pytest.mark.slow
def test_random_agent_fills_step_results(scene, episodes):
    history = run(build_agent("random", 6), scene, episodes, steps=5)
    for _, result in history:
        assert result.action.shape == (6,) and ((0 <= result.action) & (result.action < 6)).all()
        np.testing.assert_allclose(result.p_lambda, 1 / 6)
        assert np.isnan(result.p_d).all() and (result.decision == DECISION_INDEX["random"]).all()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["mjolnir-o", "dita", "mjolnir-o+oracle-stop"])
def test_batched_equals_one_slot_at_a_time(scene, episodes, networks, name):
    policy, judge = networks
    together = run(build_agent(name, 8, policy=policy, judge=judge), scene, episodes, 6,
                   slots=[3, 0, 7, 1, 6, 2])
    for row, spec in enumerate(episodes):
        alone = run(build_agent(name, 1, policy=policy, judge=judge), scene, [spec], 6)
        for (states, batch_result), (single_states, single) in zip(together, alone, strict=True):
            assert states[row] == single_states[0]
            assert batch_result.action[row] == single.action[0]
            assert batch_result.policy_action[row] == single.policy_action[0]
            assert batch_result.decision[row] == single.decision[0]
            np.testing.assert_allclose(batch_result.p_lambda[row], single.p_lambda[0], atol=1e-6)
            np.testing.assert_allclose(batch_result.p_d[row], single.p_d[0], atol=1e-6)


@pytest.mark.slow
def test_reset_clears_the_slot_memory(scene, episodes, networks):
    policy, _ = networks
    agent = build_agent("mjolnir-o", 2, policy=policy)
    run(agent, scene, episodes[:2], 4)  # leaves memory behind in both slots
    again = run(agent, scene, episodes[:1], 3, slots=[1])
    fresh = run(build_agent("mjolnir-o", 1, policy=policy), scene, episodes[:1], 3)
    for (_, a), (_, b) in zip(again, fresh, strict=True):
        np.testing.assert_allclose(a.p_lambda, b.p_lambda, atol=1e-6)
        assert a.action.tolist() == b.action.tolist()


@pytest.mark.slow
def test_dita_consults_the_judge_only_when_the_target_is_detected(scene, episodes, networks):
    policy, judge = networks
    agent = build_agent("dita", 6, policy=policy, judge=judge, threshold=1.2)
    seen = set()
    for states, result in run(agent, scene, episodes, 12):
        targets = agent.targets[np.arange(6)]
        detected = scene.detected[states, targets]
        assert np.isfinite(result.p_d[detected]).all() and np.isnan(result.p_d[~detected]).all()
        assert np.isfinite(result.p_lambda).all()
        names = [DECISIONS[d] for d in result.decision]
        for row, decision in enumerate(names):
            seen.add(decision)
            assert decision in ("fused", "judge_stop", "judge_go", "undetected")
            assert (decision == "undetected") == (not detected[row])
            if decision in ("judge_go", "undetected"):
                assert result.action[row] != DONE
            if decision == "fused":
                assert result.action[row] == DONE
                assert result.p_d[row] + result.p_lambda[row] >= 1.2
    assert {"undetected"} < seen  # the judge was consulted at some step


def _box_rule_at(scene, threshold: float):
    """A box judge whose every (class, horizon) threshold is ``threshold``."""
    from ditaeval.agents.judge.stop_rules import BoxAreaRule, BoxCalibration
    from ditaeval.world.scene import HORIZONS

    shape = (101, len(HORIZONS))
    return BoxAreaRule(BoxCalibration("largest", np.full(shape, threshold), np.full(shape, "global"),
                                      np.zeros(shape, int), np.zeros(shape, int), threshold))


@pytest.mark.parametrize("rule_name", ["gate", "oracle-judge", "box-judge"])
def test_stop_rules_give_p_d_on_constructed_states(scene, rule_name):
    """gate: 1 where detected; oracle: visible; box: the target's box area >= the threshold."""
    from ditaeval.agents.judge.stop_rules import GateRule, OracleRule
    from ditaeval.agents.mjolnir.encoding import scene_box_features

    detected_pairs = np.argwhere(scene.detected)
    picked = detected_pairs[np.random.default_rng(0).choice(len(detected_pairs), 40, replace=False)]
    states, targets = picked[:, 0], picked[:, 1]
    visible = scene.visible_class[states, targets]
    area = scene_box_features(scene, "largest").features(states, targets)[:, 3]
    assert visible.any() and not visible.all()
    threshold = float(np.median(area))
    rule = {"gate": GateRule(), "oracle-judge": OracleRule(),
            "box-judge": _box_rule_at(scene, threshold)}[rule_name]
    expected = {"gate": np.ones(40), "oracle-judge": visible.astype(float),
                "box-judge": (area >= threshold).astype(float)}[rule_name]
    order = np.arange(40)[::-1]  # positions need not be in order
    p_d = rule.stop_probability([(scene, order[:25], states[:25], targets[:25]),
                                 (scene, order[25:], states[25:], targets[25:])], 40)
    np.testing.assert_array_equal(p_d[order], expected)


@pytest.mark.slow
@pytest.mark.parametrize("rule_name", ["gate", "oracle-judge", "box-judge", "judge-argmax"])
def test_dita_with_another_stop_rule_keeps_eq2_and_reports_its_p_d(scene, episodes, networks, rule_name):
    from ditaeval.agents.judge.agent import DitaAgent
    from ditaeval.agents.judge.stop_rules import GateRule, OracleRule
    from ditaeval.agents.mjolnir.encoding import ObservationEncoder

    policy, judge = networks
    encoder = ObservationEncoder(policy.all_glove.numpy(), "largest")
    if rule_name == "judge-argmax":
        agent = DitaAgent(6, policy, encoder, judge, judge_draw="argmax", name="dita+judge-argmax")
    else:
        rule = {"gate": GateRule(), "oracle-judge": OracleRule(), "box-judge": _box_rule_at(scene, 0.02)}
        agent = DitaAgent(6, policy, encoder, rule[rule_name], name=f"dita+{rule_name}")
    assert agent.name == ("dita+judge-argmax" if rule_name == "judge-argmax" else f"dita+{rule_name}")
    consulted = 0
    for states, result in run(agent, scene, episodes, 12):
        targets = agent.targets[np.arange(6)]
        detected = scene.detected[states, targets]
        consulted += int(detected.sum())
        assert np.isnan(result.p_d[~detected]).all() and np.isfinite(result.p_d[detected]).all()
        if rule_name == "gate":
            assert (result.p_d[detected] == 1).all()
        if rule_name == "oracle-judge":
            assert (result.p_d[detected] == scene.visible_class[states, targets][detected]).all()
        if rule_name == "box-judge":
            assert set(result.p_d[detected].tolist()) <= {0.0, 1.0}
        names = np.array([DECISIONS[d] for d in result.decision])
        fused = result.p_d + result.p_lambda >= 1.5
        assert ((names == "fused") == (detected & fused)).all()
        if rule_name != "judge-argmax":  # p_d in {0, 1}: stop iff p_d = 1
            stop = detected & ~fused & (result.p_d == 1)
        else:
            stop = detected & ~fused & (result.p_d >= 0.5)
        assert ((names == "judge_stop") == stop).all()
        assert (result.action[names == "judge_go"] != DONE).all()
    assert consulted > 0  # the rule was asked at some step


def test_oracle_stop_takes_done_exactly_when_visible(scene, episodes, networks):
    policy, _ = networks
    agent = build_agent("mjolnir-o+oracle-stop", 6, policy=policy)
    for states, result in run(agent, scene, episodes, 10):
        visible = scene.visible_class[states, agent.targets[np.arange(6)]]
        assert ((result.action == DONE) == visible).all()
        assert ((result.decision == DECISION_INDEX["oracle"]) == visible).all()
        assert (result.policy_action >= 0).all() and np.isnan(result.p_d).all()


@pytest.mark.slow
def test_build_agent_from_checkpoint_files(scene, episodes, networks, tmp_path):
    policy, judge = networks
    prior = RelationPrior(np.eye(101, dtype=np.float32), {})
    save_policy(tmp_path / "policy.safetensors", policy, "mean", prior)
    save_judge(tmp_path / "judge.safetensors", judge, policy.all_glove.numpy(), "largest")
    agent = build_agent("dita", 6, policy=tmp_path / "policy.safetensors",
                        judge=tmp_path / "judge.safetensors")
    assert agent.encoder.box_rule == "mean" and agent.judge_encoder.box_rule == "largest"
    direct = build_agent("dita", 6, policy=load_policy(tmp_path / "policy.safetensors"), judge=judge,
                         box_rule=None)
    for (_, a), (_, b) in zip(run(agent, scene, episodes, 4), run(direct, scene, episodes, 4),
                              strict=True):
        assert a.action.tolist() == b.action.tolist()
    with pytest.raises(DitaevalError, match="judge checkpoint"):
        build_agent("dita", 2, policy=policy)
    with pytest.raises(DitaevalError, match="unknown agent"):
        build_agent("dqn", 2)
    with pytest.raises(DitaevalError, match="agent savn needs its checkpoint"):
        build_agent("savn", 2)


def test_judge_for_another_frame_width_is_refused_at_reset(scene, episodes, networks):
    policy, _ = networks
    wide = Judge(JudgeConfig(embed_dim=policy.config.embed_dim, frame_dim=FRAME_DIM + 1))
    agent = build_agent("dita", 2, policy=policy, judge=wide)
    with pytest.raises(DitaevalError, match="frame features"):
        agent.reset(np.array([0]), episodes[:1], [scene])
