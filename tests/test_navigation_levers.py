"""The navigation levers of the trainer (issue 30): each off by default, with the default
training as it was before them, and each, when on, doing what it says.

feedback (``action_feedback``), horizon (``long_horizon_share``), symmetry
(``mirror_share``, ``entropy_coef_final``) and cost (``blocked_move_penalty``).
"""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

from ditaeval.agents import registry
from ditaeval.agents.checkpoints import tensors_sha256
from ditaeval.agents.mjolnir.agent import PolicyAgent
from ditaeval.agents.mjolnir.checkpoint import load_policy, save_policy
from ditaeval.agents.mjolnir.embeddings import builtin_embeddings
from ditaeval.agents.mjolnir.encoding import BOX_RULES, ObservationEncoder
from ditaeval.agents.mjolnir.networks import MjolnirConfig, MjolnirO, previous_action_input
from ditaeval.agents.mjolnir.relations import RelationPrior
from ditaeval.agents.registry import make_agent
from ditaeval.errors import DitaevalError
from ditaeval.evaluate.rollout import evaluate_episodes, evaluate_episodes_reference, record_line
from ditaeval.io import read_jsonl
from ditaeval.train.config import PRESETS, SMOKE
from ditaeval.train.losses import entropy_coefficient
from ditaeval.train.mirror import MIRRORED_ACTION, mirror_context, scene_actions
from ditaeval.train.resume import load_resume
from ditaeval.train.rewards import RewardConfig, step_rewards
from ditaeval.train.rollout import collect_rollout
from ditaeval.train.state import Counters, TrainOptions, build_learner, build_setup, same_config
from ditaeval.train.trainer import train
from ditaeval.train.training_episodes import EpisodeRules, TrainingEpisodes
from ditaeval.world.classes import CLASS_INDEX, NUM_CLASSES, max_steps_for
from ditaeval.world.episodes import sample_episodes, valid_starts
from ditaeval.world.scene import DONE, LOOK_UP, MOVE_AHEAD, ROTATE_LEFT, ROTATE_RIGHT
from ditaeval.world.source import World
from ditaeval.world.vector_env import VectorEnv

SCENE = "FloorPlan227"
# Each lever on, at a value a screening study would use.
LEVERS = {"action_feedback": True, "long_horizon_share": 0.5, "mirror_share": 0.5,
          "entropy_coef_final": 0.0, "blocked_move_penalty": -0.05}
OFF = {"action_feedback": False, "long_horizon_share": 0.0, "mirror_share": 0.0,
       "entropy_coef_final": None, "blocked_move_penalty": 0.0}


def _options(reference_data, cache_dir, out, config=SMOKE, resume=False, agent="mjolnir-o"):
    return TrainOptions(agent=agent, config=config, out=out, seed=3, resume=resume, command="test",
                        data_dir=reference_data, cache_dir=cache_dir, train_scenes=[SCENE], val_scenes=[SCENE])


@pytest.fixture(scope="module")
def world(reference_data, cache_dir):
    return World.open(reference_data, cache_dir)


@pytest.fixture(scope="module")
def scene(world):
    return world.load(SCENE)


def _blocked_state(scene) -> int:
    """A state of the scene whose MoveAhead is blocked (the state stays)."""
    return int(np.flatnonzero(scene.next_state[:, MOVE_AHEAD] == np.arange(scene.num_states))[0])


def _open_state(scene) -> int:
    """A state whose MoveAhead moves."""
    return int(np.flatnonzero(scene.next_state[:, MOVE_AHEAD] != np.arange(scene.num_states))[0])


# -- the settings ------------------------------------------------------------------------------
def test_every_preset_trains_with_the_levers_off():
    for config in PRESETS.values():
        assert {name: getattr(config, name) for name in OFF} == OFF
    assert PRESETS["reduced-40k"] == dataclasses.replace(PRESETS["reduced"], preset="reduced-40k",
                                                         total_episodes=40_000)


def test_the_levers_are_recorded_with_the_config():
    recorded = SMOKE.with_overrides(**LEVERS).to_json()
    assert {name: recorded[name] for name in LEVERS} == LEVERS


