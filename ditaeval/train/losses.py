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


def entropy_coefficient(config: TrainConfig, episodes: int) -> float:
    """The entropy bonus's weight after ``episodes`` finished training episodes: constant
    ``entropy_coef`` without ``entropy_coef_final``, else the straight line from
    ``entropy_coef`` (episode 0) to ``entropy_coef_final`` (``total_episodes``), held there."""
    if config.entropy_coef_final is None:
        return config.entropy_coef
    progress = min(1.0, episodes / config.total_episodes)
    return config.entropy_coef + (config.entropy_coef_final - config.entropy_coef) * progress


def a2c_losses(log_probs_all: torch.Tensor, values: torch.Tensor, actions: torch.Tensor,
               advantages: torch.Tensor, returns: torch.Tensor, config: TrainConfig,
               entropy_coef: float) -> dict:
    """The original A3C worker's losses on replayed steps [T, B]: summed over the steps,
    averaged over the episodes; ``loss`` is what the optimizer minimises (``entropy_coef``:
    this update's weight of the entropy bonus, ``entropy_coefficient``)."""
    log_probs = log_probs_all.gather(2, actions[..., None]).squeeze(2)
    policy_loss = -(log_probs * advantages).sum(0).mean()
    entropy = -(log_probs_all.exp() * log_probs_all).sum(2).sum(0).mean() / len(values)
    value_loss = (0.5 * (returns - values) ** 2).sum(0).mean()
    loss = policy_loss - entropy_coef * entropy * len(values) + config.value_coef * value_loss
    return {"loss": loss, "policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy}


def ppo_losses(log_probs_all: torch.Tensor, values: torch.Tensor, actions: torch.Tensor,
               old_log_probs: torch.Tensor, advantages: torch.Tensor, returns: torch.Tensor,
               config: TrainConfig, entropy_coef: float) -> dict:
    """PPO's clipped surrogate (Schulman et al. 2017) on replayed steps [T, b], means over
    the samples; ``advantages`` normalised over the minibatch by the caller (``entropy_coef``
    as ``a2c_losses``)."""
    log_probs = log_probs_all.gather(2, actions[..., None]).squeeze(2)
    ratio = torch.exp(log_probs - old_log_probs)
    clipped = torch.clamp(ratio, 1.0 - config.clip_range, 1.0 + config.clip_range)
    policy_loss = torch.max(-advantages * ratio, -advantages * clipped).mean()
    entropy = -(log_probs_all.exp() * log_probs_all).sum(2).mean()
    value_loss = (0.5 * (returns - values) ** 2).mean()
    loss = policy_loss - entropy_coef * entropy + config.value_coef * value_loss
    with torch.no_grad():  # diagnostics, as CleanRL logs them
        clip_fraction = ((ratio - 1.0).abs() > config.clip_range).float().mean()
        # KL(old || new) estimated by E[(r - 1) - log r] (unbiased, >= 0; Schulman's "k3").
        approx_kl = ((ratio - 1.0) - (log_probs - old_log_probs)).mean()
    return {"loss": loss, "policy_loss": policy_loss, "value_loss": value_loss, "entropy": entropy,
            "clip_fraction": clip_fraction, "approx_kl": approx_kl}


def variance_sums(predicted: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """float64 [5]: n, sum and sum of squares of the targets, and of the residuals targets -
    predicted; sums of several processes add up (``explained_variance``)."""
    targets = targets.detach().double().reshape(-1)
    residuals = targets - predicted.detach().double().reshape(-1)
    return torch.stack([torch.tensor(float(targets.numel()), dtype=torch.float64), targets.sum(),
                        (targets ** 2).sum(), residuals.sum(), (residuals ** 2).sum()])


def explained_variance(sums: torch.Tensor) -> float | None:
    """1 - Var(targets - predicted) / Var(targets) from ``variance_sums`` (SB3's figure of the
    value function: 1 is perfect, 0 no better than a constant, < 0 worse); None when the
    targets do not vary."""
    n, total, squares, residual_total, residual_squares = (float(value) for value in sums)
    target_variance = squares - total * total / n
    if not target_variance > 1e-12 * max(squares, 1.0):
        return None
    return 1.0 - (residual_squares - residual_total * residual_total / n) / target_variance
