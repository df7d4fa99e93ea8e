"""SAVN: Target-driven VN that adapts its weights during an episode (allenai/savn
``models/savn.py``, ``runners/savn_train.py``, ``runners/savn_val.py``).

- Learned interaction loss: every step appends [h | softmax(logits)] (hidden + 6 wide)
  to the episode's interaction rows; over the last T = ``adapt_every`` (6) rows, a causal
  temporal convolution whose channels are the T steps and whose length axis is the
  interaction vector: Conv1d(T -> 10, kernel 2, dilation 1), leaky ReLU, Conv1d(10 -> 1,
  kernel 2, dilation 2), leaky ReLU (each padded on the left, as the original's Chomp1d);
  the loss is the L2 norm of the result.
- Adaptation: after every T steps of an episode that is not over, and at most
  ``max_adaptations`` (4) times, one SGD step of ``inner_lr`` (1e-4) on the learned loss
  for every Target-driven VN parameter (the learned loss's own weights stay: the
  original skips names containing "ll"). In training the step keeps its graph
  (``create_graph``) and the episode's actor-critic loss is differentiated through it
  to the shared weights (meta-learning); at evaluation it is a plain step.
- Every episode (row of a batch) has its own copy of the adapted weights: ``weights``
  maps each parameter name to a tensor [B, ...]; ``forward`` runs the rows through
  ``torch.func.vmap``, so a row's actions and adapted weights are the ones it would get
  alone (tests compare with batch-1 runs).

Memory: an adapted row holds a full copy of the Target-driven VN weights (about 7.5M
floats, 30 MB, for the original sizes: the LSTM's input weights are most of it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn
from torch.func import functional_call, vmap

from ditaeval.agents.baselines import (
    DictConfig,
    Hidden,
    StepOutput,
    TargetDrivenConfig,
    TargetDrivenVN,
)

EpisodeWeights = dict[str, torch.Tensor]  # parameter name -> [B, *parameter shape]


@dataclass(frozen=True)
class SavnConfig(DictConfig):
    """Sizes and adaptation schedule of SAVN (defaults: the original's)."""

    visual: TargetDrivenConfig = field(default_factory=TargetDrivenConfig)
    adapt_every: int = 6  # T: steps per adaptation, the learned loss's input channels
    max_adaptations: int = 4  # the original's gradient_limit
    inner_lr: float = 1e-4
    loss_channels: int = 10  # the first temporal convolution's output

    @property
    def interaction_width(self) -> int:
        return self.visual.hidden_size + self.visual.num_actions


class _ReferenceCall(nn.Module):
    """Calls ``network.forward_reference``, so ``functional_call`` can run the literal
    computation on one episode's weights."""

    def __init__(self, network: TargetDrivenVN):
        super().__init__()
        self.network = network

    def forward(self, *args):
        return TargetDrivenVN.forward_reference(self.network, *args)


class Savn(TargetDrivenVN):
    """SAVN actor-critic: Target-driven VN plus the learned loss ``learned_loss_conv``."""

    def __init__(self, config: SavnConfig):
        super().__init__(config.visual)
        # The adapted parameters: all of Target-driven VN's, none of the learned loss's.
        self.adapted_names = tuple(name for name, _ in self.named_parameters())
        self.config = config
        self.learned_loss_conv = nn.ModuleList([
            nn.Conv1d(config.adapt_every, config.loss_channels, 2, padding=1, dilation=1),
            nn.Conv1d(config.loss_channels, 1, 2, padding=2, dilation=2)])

    # -- the learned loss and the inner step -------------------------------------------------
    def interaction(self, h: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
        """One step's interaction row [B, hidden + 6] = [h | softmax(logits)]."""
        return torch.cat([h, F.softmax(logits, dim=1)], dim=1)

    def learned_loss(self, interactions: torch.Tensor) -> torch.Tensor:
        """interactions [B, T, hidden + 6] (the last T steps' rows, oldest first) -> [B]."""
        x = interactions
        for conv in self.learned_loss_conv:
            x = F.leaky_relu(conv(x)[..., :-conv.padding[0]])  # causal: the right padding is cut
        return torch.linalg.vector_norm(x.squeeze(1), dim=1)

    def adaptation_due(self, steps: torch.Tensor, adaptations: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
        """bool [B]: the rows that adapt now, from the steps taken in their episode [B], the
        adaptations made so far [B] and whether the episode just ended [B]."""
        cfg = self.config
        return (steps > 0) & (steps % cfg.adapt_every == 0) & (adaptations < cfg.max_adaptations) & ~done

    def episode_weights(self, batch: int) -> EpisodeWeights:
        """Every row's start weights [B, ...]: views of the shared parameters (no copy;
        gradients through them reach the parameters, summed over the rows)."""
        parameters = dict(self.named_parameters())
        return {name: parameters[name].unsqueeze(0).expand(batch, *parameters[name].shape)
                for name in self.adapted_names}

    def reset_rows(self, weights: EpisodeWeights, rows: torch.Tensor) -> EpisodeWeights:
        """The weights with the rows of the bool mask ``rows`` [B] back at the shared
        parameters (their episode starts again)."""
        start = self.episode_weights(rows.shape[0])
        return {name: torch.where(rows.view(-1, *[1] * (value.dim() - 1)), start[name], value)
                for name, value in weights.items()}

    def adapt(self, weights: EpisodeWeights, interactions: torch.Tensor, due: torch.Tensor,
              create_graph: bool) -> EpisodeWeights:
        """One inner SGD step on the learned loss for the rows of ``due`` (bool [B]; the
        others keep their weights exactly). ``interactions`` [B, T, hidden + 6] must come
        from ``forward`` on ``weights`` (gradients on), rows not due may hold anything
        finite. ``create_graph``: keep the step differentiable (meta-training); else the
        new weights are fresh leaves and the caller may detach its hidden state."""
        loss = torch.where(due, self.learned_loss(interactions), 0.0).sum()
        names = [name for name in self.adapted_names if weights[name].requires_grad]
        gradients = torch.autograd.grad(loss, [weights[name] for name in names], create_graph=create_graph,
                                        allow_unused=True)
        adapted = dict(weights)
        for name, gradient in zip(names, gradients, strict=True):
            # A row's loss depends on its own weights only, so the gradient of the sum is
            # every row's own gradient; rows not due get 0 and stay bitwise as they were.
            stepped = weights[name] if gradient is None else weights[name] - self.config.inner_lr * gradient
            adapted[name] = stepped if create_graph else stepped.detach().requires_grad_(True)
        return adapted

    # -- forward passes ----------------------------------------------------------------------
    def forward(self, frame_features: torch.Tensor, target_embedding: torch.Tensor,
                prev_action_probs: torch.Tensor, hidden: Hidden,
                weights: EpisodeWeights | None = None) -> StepOutput:
        """As ``TargetDrivenVN.forward``; with ``weights`` (name -> [B, ...]) every row runs
        on its own episode's weights."""
        if weights is None:
            return super().forward(frame_features, target_embedding, prev_action_probs, hidden)

        def one_row(row_weights, frame, target, probs, h, c):
            logits, value, (h, c) = self.step_with(row_weights, frame[None], target[None], probs[None],
                                                   (h[None], c[None]))
            return logits[0], value[0], h[0], c[0]

        logits, value, h, c = vmap(one_row, randomness="different")(
            weights, frame_features.to(torch.float32), target_embedding.to(torch.float32),
            prev_action_probs.to(torch.float32), hidden[0], hidden[1])
        return logits, value, (h, c)

    def forward_reference(self, frame_features: torch.Tensor, target_embedding: torch.Tensor,
                          prev_action_probs: torch.Tensor, hidden: Hidden,
                          weights: EpisodeWeights | None = None) -> StepOutput:
        """The literal computation one row at a time, each on its own weights when given
        (same signature as ``forward``)."""
        if weights is None:
            return super().forward_reference(frame_features, target_embedding, prev_action_probs, hidden)
        caller = _ReferenceCall(self)
        rows = []
        for row in range(frame_features.shape[0]):
            row_weights = {f"network.{name}": value[row] for name, value in weights.items()}
            one = slice(row, row + 1)
            rows.append(functional_call(caller, row_weights, (
                frame_features[one], target_embedding[one], prev_action_probs[one],
                (hidden[0][one], hidden[1][one]))))
        logits, value, h, c = (torch.cat(parts) for parts in zip(
            *[(out[0], out[1], out[2][0], out[2][1]) for out in rows], strict=True))
        return logits, value, (h, c)
