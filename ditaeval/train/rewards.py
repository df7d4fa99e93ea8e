"""Training rewards (docs/ORIGINAL.md, Rewards), batched over B episodes.

Per step: the step penalty (-0.01); a Done where the target is visible earns the success
reward on top (+5, so 4.99). MJOLNIR's parent shaping: the first time in an episode that a
parent class of the target becomes visible, that step earns the parent's probability
instead of the step penalty (several new parents at once: the largest probability).
Parents are matched by exact class index; the original's substring test (parent
"Toilet" matching "ToiletPaper") is a bug we do not copy. DITA's episode shaping, where
configured: -0.03 when the action leaves the state unchanged (a blocked move, or Done),
and +1e-4 x the change of the target's box area in pixels (potential-based: a shrinking
box costs what a growing box earns, so circling cannot farm it). The blocked-move penalty,
where configured (the "cost" lever, default 0): added to a step whose MoveAhead left the
state unchanged, so walking into an obstacle costs more than the step penalty alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ditaeval.world.classes import CLASS_INDEX, NUM_CLASSES
from ditaeval.world.scene import DONE, FRAME_SIZE, MOVE_AHEAD

STILL_PENALTY = -0.03  # DITA: the state did not change
AREA_GAIN = 1e-4  # DITA: per pixel of target box growth


@dataclass(frozen=True)
class RewardConfig:
    step_penalty: float = -0.01
    success_reward: float = 5.0
    parent_shaping: bool = True
    dita_shaping: bool = False
    blocked_move_penalty: float = 0.0  # <= 0; 0: a blocked MoveAhead costs the step penalty only


def blocked_moves(actions: np.ndarray, states: np.ndarray, next_states: np.ndarray) -> np.ndarray:
    """bool [B]: the action was MoveAhead and the state did not change (an obstacle)."""
    return (np.asarray(actions) == MOVE_AHEAD) & (np.asarray(next_states) == np.asarray(states))


def parent_vector(parents: dict[str, float], num_classes: int = NUM_CLASSES) -> np.ndarray:
    """float32 [N]: a target's parent probabilities by exact class name (0 elsewhere).

    ``parents``: parent class name -> probability (one target's entry of a c2p table).
    Names that are not classes are ignored.
    """
    out = np.zeros(num_classes, dtype=np.float32)
    for name, probability in parents.items():
        index = CLASS_INDEX.get(name)
        if index is not None and index < num_classes:
            out[index] = float(probability)
    return out


def step_rewards(actions: np.ndarray, states: np.ndarray, next_states: np.ndarray,
                 success: np.ndarray, visible_next: np.ndarray, parent_probs: np.ndarray,
                 seen_parents: np.ndarray, config: RewardConfig,
                 target_area: np.ndarray | None = None,
                 next_target_area: np.ndarray | None = None) -> np.ndarray:
    """Rewards of one step for B episodes; updates ``seen_parents`` in place.

    actions, states, next_states: int [B]; success: bool [B] (Done with the target
    visible); visible_next: bool [B, N] classes visible after the action; parent_probs:
    float [B, N] the target's parent probabilities; seen_parents: bool [B, N] parents
    already seen this episode (updated); target_area, next_target_area: float [B] the
    target's box area as a share of the frame (context column 3) before and after, only
    needed with DITA shaping. Returns float32 [B].
    """
    actions = np.asarray(actions)
    rewards = np.full(len(actions), config.step_penalty, dtype=np.float64)
    if config.parent_shaping:
        is_parent = parent_probs > 0
        new = visible_next & is_parent & ~seen_parents & (actions != DONE)[:, None]
        shaped = np.where(new, parent_probs, -np.inf).max(axis=1)
        has_new = new.any(axis=1)
        rewards[has_new] = shaped[has_new]
        seen_parents |= visible_next & is_parent & (actions != DONE)[:, None]
    rewards[np.asarray(success, dtype=bool)] += config.success_reward
    if config.dita_shaping:
        rewards[np.asarray(next_states) == np.asarray(states)] += STILL_PENALTY
        growth = (np.asarray(next_target_area) - np.asarray(target_area)) * FRAME_SIZE * FRAME_SIZE
        rewards += AREA_GAIN * growth
    if config.blocked_move_penalty:  # only when set: the default adds nothing, not even a 0.0
        rewards[blocked_moves(actions, states, next_states)] += config.blocked_move_penalty
    return rewards.astype(np.float32)
