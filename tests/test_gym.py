"""``ditaeval.gym``: gymnasium's checker passes; the random agent's own draws replayed through
the environment give ``ditaeval run --agent random``'s episodes; the vector form steps the
same episodes; observations are what the agents read; the reward is the training reward."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from ditaeval.agents.base import OracleAgent, sample_categorical  # noqa: E402
from ditaeval.agents.mjolnir.embeddings import builtin_embeddings  # noqa: E402
from ditaeval.agents.mjolnir.encoding import ObservationEncoder  # noqa: E402
from ditaeval.agents.observations import NO_ACTION, ObservationBuilder, ObservationSlots  # noqa: E402
from ditaeval.cli import app  # noqa: E402
from ditaeval.errors import DitaevalError  # noqa: E402
from ditaeval.evaluate.rollout import episode_uniforms  # noqa: E402
from ditaeval.gym import ENV_ID, NavigationEnv, NavigationVectorEnv  # noqa: E402
from ditaeval.train.rewards import RewardConfig  # noqa: E402
from ditaeval.world.classes import CLASS_INDEX  # noqa: E402
from ditaeval.world.episodes import sample_episodes  # noqa: E402
from ditaeval.world.scene import DONE, NUM_ACTIONS  # noqa: E402
from ditaeval.world.source import World  # noqa: E402

PER_SCENE, SEED = 30, 3
UNIFORM = np.full((1, NUM_ACTIONS), 1.0 / NUM_ACTIONS)


def random_action(uniforms: np.ndarray, t: int) -> int:
    """The random agent's action at step t: P uniform, sampled with the episode's own u1."""
    return int(sample_categorical(UNIFORM, uniforms[t: t + 1, 1])[0])


def play(env: NavigationEnv, spec, obs, choose) -> dict:
    """Step one started episode to its end with ``choose(t, obs)``; what happened."""
    actions, states, t = [], [], 0
    while True:
        action = choose(t, obs)
        obs, reward, terminated, truncated, info = env.step(action)
        actions.append(action)
        states.append(info["state"])
        t += 1
        if terminated or truncated:
            return {"actions": actions, "success": info["success"], "final_state": info["state"],
                    "terminated": terminated, "last_reward": reward, "info": info}


@pytest.mark.slow
def test_gymnasiums_checker_passes(tiny_data, reference_data, cache_dir):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning of the checker either
        check_env(NavigationEnv(data_dir=tiny_data, cache_dir=cache_dir, per_scene=4), skip_render_check=True)
        check_env(NavigationEnv(data_dir=reference_data, cache_dir=cache_dir, per_scene=4), skip_render_check=True)
    made = gymnasium.make(ENV_ID, data_dir=tiny_data, cache_dir=cache_dir, per_scene=2)
    check_env(made.unwrapped)
    spaces = made.observation_space.spaces
    assert spaces["frame"].shape == (8,) and spaces["boxes"].shape == (101, 4)
    assert spaces["target"].n == 101 and spaces["previous_action"].n == NUM_ACTIONS + 1 and spaces["failed"].n == 2
    assert "frame" not in NavigationEnv(data_dir=reference_data, cache_dir=cache_dir, per_scene=2).observation_space
    vector = gymnasium.make_vec(ENV_ID, 2, vectorization_mode="vector_entry_point", data_dir=tiny_data,
                                cache_dir=cache_dir, per_scene=2)
    assert isinstance(vector.unwrapped, NavigationVectorEnv)


def test_the_random_agents_draws_through_the_env_give_ditaeval_runs_episodes(tmp_path, reference_data, cache_dir):
    out = tmp_path / "run"
    result = CliRunner().invoke(app, ["run", "--split", "test", "--agent", "random", "--data-dir", str(reference_data),
                                      "--per-scene", str(PER_SCENE), "--seed", str(SEED), "--out", str(out)])
    assert result.exit_code == 0, result.output
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    env = NavigationEnv(data_dir=reference_data, cache_dir=cache_dir, per_scene=PER_SCENE, seed=0)
    obs, info = env.reset(seed=SEED)  # the episodes of `ditaeval run --seed SEED`
    assert [spec.to_json() for spec in env.episodes] == [spec.to_json() for spec in sample_episodes(
        World.open(reference_data, cache_dir), ["FloorPlan227"], PER_SCENE, SEED)]
    successes = []
    for index, (record, spec) in enumerate(zip(records, env.episodes, strict=True)):
        if index:
            obs, info = env.reset()  # the next episode
        assert (info["episode_id"], info["state"], info["optimal_length"]) == (record["id"], record["start"],
                                                                               record["optimal_length"])
        uniforms = episode_uniforms(spec)
        played = play(env, spec, obs, lambda t, _obs, u=uniforms: random_action(u, t))
        assert played["actions"] == [step["action"] for step in record["steps"]]
        assert (played["success"], played["final_state"]) == (record["success"], record["final_state"])
        assert played["terminated"] == (record["ended_by"] == "done")
        successes.append(played["success"])
    summary = json.loads((out / "summary.json").read_text())
    assert np.mean(successes) == pytest.approx(summary["all"]["sr"], abs=1e-6) and 0 < sum(successes) < PER_SCENE


def test_the_vector_env_steps_the_same_episodes(reference_data, cache_dir):
    single = NavigationEnv(data_dir=reference_data, cache_dir=cache_dir, per_scene=8, seed=SEED)
    expected = {}
    for index, spec in enumerate(single.episodes):
        obs, _ = single.reset() if index else single.reset(seed=SEED)
        played = play(single, spec, obs, lambda t, _obs, u=episode_uniforms(spec): random_action(u, t))
        expected[spec.id] = (played["actions"], played["success"])

    vector = NavigationVectorEnv(3, data_dir=reference_data, cache_dir=cache_dir, per_scene=8, seed=SEED)
    obs, infos = vector.reset(seed=SEED)
    assert infos["episode_id"].tolist() == [0, 1, 2] and obs["boxes"].shape == (3, 101, 4)
    assert vector.observation_space.contains(obs)
    running = {slot: [] for slot in range(3)}
    seen, restarting = {}, np.zeros(3, dtype=bool)
    while len(seen) < 8:
        ids = infos["episode_id"]
        actions = np.array([random_action(episode_uniforms(vector.episodes[ids[slot]]), len(running[slot]))
                            for slot in range(3)])
        obs, rewards, terminated, truncated, infos = vector.step(actions)
        assert vector.observation_space.contains(obs)
        for slot in range(3):
            if restarting[slot]:  # autoreset NEXT_STEP: this step started the slot's next episode
                assert rewards[slot] == 0 and infos["step"][slot] == 0 and obs["previous_action"][slot] == NO_ACTION
                running[slot] = []
                continue
            running[slot].append(int(actions[slot]))
            if terminated[slot] or truncated[slot]:
                seen.setdefault(int(ids[slot]), (running[slot], bool(infos["success"][slot])))
        restarting = terminated | truncated
    assert seen == {key: expected[key] for key in seen} and set(seen) >= set(range(8))


def test_observations_are_what_the_agents_read(tiny_data, cache_dir):
    env = NavigationEnv(data_dir=tiny_data, cache_dir=cache_dir, per_scene=3)
    scene = World.open(tiny_data, cache_dir).load("FloorPlan227")
    encoder = ObservationEncoder(builtin_embeddings(), "largest")
    slots = ObservationSlots(1, ObservationBuilder("largest", frame=True))
    obs, info = env.reset(seed=0)
    spec = env.episodes[0]
    slots.reset(np.zeros(1, dtype=np.int64), [spec], [scene])
    actions = [0, 0, 0, 2, 3, 3, 4, 1]  # moves that may be blocked, and looks past the limit
    failed = []
    for t, action in enumerate(actions):
        state = info["state_id"]
        assert obs["target"] == CLASS_INDEX[spec.target]
        np.testing.assert_array_equal(obs["boxes"], encoder.context(scene, [state], [obs["target"]])[0, :, :4])
        np.testing.assert_array_equal(obs["frame"], scene.frame_features.get([state])[0])
        agent_view = slots.observe(np.zeros(1, dtype=np.int64), np.array([state]))
        for key, value in obs.items():
            np.testing.assert_array_equal(agent_view[key][0], value, err_msg=key)
        slots.acted(np.zeros(1, dtype=np.int64), np.array([action]))
        previous = state
        obs, _, _, _, info = env.step(action)
        assert obs["previous_action"] == action
        assert obs["failed"] == int(info["state_id"] == previous), t
        failed.append(int(obs["failed"]))
    assert set(failed) == {0, 1}  # LookUp at horizon 0 fails


def test_the_reward_is_the_training_reward_and_info_tells_success(tiny_data, cache_dir):
    env = NavigationEnv(data_dir=tiny_data, cache_dir=cache_dir, per_scene=4,
                        reward=RewardConfig(parent_shaping=False))
    oracle = OracleAgent(1)
    scene = World.open(tiny_data, cache_dir).load("FloorPlan227")
    for index, spec in enumerate(env.episodes):
        obs, info = env.reset() if index else env.reset(seed=0)
        oracle.reset(np.zeros(1, dtype=np.int64), [spec], [scene])
        rewards = []
        for _ in range(spec.max_steps):
            step = oracle.act(np.zeros(1, dtype=np.int64), np.array([info["state_id"]]), np.zeros((1, 3)))
            action = int(step.action[0])
            obs, reward, terminated, truncated, info = env.step(action)
            rewards.append(reward)
            if terminated or truncated:
                break
        assert terminated and not truncated and info["success"] and info["step"] == spec.optimal_length
        assert rewards[:-1] == pytest.approx([-0.01] * (len(rewards) - 1)) and rewards[-1] == pytest.approx(4.99)
    shaped = NavigationEnv(data_dir=tiny_data, cache_dir=cache_dir, per_scene=4)  # MJOLNIR's parent shaping
    assert shaped.navigation.prior is not None and env.navigation.prior is None
    obs, info = shaped.reset(seed=0)
    done = shaped.step(DONE)
    assert done[2] and not done[4]["success"] and done[1] == pytest.approx(-0.01)  # Done where not visible


def test_truncation_at_max_steps_and_bad_use_is_one_line(reference_data, cache_dir):
    env = NavigationEnv(data_dir=reference_data, cache_dir=cache_dir, per_scene=2)
    with pytest.raises(DitaevalError, match="call reset"):
        env.step(0)
    obs, info = env.reset(options={"episode": 1})
    assert info["episode_id"] == 1
    for _ in range(env.episodes[1].max_steps):
        obs, reward, terminated, truncated, info = env.step(1)  # turning for ever
    assert truncated and not terminated and not info["success"] and info["step"] == env.episodes[1].max_steps
    with pytest.raises(DitaevalError, match="call reset"):
        env.step(1)
    for action, fragment in ((6, "outside 0..5"), (1.0, "one integer"), (np.array([1, 2]), "one integer")):
        env.reset()
        with pytest.raises(DitaevalError, match=fragment):
            env.step(action)
    with pytest.raises(DitaevalError, match="unknown reset option 'start'"):
        env.reset(options={"start": 3})
    with pytest.raises(DitaevalError, match="no episode 9"):
        env.reset(options={"episode": 9})
    with pytest.raises(DitaevalError, match="does not render"):
        NavigationEnv(data_dir=reference_data, cache_dir=cache_dir, render_mode="human")
    with pytest.raises(DitaevalError, match="no frame features"):
        NavigationEnv(data_dir=reference_data, cache_dir=cache_dir, frame=True)
    vector = NavigationVectorEnv(2, data_dir=reference_data, cache_dir=cache_dir, per_scene=2)
    vector.reset(seed=0)
    with pytest.raises(DitaevalError, match=r"shape \(2,\)"):
        vector.step(np.array([1]))
    with pytest.raises(DitaevalError, match="one seed"):
        vector.reset(seed=[0, 1])


def test_given_episodes_are_the_episodes(reference_data, cache_dir):
    specs = sample_episodes(World.open(reference_data, cache_dir), ["FloorPlan227"], 5, 9)[2:4]
    env = NavigationEnv(data_dir=reference_data, cache_dir=cache_dir, episodes=specs)
    ids = [env.reset(seed=1)[1]["episode_id"], env.reset()[1]["episode_id"], env.reset()[1]["episode_id"]]
    assert ids == [2, 3, 2] and env.episodes == specs  # a seed does not resample given episodes
