"""The MJOLNIR-o policy network (DITA's judge: ``agents/judge/network.py``).

Layouts follow docs/ORIGINAL.md, Networks, so the original ``.dat`` weights map onto
these modules one to one (``checkpoint.policy_from_original`` does the renaming).

MJOLNIR-o, for N classes with E-wide class embeddings:

- node features X [N, N+E]: row i = [detection vector d (same on every row) | emb_i];
- GCN on a trainable normalised adjacency A [N, N]:
  H1 = relu(W0 (A X)), H2 = relu(W1 (A H1)), H3 = relu(W2 (A H2)) [N, 5],
  H4 = relu(W3 (A [H3 | context])) [N, 1], flattened and mapped by ``final_mapping``
  (N -> 512);
- LSTMCell on [flattened context (5N) | relu(embed_action(prev action probs)) (10) |
  GCN output (512)] (the original's concatenation order, so imported weights line up),
  then actor (6 logits) and critic (1 value). With ``action_feedback`` (not in the
  original) the previous-action input is [prev action probs (6) | last action failed (1)]
  (``previous_action_input``): a blocked move leaves the observation unchanged, so
  without the bit the network cannot tell that it was blocked.

The GCN (``A``, ``all_glove``, ``W0``-``W3``, ``final_mapping``) is ``ObjectGraph``, shared
with MJOLNIR-r (``agents/baselines/networks.py``).

Two ways to compute the same forward pass:

- ``forward_reference``: the literal per-row computation (one state at a time, as the
  original code), kept as the ground truth;
- ``forward``: the batched fast path. ``A X`` splits into a rank-1 term plus a constant
  (``A X = [(A 1) d^T | A Emb]``), so the first layer is ``relu((A 1) (W0_d d)^T + A Emb
  W0_e^T)``; the first three layers depend on d only, so identical detection rows of a
  batch are computed once (``torch.unique``); with gradients off in eval mode the
  detection-only part ``A (H3 W3_h^T)`` is computed by ``invariant_detection_part`` (a
  pattern's row does not depend on the batch) and ``eval_head`` runs the rest with
  ``final_mapping`` folded into the LSTM's input weights (one GEMM per step for all
  gates). Evaluation keeps the detection part of every pattern it met in a table
  (``agents/mjolnir/detection_table.py``), so a step is a gather plus ``eval_head``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ditaeval.agents.mjolnir.recurrence import lstm_over_rollout
from ditaeval.world.scene import NUM_ACTIONS

CONTEXT_WIDTH = 5  # [detected, x_c, y_c, area, cosine to target]
# CPU GEMM kernels give a row bitwise the same result whatever the other rows are once a
# matrix has at least this many rows (fewer rows take another kernel). Evaluation pads to
# it so an episode's logged probabilities do not depend on the batch it ran in.
MIN_INVARIANT_ROWS = 16
# ... and, on some CPUs, only for a layer with at least this many outputs: with MKL on an
# AVX2 AMD EPYC, 2 to 15 outputs give a row bits that depend on its position among the
# rows, and 1 output bits that depend on the number of rows (``invariant_linear`` pads
# such layers to this width).
MIN_INVARIANT_OUTPUTS = 16


def pad_rows(x: torch.Tensor, minimum: int = MIN_INVARIANT_ROWS) -> torch.Tensor:
    """x with zero rows appended up to ``minimum`` rows (unchanged when it has enough)."""
    missing = minimum - x.shape[0]
    if missing <= 0:
        return x
    return torch.cat([x, x.new_zeros((missing, *x.shape[1:]))])


def invariant_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """``F.linear(x, weight, bias)`` whose rows do not depend on their position among the
    rows nor on how many there are: a weight of fewer than ``MIN_INVARIANT_OUTPUTS`` outputs
    [O, I] gets zero rows up to that width (the extra outputs are cut off again)."""
    outputs = weight.shape[0]
    if outputs >= MIN_INVARIANT_OUTPUTS:
        return F.linear(x, weight, bias)
    extra = MIN_INVARIANT_OUTPUTS - outputs
    weight = torch.cat([weight, weight.new_zeros(extra, weight.shape[1])])
    bias = None if bias is None else torch.cat([bias, bias.new_zeros(extra)])
    return F.linear(x, weight, bias)[..., :outputs]


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """``F.linear``; with gradients off through ``invariant_linear`` (evaluation's rows must
    not depend on the batch; training keeps the plain kernel)."""
    if torch.is_grad_enabled():
        return F.linear(x, weight, bias)
    return invariant_linear(x, weight, bias)


def eval_linear(layer: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``layer(x)``, an ``nn.Linear`` through ``linear``."""
    if isinstance(layer, nn.Linear):
        return linear(x, layer.weight, layer.bias)
    return layer(x)


