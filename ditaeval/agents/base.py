"""The batched agent interface shared by every agent, the runner and the trainer.

A runner owns ``B`` slots. Episodes start in slots (``reset``) and advance together
(``act``). Each call receives, per slot, the current state id and three uniform draws
in [0, 1) taken from that episode's own random stream, so an episode's actions do not
depend on which batch it ran in:

- ``uniforms[:, 0]``: the judge's stop/go-on sample,
- ``uniforms[:, 1]``: the action sample from the policy's full distribution P_con,
- ``uniforms[:, 2]``: the action sample from P_sub (P_con without Done, renormalised).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ditaeval.world.classes import CLASS_INDEX
from ditaeval.world.episodes import EpisodeSpec, optimal_lengths
from ditaeval.world.scene import DONE, NUM_ACTIONS, Scene

UNIFORMS_PER_STEP = 3

# How the action of a step was decided (paper eq. 2 and the baselines).
DECISIONS = (
    "policy",      # sampled from the policy alone (no judge)
    "fused",       # target detected and p_d + p_lambda >= threshold: Done
    "judge_stop",  # judge sampled "stop": action sampled from P_con
    "judge_go",    # judge sampled "go on": action sampled from P_sub (no Done)
    "undetected",  # target not detected: action sampled from P_sub (no Done)
    "oracle",      # scripted by the oracle (shortest path, or stop exactly at the goal)
    "random",      # uniform over the six actions
)
DECISION_INDEX = {name: index for index, name in enumerate(DECISIONS)}


@dataclass
class StepResult:
    """What an agent did for a batch of B slots.

    action:        int64 [B], index into ``ACTIONS``
    p_lambda:      float64 [B], the policy's probability of Done (NaN if no policy)
    p_d:           float64 [B], the judge's probability of stop (NaN if not consulted)
    decision:      int8 [B], index into ``DECISIONS``
    policy_action: int64 [B], the action the policy alone would have sampled from P_con
                   with the same draw (-1 if no policy): tells a judge veto apart.
    """

    action: np.ndarray
    p_lambda: np.ndarray
    p_d: np.ndarray
    decision: np.ndarray
    policy_action: np.ndarray


class Agent(Protocol):
    """A batched agent. ``num_slots`` is fixed at construction."""

    name: str

    def reset(self, slots: np.ndarray, episodes: list[EpisodeSpec], scenes: list[Scene]) -> None:
        """Start ``episodes[i]`` (in ``scenes[i]``) in slot ``slots[i]``: clear its memory."""

    def act(self, slots: np.ndarray, states: np.ndarray, uniforms: np.ndarray) -> StepResult:
        """One step for the given slots. states: int64 [B]; uniforms: float64 [B, 3]."""


def sample_categorical(probs: np.ndarray, uniforms: np.ndarray) -> np.ndarray:
    """Inverse-CDF sampling: row i picks the first action whose cumulative mass exceeds u_i.

    probs: float [B, A] (rows need not be normalised); uniforms: float [B] in [0, 1).
    Deterministic given the draws, so batch size cannot change a sample.
    """
    probs = np.asarray(probs, dtype=np.float64)
    cumulative = np.cumsum(probs, axis=1)
    threshold = np.asarray(uniforms, dtype=np.float64)[:, None] * cumulative[:, -1:]
    picks = (cumulative <= threshold).sum(axis=1)
    return np.minimum(picks, probs.shape[1] - 1).astype(np.int64)


def without_done(probs: np.ndarray) -> np.ndarray:
    """P_sub: the distribution with Done removed (renormalised by the sampler)."""
    sub = np.array(probs, dtype=np.float64, copy=True)
    sub[:, DONE] = 0.0
    return sub


class _SlotTable:
    """Per-slot episode bookkeeping shared by the scripted agents."""

    def __init__(self, num_slots: int):
        self.num_slots = num_slots
        self.scenes: list[Scene | None] = [None] * num_slots
        self.targets = np.full(num_slots, -1, dtype=np.int64)

    def reset(self, slots, episodes, scenes) -> None:
        for slot, spec, scene in zip(np.asarray(slots).tolist(), episodes, scenes, strict=True):
            self.scenes[slot] = scene
            self.targets[slot] = CLASS_INDEX[spec.target]


class RandomAgent:
    """Uniform over the six actions (Done included), as the paper's Random baseline."""

    name = "random"

    def __init__(self, num_slots: int):
        self.num_slots = num_slots

    def reset(self, slots, episodes, scenes) -> None:
        pass

    def act(self, slots, states, uniforms) -> StepResult:
        batch = len(slots)
        probs = np.full((batch, NUM_ACTIONS), 1.0 / NUM_ACTIONS)
        action = sample_categorical(probs, uniforms[:, 1])
        return StepResult(action=action, p_lambda=probs[:, DONE].copy(), p_d=np.full(batch, np.nan),
                          decision=np.full(batch, DECISION_INDEX["random"], dtype=np.int8),
                          policy_action=action.copy())


class OracleAgent:
    """Follows a shortest path to the nearest goal state, then takes Done.

    Among the moves that reduce the optimal length by one it picks the first in action
    order, so it is deterministic. SR = SPL = 1 by construction.
    """

    name = "oracle"

    def __init__(self, num_slots: int):
        self.table = _SlotTable(num_slots)

    def reset(self, slots, episodes, scenes) -> None:
        self.table.reset(slots, episodes, scenes)

    def act(self, slots, states, uniforms) -> StepResult:
        batch = len(slots)
        action = np.empty(batch, dtype=np.int64)
        for row, (slot, state) in enumerate(zip(np.asarray(slots).tolist(), np.asarray(states).tolist(),
                                                strict=True)):
            scene = self.table.scenes[slot]
            lengths = optimal_lengths(scene, int(self.table.targets[slot]))
            if lengths[state] == 1:
                action[row] = DONE
                continue
            successors = lengths[scene.next_state[state, :DONE]]
            closer = np.flatnonzero((successors >= 1) & (successors == lengths[state] - 1))
            action[row] = int(closer[0])
        return StepResult(action=action, p_lambda=np.full(batch, np.nan), p_d=np.full(batch, np.nan),
                          decision=np.full(batch, DECISION_INDEX["oracle"], dtype=np.int8),
                          policy_action=np.full(batch, -1, dtype=np.int64))
