"""DITA: the policy and a stop rule fused by paper eq. 2 (``control.py``).

``NetworkJudge`` is the trained judge as a stop rule (its P(stop) kept per scene);
``DitaAgent`` runs the policy (``mjolnir/agent.py``) and asks the stop rule only where the
target is detected. The judge may be swapped for another stop rule (``stop_rules.py``:
gate, box, oracle) and its decision taken by argmax (the judge ablation).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ditaeval.agents.base import (
    StepResult,
)
from ditaeval.agents.judge.control import DEFAULT_THRESHOLD, JUDGE_DRAWS, fused_control
from ditaeval.agents.judge.network import Judge
from ditaeval.agents.mjolnir.agent import PolicyAgent, one_thread
from ditaeval.agents.mjolnir.encoding import ObservationEncoder
from ditaeval.agents.mjolnir.networks import MjolnirO, weights_version
from ditaeval.errors import DitaevalError
from ditaeval.world.scene import DONE, Scene


class NetworkJudge:
    """The stop rule of DITA (``agents/judge/stop_rules.py``): the trained judge's P(stop).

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
    encoder: DITA) or any stop rule of ``agents/judge/stop_rules.py`` (gate, box, oracle), which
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


def as_judge(judge, policy_model: MjolnirO, box_rule: str | None):
    from ditaeval.agents.judge.checkpoint import JudgeCheckpoint, load_judge
    from ditaeval.agents.mjolnir.embeddings import embedding_hash

    if isinstance(judge, str | Path):
        judge = load_judge(judge, embedding_sha256=embedding_hash(policy_model.all_glove.cpu().numpy()))
    if isinstance(judge, JudgeCheckpoint):
        model, rule = judge.model, box_rule or judge.metadata["box_rule"]
    elif isinstance(judge, Judge):
        model, rule = judge, box_rule or "largest"
    else:
        raise DitaevalError("agent dita needs a judge checkpoint (--judge PATH)")
    return model, ObservationEncoder(policy_model.all_glove.cpu().numpy(), rule)