@pytest.mark.parametrize(("name", "value"), [
    ("long_horizon_share", 1.5), ("long_horizon_share", -0.1), ("mirror_share", float("nan")),
    ("mirror_share", 2.0), ("entropy_coef_final", -0.01), ("entropy_coef_final", float("inf")),
    ("blocked_move_penalty", 0.1), ("blocked_move_penalty", float("-inf")), ("action_feedback", 1)])
def test_a_bad_lever_value_is_a_one_line_error(name, value):
    with pytest.raises(DitaevalError, match=name) as caught:
        SMOKE.with_overrides(**{name: value})
    assert "\n" not in str(caught.value)


def test_a_run_recorded_before_the_levers_resumes_while_they_stay_off():
    before = {key: value for key, value in SMOKE.to_json().items() if key not in OFF}
    assert same_config(json.dumps(before), SMOKE)
    assert not same_config(json.dumps(before), SMOKE.with_overrides(mirror_share=0.5))
    assert not same_config(json.dumps(SMOKE.to_json()), SMOKE.with_overrides(total_episodes=65))


# The per-update log of ``_options``' smoke training (A2C, seed 3, FloorPlan227) as the code
# before the levers (c49084e) wrote it: (episodes, env steps, finished, policy loss, value
# loss, entropy, mean return). On that machine the new code's default training gave the
# same weights bit for bit (tensors sha256 83e2351c...); the tolerance keeps the test
# honest on CPUs whose float rounding differs in the last bits.
BEFORE_THE_LEVERS = [
    (15, 64, 15, 3.329322576522827, 1.1763802766799927, 1.7914824485778809, 0.30460200061400733),
    (29, 128, 14, 10.718507766723633, 13.664030075073242, 1.789678931236267, 1.3839358228391834),
    (38, 192, 9, 2.2411093711853027, 3.4474334716796875, 1.7861534357070923, 1.079066089871857),
    (47, 256, 9, -0.9190565943717957, 1.4540929794311523, 1.7818537950515747, 0.5665823359870248),
    (56, 320, 9, -4.352292537689209, 1.6697803735733032, 1.7678155899047852, 0.37778244643575615),
    (68, 384, 12, -6.121493339538574, 1.9609885215759277, 1.7439298629760742, 0.3989525038438539),
]


@pytest.mark.slow
def test_the_default_training_is_the_training_of_before_the_levers(reference_data, cache_dir, tmp_path):
    train(_options(reference_data, cache_dir, tmp_path / "default"))
    lines = read_jsonl(tmp_path / "default" / "logs" / "train.jsonl")
    got = [(r["episodes"], r["env_steps"], r["finished"]) for r in lines]
    assert got == [row[:3] for row in BEFORE_THE_LEVERS]
    for line, row in zip(lines, BEFORE_THE_LEVERS, strict=True):
        values = (line["policy_loss"], line["value_loss"], line["entropy"], line["mean_return"])
        assert values == pytest.approx(row[3:], rel=1e-5)


@pytest.mark.slow
def test_a_shorter_budget_keeps_the_checkpoint_a_longer_run_kept_at_that_budget(reference_data, cache_dir,
                                                                                tmp_path):
    """Why the screening's control can be a ``reduced`` run's checkpoint at its 40k validation
    (reports/navigation): without a judge or a schedule nothing reads total_episodes but the
    loop's end, so the run cut at N episodes is the longer run's first N, and the checkpoint
    it keeps (the best validation so far) is the one the longer run holds at that point."""
    every = SMOKE.with_overrides(val_interval_episodes=16)
    budget = 2 * every.val_interval_episodes  # validations at 16 and 32 in both runs, and 48 in the longer
    at_budget = {}

    def run(name: str, total_episodes: int) -> None:
        out = tmp_path / name

        def hold_at_budget(event: dict) -> None:  # the kept checkpoint and the current weights
            if "validation" in event and event["validation"]["episodes"] >= budget and name not in at_budget:
                at_budget[name] = (load_policy(out / "policy.safetensors").model.state_dict(),
                                   load_resume(out / "resume.pt")["policy"])

        train(_options(reference_data, cache_dir, out, every.with_overrides(total_episodes=total_episodes)),
              hold_at_budget)

    run("short", budget)
    run("long", budget + every.val_interval_episodes)
    for held, kept in zip(at_budget["long"], at_budget["short"], strict=True):
        assert held.keys() == kept.keys()
        assert all(torch.equal(held[name], kept[name]) for name in kept)
    assert len(read_jsonl(tmp_path / "long" / "logs" / "val.jsonl")) > len(read_jsonl(tmp_path / "short" / "logs"
                                                                                    / "val.jsonl"))


