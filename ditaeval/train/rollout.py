"""The rollout: ``config.rollout_steps`` steps of every training episode, collected with the
current weights and without gradients, for the update (``trainer.py``) to replay.

The policy's action is sampled from its full distribution P_con (the judge never acts in
training); a finished episode (Done or the step limit) restarts at once with fresh memory, so
every row runs at every step. Three navigation levers act here: ``mirror_share`` (a mirrored
episode's context and turns, ``mirror.py``), ``action_feedback`` (the failure bit in the
previous-action input) and, through ``rewards.step_rewards``, ``blocked_move_penalty``. While
the judge learns, the effective Done states of the rollout become its samples.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from ditaeval.agents.base import sample_categorical
from ditaeval.agents.judge.network import JudgeConfig
from ditaeval.agents.judge.training import effective_done, judge_labels
from ditaeval.agents.mjolnir.networks import previous_action_input
from ditaeval.train.config import TrainConfig
from ditaeval.train.forward import Groups, encode
from ditaeval.train.mirror import mirror_context, scene_actions
from ditaeval.train.rewards import step_rewards
from ditaeval.train.state import Counters, Learner, Setup
from ditaeval.world.vector_env import Transition


@dataclass
class Rollout:
    """T steps of B episodes, collected without gradients: what the update replays.

    Per step t (arrays [T, B, ...]): the observation (scene index, state, target, detection
    [N], context [N, 5] as the policy saw it (mirrored in mirrored episodes), the previous
    action distribution [6] (+ the failure bit with ``action_feedback``)), the policy's action, its
    log-probability and value under the collecting weights, the reward and whether the
    episode ended there. ``h0, c0`` [B, H]: the memory at the rollout's start.
    ``judge_samples``: (judge inputs, labels, episodes finished when they were seen, the
    step) of the effective Done states, in the order they occurred.
    """

    h0: torch.Tensor
    c0: torch.Tensor
    scene_index: list[np.ndarray] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    targets: list[np.ndarray] = field(default_factory=list)
    detection: list[torch.Tensor] = field(default_factory=list)
    context: list[torch.Tensor] = field(default_factory=list)
    prev_probs: list[torch.Tensor] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    log_probs: list[torch.Tensor] = field(default_factory=list)
    values: list[torch.Tensor] = field(default_factory=list)
    rewards: list[np.ndarray] = field(default_factory=list)
    dones: list[np.ndarray] = field(default_factory=list)
    finished_returns: list[float] = field(default_factory=list)
    finished_success: list[bool] = field(default_factory=list)
    finished_lengths: list[int] = field(default_factory=list)
    judge_samples: list[tuple[np.ndarray, np.ndarray, int, int]] = field(default_factory=list)


@torch.no_grad()
def collect_rollout(setup: Setup, learner: Learner, counters: Counters, config: TrainConfig,
                    judge_active: bool) -> Rollout:
    """``config.rollout_steps`` steps of every episode with the current weights.

    The action is sampled from P_con; finished episodes (Done or the step limit) restart
    at once with fresh memory, so every row runs at every step.
    """
    learner.forward.new_weights()
    rollout = Rollout(h0=learner.hidden[0], c0=learner.hidden[1])
    episodes, env, device = learner.episodes, learner.episodes.env, setup.device
    rows = episodes.rows
    for _ in range(config.rollout_steps):
        groups = env.groups(rows)
        states, targets = env.state.copy(), env.target.copy()
        detection, context, target_detected = observe(setup, episodes.mirrored, groups, states, targets)
        detection_t, context_t = torch.from_numpy(detection).to(device), torch.from_numpy(context).to(device)
        logits, value, learner.hidden = learner.forward.step(groups, states, targets, detection_t, context_t,
                                                             learner.prev_probs, learner.hidden)
        log_prob_all = F.log_softmax(logits, dim=1)
        probs = log_prob_all.exp()
        actions = sample_categorical(probs.cpu().numpy(), episodes.action_uniforms(learner.rng))
        rollout.scene_index.append(env.scene_index.copy())
        rollout.states.append(states)
        rollout.targets.append(targets)
        rollout.detection.append(detection_t)
        rollout.context.append(context_t)
        rollout.prev_probs.append(learner.prev_probs)
        rollout.actions.append(actions)
        rollout.log_probs.append(log_prob_all.gather(1, torch.from_numpy(actions).to(device)[:, None])
                                 .squeeze(1))
        rollout.values.append(value.squeeze(1))

        transition = env.step(rows, scene_actions(actions, episodes.mirrored))  # a mirror's turns swapped
        learner.forward.end_step(transition.done)  # SAVN: inner steps, restarts
        area = next_area = None
        if config.dita_shaping:  # the target's box area share (context column 3), before and after
            _, next_context, _ = encode(setup.encoder, groups, transition.next_state, targets)
            area, next_area = context[rows, targets, 3], next_context[rows, targets, 3]
        reward = step_rewards(transition.action, states, transition.next_state, transition.success,
                              transition.visible_next, episodes.parent_probs, episodes.seen_parents,
                              setup.rewards, area, next_area)
        if judge_active:
            _collect_judge_samples(setup, rollout, groups, states, targets, actions, target_detected,
                                   reward, learner.judge.config, counters, config)

        episodes.returns += reward
        next_input = previous_action_input(probs, transition.failed if config.action_feedback else None)
        rollout.rewards.append(reward + _truncation_bootstrap(setup, learner, transition, targets, next_input,
                                                               config))
        rollout.dones.append(transition.done)
        counters.env_steps += len(rows)
        learner.prev_probs = next_input
        finished = np.flatnonzero(transition.done)
        if len(finished):
            rollout.finished_returns.extend(episodes.returns[finished].tolist())
            rollout.finished_success.extend(transition.success[finished].tolist())
            rollout.finished_lengths.extend(env.steps[finished].tolist())
            counters.episodes += len(finished)
        episodes.start(finished, learner.rng)  # at every step: with several processes, so do the others
        if len(finished):
            keep = torch.from_numpy(~transition.done).to(device=device, dtype=torch.float32)[:, None]
            learner.hidden = (learner.hidden[0] * keep, learner.hidden[1] * keep)
            learner.prev_probs = learner.prev_probs * keep
    return rollout


def observe(setup: Setup, mirrored: np.ndarray, groups: Groups, states: np.ndarray, targets: np.ndarray):
    """``encode``'s detection [B, N], context [B, N, 5] and target detected [B], the context
    as the episodes see it: mirrored where ``mirrored`` (bool [B], ``mirror.py``)."""
    detection, context, detected = encode(setup.encoder, groups, states, targets)
    return detection, mirror_context(context, mirrored), detected


def _truncation_bootstrap(setup: Setup, learner: Learner, transition: Transition, targets: np.ndarray,
                          next_input: torch.Tensor, config: TrainConfig) -> np.ndarray:
    """float32 [B]: gamma V(s') where the step limit cut an episode, else 0.

    With ``bootstrap_truncated`` a cut episode is not treated as ended at its last state:
    its value there stands in for the return it would have had (Pardo et al. 2018, time
    limits in RL), so the 30-step training horizon does not teach the policy to gamble on
    Done before it runs out. Without it (the original), a cut is terminal. ``next_input``:
    the previous-action input [B, ...] the next step would read.
    """
    extra = np.zeros(len(transition.done), dtype=np.float32)
    cut = np.flatnonzero(transition.truncated)
    if not config.bootstrap_truncated or not len(cut):
        return extra
    env, device = learner.episodes.env, setup.device
    groups = env.groups(cut)
    states = transition.next_state[cut]
    detection, context, _ = observe(setup, learner.episodes.mirrored[cut], groups, states, targets[cut])
    index = torch.from_numpy(cut).to(device)
    _, value, _ = learner.forward.step(groups, states, targets[cut], torch.from_numpy(detection).to(device),
                                       torch.from_numpy(context).to(device), next_input[index],
                                       (learner.hidden[0][index], learner.hidden[1][index]))
    extra[cut] = config.gamma * value.squeeze(1).cpu().numpy()
    return extra


def _collect_judge_samples(setup: Setup, rollout: Rollout, groups: Groups, states: np.ndarray,
                           targets: np.ndarray, actions: np.ndarray, target_detected: np.ndarray,
                           reward: np.ndarray, judge_config: JudgeConfig, counters: Counters,
                           config: TrainConfig) -> None:
    """The step's effective Done states (Done with the target detected) for the judge."""
    effective = np.flatnonzero(effective_done(actions, target_detected))
    if not len(effective):
        return
    inputs = np.empty((len(effective), judge_config.input_dim), dtype=np.float32)
    for scene, rows in groups:
        mine = np.isin(effective, rows)
        if mine.any():
            picked = effective[mine]
            inputs[mine] = setup.encoder.judge_input(scene, states[picked], targets[picked],
                                                      judge_config.box_geometry)
    counters.judge_samples += len(effective)
    rollout.judge_samples.append((inputs, judge_labels(reward[effective], config.judge_positive_reward),
                                  counters.episodes, len(rollout.actions) - 1))


@torch.no_grad()
def bootstrap_value(setup: Setup, learner: Learner) -> torch.Tensor:
    """The critic's value [B] of the states after the rollout."""
    env, rows = learner.episodes.env, learner.episodes.rows
    groups = env.groups(rows)
    detection, context, _ = observe(setup, learner.episodes.mirrored, groups, env.state, env.target)
    _, value, _ = learner.forward.step(groups, env.state, env.target, torch.from_numpy(detection).to(setup.device),
                                       torch.from_numpy(context).to(setup.device),
                                       learner.prev_probs, learner.hidden)
    return value.squeeze(1)
