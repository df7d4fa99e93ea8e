"""The evaluated agents behind the batched ``Agent`` protocol (``agents/base.py``).

- ``random``: uniform over the six actions (base.py);
- ``oracle``: shortest path, then Done (base.py);
- ``mjolnir-o``: the policy alone, sampling P_con (decision ``policy``);
- ``dita``: policy + judge + action control (paper eq. 2, ``control.py``); the judge may
  be swapped for another stop rule (``stop_rules.py``: gate, box, oracle) and its
  decision taken by argmax (the judge ablation);
- ``mjolnir-o+oracle-stop``: the policy's moves sampled from P_sub, and Done exactly when
  the target is visible (decision ``oracle`` on that Done): the upper bound of any judge.

Policy agents keep, per slot, the LSTM state (h, c) and the previous action
distribution (zeros at episode start, as the original); a policy trained with
``action_feedback`` also reads whether its last action failed, which the agent sees as
the slot's state unchanged since its last step (``previous_action_input``). Each ``act`` runs ONE
batched step (``torch.no_grad``, eval mode): the GCN's detection parts gathered from a
``DetectionPartTable`` (each detection pattern computed once), then ``eval_head``.
Rows are grouped by scene for the encoder. ``use_literal_networks`` switches an agent to
the networks as written (``MjolnirO.forward_reference`` row by row, the judge on every
detected row, nothing kept between steps): the benchmark's batch-1 baseline.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from ditaeval.agents.base import (
    DECISION_INDEX,
    OracleAgent,
    RandomAgent,
    StepResult,
    sample_categorical,
    without_done,
)
from ditaeval.agents.control import DEFAULT_THRESHOLD, JUDGE_DRAWS, fused_control
from ditaeval.agents.detection_table import DetectionPartTable
from ditaeval.agents.encoding import ObservationEncoder
from ditaeval.agents.networks import Judge, MjolnirO, previous_action_input, weights_version
from ditaeval.agents.shipped import AGENT_NAMES, BASELINE_AGENTS
from ditaeval.errors import DitaevalError
from ditaeval.world.classes import CLASS_INDEX
from ditaeval.world.scene import DONE, Scene
from ditaeval.world.vector_env import group_rows


@contextmanager
def one_thread():
    """Run torch on one thread for the block, then restore the caller's setting.

    With several threads the CPU GEMMs split their work by matrix shape, so a row's
    numbers would depend on the batch it ran in (and a resumed run would log other
    digits than an uninterrupted one). One thread and rows padded to
    ``MIN_INVARIANT_ROWS`` (networks.py) make every episode's log independent of the batch.
    """
    threads = torch.get_num_threads()
    if threads != 1:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if threads != 1:
            torch.set_num_threads(threads)


class PolicyAgent:
    """Shared machinery of the agents driven by MJOLNIR-o; subclasses decide the action."""

    name = "mjolnir-o"

    def __init__(self, num_slots: int, policy: MjolnirO, encoder: ObservationEncoder):
        if encoder.num_classes != policy.config.num_classes:
            raise DitaevalError(f"encoder has {encoder.num_classes} classes, the policy "
                                f"{policy.config.num_classes}")
        self.num_slots = num_slots
        self.policy = policy.eval()
        self.encoder = encoder
        self.device = policy.A.device  # the memory lives where the network does
        self.h, self.c = policy.initial_state(num_slots)
        self.prev_probs = torch.zeros(num_slots, policy.config.num_actions, device=self.device)
        # The state each slot last acted in (-1: none yet this episode), for action_feedback.
        self.last_state = np.full(num_slots, -1, dtype=np.int64)
        self.scenes: list[Scene | None] = [None] * num_slots
        self.detection_parts = DetectionPartTable(policy)
        self.scene_key = np.full(num_slots, -1, dtype=np.int64)  # the table's key of the slot's scene
        self.targets = np.full(num_slots, -1, dtype=np.int64)
        self.literal = False

    def reset(self, slots, episodes, scenes) -> None:
        slots = np.asarray(slots, dtype=np.int64)
        for slot, spec, scene in zip(slots.tolist(), episodes, scenes, strict=True):
            self.scenes[slot] = scene
            self.scene_key[slot] = self.detection_parts.add_scene(scene)
            self.targets[slot] = CLASS_INDEX[spec.target]
        index = torch.from_numpy(slots).to(self.device)
        self.h[index] = 0.0
        self.c[index] = 0.0
        self.prev_probs[index] = 0.0
        self.last_state[slots] = -1

    def use_literal_networks(self) -> None:
        """Run the policy as written (``forward_reference``, one row at a time)."""
        self.literal = True

    def _groups(self, slots: np.ndarray) -> list[tuple[Scene, np.ndarray]]:
        """(scene, positions within ``slots``) for each scene among the slots."""
        return [(self.scenes[slots[rows[0]]], rows) for _, rows in group_rows(self.scene_key[slots])]

    def _policy_step(self, slots: np.ndarray, states: np.ndarray) -> np.ndarray:
        """One batched forward for the rows; updates the slots' memory; P_con float64 [B, 6]."""
        n = self.encoder.num_classes
        context = np.empty((len(slots), n, 5), dtype=np.float32)
        detection = np.empty((len(slots), n), dtype=np.float32) if self.literal else None
        for scene, rows in self._groups(slots):
            context[rows] = self.encoder.context(scene, states[rows], self.targets[slots[rows]])
            if self.literal:
                detection[rows] = self.encoder.detection(scene, states[rows])
        index = torch.from_numpy(slots).to(self.device)
        context_tensor = torch.from_numpy(context).to(self.device)
        memory = (self._previous_input(slots, states, index), (self.h[index], self.c[index]))
        with torch.no_grad(), one_thread():
            if self.literal:
                logits, _, (h, c) = self.policy.forward_reference(
                    torch.from_numpy(detection).to(self.device), context_tensor, *memory)
            else:
                gcn_part = self.detection_parts.scene_parts(self.scene_key[slots], states)
                logits, _, (h, c) = self.policy.eval_head(gcn_part, context_tensor, *memory)
            probs = torch.softmax(logits, dim=1)
        self.h[index] = h
        self.c[index] = c
        self.prev_probs[index] = probs
        return probs.double().cpu().numpy()

    def _previous_input(self, slots: np.ndarray, states: np.ndarray, index: torch.Tensor) -> torch.Tensor:
        """The rows' previous-action input: the last distribution, and with ``action_feedback``
        whether the last action failed (the state is the one the slot last acted in: a
        blocked move or a look past its limit; Done ends the episode). Remembers ``states``."""
        failed = None
        if self.policy.config.action_feedback:
            failed = self.last_state[slots] == states
            self.last_state[slots] = states
        return previous_action_input(self.prev_probs[index], failed)

    def _detected(self, slots: np.ndarray, states: np.ndarray) -> np.ndarray:
        detected = np.empty(len(slots), dtype=bool)
        for scene, rows in self._groups(slots):
            detected[rows] = self.encoder.target_detected(scene, states[rows], self.targets[slots[rows]])
        return detected

    def act(self, slots, states, uniforms) -> StepResult:
        slots = np.asarray(slots, dtype=np.int64)
        states = np.asarray(states, dtype=np.int64)
        probs = self._policy_step(slots, states)
        action = sample_categorical(probs, uniforms[:, 1])
        return StepResult(action=action, p_lambda=probs[:, DONE].copy(), p_d=np.full(len(slots), np.nan),
                          decision=np.full(len(slots), DECISION_INDEX["policy"], dtype=np.int8),
                          policy_action=action.copy())


