"""Episodes in, episode records out: the batched evaluation loop and its literal reference.

``evaluate_episodes`` runs B slots of a ``world.vector_env.VectorEnv`` side by side. Free
slots take the next episodes in id order; every step makes one ``agent.act`` call for all
running slots and one ``env.step`` for them. Each episode draws its uniforms from its own
stream, ``default_rng(spec.seed).random((max_steps, 3))``, so its actions do not depend
on the batch it ran in. Finished episodes wait in a buffer and leave in id order, so the
records are the same for every batch size. ``evaluate_episodes_reference`` is the plain
one-episode-at-a-time loop that tests and benchmarks hold the batched one against.
"""

from __future__ import annotations

import functools
import json
import math
import sys
from collections.abc import Callable

import numpy as np

from ditaeval.agents.base import DECISIONS, UNIFORMS_PER_STEP, Agent, StepResult
from ditaeval.errors import DitaevalError
from ditaeval.world.classes import CLASS_INDEX
from ditaeval.world.episodes import EpisodeSpec
from ditaeval.world.scene import DONE, Scene
from ditaeval.world.source import World
from ditaeval.world.vector_env import Transition, VectorEnv

DIGITS = 6  # probabilities in records


# -- episode records ----------------------------------------------------------------------------
def _probability(value: float) -> float | None:
    return None if math.isnan(value) else round(value, DIGITS)


def episode_record(spec: EpisodeSpec, agent_name: str, scene: Scene, states: np.ndarray,
                   actions: np.ndarray, p_lambda: np.ndarray, p_d: np.ndarray,
                   decisions: np.ndarray, policy_actions: np.ndarray, detected: np.ndarray,
                   visible: np.ndarray, final_state: int, success: bool) -> dict:
    """The episode record of docs/ARCHITECTURE.md from per-step arrays of length ``length``.

    states: state ids before each action; success: the last step's ``Transition.success``
    (Done with the target visible).
    """
    keys = scene.state_keys
    length = len(actions)
    ended_by_done = length > 0 and int(actions[-1]) == DONE
    steps = [
        {"t": t, "state": keys[s], "action": a, "p_lambda": _probability(pl),
         "p_d": _probability(pd), "decision": DECISIONS[d], "policy_action": pa,
         "detected": det, "visible": vis}
        for t, (s, a, pl, pd, d, pa, det, vis) in enumerate(zip(
            states.tolist(), actions.tolist(), p_lambda.tolist(), p_d.tolist(),
            decisions.tolist(), policy_actions.tolist(), detected.tolist(), visible.tolist(),
            strict=True))
    ]
    optimal = spec.optimal_length
    return {
        "id": spec.id, "key": spec.key, "scene": spec.scene, "room": spec.room,
        "target": spec.target, "index": spec.index, "start": spec.start,
        "optimal_length": optimal, "max_steps": spec.max_steps, "seed": spec.seed,
        "agent": agent_name, "steps": steps, "final_state": keys[int(final_state)],
        "success": success, "length": length,
        "spl": round(float(success) * optimal / max(length, optimal), DIGITS),
        "ended_by": "done" if ended_by_done else "max_steps",
    }


def record_line(record: dict) -> str:
    """One line of ``episodes.jsonl`` (keys in schema order, compact separators)."""
    return json.dumps(record, ensure_ascii=False, separators=(",", ":"))


def episode_uniforms(spec: EpisodeSpec) -> np.ndarray:
    """float64 [max_steps, 3]: the episode's own draws (see ``agents.base``)."""
    return np.random.default_rng(spec.seed).random((spec.max_steps, UNIFORMS_PER_STEP))


def _one_torch_thread(function):
    """Run an evaluation on one torch thread (``agents.mjolnir.agent.one_thread``), set once for
    the whole loop rather than per network call, so batch-1 loops pay no thread switching.
    Agents without torch (random, oracle) never load it, and then nothing is set."""

    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        if "torch" not in sys.modules:
            return function(*args, **kwargs)
        from ditaeval.agents.mjolnir.agent import one_thread

        with one_thread():
            return function(*args, **kwargs)

    return wrapper


# -- the batched loop ----------------------------------------------------------------------------
class _Traces:
    """Per-slot columns of the running episodes (one column per step) and their draws."""

    COLUMNS = {"state": np.int64, "action": np.int64, "p_lambda": np.float64, "p_d": np.float64,
               "decision": np.int64, "policy_action": np.int64, "detected": bool, "visible": bool}

    def __init__(self, slots: int, horizon: int):
        self.uniforms = np.zeros((slots, horizon, UNIFORMS_PER_STEP))
        self.columns = {name: np.zeros((slots, horizon), dtype=dtype)
                        for name, dtype in self.COLUMNS.items()}

    def add(self, slots: np.ndarray, result: StepResult, transition: Transition) -> None:
        """The step ``transition.step`` of each slot: what the agent said and the env did."""
        for name, values in (("state", transition.state), ("action", transition.action),
                             ("p_lambda", result.p_lambda), ("p_d", result.p_d),
                             ("decision", result.decision), ("policy_action", result.policy_action),
                             ("detected", transition.target_detected),
                             ("visible", transition.target_visible)):
            self.columns[name][slots, transition.step] = values

    def episode(self, slot: int, length: int) -> dict[str, np.ndarray]:
        """The first ``length`` steps of the slot's columns."""
        return {name: column[slot, :length] for name, column in self.columns.items()}


