"""Validation on the fixed val episodes and the checkpoints it keeps.

``validate`` runs the current weights through the evaluation loop (``evaluate.rollout``)
as the agent they will ship as; the trainer keeps the checkpoint of the best validation
SR (``save_checkpoint``), whose metadata (``checkpoint_metadata``) holds only
deterministic facts, so the same command gives the same bytes.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import torch

from ditaeval.agents.baselines import BASELINE_AGENTS
from ditaeval.agents.baselines.checkpoint import BaselineCheckpoint, save_baseline
from ditaeval.agents.baselines.networks import MjolnirR, ScenePrior, TargetDrivenVN
from ditaeval.agents.judge.network import Judge
from ditaeval.agents.mjolnir.networks import MjolnirO
from ditaeval.agents.mjolnir.relations import RelationPrior
from ditaeval.agents.registry import build_agent
from ditaeval.evaluate.rollout import evaluate_episodes
from ditaeval.train.config import TrainConfig
from ditaeval.train.state import Counters, Setup, TrainOptions
from ditaeval.world.source import World


def validate(world: World, specs, agent_name: str, policy: MjolnirO | TargetDrivenVN, judge: Judge | None,
             box_rule: str, config: TrainConfig, embeddings: np.ndarray) -> dict:
    """SR / SPL of the current weights on the fixed val episodes (evaluation runner);
    ``embeddings`` [N, E]: the class vectors (a baseline's target embeddings)."""
    was_training = policy.training
    if next(policy.parameters()).device.type != "cpu":  # the agents run on the CPU
        policy = copy.deepcopy(policy).cpu()
        judge = copy.deepcopy(judge).cpu() if judge is not None else None
    policy.eval()
    if judge is not None:
        judge.eval()
    slots = min(config.val_batch_size, len(specs))
    network = policy
    if agent_name in BASELINE_AGENTS:  # the network with the embeddings it reads its targets from
        network = BaselineCheckpoint(model=policy, metadata={"network": agent_name}, embeddings=embeddings,
                                     prior=None)
    agent = build_agent(agent_name, slots, policy=network, judge=judge,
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


def checkpoint_metadata(options: TrainOptions, setup: Setup, counters: Counters,
                        validations: list[dict], val: dict | None = None) -> dict:
    """The checkpoint's caller sections (no wall time: that is in training.json)."""
    config = options.config
    return {"training": {"command": options.command, "agent": options.agent,
                         "seed": options.seed, "preset": config.preset,
                         "config": config.to_json(), "box_rule": options.box,
                         "world": setup.world.describe(setup.train_names),
                         "train_scenes": setup.train_names, "val_scenes": setup.val_names,
                         "val_episodes": len(setup.val_specs), "validations": validations,
                         **({"init_from": setup.init_from} if setup.init_from is not None else {})},
            "steps": {name: getattr(counters, name)
                      for name in ("updates", "env_steps", "episodes", "judge_updates", "judge_samples")},
            "validation": val or {}}


def save_checkpoint(out: Path, policy: MjolnirO | TargetDrivenVN, judge: Judge | None, box_rule: str,
                    prior: RelationPrior, embeddings: np.ndarray, metadata: dict) -> None:
    """policy.safetensors (+ judge.safetensors for dita) in ``out``, in the formats of
    ``agents/mjolnir/checkpoint.py`` and ``agents/judge/checkpoint.py`` (a baseline's:
    ``agents/baselines/checkpoint.save_baseline``).

    ``metadata`` holds only deterministic facts, so the same command gives the same bytes.
    """
    from ditaeval.agents.judge.checkpoint import save_judge
    from ditaeval.agents.mjolnir.checkpoint import save_policy

    if isinstance(policy, TargetDrivenVN):
        save_baseline(out / "policy.safetensors", policy, embeddings,
                      prior if isinstance(policy, MjolnirR | ScenePrior) else None,
                      box_rule if isinstance(policy, MjolnirR) else None, metadata)
        return
    save_policy(out / "policy.safetensors", policy, box_rule, prior, metadata)
    if judge is not None:
        save_judge(out / "judge.safetensors", judge, embeddings, box_rule, metadata)
