"""Stop rules from outside ditaeval: ``ditaeval ablate judge --arm NAME=package.module:factory``.

A stop rule decides where DITA's p_d comes from (``stop_rules.py``); eq. 2 (``control.py``)
stays as written. A plug-in's factory is called with no arguments and returns a
``StopRule``: an object with a string ``name`` and ``p_stop(inputs: StopInputs) ->
np.ndarray``, asked at the rows of a step where the target is detected (eq. 2 reads p_d
only there, as for every other arm) and returning, per row, p_d: float [K] in [0, 1], or a
decision: bool [K] (True: stop, p_d = 1). The spec is found as an agent plug-in's
(``plugins.load_object``: ``module:factory``, or an entry point of ``ditaeval.stop_rules``).

``PluginStopRule`` adapts one to the stop-rule protocol ``DitaAgent`` calls
(``check(scene)``, ``stop_probability(groups, count, p_con)``) and checks every answer;
``load_stop_rule`` loads, checks and probes one before an ablation writes anything.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ditaeval.agents.mjolnir.encoding import scene_box_features
from ditaeval.agents.plugins import PluginError, kind_of, load_object, one_line, raised_where
from ditaeval.errors import DitaevalError
from ditaeval.world.scene import DONE, NUM_ACTIONS, Scene

STOP_RULE_GROUP = "ditaeval.stop_rules"


@dataclass(frozen=True)
class StopInputs:
    """What a stop rule sees at the K rows of one step where the target is detected.

    scenes:         tuple of K scene names
    states:         int64 [K] state ids (local to each row's scene)
    targets:        int64 [K] the target's class index (``world.classes.CLASSES``)
    horizon:        int64 [K] camera pitch in degrees (0 level, 30 looking down)
    box:            float32 [K, 4] the target's box as shares of the 300 x 300 frame:
                    x centre, y centre, width, height (several instances: the policy's box
                    rule, ``largest`` for DITA: the largest one)
    box_area:       float32 [K] the box's area / 300^2 (the policy's and the judge's input)
    instances:      int64 [K] boxes of the target class in the frame
    p_con:          float64 [K, 6] the policy's action probabilities (P_con; p_lambda =
                    ``p_con[:, DONE]``)
    frame_features: float32 [K, F] the frame features, or None where the scenes have none
    threshold:      eq. 2's fusion threshold (Done where p_d + p_lambda >= threshold)
    """

    scenes: tuple[str, ...]
    states: np.ndarray
    targets: np.ndarray
    horizon: np.ndarray
    box: np.ndarray
    box_area: np.ndarray
    instances: np.ndarray
    p_con: np.ndarray
    frame_features: np.ndarray | None
    threshold: float

    @property
    def p_lambda(self) -> np.ndarray:
        """float64 [K]: the policy's probability of Done."""
        return self.p_con[:, DONE]


class StopRule(Protocol):
    """A plug-in stop rule (module docstring)."""

    name: str

    def p_stop(self, inputs: StopInputs) -> np.ndarray:
        """p_d float [K] in [0, 1], or bool [K] (True: stop), for the K rows of ``inputs``."""


def stop_inputs(groups, count: int, p_con: np.ndarray, box_rule: str, threshold: float) -> StopInputs:
    """The ``StopInputs`` of ``DitaAgent``'s detected rows: ``groups`` of ``(scene, positions,
    states, targets)`` per scene (positions within the ``count`` rows), ``p_con`` [count, 6]."""
    scenes: list[str] = [""] * count
    states = np.zeros(count, dtype=np.int64)
    targets = np.zeros(count, dtype=np.int64)
    horizon = np.zeros(count, dtype=np.int64)
    box = np.zeros((count, 4), dtype=np.float32)
    area = np.zeros(count, dtype=np.float32)
    instances = np.zeros(count, dtype=np.int64)
    frames, features = [], True
    for scene, positions, rows_states, rows_targets in groups:
        rows_states = np.asarray(rows_states, dtype=np.int64)
        rows_targets = np.asarray(rows_targets, dtype=np.int64)
        boxes = scene_box_features(scene, box_rule)
        values, shapes = boxes.features(rows_states, rows_targets), boxes.box_shapes(rows_states, rows_targets)
        for position in np.asarray(positions).tolist():
            scenes[position] = scene.name
        states[positions], targets[positions] = rows_states, rows_targets
        horizon[positions] = scene.state_horizon[rows_states]
        box[positions] = np.stack([values[:, 1], values[:, 2], shapes[:, 0], shapes[:, 1]], axis=1)
        area[positions] = values[:, 3]
        instances[positions] = boxes.instance_counts(rows_states, rows_targets)
        features = features and scene.frame_features is not None
        frames.append((positions, scene, rows_states))
    frame_features = None
    if features and frames:
        width = frames[0][1].frame_features.dim
        frame_features = np.zeros((count, width), dtype=np.float32)
        for positions, scene, rows_states in frames:
            frame_features[positions] = scene.frame_features.get(rows_states)
    return StopInputs(tuple(scenes), states, targets, horizon, box, area, instances,
                      np.asarray(p_con, dtype=np.float64), frame_features, float(threshold))


