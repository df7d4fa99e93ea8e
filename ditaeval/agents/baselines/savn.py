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

from ditaeval.agents.baselines.configs import DictConfig, TargetDrivenConfig
from ditaeval.agents.baselines.networks import Hidden, StepOutput, TargetDrivenVN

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
        """Interaction rows [..., hidden + 6] = [h | softmax(logits)] of h [..., hidden]."""
        return torch.cat([h, F.softmax(logits, dim=-1)], dim=-1)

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


# -- the fast path: per-episode weights as small tensors plus low-rank LSTM updates ------------
LSTM_WEIGHTS = ("lstm.weight_ih", "lstm.weight_hh")


@dataclass
class SavnEpisodes:
    """Every row's adaptation, for B rows: its weights are the shared ones plus these.

    ``small``: name -> [B, *shape], the change of every adapted parameter but the LSTM's
    two weight matrices. Those are changed by low-rank terms: the learned loss's gradient
    with respect to a linear map used at the window's steps t is sum_t d_t z_t^T (d_t the
    gradient at its output, z_t its input), so an inner step adds rank <= T to
    [W_ih | W_hh]; row b's matrix is the shared one plus sum_r ``up[b, r]``
    ``down[b, r]``^T, ``up`` [B, R, 4H], ``down`` [B, R, in + H], R = T x max_adaptations
    (unused ranks zero). Exact, and about 40x smaller than a weight copy per row; as
    changes, they stay valid when the shared weights move (training).
    ``steps`` / ``adaptations``: int64 [B], steps taken and inner steps made in the episode.
    """

    small: dict[str, torch.Tensor]
    up: torch.Tensor
    down: torch.Tensor
    steps: torch.Tensor
    adaptations: torch.Tensor

    def tensors(self) -> list[torch.Tensor]:
        """Every tensor, in a fixed order (``small`` by name, then the others)."""
        return [*self.small.values(), self.up, self.down, self.steps, self.adaptations]

    def mapped(self, function, *others: SavnEpisodes) -> SavnEpisodes:
        """``function`` on every tensor (with the same tensor of each of ``others``)."""
        values = [function(*parts) for parts in zip(self.tensors(), *(o.tensors() for o in others), strict=True)]
        names = list(self.small)
        return SavnEpisodes(dict(zip(names, values[:len(names)], strict=True)), *values[len(names):])

    def rows(self, index: torch.Tensor) -> SavnEpisodes:
        return self.mapped(lambda value: value[index])

    def detached(self) -> SavnEpisodes:
        """Detached; the counters copied (they are stepped in place)."""
        return self.mapped(lambda value: value.detach() if value.is_floating_point() else value.clone())

    def state(self) -> dict[str, torch.Tensor]:
        return {**{f"small.{n}": v for n, v in self.small.items()}, "up": self.up, "down": self.down,
                "steps": self.steps, "adaptations": self.adaptations}

    @classmethod
    def from_state(cls, state: dict[str, torch.Tensor]) -> SavnEpisodes:
        small = {n.removeprefix("small."): v for n, v in state.items() if n.startswith("small.")}
        return cls(small, state["up"], state["down"], state["steps"], state["adaptations"])


