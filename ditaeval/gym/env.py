"""gymnasium environments over ditaeval's world: ``NavigationEnv`` and ``NavigationVectorEnv``.

An episode is an ``EpisodeSpec`` of ``world.episodes.sample_episodes``, the very episodes of
``ditaeval run`` with the same split, scenes, ``--per-scene`` and ``--seed`` (in id order,
then round again); both environments step them through ``world.vector_env.VectorEnv``.

- observation: ``agents.observations`` (a ``spaces.Dict``): ``target`` Discrete(N),
  ``boxes`` Box[0, 1] float32 (N, 4), ``frame`` Box float32 (F,) of finite values (where
  the scenes have frame features), ``previous_action`` Discrete(7) (6: none yet), ``failed`` Discrete(2);
- action: Discrete(6), an index into ``world.scene.ACTIONS`` (5 = Done);
- reward: the training reward, ``train.rewards.step_rewards`` with a ``RewardConfig``
  (default: -0.01 a step, +5 on success, MJOLNIR's parent shaping from the relation prior
  of the environment's scenes, ``agents.relations.RelationPrior.for_world``);
- terminated: the action was Done (success iff the target is visible there); truncated: the
  episode's ``max_steps`` actions were taken without Done (as the runner ends it);
- info: ``success`` (bool), ``optimal_length`` (the episode's, steps with Done),
  ``state_id`` (the state now, local to its scene), ``state`` (its key), ``scene``,
  ``target``, ``episode_id``, ``episode_seed``, ``step`` (actions taken).

``reset(seed=S)`` switches to the episodes of ``ditaeval run --seed S`` and starts the first;
``reset()`` starts the next; ``reset(options={"episode": ID})`` starts episode ID. With
``episodes=`` given, those are the episodes (a seed then only seeds ``np_random``). The
environments draw no random numbers: a policy's draws are its own (``ditaeval run``'s
agents take theirs from ``evaluate.rollout.episode_uniforms(spec)``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

try:
    import gymnasium
    from gymnasium import spaces
    from gymnasium.vector import AutoresetMode
    from gymnasium.vector.utils import batch_space
except ImportError:  # the optional extra
    raise ImportError('ditaeval.gym needs gymnasium: pip install -e ".[gym]" (or pip install gymnasium)') from None

from ditaeval.agents.mjolnir.encoding import scene_box_features
from ditaeval.agents.mjolnir.relations import RelationPrior
from ditaeval.agents.observations import BOX_COLUMNS, NO_ACTION, ObservationBuilder
from ditaeval.cliutil import check_seed
from ditaeval.errors import DitaevalError
from ditaeval.train.rewards import RewardConfig, parent_vector, step_rewards
from ditaeval.world.build import build_missing
from ditaeval.world.classes import CLASS_INDEX, NUM_CLASSES
from ditaeval.world.episodes import DEFAULT_PER_SCENE, EpisodeSpec, sample_episodes
from ditaeval.world.scene import NUM_ACTIONS
from ditaeval.world.source import World
from ditaeval.world.vector_env import VectorEnv

INFO_KEYS = ("success", "optimal_length", "state_id", "state", "scene", "target", "episode_id",
             "episode_seed", "step")


def observation_space(builder: ObservationBuilder, frame_dim: int) -> spaces.Dict:
    """The space of one observation (``agents.observations``; ``frame_dim``: F)."""
    parts = {"target": spaces.Discrete(NUM_CLASSES),
             "boxes": spaces.Box(0.0, 1.0, (NUM_CLASSES, BOX_COLUMNS), np.float32),
             "previous_action": spaces.Discrete(NUM_ACTIONS + 1),
             "failed": spaces.Discrete(2)}
    if builder.frame:  # any finite float32: a scene's features are checked finite when read
        finite = np.finfo(np.float32)
        parts["frame"] = spaces.Box(finite.min, finite.max, (frame_dim,), np.float32)
    return spaces.Dict(parts)


class Navigation:
    """``num_envs`` episode slots over a world's episodes: what both environments step.

    Per slot: its episode, the parents of its target already seen (the reward's shaping),
    its previous action and whether it failed. ``start`` begins episodes, ``observe`` and
    ``info`` read the slots, ``step`` moves them and returns the rewards.
    """

    def __init__(self, num_envs: int, split: str | None = "test", scenes: Sequence[str] | None = None,
                 per_scene: int = DEFAULT_PER_SCENE, seed: int = 0, data_dir: str | Path | None = None,
                 cache_dir: str | Path | None = None, world_seed: int = 0,
                 episodes: Sequence[EpisodeSpec] | None = None, box_rule: str = "largest",
                 frame: bool | None = None, reward: RewardConfig | None = None,
                 prior: RelationPrior | None = None):
        if num_envs < 1:
            raise DitaevalError(f"num_envs must be at least 1 (got {num_envs})")
        self.world = World.open(data_dir, cache_dir, world_seed)
        self.fixed = episodes is not None
        if episodes is not None:
            if not episodes:
                raise DitaevalError("episodes= holds no episode")
            self.names = list(dict.fromkeys(spec.scene for spec in episodes))
            self.world.scene_names(None, self.names)  # every scene is in this world
        else:
            self.names = self.world.scene_names(split, list(scenes) if scenes else None)
        build_missing(self.world, self.names, progress=False)
        self.split, self.per_scene, self.seed = split, per_scene, check_seed(seed, "seed")
        self.episodes = list(episodes) if episodes is not None else sample_episodes(
            self.world, self.names, per_scene, self.seed)
        loaded = [self.world.load(name) for name in self.names]
        self.scene_index = {name: i for i, name in enumerate(self.names)}
        if frame is None:  # the frame features where every scene has them
            frame = all(scene.frame_features is not None for scene in loaded)
        self.builder = ObservationBuilder(box_rule, frame)
        widths = {self.builder.frame_dim(scene) for scene in loaded} if frame else {0}
        if len(widths) > 1:
            raise DitaevalError(f"the scenes' frame features differ in width ({sorted(widths)}); one "
                                f"environment needs one width")
        self.observation_space = observation_space(self.builder, widths.pop())
        self.reward = reward or RewardConfig()
        if self.reward.parent_shaping and prior is None:
            prior = RelationPrior.for_world(self.world, self.names)
        self.prior = prior
        self.env = VectorEnv(loaded, num_envs)
        self.num_envs = num_envs
        self.specs: list[EpisodeSpec | None] = [None] * num_envs
        self.parent_probs = np.zeros((num_envs, NUM_CLASSES), dtype=np.float32)
        self.seen_parents = np.zeros((num_envs, NUM_CLASSES), dtype=bool)
        self.previous_action = np.full(num_envs, NO_ACTION, dtype=np.int64)
        self.failed = np.zeros(num_envs, dtype=np.int64)
        self.success = np.zeros(num_envs, dtype=bool)

    def use_seed(self, seed: int) -> None:
        """The episodes of ``ditaeval run --seed seed`` (unchanged when ``episodes=`` were given)."""
        seed = check_seed(seed, "seed")
        if not self.fixed and seed != self.seed:
            self.seed = seed
            self.episodes = sample_episodes(self.world, self.names, self.per_scene, seed)

    def position(self, episode_id: int) -> int:
        """Where the episode of id ``episode_id`` is in ``episodes`` (a one-line error if nowhere)."""
        for position, spec in enumerate(self.episodes):
            if spec.id == episode_id:
                return position
        raise DitaevalError(f"no episode {episode_id!r} here (ids {self.episodes[0].id}..{self.episodes[-1].id})")

    def start(self, slots: np.ndarray, positions: Sequence[int]) -> None:
        """Start ``episodes[positions[i] mod len]`` in ``slots[i]``."""
        slots = np.asarray(slots, dtype=np.int64)
        specs = [self.episodes[int(p) % len(self.episodes)] for p in positions]
        indices = [self.scene_index[spec.scene] for spec in specs]
        scenes = [self.env.scenes[i] for i in indices]
        self.env.reset(slots, indices, [scene.state_id(spec.start) for scene, spec in zip(scenes, specs, strict=True)],
                       [CLASS_INDEX[spec.target] for spec in specs], [spec.max_steps for spec in specs])
        for slot, spec, scene in zip(slots.tolist(), specs, scenes, strict=True):
            self.specs[slot] = spec
            parents = self.prior.c2p.get(scene.room, {}).get(spec.target, {}) if self.prior else {}
            self.parent_probs[slot] = parent_vector(parents)
        self.seen_parents[slots] = False
        self.previous_action[slots] = NO_ACTION
        self.failed[slots] = 0
        self.success[slots] = False

    def observe(self, slots: np.ndarray) -> dict[str, np.ndarray]:
        """The slots' observations, batched (a leading axis of len(slots); fresh arrays)."""
        slots = np.asarray(slots, dtype=np.int64)
        parts = [(rows, self.builder.observe(scene, self.env.state[slots[rows]], self.env.target[slots[rows]],
                                             self.previous_action[slots[rows]], self.failed[slots[rows]]))
                 for scene, rows in self.env.groups(slots)]
        out = {}
        for key, space in self.observation_space.spaces.items():
            out[key] = np.empty((len(slots), *space.shape), dtype=space.dtype)
            for rows, observation in parts:
                out[key][rows] = observation[key]
        return out

    def info(self, slot: int) -> dict[str, Any]:
        """The info of one slot (module docstring)."""
        spec, state = self.specs[slot], int(self.env.state[slot])
        scene = self.env.scenes[int(self.env.scene_index[slot])]
        return {"success": bool(self.success[slot]), "optimal_length": spec.optimal_length, "state_id": state,
                "state": scene.state_keys[state], "scene": spec.scene, "target": spec.target,
                "episode_id": spec.id, "episode_seed": spec.seed, "step": int(self.env.steps[slot])}

    def step(self, slots: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Apply ``actions`` (int [K]) in the running ``slots`` (int [K]): (reward float32 [K],
        terminated bool [K], truncated bool [K])."""
        slots = np.asarray(slots, dtype=np.int64)
        actions = np.asarray(actions, dtype=np.int64)
        area = next_area = None
        if self.reward.dita_shaping:  # the target's box area share before and after (context column 3)
            area = self._target_area(slots, self.env.state[slots])
        transition = self.env.step(slots, actions)
        if self.reward.dita_shaping:
            next_area = self._target_area(slots, transition.next_state)
        seen = self.seen_parents[slots]
        reward = step_rewards(transition.action, transition.state, transition.next_state, transition.success,
                              transition.visible_next, self.parent_probs[slots], seen, self.reward, area, next_area)
        self.seen_parents[slots] = seen  # step_rewards updated the rows' copy
        self.previous_action[slots] = actions
        self.failed[slots] = transition.failed
        self.success[slots] = transition.success
        return reward, transition.done & ~transition.truncated, transition.truncated

    def _target_area(self, slots: np.ndarray, states: np.ndarray) -> np.ndarray:
        area = np.empty(len(slots), dtype=np.float32)
        for scene, rows in self.env.groups(slots):
            boxes = scene_box_features(scene, self.builder.box_rule)
            area[rows] = boxes.features(states[rows], self.env.target[slots[rows]])[:, 3]
        return area


def _action(action) -> int:
    """One Discrete(6) action as an int (a Python or numpy integer, or an array of one)."""
    value = np.asarray(action)
    if value.size != 1 or not np.issubdtype(value.dtype, np.integer):
        raise DitaevalError(f"an action is one integer 0..{NUM_ACTIONS - 1} (got {action!r})")
    value = int(value.reshape(-1)[0])
    if not 0 <= value < NUM_ACTIONS:
        raise DitaevalError(f"action {value} is outside 0..{NUM_ACTIONS - 1}")
    return value


def _check_options(options: dict | None) -> dict:
    options = dict(options or {})
    unknown = sorted(set(options) - {"episode"})
    if unknown:
        raise DitaevalError(f"unknown reset option {unknown[0]!r}: the one option is 'episode' (an episode id)")
    return options


class NavigationEnv(gymnasium.Env):
    """One episode at a time over the episodes of ``ditaeval run`` (module docstring).

    Arguments as ``ditaeval run``'s options: split / scenes / per_scene / seed / data_dir /
    cache_dir / world_seed choose the episodes (or ``episodes``: a list of ``EpisodeSpec``);
    box_rule: ``largest`` or ``mean``; frame: observe the frame features (None: where every
    scene has them); reward: a ``train.rewards.RewardConfig``; prior: the relation prior
    of the parent shaping (None: from the environment's scenes).
    """

    metadata = {"render_modes": []}

    def __init__(self, split: str | None = "test", scenes: Sequence[str] | None = None,
                 per_scene: int = DEFAULT_PER_SCENE, seed: int = 0, data_dir: str | Path | None = None,
                 cache_dir: str | Path | None = None, world_seed: int = 0,
                 episodes: Sequence[EpisodeSpec] | None = None, box_rule: str = "largest",
                 frame: bool | None = None, reward: RewardConfig | None = None,
                 prior: RelationPrior | None = None, render_mode: str | None = None):
        if render_mode is not None:
            raise DitaevalError(f"render_mode {render_mode!r}: this environment does not render (see "
                                "`ditaeval view` for a run's episodes)")
        self.render_mode = None
        self.navigation = Navigation(1, split, scenes, per_scene, seed, data_dir, cache_dir, world_seed,
                                     episodes, box_rule, frame, reward, prior)
        self.observation_space = self.navigation.observation_space
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        self._slot = np.zeros(1, dtype=np.int64)
        self._next = 0
        self._running = False

    @property
    def episodes(self) -> list[EpisodeSpec]:
        """The episodes the environment goes through, in order."""
        return self.navigation.episodes

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = _check_options(options)
        if seed is not None:
            self.navigation.use_seed(seed)
            self._next = 0
        if "episode" in options:
            self._next = self.navigation.position(options["episode"])
        self.navigation.start(self._slot, [self._next])
        self._next = (self._next + 1) % len(self.episodes)
        self._running = True
        return self._observation(), self.navigation.info(0)

    def step(self, action):
        if not self._running:
            raise DitaevalError("step() with no episode running: call reset() first (an episode ends at "
                                "Done or after its max_steps actions)")
        reward, terminated, truncated = self.navigation.step(self._slot, np.array([_action(action)]))
        self._running = not (terminated[0] or truncated[0])
        return (self._observation(), float(reward[0]), bool(terminated[0]), bool(truncated[0]),
                self.navigation.info(0))

    def _observation(self) -> dict[str, np.ndarray]:
        batch = self.navigation.observe(self._slot)
        return {key: values[0] for key, values in batch.items()}  # Discrete: numpy int64 scalars


class NavigationVectorEnv(gymnasium.vector.VectorEnv):
    """``num_envs`` episodes stepped together, one ``VectorEnv`` underneath (no subprocesses).

    Arguments as ``NavigationEnv``'s. Episodes go to the slots in order (slot i starts
    episode i; a slot that ends takes the next not yet started). Autoreset ``NEXT_STEP``
    (gymnasium's default): the step after a slot's episode ended starts its next episode,
    ignores its action and returns reward 0. ``infos``: the keys of ``INFO_KEYS`` as arrays
    [num_envs], each with its ``_key`` mask (all True).
    """

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int, split: str | None = "test", scenes: Sequence[str] | None = None,
                 per_scene: int = DEFAULT_PER_SCENE, seed: int = 0, data_dir: str | Path | None = None,
                 cache_dir: str | Path | None = None, world_seed: int = 0,
                 episodes: Sequence[EpisodeSpec] | None = None, box_rule: str = "largest",
                 frame: bool | None = None, reward: RewardConfig | None = None,
                 prior: RelationPrior | None = None, render_mode: str | None = None):
        if render_mode is not None:
            raise DitaevalError(f"render_mode {render_mode!r}: this environment does not render")
        self.render_mode = None
        self.navigation = Navigation(num_envs, split, scenes, per_scene, seed, data_dir, cache_dir, world_seed,
                                     episodes, box_rule, frame, reward, prior)
        self.num_envs = num_envs
        self.single_observation_space = self.navigation.observation_space
        self.single_action_space = spaces.Discrete(NUM_ACTIONS)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._slots = np.arange(num_envs, dtype=np.int64)
        self._next = 0
        self._autoreset = np.zeros(num_envs, dtype=bool)
        self._started = False

    @property
    def episodes(self) -> list[EpisodeSpec]:
        return self.navigation.episodes

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None and not isinstance(seed, int | np.integer):
            raise DitaevalError("reset(seed=S) takes one seed (the episodes of ditaeval run --seed S), "
                                "not one per environment")
        super().reset(seed=seed)
        options = _check_options(options)
        if seed is not None:
            self.navigation.use_seed(int(seed))
            self._next = 0
        if "episode" in options:
            self._next = self.navigation.position(options["episode"])
        self._start(self._slots)
        self._autoreset[:] = False
        self._started = True
        return self.navigation.observe(self._slots), self._infos()

    def step(self, actions):
        if not self._started:
            raise DitaevalError("step() before reset(): call reset() first")
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,) or not np.issubdtype(actions.dtype, np.integer):
            raise DitaevalError(f"actions must be integers of shape ({self.num_envs},) (got {actions.dtype} "
                                f"{actions.shape})")
        if ((actions < 0) | (actions >= NUM_ACTIONS)).any():
            raise DitaevalError(f"an action outside 0..{NUM_ACTIONS - 1}")
        rewards = np.zeros(self.num_envs, dtype=np.float64)
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        stepping = self._slots[~self._autoreset]
        if len(stepping):
            reward, ended, cut = self.navigation.step(stepping, actions[stepping])
            rewards[stepping], terminated[stepping], truncated[stepping] = reward, ended, cut
        restarting = self._slots[self._autoreset]
        if len(restarting):
            self._start(restarting)
        self._autoreset = terminated | truncated
        return self.navigation.observe(self._slots), rewards, terminated, truncated, self._infos()

    def _start(self, slots: np.ndarray) -> None:
        count = len(self.episodes)
        self.navigation.start(slots, [(self._next + k) % count for k in range(len(slots))])
        self._next = (self._next + len(slots)) % count

    def _infos(self) -> dict[str, np.ndarray]:
        rows = [self.navigation.info(slot) for slot in range(self.num_envs)]
        infos: dict[str, np.ndarray] = {}
        for key in INFO_KEYS:
            values = [row[key] for row in rows]
            infos[key] = np.array(values, dtype=object if isinstance(values[0], str) else None)
            infos[f"_{key}"] = np.ones(self.num_envs, dtype=bool)
        return infos


ENV_ID = "ditaeval/ObjectNav-v0"
if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="ditaeval.gym.env:NavigationEnv",
                       vector_entry_point="ditaeval.gym.env:NavigationVectorEnv")
