"""Where DITA's p_d comes from: the stop rules that feed paper eq. 2 (``control.py``).

``DitaAgent`` asks its stop rule for p_d only at the rows where the target is detected;
eq. 2 itself never changes. A stop rule has a ``name``, ``check(scene)`` (refuse, at
reset, a scene it cannot read) and ``stop_probability(groups, count, p_con=None) -> float64
[count]``, where ``groups`` lists ``(scene, positions, states, targets)``: per scene among the
detected rows, their positions in the output, their state ids and target classes; ``p_con``
float64 [count, 6]: the policy's probabilities at those rows (``DitaAgent`` passes them; a
plug-in's rule reads them, ``stop_rule_plugins.py``).

- ``NetworkJudge`` (``agents.py``): the trained judge's P(stop) (DITA);
- ``GateRule``: p_d = 1, the judge taken away: eq. 2 keeps only "Done needs a detection"
  (P_con where detected, so also Done where p_lambda >= threshold - 1; P_sub elsewhere);
- ``OracleRule``: p_d = 1 iff the target is visible: the best any judge can do inside
  eq. 2 for this policy (it is still consulted only where the target is detected);
- ``BoxAreaRule``: p_d = 1 iff the target's box area reaches a threshold per (class,
  camera horizon), calibrated on training scenes (``calibrate_box_thresholds``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ditaeval.agents.mjolnir.encoding import scene_box_features
from ditaeval.errors import DitaevalError
from ditaeval.world.classes import CLASS_INDEX, CLASSES, NUM_CLASSES
from ditaeval.world.episodes import scene_targets
from ditaeval.world.scene import HORIZONS, Scene

FALSE_STOP_COST = 5  # the calibration maximises TP + TN - 5 FP
MIN_CELL_SAMPLES = 20  # fewer (state, target) pairs in a cell: fall back to a wider pool


def horizon_index(horizons: np.ndarray) -> np.ndarray:
    """int64 [B]: position of each camera horizon (degrees) in ``HORIZONS``."""
    horizons = np.asarray(horizons, dtype=np.int64)
    index = np.searchsorted(HORIZONS, horizons)
    known = (index < len(HORIZONS)) & (np.asarray(HORIZONS)[np.minimum(index, len(HORIZONS) - 1)]
                                       == horizons)
    if not known.all():
        raise DitaevalError(f"camera horizon {int(horizons[~known][0])} is not one of {HORIZONS}")
    return index.astype(np.int64)


def _per_scene(groups, count: int, rule) -> np.ndarray:
    """float64 [count]: ``rule(scene, states, targets)`` filled in at each group's positions."""
    out = np.zeros(count, dtype=np.float64)
    for scene, positions, states, targets in groups:
        out[positions] = rule(scene, np.asarray(states, dtype=np.int64),
                              np.asarray(targets, dtype=np.int64))
    return out


class GateRule:
    """p_d = 1 wherever the target is detected."""

    name = "gate"

    def check(self, scene: Scene) -> None:
        pass

    def stop_probability(self, groups, count: int, p_con: np.ndarray | None = None) -> np.ndarray:
        return np.ones(count, dtype=np.float64)


class OracleRule:
    """p_d = 1 iff the target is visible (the success condition), else 0."""

    name = "oracle-judge"

    def check(self, scene: Scene) -> None:
        pass

    def stop_probability(self, groups, count: int, p_con: np.ndarray | None = None) -> np.ndarray:
        return _per_scene(groups, count, lambda scene, states, targets:
                          scene.visible_class[states, targets].astype(np.float64))


# -- the box-area judge -----------------------------------------------------------------------
@dataclass(frozen=True)
class AreaPairs:
    """(state, target class) pairs where the target is detected, n of them.

    target: int64 [n] class index; horizon: int64 [n] degrees; area: float64 [n] the
    target's box area / 300^2 under the box rule (the encoder's value); visible: bool [n].
    """

    target: np.ndarray
    horizon: np.ndarray
    area: np.ndarray
    visible: np.ndarray


def detected_target_pairs(scenes: list[Scene], box_rule: str) -> AreaPairs:
    """Every state of every scene where one of the scene's targets (``scene_targets``) is
    detected, paired with that target; label: the target is visible there."""
    parts = {"target": [], "horizon": [], "area": [], "visible": []}
    for scene in scenes:
        boxes = scene_box_features(scene, box_rule)
        for name in scene_targets(scene):
            target = CLASS_INDEX[name]
            states = np.flatnonzero(scene.detected[:, target])
            parts["target"].append(np.full(len(states), target, dtype=np.int64))
            parts["horizon"].append(scene.state_horizon[states].astype(np.int64))
            parts["area"].append(boxes.features(states, parts["target"][-1])[:, 3].astype(np.float64))
            parts["visible"].append(scene.visible_class[states, target])
    empty = {"target": np.int64, "horizon": np.int64, "area": np.float64, "visible": bool}
    return AreaPairs(**{k: np.concatenate(v) if v else np.zeros(0, dtype=empty[k])
                        for k, v in parts.items()})


def best_area_threshold(area: np.ndarray, visible: np.ndarray,
                        false_stop_cost: float = FALSE_STOP_COST) -> float:
    """The threshold t of the rule "stop iff area >= t" that maximises
    TP + TN - cost * FP over the samples (positive = visible).

    Candidates: every sample's area and +inf (never stop). Ties: the highest threshold
    (the fewest stops). TP + TN - c FP = TP - (c + 1) FP + negatives, so only TP and FP
    of each candidate are counted.
    """
    area = np.asarray(area, dtype=np.float64)
    visible = np.asarray(visible, dtype=bool)
    order = np.argsort(-area, kind="stable")
    sorted_area, sorted_visible = area[order], visible[order]
    score = np.cumsum(sorted_visible) - (false_stop_cost + 1) * np.cumsum(~sorted_visible)
    last_of_value = np.r_[sorted_area[1:] != sorted_area[:-1], True] if len(area) else np.zeros(0, bool)
    thresholds = np.r_[np.inf, sorted_area[last_of_value]]  # decreasing
    scores = np.r_[0.0, score[last_of_value]]
    return float(thresholds[int(np.argmax(scores))])  # argmax: the first (highest) maximiser


