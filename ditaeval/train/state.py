"""What a training run holds: its options, the fixed setup, the learner (networks,
optimizers, episodes, memory, draws) and its counters; how they are built, and how the
resume state saves and restores them."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ditaeval.agents.baselines import BASELINE_AGENTS
from ditaeval.agents.baselines.agent import BaselineInputs, training_network
from ditaeval.agents.baselines.networks import TargetDrivenVN
from ditaeval.agents.judge.network import Judge, JudgeConfig
from ditaeval.agents.judge.training import JudgeBuffer
from ditaeval.agents.mjolnir.embeddings import world_embeddings
from ditaeval.agents.mjolnir.encoding import ObservationEncoder
from ditaeval.agents.mjolnir.networks import MjolnirConfig, MjolnirO
from ditaeval.agents.mjolnir.relations import RelationPrior
from ditaeval.errors import DitaevalError
from ditaeval.io import dumps_json, portable_path
from ditaeval.train.baseline_forward import BaselineForward
from ditaeval.train.config import SAVE_EVERY_SECONDS, TrainConfig
from ditaeval.train.forward import PolicyForward
from ditaeval.train.resume import RESUME_FILE, load_resume
from ditaeval.train.rewards import RewardConfig
from ditaeval.train.savn_training import SavnForward
from ditaeval.train.training_episodes import EpisodeRules, TrainingEpisodes, limit_per_room, parent_table
from ditaeval.world.build import build_missing
from ditaeval.world.classes import NUM_CLASSES
from ditaeval.world.episodes import EpisodeSpec, sample_episodes
from ditaeval.world.scene import NUM_ACTIONS, Scene
from ditaeval.world.source import World

AGENTS = ("mjolnir-o", "dita", *BASELINE_AGENTS)
# The box rule of the context matrices (MJOLNIR-o, DITA, MJOLNIR-r; the other baselines read none).
DEFAULT_BOX = {"dita": "largest"}


@dataclass
class TrainOptions:
    """One training run. ``command`` is recorded in the checkpoint metadata."""

    agent: str
    config: TrainConfig
    out: Path
    box_rule: str | None = None  # None: largest for dita, mean for the others
    seed: int = 0
    resume: bool = False
    device: str = "cpu"
    command: str = ""
    data_dir: Path | None = None
    cache_dir: Path | None = None
    world_seed: int = 0
    train_scenes: list[str] | None = None  # None: the world's train split
    val_scenes: list[str] | None = None  # None: the world's val split
    # A checkpoint folder (policy.safetensors, + judge.safetensors for dita) whose weights
    # the run starts from instead of its seeded init: a continuation of a finished training
    # with a fresh optimiser, fresh episodes and this config (e.g. an annealed learning rate).
    init_from: Path | None = None
    # The resume state is saved at every validation and, between them, once this many
    # seconds have passed since the last save (None: at validations only; 0: every update).
    # It does not change what the training computes, so the recorded command leaves it out.
    save_every_seconds: float | None = SAVE_EVERY_SECONDS

    @property
    def box(self) -> str:
        return self.box_rule or DEFAULT_BOX.get(self.agent, "mean")


@dataclass
class Setup:
    """What stays fixed during a run: the world, the scenes, the val episodes, the encoder."""

    world: World
    train_names: list[str]
    val_names: list[str]
    train_scenes: list[Scene]
    val_specs: list[EpisodeSpec]
    embeddings: np.ndarray
    encoder: ObservationEncoder
    prior: RelationPrior
    rewards: RewardConfig
    device: torch.device
    init_from: dict | None = None  # the checkpoint the weights started from (``warm_start``)


@dataclass
class Learner:
    """What changes: the networks, their optimizers, the episodes, the memory, the draws."""

    policy: MjolnirO | TargetDrivenVN
    forward: PolicyForward | BaselineForward | SavnForward
    optimizer: torch.optim.Optimizer
    episodes: TrainingEpisodes  # the training episodes of the columns; .env their VectorEnv
    hidden: tuple[torch.Tensor, torch.Tensor]
    prev_probs: torch.Tensor
    rng: np.random.Generator
    judge: Judge | None = None
    judge_optimizer: torch.optim.Optimizer | None = None
    buffer: JudgeBuffer | None = None


@dataclass
class Counters:
    updates: int = 0
    env_steps: int = 0
    episodes: int = 0
    judge_updates: int = 0
    judge_samples: int = 0
    next_val: int = 0
    best_val_sr: float = -1.0
    best_episodes: int = 0
    wall_seconds: float = 0.0
    cpu_seconds: float = 0.0


def gcn_dtype(precision: str) -> torch.dtype:
    """The dtype of the trained GCN's GEMMs; ``auto``: bfloat16 where the CPU has native
    bf16 units (oneDNN says so), else float32."""
    if precision == "auto":
        native = torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported()
        precision = "bfloat16" if native else "float32"
    return torch.bfloat16 if precision == "bfloat16" else torch.float32


def build_setup(options: TrainOptions) -> Setup:
    """World, scenes and the fixed validation episodes (the val split, never test)."""
    config = options.config
    _refuse_mjolnir_only_levers(options.agent, config)  # before the world is opened
    device = torch.device(options.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise DitaevalError("--device cuda: no CUDA device is available; use --device cpu")
    world = World.open(options.data_dir, options.cache_dir, options.world_seed)
    train_names = limit_per_room(world.scene_names("train", options.train_scenes),
                                 config.scenes_per_room)
    val_names = limit_per_room(world.scene_names("val", options.val_scenes), config.scenes_per_room)
    build_missing(world, train_names + val_names)  # on every core, before the first load
    embeddings = world_embeddings(world)
    return Setup(world=world, train_names=train_names, val_names=val_names,
                 train_scenes=[world.load(name) for name in train_names],
                 val_specs=sample_episodes(world, val_names, config.val_per_scene, config.val_seed),
                 embeddings=embeddings, encoder=ObservationEncoder(embeddings, options.box),
                 prior=RelationPrior.for_world(world, train_names),
                 rewards=RewardConfig(config.step_penalty, config.success_reward,
                                      config.parent_shaping, config.dita_shaping,
                                      config.blocked_move_penalty),
                 device=device)


def build_learner(options: TrainOptions, setup: Setup) -> Learner:
    """Seeded networks and optimizers, and B fresh memories (episodes start separately)."""
    config, device, embeddings = options.config, setup.device, setup.embeddings
    if options.agent in BASELINE_AGENTS:
        policy = training_network(options.agent, setup.train_scenes[0], embeddings,
                                  setup.prior.adjacency).to(device)
        inputs = BaselineInputs.of(policy, embeddings, options.box)
        if options.agent == "savn":
            if config.bootstrap_truncated:
                raise DitaevalError("savn trains without bootstrap_truncated (its columns step together)")
            forward = SavnForward(policy, inputs, device, config.num_envs)
        else:
            forward = BaselineForward(policy, inputs, device, gcn_dtype(config.gcn_precision))
    else:
        network = MjolnirConfig(num_classes=NUM_CLASSES, embed_dim=embeddings.shape[1],
                                action_feedback=config.action_feedback)
        policy = MjolnirO(network, embeddings, setup.prior.adjacency).to(device)
        forward = PolicyForward(policy, config.train_gcn, device, gcn_dtype(config.gcn_precision))
    optimizer = torch.optim.Adam([p for p in policy.parameters() if p.requires_grad],
                                 lr=config.learning_rate, amsgrad=config.amsgrad)
    learner = Learner(
        policy=policy, forward=forward, optimizer=optimizer,
        episodes=TrainingEpisodes(setup.train_scenes, parent_table(setup.prior, setup.train_scenes),
                              config.num_envs, EpisodeRules.of(config)),
        hidden=tuple(t.to(device) for t in policy.initial_state(config.num_envs)),
        prev_probs=torch.zeros(config.num_envs, NUM_ACTIONS + int(config.action_feedback), device=device),
        rng=np.random.default_rng(np.random.SeedSequence([options.seed, 0x7A1])))
    if options.agent == "dita":
        frame_dim = setup.encoder.frame_dim(setup.train_scenes[0])
        learner.judge = Judge(JudgeConfig(embed_dim=embeddings.shape[1], frame_dim=frame_dim,
                                          area_scale=config.judge_area_scale,
                                          box_geometry=config.judge_box_geometry)).to(device)
        learner.judge_optimizer = torch.optim.Adam(learner.judge.parameters(),
                                                   lr=config.judge_learning_rate)
        learner.buffer = JudgeBuffer(config.judge_buffer, learner.judge.config.input_dim)
    return learner


# The levers that change what MJOLNIR-o's network reads (its boxes, its last action): the
# baselines' networks read the frame map (which a mirror would have to flip) and take no
# failure bit.
MJOLNIR_ONLY_LEVERS = ("mirror_share", "action_feedback")


def _refuse_mjolnir_only_levers(agent: str, config: TrainConfig) -> None:
    """One line for a baseline asked to train with a lever only MJOLNIR-o and DITA have."""
    for name in MJOLNIR_ONLY_LEVERS:
        if agent in BASELINE_AGENTS and getattr(config, name):
            raise DitaevalError(f"{name} applies to mjolnir-o and dita only; {agent} trains without it")


def same_config(recorded: str, config: TrainConfig) -> bool:
    """Whether ``recorded`` (the JSON of a resume state's config) is ``config``; a setting
    added since it was written counts as recorded at its default (so a run started before
    the navigation levers resumes while they stay off)."""
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig) if f.default is not dataclasses.MISSING}
    current = json.loads(dumps_json(config.to_json()))
    stored = json.loads(recorded)
    missing = {name: json.loads(dumps_json(defaults[name])) for name in set(current) - set(stored)
               if name in defaults}
    return {**missing, **stored} == current


WARM_START_AGENTS = ("mjolnir-o", "dita")


def warm_start(options: TrainOptions, learner: Learner, setup: Setup) -> dict:
    """Load ``options.init_from``'s weights into the freshly built ``learner`` (its optimiser
    state stays fresh); refuse a checkpoint of another network, box rule, class embeddings
    or judge config with a one-line error. Returns what the checkpoints record of it."""
    from ditaeval.agents.checkpoints import tensors_sha256
    from ditaeval.agents.judge.checkpoint import load_judge
    from ditaeval.agents.mjolnir.checkpoint import load_policy
    from ditaeval.agents.mjolnir.embeddings import embedding_hash

    folder = Path(options.init_from)
    if options.agent not in WARM_START_AGENTS:
        raise DitaevalError(f"--init-from: only {' and '.join(WARM_START_AGENTS)} start from a checkpoint")
    policy_path = folder / "policy.safetensors"
    if not policy_path.is_file():
        raise DitaevalError(f"--init-from {folder}: no policy.safetensors there; give a checkpoint "
                            f"folder such as checkpoints/{options.agent}")
    policy = load_policy(policy_path)
    if policy.box_rule != options.box:
        raise DitaevalError(f"--init-from {folder}: its policy reads {policy.box_rule} boxes, this run "
                            f"{options.box}; pass --box {policy.box_rule} or another checkpoint")
    if embedding_hash(setup.embeddings) != policy.metadata.get("embedding_sha256"):
        raise DitaevalError(f"--init-from {folder}: its policy was trained on other class embeddings "
                            f"than this world's")
    if policy.model.config != learner.policy.config:
        raise DitaevalError(f"--init-from {folder}: its policy has another network config than this run's "
                            f"(action_feedback {policy.model.config.action_feedback}); use a matching setting")
    learner.policy.load_state_dict(policy.model.state_dict())
    record = {"path": folder.as_posix(), "policy_sha256": tensors_sha256(policy.model.state_dict()),
              "episodes": policy.metadata.get("steps", {}).get("episodes")}
    if learner.judge is not None:
        judge_path = folder / "judge.safetensors"
        if not judge_path.is_file():
            raise DitaevalError(f"--init-from {folder}: no judge.safetensors there; dita starts from "
                                f"a dita checkpoint folder")
        judge = load_judge(judge_path, learner.judge.config.frame_dim,
                           embedding_sha256=policy.metadata.get("embedding_sha256"))
        if judge.model.config != learner.judge.config:
            raise DitaevalError(f"--init-from {folder}: its judge has another config than this "
                                f"preset's (area scale, box geometry); use a matching preset")
        learner.judge.load_state_dict(judge.model.state_dict())
        record["judge_sha256"] = tensors_sha256(judge.model.state_dict())
    return record


def world_record(options: TrainOptions, setup: Setup) -> dict:
    """The world a training runs in (data, world seed, train and val scenes): a resume in
    another one is refused."""
    builtin = options.data_dir is None
    return {"data_dir": None if builtin else portable_path(options.data_dir),
            "world_seed": options.world_seed if builtin else None, "train_scenes": list(setup.train_names),
            "val_scenes": list(setup.val_names)}


def resume_payload(options: TrainOptions, setup: Setup, learner: Learner, counters: Counters,
                   validations: list[dict]) -> dict:
    """Everything ``--resume`` needs to continue exactly where the run stopped, with the
    world it ran in and the warm start's record (``Setup.init_from``)."""
    init_from = setup.init_from
    payload = {"world": json.dumps(world_record(options, setup)),
               "policy": learner.policy.state_dict(), "optimizer": learner.optimizer.state_dict(),
               "envs": learner.episodes.state_dict(), "h": learner.hidden[0].cpu(),
               "c": learner.hidden[1].cpu(), "prev_probs": learner.prev_probs.cpu(),
               "rng": json.dumps(learner.rng.bit_generator.state),
               "counters": json.dumps(asdict(counters)), "validations": json.dumps(validations),
               "config": dumps_json(options.config.to_json()), "agent": options.agent,
               "box_rule": options.box, "seed": options.seed, "init_from": json.dumps(init_from)}
    if isinstance(learner.forward, SavnForward):  # the episodes' adaptations
        payload["savn"] = learner.forward.state()
    if learner.judge is not None:
        payload.update(judge=learner.judge.state_dict(),
                       judge_optimizer=learner.judge_optimizer.state_dict(),
                       judge_buffer=learner.buffer.state())
    return payload


