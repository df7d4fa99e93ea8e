"""Plug-in agents and stop rules for the tests: good ones and each way of breaking the protocol
(importable: pytest puts ``tests/`` on the path; spawned workers inherit it)."""

from __future__ import annotations

import numpy as np

from ditaeval.agents.base import DECISION_INDEX, RandomAgent, StepResult

SEEN: dict = {}  # what the last factory call was given
FAIL_AFTER: list[int | None] = [None]  # episodes started (resets) after which `flaky` acts out of range


def recording(num_slots, checkpoints, threshold, device, options):
    """The random agent, remembering its factory's arguments."""
    SEEN.update(num_slots=num_slots, checkpoints=checkpoints, threshold=threshold, device=device, options=options)
    return RandomAgent(num_slots)


class Changed(RandomAgent):
    """The random agent with one field of its StepResult changed by ``change(result)``."""

    def __init__(self, num_slots, change):
        super().__init__(num_slots)
        self.change = change
        self.calls = 0
        self.started = 0
        self.fail_after: int | None = None

    def reset(self, slots, episodes, scenes):
        self.started += len(slots)

    def act(self, slots, states, uniforms):
        result = super().act(slots, states, uniforms)
        self.calls += 1
        self.change(self, result)
        return result


def _changed(change):
    return lambda num_slots, checkpoints, threshold, device, options: Changed(num_slots, change)


def _set(field, value):
    def change(agent, result):
        setattr(result, field, value(result) if callable(value) else value)
    return _changed(change)


def _out_of_range_later(agent, result):
    limit = FAIL_AFTER[0] if agent.fail_after is None else agent.fail_after
    if limit is not None and agent.started > limit:
        result.action[:] = 9


def raises(num_slots, checkpoints, threshold, device, options):
    raise RuntimeError("no weights here")


def returns_none(num_slots, checkpoints, threshold, device, options):
    return None


class NoAct:
    name = "no-act"

    def reset(self, slots, episodes, scenes):
        pass


class NumberName(RandomAgent):
    name = 7


class ActRaises(RandomAgent):
    def act(self, slots, states, uniforms):
        return 1 / 0


def no_act(num_slots, checkpoints, threshold, device, options):
    return NoAct()


def number_name(num_slots, checkpoints, threshold, device, options):
    return NumberName(num_slots)


def act_raises(num_slots, checkpoints, threshold, device, options):
    return ActRaises(num_slots)


def returns_dict(num_slots, checkpoints, threshold, device, options):
    agent = Changed(num_slots, lambda agent, result: None)
    agent.act = lambda slots, states, uniforms: {"action": np.zeros(len(slots), dtype=np.int64)}
    return agent


float_actions = _set("action", lambda result: result.action.astype(np.float64))
long_actions = _set("action", lambda result: np.zeros(len(result.action) + 1, dtype=np.int64))
list_actions = _set("action", lambda result: result.action.tolist())
action_seven = _set("action", lambda result: np.full(len(result.action), 7, dtype=np.int64))
p_lambda_above_one = _set("p_lambda", lambda result: np.full(len(result.action), 1.5))
nan_fused = _set("decision", lambda result: np.full(len(result.action), DECISION_INDEX["fused"], dtype=np.int8))


def flaky(num_slots, checkpoints, threshold, device, options):
    """Acts out of range once more than FAIL_AFTER episodes started; with the option
    ``in_worker=K``, only in a spawned worker process and after K episodes there."""
    import multiprocessing

    agent = Changed(num_slots, _out_of_range_later)
    in_worker = multiprocessing.parent_process() is not None
    agent.fail_after = int(options["in_worker"]) if "in_worker" in options and in_worker else None
    if "in_worker" in options and not in_worker:
        agent.fail_after = 10**9  # this process never fails
    return agent


def some_nan(agent, result):
    result.p_lambda = np.where(np.arange(len(result.p_lambda)) == 0, np.nan, result.p_lambda)


def nan_later(agent, result):
    if agent.calls > 1:
        result.p_lambda = np.full(len(result.p_lambda), np.nan)


partly_nan = _changed(some_nan)
nan_after_first_step = _changed(nan_later)


def scripted(num_slots, checkpoints, threshold, device, options):
    """Always RotateRight, no probabilities (as the servo: decision policy, p_lambda NaN)."""
    agent = Changed(num_slots, lambda agent, result: None)

    def act(slots, states, uniforms):
        none = np.full(len(slots), np.nan)
        return StepResult(action=np.full(len(slots), 2, dtype=np.int64), p_lambda=none, p_d=none.copy(),
                          decision=np.full(len(slots), DECISION_INDEX["policy"], dtype=np.int8),
                          policy_action=np.full(len(slots), 2, dtype=np.int64))

    agent.act = act
    return agent


# -- stop rules -------------------------------------------------------------------------------------
class Rule:
    def __init__(self, answer, name="test-rule"):
        self.answer, self.name = answer, name

    def p_stop(self, inputs):
        return self.answer(inputs)


def always_stop():
    return Rule(lambda inputs: np.ones(len(inputs.states), dtype=bool))


def rule_list():
    return Rule(lambda inputs: [0.5] * len(inputs.states))


def rule_nan():
    return Rule(lambda inputs: np.full(len(inputs.states), np.nan))


def rule_short():
    return Rule(lambda inputs: np.zeros(len(inputs.states) + 1))


def rule_ints():
    return Rule(lambda inputs: np.zeros(len(inputs.states), dtype=np.int64))


def rule_without_p_stop():
    return object()
