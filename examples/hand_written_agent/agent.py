"""A hand-written agent: ``ditaeval run --agent examples.hand_written_agent.agent:make_agent``.

It reads what the gymnasium environment observes (``ditaeval.agents.observations``): the
target's box in the current frame and whether the last action failed. Target out of view:
turn right, or (the episode's own draw, u1 < 0.3) step ahead; in view: turn to face it,
walk to it, Done once its box covers ``stop_area`` of the frame (``--agent-option``).
"""

from __future__ import annotations

import numpy as np

from ditaeval.agents.base import DECISION_INDEX, StepResult
from ditaeval.agents.observations import ObservationBuilder, ObservationSlots
from ditaeval.world.scene import DONE, MOVE_AHEAD, ROTATE_LEFT, ROTATE_RIGHT


class ScanAndApproach:
    """The batched Agent protocol (ditaeval.agents.base): name, reset, act."""

    name = "scan-and-approach"

    def __init__(self, num_slots: int, stop_area: float):
        self.stop_area = stop_area
        self.memory = ObservationSlots(num_slots, ObservationBuilder("largest", frame=False))

    def reset(self, slots, episodes, scenes) -> None:
        self.memory.reset(slots, episodes, scenes)

    def act(self, slots, states, uniforms) -> StepResult:
        seen = self.memory.observe(slots, states)
        box = seen["boxes"][np.arange(len(slots)), seen["target"]]  # [B, 4]: detected, x, y, area
        blocked = seen["failed"] == 1
        wander = np.where(blocked, ROTATE_LEFT, np.where(uniforms[:, 1] < 0.3, MOVE_AHEAD, ROTATE_RIGHT))
        face = np.where(box[:, 1] < 0.35, ROTATE_LEFT, np.where(box[:, 1] > 0.65, ROTATE_RIGHT, MOVE_AHEAD))
        face = np.where(blocked & (face == MOVE_AHEAD), ROTATE_LEFT, face)
        action = np.where(box[:, 0] == 0, wander, np.where(box[:, 3] >= self.stop_area, DONE, face))
        self.memory.acted(slots, action)
        none = np.full(len(slots), np.nan)  # no probabilities: a scripted policy
        return StepResult(action=action.astype(np.int64), p_lambda=none, p_d=none.copy(),
                          decision=np.full(len(slots), DECISION_INDEX["policy"], dtype=np.int8),
                          policy_action=action.astype(np.int64))


def make_agent(num_slots, checkpoints, threshold, device, options) -> ScanAndApproach:
    """The plug-in factory (docs/PLUGINS.md); ``--agent-option stop_area=0.02``."""
    return ScanAndApproach(num_slots, float(options.get("stop_area", 0.02)))