@dataclass(frozen=True)
class BoxCalibration:
    """Area thresholds of the box judge: ``thresholds`` float64 [N classes, len(HORIZONS)]
    (+inf: never stop), where each came from (``sources``: cell / class / global) and how
    many pairs (``samples``) and visible ones (``positives``) its cell holds."""

    box_rule: str
    thresholds: np.ndarray
    sources: np.ndarray
    samples: np.ndarray
    positives: np.ndarray
    global_threshold: float
    min_samples: int = MIN_CELL_SAMPLES
    false_stop_cost: float = FALSE_STOP_COST

    def to_json(self) -> dict:
        """Per class with samples: per horizon its threshold (null = never stop) and source."""
        def number(value: float):
            return None if np.isinf(value) else float(value)

        classes = {}
        for c in np.flatnonzero(self.samples.sum(axis=1)):
            classes[CLASSES[c]] = {str(h): {"threshold": number(self.thresholds[c, k]),
                                            "source": str(self.sources[c, k]),
                                            "samples": int(self.samples[c, k]),
                                            "positives": int(self.positives[c, k])}
                                   for k, h in enumerate(HORIZONS)}
        return {"box_rule": self.box_rule, "rule": "stop iff target box area / 300^2 >= threshold",
                "objective": f"TP + TN - {self.false_stop_cost:g} FP", "min_samples": self.min_samples,
                "false_stop_cost": self.false_stop_cost, "samples": int(self.samples.sum()),
                "global_threshold": number(self.global_threshold), "classes": classes}

    @classmethod
    def from_json(cls, data: dict) -> BoxCalibration:
        def value(number) -> float:
            return np.inf if number is None else float(number)

        shape = (NUM_CLASSES, len(HORIZONS))
        thresholds = np.full(shape, value(data["global_threshold"]))
        sources = np.full(shape, "global", dtype=object)
        samples, positives = np.zeros(shape, np.int64), np.zeros(shape, np.int64)
        for name, cells in data["classes"].items():
            for k, h in enumerate(HORIZONS):
                cell = cells[str(h)]
                c = CLASS_INDEX[name]
                thresholds[c, k], sources[c, k] = value(cell["threshold"]), cell["source"]
                samples[c, k], positives[c, k] = cell["samples"], cell["positives"]
        return cls(data["box_rule"], thresholds, sources, samples, positives,
                   value(data["global_threshold"]), data["min_samples"], data["false_stop_cost"])


def calibrate_box_thresholds(pairs: AreaPairs, box_rule: str, min_samples: int = MIN_CELL_SAMPLES,
                             false_stop_cost: float = FALSE_STOP_COST) -> BoxCalibration:
    """Per (target class, horizon) the area threshold that maximises TP + TN - 5 FP.

    A cell with fewer than ``min_samples`` pairs takes its class's threshold (pooled over
    horizons); a class with fewer than ``min_samples`` pairs in all, and every class never
    seen, takes the global threshold (all pairs pooled). Deterministic: no draws.
    """
    if len(pairs.area) == 0:
        raise DitaevalError("no (state, target) pair with the target detected in the calibration "
                            "scenes: the box judge cannot be calibrated")
    def best(mask: np.ndarray) -> float:
        return best_area_threshold(pairs.area[mask], pairs.visible[mask], false_stop_cost)

    global_threshold = best(np.ones(len(pairs.area), dtype=bool))
    shape = (NUM_CLASSES, len(HORIZONS))
    thresholds = np.full(shape, global_threshold)
    sources = np.full(shape, "global", dtype=object)
    samples, positives = np.zeros(shape, np.int64), np.zeros(shape, np.int64)
    cell_of = horizon_index(pairs.horizon)
    for c in np.unique(pairs.target).tolist():
        in_class = pairs.target == c
        pooled = (best(in_class), "class") if in_class.sum() >= min_samples else (global_threshold,
                                                                                 "global")
        for k in range(len(HORIZONS)):
            cell = in_class & (cell_of == k)
            samples[c, k], positives[c, k] = int(cell.sum()), int(pairs.visible[cell].sum())
            thresholds[c, k], sources[c, k] = (best(cell), "cell") if cell.sum() >= min_samples else pooled
    return BoxCalibration(box_rule, thresholds, sources, samples, positives, global_threshold,
                          min_samples, false_stop_cost)


class BoxAreaRule:
    """p_d = 1 iff the target's box area >= the calibrated threshold of (target, horizon)."""

    name = "box-judge"

    def __init__(self, calibration: BoxCalibration):
        self.calibration = calibration

    def check(self, scene: Scene) -> None:
        horizon_index(np.unique(scene.state_horizon))

    def stop_probability(self, groups, count: int, p_con: np.ndarray | None = None) -> np.ndarray:
        def rule(scene, states, targets):
            area = scene_box_features(scene, self.calibration.box_rule).features(states, targets)[:, 3]
            limit = self.calibration.thresholds[targets, horizon_index(scene.state_horizon[states])]
            return (area >= limit).astype(np.float64)

        return _per_scene(groups, count, rule)
