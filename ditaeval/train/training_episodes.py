"""The training episodes: B workers' episodes on a ``VectorEnv``, sampled as the original.

A new episode takes a random training scene, a random target among the room's targets
present in the scene, and a random horizon-0 start from which the target is reachable
and not yet visible; it ends with Done or after ``EpisodeRules.max_steps`` actions. Two
navigation levers change how an episode is drawn (``EpisodeRules``): with
``long_horizon_share`` an episode may run to its room's evaluation step limit instead, and
with ``mirror_share`` it may be seen mirrored (``train/mirror.py``); each draws one more
uniform per episode only when set, so without them the draws are those of before. Beside
the environment each row keeps what the rewards need: its return so far, the target's
parent probabilities and the parents already seen, and whether its episode is mirrored.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ditaeval.errors import DitaevalError
from ditaeval.train.config import TrainConfig
from ditaeval.train.rewards import parent_vector
from ditaeval.world.classes import CLASS_INDEX, NUM_CLASSES, max_steps_for, room_of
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


@dataclass(frozen=True)
class EpisodeRules:
    """How a training episode is drawn beyond its scene, target and start.

    max_steps:          the step limit of an ordinary episode (``max_episode_steps``)
    long_horizon_share: the share of episodes whose limit is their room's evaluation limit
                        (``max_steps_for``), the test episodes' horizon
    mirror_share:       the share of episodes seen mirrored (``train/mirror.py``)
    """

    max_steps: int
    long_horizon_share: float = 0.0
    mirror_share: float = 0.0

    @classmethod
    def of(cls, config: TrainConfig) -> EpisodeRules:
        """The rules of a ``TrainConfig``."""
        return cls(config.max_episode_steps, config.long_horizon_share, config.mirror_share)


class TrainingEpisodes:
    """``num_envs`` running training episodes over ``scenes`` (the workers), drawn by ``rules``."""

    ENV_FIELDS = ("scene_index", "state", "target", "steps", "max_steps", "running")
    OWN_FIELDS = ("returns", "seen_parents", "parent_probs", "mirrored")
    # Resume states written before the mirror lever have no "mirrored": no row is mirrored.
    NEWER_FIELDS = ("mirrored",)

    def __init__(self, scenes: list[Scene], parents: dict[tuple[str, int], np.ndarray],
                 num_envs: int, rules: EpisodeRules):
        self.env = VectorEnv(scenes, num_envs)
        self.parents = parents
        self.rules = rules
        self.targets_of = [np.array([CLASS_INDEX[t] for t in scene_targets(s)], dtype=np.int64)
                           for s in scenes]
        for scene, targets in zip(scenes, self.targets_of, strict=True):
            if not len(targets):
                raise DitaevalError(f"training scene {scene.name} has no reachable target")
        self.returns = np.zeros(num_envs, dtype=np.float64)
        self.seen_parents = np.zeros((num_envs, NUM_CLASSES), dtype=bool)
        self.parent_probs = np.zeros((num_envs, NUM_CLASSES), dtype=np.float32)
        self.mirrored = np.zeros(num_envs, dtype=bool)

    @property
    def rows(self) -> np.ndarray:
        """Every row, int64 [B] (all rows run at every step)."""
        return np.arange(self.env.num_envs)

    def action_uniforms(self, rng: np.random.Generator) -> np.ndarray:
        """float64 [B]: one step's draws for sampling the rows' actions."""
        return rng.random(self.env.num_envs)

    def start(self, rows: np.ndarray, rng: np.random.Generator) -> None:
        """New episodes in ``rows`` (ascending; three draws each, in row order, plus one per
        lever that is set)."""
        for row in np.asarray(rows).tolist():
            self.begin(row, *self.draw_episode(rng))

    def draw_episode(self, rng: np.random.Generator) -> tuple[int, int, int, bool, bool]:
        """A new episode's scene index, target class, start state (three draws), whether it
        runs to the long horizon and whether it is mirrored (a draw each, only where its
        share is set: without the levers the generator advances as it always did)."""
        scene_index = int(rng.integers(len(self.env.scenes)))
        targets = self.targets_of[scene_index]
        target = int(targets[int(rng.integers(len(targets)))])
        starts = valid_starts(self.env.scenes[scene_index], target)
        start = int(starts[int(rng.integers(len(starts)))])
        long = bool(rng.random() < self.rules.long_horizon_share) if self.rules.long_horizon_share else False
        mirrored = bool(rng.random() < self.rules.mirror_share) if self.rules.mirror_share else False
        return scene_index, target, start, long, mirrored

    def step_limit(self, scene_index: int, long: bool) -> int:
        """The step limit of an episode in the scene: its room's evaluation limit when ``long``."""
        return max_steps_for(self.env.scenes[scene_index].room) if long else self.rules.max_steps

    def begin(self, row: int, scene_index: int, target: int, start: int, long: bool = False,
              mirrored: bool = False) -> None:
        """Start the drawn episode in ``row``, with its return and parents reset."""
        self.env.reset(np.array([row]), scene_index, start, target, self.step_limit(scene_index, long))
        self.returns[row] = 0.0
        self.seen_parents[row] = False
        self.parent_probs[row] = self.parents[(self.env.scenes[scene_index].room, target)]
        self.mirrored[row] = mirrored

    def state_dict(self) -> dict:
        arrays = {name: getattr(self.env, name) for name in self.ENV_FIELDS}
        arrays.update({name: getattr(self, name) for name in self.OWN_FIELDS})
        return {name: torch.from_numpy(np.array(value)) for name, value in arrays.items()}

    def load_state_dict(self, state: dict) -> None:
        for name in self.ENV_FIELDS:
            setattr(self.env, name, state[name].numpy().copy())
        for name in self.OWN_FIELDS:
            if name in self.NEWER_FIELDS and name not in state:
                setattr(self, name, np.zeros_like(getattr(self, name)))
                continue
            setattr(self, name, state[name].numpy().copy())
