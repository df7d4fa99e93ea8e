"""Where scenes come from: the built-in world (default) or a folder of offline data.

``World.open(data_dir=None)`` is the one entry point of every command. Both kinds yield
scene folders in the offline format and load them through the same reader and cache.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ditaeval.cliutil import check_seed
from ditaeval.errors import DitaevalError
from ditaeval.io import sha256_bytes
from ditaeval.world.cache import load_scene, resolve_cache_dir
from ditaeval.world.classes import scene_number, split_scene_names
from ditaeval.world.scene import Scene

DEFAULT_WORLD_SEED = 0


@dataclass(frozen=True)
class GlobalFiles:
    """Optional files of the full offline download (paths or None)."""

    glove: Path | None = None  # thor_glove/glove_thorv1_300.hdf5
    adjacency: Path | None = None  # gcn/adjmat.dat
    c2p: Path | None = None  # c2p_prob.json


class World:
    """A set of scenes. ``kind`` is ``"builtin"`` or ``"offline"``."""

    def __init__(self, kind: str, root: Path, cache_dir: Path, world_seed: int | None = None):
        self.kind = kind
        self.root = root
        self.cache_dir = cache_dir
        self.world_seed = world_seed
        self._scenes: dict[str, Scene] = {}

    def __getstate__(self):
        """Pickled without its loaded scenes (a Ray worker reloads them from the cache)."""
        return {key: value for key, value in self.__dict__.items() if key != "_scenes"} | {"_scenes": {}}

    @classmethod
    def open(cls, data_dir: str | os.PathLike | None = None, cache_dir: str | os.PathLike | None = None,
             world_seed: int = DEFAULT_WORLD_SEED) -> World:
        cache = resolve_cache_dir(cache_dir)
        if data_dir is None:
            check_seed(world_seed, "--world-seed")
            from ditaeval.world.builtin import GENERATOR_VERSION

            root = cache / "builtin" / f"v{GENERATOR_VERSION}-seed{world_seed}"
            return cls("builtin", root, cache, world_seed)
        root = Path(data_dir)
        if not root.is_dir():
            raise DitaevalError(f"{root}: no such data folder; point --data-dir at a thor_v1_offline_data folder")
        if (root / "graph.json").is_file():  # a single scene folder was given
            raise DitaevalError(f"{root}: this is one scene; pass its parent folder as --data-dir")
        world = cls("offline", root, cache)
        if not world.available_scenes():
            raise DitaevalError(f"{root}: holds no scene folders (FloorPlanN/ with graph.json)")
        return world

    # -- scene names -------------------------------------------------------------------------
    def available_scenes(self) -> list[str]:
        if self.kind == "builtin":
            from ditaeval.world.builtin import BUILTIN_SCENES

            return list(BUILTIN_SCENES)
        names = [p.name for p in self.root.iterdir()
                 if p.is_dir() and p.name.startswith("FloorPlan") and (p / "graph.json").is_file()]
        names = [n for n in names if n[len("FloorPlan"):].isdigit()]
        return sorted(names, key=lambda n: split_scene_order(n))

    def scene_names(self, split: str | None = None, scenes: list[str] | None = None) -> list[str]:
        """Scenes of a split that this world holds, or the named ones (checked)."""
        available = self.available_scenes()
        if scenes:
            unknown = [s for s in scenes if s not in available]
            if unknown:
                raise DitaevalError(f"unknown scene {unknown[0]} in {self.describe_short()}; "
                                    f"`ditaeval world info` lists what is there")
            return list(scenes)
        if split is None:
            return available
        wanted = split_scene_names(split)
        available_set = set(available)
        present = [name for name in wanted if name in available_set]
        if not present:
            raise DitaevalError(f"{self.describe_short()} holds no scene of the {split} split "
                                f"(scenes numbered like {wanted[0]}); name scenes with --scenes")
        return present

    # -- loading -----------------------------------------------------------------------------
    def scene_folder(self, name: str) -> Path:
        return self.root / name

    def load(self, name: str) -> Scene:
        if name not in self._scenes:
            if name not in self.available_scenes():
                raise DitaevalError(f"unknown scene {name} in {self.describe_short()}; "
                                    f"`ditaeval world info` lists what is there")
            written = None
            if self.kind == "builtin":
                from ditaeval.world.builtin import build_into, written_features

                built = build_into(name, self.world_seed, self.scene_folder(name))
                written = written_features(built) if built else None
            self._scenes[name] = load_scene(self.scene_folder(name), self.cache_dir, written)
        return self._scenes[name]

    @property
    def global_files(self) -> GlobalFiles:
        if self.kind == "builtin":
            return GlobalFiles()
        found = {}
        for attr, relative in (("glove", "thor_glove/glove_thorv1_300.hdf5"),
                               ("adjacency", "gcn/adjmat.dat"), ("c2p", "c2p_prob.json")):
            for base in (self.root, self.root.parent):
                if (base / relative).is_file():
                    found[attr] = base / relative
                    break
        return GlobalFiles(**found)

    # -- provenance --------------------------------------------------------------------------
    def describe_short(self) -> str:
        if self.kind == "builtin":
            return f"the built-in world (seed {self.world_seed})"
        return str(self.root)

    def describe(self, scene_names: list[str]) -> dict:
        """Data source and hashes of the scenes used (for manifests): ``hash`` of the scenes'
        source files, ``scene_content`` each scene's ``Scene.content_hash`` (its arrays and
        frame features by content, so runs on data changed in place are told apart)."""
        scenes = [self.load(name) for name in scene_names]
        digests = [f"{scene.name}:{scene.source_hash}" for scene in scenes]
        info = {"kind": self.kind, "scenes": len(scene_names),
                "hash": sha256_bytes("\n".join(digests).encode()),
                "scene_content": {scene.name: scene.content_hash() for scene in scenes}}
        if self.kind == "builtin":
            from ditaeval.world.builtin import GENERATOR_VERSION

            info.update(world_seed=self.world_seed, generator_version=GENERATOR_VERSION)
        else:
            info["path"] = str(self.root.resolve())
        return info


def split_scene_order(name: str) -> tuple[int, int]:
    number = scene_number(name)
    return (number // 100, number % 100)