class OracleStopAgent(PolicyAgent):
    """The policy moves (P_sub, draw u2); Done exactly when the target is visible."""

    name = "mjolnir-o+oracle-stop"

    def act(self, slots, states, uniforms) -> StepResult:
        slots = np.asarray(slots, dtype=np.int64)
        states = np.asarray(states, dtype=np.int64)
        probs = self._policy_step(slots, states)
        visible = np.empty(len(slots), dtype=bool)
        for scene, rows in self._groups(slots):
            visible[rows] = scene.visible_class[states[rows], self.targets[slots[rows]]]
        moves = sample_categorical(without_done(probs), uniforms[:, 2])
        action = np.where(visible, DONE, moves).astype(np.int64)
        decision = np.where(visible, DECISION_INDEX["oracle"], DECISION_INDEX["policy"]).astype(np.int8)
        return StepResult(action=action, p_lambda=probs[:, DONE].copy(), p_d=np.full(len(slots), np.nan),
                          decision=decision, policy_action=sample_categorical(probs, uniforms[:, 1]))


class NetworkJudge:
    """The stop rule of DITA (``agents/stop_rules.py``): the trained judge's P(stop).

    The judge's input depends on (scene, state, target) only, so its P(stop) is kept in a
    table per scene (float32 [S, N], NaN until computed; dropped when the weights change)
    and each step runs one forward pass over the distinct detected cells not computed yet
    (rows padded as ``Judge.forward`` does, so a row's value does not depend on the batch).

    ``encoder`` may use another box rule than the policy's (each network sees its inputs
    the way it was trained).
    """

    name = "judge"

    def __init__(self, judge: Judge, encoder: ObservationEncoder):
        if encoder.embed_dim != judge.config.embed_dim:
            raise DitaevalError(f"the judge expects {judge.config.embed_dim}-wide class embeddings, "
                                f"the encoder gives {encoder.embed_dim}")
        self.judge = judge.eval()
        self.encoder = encoder
        self._stop: dict[str, np.ndarray] = {}  # scene name -> P(stop) float32 [S, N]
        self._version: tuple | None = None
        self.literal = False  # every row through the judge, nothing kept (the baseline)

    def check(self, scene: Scene) -> None:
        width = self.encoder.frame_dim(scene)
        if width != self.judge.config.frame_dim:
            raise DitaevalError(f"{scene.name} has {width}-wide frame features, the judge was "
                                f"trained on {self.judge.config.frame_dim}; use a matching judge")

    def stop_probability(self, groups, count: int, p_con: np.ndarray | None = None) -> np.ndarray:
        if self.literal:
            inputs = np.empty((count, self.judge.config.input_dim), dtype=np.float32)
            for scene, positions, states, targets in groups:
                inputs[positions] = self.encoder.judge_input(scene, states, targets, self.judge.config.box_geometry)
            return self._judge(inputs).astype(np.float64)
        version = weights_version(self.judge)
        if version != self._version:
            self._stop = {}
            self._version = version
        tables = [self._stop_table(scene) for scene, *_ in groups]
        new_cells = []  # per group: the distinct (state, target) cells not computed yet
        for table, (_, _, states, targets) in zip(tables, groups, strict=True):
            unknown = np.isnan(table[states, targets])
            cells = np.unique(np.stack([states[unknown], targets[unknown]], axis=1), axis=0)
            new_cells.append((cells[:, 0], cells[:, 1]))
        if sum(len(states) for states, _ in new_cells):
            stop = self._judge(np.concatenate([
                self.encoder.judge_input(scene, states, targets, self.judge.config.box_geometry)
                for (scene, *_), (states, targets) in zip(groups, new_cells, strict=True)]))
            low = 0
            for table, (states, targets) in zip(tables, new_cells, strict=True):
                table[states, targets] = stop[low:low + len(states)]
                low += len(states)
        out = np.empty(count)
        for table, (_, positions, states, targets) in zip(tables, groups, strict=True):
            out[positions] = table[states, targets]
        return out

    def _judge(self, inputs: np.ndarray) -> np.ndarray:
        """The judge's P(stop) float32 [R] for judge inputs [R, D]."""
        device = next(self.judge.parameters()).device
        with torch.no_grad(), one_thread():
            return self.judge(torch.from_numpy(inputs).to(device))[:, 0].cpu().numpy()

    def _stop_table(self, scene: Scene) -> np.ndarray:
        if scene.name not in self._stop:
            self._stop[scene.name] = np.full((scene.num_states, self.encoder.num_classes), np.nan,
                                             dtype=np.float32)
        return self._stop[scene.name]


