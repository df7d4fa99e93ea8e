"""The batched environment (world/vector_env.py): grouping, stepping, episode ends."""

from __future__ import annotations

import numpy as np
import pytest

from ditaeval.world.classes import CLASS_INDEX
from ditaeval.world.episodes import sample_episodes
from ditaeval.world.scene import DONE, NUM_ACTIONS
from ditaeval.world.source import World
from ditaeval.world.vector_env import VectorEnv, group_rows


def test_group_rows_covers_every_row_once_in_ascending_key_order():
    keys = np.array([3, 1, 3, 0, 1, 3])
    groups = group_rows(keys)
    assert [key for key, _ in groups] == [0, 1, 3]
    assert [rows.tolist() for _, rows in groups] == [[3], [1, 4], [0, 2, 5]]
    assert group_rows(np.array([], dtype=np.int64)) == []


@pytest.fixture(scope="module")
def two_scenes(reference_data, cache_dir):
    """The real FloorPlan227 and a built-in bathroom: two scenes of different sizes."""
    real = World.open(reference_data, cache_dir)
    builtin = World.open(None, cache_dir)
    return real, builtin, [real.load("FloorPlan227"), builtin.load("FloorPlan421")]


@pytest.mark.slow
def test_steps_follow_each_scene_s_own_tables(two_scenes):
    """Random actions in slots over two scenes equal one scene-at-a-time lookups."""
    *_, scenes = two_scenes
    rng = np.random.default_rng(0)
    env = VectorEnv(scenes, 6)
    scene_index = np.array([0, 1, 0, 1, 1, 0])
    starts = np.array([rng.integers(scenes[i].num_states) for i in scene_index])
    targets = np.array([CLASS_INDEX["Television"], CLASS_INDEX["Toilet"]] * 3)
    env.reset(np.arange(6), scene_index, starts, targets, 1000)
    state = starts.copy()
    for step in range(40):
        actions = rng.integers(DONE, size=6)  # moves only: no episode ends
        transition = env.step(np.arange(6), actions)
        for row, i in enumerate(scene_index):
            scene = scenes[i]
            assert transition.state[row] == state[row]
            expected_next = scene.next_state[state[row], actions[row]]
            assert transition.next_state[row] == expected_next
            assert transition.target_visible[row] == scene.visible_class[state[row], targets[row]]
            assert transition.target_detected[row] == scene.detected[state[row], targets[row]]
            assert (transition.visible_next[row] == scene.visible_class[expected_next]).all()
            state[row] = expected_next
        assert (transition.step == step).all() and not transition.done.any()
    assert (env.state == state).all() and (env.steps == 40).all()


@pytest.mark.slow
def test_done_ends_an_episode_and_success_needs_the_target_visible(two_scenes):
    real, _, scenes = two_scenes
    spec = sample_episodes(real, ["FloorPlan227"], 1, seed=0)[0]
    scene = scenes[0]
    target = CLASS_INDEX[spec.target]
    visible_state = int(np.flatnonzero(scene.visible_class[:, target])[0])
    hidden_state = int(np.flatnonzero(~scene.visible_class[:, target])[0])
    env = VectorEnv(scenes, 3)
    env.reset(np.array([0, 1, 2]), 0, [visible_state, hidden_state, hidden_state], target, [5, 5, 2])
    transition = env.step(np.array([0, 1, 2]), np.array([DONE, DONE, 0]))
    assert transition.success.tolist() == [True, False, False]
    assert transition.done.tolist() == [True, True, False]
    assert env.running.tolist() == [False, False, True]
    with pytest.raises(ValueError, match="not running"):
        env.step(np.array([0]), np.array([0]))
    assert env.step(np.array([2]), np.array([0])).done.tolist() == [True]  # the step limit
    with pytest.raises(ValueError, match="outside"):
        env.reset(np.array([0]), 0, visible_state, target, 5)
        env.step(np.array([0]), np.array([NUM_ACTIONS]))


@pytest.mark.slow
def test_groups_name_the_scene_of_each_position(two_scenes):
    *_, scenes = two_scenes
    env = VectorEnv(scenes, 4)
    env.reset(np.arange(4), [1, 0, 1, 0], 0, 0, 10)
    groups = env.groups(np.array([3, 2, 0]))
    assert [(scene.name, rows.tolist()) for scene, rows in groups] == [
        (scenes[0].name, [0]), (scenes[1].name, [1, 2])]
    assert [s.name for s in env.scenes_of(np.array([2, 1]))] == [scenes[1].name, scenes[0].name]
