"""The frame-map baselines' forward pass as the trainer runs it (``PolicyForward``'s
counterpart for Target-driven VN, Scene Prior and MJOLNIR-r; SAVN: ``savn_training.py``).

The network's row inputs (frame map, target embedding, detections, context) are read
from (scene, state, target) by ``agents.baselines.agent.BaselineInputs``, the same reader
evaluation uses, so a trained network sees in training what it sees when evaluated.
"""

from __future__ import annotations

import numpy as np
import torch

from ditaeval.agents.baselines.agent import BaselineInputs, network_step
from ditaeval.agents.baselines.networks import TargetDrivenVN
from ditaeval.train.forward import NoColumnState
from ditaeval.world.vector_env import group_rows


class BaselineForward(NoColumnState):
    """Collection steps and the rollout's replay of a baseline network.

    ``step`` takes the trainer's arguments (the MJOLNIR-o encoder's detection and context
    are ignored: the network's own inputs are read by ``inputs``)."""

    def __init__(self, model: TargetDrivenVN, inputs: BaselineInputs, device: torch.device,
                 gcn_dtype: torch.dtype = torch.float32):
        self.policy = model
        self.inputs = inputs
        self.device = device
        self.gcn_dtype = gcn_dtype
        if hasattr(model, "gcn_dtype"):
            model.gcn_dtype = gcn_dtype

    def end_step(self, done: np.ndarray) -> None:
        """After the environment's step (``done`` bool [R]): nothing to do here (SAVN adapts)."""

    def new_weights(self) -> None:
        """Nothing is kept between updates."""

    def _rows(self, groups, states: np.ndarray, targets: np.ndarray) -> tuple[torch.Tensor, ...]:
        return tuple(None if x is None else x.to(self.device) for x in self.inputs.rows(groups, states, targets))

    def step(self, groups, states, targets, detection, context, prev_probs, hidden):
        """logits [R, 6], value [R, 1], (h, c) of one step of R rows."""
        return network_step(self.policy, self._rows(groups, states, targets), prev_probs, hidden)

    def replay(self, rollout, columns: np.ndarray, scenes) -> tuple[torch.Tensor, torch.Tensor]:
        """logits [T, b, 6] and values [T, b] of the rollout's columns (int [b]) under the
        current weights, with gradients (``TargetDrivenVN.over_rollout``)."""
        steps, width = len(rollout.actions), len(columns)
        index = torch.from_numpy(columns).to(self.device)
        scene_index = np.stack(rollout.scene_index)[:, columns].reshape(-1)
        states = np.stack(rollout.states)[:, columns].reshape(-1)
        targets = np.stack(rollout.targets)[:, columns].reshape(-1)
        groups = [(scenes[key], rows) for key, rows in group_rows(scene_index)]
        prev_probs = torch.stack(rollout.prev_probs)[:, index].reshape(steps * width, -1)
        keep = torch.from_numpy(~np.stack(rollout.dones)[:, columns]).to(self.device, torch.float32)
        rows = (*self._rows(groups, states, targets), prev_probs)
        return self.policy.over_rollout(rows, steps, (rollout.h0[index], rollout.c0[index]), keep)
