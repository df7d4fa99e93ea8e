"""The agents driven by MJOLNIR-o alone, behind the batched ``Agent`` protocol (``agents/base.py``).

- ``mjolnir-o``: the policy alone, sampling P_con (decision ``policy``);
- ``mjolnir-o+oracle-stop``: the policy's moves sampled from P_sub, and Done exactly when
  the target is visible (decision ``oracle`` on that Done): the upper bound of any judge.

Policy agents keep, per slot, the LSTM state (h, c) and the previous action
distribution (zeros at episode start, as the original); a policy trained with
``action_feedback`` also reads whether its last action failed, which the agent sees as
the slot's state unchanged since its last step (``previous_action_input``). Each ``act`` runs ONE
batched step (``torch.no_grad``, eval mode): the GCN's detection parts gathered from a
``DetectionPartTable`` (each detection pattern computed once), then ``eval_head``.
Rows are grouped by scene for the encoder. ``use_literal_networks`` switches an agent to
the networks as written (``MjolnirO.forward_reference`` row by row, the judge on every
detected row, nothing kept between steps): the benchmark's batch-1 baseline.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from ditaeval.agents.base import (
    DECISION_INDEX,
    StepResult,
    sample_categorical,
    without_done,
)
from ditaeval.agents.mjolnir.detection_table import DetectionPartTable
from ditaeval.agents.mjolnir.encoding import ObservationEncoder
from ditaeval.agents.mjolnir.networks import MjolnirO, previous_action_input
from ditaeval.errors import DitaevalError
from ditaeval.world.classes import CLASS_INDEX
from ditaeval.world.scene import DONE, Scene
from ditaeval.world.vector_env import group_rows


@contextmanager
def one_thread():
    """Run torch on one thread for the block, then restore the caller's setting.

    With several threads the CPU GEMMs split their work by matrix shape, so a row's
    numbers would depend on the batch it ran in (and a resumed run would log other
    digits than an uninterrupted one). One thread and rows padded to
    ``MIN_INVARIANT_ROWS`` (networks.py) make every episode's log independent of the batch.
    """
    threads = torch.get_num_threads()
    if threads != 1:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if threads != 1:
            torch.set_num_threads(threads)


class PolicyAgent:
    """Shared machinery of the agents driven by MJOLNIR-o; subclasses decide the action."""

    name = "mjolnir-o"

    def __init__(self, num_slots: int, policy: MjolnirO, encoder: ObservationEncoder):
        if encoder.num_classes != policy.config.num_classes:
            raise DitaevalError(f"encoder has {encoder.num_classes} classes, the policy "
                                f"{policy.config.num_classes}")
        self.num_slots = num_slots
        self.policy = policy.eval()
        self.encoder = encoder
        self.device = policy.A.device  # the memory lives where the network does
        self.h, self.c = policy.initial_state(num_slots)
        self.prev_probs = torch.zeros(num_slots, policy.config.num_actions, device=self.device)
        # The state each slot last acted in (-1: none yet this episode), for action_feedback.
        self.last_state = np.full(num_slots, -1, dtype=np.int64)
        self.scenes: list[Scene | None] = [None] * num_slots
        self.detection_parts = DetectionPartTable(policy)
        self.scene_key = np.full(num_slots, -1, dtype=np.int64)  # the table's key of the slot's scene
        self.targets = np.full(num_slots, -1, dtype=np.int64)
        self.literal = False

    def reset(self, slots, episodes, scenes) -> None:
        slots = np.asarray(slots, dtype=np.int64)
        for slot, spec, scene in zip(slots.tolist(), episodes, scenes, strict=True):
            self.scenes[slot] = scene
            self.scene_key[slot] = self.detection_parts.add_scene(scene)
            self.targets[slot] = CLASS_INDEX[spec.target]
        index = torch.from_numpy(slots).to(self.device)
        self.h[index] = 0.0
        self.c[index] = 0.0
        self.prev_probs[index] = 0.0
        self.last_state[slots] = -1

    def use_literal_networks(self) -> None:
        """Run the policy as written (``forward_reference``, one row at a time)."""
        self.literal = True

    def _groups(self, slots: np.ndarray) -> list[tuple[Scene, np.ndarray]]:
        """(scene, positions within ``slots``) for each scene among the slots."""
        return [(self.scenes[slots[rows[0]]], rows) for _, rows in group_rows(self.scene_key[slots])]

    def _policy_step(self, slots: np.ndarray, states: np.ndarray) -> np.ndarray:
        """One batched forward for the rows; updates the slots' memory; P_con float64 [B, 6]."""
        n = self.encoder.num_classes
        context = np.empty((len(slots), n, 5), dtype=np.float32)
        detection = np.empty((len(slots), n), dtype=np.float32) if self.literal else None
        for scene, rows in self._groups(slots):
            context[rows] = self.encoder.context(scene, states[rows], self.targets[slots[rows]])
            if self.literal:
                detection[rows] = self.encoder.detection(scene, states[rows])
        index = torch.from_numpy(slots).to(self.device)
        context_tensor = torch.from_numpy(context).to(self.device)
        memory = (self._previous_input(slots, states, index), (self.h[index], self.c[index]))
        with torch.no_grad(), one_thread():
            if self.literal:
                logits, _, (h, c) = self.policy.forward_reference(
                    torch.from_numpy(detection).to(self.device), context_tensor, *memory)
            else:
                gcn_part = self.detection_parts.scene_parts(self.scene_key[slots], states)
                logits, _, (h, c) = self.policy.eval_head(gcn_part, context_tensor, *memory)
            probs = torch.softmax(logits, dim=1)
        self.h[index] = h
        self.c[index] = c
        self.prev_probs[index] = probs
        return probs.double().cpu().numpy()

    def _previous_input(self, slots: np.ndarray, states: np.ndarray, index: torch.Tensor) -> torch.Tensor:
        """The rows' previous-action input: the last distribution, and with ``action_feedback``
        whether the last action failed (the state is the one the slot last acted in: a
        blocked move or a look past its limit; Done ends the episode). Remembers ``states``."""
        failed = None
        if self.policy.config.action_feedback:
            failed = self.last_state[slots] == states
            self.last_state[slots] = states
        return previous_action_input(self.prev_probs[index], failed)

    def _detected(self, slots: np.ndarray, states: np.ndarray) -> np.ndarray:
        detected = np.empty(len(slots), dtype=bool)
        for scene, rows in self._groups(slots):
            detected[rows] = self.encoder.target_detected(scene, states[rows], self.targets[slots[rows]])
        return detected

    def act(self, slots, states, uniforms) -> StepResult:
        slots = np.asarray(slots, dtype=np.int64)
        states = np.asarray(states, dtype=np.int64)
        probs = self._policy_step(slots, states)
        action = sample_categorical(probs, uniforms[:, 1])
        return StepResult(action=action, p_lambda=probs[:, DONE].copy(), p_d=np.full(len(slots), np.nan),
                          decision=np.full(len(slots), DECISION_INDEX["policy"], dtype=np.int8),
                          policy_action=action.copy())


