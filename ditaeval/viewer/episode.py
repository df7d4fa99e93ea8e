"""What the viewer shows, computed without viser: runs, episode tracks, markers, shortest paths.

A run folder (``runs/<name>/``) holds ``episodes.jsonl`` (one record per episode, schema in
docs/ARCHITECTURE.md) and ``manifest.json`` (``{"world": World.describe(...), ...}``), which
names the data source the run was made on.

Markers of an episode (paper Fig. 2):

- **S**: the start position (``record["start"]``).
- **E**: where the episode ends: the position of ``final_state``, i.e. where the agent took
  Done or ran out of steps.
- **R**: where the agent rotates around to look for the target, defined as a maximal run of
  at least ``MIN_ROTATIONS`` (4, i.e. 180 degrees of 45-degree turns) consecutive rotation
  actions (RotateLeft or RotateRight, in any mix) taken at one position. Any other action
  ends the run, LookUp / LookDown included. One R marker per run, at that position.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import networkx as nx
import numpy as np

from ditaeval.errors import DitaevalError
from ditaeval.io import read_jsonl
from ditaeval.world.classes import CLASS_INDEX
from ditaeval.world.episodes import UNREACHABLE, goal_states, optimal_lengths
from ditaeval.world.scene import ROTATE_LEFT, ROTATE_RIGHT, Scene

MIN_ROTATIONS = 4
RUNS_ROOT = Path("runs")
EPISODES_FILE = "episodes.jsonl"
MANIFEST_FILE = "manifest.json"


# -- runs ----------------------------------------------------------------------------------------
@dataclass
class Run:
    """One run folder: its episode records (by id) and manifest."""

    folder: Path
    records: dict[int, dict]
    manifest: dict

    @property
    def name(self) -> str:
        return self.folder.name

    def record(self, episode_id: int) -> dict:
        try:
            return self.records[int(episode_id)]
        except KeyError:
            ids = sorted(self.records)
            raise DitaevalError(f"no episode {episode_id} in {self.folder} (it holds {len(ids)} episodes, "
                                f"ids {ids[0]}..{ids[-1]})") from None


def latest_run(runs_root: str | os.PathLike = RUNS_ROOT) -> Path:
    """The run folder under ``runs_root`` whose episodes.jsonl was written last."""
    root = Path(runs_root)
    candidates = [p for p in root.iterdir() if (p / EPISODES_FILE).is_file()] if root.is_dir() else []
    if not candidates:
        raise DitaevalError(f"no run found under {root}/; make one with `ditaeval run` or pass --run DIR")
    return max(candidates, key=lambda p: ((p / EPISODES_FILE).stat().st_mtime_ns, p.name))


def load_run(folder: str | os.PathLike | None = None, runs_root: str | os.PathLike = RUNS_ROOT) -> Run:
    """Read a run folder (default: the latest under ``runs_root``)."""
    import json

    folder = latest_run(runs_root) if folder is None else Path(folder)
    episodes = folder / EPISODES_FILE
    if not episodes.is_file():
        raise DitaevalError(f"{folder}: no {EPISODES_FILE}; is this a run folder made by `ditaeval run`?")
    records = {}
    for record in read_jsonl(episodes):
        if not isinstance(record, dict) or "id" not in record or "steps" not in record:
            raise DitaevalError(f"{episodes}: a line is not an episode record (needs id and steps)")
        records[int(record["id"])] = record
    if not records:
        raise DitaevalError(f"{episodes} holds no episode yet; wait for `ditaeval run` to finish one")
    manifest_path = folder / MANIFEST_FILE
    manifest = {}
    if manifest_path.is_file():
        try:
            manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            raise DitaevalError(f"{manifest_path} is not valid JSON; the run folder is damaged") from None
    return Run(folder=folder, records=records, manifest=manifest)


def open_run_world(run: Run, data_dir=None, cache_dir=None):
    """The world the run was made on (its manifest's data source); ``data_dir`` overrides."""
    from ditaeval.world.source import World

    if data_dir is not None:
        return World.open(data_dir, cache_dir)
    source = run.manifest.get("world")
    if not isinstance(source, dict) or "kind" not in source:
        raise DitaevalError(f"{run.folder}: manifest.json does not name the data source; pass --data-dir "
                            f"(a thor_v1_offline_data folder) or rerun `ditaeval run`")
    if source["kind"] == "offline":
        path = source.get("path")
        if not path or not Path(path).is_dir():
            raise DitaevalError(f"the run was made on {path}, which is not there any more; pass --data-dir")
        return World.open(path, cache_dir)
    from ditaeval.world.builtin import GENERATOR_VERSION

    made_with = source.get("generator_version", GENERATOR_VERSION)
    if made_with != GENERATOR_VERSION:
        raise DitaevalError(f"{run.folder} was made on version {made_with} of the built-in world, this is version "
                            f"{GENERATOR_VERSION}; rerun `ditaeval run` to view it")
    return World.open(None, cache_dir, int(source.get("world_seed", 0)))


def data_matches_run(run: Run, world) -> bool:
    """Whether the scenes here hash as those the run was made on (loads every scene of the run)."""
    source, scenes = run.manifest.get("world", {}), run.manifest.get("scenes")
    if "hash" not in source or not scenes:
        return True
    return world.describe(list(scenes))["hash"] == source["hash"]


# -- one episode ---------------------------------------------------------------------------------
@dataclass
class Marker:
    """A labelled point of the trajectory. ``step`` is the index into ``EpisodeTrack.states``."""

    label: str  # "S", "E" or "R"
    step: int
    state: int
    text: str  # one-line description for the legend


@dataclass
class EpisodeTrack:
    """An episode laid out on its scene. T actions; state arrays have T + 1 entries.

    states:        int [T + 1], state ids before each action, then ``final_state``
    actions:       int [T]
    distances:     int [T + 1], graph distance to the nearest goal state (optimal length - 1;
                   -1 unreachable)
    rotation_runs: (first step, last step) of every R run, inclusive
    shortest_path: state ids of a shortest path from the start to the nearest goal state
    goals:         state ids where the target is visible
    """

    record: dict
    target_class: int
    states: np.ndarray
    actions: np.ndarray
    distances: np.ndarray
    rotation_runs: list[tuple[int, int]]
    shortest_path: list[int]
    goals: np.ndarray
    markers: list[Marker]

    @property
    def num_steps(self) -> int:
        return len(self.actions)


def rotation_runs(actions, min_length: int = MIN_ROTATIONS) -> list[tuple[int, int]]:
    """Maximal runs of >= ``min_length`` consecutive RotateLeft/RotateRight actions.

    Returns (first, last) step indices, inclusive. A rotation never changes the position,
    so every run happens at one position.
    """
    rotating = np.isin(np.asarray(actions, dtype=np.int64), (ROTATE_LEFT, ROTATE_RIGHT))
    runs, first = [], None
    for step, flag in enumerate(rotating.tolist() + [False]):
        if flag and first is None:
            first = step
        elif not flag and first is not None:
            if step - first >= min_length:
                runs.append((first, step - 1))
            first = None
    return runs


def shortest_path_to_goal(scene: Scene, start: int, target_class: int) -> list[int]:
    """States of a shortest path (networkx, on ``scene.graph()``) from ``start`` to the nearest goal.

    Ties between equally near goals go to the lowest state id. Empty if no goal is reachable.
    """
    goals = set(goal_states(scene, target_class).tolist())
    if not goals:
        return []
    graph = navigation_graph(scene)
    distances = nx.single_source_shortest_path_length(graph, start)
    reachable = [(d, g) for g, d in distances.items() if g in goals]
    if not reachable:
        return []
    _, goal = min(reachable)
    return nx.shortest_path(graph, start, goal)


def navigation_graph(scene: Scene) -> nx.DiGraph:
    """``scene.graph()``, built once per scene: a view of the reversed graph that
    ``optimal_lengths`` caches when there is one (building the graph is the slow part)."""
    if "viewer_graph" not in scene._cache:
        reverse = scene._cache.get("reverse_graph")
        scene._cache["viewer_graph"] = reverse.reverse(copy=False) if reverse is not None else scene.graph()
    return scene._cache["viewer_graph"]


def episode_track(scene: Scene, record: dict) -> EpisodeTrack:
    """Lay out one episode record on its scene (checks that the record fits the scene)."""
    if record.get("scene") != scene.name:
        raise DitaevalError(f"episode {record.get('id')} is in {record.get('scene')}, not {scene.name}")
    target = record.get("target")
    if target not in CLASS_INDEX:
        raise DitaevalError(f"episode {record.get('id')}: unknown target class {target!r}")
    target_class = CLASS_INDEX[target]
    steps = record["steps"]
    keys = [step["state"] for step in steps] + [record.get("final_state") or record["start"]]
    missing = [k for k in keys if k not in scene.key_to_id]
    if missing:
        raise DitaevalError(f"episode {record.get('id')}: state {missing[0]} is not in {scene.name} of this "
                            f"data; the run was made on other data (pass the right --data-dir)")
    states = np.array([scene.key_to_id[k] for k in keys], dtype=np.int64)
    actions = np.array([int(step["action"]) for step in steps], dtype=np.int64)
    lengths = optimal_lengths(scene, target_class)[states]
    distances = np.where(lengths == UNREACHABLE, -1, lengths - 1).astype(np.int64)
    runs = rotation_runs(actions)
    start = scene.key_to_id[record["start"]]
    ended = "took Done" if record.get("ended_by") == "done" else "ran out of steps"
    outcome = "success" if record.get("success") else "failure"
    markers = [Marker("S", 0, int(states[0]), f"start, step 0, {distances[0]} moves from the nearest goal")]
    for first, last in runs:
        markers.append(Marker("R", first, int(states[first]),
                              f"rotated {last - first + 1} times in place, steps {first}-{last}"))
    markers.append(Marker("E", len(actions), int(states[-1]),
                          f"end after {len(actions)} actions: {ended} ({outcome}), "
                          f"{distances[-1]} moves from the nearest goal"))
    return EpisodeTrack(record=record, target_class=target_class, states=states, actions=actions,
                        distances=distances, rotation_runs=runs,
                        shortest_path=shortest_path_to_goal(scene, start, target_class),
                        goals=goal_states(scene, target_class), markers=markers)


def outcome_of(record: dict) -> str:
    return "success" if record.get("success") else "failure"
