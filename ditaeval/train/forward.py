"""The policy's forward pass as the trainer runs it, and the batch's observations.

``PolicyForward`` is ``MjolnirO.forward`` when every weight trains; with the GCN frozen
(``train_gcn = False``) the GCN's detection part depends on the detection pattern alone
and is read from a per-scene table computed once.
"""

from __future__ import annotations

import numpy as np
import torch

from ditaeval.agents.encoding import ObservationEncoder
from ditaeval.agents.networks import MjolnirO
from ditaeval.world.scene import Scene

Groups = list[tuple[Scene, np.ndarray]]  # (scene, rows in it) for the rows of a batch


class PolicyForward:
    """The policy's forward for B rows, fast for training.

    With ``train_gcn`` it is ``MjolnirO.forward`` (unique detection rows computed once).
    Without, the frozen GCN's detection part is read from a per-scene table computed once
    (each scene's sorted unique patterns, in fixed chunks: the values do not depend on
    the order scenes are visited, so a resumed run computes the same numbers).
    """

    CHUNK = 256

    def __init__(self, policy: MjolnirO, train_gcn: bool, device: torch.device):
        self.policy = policy
        self.train_gcn = train_gcn
        self.device = device
        self._tables: dict[str, tuple[np.ndarray, torch.Tensor]] = {}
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

    def detection_part(self, groups: Groups, states: np.ndarray) -> torch.Tensor:
        out = torch.empty(len(states), self.policy.config.num_classes, device=self.device)
        for scene, rows in groups:
            pattern_of_state, table = self._table(scene)
            index = torch.from_numpy(pattern_of_state[states[rows]]).to(self.device)
            out[torch.from_numpy(rows).to(self.device)] = table[index]
        return out

    def __call__(self, groups: Groups, states, detection, context, prev_probs, hidden):
        if self.train_gcn:
            return self.policy(detection, context, prev_probs, hidden)
        return self.policy.head(self.detection_part(groups, states), context, prev_probs, hidden)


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
