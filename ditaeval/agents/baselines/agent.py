"""The frame-map baselines (Target-driven VN, Scene Prior, SAVN, MJOLNIR-r) as trained and
evaluated here: their sizes on a world, their inputs, and the batched evaluation ``Agent``.

Inputs of one step, per row (``BaselineInputs.rows``): the state's frame features
[C H W] (read as a ``FrameMapSpec`` map), the target class's embedding [E] (the
checkpoint's ``target_embeddings``), and for Scene Prior the detection vector [N], for
MJOLNIR-r the detection vector and the context matrices [N, 5] (``ObservationEncoder``,
``mean`` box rule by default, as MJOLNIR). The network's forward takes them in that order,
then the previous action distribution [6] and the LSTM memory (h, c).

Like MJOLNIR-o (``agents.PolicyAgent``) a baseline samples its action from its full
distribution, Done included: none of them has a judge.

SAVN adapts its weights during an episode (``agents/baselines/savn.py``): after every 6 steps, at
most 4 times, one SGD step on its learned loss over the last 6 steps' [h | softmax]
rows. ``SavnSlots`` keeps, per slot, the episode's adaptation (``savn.SavnEpisodes``) and
its steps since the last inner step, which it runs again with gradients (even under
``torch.no_grad``), so a slot's actions are the ones the episode would take alone;
``SavnState`` is the literal reference (``use_literal_networks``): full weight copies and
the graph of the steps themselves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ditaeval.agents.base import DECISION_INDEX, StepResult, sample_categorical
from ditaeval.agents.baselines.configs import MjolnirRConfig, ScenePriorConfig, TargetDrivenConfig, frame_map_spec
from ditaeval.agents.baselines.networks import MjolnirR, ScenePrior, TargetDrivenVN, reads_detection
from ditaeval.agents.baselines.savn import Savn, SavnConfig, SavnEpisodes, SavnRows
from ditaeval.agents.mjolnir.encoding import ObservationEncoder
from ditaeval.agents.mjolnir.networks import pad_rows
from ditaeval.errors import DitaevalError
from ditaeval.world.classes import CLASS_INDEX, NUM_CLASSES
from ditaeval.world.scene import DONE, Scene
from ditaeval.world.vector_env import group_rows

Hidden = tuple[torch.Tensor, torch.Tensor]
# Scene Prior's node features on the built-in world: the original's are 512 + 512 wide for a
# 2048-wide ResNet and 1000 ImageNet scores; ours read 101 detections, so 128 + 128 (the
# GCN's 1024 x 1024 layer would cost 16x more per state for inputs 10x narrower).
SCENE_PRIOR_NODE_WIDTH = 128


def training_network(name: str, scene: Scene, embeddings: np.ndarray, adjacency: np.ndarray) -> TargetDrivenVN:
    """A fresh ``name`` network for the world of ``scene`` (its frame map), the class
    embeddings [N, E] and the relation prior's adjacency [N, N]. Dropout is off: PPO's
    ratio compares the same network at collection and replay (the originals' A3C drew a
    fresh mask in one pass)."""
    visual = TargetDrivenConfig(frame=frame_map_spec(scene), embed_dim=embeddings.shape[1], dropout=0.0)
    if name == "tdvn":
        return TargetDrivenVN(visual)
    if name == "savn":
        return Savn(SavnConfig(visual=visual))
    if name == "scene-prior":
        config = ScenePriorConfig(visual=visual, num_nodes=NUM_CLASSES, node_embed_dim=embeddings.shape[1],
                                  score_dim=NUM_CLASSES, node_width=SCENE_PRIOR_NODE_WIDTH)
        return ScenePrior(config, embeddings, adjacency)
    if name == "mjolnir-r":
        return MjolnirR(MjolnirRConfig(visual=visual, num_classes=NUM_CLASSES), embeddings, adjacency)
    raise DitaevalError(f"unknown baseline {name!r}: use tdvn, scene-prior, savn or mjolnir-r")


@dataclass
class BaselineInputs:
    """How a baseline's row inputs are read from (scene, state, target)."""

    model: TargetDrivenVN
    embeddings: torch.Tensor  # float32 [N, E]: the target embedding of each class
    encoder: ObservationEncoder

    @classmethod
    def of(cls, model: TargetDrivenVN, embeddings: np.ndarray, box_rule: str | None = None) -> BaselineInputs:
        vectors = np.asarray(embeddings, dtype=np.float32)
        return cls(model, torch.from_numpy(vectors.copy()), ObservationEncoder(vectors, box_rule or "mean"))

    def check(self, scene: Scene) -> None:
        """Refuse a scene whose frame map is not the network's."""
        spec = frame_map_spec(scene)
        if spec != self.model.visual_config.frame:
            frame = self.model.visual_config.frame
            raise DitaevalError(f"{scene.name} has a {spec.channels} x {spec.height} x {spec.width} frame map, the "
                                f"network reads {frame.channels} x {frame.height} x {frame.width}; use a "
                                f"checkpoint trained on this data")

    def rows(self, groups: list[tuple[Scene, np.ndarray]], states: np.ndarray,
             targets: np.ndarray, detection_vectors: bool = True) -> tuple[torch.Tensor | None, ...]:
        """The forward's row inputs for R rows (``groups``: (scene, positions) covering them):
        frame [R, C H W], target embedding [R, E], then detection [R, N] (Scene Prior on
        detections, MJOLNIR-r; None without ``detection_vectors``: a caller with their
        table rows) and context [R, N, 5] (MJOLNIR-r)."""
        count = len(states)
        frame = np.empty((count, self.model.visual_config.frame.dim), dtype=np.float32)
        detection = np.empty((count, self.encoder.num_classes), dtype=np.float32)
        context = np.empty((count, self.encoder.num_classes, 5), dtype=np.float32)
        wants_detection = reads_detection(self.model) and detection_vectors
        wants_context = isinstance(self.model, MjolnirR)
        for scene, rows in groups:
            frame[rows] = scene.frame_features.get(states[rows])
            if wants_detection:
                detection[rows] = self.encoder.detection(scene, states[rows])
            if wants_context:
                context[rows] = self.encoder.context(scene, states[rows], targets[rows])
        out = [torch.from_numpy(frame), self.embeddings[torch.from_numpy(np.asarray(targets, dtype=np.int64))]]
        if isinstance(self.model, ScenePrior):
            out.append(torch.from_numpy(detection) if wants_detection else None)
        if wants_context:
            out += [torch.from_numpy(detection) if wants_detection else None, torch.from_numpy(context)]
        return tuple(out)