def _refuse_another_world(options: TrainOptions, setup: Setup, state: dict) -> None:
    """A resume state made in another world (data, world seed, train or val scenes) is a
    one-line refusal: its episodes index other scenes, and its validations are of other
    episodes. (States written before the world was recorded are not checked.)"""
    if "world" not in state:
        return
    made, now = json.loads(state["world"]), world_record(options, setup)
    for key, flag in (("data_dir", "--data-dir"), ("world_seed", "--world-seed"),
                      ("train_scenes", "--train-scenes"), ("val_scenes", "--val-scenes")):
        if made[key] != now[key]:
            def shown(value):
                return ",".join(value) if isinstance(value, list) else value

            raise DitaevalError(f"{options.out}: was trained with {flag} {shown(made[key])}, not "
                                f"{shown(now[key])}; resume with the same one, or use a new --out")


def restore(options: TrainOptions, setup: Setup, learner: Learner, device: torch.device
            ) -> tuple[Counters, list[dict], dict | None]:
    """Load the resume state into ``learner``; refuse one made with other settings or in
    another world. Returns the counters, the validations so far and the warm start's record
    (None: seeded init)."""
    state = load_resume(Path(options.out) / RESUME_FILE)
    _refuse_another_world(options, setup, state)
    init_from = json.loads(state.get("init_from", "null"))
    started_from = None if init_from is None else init_from["path"]
    asked_from = None if options.init_from is None else Path(options.init_from).as_posix()
    if not same_config(state["config"], options.config) or state["agent"] != options.agent \
            or state["box_rule"] != options.box or int(state["seed"]) != options.seed \
            or started_from != asked_from:
        raise DitaevalError(f"{options.out}: was trained with other settings (agent, preset, box, "
                            f"seed, --init-from); resume with the same ones, or use a new --out")
    learner.policy.load_state_dict(state["policy"])
    learner.optimizer.load_state_dict(state["optimizer"])
    if learner.judge is not None:
        learner.judge.load_state_dict(state["judge"])
        learner.judge_optimizer.load_state_dict(state["judge_optimizer"])
        learner.buffer.load_state(state["judge_buffer"])
    if isinstance(learner.forward, SavnForward):
        learner.forward.load_state(state["savn"])
    learner.episodes.load_state_dict(state["envs"])
    learner.hidden = (state["h"].to(device), state["c"].to(device))
    learner.prev_probs = state["prev_probs"].to(device)
    learner.rng.bit_generator.state = json.loads(state["rng"])
    return Counters(**json.loads(state["counters"])), json.loads(state["validations"]), init_from