SHORT = SMOKE.with_overrides(total_episodes=24, val_interval_episodes=1000)  # one validation, at the end


def _trained_weights(options, lever: str):
    """The policy's tensors hash of a finished training, and what it records of ``lever``."""
    train(options)
    policy = load_policy(options.out / "policy.safetensors")
    return tensors_sha256(policy.model.state_dict()), policy.metadata["training"]["config"][lever]


@pytest.fixture(scope="module")
def short_default(reference_data, cache_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("short") / "default"
    return _trained_weights(_options(reference_data, cache_dir, out, SHORT), "mirror_share")[0]


@pytest.mark.slow
@pytest.mark.parametrize("lever", LEVERS)
def test_each_lever_changes_the_training(reference_data, cache_dir, tmp_path, short_default, lever):
    options = _options(reference_data, cache_dir, tmp_path / lever, SHORT.with_overrides(**{lever: LEVERS[lever]}))
    weights, recorded = _trained_weights(options, lever)
    assert recorded == LEVERS[lever] and weights != short_default


@pytest.mark.slow
def test_a_training_with_every_lever_on_resumes_exactly(reference_data, cache_dir, tmp_path):
    config = SMOKE.with_overrides(**LEVERS)
    straight = tmp_path / "straight"
    train(_options(reference_data, cache_dir, straight, config))

    def stop_after_first_validation(event):
        if "validation" in event:
            raise KeyboardInterrupt

    interrupted = tmp_path / "interrupted"
    with pytest.raises(KeyboardInterrupt):
        train(_options(reference_data, cache_dir, interrupted, config), stop_after_first_validation)
    train(_options(reference_data, cache_dir, interrupted, config, resume=True))
    for name in ("policy.safetensors", "logs/train.jsonl", "logs/val.jsonl"):
        assert (interrupted / name).read_bytes() == (straight / name).read_bytes()


@pytest.mark.parametrize("lever", ["mirror_share", "action_feedback"])
def test_the_baselines_refuse_the_mjolnir_only_levers_in_one_line(reference_data, cache_dir, tmp_path, lever):
    config = SMOKE.with_overrides(parent_shaping=False, **{lever: LEVERS[lever]})
    with pytest.raises(DitaevalError, match=f"^{lever} applies to mjolnir-o and dita only; tdvn trains without it$"):
        build_setup(_options(reference_data, cache_dir, tmp_path, config, agent="tdvn"))


# -- cost: the blocked-move penalty ------------------------------------------------------------
def _reward(action, states, config):
    visible = np.zeros((1, NUM_CLASSES), dtype=bool)
    return float(step_rewards(np.array([action]), np.array([states[0]]), np.array([states[1]]),
                              np.array([False]), visible, np.zeros((1, NUM_CLASSES), np.float32),
                              np.zeros((1, NUM_CLASSES), bool), config)[0])


def test_a_blocked_move_ahead_costs_the_penalty_on_top_of_the_step():
    penalised = RewardConfig(blocked_move_penalty=-0.05)
    assert _reward(MOVE_AHEAD, (4, 4), penalised) == pytest.approx(-0.01 - 0.05)
    assert _reward(MOVE_AHEAD, (4, 5), penalised) == pytest.approx(-0.01)  # it moved
    assert _reward(LOOK_UP, (4, 4), penalised) == pytest.approx(-0.01)  # a look past its limit is no move
    assert _reward(MOVE_AHEAD, (4, 4), RewardConfig()) == pytest.approx(-0.01)  # the default


# -- symmetry: the entropy schedule ------------------------------------------------------------
def test_the_entropy_coefficient_falls_linearly_to_its_final_value():
    config = SMOKE.with_overrides(total_episodes=1000, entropy_coef=0.05, entropy_coef_final=0.01)
    assert entropy_coefficient(config, 0) == pytest.approx(0.05)
    assert entropy_coefficient(config, 250) == pytest.approx(0.04)
    assert entropy_coefficient(config, 1000) == pytest.approx(0.01)
    assert entropy_coefficient(config, 1200) == pytest.approx(0.01)  # held past the budget
    assert entropy_coefficient(SMOKE, 40) == SMOKE.entropy_coef  # no schedule: the constant


# -- symmetry: mirrored episodes ---------------------------------------------------------------
def test_a_mirror_swaps_the_rotations_only_in_mirrored_rows():
    actions = np.arange(6)
    assert scene_actions(actions, np.zeros(6, bool)).tolist() == [0, 1, 2, 3, 4, 5]
    assert scene_actions(actions, np.ones(6, bool)).tolist() == [0, 2, 1, 3, 4, 5]
    assert (MIRRORED_ACTION[MIRRORED_ACTION] == actions).all()  # mirroring twice is the identity
    assert MIRRORED_ACTION[ROTATE_LEFT] == ROTATE_RIGHT


def test_the_mirrored_context_of_a_known_box():
    context = np.zeros((2, 3, 5), dtype=np.float32)
    context[:, 0, :4] = [1.0, 60 / 300, 0.5, 0.04]  # a box with x from 30 to 90: its centre at 60
    context[:, :, 4] = 0.3  # the cosines to the target
    mirrored = mirror_context(context, np.array([False, True]))
    assert mirrored[1, 0, :4] == pytest.approx([1.0, 240 / 300, 0.5, 0.04])  # now from 210 to 270
    assert (mirrored[1, 1:, :4] == 0).all()  # undetected classes stay zero
    assert (mirrored[:, :, 4] == 0.3).all() and (mirrored[0] == context[0]).all()
    assert mirror_context(context, np.array([False, False])) is context  # nothing copied


@pytest.mark.parametrize("box_rule", BOX_RULES)
def test_a_mirrored_observation_is_the_observation_of_the_mirrored_scene(scene, box_rule):
    """Mirroring the context equals encoding the scene with every box flipped left to right."""
    x1, y1, x2, y2 = scene.box_xyxy.astype(np.int32).T
    flipped = np.stack([300 - x2, y1, 300 - x1, y2], axis=1).astype(np.int16)
    mirror_scene = dataclasses.replace(scene, box_xyxy=flipped, _cache={})
    encoder = ObservationEncoder(builtin_embeddings(), box_rule)
    states = np.arange(0, scene.num_states, 7)
    targets = np.full(len(states), CLASS_INDEX["Television"])
    seen = mirror_context(encoder.context(scene, states, targets), np.ones(len(states), bool))
    np.testing.assert_allclose(seen, encoder.context(mirror_scene, states, targets), atol=1e-6)


def test_episode_draws_are_those_of_before_without_the_levers(scene):
    parents = {(scene.room, CLASS_INDEX["Television"]): np.zeros(NUM_CLASSES, np.float32)}
    plain = TrainingEpisodes([scene], parents, 1, EpisodeRules(30))
    rng, reference = np.random.default_rng(7), np.random.default_rng(7)
    scene_index, target, start, long, mirrored = plain.draw_episode(rng)
    # The draws of before: the scene, the target among the scene's, the start among its valid ones.
    starts = valid_starts(scene, target)
    expected = (int(reference.integers(1)), int(plain.targets_of[0][int(reference.integers(len(plain.targets_of[0])))]),
                int(starts[int(reference.integers(len(starts)))]))
    assert (scene_index, target, start) == expected and not long and not mirrored
    assert rng.bit_generator.state == reference.bit_generator.state  # nothing more drawn


def test_the_levers_draw_long_and_mirrored_episodes(scene, reference_data, cache_dir, tmp_path):
    options = _options(reference_data, cache_dir, tmp_path,
                       SMOKE.with_overrides(long_horizon_share=1.0, mirror_share=0.5, num_envs=64))
    learner = build_learner(options, build_setup(options))
    learner.episodes.start(learner.episodes.rows, learner.rng)
    assert (learner.episodes.env.max_steps == max_steps_for(scene.room)).all()  # the test horizon: 200
    assert 0 < learner.episodes.mirrored.sum() < 64


@pytest.mark.slow
def test_a_mirrored_rollout_sees_the_mirror_and_acts_in_it(reference_data, cache_dir, tmp_path):
    from ditaeval.train.forward import encode

    config = SMOKE.with_overrides(mirror_share=1.0, rollout_steps=10, max_episode_steps=100)
    options = _options(reference_data, cache_dir, tmp_path, config)
    torch.manual_seed(0)
    setup = build_setup(options)
    learner = build_learner(options, setup)
    learner.episodes.start(learner.episodes.rows, learner.rng)
    rollout = collect_rollout(setup, learner, Counters(), config, judge_active=False)
    table = setup.train_scenes[0].next_state
    turned = False
    for t in range(len(rollout.actions) - 1):
        groups = learner.episodes.env.groups(learner.episodes.rows)
        _, plain, _ = encode(setup.encoder, groups, rollout.states[t], rollout.targets[t])
        seen = rollout.context[t].numpy()
        assert (seen == mirror_context(plain, np.ones(len(plain), bool))).all()
        going_on = ~rollout.dones[t]
        executed = MIRRORED_ACTION[rollout.actions[t]]
        assert (rollout.states[t + 1][going_on] == table[rollout.states[t], executed][going_on]).all()
        turned |= bool(np.isin(rollout.actions[t][going_on], [ROTATE_LEFT, ROTATE_RIGHT]).any())
    assert turned  # some turn was taken, and taken the other way


# -- feedback: the last action's failure as an input ------------------------------------------
def test_the_environment_says_which_actions_failed(scene):
    blocked, free = _blocked_state(scene), _open_state(scene)
    up = int(np.flatnonzero(scene.state_horizon == 0)[0])  # LookUp at horizon 0 leads nowhere
    env = VectorEnv([scene], 4)
    env.reset(np.arange(4), 0, np.array([blocked, free, up, free]), CLASS_INDEX["Television"], 100)
    transition = env.step(np.arange(4), np.array([MOVE_AHEAD, MOVE_AHEAD, LOOK_UP, DONE]))
    assert transition.failed.tolist() == [True, False, True, False]  # Done is no failure: it ends


def test_the_previous_action_input_carries_the_failure_bit():
    probs = torch.tensor([[0.5, 0.1, 0.1, 0.1, 0.1, 0.1], [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    assert previous_action_input(probs, None) is probs
    joined = previous_action_input(probs, np.array([True, False]))
    assert joined.shape == (2, 7) and joined[:, 6].tolist() == [1.0, 0.0]
    assert torch.equal(joined[:, :6], probs)


@pytest.mark.slow
def test_a_feedback_rollout_reads_the_bit_after_a_failed_action(reference_data, cache_dir, tmp_path):
    config = SMOKE.with_overrides(action_feedback=True, rollout_steps=10, max_episode_steps=100)
    options = _options(reference_data, cache_dir, tmp_path, config)
    torch.manual_seed(0)
    setup = build_setup(options)
    learner = build_learner(options, setup)
    assert learner.policy.embed_action.weight.shape == (10, 7)
    learner.episodes.start(learner.episodes.rows, learner.rng)
    rollout = collect_rollout(setup, learner, Counters(), config, judge_active=False)
    failures = 0
    for t in range(1, len(rollout.actions)):
        bit = rollout.prev_probs[t][:, 6].numpy()
        failed = (rollout.states[t] == rollout.states[t - 1]) & ~rollout.dones[t - 1]
        assert (bit == failed).all()
        failures += int(failed.sum())
    assert failures  # some action failed in these 10 steps


@pytest.fixture(scope="module")
def feedback_policy(tmp_path_factory):
    """An untrained MJOLNIR-o reading the failure bit, which weighs heavily on its actions."""
    torch.manual_seed(0)
    embeddings = builtin_embeddings()
    adjacency = np.eye(len(embeddings), dtype=np.float32)
    model = MjolnirO(MjolnirConfig(embed_dim=embeddings.shape[1], action_feedback=True), embeddings, adjacency)
    with torch.no_grad():
        model.embed_action.weight[:, 6] = 5.0
    path = tmp_path_factory.mktemp("feedback") / "policy.safetensors"
    save_policy(path, model, "mean", RelationPrior(adjacency=adjacency, c2p={}, source={"kind": "test"}), {})
    return path


def test_a_feedback_checkpoint_says_so_and_an_older_one_does_not(feedback_policy):
    loaded = load_policy(feedback_policy)
    assert loaded.model.config.action_feedback and loaded.metadata["config"]["action_feedback"] is True
    assert loaded.model.embed_action.weight.shape == (10, 7)
    written_before = {key: value for key, value in loaded.metadata["config"].items() if key != "action_feedback"}
    assert MjolnirConfig.from_dict(written_before) == MjolnirConfig(embed_dim=loaded.model.config.embed_dim)


def test_the_evaluated_agent_feeds_the_bit_after_a_blocked_move(world, scene, feedback_policy, monkeypatch):
    agent = make_agent("mjolnir-o", 2, {"policy": feedback_policy}, 1.5)
    seen = []
    head = agent.policy.eval_head

    def recording(detection_part, context, prev, hidden):
        seen.append(prev[:, 6].tolist())
        return head(detection_part, context, prev, hidden)

    monkeypatch.setattr(agent.policy, "eval_head", recording)
    blocked, free = _blocked_state(scene), _open_state(scene)
    spec = sample_episodes(world, [SCENE], 1, seed=0)[0]  # the agent reads its target only
    agent.reset(np.arange(2), [spec, spec], [scene, scene])
    uniforms = np.full((2, 3), 0.5)
    agent.act(np.arange(2), np.array([blocked, free]), uniforms)  # first steps: no last action
    agent.act(np.arange(2), np.array([blocked, scene.next_state[free, MOVE_AHEAD]]), uniforms)
    agent.reset(np.array([0]), [spec], [scene])  # a new episode forgets the last state
    agent.act(np.array([0]), np.array([blocked]), uniforms[:1])
    assert seen == [[0.0, 0.0], [1.0, 0.0], [0.0]]


@pytest.mark.slow
def test_a_feedback_policy_evaluates_the_same_in_any_batch_and_literally(world, feedback_policy):
    specs = sample_episodes(world, [SCENE], per_scene=6, seed=5)
    policy = {"policy": feedback_policy}
    one = evaluate_episodes(world, specs, make_agent("mjolnir-o", 1, policy, 1.5), batch_size=1)
    many = evaluate_episodes(world, specs, make_agent("mjolnir-o", 64, policy, 1.5), batch_size=64)
    assert [record_line(r) for r in one] == [record_line(r) for r in many]
    literal_agent = make_agent("mjolnir-o", 1, policy, 1.5)
    literal_agent.use_literal_networks()
    literal = evaluate_episodes_reference(world, specs[:3], literal_agent)
    assert [[s["action"] for s in r["steps"]] for r in literal] == [[s["action"] for s in r["steps"]]
                                                                    for r in many[:3]]
    # The bit matters: without it (its weight zeroed) the same draws give other episodes.
    blind = load_policy(feedback_policy)
    with torch.no_grad():
        blind.model.embed_action.weight[:, 6] = 0.0
    others = evaluate_episodes(world, specs, PolicyAgent(64, blind.model, ObservationEncoder(
        blind.embeddings, "mean")), batch_size=64)
    assert [record_line(r) for r in others] != [record_line(r) for r in many]


@pytest.mark.slow
def test_a_checkpoint_trained_with_feedback_evaluates_through_run(reference_data, cache_dir, tmp_path):
    from typer.testing import CliRunner

    from ditaeval.cli import app

    out = tmp_path / "trained"
    train(_options(reference_data, cache_dir, out, SMOKE.with_overrides(action_feedback=True, total_episodes=16,
                                                                         val_interval_episodes=1000)))
    assert json.loads((out / "training.json").read_text())["training"]["config"]["action_feedback"] is True
    run_out = tmp_path / "run"
    result = CliRunner().invoke(app, ["run", "--agent", "mjolnir-o+oracle-stop", "--policy",
                                      str(out / "policy.safetensors"), "--data-dir", str(reference_data),
                                      "--cache-dir", str(cache_dir), "--scenes", SCENE, "--per-scene", "2",
                                      "--out", str(run_out)])
    assert result.exit_code == 0, result.output
    assert len(read_jsonl(run_out / "episodes.jsonl")) == 2
    shutil.rmtree(run_out)


@pytest.mark.slow
def test_two_processes_train_the_levers_as_one(tiny_data, cache_dir, tmp_path):
    """The levers' per-episode draws, mirror flags and failure bits are dealt to the processes
    as one process has them: DITA on 2 processes trains the single process's weights."""
    from safetensors.torch import load_file

    from ditaeval.train.distributed import run_processes

    config = SMOKE.with_overrides(algorithm="ppo", ppo_epochs=1, total_episodes=12, judge_joint_fraction=1.0,
                                  judge_buffer=2, **LEVERS)
    one, two = tmp_path / "one", tmp_path / "two"
    options = {out: TrainOptions(agent="dita", config=config, out=out, seed=1, command="test", data_dir=tiny_data,
                                 cache_dir=cache_dir, train_scenes=["FloorPlan227"], val_scenes=["FloorPlan231"])
               for out in (one, two)}
    train(options[one])
    run_processes(2, train, options[two], "cpu")
    for line_one, line_two in zip(read_jsonl(one / "logs" / "train.jsonl"), read_jsonl(two / "logs" / "train.jsonl"),
                                  strict=True):
        for name, value in line_one.items():
            assert line_two[name] == pytest.approx(value, rel=1e-5, abs=1e-6), name
    for name in ("policy.safetensors", "judge.safetensors"):
        weights_one, weights_two = load_file(one / name), load_file(two / name)
        assert all((tensor - weights_two[key]).abs().max() <= 1e-5 for key, tensor in weights_one.items())


@pytest.mark.parametrize("lever_agent", list(registry.LEVER_AGENTS))
def test_a_lever_agent_runs_as_its_paper_agent_under_its_own_name(tmp_path, tiny_data, tiny_checkpoints,
                                                                  lever_agent):
    """`--agent dita+horizon` is `--agent dita` with another checkpoint: the same records byte for
    byte but for the agent's name, which the records, the tables and the viewer show."""
    from typer.testing import CliRunner

    from ditaeval.cli import app

    given = {"policy": tiny_checkpoints["policy-largest"], "judge": tiny_checkpoints["judge"]}
    extra = [item for kind in registry.DEFAULT_CHECKPOINTS[lever_agent] for item in (f"--{kind}", str(given[kind]))]
    records = {}
    for agent in (registry.paper_agent(lever_agent), lever_agent):
        out = tmp_path / agent
        result = CliRunner().invoke(app, ["run", "--split", "test", "--agent", agent, "--data-dir", str(tiny_data),
                                          "--per-scene", "6", "--out", str(out), *extra])
        assert result.exit_code == 0, result.output
        records[agent] = read_jsonl(out / "episodes.jsonl")
    paper, lever = records[registry.paper_agent(lever_agent)], records[lever_agent]
    assert len(lever) == 6 and {record["agent"] for record in lever} == {lever_agent}
    assert [{**record, "agent": lever_agent} for record in paper] == lever
    summary = json.loads((tmp_path / lever_agent / "summary.json").read_text())
    assert summary["agent"] == lever_agent


def test_a_lever_agent_without_its_checkpoint_says_how_to_train_it(tmp_path, monkeypatch):
    from cli_checks import one_line_error
    from typer.testing import CliRunner

    from ditaeval.cli import app

    monkeypatch.setattr(registry, "checkpoint_roots", lambda: [tmp_path / "checkpoints"])
    for agent, folder, files in (("dita+horizon", "dita+horizon", "policy.safetensors"),
                                 ("mjolnir-o+horizon+oracle-stop", "mjolnir-o+horizon", "policy.safetensors")):
        result = CliRunner().invoke(app, ["run", "--split", "test", "--agent", agent, "--out", str(tmp_path / "x")])
        paper = registry.paper_agent(agent).removesuffix("+oracle-stop")
        one_line_error(result, f"checkpoints/{folder}/{files}",
                       f"ditaeval train --agent {paper} --preset reduced --set long_horizon_share=0.5 "
                       f"--out checkpoints/{folder}")
    assert not (tmp_path / "x").exists()
