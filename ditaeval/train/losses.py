"""The actor-critic losses of the trainer, as pure functions over replayed steps [T, B]
(CleanRL style: what the optimiser minimises, read in one place)."""

from __future__ import annotations

import torch

from ditaeval.train.config import TrainConfig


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


def a2c_losses(log_probs_all: torch.Tensor, values: torch.Tensor, actions: torch.Tensor,
               advantages: torch.Tensor, returns: torch.Tensor, config: TrainConfig) -> dict:
    """The original A3C worker's losses on replayed steps [T, B]: summed over the steps,
    averaged over the episodes; ``loss`` is what the optimizer minimises."""
    log_probs = log_probs_all.gather(2, actions[..., None]).squeeze(2)
    policy_loss = -(log_probs * advantages).sum(0).mean()
    entropy = -(log_probs_all.exp() * log_probs_all).sum(2).sum(0).mean() / len(values)
    value_loss = (0.5 * (returns - values) ** 2).sum(0).mean()
    loss = policy_loss - config.entropy_coef * entropy * len(values) + config.value_coef * value_loss
    return {"loss": loss, "policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy}


def ppo_losses(log_probs_all: torch.Tensor, values: torch.Tensor, actions: torch.Tensor,
               old_log_probs: torch.Tensor, advantages: torch.Tensor, returns: torch.Tensor,
               config: TrainConfig) -> dict:
    """PPO's clipped surrogate (Schulman et al. 2017) on replayed steps [T, b], means over
    the samples; ``advantages`` normalised over the minibatch by the caller."""
    log_probs = log_probs_all.gather(2, actions[..., None]).squeeze(2)
    ratio = torch.exp(log_probs - old_log_probs)
    clipped = torch.clamp(ratio, 1.0 - config.clip_range, 1.0 + config.clip_range)
    policy_loss = torch.max(-advantages * ratio, -advantages * clipped).mean()
    entropy = -(log_probs_all.exp() * log_probs_all).sum(2).mean()
    value_loss = (0.5 * (returns - values) ** 2).mean()
    loss = policy_loss - config.entropy_coef * entropy + config.value_coef * value_loss
    clip_fraction = ((ratio - 1.0).abs() > config.clip_range).float().mean()
    return {"loss": loss, "policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy,
            "clip_fraction": clip_fraction}
