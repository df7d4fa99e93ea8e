"""Goal states, optimal lengths and seeded episode specs (the original protocol).

Goal states of (scene, target class): states where some instance of the class is
visible. The optimal length of a start is the graph distance to the nearest goal state
plus one (the Done action), i.e. ``len(nx.shortest_path(G, start, goal))`` minimised
over goals, as the original code counts it. One reverse multi-source breadth-first
search per (scene, target) serves every start (SciPy's compiled ``csgraph`` search over the
reversed move table; the tests compare it with networkx's, which is slower in Python).
Unreachable starts get ``UNREACHABLE`` (-1).
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from ditaeval.cliutil import check_seed
from ditaeval.errors import DitaevalError
from ditaeval.world.classes import CLASS_INDEX, ROOM_TARGETS, max_steps_for
from ditaeval.world.scene import DONE, Scene

UNREACHABLE = -1
DEFAULT_PER_SCENE = 25


def goal_states(scene: Scene, target_class: int) -> np.ndarray:
    """int array of the states where an instance of ``target_class`` is visible."""
    return np.flatnonzero(scene.visible_class[:, target_class])


def optimal_lengths(scene: Scene, target_class: int) -> np.ndarray:
    """int32 [S]: optimal episode length (steps, Done included) from every state.

    Goal states have length 1 (just Done); ``UNREACHABLE`` where no goal can be reached.
    Cached on the scene.
    """
    key = ("optimal_lengths", int(target_class))
    if key not in scene._cache:
        lengths = np.full(scene.num_states, UNREACHABLE, dtype=np.int32)
        goals = goal_states(scene, target_class)
        if len(goals):
            # here: the command line imports this module before checking arguments
            from scipy.sparse.csgraph import dijkstra

            reverse = scene._cache.get("reverse_moves")
            if reverse is None:
                reverse = scene._cache["reverse_moves"] = _reverse_moves(scene)
            # Moves from the nearest goal on the reversed graph, all goals at once.
            moves = dijkstra(reverse, unweighted=True, indices=goals, min_only=True)
            reachable = np.isfinite(moves)
            lengths[reachable] = moves[reachable].astype(np.int32) + 1
        lengths.setflags(write=False)
        scene._cache[key] = lengths
    return scene._cache[key]


def _reverse_moves(scene: Scene):
    """Sparse [S, S] matrix with an entry (b, a) for every move a -> b that changes the state
    (the edges of ``Scene.graph``, reversed)."""
    from scipy.sparse import csr_matrix

    sources = np.repeat(np.arange(scene.num_states), DONE)
    targets = scene.next_state[:, :DONE].reshape(-1)
    moved = sources != targets
    ones = np.ones(int(moved.sum()), dtype=np.float64)
    return csr_matrix((ones, (targets[moved], sources[moved])), shape=(scene.num_states,) * 2)


def valid_starts(scene: Scene, target_class: int) -> np.ndarray:
    """Horizon-0 states from which the target is reachable and not already visible."""
    lengths = optimal_lengths(scene, target_class)
    return np.flatnonzero((scene.state_horizon == 0) & (lengths > 1))


def scene_targets(scene: Scene) -> list[str]:
    """The room's targets that this scene holds and that can be the goal of an episode."""
    return [t for t in ROOM_TARGETS[scene.room] if len(valid_starts(scene, CLASS_INDEX[t]))]


@dataclass(frozen=True)
class EpisodeSpec:
    """One evaluation episode. ``seed`` drives every random draw made during it."""

    id: int  # position in the run's episode list
    scene: str
    room: str
    target: str
    index: int  # episode k of its scene: the same spec whatever the count asked for
    start: str  # state key
    optimal_length: int  # steps, Done included
    max_steps: int
    seed: int

    @property
    def key(self) -> str:
        """Stable identity across runs with other counts or scene sets."""
        return f"{self.scene}/{self.index}"

    def to_json(self) -> dict:
        return asdict(self)


def _scene_entropy(name: str) -> int:
    return zlib.crc32(name.encode("utf-8"))


def episode_seed_sequence(seed: int, scene: str, index: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([check_seed(seed, "--seed"), _scene_entropy(scene), int(index)])


def scene_episodes(scene: Scene, count: int, seed: int, first_id: int = 0) -> list[EpisodeSpec]:
    """Episodes 0..count-1 of a scene; episode k depends only on (seed, scene, k)."""
    targets = scene_targets(scene)
    if not targets:
        raise DitaevalError(f"{scene.name}: none of the {scene.room} targets "
                            f"({', '.join(ROOM_TARGETS[scene.room])}) is reachable; no episodes")
    specs = []
    for index in range(count):
        rng = np.random.default_rng(episode_seed_sequence(seed, scene.name, index))
        target = targets[int(rng.integers(len(targets)))]
        target_class = CLASS_INDEX[target]
        starts = valid_starts(scene, target_class)
        start = int(starts[int(rng.integers(len(starts)))])
        specs.append(EpisodeSpec(
            id=first_id + index, scene=scene.name, room=scene.room, target=target, index=index,
            start=scene.state_keys[start],
            optimal_length=int(optimal_lengths(scene, target_class)[start]),
            max_steps=max_steps_for(scene.room), seed=int(rng.integers(2**63 - 1)),
        ))
    return specs


def sample_episodes(world, scene_names: list[str], per_scene: int = DEFAULT_PER_SCENE,
                    seed: int = 0, on_scene: Callable[[str], None] | None = None) -> list[EpisodeSpec]:
    """Episodes of several scenes, ids numbered in scene order; ``on_scene(name)`` after each
    scene (a progress display)."""
    if per_scene < 1:
        raise DitaevalError(f"--per-scene must be at least 1 (got {per_scene})")
    specs: list[EpisodeSpec] = []
    for name in scene_names:
        specs.extend(scene_episodes(world.load(name), per_scene, seed, first_id=len(specs)))
        if on_scene is not None:
            on_scene(name)
    return specs
