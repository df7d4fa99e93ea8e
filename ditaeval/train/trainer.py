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
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ditaeval.agents.agents import build_agent
from ditaeval.agents.base import sample_categorical
from ditaeval.agents.judge_training import effective_done, judge_labels, judge_update
from ditaeval.agents.networks import Judge, MjolnirO
from ditaeval.agents.relations import RelationPrior
from ditaeval.errors import DitaevalError
from ditaeval.evaluate.rollout import evaluate_episodes
from ditaeval.io import atomic_write_json
from ditaeval.train import logs
from ditaeval.train.config import TrainConfig
from ditaeval.train.forward import Groups, encode
from ditaeval.train.resume import RESUME_FILE, save_resume
from ditaeval.train.rewards import step_rewards
from ditaeval.train.state import (
    AGENTS,
    Counters,
    Learner,
    Setup,
    TrainOptions,
    build_learner,
    build_setup,
    restore,
    resume_payload,
)
from ditaeval.world.source import World

TRAIN_THREADS = 1  # a fixed thread count: results must not depend on the machine's cores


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


# -- the rollout --------------------------------------------------------------------------------
@dataclass
class Rollout:
    """T steps of B episodes: per-step tensors [B] (lists of length T) and what finished.

    ``judge_samples``: (judge inputs, labels, episodes finished when they were seen) of
    the effective Done states, in the order they occurred.
    """

    log_probs: list[torch.Tensor] = field(default_factory=list)
    entropies: list[torch.Tensor] = field(default_factory=list)
    values: list[torch.Tensor] = field(default_factory=list)
    rewards: list[np.ndarray] = field(default_factory=list)
    dones: list[np.ndarray] = field(default_factory=list)
    finished_returns: list[float] = field(default_factory=list)
    finished_success: list[bool] = field(default_factory=list)
    finished_lengths: list[int] = field(default_factory=list)
    judge_samples: list[tuple[np.ndarray, np.ndarray, int]] = field(default_factory=list)


def collect_rollout(setup: Setup, learner: Learner, counters: Counters, config: TrainConfig,
                    judge_active: bool) -> Rollout:
    """``config.rollout_steps`` steps of every episode with the current weights.

    The action is sampled from P_con; finished episodes (Done or the step limit) restart
    at once with fresh memory, so every row runs at every step.
    """
    rollout = Rollout()
    envs, env, device = learner.envs, learner.envs.env, setup.device
    rows = envs.rows
    for _ in range(config.rollout_steps):
        groups = env.groups(rows)
        states, targets = env.state.copy(), env.target.copy()
        detection, context, target_detected = encode(setup.encoder, groups, states, targets)
        logits, value, learner.hidden = learner.forward(
            groups, states, torch.from_numpy(detection).to(device),
            torch.from_numpy(context).to(device), learner.prev_probs, learner.hidden)
        log_prob_all = F.log_softmax(logits, dim=1)
        probs = log_prob_all.exp()
        actions = sample_categorical(probs.detach().cpu().numpy(), learner.rng.random(len(rows)))
        rollout.log_probs.append(log_prob_all.gather(1, torch.from_numpy(actions).to(device)[:, None])
                                 .squeeze(1))
        rollout.entropies.append(-(probs * log_prob_all).sum(dim=1))
        rollout.values.append(value.squeeze(1))

        transition = env.step(rows, actions)
        area = next_area = None
        if config.dita_shaping:  # the target's box area share (context column 3), before and after
            _, next_context, _ = encode(setup.encoder, groups, transition.next_state, targets)
            area, next_area = context[rows, targets, 3], next_context[rows, targets, 3]
        reward = step_rewards(actions, states, transition.next_state, transition.success,
                              transition.visible_next, envs.parent_probs, envs.seen_parents,
                              setup.rewards, area, next_area)
        if judge_active:
            _collect_judge_samples(setup, rollout, groups, states, targets, actions, target_detected,
                                   reward, learner.judge.config.input_dim, counters, config)

        envs.returns += reward
        rollout.rewards.append(reward)
        rollout.dones.append(transition.done)
        counters.env_steps += len(rows)
        learner.prev_probs = probs.detach()
        finished = np.flatnonzero(transition.done)
        if len(finished):
            rollout.finished_returns.extend(envs.returns[finished].tolist())
            rollout.finished_success.extend(transition.success[finished].tolist())
            rollout.finished_lengths.extend(env.steps[finished].tolist())
            counters.episodes += len(finished)
            envs.start(finished, learner.rng)
            keep = torch.from_numpy(~transition.done).to(device=device, dtype=torch.float32)[:, None]
            learner.hidden = (learner.hidden[0] * keep, learner.hidden[1] * keep)
            learner.prev_probs = learner.prev_probs * keep
    return rollout