def network_step(model: TargetDrivenVN, inputs: tuple, prev_probs: torch.Tensor, hidden: Hidden,
                 literal: bool = False, weights: dict | None = None):
    """logits [R, 6], value [R, 1], (h, c) of one step (``forward``, or ``forward_reference``)."""
    forward = model.forward_reference if literal else model.forward
    if weights is not None:
        return forward(*inputs, prev_probs, hidden, weights)
    return forward(*inputs, prev_probs, hidden)


class SavnState:
    """SAVN's per-slot episode state of the literal reference: the slot's own full weight
    copy (None: the shared ones), its steps and adaptations, and its last steps' graph (weights used,
    interaction rows) since the last adaptation."""

    def __init__(self, model: Savn, num_slots: int):
        self.model = model
        self.weights: list[dict[str, torch.Tensor] | None] = [None] * num_slots
        self.steps = np.zeros(num_slots, dtype=np.int64)
        self.adaptations = np.zeros(num_slots, dtype=np.int64)
        # per slot: [(the stacked weights of a step, row there, interaction row with graph)]
        self.window: list[list[tuple[dict[str, torch.Tensor], int, torch.Tensor]]] = [[] for _ in range(num_slots)]
        zeros = model.initial_state(1)
        self.memory: list[Hidden] = [(zeros[0][0], zeros[1][0])] * num_slots  # (h, c) [H] with graph

    def reset(self, slots: np.ndarray) -> None:
        zeros = self.model.initial_state(1)
        for slot in slots.tolist():
            self.weights[slot] = None
            self.window[slot] = []
            self.memory[slot] = (zeros[0][0], zeros[1][0])
        self.steps[slots] = 0
        self.adaptations[slots] = 0

    def step_weights(self, slots: np.ndarray) -> dict[str, torch.Tensor]:
        """name -> [B, ...]: each slot's weights, stacked (a tensor of this step's graph)."""
        shared = dict(self.model.named_parameters())
        return {name: torch.stack([shared[name] if self.weights[slot] is None else self.weights[slot][name]
                                   for slot in slots.tolist()]) for name in self.model.adapted_names}

    def record(self, slots: np.ndarray, stacked: dict[str, torch.Tensor], h: torch.Tensor,
               logits: torch.Tensor) -> np.ndarray:
        """Add the step's interaction rows; returns the bool [B] mask of slots that adapt now."""
        interaction = self.model.interaction(h, logits)
        for row, slot in enumerate(slots.tolist()):
            self.window[slot].append((stacked, row, interaction[row]))
        self.steps[slots] += 1
        cfg = self.model.config
        return (self.steps[slots] % cfg.adapt_every == 0) & (self.adaptations[slots] < cfg.max_adaptations)

    def step(self, slots: np.ndarray, rows: tuple, prev_probs: torch.Tensor, hidden: Hidden):
        """logits [B, 6], (h, c) of one literal step of the slots on their own weights, then
        the inner step of those that reached it. ``hidden`` is the agent's detached copy of
        the memory; the step reads this state's own, whose graph reaches back to each slot's
        last inner step (what the next one differentiates); a slot that adapts now goes on
        from detached memory, as the original."""
        with torch.enable_grad():
            stacked = self.step_weights(slots)
            memory = tuple(torch.stack([self.memory[slot][part] for slot in slots.tolist()]) for part in (0, 1))
            logits, _, (h, c) = network_step(self.model, rows, prev_probs, memory, literal=True, weights=stacked)
            due = self.record(slots, stacked, h, logits)
            if due.any():
                self.adapt(slots[due])
            for row, slot in enumerate(slots.tolist()):
                self.memory[slot] = (h[row].detach(), c[row].detach()) if due[row] else (h[row], c[row])
        return logits.detach(), h.detach(), c.detach()

    def adapt(self, slots: np.ndarray) -> None:
        """One inner SGD step for each slot of ``slots`` on its window's learned loss."""
        windows = [self.window[slot][-self.model.config.adapt_every:] for slot in slots.tolist()]
        interactions = torch.stack([torch.stack([row for _, _, row in window]) for window in windows])
        loss = self.model.learned_loss(interactions).sum()
        sources = list({id(stacked): stacked for window in windows for stacked, _, _ in window}.values())
        names = self.model.adapted_names
        flat = [stacked[name] for stacked in sources for name in names]
        # retain_graph: other slots' windows share these steps' graph (freed with their last use)
        gradients = torch.autograd.grad(loss, flat, allow_unused=True, retain_graph=True)
        by_source = {id(stacked): dict(zip(names, gradients[i * len(names):(i + 1) * len(names)], strict=True))
                     for i, stacked in enumerate(sources)}
        shared = dict(self.model.named_parameters())
        lr = self.model.config.inner_lr
        for slot, window in zip(slots.tolist(), windows, strict=True):
            current = self.weights[slot] or shared
            adapted = {}
            for name in names:
                # The slot's weights were the same at every step of its window: the gradient
                # of its loss with respect to them is the sum over the steps' uses.
                total = sum((by_source[id(stacked)][name][row] for stacked, row, _ in window
                             if by_source[id(stacked)][name] is not None), torch.zeros_like(current[name]))
                adapted[name] = (current[name] - lr * total).detach().requires_grad_(True)
            self.weights[slot] = adapted
            self.window[slot] = []
        self.adaptations[slots] += 1


