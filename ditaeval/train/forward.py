"""The policy's forward pass as the trainer runs it, and the batch's observations.

``PolicyForward`` is ``MjolnirO.forward`` when every weight trains; with the GCN frozen
(``train_gcn = False``) the GCN's detection part depends on the detection pattern alone
and is read from a per-scene table computed once.
"""

from __future__ import annotations

import numpy as np
import torch

from ditaeval.agents.mjolnir.encoding import ObservationEncoder
from ditaeval.agents.mjolnir.networks import MjolnirO
from ditaeval.world.scene import Scene
from ditaeval.world.vector_env import group_rows

Groups = list[tuple[Scene, np.ndarray]]  # (scene, rows in it) for the rows of a batch


class NoColumnState:
    """The process-splitting protocol of a forward that keeps nothing per column (the
    environment's episodes): ``distributed`` cuts and joins ``SavnForward``'s episode
    adaptations through the same three calls."""

    def block(self, first: int, end: int):
        """This forward for the columns [first, end) of a process: itself."""
        return self

    def cpu_state(self) -> None:
        """No per-column state to gather."""

    def joined(self, states: list):
        """This forward for every process's columns: itself."""
        return self


class PolicyForward(NoColumnState):
    """The policy's forward for R rows, fast for training.

    ``gcn_part`` is the GCN's detection-only term [R, N]: with ``train_gcn`` computed by
    ``MjolnirO.detection_part`` once per unique detection row (the gradient of a repeated
    row is the sum over its rows, as autograd's indexing gives); without, read from a
    per-scene table computed once (each scene's sorted unique patterns, in fixed chunks:
    the values do not depend on the order scenes are visited, so a resumed run computes
    the same numbers). ``step`` then runs ``MjolnirO.head``.
    """

    CHUNK = 256

    def __init__(self, policy: MjolnirO, train_gcn: bool, device: torch.device,
                 gcn_dtype: torch.dtype = torch.float32):
        self.policy = policy
        self.train_gcn = train_gcn
        self.device = device
        self.gcn_dtype = gcn_dtype
        self._tables: dict[str, tuple[np.ndarray, torch.Tensor]] = {}
        self._collected: dict[bytes, torch.Tensor] = {}  # this rollout's patterns (no gradient)
        if not train_gcn:
            for parameter in (policy.A, policy.W0.weight, policy.W1.weight, policy.W2.weight,
                              policy.W3.weight):
                parameter.requires_grad_(False)

    def _table(self, scene: Scene) -> tuple[np.ndarray, torch.Tensor]:
        if scene.name not in self._tables:
            patterns, pattern_of_state = np.unique(scene.detected, axis=0, return_inverse=True)
            parts = []
            with torch.no_grad():
                for low in range(0, len(patterns), self.CHUNK):
                    chunk = torch.from_numpy(patterns[low:low + self.CHUNK].astype(np.float32))
                    parts.append(self.policy.detection_part(chunk.to(self.device)))
            self._tables[scene.name] = (pattern_of_state.reshape(-1).astype(np.int64),
                                        torch.cat(parts))
        return self._tables[scene.name]

    def gcn_part(self, groups: Groups, states: np.ndarray, detection: torch.Tensor) -> torch.Tensor:
        """float32 [R, N] for R rows: ``groups`` (scene, rows) and ``states`` [R] name the
        rows' states (frozen table), ``detection`` [R, N] their detection vectors."""
        if self.train_gcn and torch.is_grad_enabled():
            patterns, inverse = torch.unique(detection.detach(), dim=0, return_inverse=True)
            return self.policy.training_detection_part(patterns, self.gcn_dtype)[inverse]
        if self.train_gcn:
            return self._collected_part(detection)
        out = torch.empty(len(states), self.policy.config.num_classes, device=self.device)
        for scene, rows in groups:
            pattern_of_state, table = self._table(scene)
            index = torch.from_numpy(pattern_of_state[states[rows]]).to(self.device)
            out[torch.from_numpy(rows).to(self.device)] = table[index]
        return out

    def end_step(self, done: np.ndarray) -> None:
        """After the environment's step (``done`` bool [R]): nothing to do here (SAVN adapts)."""

    def new_weights(self) -> None:
        """Forget the patterns computed with the previous weights (call after an update)."""
        self._collected = {}

    def _collected_part(self, detection: torch.Tensor) -> torch.Tensor:
        """Without gradients, while the weights stay fixed (a rollout's collection): each
        detection pattern is computed once and reused across the rollout's steps."""
        keys = [row.tobytes() for row in detection.cpu().numpy()]
        missing = list(dict.fromkeys(k for k in keys if k not in self._collected))
        if missing:
            rows = torch.from_numpy(np.frombuffer(b"".join(missing), dtype=np.float32)
                                    .reshape(len(missing), -1).copy()).to(self.device)
            for key, part in zip(missing, self.policy.training_detection_part(rows, self.gcn_dtype),
                                 strict=True):
                self._collected[key] = part
        return torch.stack([self._collected[k] for k in keys])

    def step(self, groups: Groups, states, targets, detection, context, prev_probs, hidden):
        """logits [R, 6], value [R, 1], (h, c) of one step of R rows (``MjolnirO.head``; the
        targets are in the context already)."""
        return self.policy.head(self.gcn_part(groups, states, detection), context, prev_probs, hidden)

    def replay(self, rollout, columns: np.ndarray, scenes) -> tuple[torch.Tensor, torch.Tensor]:
        """The rollout's steps for the episodes ``columns`` (int [b]) under the current
        weights, with gradients: logits [T, b, 6] and values [T, b].

        The GCN's detection part of all T x b rows is computed at once (each unique
        detection row once), and so are the LSTM's input gates; only its recurrence runs
        step by step from the rollout's memory, reset where an episode ended, on the
        recorded previous action distributions (``MjolnirO.head_over_rollout``).
        """
        steps, width = len(rollout.actions), len(columns)
        index = torch.from_numpy(columns).to(self.device)
        scene_index = np.stack(rollout.scene_index)[:, columns].reshape(-1)
        states = np.stack(rollout.states)[:, columns].reshape(-1)
        detection = torch.stack(rollout.detection)[:, index].reshape(steps * width, -1)
        groups = [(scenes[key], rows) for key, rows in group_rows(scene_index)]
        gcn_part = self.gcn_part(groups, states, detection).reshape(steps, width, -1)
        keep = torch.from_numpy(~np.stack(rollout.dones)[:, columns]).to(self.device, torch.float32)
        return self.policy.head_over_rollout(
            gcn_part, torch.stack(rollout.context)[:, index], torch.stack(rollout.prev_probs)[:, index],
            (rollout.h0[index], rollout.c0[index]), keep)


def encode(encoder: ObservationEncoder, groups: Groups, states: np.ndarray, targets: np.ndarray):
    """detection [B, N], context [B, N, 5] (numpy float32), target detected bool [B]."""
    b = len(states)
    detection = np.empty((b, encoder.num_classes), dtype=np.float32)
    context = np.empty((b, encoder.num_classes, 5), dtype=np.float32)
    detected = np.empty(b, dtype=bool)
    for scene, rows in groups:
        detection[rows] = encoder.detection(scene, states[rows])
        context[rows] = encoder.context(scene, states[rows], targets[rows])
        detected[rows] = encoder.target_detected(scene, states[rows], targets[rows])
    return detection, context, detected
