"""A batched environment: many episodes over many scenes stepped together.

gymnasium's vector-env idea, in our own small typed class. ``VectorEnv`` owns ``B``
slots; an episode starts in a slot (``reset``) with its scene, start state, target class
and step limit, and every ``step(slots, actions)`` advances the given slots with one
lookup in the stacked transition tables of their scenes (a slot's global state id is its
scene's offset plus the local id). The evaluation runner and the trainer both step
episodes through it; ``group_rows`` is the one place that groups rows by scene for code
that works one scene at a time (the observation encoder).

The environment holds no policy and draws no random numbers: who starts an episode
decides its scene, start and target (seeded sampling lives with the caller).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ditaeval.world.scene import DONE, NUM_ACTIONS, Scene


def group_rows(keys: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """(key, row indices) for each distinct value of ``keys`` (int [B]), ascending key.

    The rows of one group are ascending; together the groups cover every row once.
    """
    keys = np.asarray(keys, dtype=np.int64)
    if not len(keys):
        return []
    order = np.argsort(keys, kind="stable")
    distinct, starts = np.unique(keys[order], return_index=True)
    return [(int(key), rows) for key, rows in zip(distinct.tolist(), np.split(order, starts[1:]),
                                                   strict=True)]


@dataclass
class Transition:
    """What one ``VectorEnv.step`` did for the K stepped slots (in the order given).

    state:           int64 [K] local state id before the action
    action:          int64 [K]
    next_state:      int64 [K] local state id after the action (Done and blocked moves stay)
    step:            int64 [K] the step's index in its episode (0 for the first action)
    target_detected: bool [K] the target class has a box at ``state``
    target_visible:  bool [K] the target is visible at ``state`` (a Done there succeeds)
    visible_next:    bool [K, N] the classes visible at ``next_state`` (reward shaping)
    success:         bool [K] Done with the target visible
    done:            bool [K] the episode ended: Done, or its step limit was reached
    truncated:       bool [K] the step limit ended it without Done (gymnasium's truncation)

    Every reader takes ``success`` and ``truncated`` from here; none derives them again.
    """

    state: np.ndarray
    action: np.ndarray
    next_state: np.ndarray
    step: np.ndarray
    target_detected: np.ndarray
    target_visible: np.ndarray
    visible_next: np.ndarray
    success: np.ndarray
    done: np.ndarray
    truncated: np.ndarray

    @property
    def failed(self) -> np.ndarray:
        """bool [K]: the action left the state unchanged (a blocked MoveAhead, a look past
        its limit: AI2-THOR's ``lastActionSuccess`` false). Never Done, which ends the episode."""
        return (self.next_state == self.state) & (self.action != DONE)


class VectorEnv:
    """``num_envs`` episode slots over ``scenes`` (a list; slots name a scene by index).

    Public per-slot arrays (length ``num_envs``, read-only for callers): ``scene_index``,
    ``state`` (local id), ``target`` (class index), ``steps`` (actions taken),
    ``max_steps`` and ``running`` (bool).
    """

    def __init__(self, scenes: Sequence[Scene], num_envs: int):
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1 (got {num_envs})")
        self.scenes = list(scenes)
        sizes = [scene.num_states for scene in self.scenes]
        self._offset = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        self._next_state = np.concatenate([s.next_state for s in self.scenes]).astype(np.int64)
        self._detected = np.concatenate([s.detected for s in self.scenes])
        self._visible = np.concatenate([s.visible_class for s in self.scenes])
        self.num_envs = num_envs
        self.scene_index = np.zeros(num_envs, dtype=np.int64)
        self.state = np.zeros(num_envs, dtype=np.int64)
        self.target = np.zeros(num_envs, dtype=np.int64)
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self.max_steps = np.zeros(num_envs, dtype=np.int64)
        self.running = np.zeros(num_envs, dtype=bool)

    def reset(self, slots: np.ndarray, scene_index: np.ndarray, start: np.ndarray,
              target: np.ndarray, max_steps: np.ndarray | int) -> None:
        """Start episodes in ``slots`` (int [K]): their scene index, local start state id,
        target class index and step limit (each [K], or one int for every slot)."""
        slots = np.asarray(slots, dtype=np.int64)
        self.scene_index[slots] = scene_index
        self.state[slots] = start
        self.target[slots] = target
        self.steps[slots] = 0
        self.max_steps[slots] = max_steps
        self.running[slots] = True

    def scenes_of(self, slots: np.ndarray) -> list[Scene]:
        """The scene of each slot in ``slots``."""
        return [self.scenes[i] for i in self.scene_index[np.asarray(slots)].tolist()]

    def groups(self, slots: np.ndarray) -> list[tuple[Scene, np.ndarray]]:
        """(scene, positions within ``slots``) for each scene among the slots."""
        return [(self.scenes[key], rows)
                for key, rows in group_rows(self.scene_index[np.asarray(slots)])]

    def step(self, slots: np.ndarray, actions: np.ndarray) -> Transition:
        """Apply ``actions`` (int [K], 0..5) in the running ``slots`` (int [K]).

        A slot whose episode ends (``Transition.done``) stops running; ``reset`` starts
        its next one.
        """
        slots = np.asarray(slots, dtype=np.int64)
        actions = np.asarray(actions, dtype=np.int64)
        if len(actions) and (actions.min() < 0 or actions.max() >= NUM_ACTIONS):
            raise ValueError(f"an action outside 0..{NUM_ACTIONS - 1}")
        if not self.running[slots].all():
            raise ValueError("step() on a slot whose episode is not running; reset() it first")
        offset = self._offset[self.scene_index[slots]]
        state = self.state[slots]
        target = self.target[slots]
        now = state + offset
        next_state = self._next_state[now, actions]
        target_visible = self._visible[now, target]
        step = self.steps[slots]
        success = (actions == DONE) & target_visible
        truncated = (actions != DONE) & (step + 1 >= self.max_steps[slots])
        done = (actions == DONE) | truncated
        self.state[slots] = next_state
        self.steps[slots] = step + 1
        self.running[slots[done]] = False
        return Transition(state=state, action=actions, next_state=next_state, step=step,
                          target_detected=self._detected[now, target],
                          target_visible=target_visible,
                          visible_next=self._visible[next_state + offset],
                          success=success, done=done, truncated=truncated)
