"""The training episodes: B workers' episodes on a ``VectorEnv``, sampled as the original.

A new episode takes a random training scene, a random target among the room's targets
present in the scene, and a random horizon-0 start from which the target is reachable
and not yet visible; it ends with Done or after ``max_steps`` actions. Beside the
environment each row keeps what the rewards need: its return so far, the target's
parent probabilities and the parents already seen.
"""

from __future__ import annotations

import numpy as np
import torch

from ditaeval.errors import DitaevalError
from ditaeval.train.rewards import parent_vector
from ditaeval.world.classes import CLASS_INDEX, NUM_CLASSES, room_of
from ditaeval.world.episodes import scene_targets, valid_starts
from ditaeval.world.scene import Scene
from ditaeval.world.vector_env import VectorEnv


def parent_table(prior, scenes: list[Scene]) -> dict[tuple[str, int], np.ndarray]:
    """(room, target class) -> float32 [N] parent probabilities (exact class match)."""
    table = {}
    for scene in scenes:
        for target in scene_targets(scene):
            key = (scene.room, CLASS_INDEX[target])
            if key not in table:
                table[key] = parent_vector(prior.c2p.get(scene.room, {}).get(target, {}))
    return table


def limit_per_room(names: list[str], per_room: int | None) -> list[str]:
    """The first ``per_room`` scenes of each room type (all when None), order kept."""
    if per_room is None:
        return names
    taken: dict[str, int] = {}
    kept = []
    for name in names:
        room = room_of(name)
        if taken.get(room, 0) < per_room:
            taken[room] = taken.get(room, 0) + 1
            kept.append(name)
    return kept


class TrainingEpisodes:
    """``num_envs`` running training episodes over ``scenes`` (the workers)."""

    ENV_FIELDS = ("scene_index", "state", "target", "steps", "max_steps", "running")
    OWN_FIELDS = ("returns", "seen_parents", "parent_probs")

    def __init__(self, scenes: list[Scene], parents: dict[tuple[str, int], np.ndarray],
                 num_envs: int, max_steps: int):
        self.env = VectorEnv(scenes, num_envs)
        self.parents = parents
        self.max_steps = max_steps
        self.targets_of = [np.array([CLASS_INDEX[t] for t in scene_targets(s)], dtype=np.int64)
                           for s in scenes]
        for scene, targets in zip(scenes, self.targets_of, strict=True):
            if not len(targets):
                raise DitaevalError(f"training scene {scene.name} has no reachable target")
        self.returns = np.zeros(num_envs, dtype=np.float64)
        self.seen_parents = np.zeros((num_envs, NUM_CLASSES), dtype=bool)
        self.parent_probs = np.zeros((num_envs, NUM_CLASSES), dtype=np.float32)

    @property
    def rows(self) -> np.ndarray:
        """Every row, int64 [B] (all rows run at every step)."""
        return np.arange(self.env.num_envs)

    def action_uniforms(self, rng: np.random.Generator) -> np.ndarray:
        """float64 [B]: one step's draws for sampling the rows' actions."""
        return rng.random(self.env.num_envs)

    def start(self, rows: np.ndarray, rng: np.random.Generator) -> None:
        """New episodes in ``rows`` (ascending; three draws each, in row order)."""
        for row in np.asarray(rows).tolist():
            self.begin(row, *self.draw_episode(rng))

    def draw_episode(self, rng: np.random.Generator) -> tuple[int, int, int]:
        """A new episode's scene index, target class and start state (three draws)."""
        scene_index = int(rng.integers(len(self.env.scenes)))
        targets = self.targets_of[scene_index]
        target = int(targets[int(rng.integers(len(targets)))])
        starts = valid_starts(self.env.scenes[scene_index], target)
        return scene_index, target, int(starts[int(rng.integers(len(starts)))])

    def begin(self, row: int, scene_index: int, target: int, start: int) -> None:
        """Start the drawn episode in ``row``, with its return and parents reset."""
        self.env.reset(np.array([row]), scene_index, start, target, self.max_steps)
        self.returns[row] = 0.0
        self.seen_parents[row] = False
        self.parent_probs[row] = self.parents[(self.env.scenes[scene_index].room, target)]

    def state_dict(self) -> dict:
        arrays = {name: getattr(self.env, name) for name in self.ENV_FIELDS}
        arrays.update({name: getattr(self, name) for name in self.OWN_FIELDS})
        return {name: torch.from_numpy(np.array(value)) for name, value in arrays.items()}

    def load_state_dict(self, state: dict) -> None:
        for name in self.ENV_FIELDS:
            setattr(self.env, name, state[name].numpy().copy())
        for name in self.OWN_FIELDS:
            setattr(self, name, state[name].numpy().copy())
