"""What every ablation shares about its episodes: ``SweepSetup`` (per scene, seeds, the
scenes of each split, batch, bootstrap) and ``SweepEpisodes`` (the world and the episode
specs of each split, sampled once, and their fingerprint for ``sweep.json``), and the
checkpoints' hashes.

An ablation is a set of *cells* (one setting each) evaluated on the same episode specs,
so the comparisons are paired: the same episode, with the same random stream, under each
setting. Its parts: ``sweep_values.py`` (the values swept), ``cells.py`` (the resumable
cells of an ablation folder), ``paired_tables.py`` (the paired table against a reference
setting), ``sweep_figures.py``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ditaeval.agents.registry import check_frame_features
from ditaeval.errors import DitaevalError
from ditaeval.evaluate.engines import LOCAL, Engine
from ditaeval.evaluate.rollout import evaluate_episodes
from ditaeval.io import (
    sha256_bytes,
    sha256_file,
)
from ditaeval.world.build import build_missing
from ditaeval.world.episodes import sample_episodes
from ditaeval.world.source import World


@dataclass(frozen=True)
class SweepSetup:
    """World, episodes and statistics shared by every ablation (paired by construction).

    train_scenes / val_scenes / test_scenes: None = every scene of that split of the world.
    """

    per_scene: int = 25
    seed: int = 0
    data_dir: str | None = None
    world_seed: int = 0
    val_scenes: tuple[str, ...] | None = None
    test_scenes: tuple[str, ...] | None = None
    train_scenes: tuple[str, ...] | None = None
    batch_size: int = 256
    bootstrap_resamples: int = 2000
    bootstrap_seed: int = 0
    engine: Engine = LOCAL  # where the cells run; not part of what they are (sweep.json)


class SweepEpisodes:
    """The world of a sweep and the episode specs of each of its splits, sampled once."""

    def __init__(self, setup: SweepSetup, splits: tuple[str, ...], cache_dir: Path | None,
                 frame_features: bool):
        self.setup = setup
        self.world = World.open(setup.data_dir, cache_dir, setup.world_seed)
        self.names: dict[str, list[str]] = {}
        self.specs = {}
        for split in splits:
            names = self.scene_names(split, frame_features)
            self.names[split] = names
            self.specs[split] = sample_episodes(self.world, names, setup.per_scene, setup.seed)

    def scene_names(self, split: str, frame_features: bool) -> list[str]:
        """The scenes standing for ``split`` (the --SPLIT-scenes option, else the split)."""
        scenes = {"train": self.setup.train_scenes, "val": self.setup.val_scenes,
                  "test": self.setup.test_scenes}[split]
        if scenes:
            names = self.world.scene_names(None, list(scenes))
        else:
            try:
                names = self.world.scene_names(split)
            except DitaevalError:
                raise DitaevalError(f"{self.world.describe_short()} holds no scene of the {split} "
                                    f"split; name the scenes to use with --{split}-scenes") from None
        build_missing(self.world, names)  # on every core, before the first load
        if frame_features:
            check_frame_features("dita", self.world, names)
        return names

    def fingerprint(self) -> dict:
        """What the episodes are made of (for ``sweep.json``)."""
        every = sorted({name for names in self.names.values() for name in names})
        world = {k: v for k, v in self.world.describe(every).items() if k != "path"}
        hashes = {split: sha256_bytes("\n".join(json.dumps(s.to_json(), sort_keys=True)
                                                for s in specs).encode())
                  for split, specs in self.specs.items()}
        return {"world": world, "episode_specs_sha256": hashes,
                "per_scene": self.setup.per_scene, "seed": self.setup.seed}

    def evaluate(self, split: str, agent_factory: Callable[[int], object],
                 on_record: Callable[[dict], None]) -> list[dict]:
        """The records of ``split``'s episodes under the agent ``agent_factory(slots)``."""
        specs = self.specs[split]
        slots = max(1, min(self.setup.batch_size, len(specs)))
        return evaluate_episodes(self.world, specs, agent_factory(slots), slots, on_record)


def checkpoint_hashes(checkpoints: dict[str, Path]) -> dict[str, str]:
    """kind -> sha256 of each checkpoint file (for ``sweep.json``)."""
    return {kind: sha256_file(path) for kind, path in sorted(checkpoints.items())}