class DitaAgent(PolicyAgent):
    """Policy + a stop rule fused by paper eq. 2; the rule runs only where the target is detected.

    judge: a ``Judge`` network (read through ``judge_encoder``, default the policy's
    encoder: DITA) or any stop rule of ``agents/stop_rules.py`` (gate, box, oracle), which
    changes only p_d. judge_draw: how eq. 2 reads the judge's stop / go-on decision
    (``sample``, the paper; ``argmax``, the original code). name: the records' agent name.
    """

    name = "dita"

    def __init__(self, num_slots: int, policy: MjolnirO, encoder: ObservationEncoder, judge,
                 judge_encoder: ObservationEncoder | None = None, threshold: float = DEFAULT_THRESHOLD,
                 judge_draw: str = "sample", name: str | None = None):
        super().__init__(num_slots, policy, encoder)
        if isinstance(judge, Judge):
            self.stop_rule = NetworkJudge(judge, judge_encoder or encoder)
            self.judge, self.judge_encoder = self.stop_rule.judge, self.stop_rule.encoder
        else:
            self.stop_rule, self.judge, self.judge_encoder = judge, None, None
        if judge_draw not in JUDGE_DRAWS:
            raise DitaevalError(f"judge draw must be one of {', '.join(JUDGE_DRAWS)} (got {judge_draw!r})")
        self.threshold = float(threshold)
        self.judge_draw = judge_draw
        if name is not None:
            self.name = name

    def use_literal_networks(self) -> None:
        """The policy and the trained judge as written (see ``PolicyAgent``)."""
        super().use_literal_networks()
        if isinstance(self.stop_rule, NetworkJudge):
            self.stop_rule.literal = True

    def reset(self, slots, episodes, scenes) -> None:
        for scene in {id(s): s for s in scenes}.values():
            self.stop_rule.check(scene)
        super().reset(slots, episodes, scenes)

    def act(self, slots, states, uniforms) -> StepResult:
        slots = np.asarray(slots, dtype=np.int64)
        states = np.asarray(states, dtype=np.int64)
        probs = self._policy_step(slots, states)
        detected = self._detected(slots, states)
        p_d = np.full(len(slots), np.nan)
        rows_detected = np.flatnonzero(detected)
        if len(rows_detected):
            groups = [(scene, rows, states[rows_detected[rows]], self.targets[slots[rows_detected[rows]]])
                      for scene, rows in self._groups(slots[rows_detected])]
            p_d[rows_detected] = self.stop_rule.stop_probability(groups, len(rows_detected),
                                                                 probs[rows_detected])
        control = fused_control(probs, p_d, detected, uniforms, self.threshold, self.judge_draw)
        return StepResult(action=control.action, p_lambda=probs[:, DONE].copy(), p_d=p_d,
                          decision=control.decision, policy_action=control.policy_action)


