"""The batched runner on the real FloorPlan227 sample: records, outcomes, batch invariance."""

from __future__ import annotations

import numpy as np
import pytest

from ditaeval.agents.base import DECISIONS, OracleAgent, RandomAgent, sample_categorical
from ditaeval.evaluate.rollout import (
    episode_uniforms,
    evaluate_episodes,
    evaluate_episodes_reference,
)
from ditaeval.world.classes import CLASS_INDEX
from ditaeval.world.episodes import sample_episodes
from ditaeval.world.scene import DONE, NUM_ACTIONS
from ditaeval.world.source import World

RECORD_KEYS = ["id", "key", "scene", "room", "target", "index", "start", "optimal_length",
               "max_steps", "seed", "agent", "steps", "final_state", "success", "length", "spl",
               "ended_by"]
STEP_KEYS = ["t", "state", "action", "p_lambda", "p_d", "decision", "policy_action", "detected",
             "visible"]


@pytest.fixture(scope="module")
def world(reference_data, cache_dir):
    return World.open(reference_data, cache_dir)


@pytest.fixture(scope="module")
def specs(world):
    return sample_episodes(world, ["FloorPlan227"], per_scene=60, seed=0)


class BiasedRandomAgent(RandomAgent):
    """Random walk that rarely takes Done, so that episode lengths differ a lot and slots mix."""

    name = "biased-random"

    def act(self, slots, states, uniforms):
        result = super().act(slots, states, uniforms)
        probs = np.array([[0.3, 0.25, 0.25, 0.095, 0.095, 0.01]] * len(slots))
        result.action = sample_categorical(probs, uniforms[:, 1])
        result.policy_action = result.action.copy()
        result.p_lambda = probs[:, DONE].copy()
        return result


def test_oracle_succeeds_with_optimal_length(world, specs):
    records = evaluate_episodes(world, specs, OracleAgent(16), batch_size=16)
    assert [r["id"] for r in records] == [s.id for s in specs]
    assert all(r["success"] and r["spl"] == 1.0 and r["ended_by"] == "done" for r in records)
    assert [r["length"] for r in records] == [s.optimal_length for s in specs]


def test_records_follow_the_schema_and_the_world(world, specs):
    scene = world.load("FloorPlan227")
    records = evaluate_episodes(world, specs, BiasedRandomAgent(32), batch_size=32)
    for record, spec in zip(records, specs, strict=True):
        assert list(record) == RECORD_KEYS
        assert {k: record[k] for k in spec.to_json()} == spec.to_json()
        assert record["key"] == spec.key and record["agent"] == "biased-random"
        steps = record["steps"]
        assert [list(s) for s in steps] == [STEP_KEYS] * len(steps)
        assert steps[0]["state"] == spec.start and record["length"] == len(steps)
        target = CLASS_INDEX[spec.target]
        uniforms = episode_uniforms(spec)
        state = scene.state_id(spec.start)
        for t, s in enumerate(steps):
            assert s["t"] == t and s["state"] == scene.state_keys[state]
            assert s["detected"] == bool(scene.detected[state, target])
            assert s["visible"] == bool(scene.visible_class[state, target])
            assert s["p_d"] is None and s["decision"] in DECISIONS and s["p_lambda"] == 0.01
            # the action is the draw of this episode's own stream at step t
            probs = np.array([[0.3, 0.25, 0.25, 0.095, 0.095, 0.01]])
            assert s["action"] == int(sample_categorical(probs, uniforms[t: t + 1, 1])[0])
            state = int(scene.next_state[state, s["action"]])
        assert record["final_state"] == scene.state_keys[state]
        done = steps[-1]["action"] == DONE
        assert record["ended_by"] == ("done" if done else "max_steps")
        assert done or record["length"] == spec.max_steps
        assert all(s["action"] != DONE for s in steps[:-1])
        assert record["success"] == (done and steps[-1]["visible"])
        expected_spl = record["success"] * spec.optimal_length / max(len(steps), spec.optimal_length)
        assert record["spl"] == round(expected_spl, 6)
    lengths = [r["length"] for r in records]
    assert min(lengths) < 20 and max(lengths) == 200  # slots really mixed short and long episodes


@pytest.mark.slow
@pytest.mark.parametrize("agent_class", [BiasedRandomAgent, RandomAgent, OracleAgent])
def test_batch_size_does_not_change_records(world, specs, agent_class):
    one = evaluate_episodes(world, specs, agent_class(1), batch_size=1)
    for batch in (7, 256):
        assert evaluate_episodes(world, specs, agent_class(batch), batch_size=batch) == one


@pytest.mark.parametrize("agent_class", [BiasedRandomAgent, OracleAgent])
def test_batched_runner_equals_the_one_episode_reference(world, specs, agent_class):
    reference = evaluate_episodes_reference(world, specs[:25], agent_class(1))
    assert evaluate_episodes(world, specs[:25], agent_class(8), batch_size=8) == reference


def test_records_leave_in_id_order_and_subsets_match(world, specs):
    seen = []
    full = evaluate_episodes(world, specs, BiasedRandomAgent(16), batch_size=16,
                             on_record=lambda r: seen.append(r["id"]))
    assert seen == [s.id for s in specs]
    tail = evaluate_episodes(world, specs[40:], BiasedRandomAgent(5), batch_size=5)
    assert tail == full[40:]


def test_bad_arguments(world, specs):
    from ditaeval.errors import DitaevalError

    with pytest.raises(DitaevalError, match="batch-size"):
        evaluate_episodes(world, specs, RandomAgent(1), batch_size=0)
    with pytest.raises(ValueError, match="id order"):
        evaluate_episodes(world, specs[::-1], RandomAgent(4), batch_size=4)
    assert evaluate_episodes(world, [], RandomAgent(4), batch_size=4) == []


def test_random_agent_actions_cover_all_and_done_ends(world, specs):
    records = evaluate_episodes(world, specs, RandomAgent(64), batch_size=64)
    actions = {s["action"] for r in records for s in r["steps"]}
    assert actions == set(range(NUM_ACTIONS))
    assert all(r["ended_by"] == "done" for r in records if r["length"] < r["max_steps"])
