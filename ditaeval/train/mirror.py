"""Mirrored training episodes (the "symmetry" lever, ``TrainConfig.mirror_share``).

A mirrored episode is the episode the agent would live in the scene's left-right mirror
image, played on the scene itself. The mirror maps the agent's heading r to -r, so the
mirror world's RotateLeft is the scene's RotateRight and the reverse; MoveAhead, the looks
and Done stay what they are. What MJOLNIR-o reads of a state changes only in the boxes'
horizontal position: a box [x1, x2] of the W-wide frame becomes [W - x2, W - x1], so its
centre column x_c / W of the context matrix becomes 1 - x_c / W (undetected rows stay 0);
the detection vector, the box area and height, the cosine to the target, visibility and
the rewards do not change.

So the policy lives wholly in the mirror world: it reads the mirrored context, its own
action distribution as the previous-action input (a distribution over the mirror world's
actions, so it needs no swap), and its sampled action is swapped before the scene executes
it (``scene_actions``). The log-probabilities, the replay and the losses use the action the
policy chose. The judge, which reads one state and not a path, learns from the state as
it is: a mirrored episode only changes which states it is shown.
"""

from __future__ import annotations

import numpy as np

from ditaeval.world.scene import NUM_ACTIONS, ROTATE_LEFT, ROTATE_RIGHT

CENTRE_X = 1  # the context matrix's column of the box centre's x / frame width
DETECTED = 0  # its column saying the class has a box

# Action index in the mirror world -> the same action in the scene (an involution).
MIRRORED_ACTION = np.arange(NUM_ACTIONS, dtype=np.int64)
MIRRORED_ACTION[[ROTATE_LEFT, ROTATE_RIGHT]] = [ROTATE_RIGHT, ROTATE_LEFT]


def scene_actions(actions: np.ndarray, mirrored: np.ndarray) -> np.ndarray:
    """int64 [B]: what the scene executes for the policy's ``actions`` [B] (the rotations
    swapped in the ``mirrored`` rows, bool [B])."""
    actions = np.asarray(actions, dtype=np.int64)
    return np.where(mirrored, MIRRORED_ACTION[actions], actions)


def mirror_context(context: np.ndarray, mirrored: np.ndarray) -> np.ndarray:
    """The context matrices [B, N, 5] as the ``mirrored`` rows (bool [B]) see them: each
    detected class's box centre x -> 1 - x, the other rows as they are. ``context`` itself
    when no row is mirrored (no copy: the default training's arrays stay what they were),
    else a new array."""
    rows = np.flatnonzero(mirrored)
    if not len(rows):
        return context
    out = np.array(context, dtype=np.float32, copy=True)
    block = out[rows]
    detected = block[:, :, DETECTED] > 0
    block[:, :, CENTRE_X] = np.where(detected, np.float32(1.0) - block[:, :, CENTRE_X], np.float32(0.0))
    out[rows] = block
    return out