class SavnSlots:
    """SAVN's per-slot episode state for the batched agent (``savn.SavnRows``): every slot's
    adapted weights (small tensors plus low-rank LSTM updates), and its steps since its
    last inner step (row inputs, and the memory before them): the steps themselves run
    without gradients; an inner step runs its window again with them."""

    def __init__(self, model: Savn, num_slots: int):
        self.rows = SavnRows(model)
        self.episodes = self.rows.start(num_slots)
        self.window: list[list[tuple[torch.Tensor, ...]]] = [[] for _ in range(num_slots)]
        self.window_memory = model.initial_state(num_slots)  # (h, c) before each slot's window

    def reset(self, slots: np.ndarray) -> None:
        index = torch.from_numpy(slots)
        fresh = self.rows.start(len(slots))
        _assign(self.episodes, index, fresh)
        for slot in slots.tolist():
            self.window[slot] = []
        self.window_memory[0][index] = 0.0
        self.window_memory[1][index] = 0.0

    def step(self, slots: np.ndarray, rows: tuple, prev_probs: torch.Tensor, hidden: Hidden):
        """logits [B, 6], (h, c) of one step of the slots; then the inner step of the slots
        whose episode reached it. Rows are padded to ``MIN_INVARIANT_ROWS`` (a row's numbers
        do not depend on the batch)."""
        index = torch.from_numpy(slots)
        count = len(slots)
        episodes = self.episodes.rows(index).mapped(pad_rows)
        with torch.no_grad():
            frame, target = rows
            logits, _, (h, c) = self.rows.step(
                self.rows.weights(episodes), episodes.up, episodes.down, pad_rows(frame), pad_rows(target),
                pad_rows(prev_probs), tuple(pad_rows(x) for x in hidden))
        logits, h, c = logits[:count], h[:count], c[:count]
        for row, slot in enumerate(slots.tolist()):
            self.window[slot].append((rows[0][row], rows[1][row], prev_probs[row]))
        self.episodes.steps[index] += 1
        cfg = self.rows.model.config
        due = ((self.episodes.steps[index] % cfg.adapt_every == 0)
               & (self.episodes.adaptations[index] < cfg.max_adaptations)).numpy()
        if due.any():
            self._adapt(slots[due])
            due_index = torch.from_numpy(slots[due])
            self.window_memory[0][due_index] = h[torch.from_numpy(due)]
            self.window_memory[1][due_index] = c[torch.from_numpy(due)]
        return logits, h, c

    def _adapt(self, slots: np.ndarray) -> None:
        index = torch.from_numpy(slots)
        count = len(slots)
        window = [tuple(pad_rows(torch.stack(parts)) for parts in zip(*steps, strict=True))
                  for steps in zip(*[self.window[slot] for slot in slots.tolist()], strict=True)]
        memory = tuple(pad_rows(part[index]) for part in self.window_memory)
        adapted = self.rows.adapted(self.episodes.rows(index).mapped(pad_rows), window, memory, create_graph=False)
        _assign(self.episodes, index, adapted.rows(torch.arange(count)))
        for slot in slots.tolist():
            self.window[slot] = []


