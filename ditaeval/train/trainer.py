"""Batched actor-critic with GAE (A2C, the original A3C's synchronous form, or PPO), plus
DITA's judge.

``num_envs`` training episodes advance together through a ``VectorEnv``; every
``rollout_steps`` steps the rollout, collected without gradients (``rollout.py``), is
replayed with gradients (``replay``: the GCN's detection part of all its rows at once, each
unique detection row once; then the LSTM step by step from the rollout's memory) and
updates the weights:

- ``a2c``: one step on the whole rollout. Why it is A3C in expectation: each A3C worker
  computes the n-step actor-critic gradient of its own rollout and applies it to the
  shared weights; here the B rollouts are taken with the same weights and their gradients
  averaged before one update: an unbiased estimate of the same expected gradient with B
  times less variance and no staleness. Per-step losses are summed over the rollout and
  averaged over the episodes, so ``paper`` (8 envs, rollout 50, lr 1e-4) takes steps of
  the size of one A3C worker's; the original's episodes end within 30 steps, so its
  50-step rollouts are whole episodes, which GAE with the done masks reproduces.
- ``ppo``: ``ppo_epochs`` passes of clipped-surrogate steps over ``ppo_minibatches``
  minibatches of whole episode columns (Schulman et al. 2017; recurrent, as CleanRL's
  ppo_atari_lstm), advantages normalised per minibatch.

Training episodes are sampled as the original: a random training scene, a random
horizon-0 start from which the target is reachable and not yet visible, a random target
among the room's targets present in the scene, at most 30 actions. The policy's action
is sampled from its full distribution P_con (the judge never acts in training). The
judge learns in parallel from the same rollouts (``agents.judge.training``) during the
first ``judge_joint_fraction`` of the episodes, then stays frozen. With
``bootstrap_truncated`` an episode cut by the step limit bootstraps its last value
instead of counting as ended there.

The navigation levers (``config.py``, all off by default): ``mirror_share`` and
``action_feedback`` act in ``rollout.py``, ``blocked_move_penalty`` in ``rewards.py``,
``long_horizon_share`` in ``training_episodes.py``, ``entropy_coef_final`` here (the entropy
weight per update, ``losses.entropy_coefficient``).

``train_gcn = False`` keeps the GCN's weights (A, W0-W3) at their seeded initial values:
its detection-only part then depends on the detection pattern alone and is read from a
per-scene table (``forward.PolicyForward``). With ``train_gcn`` every weight learns; its
GEMMs run in ``gcn_precision`` (bfloat16 is about 3x faster on CPUs with bf16 units).
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ditaeval.agents.judge.training import judge_update, stop_if_non_finite
from ditaeval.errors import DitaevalError
from ditaeval.io import LOCK_FILE, atomic_write_json, exclusive_folder
from ditaeval.native_memory import release_freed_memory
from ditaeval.train import logs
from ditaeval.train.config import TrainConfig
from ditaeval.train.distributed import Workers, joined
from ditaeval.train.losses import (
    a2c_losses,
    entropy_coefficient,
    explained_variance,
    generalized_advantages,
    ppo_losses,
    variance_sums,
)
from ditaeval.train.resume import RESUME_FILE, save_resume
from ditaeval.train.rollout import Rollout, bootstrap_value, collect_rollout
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
    warm_start,
)
from ditaeval.train.stopping import SaveSchedule, Stopped
from ditaeval.train.validation import checkpoint_metadata, save_checkpoint, validate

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


# -- advantages and the replay (the losses: losses.py) ---------------------------------------
def replay(learner: Learner, rollout: Rollout, columns: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """The rollout's steps for the episodes ``columns`` (int [b]) under the current weights,
    with gradients: log-probabilities [T, b, 6] and values [T, b] (the network's forward's
    ``replay``: all rows' inputs at once, the LSTM's recurrence step by step)."""
    logits, values = learner.forward.replay(rollout, columns, learner.episodes.env.scenes)
    return F.log_softmax(logits, dim=2), values


def advantages_and_returns(rollout: Rollout, next_value: torch.Tensor, config: TrainConfig,
                           device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """GAE advantages and the value targets (advantage + collected value), both [T, B]."""
    rewards = torch.from_numpy(np.stack(rollout.rewards)).to(device)
    nonterminal = torch.from_numpy(~np.stack(rollout.dones)).to(device=device, dtype=torch.float32)
    values = torch.stack(rollout.values)
    advantages = generalized_advantages(rewards, nonterminal, values, next_value, config.gamma,
                                        config.gae_lambda)
    return advantages, advantages + values


def update_policy(learner: Learner, rollout: Rollout, next_value: torch.Tensor,
                  config: TrainConfig, device: torch.device, workers: Workers | None = None,
                  entropy_coef: float | None = None) -> dict[str, float]:
    """The gradient steps of one rollout; returns the mean of each loss and the grad norm.

    ``entropy_coef``: this update's weight of the entropy bonus (None: ``config.entropy_coef``;
    the trainer passes ``losses.entropy_coefficient``).

    ``a2c``: one step on the whole rollout (the original's update). ``ppo``:
    ``ppo_epochs`` passes, each over ``ppo_minibatches`` minibatches of whole episode
    columns (the LSTM needs its steps in order), of clipped-surrogate steps. With several
    processes (``workers``) each replays its columns of a minibatch and the gradients are
    summed before the step (``distributed``).
    """
    advantages, returns = advantages_and_returns(rollout, next_value, config, device)
    entropy_coef = config.entropy_coef if entropy_coef is None else entropy_coef
    actions = torch.from_numpy(np.stack(rollout.actions)).to(device)
    old_log_probs = torch.stack(rollout.log_probs)
    workers = workers or Workers(actions.shape[1])
    num_envs = workers.num_envs
    names = ("loss", "policy_loss", "value_loss", "entropy") + (("clip_fraction", "approx_kl")
                                                                 if config.algorithm == "ppo" else ())
    if config.algorithm == "a2c":
        schedule = [[np.arange(num_envs)]]
    else:
        schedule = [np.array_split(learner.rng.permutation(num_envs), config.ppo_minibatches)
                    for _ in range(config.ppo_epochs)]
    totals: dict[str, float] = {}
    parameters = [p for p in learner.policy.parameters() if p.requires_grad]
    for epoch in schedule:
        for columns in epoch:
            mine = workers.local_columns(columns)  # the minibatch's columns this process steps (all, in one)
            index = torch.from_numpy(mine).to(device)
            if config.algorithm == "ppo":
                minibatch_advantages = workers.normalised(advantages[:, index])
            learner.optimizer.zero_grad(set_to_none=True)
            losses = None
            if len(mine):
                log_probs_all, values = replay(learner, rollout, mine)
                if config.algorithm == "a2c":
                    losses = a2c_losses(log_probs_all, values, actions[:, index], advantages[:, index],
                                        returns[:, index], config, entropy_coef)
                else:
                    losses = ppo_losses(log_probs_all, values, actions[:, index], old_log_probs[:, index],
                                        minibatch_advantages, returns[:, index], config, entropy_coef)
                losses["loss"].backward()
            losses = workers.summed_gradients(parameters, losses, len(mine) / len(columns), names)
            losses["grad_norm"] = torch.nn.utils.clip_grad_norm_(parameters, config.max_grad_norm)
            stop_if_non_finite({name: value.detach() for name, value in losses.items()}, "the policy's")
            learner.optimizer.step()
            for name, value in losses.items():
                totals[name] = totals.get(name, 0.0) + float(value.detach())
    # Once per update: a step that made a weight non-finite makes the next step's loss so.
    stop_if_non_finite(dict(learner.policy.named_parameters()), "the policy's weight")
    learner.hidden = (learner.hidden[0].detach(), learner.hidden[1].detach())
    steps = sum(len(epoch) for epoch in schedule)
    means = {name: total / steps for name, total in totals.items()}
    # Of the value targets by the values the rollout was collected with (every process's columns).
    means["explained_variance"] = explained_variance(workers.summed(variance_sums(torch.stack(rollout.values),
                                                                                  returns)))
    return means


def _set_learning_rate(learner: Learner, config: TrainConfig, counters: Counters) -> None:
    """``constant``, or ``linear``: falling from the configured rate to 0 over the episodes."""
    rate = config.learning_rate
    if config.lr_schedule == "linear":
        rate *= max(0.0, 1.0 - counters.episodes / config.total_episodes)
    for group in learner.optimizer.param_groups:
        group["lr"] = rate


def update_judge(learner: Learner, rollout: Rollout, counters: Counters, config: TrainConfig,
                 out: Path | None, device: torch.device) -> None:
    """The rollout's judge samples into the buffer; one focal-loss update per full batch,
    logged in ``out`` (None: not logged, another process writes the logs)."""
    for inputs, labels, episodes, _ in rollout.judge_samples:
        for batch_inputs, batch_labels in learner.buffer.add(inputs, labels):
            metrics = judge_update(learner.judge, learner.judge_optimizer, batch_inputs,
                                   batch_labels, config.focal_gamma, device)
            counters.judge_updates += 1
            if out is not None:
                    logs.judge_line(out, {"judge_update": counters.judge_updates, "update": counters.updates,
                                      "episodes": episodes, **metrics})


def update_line(counters: Counters, rollout: Rollout, losses: dict[str, float],
                judge_active: bool) -> dict:
    """The update's line of ``logs/train.jsonl`` (losses: means over the update's steps)."""
    def mean(values):
        return float(np.mean(values)) if values else None

    return {"update": counters.updates, "env_steps": counters.env_steps,
            "episodes": counters.episodes, "policy_loss": losses["policy_loss"],
            "value_loss": losses["value_loss"], "entropy": losses["entropy"],
            "grad_norm": losses["grad_norm"], "clip_fraction": losses.get("clip_fraction"),
            "approx_kl": losses.get("approx_kl"), "explained_variance": losses.get("explained_variance"),
            "finished": len(rollout.finished_returns),
            "train_sr": mean(rollout.finished_success), "mean_return": mean(rollout.finished_returns),
            "mean_length": mean(rollout.finished_lengths), "judge_active": bool(judge_active)}


@contextlib.contextmanager
def _deterministic_torch(seed: int, device: str):
    """One thread, deterministic kernels, a seeded generator; restored afterwards.

    On CUDA cuBLAS is deterministic with a fixed workspace only (set before its first
    use), and a kernel without a deterministic CUDA version warns instead of stopping.
    """
    threads = torch.get_num_threads()
    deterministic = torch.are_deterministic_algorithms_enabled()
    warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    if device == "cuda":
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.set_num_threads(TRAIN_THREADS)
    torch.use_deterministic_algorithms(True, warn_only=device == "cuda")
    torch.manual_seed(seed)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic, warn_only=warn_only)


# What a training writes before its first resume state: a folder holding only these (and no
# training.json) was stopped before anything could be resumed, so a rerun starts it over.
UNRESUMABLE_START = {"logs", "policy.safetensors", "judge.safetensors", LOCK_FILE}


def _check_out_folder(options: TrainOptions) -> None:
    out = Path(options.out)
    if options.agent not in AGENTS:
        raise DitaevalError(f"unknown agent {options.agent!r} to train: use one of {', '.join(AGENTS)}")
    entries = {p.name for p in out.iterdir()} if out.is_dir() else set()
    started_only = entries <= UNRESUMABLE_START
    if options.resume and not (out / RESUME_FILE).is_file():
        hint = ("it stopped before its first validation saved one: train again without --resume to "
                "start it over" if entries and started_only else "nothing was trained there")
        raise DitaevalError(f"{out}: no training state to resume ({RESUME_FILE} missing); {hint}")
    if not options.resume and not started_only:
        raise DitaevalError(f"{out} already holds files: pick a new --out, or pass --resume "
                            f"to continue the training there")


# -- the trainer --------------------------------------------------------------------------------
def _clocks(counters: Counters, started: tuple[float, float]) -> None:
    """The wall and CPU seconds so far into ``counters``; ``started``: the wall and CPU
    clocks' readings at the training's start (less the time of the runs before a resume)."""
    counters.wall_seconds = time.perf_counter() - started[0]
    counters.cpu_seconds = time.process_time() - started[1]


def _save_state(options: TrainOptions, setup: Setup, learner: Learner, counters: Counters,
                validations: list[dict]) -> None:
    """``resume.pt``: everything ``--resume`` continues from (``learner`` with every
    process's columns)."""
    save_resume(Path(options.out) / RESUME_FILE, resume_payload(options, setup, learner, counters, validations))


def _validate_and_save(options: TrainOptions, setup: Setup, learner: Learner, counters: Counters,
                       validations: list[dict], started: tuple[float, float],
                       progress: Callable[[dict], None] | None) -> None:
    """The val line, the best checkpoint by val SR and the resume state; ``started``: the
    wall and CPU clocks' readings at the training's start."""
    config, out = options.config, Path(options.out)
    val = validate(setup.world, setup.val_specs, options.agent, learner.policy, learner.judge,
                   options.box, config, setup.embeddings)
    val.update(update=counters.updates, env_steps=counters.env_steps, episodes=counters.episodes)
    logs.val_line(out, val)
    _clocks(counters, started)
    validations.append(val)
    if val["sr"] > counters.best_val_sr:
        counters.best_val_sr, counters.best_episodes = val["sr"], counters.episodes
        save_checkpoint(out, learner.policy, learner.judge, options.box, setup.prior,
                        setup.embeddings, checkpoint_metadata(options, setup, counters,
                                                              validations, val))
    _save_state(options, setup, learner, counters, validations)
    logs.write_tables_and_figures(out)
    if progress is not None:
        progress({"validation": val})


def train(options: TrainOptions, progress: Callable[[dict], None] | None = None,
          stop_requested: Callable[[], str | None] | None = None) -> TrainResult:
    """Train ``options.agent`` as configured; write checkpoints and logs under ``out``.

    ``progress(event)`` is called after every update (the update's log line) and after
    every validation (``{"validation": ...}``); an exception raised there (e.g. Ctrl-C)
    stops the training, which ``resume=True`` continues from the last saved state (at
    every validation, and every ``options.save_every_seconds`` between them).
    ``stop_requested()`` (e.g. ``stopping.StopSignals``) is asked after every update: a
    request's name ("SIGTERM") stops the training there with its state saved (``Stopped``).

    Started by torchrun or ``--nproc`` (``distributed``), this process is one rank of the
    training; rank 0 validates and writes, and its result is the training's.
    """
    with joined(options.device, options.config.num_envs) as workers, contextlib.ExitStack() as claimed:
        def claim() -> None:  # one writer: a second one is refused
            claimed.enter_context(exclusive_folder(options.out, "training"))
            _check_out_folder(options)

        workers.main_first(claim, everyone=False)
        with _deterministic_torch(options.seed, options.device):
            return _train(options, progress, stop_requested or (lambda: None), workers)


def _train(options: TrainOptions, progress: Callable[[dict], None] | None,
           stop_requested: Callable[[], str | None], workers: Workers) -> TrainResult:
    config, out = options.config, Path(options.out)
    setup = workers.main_first(lambda: build_setup(options))  # rank 0 builds missing scenes alone
    learner = build_learner(options, setup)
    device = setup.device
    counters, validations = Counters(next_val=config.val_interval_episodes), []
    writes = workers.is_main
    if writes:
        out.mkdir(parents=True, exist_ok=True)
    if options.resume:
        counters, validations, setup.init_from = restore(options, setup, learner, device)
        if writes:
            logs.truncate(out, counters.updates, counters.judge_updates)
    else:
        if options.init_from is not None:
            setup.init_from = warm_start(options, learner, setup)
        learner.episodes.start(learner.episodes.rows, learner.rng)
        if writes:
            logs.start(out)
    learner = workers.take_block(learner)  # this process's env columns (all of them in one process)
    started = (time.perf_counter() - counters.wall_seconds, time.process_time() - counters.cpu_seconds)
    schedule = SaveSchedule(options.save_every_seconds)
    judge_phase_end = config.judge_joint_fraction * config.total_episodes

    while counters.episodes < config.total_episodes:
        # 1. Rollout with the current weights; the judge learns from its effective Done states.
        judge_active = learner.judge is not None and counters.episodes < judge_phase_end
        rollout = workers.gathered_rollout(collect_rollout(setup, learner, counters, config, judge_active), counters)
        if judge_active:
            update_judge(learner, rollout, counters, config, out if writes else None, device)

        # 2. Advantages (GAE, bootstrapped after the rollout); the rollout replayed with
        #    gradients: one A2C step, or PPO's clipped epochs.
        _set_learning_rate(learner, config, counters)
        losses = update_policy(learner, rollout, bootstrap_value(setup, learner), config, device, workers,
                               entropy_coefficient(config, counters.episodes))
        counters.updates += 1
        line = update_line(counters, rollout, losses, judge_active)
        del rollout
        release_freed_memory()  # else the fragmented heap grows by GBs (native_memory.py)
        if writes:
            logs.train_line(out, line)
        if progress is not None:
            progress({**line, "total_episodes": config.total_episodes})

        # 3. Validation at intervals: the best checkpoint by val SR, the resume state.
        last = counters.episodes >= config.total_episodes
        validated = counters.episodes >= counters.next_val or last
        if validated:
            while counters.next_val <= counters.episodes:
                counters.next_val += config.val_interval_episodes
            whole = workers.gathered_learner(learner)  # every process's episodes, for the resume state
            if writes:
                _validate_and_save(options, setup, whole, counters, validations, started, progress)

        # 4. Between validations the resume state when it is due, or when a stop is asked.
        save_due, stop = workers.agreed(schedule.due(), stop_requested() is not None)
        stop = stop and not last
        if (save_due or stop) and not validated:
            whole = workers.gathered_learner(learner)
            if writes:
                _clocks(counters, started)
                _save_state(options, setup, whole, counters, validations)
        if validated or save_due:
            schedule.saved()
        if stop:
            workers.barrier()  # no rank ends before rank 0 has saved
            asked = stop_requested()
            raise Stopped(f"stopped by {asked or 'another process'} at {counters.episodes} episodes "
                          f"(update {counters.updates})", asked)

    _clocks(counters, started)
    if writes:
        atomic_write_json(out / "training.json", {
            **checkpoint_metadata(options, setup, counters, validations),
            "wall_seconds": round(counters.wall_seconds, 1), "cpu_seconds": round(counters.cpu_seconds, 1),
            "best_val_sr": counters.best_val_sr, "best_episodes": counters.best_episodes,
            "device": str(device), "threads": TRAIN_THREADS, "processes": workers.size,
            "gcn_dtype": str(learner.forward.gcn_dtype).removeprefix("torch.")})
        (out / RESUME_FILE).unlink(missing_ok=True)  # finished: nothing to resume (and the largest file gone)
    return TrainResult(out=out, updates=counters.updates, env_steps=counters.env_steps,
                       episodes=counters.episodes, wall_seconds=counters.wall_seconds,
                       best_val_sr=counters.best_val_sr, best_episodes=counters.best_episodes,
                       validations=validations)