def eval_sequential(layers: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``layers(x)`` with each linear layer through ``eval_linear``."""
    for layer in layers:
        x = eval_linear(layer, x)
    return x


def in_invariant_blocks(function: Callable[[torch.Tensor], torch.Tensor], rows: torch.Tensor) -> torch.Tensor:
    """``function`` over ``rows`` [U, ...] in blocks of ``MIN_INVARIANT_ROWS`` (the last one
    padded), cut back to U rows: every call has the same shape whatever U is, so a row's
    result cannot depend on its neighbours or on the number of rows."""
    blocks = [function(pad_rows(rows[low:low + MIN_INVARIANT_ROWS]))
              for low in range(0, rows.shape[0], MIN_INVARIANT_ROWS)]
    return torch.cat(blocks)[:rows.shape[0]]


def weights_version(module: nn.Module) -> tuple:
    """Changes whenever a parameter of ``module`` is replaced or updated in place (an
    optimiser step bumps its version): what evaluation computed from the weights is stale."""
    return tuple((id(p), p._version) for p in module.parameters())


def normalize_adjacency(adjacency: np.ndarray | torch.Tensor) -> torch.Tensor:
    """D^-1/2 A^T D^-1/2 with D the row sums of A (zero rows stay zero), float32 [N, N]."""
    matrix = torch.as_tensor(np.asarray(adjacency, dtype=np.float64))
    row_sums = matrix.sum(dim=1)
    inverse_sqrt = torch.where(row_sums > 0, row_sums.clamp_min(1e-300) ** -0.5,
                               torch.zeros_like(row_sums))
    scale = torch.diag(inverse_sqrt)
    return (scale @ matrix.T @ scale).to(torch.float32)


def propagate(adjacency: torch.Tensor, nodes: torch.Tensor) -> torch.Tensor:
    """adjacency [N, N] @ x for every x of a batch nodes [U, N, D] -> [U, N, D]: one
    [N, N] x [N, U*D] GEMM (faster than a broadcast batched matmul, forward and backward)."""
    u, n, d = nodes.shape
    flat = nodes.transpose(0, 1).reshape(n, u * d)
    return (adjacency @ flat).reshape(n, u, d).transpose(0, 1)


@dataclass(frozen=True)
class MjolnirConfig:
    """Sizes of MJOLNIR-o (defaults: the original's, N = 101 classes, E = 300)."""

    num_classes: int = 101
    embed_dim: int = 300
    hidden_size: int = 512  # LSTM hidden and cell width
    gcn_out: int = 512  # final_mapping output width
    gcn_node_out: int = CONTEXT_WIDTH  # width of H3 (W2's output)
    action_embed: int = 10  # embed_action output width
    num_actions: int = NUM_ACTIONS
    # True: embed_action also reads whether the last action failed (one more input column).
    action_feedback: bool = False

    @property
    def action_input(self) -> int:
        """Width of the previous-action input: the distribution, plus the failure bit."""
        return self.num_actions + int(self.action_feedback)

    @property
    def lstm_input(self) -> int:
        return self.action_embed + CONTEXT_WIDTH * self.num_classes + self.gcn_out

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> MjolnirConfig:
        """The config a checkpoint records (files written before ``action_feedback``: off)."""
        sizes = {key: int(values[key]) for key in cls.__dataclass_fields__
                 if key in values and key != "action_feedback"}
        return cls(**sizes, action_feedback=bool(values.get("action_feedback", False)))


def previous_action_input(probs: torch.Tensor, failed: torch.Tensor | np.ndarray | None) -> torch.Tensor:
    """What the next step reads of the last one: the action distribution [B, 6], or with
    ``failed`` (bool [B]: the last action left the state unchanged) [B, 7] = [probs | failed]."""
    if failed is None:
        return probs
    bit = torch.as_tensor(np.asarray(failed), device=probs.device).to(probs.dtype)[:, None]
    return torch.cat([probs, bit], dim=1)


class ObjectGraph(nn.Module):
    """MJOLNIR's object-relation GCN (shared by MJOLNIR-o and MJOLNIR-r): parameters ``A``,
    ``all_glove``, ``W0``-``W3``, ``final_mapping`` and the ways to compute its layers.

    ``config``: any config with ``num_classes`` N, ``embed_dim`` E, ``gcn_node_out`` and
    ``gcn_out``; ``embeddings``: float32 [N, E] class vectors (frozen buffer ``all_glove``);
    ``adjacency``: [N, N] binary (or weighted) class relation matrix, stored normalised as
    the trainable parameter ``A``.
    """

    def __init__(self, config, embeddings: np.ndarray, adjacency: np.ndarray):
        super().__init__()
        n, e = config.num_classes, config.embed_dim
        embeddings = np.asarray(embeddings, dtype=np.float32)
        if embeddings.shape != (n, e):
            raise ValueError(f"embeddings have shape {embeddings.shape}, config wants {(n, e)}")
        if np.shape(adjacency) != (n, n):
            raise ValueError(f"adjacency has shape {np.shape(adjacency)}, config wants {(n, n)}")
        self.config = config
        self.A = nn.Parameter(normalize_adjacency(adjacency))
        self.register_buffer("all_glove", torch.from_numpy(embeddings.copy()))
        self.W0 = nn.Linear(n + e, n + e, bias=False)
        self.W1 = nn.Linear(n + e, n + e, bias=False)
        self.W2 = nn.Linear(n + e, config.gcn_node_out, bias=False)
        self.W3 = nn.Linear(config.gcn_node_out + CONTEXT_WIDTH, 1, bias=False)
        self.final_mapping = nn.Linear(n, config.gcn_out)

    def gcn_nodes(self, detection_part: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """The last GCN layer relu(W3 (A [H3 | context])) [B, N] from its detection-only term
        ``A (H3 W3_h^T)`` [B, N] and the context matrices [B, N, 5]."""
        w3_context = self.W3.weight[0, self.config.gcn_node_out:]  # [5]
        # A (context W3_c^T) per row, written as [B, N] x A^T: one GEMM over the rows, so a
        # row's result does not depend on where it sits in the batch (a broadcast matmul
        # over [B, N, 1] does).
        context_term = (context * w3_context).sum(-1) @ self.A.T  # [B, N]
        return F.relu(detection_part + context_term)

    def reference_gcn(self, detection: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """The literal GCN of one state: detection [N], context [N, 5] -> final_mapping's
        output [1, gcn_out]."""
        n = self.config.num_classes
        x = torch.cat([detection.to(torch.float32).repeat(n, 1), self.all_glove], dim=1)  # [N, N+E]
        x = F.relu(self.W0(self.A @ x))
        x = F.relu(self.W1(self.A @ x))
        x = F.relu(self.W2(self.A @ x))
        x = torch.cat([x, context.to(torch.float32)], dim=1)
        x = F.relu(self.W3(self.A @ x)).view(1, n)
        return self.final_mapping(x)

    def _propagate(self, nodes: torch.Tensor) -> torch.Tensor:
        return propagate(self.A, nodes)

    def _first_layer_terms(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """What the first GCN layer takes from the weights alone (``A X = [(A 1) d^T | A Emb]``):
        A 1 [N], W0's detection columns W0_d [N+E, N] and the constant A Emb W0_e^T [N, N+E]."""
        n = self.config.num_classes
        ones_term = self.A.sum(dim=1)  # first: the autograd graph keeps detection_part's order
        w0_detection, w0_embedding = self.W0.weight[:, :n], self.W0.weight[:, n:]
        return ones_term, w0_detection, self.A @ (self.all_glove @ w0_embedding.T)

    def detection_part(self, patterns: torch.Tensor) -> torch.Tensor:
        """A (H3 W3_h^T) for U unique detection rows [U, N] -> [U, N] (fast, batched)."""
        ones_term, w0_detection, constant = self._first_layer_terms()
        h1 = F.relu(ones_term[None, :, None] * (patterns @ w0_detection.T)[:, None, :]
                    + constant[None])
        h2 = F.relu(self.W1(self._propagate(h1)))
        h3 = F.relu(self.W2(self._propagate(h2)))  # [U, N, 5]
        w3_nodes = self.W3.weight[:, :self.config.gcn_node_out]
        return torch.matmul(self.A, h3 @ w3_nodes.T).squeeze(-1)

    def invariant_detection_part(self, patterns: torch.Tensor) -> torch.Tensor:
        """``detection_part`` for evaluation (no gradients): [U, N] -> [U, N], each row
        bitwise the same whatever other rows share the call.

        Computed in blocks of ``MIN_INVARIANT_ROWS`` patterns (the last one padded), so every
        GEMM has the same shape whatever U is and a pattern's arithmetic cannot depend on
        its neighbours or on the number of patterns (``_detection_block``).
        """
        terms = self._first_layer_terms()  # once per call, not per block
        return in_invariant_blocks(lambda block: self._detection_block(block, *terms), patterns)

    def _detection_block(self, patterns: torch.Tensor, ones_term: torch.Tensor,
                         w0_detection: torch.Tensor, constant: torch.Tensor) -> torch.Tensor:
        """``detection_part`` of one block of patterns [U, N] (the first layer's weight terms
        given), node-major: with H [N, U, D] each A-propagation is one [N, N] x [N, U*D]
        GEMM and W1, W2 act on N*U rows."""
        n = self.config.num_classes
        rows = patterns.shape[0]
        signal = patterns @ w0_detection.T  # [U, N+E]
        width = signal.shape[1]
        # In place where a fresh tensor would only be copied: same operations, same bits.
        h1 = (ones_term[:, None, None] * signal[None]).add_(constant[:, None, :]).relu_()  # [N, U, N+E]
        h2 = self.W1((self.A @ h1.reshape(n, rows * width)).reshape(n, rows, width)).relu_()
        h3 = invariant_linear((self.A @ h2.reshape(n, rows * width)).reshape(n, rows, width),
                              self.W2.weight).relu_()
        w3_nodes = self.W3.weight[:, :self.config.gcn_node_out]
        return (self.A @ (h3 @ w3_nodes.T).reshape(n, rows)).T

    def training_detection_part(self, patterns: torch.Tensor,
                                dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """``detection_part`` for training: [U, N] -> [U, N], differentiable, its GEMMs in
        ``dtype`` (bfloat16 runs them about 3x faster on CPUs with bf16 units; the
        parameters and the result stay float32).

        Node-major layout [N, U, D] (an A-propagation is one [N, N] x [N, U*D] GEMM with
        no transposed copy), and ``W (A H) = A (W H)`` applied to W2 so the second
        propagation is 5 wide instead of N+E. Equal to ``detection_part`` up to rounding.
        """
        n = self.config.num_classes
        adjacency = self.A.to(dtype)
        w0_detection, w0_embedding = self.W0.weight[:, :n], self.W0.weight[:, n:]
        constant = (self.A @ (self.all_glove @ w0_embedding.T)).to(dtype)  # [N, D], once per call
        signal = (patterns.to(torch.float32) @ w0_detection.T).to(dtype)  # [U, D]
        count, width = signal.shape
        ones_term = self.A.sum(dim=1).to(dtype)  # A 1, [N]
        h1 = F.relu(ones_term[:, None, None] * signal[None] + constant[:, None, :])  # [N, U, D]
        z1 = h1 @ self.W1.weight.to(dtype).T
        h2 = F.relu((adjacency @ z1.reshape(n, count * width)).reshape(n, count, width))
        z2 = h2 @ self.W2.weight.to(dtype).T  # [N, U, 5]
        k = z2.shape[-1]
        h3 = F.relu((adjacency @ z2.reshape(n, count * k)).reshape(n, count, k)).to(torch.float32)
        w3_nodes = self.W3.weight[0, :self.config.gcn_node_out]
        return (self.A @ (h3 @ w3_nodes)).T


class MjolnirO(ObjectGraph):
    """MJOLNIR-o actor-critic: the object graph plus an LSTM over [context | action | GCN]
    (arguments as ``ObjectGraph``)."""

    def __init__(self, config: MjolnirConfig, embeddings: np.ndarray, adjacency: np.ndarray):
        super().__init__(config, embeddings, adjacency)
        self.embed_action = nn.Linear(config.action_input, config.action_embed)
        self.lstm = nn.LSTMCell(config.lstm_input, config.hidden_size)
        self.actor_linear = nn.Linear(config.hidden_size, config.num_actions)
        self.critic_linear = nn.Linear(config.hidden_size, 1)
        self._folded_version: tuple | None = None
        self._folded: tuple[torch.Tensor, torch.Tensor] | None = None

    # -- shared pieces -----------------------------------------------------------------------
    def initial_state(self, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Zero (h, c), float32 [batch, hidden_size] each."""
        zeros = torch.zeros(batch, self.config.hidden_size, device=self.A.device)
        return zeros, zeros.clone()

    def head(self, detection_part, context, prev_action_probs, hidden, folded=None):
        """From the last GCN layer's detection-only term [B, N] to logits, value, (h, c).

        ``folded``: the eval-time weights of ``_folded_weights`` (final_mapping folded into
        the LSTM's input weights, one GEMM for all gates), else the modules as they are.
        """
        if folded is None:
            h, c = self.lstm(self._lstm_inputs(detection_part, context, prev_action_probs), hidden)
        else:
            gcn_nodes = self.gcn_nodes(detection_part, context)  # [B, N]
            action = F.relu(eval_linear(self.embed_action, prev_action_probs))
            weight, bias = folded
            inputs = torch.cat([context.flatten(1), action, gcn_nodes, hidden[0]], dim=1)
            gates = torch.addmm(bias, inputs, weight.T)
            in_gate, forget_gate, cell_gate, out_gate = gates.chunk(4, dim=1)
            c = torch.sigmoid(forget_gate) * hidden[1] + torch.sigmoid(in_gate) * torch.tanh(cell_gate)
            h = torch.sigmoid(out_gate) * torch.tanh(c)
            return eval_linear(self.actor_linear, h), eval_linear(self.critic_linear, h), (h, c)
        return self.actor_linear(h), self.critic_linear(h), (h, c)

    def _lstm_inputs(self, detection_part, context, prev_action_probs) -> torch.Tensor:
        """The LSTM's input [B, 5N + 10 + 512] (the original's concatenation order)."""
        gcn_nodes = self.gcn_nodes(detection_part, context)  # [B, N]
        action = F.relu(self.embed_action(prev_action_probs))
        return torch.cat([context.flatten(1), action, self.final_mapping(gcn_nodes)], dim=1)

    def head_over_rollout(self, detection_part, context, prev_action_probs, hidden, keep):
        """``head`` over a whole recorded rollout, for training: detection_part [T, b, N],
        context [T, b, N, 5], prev_action_probs [T, b, action_input], hidden (h0, c0) [b, H] each,
        keep [T, b] (0 where an episode ended at step t: the state resets) -> logits
        [T, b, 6], values [T, b]. Equal to calling ``head`` step by step (up to rounding),
        with every GEMM but the recurrent one over all T x b rows at once."""
        steps, batch = keep.shape
        inputs = self._lstm_inputs(detection_part.flatten(0, 1), context.flatten(0, 1),
                                   prev_action_probs.flatten(0, 1))
        h = lstm_over_rollout(self.lstm, inputs.reshape(steps, batch, -1), hidden, keep)
        flat = h.reshape(steps * batch, -1)
        return (self.actor_linear(flat).reshape(steps, batch, -1),
                self.critic_linear(flat).reshape(steps, batch))

    def _folded_weights(self) -> tuple[torch.Tensor, torch.Tensor]:
        """LSTM gate weights over [context | action | GCN nodes (N) | h] and their bias.

        W_ih's GCN block times final_mapping replaces the 512-wide GCN output by the N node
        values (exact algebra: W (M x + m) = (W M) x + W m), so a step costs one GEMM of
        width 10 + 5N + N + H instead of 10 + 5N + 512 + H, plus no final_mapping.
        """
        split = self.config.action_embed + CONTEXT_WIDTH * self.config.num_classes
        w_ih = self.lstm.weight_ih
        w_gcn = w_ih[:, split:]  # [4H, 512]
        weight = torch.cat([w_ih[:, :split], w_gcn @ self.final_mapping.weight, self.lstm.weight_hh], 1)
        bias = self.lstm.bias_ih + self.lstm.bias_hh + w_gcn @ self.final_mapping.bias
        return weight, bias

    def eval_head(self, detection_part, context, prev_action_probs, hidden):
        """``head`` without gradients for evaluation: the folded weights (recomputed when
        the weights changed) and rows padded to ``MIN_INVARIANT_ROWS``, so a row's result
        does not depend on the batch. Same arguments and results as ``head``."""
        version = weights_version(self)
        if version != self._folded_version:
            self._folded = self._folded_weights()
            self._folded_version = version
        batch = detection_part.shape[0]
        logits, value, (h, c) = self.head(
            pad_rows(detection_part), pad_rows(context.to(torch.float32)),
            pad_rows(prev_action_probs.to(torch.float32)),
            (pad_rows(hidden[0]), pad_rows(hidden[1])), self._folded)
        return logits[:batch], value[:batch], (h[:batch], c[:batch])

    # -- forward passes ----------------------------------------------------------------------
    def forward(self, detection: torch.Tensor, context: torch.Tensor,
                prev_action_probs: torch.Tensor, hidden: tuple[torch.Tensor, torch.Tensor]):
        """Fast batched forward.

        detection [B, N], context [B, N, 5], prev_action_probs [B, 6] (``action_input``
        wide: 7 with ``action_feedback``), hidden (h, c) [B, H] each -> logits [B, 6],
        value [B, 1], (h, c). Differentiable; in eval mode
        with gradients off, ``invariant_detection_part`` and ``eval_head``, so a row's
        result does not depend on the batch.
        """
        detection = detection.to(torch.float32)
        patterns, inverse = torch.unique(detection.detach(), dim=0, return_inverse=True)
        if self.training or torch.is_grad_enabled():
            return self.head(self.detection_part(patterns)[inverse], context.to(torch.float32),
                              prev_action_probs.to(torch.float32), hidden)
        unique_part = self.invariant_detection_part(patterns.contiguous())
        return self.eval_head(unique_part[inverse], context, prev_action_probs, hidden)

    def forward_reference(self, detection: torch.Tensor, context: torch.Tensor,
                          prev_action_probs: torch.Tensor,
                          hidden: tuple[torch.Tensor, torch.Tensor]):
        """The literal computation, one row at a time (same signature as ``forward``)."""
        h_all, c_all, logits_all, values_all = [], [], [], []
        for row in range(detection.shape[0]):
            gcn = self.reference_gcn(detection[row], context[row])
            action = F.relu(self.embed_action(prev_action_probs[row:row + 1].to(torch.float32)))
            features = torch.cat([context[row].reshape(1, -1).to(torch.float32), action, gcn], 1)
            h, c = self.lstm(features, (hidden[0][row:row + 1], hidden[1][row:row + 1]))
            h_all.append(h)
            c_all.append(c)
            logits_all.append(self.actor_linear(h))
            values_all.append(self.critic_linear(h))
        return (torch.cat(logits_all), torch.cat(values_all),
                (torch.cat(h_all), torch.cat(c_all)))