def _assign(episodes: SavnEpisodes, index: torch.Tensor, rows: SavnEpisodes) -> None:
    """Write ``rows`` (one per index) into ``episodes`` in place."""
    for full, part in zip(episodes.tensors(), rows.tensors(), strict=True):
        full[index] = part


class BaselineAgent:
    """A frame-map baseline over ``num_slots`` slots: per slot the LSTM memory (h, c) and
    the previous action distribution (zeros at episode start), one batched forward per
    ``act`` (``torch.no_grad`` except SAVN's graph, eval mode)."""

    def __init__(self, num_slots: int, model: TargetDrivenVN, embeddings: np.ndarray, name: str,
                 box_rule: str | None = None):
        if np.shape(embeddings)[0] != NUM_CLASSES:
            raise DitaevalError(f"the {name} checkpoint has {np.shape(embeddings)[0]} target embeddings, the "
                                f"world {NUM_CLASSES} classes")
        self.name = name
        self.num_slots = num_slots
        self.model = model.eval()
        self.inputs = BaselineInputs.of(model, embeddings, box_rule)
        self.h, self.c = model.initial_state(num_slots)
        self.prev_probs = torch.zeros(num_slots, model.visual_config.num_actions)
        self.scenes: list[Scene | None] = [None] * num_slots
        self.targets = np.full(num_slots, -1, dtype=np.int64)
        self.savn: SavnSlots | SavnState | None = SavnSlots(model, num_slots) if isinstance(model, Savn) else None
        # Scene Prior on detections, MJOLNIR-r: what their GCN takes from a detection pattern
        # computed once per pattern (as the MJOLNIR-o agent).
        self.detection_parts = model.pattern_table() if reads_detection(model) else None
        self.scene_key = np.full(num_slots, -1, dtype=np.int64)  # the table's key of the slot's scene
        self.literal = False
        self._checked: set[str] = set()

    def use_literal_networks(self) -> None:
        """Run the network as written (``forward_reference``, one row at a time; SAVN on
        full per-slot weight copies and ``Savn.adapt``)."""
        self.literal = True
        if self.savn is not None:
            self.savn = SavnState(self.model, self.num_slots)

    def reset(self, slots, episodes, scenes) -> None:
        slots = np.asarray(slots, dtype=np.int64)
        for slot, spec, scene in zip(slots.tolist(), episodes, scenes, strict=True):
            if scene.name not in self._checked:
                self.inputs.check(scene)
                self._checked.add(scene.name)
            self.scenes[slot] = scene
            if self.detection_parts is not None:
                self.scene_key[slot] = self.detection_parts.add_scene(scene)
            self.targets[slot] = CLASS_INDEX[spec.target]
        index = torch.from_numpy(slots)
        self.h[index] = 0.0
        self.c[index] = 0.0
        self.prev_probs[index] = 0.0
        if self.savn is not None:
            self.savn.reset(slots)

    def _groups(self, slots: np.ndarray) -> list[tuple[Scene, np.ndarray]]:
        keys = np.array([id(self.scenes[slot]) for slot in slots.tolist()], dtype=np.int64)
        return [(self.scenes[slots[rows[0]]], rows) for _, rows in group_rows(keys)]

    def act(self, slots, states, uniforms) -> StepResult:
        slots = np.asarray(slots, dtype=np.int64)
        states = np.asarray(states, dtype=np.int64)
        from_table = self.detection_parts is not None and not self.literal
        rows = self.inputs.rows(self._groups(slots), states, self.targets[slots], detection_vectors=not from_table)
        index = torch.from_numpy(slots)
        memory = (self.prev_probs[index], (self.h[index], self.c[index]))
        if self.savn is not None:
            logits, h, c = self.savn.step(slots, rows, *memory)
        elif from_table:
            frame, target, _, *context = rows  # the detection vectors' place: their table rows
            table_rows = self.detection_parts.scene_parts(self.scene_key[slots], states)
            with torch.no_grad():
                logits, _, (h, c) = self.model.forward_from_table(frame, target, table_rows, *context, *memory)
        else:
            with torch.no_grad():
                logits, _, (h, c) = network_step(self.model, rows, *memory, literal=self.literal)
        with torch.no_grad():
            probs = torch.softmax(logits.detach(), dim=1)
        self.h[index] = h
        self.c[index] = c
        self.prev_probs[index] = probs
        probs = probs.double().numpy()
        action = sample_categorical(probs, uniforms[:, 1])
        return StepResult(action=action, p_lambda=probs[:, DONE].copy(), p_d=np.full(len(slots), np.nan),
                          decision=np.full(len(slots), DECISION_INDEX["policy"], dtype=np.int8),
                          policy_action=action.copy())


def baseline_agent(name: str, num_slots: int, checkpoint, box_rule: str | None = None) -> BaselineAgent:
    """The agent of a ``BaselineCheckpoint`` (or its path)."""
    from ditaeval.agents.baselines.checkpoint import BaselineCheckpoint, load_baseline

    if not isinstance(checkpoint, BaselineCheckpoint):
        if checkpoint is None:
            raise DitaevalError(f"agent {name} needs its checkpoint (--policy PATH)")
        checkpoint = load_baseline(checkpoint)
    if checkpoint.network != name:
        raise DitaevalError(f"the checkpoint holds a {checkpoint.network} network, not {name}")
    rule = box_rule or checkpoint.box_rule
    return BaselineAgent(num_slots, checkpoint.model, checkpoint.embeddings, name, rule)