def _start(env: VectorEnv, traces: _Traces, slots: np.ndarray, specs: list[EpisodeSpec],
           scene_index: dict[str, int]) -> None:
    """Start ``specs`` in ``slots`` of the environment, each with its own random stream."""
    indices = [scene_index[spec.scene] for spec in specs]
    starts = [env.scenes[i].state_id(spec.start) for i, spec in zip(indices, specs, strict=True)]
    env.reset(slots, indices, starts, [CLASS_INDEX[spec.target] for spec in specs],
              [spec.max_steps for spec in specs])
    for slot, spec in zip(slots.tolist(), specs, strict=True):
        traces.uniforms[slot, : spec.max_steps] = episode_uniforms(spec)


@_one_torch_thread
def evaluate_episodes(world: World, specs: list[EpisodeSpec], agent: Agent, batch_size: int,
                      on_record: Callable[[dict], None] | None = None,
                      on_finished: Callable[[dict], None] | None = None) -> list[dict]:
    """Run ``specs`` with ``agent`` in ``batch_size`` slots; return their records in order.

    ``specs`` must be in increasing id order (any subset, e.g. the unfinished part of a
    run). ``on_record(record)`` is called for each record as soon as it and every earlier
    one are finished, i.e. in the order of ``specs`` whatever the completion order;
    ``on_finished(record)`` as soon as the episode ends (a progress display: a long first
    episode holds back every ``on_record`` call).
    ``agent`` must have been built for at least ``batch_size`` slots.
    """
    if batch_size < 1:
        raise DitaevalError(f"--batch-size must be at least 1 (got {batch_size})")
    ids = [spec.id for spec in specs]
    if any(b <= a for a, b in zip(ids, ids[1:], strict=False)):
        raise ValueError("specs must be in increasing id order")
    if not specs:
        return []
    names = list(dict.fromkeys(spec.scene for spec in specs))
    scene_index = {name: i for i, name in enumerate(names)}
    env = VectorEnv([world.load(name) for name in names], min(batch_size, len(specs)))
    traces = _Traces(env.num_envs, max(spec.max_steps for spec in specs))
    episode = np.full(env.num_envs, -1, dtype=np.int64)  # the slot's position in specs, -1 = free

    records: list[dict | None] = [None] * len(specs)
    next_spec = next_emit = 0
    while next_emit < len(specs):
        free = np.flatnonzero(episode < 0)
        if len(free) and next_spec < len(specs):
            take = free[: len(specs) - next_spec]
            chunk = specs[next_spec: next_spec + len(take)]
            _start(env, traces, take, chunk, scene_index)
            agent.reset(take, chunk, env.scenes_of(take))
            episode[take] = np.arange(next_spec, next_spec + len(take))
            next_spec += len(take)

        running = np.flatnonzero(episode >= 0)
        result = agent.act(running, env.state[running], traces.uniforms[running, env.steps[running]])
        transition = env.step(running, np.asarray(result.action, dtype=np.int64))  # checks the actions
        traces.add(running, result, transition)

        for slot, success in zip(running[transition.done].tolist(), transition.success[transition.done].tolist(),
                                 strict=True):
            position = int(episode[slot])
            columns = traces.episode(slot, int(env.steps[slot]))
            records[position] = episode_record(
                specs[position], agent.name, env.scenes_of([slot])[0], columns["state"],
                columns["action"], columns["p_lambda"], columns["p_d"], columns["decision"],
                columns["policy_action"], columns["detected"], columns["visible"],
                final_state=int(env.state[slot]), success=success)
            if on_finished is not None:
                on_finished(records[position])
            episode[slot] = -1
        while next_emit < len(specs) and records[next_emit] is not None:
            if on_record is not None:
                on_record(records[next_emit])
            next_emit += 1
    return records


@_one_torch_thread
def evaluate_episodes_reference(world: World, specs: list[EpisodeSpec], agent: Agent,
                                on_record: Callable[[dict], None] | None = None) -> list[dict]:
    """The plain evaluator: one episode at a time, one slot, batch-1 calls (as the original
    runners do). Slow; the benchmark's baseline and the test oracle of ``evaluate_episodes``."""
    records = []
    slot = np.zeros(1, dtype=np.int64)
    for spec in specs:
        scene = world.load(spec.scene)
        target = CLASS_INDEX[spec.target]
        uniforms = episode_uniforms(spec)
        agent.reset(slot, [spec], [scene])
        current = scene.state_id(spec.start)
        columns = {name: [] for name in ("state", "action", "p_lambda", "p_d", "decision",
                                         "policy_action", "detected", "visible")}
        success = False
        for t in range(spec.max_steps):
            result = agent.act(slot, np.array([current]), uniforms[t: t + 1])
            action = int(result.action[0])
            for name, value in (("state", current), ("action", action),
                                ("p_lambda", float(result.p_lambda[0])),
                                ("p_d", float(result.p_d[0])),
                                ("decision", int(result.decision[0])),
                                ("policy_action", int(result.policy_action[0])),
                                ("detected", bool(scene.detected[current, target])),
                                ("visible", bool(scene.visible_class[current, target]))):
                columns[name].append(value)
            success = action == DONE and bool(scene.visible_class[current, target])  # as the env rules
            current = int(scene.next_state[current, action])
            if action == DONE:
                break
        arrays = {name: np.asarray(values) for name, values in columns.items()}
        record = episode_record(spec, agent.name, scene, arrays["state"], arrays["action"],
                                arrays["p_lambda"], arrays["p_d"], arrays["decision"],
                                arrays["policy_action"], arrays["detected"], arrays["visible"],
                                final_state=current, success=success)
        if on_record is not None:
            on_record(record)
        records.append(record)
    return records
