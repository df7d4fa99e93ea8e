"""The paper's Table 1 baselines that read the frame map: Target-driven VN, Scene Prior and
MJOLNIR-r (SAVN, Target-driven VN plus test-time adaptation, is in ``agents/baselines/savn.py``).

Layouts follow the originals (allenai/savn ``models/basemodel.py``, ``models/gcn.py``;
cassieqiuyd/MJOLNIR ``models/mjolnir_r.py``), so their state dicts map onto these modules
by renaming (``baselines/checkpoint.py``); their sizes are in ``configs.py``. For a frame
map C x H x W (the ResNet-18 map 512 x 7 x 7 on AI2-THOR data, 16 x 4 x 4 on the built-in
world):

- Target-driven VN: relu(1x1 conv C -> 64) (``conv1``), dropout; the target embedding
  relu(E -> 64) (``embed_glove``) and the previous action distribution relu(6 -> 10)
  (``embed_action``) tiled over the map; relu(1x1 conv 138 -> 64) (``pointwise``),
  dropout; flattened channel-major (64 H W) into an LSTMCell (hidden 512), then actor (6
  logits) and critic (1 value).
- Scene Prior: the same plus a GCN over n graph nodes whose output (512) joins the LSTM
  input: node i = [relu-free Linear(class scores -> 512) | Linear(word embedding_i ->
  512)], H1 = relu(W0 (A X)) [1024 -> 1024], H2 = relu(W1 (A H1)), H3 = relu(W2 (A H2))
  [-> 1], flattened, Linear(n -> 512). The original's class scores are the ImageNet
  classifier's sigmoid outputs on the frame (1000) over an 83-node graph; ours by default
  take the world's detection vector (N) over the N classes with our relation prior as A
  (``score_source="detection"``); ``"frame-classifier"`` keeps the original's frozen
  classifier (an imported checkpoint brings its weights).
- MJOLNIR-r: the Target-driven VN visual stream plus MJOLNIR's object graph
  (``networks.ObjectGraph``, the GCN of MJOLNIR-o, -> 512); LSTM input 64 H W + 512.

Each network has ``forward`` (batched: rows [B, ...] -> logits [B, 6], value [B, 1], (h, c)
[B, hidden] each; with gradients off the rows are padded to ``MIN_INVARIANT_ROWS`` so a
row's result does not depend on the batch) and ``forward_reference`` (the literal
computation one row at a time, as the originals; the ground truth of the tests).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ditaeval.agents.baselines.configs import MjolnirRConfig, ScenePriorConfig, TargetDrivenConfig
from ditaeval.agents.mjolnir.detection_table import DetectionPartTable
from ditaeval.agents.mjolnir.networks import (
    ObjectGraph,
    in_invariant_blocks,
    linear,
    normalize_adjacency,
    pad_rows,
    propagate,
)
from ditaeval.agents.mjolnir.recurrence import lstm_over_rollout
from ditaeval.errors import DitaevalError

Hidden = tuple[torch.Tensor, torch.Tensor]
StepOutput = tuple[torch.Tensor, torch.Tensor, Hidden]


def _padded_step(step: Callable[..., StepOutput], inputs: tuple, hidden: Hidden) -> StepOutput:
    """``step(*inputs, hidden)``; with gradients off every row input (None passes through) is
    padded to ``MIN_INVARIANT_ROWS`` rows and the results cut back, so a row's result does
    not depend on the batch (see ``networks.MIN_INVARIANT_ROWS``)."""
    if torch.is_grad_enabled():
        return step(*inputs, hidden)
    batch = hidden[0].shape[0]
    padded = tuple(None if x is None else pad_rows(x) for x in inputs)
    logits, value, (h, c) = step(*padded, (pad_rows(hidden[0]), pad_rows(hidden[1])))
    return logits[:batch], value[:batch], (h[:batch], c[:batch])


class TargetDrivenVN(nn.Module):
    """Target-driven VN actor-critic (the original's ``BaseModel``).

    ``extra_lstm_input``: width a subclass appends to the LSTM input (a GCN's output).
    """

    def __init__(self, visual: TargetDrivenConfig, extra_lstm_input: int = 0):
        super().__init__()
        self.config = visual
        self.visual_config = visual
        v = visual
        self.conv1 = nn.Conv2d(v.frame.channels, v.visual_channels, 1)
        self.embed_glove = nn.Linear(v.embed_dim, v.target_channels)
        self.embed_action = nn.Linear(v.num_actions, v.action_embed)
        self.pointwise = nn.Conv2d(v.visual_channels + v.target_channels + v.action_embed, v.fused_channels, 1)
        self.lstm = nn.LSTMCell(v.visual_width + extra_lstm_input, v.hidden_size)
        self.actor_linear = nn.Linear(v.hidden_size, v.num_actions)
        self.critic_linear = nn.Linear(v.hidden_size, 1)
        self.dropout = nn.Dropout(v.dropout)

    def initial_state(self, batch: int) -> Hidden:
        """Zero (h, c), float32 [batch, hidden_size] each."""
        zeros = torch.zeros(batch, self.visual_config.hidden_size, device=self.actor_linear.weight.device)
        return zeros, zeros.clone()

    # -- batched pieces, on explicit weights (the module's own, or one episode's under vmap) ----
    def visual_stream(self, weights: dict[str, torch.Tensor], frame_map: torch.Tensor,
                      target_embedding: torch.Tensor, prev_action_probs: torch.Tensor) -> torch.Tensor:
        """frame_map [B, C, H, W], target_embedding [B, E], prev_action_probs [B, 6] ->
        [B, fused_channels H W] (channel-major, as the original flattens [B, 64, H, W])."""
        v = self.visual_config
        pixels = frame_map.flatten(2).transpose(1, 2)  # [B, HW, C]: a 1x1 conv is a GEMM over positions
        visual = self.dropout(F.relu(linear(pixels, weights["conv1.weight"].flatten(1),
                                              weights["conv1.bias"])))
        target = F.relu(linear(target_embedding, weights["embed_glove.weight"], weights["embed_glove.bias"]))
        action = F.relu(linear(prev_action_probs, weights["embed_action.weight"],
                                 weights["embed_action.bias"]))
        w_visual, w_target, w_action = weights["pointwise.weight"].flatten(1).split(
            [v.visual_channels, v.target_channels, v.action_embed], dim=1)
        # The tiled target and action channels are equal at every position: their share of
        # the pointwise conv is computed once per row instead of H W times.
        tiled = linear(target, w_target) + linear(action, w_action, weights["pointwise.bias"])  # [B, 64]
        fused = self.dropout(F.relu(linear(visual, w_visual) + tiled[:, None, :]))  # [B, HW, 64]
        return fused.transpose(1, 2).flatten(1)

    def recurrent_head(self, weights: dict[str, torch.Tensor], features: torch.Tensor,
                       hidden: Hidden) -> StepOutput:
        """LSTMCell (gates i, f, g, o as ``nn.LSTMCell``), actor and critic: features
        [B, lstm input], (h, c) [B, hidden] -> logits [B, 6], value [B, 1], (h, c)."""
        gates = (linear(features, weights["lstm.weight_ih"], weights["lstm.bias_ih"])
                 + linear(hidden[0], weights["lstm.weight_hh"], weights["lstm.bias_hh"]))
        in_gate, forget_gate, cell_gate, out_gate = gates.chunk(4, dim=1)
        c = torch.sigmoid(forget_gate) * hidden[1] + torch.sigmoid(in_gate) * torch.tanh(cell_gate)
        h = torch.sigmoid(out_gate) * torch.tanh(c)
        logits = linear(h, weights["actor_linear.weight"], weights["actor_linear.bias"])
        value = linear(h, weights["critic_linear.weight"], weights["critic_linear.bias"])
        return logits, value, (h, c)

    def step_with(self, weights: dict[str, torch.Tensor], frame_features: torch.Tensor,
                  target_embedding: torch.Tensor, prev_action_probs: torch.Tensor,
                  hidden: Hidden) -> StepOutput:
        """One batched step on explicit weights (arguments as ``forward``)."""
        features = self.visual_stream(weights, self.visual_config.frame.to_map(frame_features),
                                      target_embedding.to(torch.float32), prev_action_probs.to(torch.float32))
        return self.recurrent_head(weights, features, hidden)

    def forward(self, frame_features: torch.Tensor, target_embedding: torch.Tensor,
                prev_action_probs: torch.Tensor, hidden: Hidden) -> StepOutput:
        """frame_features [B, C H W], target_embedding [B, E], prev_action_probs [B, 6],
        hidden (h, c) [B, hidden] each -> logits [B, 6], value [B, 1], (h, c)."""
        return self.step_on(self.lstm_input, (frame_features, target_embedding, prev_action_probs), hidden)

    def step_on(self, lstm_input: Callable[..., torch.Tensor], inputs: tuple, hidden: Hidden) -> StepOutput:
        """One step of the rows ``inputs`` (tensors [B, ...]) whose LSTM input [B, in] is
        ``lstm_input(*inputs)``: the subclasses' ``forward`` and ``forward_from_table``."""
        def step(*rows_and_memory):
            *rows, memory = rows_and_memory
            return self.recurrent_head(dict(self.named_parameters()), lstm_input(*rows), memory)

        return _padded_step(step, inputs, hidden)

    def lstm_input(self, *rows: torch.Tensor) -> torch.Tensor:
        """The LSTM input [R, in] of R rows: the forward's row inputs, then prev_action_probs."""
        frame_features, target_embedding, prev_action_probs = rows
        return self.visual_stream(dict(self.named_parameters()), self.visual_config.frame.to_map(frame_features),
                                  target_embedding.to(torch.float32), prev_action_probs.to(torch.float32))

    def over_rollout(self, rows: tuple[torch.Tensor, ...], steps: int, hidden: Hidden,
                     keep: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The network over a recorded rollout, for training: ``rows`` the ``lstm_input``
        arguments of all T x b rows (step-major, the previous action distributions last),
        hidden (h0, c0) [b, H] each, keep [T, b] (0 where an episode ended at step t: the
        memory resets) -> logits [T, b, 6], values [T, b]. Equal to ``forward`` step by step
        (up to rounding), every GEMM but the recurrent one over all rows at once."""
        batch = keep.shape[1]
        features = self.lstm_input(*rows).reshape(steps, batch, -1)
        h = lstm_over_rollout(self.lstm, features, hidden, keep).reshape(steps * batch, -1)
        return (self.actor_linear(h).reshape(steps, batch, -1), self.critic_linear(h).reshape(steps, batch))

    # -- the literal computation, one row at a time ------------------------------------------
    def reference_visual_stream(self, frame_features: torch.Tensor, target_embedding: torch.Tensor,
                                prev_action_probs: torch.Tensor) -> torch.Tensor:
        """One state as the original: [1, C H W], [1, E], [1, 6] -> [1, fused_channels H W]."""
        frame_map = self.visual_config.frame.to_map(frame_features)
        height, width = frame_map.shape[2:]
        target = F.relu(self.embed_glove(target_embedding.to(torch.float32)))
        action = F.relu(self.embed_action(prev_action_probs.to(torch.float32)))
        x = self.dropout(F.relu(self.conv1(frame_map)))
        x = torch.cat([x, target.view(1, -1, 1, 1).repeat(1, 1, height, width),
                       action.view(1, -1, 1, 1).repeat(1, 1, height, width)], dim=1)
        return self.dropout(F.relu(self.pointwise(x))).view(1, -1)

    def reference_rows(self, batch: int, row_features: Callable[[int], torch.Tensor],
                       hidden: Hidden) -> StepOutput:
        """The LSTM, actor and critic modules row by row on ``row_features(row)`` [1, in]."""
        outputs = []
        for row in range(batch):
            h, c = self.lstm(row_features(row), (hidden[0][row:row + 1], hidden[1][row:row + 1]))
            outputs.append((self.actor_linear(h), self.critic_linear(h), h, c))
        logits, values, h, c = (torch.cat(parts) for parts in zip(*outputs, strict=True))
        return logits, values, (h, c)

    def forward_reference(self, frame_features: torch.Tensor, target_embedding: torch.Tensor,
                          prev_action_probs: torch.Tensor, hidden: Hidden) -> StepOutput:
        """The literal computation, one row at a time (same signature as ``forward``)."""
        return self.reference_rows(frame_features.shape[0], lambda row: self.reference_visual_stream(
            frame_features[row:row + 1], target_embedding[row:row + 1], prev_action_probs[row:row + 1]), hidden)


class ScenePrior(TargetDrivenVN):
    """Scene Prior (the original's ``GCN``): Target-driven VN plus a GCN over a class graph.

    ``node_embeddings``: float32 [n, node_embed_dim] word vectors of the graph nodes
    (buffer ``all_glove``); ``adjacency``: [n, n] relation matrix, stored normalised as the
    trainable ``A``. With ``score_source="frame-classifier"`` the frozen buffers
    ``frame_classifier_weight`` [S, C] and ``frame_classifier_bias`` [S] (zero until a
    checkpoint fills them) give the class scores sigmoid(W mean_HW(map) + b).
    """

    def __init__(self, config: ScenePriorConfig, node_embeddings: np.ndarray, adjacency: np.ndarray):
        super().__init__(config.visual, extra_lstm_input=config.gcn_out)
        self.config = config
        n, width = config.num_nodes, config.node_width
        node_embeddings = np.asarray(node_embeddings, dtype=np.float32)
        if node_embeddings.shape != (n, config.node_embed_dim):
            raise ValueError(f"node embeddings have shape {node_embeddings.shape}, config wants "
                             f"{(n, config.node_embed_dim)}")
        if np.shape(adjacency) != (n, n):
            raise ValueError(f"adjacency has shape {np.shape(adjacency)}, config wants {(n, n)}")
        self.A = nn.Parameter(normalize_adjacency(adjacency))
        self.register_buffer("all_glove", torch.from_numpy(node_embeddings.copy()))
        self.get_word_embed = nn.Linear(config.node_embed_dim, width)
        self.get_class_embed = nn.Linear(config.score_dim, width)
        self.W0 = nn.Linear(2 * width, 2 * width, bias=False)
        self.W1 = nn.Linear(2 * width, 2 * width, bias=False)
        self.W2 = nn.Linear(2 * width, 1, bias=False)
        self.final_mapping = nn.Linear(n, config.gcn_out)
        if config.score_source == "frame-classifier":
            channels = config.visual.frame.channels
            self.register_buffer("frame_classifier_weight", torch.zeros(config.score_dim, channels))
            self.register_buffer("frame_classifier_bias", torch.zeros(config.score_dim))

    def class_scores(self, frame_map: torch.Tensor, detection: torch.Tensor | None) -> torch.Tensor:
        """The GCN's class scores [B, S]: the detection vector [B, N], or the frozen
        classifier on the map averaged over its positions (the original's ResNet head)."""
        if self.config.score_source == "detection":
            if detection is None:
                raise DitaevalError("this Scene Prior reads the detection vector; none was given")
            return detection.to(torch.float32)
        pooled = frame_map.mean(dim=(2, 3))
        return torch.sigmoid(linear(pooled, self.frame_classifier_weight, self.frame_classifier_bias))

    def graph(self, scores: torch.Tensor) -> torch.Tensor:
        """The GCN for a batch of class scores [B, S] -> [B, gcn_out].

        ``A X = [(A 1) s^T | A word]`` for X = [class embedding s on every row | word
        embeddings], so the first layer is relu((A 1) (W0_s s)^T + A word W0_w^T): the
        n-fold repeated class part is never built."""
        width = self.config.node_width
        class_embed = self.get_class_embed(scores)  # [B, width]
        word_embed = self.get_word_embed(self.all_glove)  # [n, width]
        w0_class, w0_word = self.W0.weight[:, :width], self.W0.weight[:, width:]
        constant = self.A @ (word_embed @ w0_word.T)  # [n, 2 width]
        h1 = F.relu(self.A.sum(dim=1)[None, :, None] * (class_embed @ w0_class.T)[:, None, :] + constant[None])
        h2 = F.relu(self.W1(propagate(self.A, h1)))
        h3 = F.relu(self.W2(propagate(self.A, h2))).squeeze(-1)  # [B, n]
        return self.final_mapping(h3)

    def reference_graph(self, scores: torch.Tensor) -> torch.Tensor:
        """The literal GCN of one state: scores [1, S] -> [1, gcn_out]."""
        n = self.config.num_nodes
        x = torch.cat([self.get_class_embed(scores).repeat(n, 1), self.get_word_embed(self.all_glove)], dim=1)
        x = F.relu(self.W0(self.A @ x))
        x = F.relu(self.W1(self.A @ x))
        x = F.relu(self.W2(self.A @ x))
        return self.final_mapping(x.view(1, n))

    def invariant_graph(self, patterns: torch.Tensor) -> torch.Tensor:
        """``graph`` for evaluation (no gradients): detection patterns [U, N] -> [U, gcn_out],
        in blocks of ``MIN_INVARIANT_ROWS`` (the last one padded), so a row is bitwise the
        same whatever other rows share the call (``DetectionPartTable``)."""
        return in_invariant_blocks(self.graph, patterns)

    def lstm_input(self, frame_features, target_embedding, detection, prev_action_probs,
                   graph: torch.Tensor | None = None) -> torch.Tensor:
        """The LSTM's input [B, visual + gcn_out]; ``graph``: the GCN's output [B, gcn_out]
        of the rows when the caller has it (evaluation's ``DetectionPartTable``)."""
        weights = dict(self.named_parameters())
        frame_map = self.visual_config.frame.to_map(frame_features)
        visual = self.visual_stream(weights, frame_map, target_embedding.to(torch.float32),
                                    prev_action_probs.to(torch.float32))
        if graph is not None:
            return torch.cat([visual, graph], dim=1)
        scores = self.class_scores(frame_map, detection)
        if self.config.score_source == "detection" and torch.is_grad_enabled():
            # In training the GCN of a detection pattern is computed once per distinct row
            # (the gradient of a repeated row is the sum over its rows, as indexing gives).
            patterns, inverse = torch.unique(scores.detach(), dim=0, return_inverse=True)
            graph = self.graph(patterns)[inverse]
        else:
            graph = self.graph(scores)
        return torch.cat([visual, graph], dim=1)

    def forward(self, frame_features: torch.Tensor, target_embedding: torch.Tensor,
                detection: torch.Tensor | None, prev_action_probs: torch.Tensor, hidden: Hidden) -> StepOutput:
        """As ``TargetDrivenVN.forward`` plus detection [B, N] (the class scores of
        ``score_source="detection"``; None for ``"frame-classifier"``)."""
        return self.step_on(self.lstm_input, (frame_features, target_embedding, detection, prev_action_probs), hidden)

    def pattern_table(self) -> DetectionPartTable:
        """Evaluation's table of the GCN's output per detection pattern (score_source
        ``detection``: the GCN reads nothing else)."""
        if self.config.score_source != "detection":
            raise DitaevalError(f"a Scene Prior on {self.config.score_source} scores has no table of detection "
                                f"patterns")
        return DetectionPartTable(self, self.invariant_graph, self.config.gcn_out)

    def forward_from_table(self, frame_features: torch.Tensor, target_embedding: torch.Tensor,
                           graph: torch.Tensor, prev_action_probs: torch.Tensor, hidden: Hidden) -> StepOutput:
        """``forward`` (no gradients) with the rows' GCN output [B, gcn_out] from
        ``pattern_table`` in place of their detection vectors."""
        def table_input(frame, target, graph_rows, probs):
            return self.lstm_input(frame, target, None, probs, graph=graph_rows)

        return self.step_on(table_input, (frame_features, target_embedding, graph, prev_action_probs), hidden)

    def forward_reference(self, frame_features: torch.Tensor, target_embedding: torch.Tensor,
                          detection: torch.Tensor | None, prev_action_probs: torch.Tensor,
                          hidden: Hidden) -> StepOutput:
        """The literal computation, one row at a time (same signature as ``forward``)."""
        def row_features(row: int) -> torch.Tensor:
            frame = frame_features[row:row + 1]
            scores = self.class_scores(self.visual_config.frame.to_map(frame),
                                       None if detection is None else detection[row:row + 1])
            visual = self.reference_visual_stream(frame, target_embedding[row:row + 1],
                                                  prev_action_probs[row:row + 1])
            return torch.cat([visual, self.reference_graph(scores)], dim=1)

        return self.reference_rows(frame_features.shape[0], row_features, hidden)


def reads_detection(model: TargetDrivenVN) -> bool:
    """Whether the network reads the detection vector (MJOLNIR-r, Scene Prior on detections):
    its graph is then over our classes, initialised from our relation prior."""
    return isinstance(model, MjolnirR) or (isinstance(model, ScenePrior) and model.config.score_source == "detection")


class MjolnirR(TargetDrivenVN):
    """MJOLNIR-r: Target-driven VN's visual stream plus MJOLNIR's object graph (``graph``,
    an ``ObjectGraph``: its ``embeddings`` [N, E] and ``adjacency`` [N, N] as there)."""

    def __init__(self, config: MjolnirRConfig, embeddings: np.ndarray, adjacency: np.ndarray):
        super().__init__(config.visual, extra_lstm_input=config.gcn_out)
        self.config = config
        self.graph = ObjectGraph(config, embeddings, adjacency)
        self.gcn_dtype = torch.float32  # the GCN's GEMMs with gradients (the trainer may pick bfloat16)

    def lstm_input(self, frame_features, target_embedding, detection, context, prev_action_probs,
                   detection_part: torch.Tensor | None = None) -> torch.Tensor:
        """The LSTM's input [B, visual + gcn_out]; ``detection_part``: the GCN's detection
        part [B, N] of the rows when the caller has it (evaluation's ``DetectionPartTable``),
        else it is computed from ``detection``."""
        visual = self.visual_stream(dict(self.named_parameters()), self.visual_config.frame.to_map(frame_features),
                                    target_embedding.to(torch.float32), prev_action_probs.to(torch.float32))
        if detection_part is None:
            # The GCN's detection part depends on the detection vector only: once per distinct row.
            patterns, inverse = torch.unique(detection.to(torch.float32).detach(), dim=0, return_inverse=True)
            if torch.is_grad_enabled():
                part = self.graph.training_detection_part(patterns, self.gcn_dtype)
            else:
                part = self.graph.invariant_detection_part(patterns.contiguous())
            detection_part = part[inverse]
        nodes = self.graph.gcn_nodes(detection_part, context.to(torch.float32))
        return torch.cat([visual, self.graph.final_mapping(nodes)], dim=1)

    def forward(self, frame_features: torch.Tensor, target_embedding: torch.Tensor, detection: torch.Tensor,
                context: torch.Tensor, prev_action_probs: torch.Tensor, hidden: Hidden) -> StepOutput:
        """As ``TargetDrivenVN.forward`` plus detection [B, N] and the context matrices
        [B, N, 5] (``ObservationEncoder`` with the ``mean`` box rule, as MJOLNIR)."""
        return self.step_on(self.lstm_input, (frame_features, target_embedding, detection, context,
                                              prev_action_probs), hidden)

    def pattern_table(self) -> DetectionPartTable:
        """Evaluation's table of the GCN's detection part per detection pattern."""
        return DetectionPartTable(self.graph)

    def forward_from_table(self, frame_features: torch.Tensor, target_embedding: torch.Tensor,
                           detection_part: torch.Tensor, context: torch.Tensor,
                           prev_action_probs: torch.Tensor, hidden: Hidden) -> StepOutput:
        """``forward`` (no gradients) with the rows' GCN detection part [B, N] from
        ``pattern_table`` in place of their detection vectors."""
        def table_input(frame, target, part, context_rows, probs):
            return self.lstm_input(frame, target, None, context_rows, probs, detection_part=part)

        return self.step_on(table_input, (frame_features, target_embedding, detection_part, context,
                                          prev_action_probs), hidden)

    def forward_reference(self, frame_features: torch.Tensor, target_embedding: torch.Tensor,
                          detection: torch.Tensor, context: torch.Tensor, prev_action_probs: torch.Tensor,
                          hidden: Hidden) -> StepOutput:
        """The literal computation, one row at a time (same signature as ``forward``)."""
        def row_features(row: int) -> torch.Tensor:
            visual = self.reference_visual_stream(frame_features[row:row + 1], target_embedding[row:row + 1],
                                                  prev_action_probs[row:row + 1])
            return torch.cat([visual, self.graph.reference_gcn(detection[row], context[row])], dim=1)

        return self.reference_rows(frame_features.shape[0], row_features, hidden)