def _collect_judge_samples(setup: Setup, rollout: Rollout, groups: Groups, states: np.ndarray,
                           targets: np.ndarray, actions: np.ndarray, target_detected: np.ndarray,
                           reward: np.ndarray, input_dim: int, counters: Counters,
                           config: TrainConfig) -> None:
    """The step's effective Done states (Done with the target detected) for the judge."""
    effective = np.flatnonzero(effective_done(actions, target_detected))
    if not len(effective):
        return
    inputs = np.empty((len(effective), input_dim), dtype=np.float32)
    for scene, rows in groups:
        mine = np.isin(effective, rows)
        if mine.any():
            picked = effective[mine]
            inputs[mine] = setup.encoder.judge_input(scene, states[picked], targets[picked])
    counters.judge_samples += len(effective)
    rollout.judge_samples.append((inputs, judge_labels(reward[effective], config.judge_positive_reward),
                                  counters.episodes))


# -- returns, losses and the updates ------------------------------------------------------------
def generalized_advantages(rewards: torch.Tensor, nonterminal: torch.Tensor, values: torch.Tensor,
                           next_value: torch.Tensor, gamma: float, gae_lambda: float) -> torch.Tensor:
    """GAE advantages [T, B] from rewards, nonterminal masks and values [T, B] (no
    gradient) and the bootstrap value of the state after the rollout [B]."""
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(next_value)
    next_v = next_value
    for t in reversed(range(rewards.shape[0])):
        delta = rewards[t] + gamma * next_v * nonterminal[t] - values[t]
        running = delta + gamma * gae_lambda * nonterminal[t] * running
        advantages[t] = running
        next_v = values[t]
    return advantages


def bootstrap_value(setup: Setup, learner: Learner) -> torch.Tensor:
    """The critic's value [B] of the states after the rollout (no gradient)."""
    env, rows = learner.envs.env, learner.envs.rows
    with torch.no_grad():
        groups = env.groups(rows)
        detection, context, _ = encode(setup.encoder, groups, env.state, env.target)
        _, value, _ = learner.forward(groups, env.state, torch.from_numpy(detection).to(setup.device),
                                      torch.from_numpy(context).to(setup.device),
                                      learner.prev_probs, learner.hidden)
    return value.squeeze(1)