def check_p_stop(values: object, count: int, where: str) -> np.ndarray:
    """float64 [count] p_d from a rule's answer (float in [0, 1] or bool), or one ``PluginError``."""
    if not isinstance(values, np.ndarray):
        raise PluginError(f"{where} returned {kind_of(values)}; it must be a numpy array of shape ({count},)")
    if values.shape != (count,):
        raise PluginError(f"{where} returned shape {values.shape} for {count} rows; it must be ({count},)")
    if values.dtype == bool:
        return values.astype(np.float64)
    if not np.issubdtype(values.dtype, np.floating):
        raise PluginError(f"{where} returned dtype {values.dtype}; give p_d as floats in [0, 1] or a "
                          f"decision as bools")
    bad = np.flatnonzero(~((values >= 0) & (values <= 1)))  # NaN fails both
    if len(bad):
        raise PluginError(f"{where} returned {float(values[bad[0]])} at row {int(bad[0])}; p_d is in [0, 1]")
    return values.astype(np.float64)


class PluginStopRule:
    """A ``StopRule`` behind ``DitaAgent``'s stop-rule protocol, its answers checked.

    box_rule: how ``StopInputs.box`` reads a class of several instances (the policy's);
    threshold: eq. 2's, handed on in ``StopInputs``."""

    def __init__(self, rule: StopRule, spec: str, box_rule: str, threshold: float):
        self.rule = rule
        self.spec = spec
        self.name = rule.name
        self.box_rule = box_rule
        self.threshold = float(threshold)

    def check(self, scene: Scene) -> None:
        pass

    def stop_probability(self, groups, count: int, p_con: np.ndarray | None = None) -> np.ndarray:
        if p_con is None:
            raise DitaevalError(f"stop rule {self.spec} reads the policy's probabilities: call it with p_con")
        inputs = stop_inputs(groups, count, p_con, self.box_rule, self.threshold)
        try:
            values = self.rule.p_stop(inputs)
        except DitaevalError as err:
            raise PluginError(f"stop rule {self.spec}: {err}") from None
        except Exception as err:
            raise PluginError(f"stop rule {self.spec}: p_stop raised {one_line(err)}{raised_where(err)}") from None
        return check_p_stop(values, count, f"stop rule {self.spec}: p_stop")


def load_stop_rule(spec: str, flag: str = "--arm") -> StopRule:
    """The stop rule ``spec`` names (``factory()``), checked to have ``name`` and ``p_stop``."""
    factory = load_object(spec, STOP_RULE_GROUP, flag)
    try:
        rule = factory()
    except DitaevalError as err:
        raise PluginError(f"{flag} {spec}: {err}") from None
    except Exception as err:
        raise PluginError(f"{flag} {spec}: the factory raised {one_line(err)}{raised_where(err)}") from None
    missing = [attribute for attribute in ("name", "p_stop") if not hasattr(rule, attribute)]
    if missing:
        raise PluginError(f"{flag} {spec}: the factory returned {kind_of(rule)} without {' and '.join(missing)}; "
                          f"a stop rule has a name and p_stop(inputs) -> p_d [K] (docs/PLUGINS.md)")
    if not isinstance(rule.name, str) or not rule.name:
        raise PluginError(f"{flag} {spec}: its name is {rule.name!r}, not a non-empty string")
    if not callable(rule.p_stop):
        raise PluginError(f"{flag} {spec}: its p_stop is {kind_of(rule.p_stop)}, not a method")
    return rule


def probe_stop_rule(rule: StopRule, spec: str, scene: Scene, target: int, box_rule: str, threshold: float) -> None:
    """Ask ``rule`` once, at up to two states of ``scene`` where ``target`` is detected (a
    uniform P_con), and check the answer: a broken rule fails before any cell runs."""
    states = np.flatnonzero(scene.detected[:, target])[:2]
    if not len(states):
        return
    groups = [(scene, np.arange(len(states)), states, np.full(len(states), target, dtype=np.int64))]
    p_con = np.full((len(states), NUM_ACTIONS), 1.0 / NUM_ACTIONS)
    PluginStopRule(rule, spec, box_rule, threshold).stop_probability(groups, len(states), p_con)
