"""Core logic of the trainer: rewards, judge supervision, presets, the frozen-GCN forward."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ditaeval.agents.judge.training import (
    GO_ON,
    STOP,
    JudgeBuffer,
    classification_metrics,
    effective_done,
    judge_labels,
)
from ditaeval.agents.mjolnir.networks import MjolnirConfig, MjolnirO
from ditaeval.errors import DitaevalError
from ditaeval.train.config import PAPER, PAPER_JOINT_FRACTION, PRESETS, preset
from ditaeval.train.logs import smooth
from ditaeval.train.rewards import RewardConfig, parent_vector, step_rewards
from ditaeval.train.training_episodes import limit_per_room
from ditaeval.world.classes import CLASS_INDEX, NUM_CLASSES
from ditaeval.world.scene import DONE, MOVE_AHEAD, ROTATE_LEFT

TOILET, TOILET_PAPER, SINK = CLASS_INDEX["Toilet"], CLASS_INDEX["ToiletPaper"], CLASS_INDEX["Sink"]


def _visible(*classes: int) -> np.ndarray:
    row = np.zeros((1, NUM_CLASSES), dtype=bool)
    row[0, list(classes)] = True
    return row


def _step(action, visible, seen, parents, success=False, config=RewardConfig(), states=(0, 1),
          areas=None):
    area, next_area = areas if areas is not None else (None, None)
    return float(step_rewards(np.array([action]), np.array([states[0]]), np.array([states[1]]),
                              np.array([success]), visible, parents, seen, config,
                              area, next_area)[0])


def test_parent_vector_matches_exact_class_names_only():
    vector = parent_vector({"Toilet": 0.4, "Sink": 0.25, "NotAClass": 0.9})
    assert vector[TOILET] == pytest.approx(0.4)
    assert vector[SINK] == pytest.approx(0.25)
    assert vector[TOILET_PAPER] == 0.0
    assert np.count_nonzero(vector) == 2


def test_parent_shaping_rewards_the_first_sight_only():
    parents = parent_vector({"Toilet": 0.4, "Sink": 0.25})[None]
    seen = np.zeros((1, NUM_CLASSES), dtype=bool)
    assert _step(MOVE_AHEAD, _visible(TOILET), seen, parents) == pytest.approx(0.4)
    assert seen[0, TOILET]
    # Seen already: back to the step penalty, even though still visible.
    assert _step(ROTATE_LEFT, _visible(TOILET), seen, parents) == pytest.approx(-0.01)
    # Two parents newly visible at once: the larger probability counts.
    seen[:] = False
    assert _step(MOVE_AHEAD, _visible(TOILET, SINK), seen, parents) == pytest.approx(0.4)
    assert _step(MOVE_AHEAD, _visible(TOILET, SINK), seen, parents) == pytest.approx(-0.01)


def test_parent_shaping_is_not_fooled_by_substrings():
    """The original matched parents by substring: "Toilet" in "ToiletPaper"."""
    parents = parent_vector({"Toilet": 0.4})[None]
    seen = np.zeros((1, NUM_CLASSES), dtype=bool)
    assert _step(MOVE_AHEAD, _visible(TOILET_PAPER), seen, parents) == pytest.approx(-0.01)
    assert not seen.any()
    assert _step(MOVE_AHEAD, _visible(TOILET_PAPER, TOILET), seen, parents) == pytest.approx(0.4)


def test_success_and_failed_done_rewards():
    parents = np.zeros((1, NUM_CLASSES), dtype=np.float32)
    seen = np.zeros((1, NUM_CLASSES), dtype=bool)
    assert _step(DONE, _visible(), seen, parents, success=True, states=(3, 3)) == \
        pytest.approx(4.99)
    assert _step(DONE, _visible(), seen, parents, success=False, states=(3, 3)) == \
        pytest.approx(-0.01)
    off = RewardConfig(parent_shaping=False)
    assert _step(MOVE_AHEAD, _visible(TOILET), seen, parent_vector({"Toilet": 0.4})[None],
                 config=off) == pytest.approx(-0.01)


def test_dita_shaping_penalises_standing_still_and_pays_box_growth():
    config = RewardConfig(dita_shaping=True)
    parents = np.zeros((1, NUM_CLASSES), dtype=np.float32)
    seen = np.zeros((1, NUM_CLASSES), dtype=bool)
    frame = 300 * 300
    still = _step(MOVE_AHEAD, _visible(), seen, parents, config=config, states=(4, 4),
                  areas=(np.array([0.0]), np.array([0.0])))
    assert still == pytest.approx(-0.04)
    grew = _step(MOVE_AHEAD, _visible(), seen, parents, config=config, states=(4, 5),
                 areas=(np.array([100 / frame]), np.array([1100 / frame])))
    assert grew == pytest.approx(-0.01 + 1e-4 * 1000, abs=1e-6)
    success = _step(DONE, _visible(), seen, parents, success=True, config=config, states=(5, 5),
                    areas=(np.array([0.1]), np.array([0.1])))
    assert success == pytest.approx(4.96)
    assert judge_labels(np.array([success]))[0] == STOP


def test_judge_labels_and_effective_states():
    labels = judge_labels(np.array([4.99, 4.0, 3.999, -0.01, 0.5]))
    assert labels.tolist() == [STOP, STOP, GO_ON, GO_ON, GO_ON]
    actions = np.array([DONE, DONE, MOVE_AHEAD, DONE])
    detected = np.array([True, False, True, True])
    assert effective_done(actions, detected).tolist() == [True, False, False, True]


def test_judge_buffer_releases_full_batches_in_order_and_keeps_the_rest():
    buffer = JudgeBuffer(capacity=4, input_dim=2)
    assert buffer.add(np.zeros((3, 2)), np.array([0, 1, 1])) == []
    assert len(buffer) == 3
    batches = buffer.add(np.arange(12, dtype=np.float32).reshape(6, 2), np.array([1, 0, 0, 1, 1, 0]))
    assert len(batches) == 2
    assert [b[1].tolist() for b in batches] == [[0, 1, 1, 1], [0, 0, 1, 1]]
    assert batches[1][0][0].tolist() == [2.0, 3.0]
    assert len(buffer) == 1 and buffer.labels.tolist() == [0]
    restored = JudgeBuffer(capacity=4, input_dim=2)
    restored.load_state(buffer.state())
    assert restored.labels.tolist() == [0] and restored.inputs.tolist() == [[10.0, 11.0]]


def test_classification_metrics_per_class():
    predicted = np.array([STOP, STOP, GO_ON, GO_ON, GO_ON])
    labels = np.array([STOP, GO_ON, GO_ON, GO_ON, STOP])
    metrics = classification_metrics(predicted, labels)
    assert metrics["accuracy"] == pytest.approx(3 / 5)
    assert metrics["precision_stop"] == pytest.approx(1 / 2)
    assert metrics["recall_stop"] == pytest.approx(1 / 2)
    assert metrics["precision_go"] == pytest.approx(2 / 3)
    assert metrics["recall_go"] == pytest.approx(2 / 3)
    none = classification_metrics(np.array([GO_ON]), np.array([GO_ON]))
    assert none["precision_stop"] is None and none["recall_stop"] is None


def test_paper_preset_is_the_original_setting():
    assert (PAPER.num_envs, PAPER.rollout_steps, PAPER.gamma, PAPER.gae_lambda) == (8, 50, 0.99, 1.0)
    assert (PAPER.entropy_coef, PAPER.value_coef, PAPER.max_grad_norm) == (0.01, 0.5, 100.0)
    assert (PAPER.learning_rate, PAPER.amsgrad, PAPER.max_episode_steps) == (1e-4, True, 30)
    assert PAPER.total_episodes == 3_000_000 and PAPER.train_gcn
    assert PAPER.judge_joint_fraction * PAPER.total_episodes == pytest.approx(1_600_000)
    # Trained from scratch, the judge learns for the paper's share; a continuation throughout.
    assert all(c.judge_joint_fraction == PAPER_JOINT_FRACTION for name, c in PRESETS.items()
               if name != "reduced-anneal")
    anneal = preset("reduced-anneal")
    assert anneal.judge_joint_fraction == 1.0 and anneal.lr_schedule == "linear"
    assert anneal.with_overrides(preset="reduced", total_episodes=120_000, lr_schedule="constant",
                                 judge_joint_fraction=PAPER_JOINT_FRACTION) == preset("reduced")
    with pytest.raises(DitaevalError):
        preset("huge")
    with pytest.raises(DitaevalError):
        PAPER.with_overrides(learning_rat=1.0)


def test_smoothing_is_the_debiased_moving_average():
    values = [1.0, 0.0, 0.0]
    smoothed = smooth(values, 0.8)
    assert smoothed[0] == pytest.approx(1.0)
    assert smoothed[1] == pytest.approx(0.8 * 0.2 / (1 - 0.8 ** 2))


def test_limit_per_room_keeps_the_first_scenes_of_each_room():
    names = ["FloorPlan1", "FloorPlan2", "FloorPlan201", "FloorPlan202", "FloorPlan301"]
    assert limit_per_room(names, 1) == ["FloorPlan1", "FloorPlan201", "FloorPlan301"]
    assert limit_per_room(names, None) == names


@pytest.mark.slow
def test_frozen_gcn_forward_equals_the_network_forward(reference_data, cache_dir):
    from ditaeval.agents.mjolnir.embeddings import builtin_embeddings
    from ditaeval.agents.mjolnir.encoding import ObservationEncoder
    from ditaeval.train.forward import PolicyForward
    from ditaeval.world.source import World

    scene = World.open(reference_data, cache_dir).load("FloorPlan227")
    embeddings = builtin_embeddings()
    torch.manual_seed(0)
    adjacency = (np.random.default_rng(0).random((NUM_CLASSES, NUM_CLASSES)) < 0.1)
    policy = MjolnirO(MjolnirConfig(embed_dim=embeddings.shape[1]), embeddings,
                      adjacency.astype(np.float32))
    forward = PolicyForward(policy, train_gcn=False, device=torch.device("cpu"))
    assert not policy.W1.weight.requires_grad and policy.lstm.weight_ih.requires_grad
    states = np.array([0, 17, 400, 401, 2000, 4000])
    targets = np.full(len(states), CLASS_INDEX["Television"])
    encoder = ObservationEncoder(embeddings, "largest")
    detection = torch.from_numpy(encoder.detection(scene, states))
    context = torch.from_numpy(encoder.context(scene, states, targets))
    prev = torch.softmax(torch.randn(len(states), 6), dim=1)
    hidden = (torch.randn(len(states), 512), torch.randn(len(states), 512))
    logits, value, (h, c) = forward.step([(scene, np.arange(len(states)))], states, targets, detection, context,
                                    prev, hidden)
    expected_logits, expected_value, (eh, ec) = policy(detection, context, prev, hidden)
    torch.testing.assert_close(logits, expected_logits, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(value, expected_value, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(h, eh, rtol=1e-5, atol=1e-5)
    assert logits.requires_grad


def test_generalized_advantages_hand_values():
    from ditaeval.train.losses import generalized_advantages

    rewards = torch.tensor([[1.0], [0.0], [2.0]])
    values = torch.tensor([[0.5], [0.2], [0.1]])
    nonterminal = torch.tensor([[1.0], [0.0], [1.0]])  # the episode ends after step 1
    gamma, lam, bootstrap = 0.9, 0.5, torch.tensor([3.0])
    advantages = generalized_advantages(rewards, nonterminal, values, bootstrap, gamma, lam)
    delta2 = 2.0 + gamma * 3.0 - 0.1
    delta1 = 0.0 - 0.2  # terminal: no bootstrap past step 1
    delta0 = 1.0 + gamma * 0.2 - 0.5
    expected = [delta0 + gamma * lam * delta1, delta1, delta2]
    torch.testing.assert_close(advantages[:, 0], torch.tensor(expected))


@pytest.mark.slow
@pytest.mark.parametrize("train_gcn", [False, True])
def test_replay_reproduces_the_collected_rollout(reference_data, cache_dir, tmp_path, train_gcn):
    """Replaying a rollout with the collecting weights gives its log-probabilities and
    values again (memory carried and reset where episodes ended, previous action
    distributions as recorded), so PPO's first ratio is 1 and A2C's gradient is the one
    of the collected steps."""
    from ditaeval.train.config import SMOKE
    from ditaeval.train.rollout import collect_rollout
    from ditaeval.train.state import Counters, TrainOptions, build_learner, build_setup
    from ditaeval.train.trainer import replay

    config = SMOKE.with_overrides(train_gcn=train_gcn, rollout_steps=12)
    options = TrainOptions(agent="mjolnir-o", config=config, out=tmp_path, data_dir=reference_data,
                           cache_dir=cache_dir, train_scenes=["FloorPlan227"], val_scenes=["FloorPlan227"])
    torch.manual_seed(0)
    setup = build_setup(options)
    learner = build_learner(options, setup)
    learner.episodes.start(learner.episodes.rows, learner.rng)
    rollout = collect_rollout(setup, learner, Counters(), config, judge_active=False)
    assert np.stack(rollout.dones).any()  # some episode ended inside the rollout
    columns = np.array([5, 0, 2])
    log_probs_all, values = replay(learner, rollout, columns)
    actions = torch.from_numpy(np.stack(rollout.actions)[:, columns])
    replayed = log_probs_all.gather(2, actions[..., None]).squeeze(2)
    torch.testing.assert_close(replayed, torch.stack(rollout.log_probs)[:, columns], atol=1e-4, rtol=0)
    torch.testing.assert_close(values, torch.stack(rollout.values)[:, columns], atol=1e-4, rtol=0)
    assert values.requires_grad


@pytest.mark.slow
def test_truncation_bootstrap_adds_the_discounted_value_where_the_step_limit_cut(
        reference_data, cache_dir, tmp_path):
    from ditaeval.train.config import SMOKE
    from ditaeval.train.rollout import collect_rollout
    from ditaeval.train.state import Counters, TrainOptions, build_learner, build_setup

    def rollout_of(bootstrap: bool):
        config = SMOKE.with_overrides(max_episode_steps=4, rollout_steps=9, bootstrap_truncated=bootstrap)
        options = TrainOptions(agent="mjolnir-o", config=config, out=tmp_path, data_dir=reference_data,
                               cache_dir=cache_dir, train_scenes=["FloorPlan227"],
                               val_scenes=["FloorPlan227"])
        torch.manual_seed(0)
        setup = build_setup(options)
        learner = build_learner(options, setup)
        learner.episodes.start(learner.episodes.rows, learner.rng)
        return collect_rollout(setup, learner, Counters(), config, judge_active=False), config

    plain, _ = rollout_of(False)
    booted, config = rollout_of(True)
    actions = np.stack(plain.actions)
    assert (actions == np.stack(booted.actions)).all()  # the same draws and weights
    cut = np.stack(plain.dones) & (actions != DONE)
    assert cut.any() and (~cut).any()
    difference = np.stack(booted.rewards) - np.stack(plain.rewards)
    assert (difference[~cut] == 0).all()
    assert (difference[cut] != 0).all()
    assert np.abs(difference[cut]).max() < config.gamma * 100  # a value, not garbage


def test_validation_curves_draw_a_continuation_where_it_started(tmp_path):
    from ditaeval.train import logs

    first, continued = tmp_path / "first", tmp_path / "continued"
    for out, points in ((first, [(4000, 0.2), (8000, 0.3)]), (continued, [(4000, 0.4)])):
        logs.start(out)
        for update, (episodes, sr) in enumerate(points, 1):
            logs.val_line(out, {"update": update, "episodes": episodes, "sr": sr})
    assert logs.validation_curves([first, continued]) == [([4000, 8000], [0.2, 0.3]), ([4000], [0.4])]
    assert logs.validation_curves([first, continued], offsets=[0, 8000]) == [
        ([4000, 8000], [0.2, 0.3]), ([12000], [0.4])]
    logs.plot_validation([first, continued], tmp_path / "val.png", offsets=[0, 8000])
    assert (tmp_path / "val.png").stat().st_size > 0
