"""What an agent reads of a state, as plain arrays: the observation of ``ditaeval.gym``.

One observation per row (a row: a state of a scene with a target class), a dict of numpy
arrays; for B rows each has a leading batch axis (N classes = ``NUM_CLASSES``, F the
scene's frame-feature width):

- ``target``: int64 [B], the target's class index (``world.classes.CLASSES``);
- ``boxes``: float32 [B, N, 4], row c = [b, x_c / 300, y_c / 300, area / 300^2] of class
  c's box in the 300 x 300 frame (b = 1 where the class is detected, else the row is 0;
  several instances: ``box_rule``, as ``encoding.SceneBoxes``): the detections with boxes
  our policies read (``ObservationEncoder.context`` without its embedding column);
- ``frame``: float32 [B, F], the frame features (only with ``frame=True``);
- ``previous_action``: int64 [B], the action taken at the previous step (index into
  ``ACTIONS``), ``NO_ACTION`` (6) at an episode's first step;
- ``failed``: int64 [B], 1 where that action left the state unchanged (a blocked move, a
  look past its limit: AI2-THOR's ``lastActionSuccess`` false), else 0.

``ObservationBuilder`` makes them from (scene, states, targets, history);
``ObservationSlots`` keeps the history per slot for a batched ``Agent`` (a plug-in that
reads what the gymnasium environment gives, e.g. a policy trained on it).
"""

from __future__ import annotations

import numpy as np

from ditaeval.agents.mjolnir.encoding import BOX_RULES, scene_box_features
from ditaeval.errors import DitaevalError
from ditaeval.world.classes import CLASS_INDEX, NUM_CLASSES
from ditaeval.world.episodes import EpisodeSpec
from ditaeval.world.scene import NUM_ACTIONS, Scene
from ditaeval.world.vector_env import group_rows

NO_ACTION = NUM_ACTIONS  # previous_action at an episode's first step
BOX_COLUMNS = 4
KEYS = ("target", "boxes", "frame", "previous_action", "failed")


class ObservationBuilder:
    """Observations of (scene, state, target) rows (module docstring).

    box_rule: ``largest`` or ``mean`` (the box of a class with several instances); frame:
    whether observations carry the frame features (every scene read must have them).
    """

    def __init__(self, box_rule: str = "largest", frame: bool = True):
        if box_rule not in BOX_RULES:
            raise DitaevalError(f"unknown box rule {box_rule!r}: use one of {', '.join(BOX_RULES)}")
        self.box_rule = box_rule
        self.frame = frame

    @property
    def keys(self) -> tuple[str, ...]:
        """The observation's keys, in ``KEYS`` order."""
        return tuple(key for key in KEYS if key != "frame" or self.frame)

    def frame_dim(self, scene: Scene) -> int:
        """F of the scene (a one-line error where it has no frame features but they are read)."""
        if scene.frame_features is None:
            raise DitaevalError(f"{scene.name} has no frame features (frame_features.hdf5 or "
                                f"resnet18_featuremap.hdf5); observe without them (frame=False)")
        return scene.frame_features.dim

    def observe(self, scene: Scene, states: np.ndarray, targets: np.ndarray, previous_action: np.ndarray,
                failed: np.ndarray) -> dict[str, np.ndarray]:
        """The observations of B rows of one scene: states, targets, previous_action and
        failed int [B] (module docstring); fresh arrays on every call."""
        states = np.asarray(states, dtype=np.int64)
        targets = np.asarray(targets, dtype=np.int64)
        if scene.detected.shape[1] != NUM_CLASSES:
            raise DitaevalError(f"{scene.name} has {scene.detected.shape[1]} classes, observations {NUM_CLASSES}")
        observation = {"target": targets.copy(),
                       "boxes": scene_box_features(scene, self.box_rule).features(states).astype(np.float32)}
        if self.frame:
            self.frame_dim(scene)
            observation["frame"] = scene.frame_features.get(states)
        observation["previous_action"] = np.asarray(previous_action, dtype=np.int64).copy()
        observation["failed"] = np.asarray(failed, dtype=np.int64).copy()
        return {key: observation[key] for key in self.keys}


class ObservationSlots:
    """Per-slot history for a batched agent that reads observations: ``reset`` as the
    agent's, ``observe(slots, states)`` before acting, ``acted(slots, actions)`` after.

    A slot's ``failed`` is whether its state is the one it last acted in (an episode ends
    at Done, so an unchanged state after any other action is a failed one)."""

    def __init__(self, num_slots: int, builder: ObservationBuilder):
        self.builder = builder
        self.scenes: list[Scene | None] = [None] * num_slots
        self.scene_key = np.full(num_slots, -1, dtype=np.int64)  # per scene name, for group_rows
        self._keys: dict[str, int] = {}
        self.targets = np.full(num_slots, -1, dtype=np.int64)
        self.previous_action = np.full(num_slots, NO_ACTION, dtype=np.int64)
        self.last_state = np.full(num_slots, -1, dtype=np.int64)
        self.state = np.full(num_slots, -1, dtype=np.int64)

    def reset(self, slots: np.ndarray, episodes: list[EpisodeSpec], scenes: list[Scene]) -> None:
        """Start ``episodes[i]`` in ``scenes[i]`` in slot ``slots[i]`` (the Agent protocol's reset)."""
        for slot, spec, scene in zip(np.asarray(slots).tolist(), episodes, scenes, strict=True):
            if self.builder.frame:
                self.builder.frame_dim(scene)
            self.scenes[slot] = scene
            self.scene_key[slot] = self._keys.setdefault(scene.name, len(self._keys))
            self.targets[slot] = CLASS_INDEX[spec.target]
        slots = np.asarray(slots, dtype=np.int64)
        self.previous_action[slots] = NO_ACTION
        self.last_state[slots] = -1

    def observe(self, slots: np.ndarray, states: np.ndarray) -> dict[str, np.ndarray]:
        """The observations of the slots at ``states`` (int [B]), batched in the given order."""
        slots = np.asarray(slots, dtype=np.int64)
        states = np.asarray(states, dtype=np.int64)
        failed = (self.previous_action[slots] != NO_ACTION) & (self.last_state[slots] == states)
        self.state[slots] = states
        parts = []
        for _, rows in group_rows(self.scene_key[slots]):
            scene = self.scenes[int(slots[rows[0]])]
            parts.append((rows, self.builder.observe(scene, states[rows], self.targets[slots[rows]],
                                                     self.previous_action[slots[rows]], failed[rows])))
        out = {}
        for key in self.builder.keys:
            first = parts[0][1][key]
            out[key] = np.empty((len(slots), *first.shape[1:]), dtype=first.dtype)
            for rows, observation in parts:
                out[key][rows] = observation[key]
        return out

    def acted(self, slots: np.ndarray, actions: np.ndarray) -> None:
        """Remember the actions the slots took at the states of the last ``observe``."""
        slots = np.asarray(slots, dtype=np.int64)
        self.previous_action[slots] = np.asarray(actions, dtype=np.int64)
        self.last_state[slots] = self.state[slots]
