"""What the viewer shows, computed without viser: episode tracks, markers, shortest paths.

Episodes are records of a run folder, read by ``ditaeval.evaluate.run_folder`` (schema in
docs/ARCHITECTURE.md).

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

from dataclasses import dataclass

import networkx as nx
import numpy as np

from ditaeval.errors import DitaevalError
from ditaeval.world.classes import CLASS_INDEX
from ditaeval.world.episodes import UNREACHABLE, goal_states, optimal_lengths
from ditaeval.world.scene import ROTATE_LEFT, ROTATE_RIGHT, Scene

MIN_ROTATIONS = 4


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
    """``scene.graph()``, built once per scene (building it is the slow part)."""
    if "viewer_graph" not in scene._cache:
        scene._cache["viewer_graph"] = scene.graph()
    return scene._cache["viewer_graph"]


def episode_track(scene: Scene, record: dict) -> EpisodeTrack:
    """Lay out one episode record on its scene (checks that the record fits the scene)."""
    if record["scene"] != scene.name:
        raise DitaevalError(f"episode {record['id']} is in {record['scene']}, not {scene.name}")
    target = record["target"]
    if target not in CLASS_INDEX:
        raise DitaevalError(f"episode {record['id']}: unknown target class {target!r}")
    target_class = CLASS_INDEX[target]
    steps = record["steps"]
    keys = [step["state"] for step in steps] + [record["final_state"]]
    missing = [k for k in keys if k not in scene.key_to_id]
    if missing:
        raise DitaevalError(f"episode {record['id']}: state {missing[0]} is not in {scene.name} of this "
                            f"data; the run was made on other data (pass the right --data-dir)")
    states = np.array([scene.key_to_id[k] for k in keys], dtype=np.int64)
    actions = np.array([int(step["action"]) for step in steps], dtype=np.int64)
    lengths = optimal_lengths(scene, target_class)[states]
    distances = np.where(lengths == UNREACHABLE, -1, lengths - 1).astype(np.int64)
    runs = rotation_runs(actions)
    start = scene.key_to_id[record["start"]]
    ended = "took Done" if record["ended_by"] == "done" else "ran out of steps"
    outcome = outcome_of(record)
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
    return "success" if record["success"] else "failure"
