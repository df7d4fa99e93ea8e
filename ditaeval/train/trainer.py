"""Batched synchronous n-step advantage actor-critic with GAE, plus DITA's judge.

This is A3C (the original trainer) in its synchronous form, A2C. ``num_envs`` training
episodes advance together through the scenes' transition tables; every ``rollout_steps``
steps one gradient of all of them updates the shared weights. Why it is the same
algorithm in expectation: each A3C worker computes the n-step actor-critic gradient of
its own rollout and applies it to the shared weights. Here the B rollouts are taken with
the same (current) weights and their gradients are averaged before one update, so the
update is an unbiased estimate of the same expected policy gradient, with B times less
variance and without A3C's staleness (a worker's gradient computed on weights that other
workers have already moved). Per-step losses are summed over the rollout and averaged
over the episodes, so ``paper`` (8 envs, rollout 50, lr 1e-4) takes steps of the size of
one A3C worker's; the original's episodes end within 30 steps, so its 50-step rollouts
are whole episodes, which GAE with the done masks reproduces here.

Training episodes are sampled as the original: a random training scene, a random
horizon-0 start from which the target is reachable and not yet visible, a random target
among the room's targets present in the scene, at most 30 actions. The policy's action
is sampled from its full distribution P_con (the judge never acts in training). The
judge learns in parallel from the same rollouts (``judge_training``) during the first
``judge_joint_fraction`` of the episodes, then stays frozen.

``train_gcn = False`` (the ``reduced`` and ``smoke`` presets) keeps the GCN's weights
(A, W0-W3) at their seeded initial values: its detection-only part then depends on the
detection pattern alone, and is computed once per scene for all its patterns. What
learns is the rest of the network (final_mapping, the action embedding, the LSTM, actor
and critic), which sees the full context matrix directly; the step then costs about the
LSTM's, several times faster on a CPU. ``paper`` trains everything.
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import io
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ditaeval.agents.agents import build_agent
from ditaeval.agents.base import sample_categorical
from ditaeval.agents.encoding import ObservationEncoder
from ditaeval.agents.networks import Judge, JudgeConfig, MjolnirConfig, MjolnirO
from ditaeval.agents.relations import RelationPrior
from ditaeval.errors import DitaevalError
from ditaeval.evaluate.runner import evaluate_episodes
from ditaeval.io import atomic_write_bytes, atomic_write_json, dumps_json
from ditaeval.train import logs
from ditaeval.train.config import TrainConfig
from ditaeval.train.judge_training import (
    JudgeBuffer,
    effective_done,
    judge_labels,
    judge_update,
)
from ditaeval.train.rewards import RewardConfig, parent_vector, step_rewards
from ditaeval.world.classes import CLASS_INDEX, NUM_CLASSES, room_of
from ditaeval.world.episodes import sample_episodes, scene_targets, valid_starts
from ditaeval.world.scene import DONE, Scene
from ditaeval.world.source import World

AGENTS = ("mjolnir-o", "dita")
DEFAULT_BOX = {"dita": "largest", "mjolnir-o": "mean"}
RESUME_FILE = "resume.pt"
TRAIN_THREADS = 1  # a fixed thread count: results must not depend on the machine's cores


@dataclass
class TrainOptions:
    """One training run. ``command`` is recorded in the checkpoint metadata."""

    agent: str
    config: TrainConfig
    out: Path
    box_rule: str | None = None  # None: largest for dita, mean for mjolnir-o
    seed: int = 0
    resume: bool = False
    device: str = "cpu"
    command: str = ""
    data_dir: Path | None = None
    cache_dir: Path | None = None
    world_seed: int = 0
    train_scenes: list[str] | None = None  # None: the world's train split
    val_scenes: list[str] | None = None  # None: the world's val split

    @property
    def box(self) -> str:
        return self.box_rule or DEFAULT_BOX[self.agent]


@dataclass
class TrainResult:
    out: Path
    updates: int
    env_steps: int
    episodes: int
    wall_seconds: float
    best_val_sr: float
    best_episodes: int
    validations: list[dict] = field(default_factory=list)


# -- the policy forward used in training ------------------------------------------------------
class PolicyForward:
    """The policy's forward for B rows, fast for training.

    With ``train_gcn`` it is ``MjolnirO.forward`` (unique detection rows computed once).
    Without, the frozen GCN's detection part is read from a per-scene table computed once
    (each scene's sorted unique patterns, in fixed chunks: the values do not depend on
    the order scenes are visited, so a resumed run computes the same numbers).
    """

    CHUNK = 256

    def __init__(self, policy: MjolnirO, train_gcn: bool, device: torch.device):
        self.policy = policy
        self.train_gcn = train_gcn
        self.device = device
        self._tables: dict[str, tuple[np.ndarray, torch.Tensor]] = {}
        if not train_gcn:
            for parameter in (policy.A, policy.W0.weight, policy.W1.weight, policy.W2.weight,
                              policy.W3.weight):
                parameter.requires_grad_(False)

    def _table(self, scene: Scene) -> tuple[np.ndarray, torch.Tensor]:
        if scene.name not in self._tables:
            patterns, pattern_of_state = np.unique(scene.detected, axis=0, return_inverse=True)
            parts = []
            with torch.no_grad():
                for low in range(0, len(patterns), self.CHUNK):
                    chunk = torch.from_numpy(patterns[low:low + self.CHUNK].astype(np.float32))
                    parts.append(self.policy._detection_part(chunk.to(self.device)))
            self._tables[scene.name] = (pattern_of_state.reshape(-1).astype(np.int64),
                                        torch.cat(parts))
        return self._tables[scene.name]

    def detection_part(self, scenes: list[Scene], groups: list[np.ndarray],
                       states: np.ndarray) -> torch.Tensor:
        out = torch.empty(len(states), self.policy.config.num_classes, device=self.device)
        for scene, rows in zip(scenes, groups, strict=True):
            pattern_of_state, table = self._table(scene)
            index = torch.from_numpy(pattern_of_state[states[rows]]).to(self.device)
            out[torch.from_numpy(rows).to(self.device)] = table[index]
        return out

    def __call__(self, scenes, groups, states, detection, context, prev_probs, hidden):
        if self.train_gcn:
            return self.policy(detection, context, prev_probs, hidden)
        part = self.detection_part(scenes, groups, states)
        return self.policy._head(part, context, prev_probs, hidden)


# -- the batch of training episodes -------------------------------------------------------------
class TrainingEpisodes:
    """B running training episodes (the workers), sampled as the original trainer does."""

    def __init__(self, scenes: list[Scene], parents: dict[tuple[str, int], np.ndarray],
                 num_envs: int, max_steps: int):
        self.scenes = scenes
        self.parents = parents
        self.max_steps = max_steps
        self.targets_of = [np.array([CLASS_INDEX[t] for t in scene_targets(s)], dtype=np.int64)
                           for s in scenes]
        for scene, targets in zip(scenes, self.targets_of, strict=True):
            if not len(targets):
                raise DitaevalError(f"training scene {scene.name} has no reachable target")
        b = num_envs
        self.scene = np.zeros(b, dtype=np.int64)
        self.state = np.zeros(b, dtype=np.int64)
        self.target = np.zeros(b, dtype=np.int64)
        self.steps = np.zeros(b, dtype=np.int64)
        self.returns = np.zeros(b, dtype=np.float64)
        self.seen_parents = np.zeros((b, NUM_CLASSES), dtype=bool)
        self.parent_probs = np.zeros((b, NUM_CLASSES), dtype=np.float32)

    def start(self, rows: np.ndarray, rng: np.random.Generator) -> None:
        """New episodes in ``rows`` (ascending; three draws each, in row order)."""
        for row in np.asarray(rows).tolist():
            scene_index = int(rng.integers(len(self.scenes)))
            scene = self.scenes[scene_index]
            targets = self.targets_of[scene_index]
            target = int(targets[int(rng.integers(len(targets)))])
            starts = valid_starts(scene, target)
            self.scene[row] = scene_index
            self.target[row] = target
            self.state[row] = int(starts[int(rng.integers(len(starts)))])
            self.steps[row] = 0
            self.returns[row] = 0.0
            self.seen_parents[row] = False
            self.parent_probs[row] = self.parents[(scene.room, target)]

    def groups(self) -> tuple[list[Scene], list[np.ndarray]]:
        """The scenes in use and, for each, the rows in it (ascending scene index)."""
        order = np.unique(self.scene)
        return ([self.scenes[i] for i in order.tolist()],
                [np.flatnonzero(self.scene == i) for i in order.tolist()])

    def state_dict(self) -> dict:
        return {name: torch.from_numpy(np.array(getattr(self, name)))
                for name in ("scene", "state", "target", "steps", "returns", "seen_parents",
                             "parent_probs")}

    def load_state_dict(self, state: dict) -> None:
        for name, tensor in state.items():
            setattr(self, name, tensor.numpy().copy())


def encode(encoder: ObservationEncoder, scenes, groups, states, targets):
    """detection [B, N], context [B, N, 5] (numpy float32), target detected bool [B]."""
    b = len(states)
    detection = np.empty((b, encoder.num_classes), dtype=np.float32)
    context = np.empty((b, encoder.num_classes, 5), dtype=np.float32)
    detected = np.empty(b, dtype=bool)
    for scene, rows in zip(scenes, groups, strict=True):
        detection[rows] = encoder.detection(scene, states[rows])
        context[rows] = encoder.context(scene, states[rows], targets[rows])
        detected[rows] = encoder.target_detected(scene, states[rows], targets[rows])
    return detection, context, detected


# -- helpers around the agents package --------------------------------------------------------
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


@contextlib.contextmanager
def _deterministic_torch(seed: int):
    """One thread, deterministic kernels, a seeded generator; restored afterwards."""
    threads = torch.get_num_threads()
    deterministic = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(TRAIN_THREADS)
    torch.use_deterministic_algorithms(True)
    torch.manual_seed(seed)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic)


# -- validation -------------------------------------------------------------------------------
def validate(world: World, specs, agent_name: str, policy: MjolnirO, judge: Judge | None,
             box_rule: str, config: TrainConfig) -> dict:
    """SR / SPL of the current weights on the fixed val episodes (evaluation runner)."""
    was_training = policy.training
    if next(policy.parameters()).device.type != "cpu":  # the agents run on the CPU
        policy = copy.deepcopy(policy).cpu()
        judge = copy.deepcopy(judge).cpu() if judge is not None else None
    policy.eval()
    if judge is not None:
        judge.eval()
    slots = min(config.val_batch_size, len(specs))
    agent = build_agent(agent_name, slots, policy=policy, judge=judge,
                        threshold=config.threshold, box_rule=box_rule)
    with torch.no_grad():
        records = evaluate_episodes(world, specs, agent, slots)
    policy.train(was_training)
    if judge is not None:
        judge.train()
    success = np.array([r["success"] for r in records], dtype=float)
    spl = np.array([r["spl"] for r in records], dtype=float)
    long = np.array([r["optimal_length"] >= 5 for r in records])
    return {"episodes": len(records), "sr": float(success.mean()), "spl": float(spl.mean()),
            "sr_l5": float(success[long].mean()) if long.any() else None,
            "spl_l5": float(spl[long].mean()) if long.any() else None,
            "done_share": float(np.mean([r["ended_by"] == "done" for r in records]))}


# -- resume state -----------------------------------------------------------------------------
RESUME_MAGIC = b"ditaeval-resume-1\n"


def _save_resume(path: Path, payload: dict) -> None:
    """The training state: a header, the sha256 of the torch.save bytes, then those bytes
    (torch.load would happily load a file with a flipped byte in a tensor)."""
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    data = buffer.getvalue()
    atomic_write_bytes(path, RESUME_MAGIC + hashlib.sha256(data).hexdigest().encode() + b"\n" + data)


def _load_resume(path: Path) -> dict:
    raw = path.read_bytes()
    digest, data = raw[len(RESUME_MAGIC):len(RESUME_MAGIC) + 64], raw[len(RESUME_MAGIC) + 65:]
    if not raw.startswith(RESUME_MAGIC) or hashlib.sha256(data).hexdigest().encode() != digest:
        raise DitaevalError(f"{path}: the training state is damaged or not ditaeval's (checksum "
                            f"mismatch); start again without --resume in a new --out folder")
    try:
        return torch.load(io.BytesIO(data), weights_only=True)
    except Exception as err:  # a foreign payload with a valid header
        raise DitaevalError(f"{path}: cannot read the training state ({type(err).__name__}); "
                            f"start again without --resume in a new --out folder") from None


# -- the trainer ------------------------------------------------------------------------------
def train(options: TrainOptions, progress: Callable[[dict], None] | None = None) -> TrainResult:
    """Train ``options.agent`` as configured; write checkpoints and logs under ``out``.

    ``progress(event)`` is called after every update (the update's log line) and after
    every validation (``{"validation": ...}``); an exception raised there (e.g. Ctrl-C)
    stops the training, which ``resume=True`` continues from the last checkpoint.
    """
    with _deterministic_torch(options.seed):
        return _train(options, progress)


def _train(options: TrainOptions, progress: Callable[[dict], None] | None) -> TrainResult:
    config, out = options.config, Path(options.out)
    if options.agent not in AGENTS:
        raise DitaevalError(f"unknown agent {options.agent!r} to train: use one of "
                            f"{', '.join(AGENTS)}")
    resume_path = out / RESUME_FILE
    if options.resume and not resume_path.is_file():
        raise DitaevalError(f"{out}: no training state to resume ({RESUME_FILE} missing)")
    if not options.resume and out.exists() and any(out.iterdir()):
        raise DitaevalError(f"{out} already holds files: pick a new --out, or pass --resume "
                            f"to continue the training there")
    device = torch.device(options.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise DitaevalError("--device cuda: no CUDA device is available; use --device cpu")
    is_dita = options.agent == "dita"

    # World, scenes and the fixed validation episodes (the val split, never test).
    world = World.open(options.data_dir, options.cache_dir, options.world_seed)
    train_names = limit_per_room(world.scene_names("train", options.train_scenes),
                                 config.scenes_per_room)
    val_names = limit_per_room(world.scene_names("val", options.val_scenes),
                               config.scenes_per_room)
    train_scenes = [world.load(name) for name in train_names]
    val_specs = sample_episodes(world, val_names, config.val_per_scene, config.val_seed)

    # Encoder, relation prior, networks (seeded initialisation) and optimizers.
    from ditaeval.agents.embeddings import world_embeddings

    embeddings = world_embeddings(world)
    encoder = ObservationEncoder(embeddings, options.box)
    prior = RelationPrior.for_world(world, train_names)
    parents = parent_table(prior, train_scenes)
    policy = MjolnirO(MjolnirConfig(num_classes=NUM_CLASSES, embed_dim=embeddings.shape[1]),
                      embeddings, prior.adjacency).to(device)
    forward = PolicyForward(policy, config.train_gcn, device)
    optimizer = torch.optim.Adam([p for p in policy.parameters() if p.requires_grad],
                                 lr=config.learning_rate, amsgrad=config.amsgrad)
    judge = judge_optimizer = buffer = None
    if is_dita:
        frame_dim = encoder.frame_dim(train_scenes[0])
        judge = Judge(JudgeConfig(embed_dim=embeddings.shape[1], frame_dim=frame_dim)).to(device)
        judge_optimizer = torch.optim.Adam(judge.parameters(), lr=config.judge_learning_rate)
        buffer = JudgeBuffer(config.judge_buffer, judge.config.input_dim)
    rewards_config = RewardConfig(config.step_penalty, config.success_reward,
                                  config.parent_shaping, config.dita_shaping)

    # Training episodes, recurrent state and counters (or everything from the resume file).
    rng = np.random.default_rng(np.random.SeedSequence([options.seed, 0x7A1]))
    envs = TrainingEpisodes(train_scenes, parents, config.num_envs, config.max_episode_steps)
    b = config.num_envs
    hidden = tuple(t.to(device) for t in policy.initial_state(b))
    prev_probs = torch.zeros(b, policy.config.num_actions, device=device)
    counters = {"updates": 0, "env_steps": 0, "episodes": 0, "judge_updates": 0,
                "judge_samples": 0, "next_val": config.val_interval_episodes,
                "best_val_sr": -1.0, "best_episodes": 0, "wall_seconds": 0.0,
                "cpu_seconds": 0.0}
    validations: list[dict] = []
    out.mkdir(parents=True, exist_ok=True)
    if options.resume:
        state = _load_resume(resume_path)
        if state["config"] != dumps_json(config.to_json()) or state["agent"] != options.agent \
                or state["box_rule"] != options.box or int(state["seed"]) != options.seed:
            raise DitaevalError(f"{out}: was trained with other settings (agent, preset, box, "
                                f"seed); resume with the same ones, or use a new --out")
        policy.load_state_dict(state["policy"])
        optimizer.load_state_dict(state["optimizer"])
        if is_dita:
            judge.load_state_dict(state["judge"])
            judge_optimizer.load_state_dict(state["judge_optimizer"])
            buffer.load_state(state["judge_buffer"])
        envs.load_state_dict(state["envs"])
        hidden = (state["h"].to(device), state["c"].to(device))
        prev_probs = state["prev_probs"].to(device)
        rng.bit_generator.state = json.loads(state["rng"])
        counters.update(json.loads(state["counters"]))
        validations = json.loads(state["validations"])
        logs.truncate(out, counters["updates"])
    else:
        envs.start(np.arange(b), rng)
        logs.start(out)
    started = time.perf_counter() - counters["wall_seconds"]
    cpu_started = time.process_time() - counters.get("cpu_seconds", 0.0)
    judge_phase_end = config.judge_joint_fraction * config.total_episodes

    def metadata(val: dict | None = None) -> dict:
        """The checkpoint's caller sections (no wall time: that is in training.json)."""
        return {"training": {"command": options.command, "agent": options.agent,
                             "seed": options.seed, "preset": config.preset,
                             "config": config.to_json(), "box_rule": options.box,
                             "world": world.describe(train_names), "train_scenes": train_names,
                             "val_scenes": val_names, "val_episodes": len(val_specs),
                             "validations": validations},
                "steps": {k: counters[k] for k in ("updates", "env_steps", "episodes",
                                                   "judge_updates", "judge_samples")},
                "validation": val or {}}

    def checkpoint_and_resume_state(val: dict) -> None:
        """Validation result in; best checkpoint kept; the resume state written."""
        counters["wall_seconds"] = time.perf_counter() - started
        counters["cpu_seconds"] = time.process_time() - cpu_started
        validations.append(val)
        if val["sr"] > counters["best_val_sr"]:
            counters["best_val_sr"] = val["sr"]
            counters["best_episodes"] = counters["episodes"]
            save_checkpoint(out, policy, judge, options.box, prior, embeddings, metadata(val))
        payload = {"policy": policy.state_dict(), "optimizer": optimizer.state_dict(),
                   "envs": envs.state_dict(), "h": hidden[0].cpu(), "c": hidden[1].cpu(),
                   "prev_probs": prev_probs.cpu(), "rng": json.dumps(rng.bit_generator.state),
                   "counters": json.dumps(counters), "validations": json.dumps(validations),
                   "config": dumps_json(config.to_json()), "agent": options.agent,
                   "box_rule": options.box, "seed": options.seed}
        if is_dita:
            payload.update(judge=judge.state_dict(), judge_optimizer=judge_optimizer.state_dict(),
                           judge_buffer=buffer.state())
        _save_resume(resume_path, payload)
        logs.write_tables_and_figures(out)

    # The training loop: rollout, advantages, one update; validate at intervals.
    while counters["episodes"] < config.total_episodes:
        log_probs, entropies, values, rewards, dones = [], [], [], [], []
        finished_returns, finished_success, finished_lengths = [], [], []
        judge_active = is_dita and counters["episodes"] < judge_phase_end
        for _ in range(config.rollout_steps):
            scenes, groups = envs.groups()
            detection, context, target_detected = encode(encoder, scenes, groups, envs.state,
                                                          envs.target)
            logits, value, hidden = forward(
                scenes, groups, envs.state, torch.from_numpy(detection).to(device),
                torch.from_numpy(context).to(device), prev_probs, hidden)
            log_prob_all = F.log_softmax(logits, dim=1)
            probs = log_prob_all.exp()
            actions = sample_categorical(probs.detach().cpu().numpy(), rng.random(b))
            action_tensor = torch.from_numpy(actions).to(device)
            log_probs.append(log_prob_all.gather(1, action_tensor[:, None]).squeeze(1))
            entropies.append(-(probs * log_prob_all).sum(dim=1))
            values.append(value.squeeze(1))

            # The environment step, through the transition tables.
            next_states = np.empty(b, dtype=np.int64)
            visible_next = np.empty((b, NUM_CLASSES), dtype=bool)
            target_visible = np.empty(b, dtype=bool)
            for scene, rows in zip(scenes, groups, strict=True):
                next_states[rows] = scene.next_state[envs.state[rows], actions[rows]]
                visible_next[rows] = scene.visible_class[next_states[rows]]
                target_visible[rows] = scene.visible_class[envs.state[rows], envs.target[rows]]
            success = (actions == DONE) & target_visible
            area = next_area = None
            if config.dita_shaping:
                area = context[np.arange(b), envs.target, 3]
                _, next_context, _ = encode(encoder, scenes, groups, next_states, envs.target)
                next_area = next_context[np.arange(b), envs.target, 3]
            reward = step_rewards(actions, envs.state, next_states, success, visible_next,
                                  envs.parent_probs, envs.seen_parents, rewards_config,
                                  area, next_area)

            # The judge learns from effective Done states of the same rollout.
            if judge_active:
                effective = np.flatnonzero(effective_done(actions, target_detected))
                if len(effective):
                    inputs = np.empty((len(effective), judge.config.input_dim), dtype=np.float32)
                    for scene, rows in zip(scenes, groups, strict=True):
                        mine = np.isin(effective, rows)
                        if mine.any():
                            picked = effective[mine]
                            inputs[mine] = encoder.judge_input(scene, envs.state[picked],
                                                               envs.target[picked])
                    counters["judge_samples"] += len(effective)
                    for batch_inputs, batch_labels in buffer.add(
                            inputs, judge_labels(reward[effective], config.judge_positive_reward)):
                        metrics = judge_update(judge, judge_optimizer, batch_inputs, batch_labels,
                                               config.focal_gamma, device)
                        counters["judge_updates"] += 1
                        logs.judge_line(out, {"judge_update": counters["judge_updates"],
                                              "update": counters["updates"],
                                              "episodes": counters["episodes"], **metrics})

            # Advance; finished episodes (Done or 30 actions) restart with fresh memory.
            envs.steps += 1
            envs.returns += reward
            envs.state = next_states
            done = (actions == DONE) | (envs.steps >= config.max_episode_steps)
            rewards.append(reward)
            dones.append(done)
            counters["env_steps"] += b
            prev_probs = probs.detach()
            finished = np.flatnonzero(done)
            if len(finished):
                finished_returns.extend(envs.returns[finished].tolist())
                finished_success.extend(np.isin(finished, np.flatnonzero(success)).tolist())
                finished_lengths.extend(envs.steps[finished].tolist())
                counters["episodes"] += len(finished)
                envs.start(finished, rng)
                keep = torch.from_numpy(~done).to(device=device, dtype=torch.float32)[:, None]
                hidden = (hidden[0] * keep, hidden[1] * keep)
                prev_probs = prev_probs * keep

        # Bootstrap value of the state after the rollout, then GAE (done = terminal).
        with torch.no_grad():
            scenes, groups = envs.groups()
            detection, context, _ = encode(encoder, scenes, groups, envs.state, envs.target)
            _, next_value, _ = forward(scenes, groups, envs.state,
                                       torch.from_numpy(detection).to(device),
                                       torch.from_numpy(context).to(device), prev_probs, hidden)
        rewards_t = torch.from_numpy(np.stack(rewards)).to(device)
        nonterminal = torch.from_numpy(~np.stack(dones)).to(device=device, dtype=torch.float32)
        values_t = torch.stack(values)
        advantages = torch.zeros_like(rewards_t)
        running = torch.zeros(b, device=device)
        next_v = next_value.squeeze(1)
        for t in reversed(range(config.rollout_steps)):
            delta = rewards_t[t] + config.gamma * next_v * nonterminal[t] - values_t[t].detach()
            running = delta + config.gamma * config.gae_lambda * nonterminal[t] * running
            advantages[t] = running
            next_v = values_t[t].detach()
        returns = advantages + values_t.detach()

        # The loss of the original A3C worker: summed over steps, averaged over episodes.
        policy_loss = -(torch.stack(log_probs) * advantages).sum(0).mean()
        entropy = torch.stack(entropies).sum(0).mean()
        value_loss = (0.5 * (returns - values_t) ** 2).sum(0).mean()
        loss = policy_loss - config.entropy_coef * entropy + config.value_coef * value_loss
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(
            [p for p in policy.parameters() if p.requires_grad], config.max_grad_norm)
        optimizer.step()
        hidden = (hidden[0].detach(), hidden[1].detach())
        counters["updates"] += 1
        line = {"update": counters["updates"], "env_steps": counters["env_steps"],
                "episodes": counters["episodes"], "policy_loss": float(policy_loss.detach()),
                "value_loss": float(value_loss.detach()),
                "entropy": float(entropy.detach()) / config.rollout_steps,
                "grad_norm": float(grad_norm), "finished": len(finished_returns),
                "train_sr": float(np.mean(finished_success)) if finished_success else None,
                "mean_return": float(np.mean(finished_returns)) if finished_returns else None,
                "mean_length": float(np.mean(finished_lengths)) if finished_lengths else None,
                "judge_active": bool(judge_active)}
        logs.train_line(out, line)
        if progress is not None:
            progress({**line, "total_episodes": config.total_episodes})

        last = counters["episodes"] >= config.total_episodes
        if counters["episodes"] >= counters["next_val"] or last:
            val = validate(world, val_specs, options.agent, policy, judge, options.box, config)
            val.update(update=counters["updates"], env_steps=counters["env_steps"],
                       episodes=counters["episodes"])
            logs.val_line(out, val)
            while counters["next_val"] <= counters["episodes"]:
                counters["next_val"] += config.val_interval_episodes
            checkpoint_and_resume_state(val)
            if progress is not None:
                progress({"validation": val})

    counters["wall_seconds"] = time.perf_counter() - started
    counters["cpu_seconds"] = time.process_time() - cpu_started
    atomic_write_json(out / "training.json", {**metadata(), "wall_seconds": round(
        counters["wall_seconds"], 1), "cpu_seconds": round(counters["cpu_seconds"], 1),
        "best_val_sr": counters["best_val_sr"],
        "best_episodes": counters["best_episodes"], "device": str(device),
        "threads": TRAIN_THREADS})
    resume_path.unlink(missing_ok=True)  # finished: nothing to resume (and ~60 MB less)
    return TrainResult(out=out, updates=counters["updates"], env_steps=counters["env_steps"],
                       episodes=counters["episodes"], wall_seconds=counters["wall_seconds"],
                       best_val_sr=counters["best_val_sr"],
                       best_episodes=counters["best_episodes"], validations=validations)


def save_checkpoint(out: Path, policy: MjolnirO, judge: Judge | None, box_rule: str,
                    prior: RelationPrior, embeddings: np.ndarray, metadata: dict) -> None:
    """policy.safetensors (+ judge.safetensors for dita) in ``out``, via agents.checkpoints.

    ``metadata`` holds only deterministic facts, so the same command gives the same bytes.
    """
    from ditaeval.agents import checkpoints

    checkpoints.save_policy(out / "policy.safetensors", policy, box_rule, prior, metadata)
    if judge is not None:
        checkpoints.save_judge(out / "judge.safetensors", judge, embeddings, box_rule, metadata)