def _as_policy(policy, box_rule: str | None):
    """(model, encoder) from a loaded network, a PolicyCheckpoint or a checkpoint path."""
    from ditaeval.agents.checkpoints import PolicyCheckpoint, load_policy

    if isinstance(policy, str | Path):
        policy = load_policy(policy)
    if isinstance(policy, PolicyCheckpoint):
        model, rule = policy.model, box_rule or policy.box_rule
    elif isinstance(policy, MjolnirO):
        model, rule = policy, box_rule or "largest"
    else:
        raise DitaevalError("this agent needs a policy checkpoint (--policy PATH)")
    return model, ObservationEncoder(model.all_glove.cpu().numpy(), rule)


def _as_judge(judge, policy_model: MjolnirO, box_rule: str | None):
    from ditaeval.agents.checkpoints import JudgeCheckpoint, load_judge
    from ditaeval.agents.embeddings import embedding_hash

    if isinstance(judge, str | Path):
        judge = load_judge(judge, embedding_sha256=embedding_hash(policy_model.all_glove.cpu().numpy()))
    if isinstance(judge, JudgeCheckpoint):
        model, rule = judge.model, box_rule or judge.metadata["box_rule"]
    elif isinstance(judge, Judge):
        model, rule = judge, box_rule or "largest"
    else:
        raise DitaevalError("agent dita needs a judge checkpoint (--judge PATH)")
    return model, ObservationEncoder(policy_model.all_glove.cpu().numpy(), rule)


def build_agent(name: str, num_slots: int, policy=None, judge=None,
                threshold: float = DEFAULT_THRESHOLD, box_rule: str | None = None):
    """An ``Agent`` for ``num_slots`` slots.

    policy / judge: a checkpoint path, a loaded ``PolicyCheckpoint`` / ``JudgeCheckpoint``,
    or a network (``MjolnirO`` / ``Judge``; box rule then defaults to ``largest``).
    box_rule: overrides the checkpoints' box rule (ablation). threshold: eq. 2's.
    """
    if name == "random":
        return RandomAgent(num_slots)
    if name == "oracle":
        return OracleAgent(num_slots)
    if name == "servo":  # judge: the servo's stop-threshold file (its stop rule)
        from ditaeval.agents.servo import servo_agent

        return servo_agent(num_slots, judge)
    if name not in AGENT_NAMES:
        raise DitaevalError(f"unknown agent {name!r}: use one of {', '.join(AGENT_NAMES)}")
    if name in BASELINE_AGENTS:  # policy: a baseline checkpoint (or its path)
        from ditaeval.agents.baseline_agent import baseline_agent

        return baseline_agent(name, num_slots, policy, box_rule)
    model, encoder = _as_policy(policy, box_rule)
    if name == "mjolnir-o":
        return PolicyAgent(num_slots, model, encoder)
    if name == "mjolnir-o+oracle-stop":
        return OracleStopAgent(num_slots, model, encoder)
    judge_model, judge_encoder = _as_judge(judge, model, box_rule)
    return DitaAgent(num_slots, model, encoder, judge_model, judge_encoder, threshold)