def a2c_losses(rollout: Rollout, next_value: torch.Tensor, config: TrainConfig,
               device: torch.device) -> dict[str, torch.Tensor]:
    """The original A3C worker's losses: summed over the rollout's steps, averaged over
    the episodes; ``loss`` is what the optimizer minimises."""
    rewards = torch.from_numpy(np.stack(rollout.rewards)).to(device)
    nonterminal = torch.from_numpy(~np.stack(rollout.dones)).to(device=device, dtype=torch.float32)
    values = torch.stack(rollout.values)
    advantages = generalized_advantages(rewards, nonterminal, values.detach(), next_value,
                                        config.gamma, config.gae_lambda)
    returns = advantages + values.detach()
    policy_loss = -(torch.stack(rollout.log_probs) * advantages).sum(0).mean()
    entropy = torch.stack(rollout.entropies).sum(0).mean()
    value_loss = (0.5 * (returns - values) ** 2).sum(0).mean()
    loss = policy_loss - config.entropy_coef * entropy + config.value_coef * value_loss
    return {"loss": loss, "policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy}


def update_policy(learner: Learner, loss: torch.Tensor, config: TrainConfig) -> float:
    """One clipped gradient step; the memory is cut from the graph. Returns the grad norm."""
    learner.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(
        [p for p in learner.policy.parameters() if p.requires_grad], config.max_grad_norm)
    learner.optimizer.step()
    learner.hidden = (learner.hidden[0].detach(), learner.hidden[1].detach())
    return float(grad_norm)


def update_judge(learner: Learner, rollout: Rollout, counters: Counters, config: TrainConfig,
                 out: Path, device: torch.device) -> None:
    """The rollout's judge samples into the buffer; one focal-loss update per full batch."""
    for inputs, labels, episodes in rollout.judge_samples:
        for batch_inputs, batch_labels in learner.buffer.add(inputs, labels):
            metrics = judge_update(learner.judge, learner.judge_optimizer, batch_inputs,
                                   batch_labels, config.focal_gamma, device)
            counters.judge_updates += 1
            logs.judge_line(out, {"judge_update": counters.judge_updates, "update": counters.updates,
                                  "episodes": episodes, **metrics})


def update_line(counters: Counters, rollout: Rollout, losses: dict, grad_norm: float,
                config: TrainConfig, judge_active: bool) -> dict:
    """The update's line of ``logs/train.jsonl``."""
    def mean(values):
        return float(np.mean(values)) if values else None

    return {"update": counters.updates, "env_steps": counters.env_steps,
            "episodes": counters.episodes, "policy_loss": float(losses["policy_loss"].detach()),
            "value_loss": float(losses["value_loss"].detach()),
            "entropy": float(losses["entropy"].detach()) / config.rollout_steps,
            "grad_norm": grad_norm, "finished": len(rollout.finished_returns),
            "train_sr": mean(rollout.finished_success), "mean_return": mean(rollout.finished_returns),
            "mean_length": mean(rollout.finished_lengths), "judge_active": bool(judge_active)}


# -- validation ---------------------------------------------------------------------------------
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


# -- checkpoints and the resume state -----------------------------------------------------------
def checkpoint_metadata(options: TrainOptions, setup: Setup, counters: Counters,
                        validations: list[dict], val: dict | None = None) -> dict:
    """The checkpoint's caller sections (no wall time: that is in training.json)."""
    config = options.config
    return {"training": {"command": options.command, "agent": options.agent,
                         "seed": options.seed, "preset": config.preset,
                         "config": config.to_json(), "box_rule": options.box,
                         "world": setup.world.describe(setup.train_names),
                         "train_scenes": setup.train_names, "val_scenes": setup.val_names,
                         "val_episodes": len(setup.val_specs), "validations": validations},
            "steps": {name: getattr(counters, name)
                      for name in ("updates", "env_steps", "episodes", "judge_updates", "judge_samples")},
            "validation": val or {}}


def save_checkpoint(out: Path, policy: MjolnirO, judge: Judge | None, box_rule: str,
                    prior: RelationPrior, embeddings: np.ndarray, metadata: dict) -> None:
    """policy.safetensors (+ judge.safetensors for dita) in ``out``, via agents.checkpoints.

    ``metadata`` holds only deterministic facts, so the same command gives the same bytes.
    """
    from ditaeval.agents import checkpoints

    checkpoints.save_policy(out / "policy.safetensors", policy, box_rule, prior, metadata)
    if judge is not None:
        checkpoints.save_judge(out / "judge.safetensors", judge, embeddings, box_rule, metadata)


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


def _check_out_folder(options: TrainOptions) -> None:
    out = Path(options.out)
    if options.agent not in AGENTS:
        raise DitaevalError(f"unknown agent {options.agent!r} to train: use one of {', '.join(AGENTS)}")
    if options.resume and not (out / RESUME_FILE).is_file():
        raise DitaevalError(f"{out}: no training state to resume ({RESUME_FILE} missing)")
    if not options.resume and out.exists() and any(out.iterdir()):
        raise DitaevalError(f"{out} already holds files: pick a new --out, or pass --resume "
                            f"to continue the training there")


# -- the trainer --------------------------------------------------------------------------------
def train(options: TrainOptions, progress: Callable[[dict], None] | None = None) -> TrainResult:
    """Train ``options.agent`` as configured; write checkpoints and logs under ``out``.

    ``progress(event)`` is called after every update (the update's log line) and after
    every validation (``{"validation": ...}``); an exception raised there (e.g. Ctrl-C)
    stops the training, which ``resume=True`` continues from the last checkpoint.
    """
    _check_out_folder(options)
    with _deterministic_torch(options.seed):
        return _train(options, progress)


def _train(options: TrainOptions, progress: Callable[[dict], None] | None) -> TrainResult:
    config, out = options.config, Path(options.out)
    setup = build_setup(options)
    learner = build_learner(options, setup)
    device = setup.device
    counters, validations = Counters(next_val=config.val_interval_episodes), []
    out.mkdir(parents=True, exist_ok=True)
    if options.resume:
        counters, validations = restore(options, learner, device)
        logs.truncate(out, counters.updates)
    else:
        learner.envs.start(learner.envs.rows, learner.rng)
        logs.start(out)
    started = time.perf_counter() - counters.wall_seconds
    cpu_started = time.process_time() - counters.cpu_seconds
    judge_phase_end = config.judge_joint_fraction * config.total_episodes

    while counters.episodes < config.total_episodes:
        # 1. Rollout with the current weights; the judge learns from its effective Done states.
        judge_active = learner.judge is not None and counters.episodes < judge_phase_end
        rollout = collect_rollout(setup, learner, counters, config, judge_active)
        if judge_active:
            update_judge(learner, rollout, counters, config, out, device)

        # 2. Advantages (GAE, bootstrapped after the rollout), losses, one policy update.
        losses = a2c_losses(rollout, bootstrap_value(setup, learner), config, device)
        grad_norm = update_policy(learner, losses["loss"], config)
        counters.updates += 1
        line = update_line(counters, rollout, losses, grad_norm, config, judge_active)
        logs.train_line(out, line)
        if progress is not None:
            progress({**line, "total_episodes": config.total_episodes})

        # 3. Validation at intervals: the best checkpoint by val SR, the resume state.
        last = counters.episodes >= config.total_episodes
        if counters.episodes >= counters.next_val or last:
            val = validate(setup.world, setup.val_specs, options.agent, learner.policy,
                           learner.judge, options.box, config)
            val.update(update=counters.updates, env_steps=counters.env_steps,
                       episodes=counters.episodes)
            logs.val_line(out, val)
            while counters.next_val <= counters.episodes:
                counters.next_val += config.val_interval_episodes
            counters.wall_seconds = time.perf_counter() - started
            counters.cpu_seconds = time.process_time() - cpu_started
            validations.append(val)
            if val["sr"] > counters.best_val_sr:
                counters.best_val_sr, counters.best_episodes = val["sr"], counters.episodes
                save_checkpoint(out, learner.policy, learner.judge, options.box, setup.prior,
                                setup.embeddings, checkpoint_metadata(options, setup, counters,
                                                                      validations, val))
            save_resume(out / RESUME_FILE, resume_payload(options, learner, counters, validations))
            logs.write_tables_and_figures(out)
            if progress is not None:
                progress({"validation": val})

    counters.wall_seconds = time.perf_counter() - started
    counters.cpu_seconds = time.process_time() - cpu_started
    atomic_write_json(out / "training.json", {
        **checkpoint_metadata(options, setup, counters, validations),
        "wall_seconds": round(counters.wall_seconds, 1), "cpu_seconds": round(counters.cpu_seconds, 1),
        "best_val_sr": counters.best_val_sr, "best_episodes": counters.best_episodes,
        "device": str(device), "threads": TRAIN_THREADS})
    (out / RESUME_FILE).unlink(missing_ok=True)  # finished: nothing to resume (and ~60 MB less)
    return TrainResult(out=out, updates=counters.updates, env_steps=counters.env_steps,
                       episodes=counters.episodes, wall_seconds=counters.wall_seconds,
                       best_val_sr=counters.best_val_sr, best_episodes=counters.best_episodes,
                       validations=validations)