class OracleStopAgent(PolicyAgent):
    """The policy moves (P_sub, draw u2); Done exactly when the target is visible."""

    name = "mjolnir-o+oracle-stop"

    def act(self, slots, states, uniforms) -> StepResult:
        slots = np.asarray(slots, dtype=np.int64)
        states = np.asarray(states, dtype=np.int64)
        probs = self._policy_step(slots, states)
        visible = np.empty(len(slots), dtype=bool)
        for scene, rows in self._groups(slots):
            visible[rows] = scene.visible_class[states[rows], self.targets[slots[rows]]]
        moves = sample_categorical(without_done(probs), uniforms[:, 2])
        action = np.where(visible, DONE, moves).astype(np.int64)
        decision = np.where(visible, DECISION_INDEX["oracle"], DECISION_INDEX["policy"]).astype(np.int8)
        return StepResult(action=action, p_lambda=probs[:, DONE].copy(), p_d=np.full(len(slots), np.nan),
                          decision=decision, policy_action=sample_categorical(probs, uniforms[:, 1]))


def as_policy(policy, box_rule: str | None):
    """(model, encoder) from a loaded network, a PolicyCheckpoint or a checkpoint path."""
    from ditaeval.agents.mjolnir.checkpoint import PolicyCheckpoint, load_policy

    if isinstance(policy, str | Path):
        policy = load_policy(policy)
    if isinstance(policy, PolicyCheckpoint):
        model, rule = policy.model, box_rule or policy.box_rule
    elif isinstance(policy, MjolnirO):
        model, rule = policy, box_rule or "largest"
    else:
        raise DitaevalError("this agent needs a policy checkpoint (--policy PATH)")
    return model, ObservationEncoder(model.all_glove.cpu().numpy(), rule)