class SavnRows:
    """SAVN's forward and inner step for B rows on ``SavnEpisodes`` (batched GEMMs for the
    shared matrices, per-row products for the rest). Equal to ``Savn.forward`` /
    ``Savn.adapt`` on full per-row weights up to float rounding."""

    def __init__(self, model: Savn):
        self.model = model
        self.small_names = tuple(n for n in model.adapted_names if n not in LSTM_WEIGHTS)
        self.rank = model.config.adapt_every * model.config.max_adaptations

    def start(self, batch: int) -> SavnEpisodes:
        """B episodes at the shared weights (no change yet)."""
        parameters = dict(self.model.named_parameters())
        v = self.model.visual_config
        lstm_in = self.model.lstm.weight_ih.shape[1] + v.hidden_size
        device = parameters["lstm.weight_ih"].device
        return SavnEpisodes(
            {n: torch.zeros(batch, *parameters[n].shape, device=device) for n in self.small_names},
            torch.zeros(batch, self.rank, 4 * v.hidden_size, device=device),
            torch.zeros(batch, self.rank, lstm_in, device=device),
            torch.zeros(batch, dtype=torch.long, device=device), torch.zeros(batch, dtype=torch.long, device=device))

    def restarted(self, episodes: SavnEpisodes, rows: torch.Tensor) -> SavnEpisodes:
        """The rows of the bool mask [B] back at the shared weights (their episode restarts)."""
        return episodes.mapped(lambda value: value.masked_fill(rows.view(-1, *[1] * (value.dim() - 1)), 0))

    def weights(self, episodes: SavnEpisodes) -> dict[str, torch.Tensor]:
        """name -> [B, *shape]: the rows' small weights (shared + change)."""
        shared = dict(self.model.named_parameters())
        return {n: shared[n] + change for n, change in episodes.small.items()}

    def lstm_matrices(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The LSTM's shared W_ih [4H, in] and W_hh [4H, H]."""
        return self.model.lstm.weight_ih, self.model.lstm.weight_hh

    # The step in three parts, each on K steps of every row at once where it can (an inner
    # step's window: its visual stream and input GEMM do not depend on the memory, and a
    # window's steps share their weights); ``step`` is the K = 1 case.
    def visual_input(self, small: dict[str, torch.Tensor], frame_features: torch.Tensor,
                     target_embedding: torch.Tensor, prev_action_probs: torch.Tensor) -> torch.Tensor:
        """The LSTM's visual input [B, K, fused H W] (channel-major, as ``TargetDrivenVN``)
        of K steps per row: frame features [B, K, F], target embedding [B, K, E], previous
        action probabilities [B, K, 6], on the rows' small weights."""
        v = self.model.visual_config
        rows, steps = frame_features.shape[:2]
        frame_map = v.frame.to_map(frame_features.flatten(0, 1))
        pixels = frame_map.flatten(2).transpose(1, 2).unflatten(0, (rows, steps))  # [B, K, HW, C]
        visual = F.relu(torch.einsum("bkpc,boc->bkpo", pixels, small["conv1.weight"].flatten(2))
                        + small["conv1.bias"][:, None, None])
        target = F.relu(torch.einsum("bke,boe->bko", target_embedding.to(torch.float32),
                                     small["embed_glove.weight"]) + small["embed_glove.bias"][:, None])
        action = F.relu(torch.einsum("bka,boa->bko", prev_action_probs.to(torch.float32),
                                     small["embed_action.weight"]) + small["embed_action.bias"][:, None])
        w_visual, w_target, w_action = small["pointwise.weight"].flatten(2).split(
            [v.visual_channels, v.target_channels, v.action_embed], dim=2)
        tiled = (torch.einsum("bki,boi->bko", target, w_target) + torch.einsum("bki,boi->bko", action, w_action)
                 + small["pointwise.bias"][:, None])
        fused = F.relu(torch.einsum("bkpi,boi->bkpo", visual, w_visual) + tiled[:, :, None, :])
        return fused.transpose(2, 3).flatten(2)

    def input_gates(self, small: dict[str, torch.Tensor], up: torch.Tensor, down: torch.Tensor,
                    visual: torch.Tensor, weight_ih: torch.Tensor) -> torch.Tensor:
        """The gate pre-activations' part from the visual input [B, K, in]: [B, K, 4H]
        (shared W_ih, the rows' low-rank change of it, both biases)."""
        width = visual.shape[-1]
        low_rank = torch.einsum("bkr,brg->bkg", torch.einsum("bri,bki->bkr", down[..., :width], visual), up)
        return visual @ weight_ih.T + (small["lstm.bias_ih"] + small["lstm.bias_hh"])[:, None] + low_rank

    def recurrent_step(self, up: torch.Tensor, down: torch.Tensor, input_gates: torch.Tensor, hidden: Hidden,
                       weight_hh: torch.Tensor) -> tuple[torch.Tensor, Hidden]:
        """One LSTM step from a step's ``input_gates`` [B, 4H] and the memory: the gate
        pre-activations [B, 4H] (what an inner step differentiates) and the new (h, c)."""
        width = down.shape[-1] - hidden[0].shape[1]
        low_rank = torch.einsum("br,brg->bg", torch.einsum("bri,bi->br", down[..., width:], hidden[0]), up)
        gates = input_gates + hidden[0] @ weight_hh.T + low_rank
        in_gate, forget_gate, cell_gate, out_gate = gates.chunk(4, dim=1)
        c = torch.sigmoid(forget_gate) * hidden[1] + torch.sigmoid(in_gate) * torch.tanh(cell_gate)
        h = torch.sigmoid(out_gate) * torch.tanh(c)
        return gates, (h, c)

    @staticmethod
    def head(small: dict[str, torch.Tensor], h: torch.Tensor, name: str) -> torch.Tensor:
        """The ``name`` (actor_linear, critic_linear) head of memories h [B, K, H]: [B, K, out]."""
        return torch.einsum("bkh,bah->bka", h, small[f"{name}.weight"]) + small[f"{name}.bias"][:, None]

    def step(self, small: dict[str, torch.Tensor], up: torch.Tensor, down: torch.Tensor, frame_features,
             target_embedding, prev_action_probs, hidden: Hidden,
             lstm: tuple[torch.Tensor, torch.Tensor] | None = None):
        """One step of B rows on their small weights (``weights``) and low-rank terms:
        logits [B, 6], value [B, 1], (h, c). ``lstm``: ``lstm_matrices()``, or other
        (e.g. detached) versions of them."""
        weight_ih, weight_hh = self.lstm_matrices() if lstm is None else lstm
        visual = self.visual_input(small, frame_features[:, None], target_embedding[:, None],
                                   prev_action_probs[:, None])
        gates_in = self.input_gates(small, up, down, visual, weight_ih)[:, 0]
        _, (h, c) = self.recurrent_step(up, down, gates_in, hidden, weight_hh)
        logits, value = (self.head(small, h[:, None], name)[:, 0] for name in ("actor_linear", "critic_linear"))
        return logits, value, (h, c)

    def adapted(self, episodes: SavnEpisodes, window: list[tuple], hidden: Hidden,
                create_graph: bool) -> SavnEpisodes:
        """The rows after one inner step on the learned loss of their last T steps.

        ``window``: T (frame, target, prev_action_probs) row inputs, oldest first, the
        steps since the rows' last inner step (on ``episodes``' weights); ``hidden``: the
        memory before the first of them. The T steps are run again with gradients (so
        the steps between inner steps need none); ``create_graph``: the step stays
        differentiable (meta-training), except through the LSTM's shared matrices: their
        second-order term would cost a weight-sized gradient per step of every window,
        more than the rest of SAVN's training together; the outer loss still reaches them
        through the steps after the inner step, and the learned loss and the small
        weights through the inner step itself."""
        with torch.enable_grad():
            weights = {n: value if create_graph else value.detach().requires_grad_(True)
                       for n, value in self.weights(episodes).items()}
            weight_ih, weight_hh = (matrix.detach() for matrix in self.lstm_matrices())
            frames, targets, probs = (torch.stack(parts, 1) for parts in zip(*window, strict=True))
            visual = self.visual_input(weights, frames, targets, probs)  # [b, T, in]
            gates_in = self.input_gates(weights, episodes.up, episodes.down, visual, weight_ih)
            memories, gates, outputs = [], [], []
            for t in range(len(window)):
                memories.append(hidden[0])
                step_gates, hidden = self.recurrent_step(episodes.up, episodes.down, gates_in[:, t], hidden,
                                                         weight_hh)
                gates.append(step_gates)
                outputs.append(hidden[0])
            h = torch.stack(outputs, 1)  # [b, T, H]
            interactions = self.model.interaction(h, self.head(weights, h, "actor_linear"))
            lstm_inputs = torch.cat([visual, torch.stack(memories, 1)], dim=2)  # z_t = [x_t | h_t-1]
            return self._inner_step(episodes, weights, lstm_inputs, gates, interactions, create_graph)

    def _inner_step(self, episodes: SavnEpisodes, weights: dict[str, torch.Tensor], lstm_inputs: torch.Tensor,
                    gates: list[torch.Tensor], interactions: torch.Tensor, create_graph: bool) -> SavnEpisodes:
        """The rows after one inner step on the learned loss of their T steps since their
        last one: the small weights the steps read, the LSTM's inputs z [b, T, in + H],
        its gate pre-activations (T of [b, 4H]) and the interaction rows [b, T, hidden + 6]."""
        cfg, lr = self.model.config, self.model.config.inner_lr
        with torch.enable_grad():
            loss = self.model.learned_loss(interactions).sum()
            gradients = torch.autograd.grad(loss, [weights[n] for n in self.small_names] + gates,
                                            create_graph=create_graph, allow_unused=True)
        new_small = {}
        for name, gradient in zip(self.small_names, gradients, strict=False):
            change = episodes.small[name]
            new_small[name] = change if gradient is None else change - lr * gradient
        deltas = [g if g is not None else torch.zeros_like(step_gates)
                  for g, step_gates in zip(gradients[len(self.small_names):], gates, strict=True)]
        steps = len(gates)
        up_new = -lr * torch.stack(deltas, 1)  # [B, T, 4H]
        # Rank block k of a row holds its k-th inner step.
        block = (torch.arange(self.rank, device=up_new.device) // cfg.adapt_every)[None, :]
        mine = (block == episodes.adaptations[:, None])[..., None]
        repeat = self.rank // steps
        up = torch.where(mine, up_new.repeat(1, repeat, 1), episodes.up)
        down = torch.where(mine, lstm_inputs.repeat(1, repeat, 1), episodes.down)
        if not create_graph:
            new_small = {n: v.detach() for n, v in new_small.items()}
            up, down = up.detach(), down.detach()
        return SavnEpisodes(new_small, up, down, episodes.steps.clone(), episodes.adaptations + 1)
