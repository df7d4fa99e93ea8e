"""Observation encoding: what the networks see of a state, batched over B rows of one scene.

For a scene, states [B] (int state ids) and targets [B] (class indices):

- ``detection``: float32 [B, N], 1 where the class has a box in objects_bb;
- ``context``: float32 [B, N, 5], row c = [b, x_c / 300, y_c / 300, area / 300^2,
  cos(emb_c, emb_target)], b = class c detected. The box of a class with several
  instances is chosen by ``box_rule``:
  ``largest`` (DITA): the single instance with the largest box area (first on ties);
  ``mean`` (MJOLNIR-o): x_c, y_c = mean of the instances' box centres, area = area of the
  union box (max x2 - min x1) * (max y2 - min y1). Undetected rows are 0 but the cosine;
- ``judge_input``: float32 [B, 5 + E + F + 1] = [target row of the context matrix (the
  first row whose cosine to the target is >= 0.9, as the original picks it) | target
  embedding | frame feature | number of target instances detected / 10]; with
  ``box_geometry`` [B, 9 + E + F + 1]: 4 more columns after the row, the box's width /
  300, height / 300, bottom edge y_2 / 300 (the box of ``box_rule``: the largest
  instance's, or the union box for ``mean``) and the camera horizon / 30 degrees;
- ``target_detected``: bool [B].

Per-scene box arrays are computed once, vectorised over all boxes, and cached in
``scene._cache`` (compactly: only cells with a box hold values), so a step of a large
batch is a few fancy-indexing operations.
"""

from __future__ import annotations

import numpy as np

from ditaeval.errors import DitaevalError
from ditaeval.world.scene import FRAME_SIZE, Scene

BOX_RULES = ("largest", "mean")
TARGET_ROW_COSINE = 0.9  # the original's test for "this row is the target's"
COUNT_SCALE = 10.0
GEOMETRY_WIDTH = 4  # judge_input's geometry columns: box width, height, bottom edge, horizon
HORIZON_STEP = 30.0  # degrees: the camera's look-up / look-down step


def cosine_matrix(embeddings: np.ndarray) -> np.ndarray:
    """float32 [N, N]: cos(emb_i, emb_j) (rows of zero norm give 0)."""
    vectors = np.asarray(embeddings, dtype=np.float64)
    norms = np.linalg.norm(vectors, axis=1)
    unit = vectors / np.where(norms > 0, norms, 1.0)[:, None]
    return (unit @ unit.T).astype(np.float32)


class SceneBoxes:
    """Box features of one scene under one rule, stored compactly.

    Only (state, class) cells with a box hold values: ``cell`` int32 [S, N] is 0 for an
    empty cell, else 1 + the row in ``values`` float32 [K + 1, 4] = [b, x_c/300, y_c/300,
    area/300^2], ``shapes`` float32 [K + 1, 3] = [width/300, height/300, y_2/300] of the
    same box and ``counts`` int16 [K + 1] (boxes of the class in the state); row 0 is the
    empty cell (zeros).
    """

    def __init__(self, cell: np.ndarray, values: np.ndarray, shapes: np.ndarray, counts: np.ndarray):
        self.cell, self.values, self.shapes, self.counts = cell, values, shapes, counts
        for array in (cell, values, shapes, counts):
            array.setflags(write=False)

    def features(self, states: np.ndarray, classes: np.ndarray | None = None) -> np.ndarray:
        """float32 [B, N, 4] for all classes, or [B, 4] for one class per row."""
        cells = self.cell[states] if classes is None else self.cell[states, classes]
        return np.take(self.values, cells, axis=0)

    def box_shapes(self, states: np.ndarray, classes: np.ndarray) -> np.ndarray:
        """float32 [B, 3]: width, height, bottom edge (frame shares) of one class's box per row."""
        return np.take(self.shapes, self.cell[states, classes], axis=0)

    def instance_counts(self, states: np.ndarray, classes: np.ndarray) -> np.ndarray:
        return self.counts[self.cell[states, classes]]


def scene_box_features(scene: Scene, box_rule: str) -> SceneBoxes:
    """The scene's box features under ``box_rule``, computed over all boxes at once and
    cached in ``scene._cache``."""
    if box_rule not in BOX_RULES:
        raise DitaevalError(f"unknown box rule {box_rule!r}: use one of {', '.join(BOX_RULES)}")
    key = ("box_features", box_rule)
    if key in scene._cache:
        return scene._cache[key]
    num_classes = scene.detected.shape[1]
    group = scene.box_state.astype(np.int64) * num_classes + scene.box_class.astype(np.int64)
    cells, box_cell, counts = np.unique(group, return_inverse=True, return_counts=True)
    k = len(cells)
    x1, y1, x2, y2 = scene.box_xyxy.astype(np.float64).T
    values = np.zeros((k + 1, 4), dtype=np.float64)
    shapes = np.zeros((k + 1, 3), dtype=np.float64)
    values[1:, 0] = 1.0
    if box_rule == "largest":
        area = (x2 - x1) * (y2 - y1)
        order = np.lexsort((np.arange(len(group)), -area, box_cell))  # per cell: largest first
        first = order[np.r_[True, box_cell[order][1:] != box_cell[order][:-1]]] if k else order
        rows = box_cell[first] + 1
        values[rows, 1] = (x1[first] + x2[first]) / 2.0
        values[rows, 2] = (y1[first] + y2[first]) / 2.0
        values[rows, 3] = area[first]
        shapes[rows] = np.stack([x2[first] - x1[first], y2[first] - y1[first], y2[first]], axis=1)
    elif k:
        values[1:, 1] = np.bincount(box_cell, (x1 + x2) / 2.0, minlength=k) / counts
        values[1:, 2] = np.bincount(box_cell, (y1 + y2) / 2.0, minlength=k) / counts
        extremes = {}
        for name, data, reduce in (("low_x", x1, np.minimum), ("low_y", y1, np.minimum),
                                   ("high_x", x2, np.maximum), ("high_y", y2, np.maximum)):
            out = np.full(k, np.inf if reduce is np.minimum else -np.inf)
            reduce.at(out, box_cell, data)
            extremes[name] = out
        values[1:, 3] = ((extremes["high_x"] - extremes["low_x"])
                         * (extremes["high_y"] - extremes["low_y"]))
        shapes[1:] = np.stack([extremes["high_x"] - extremes["low_x"], extremes["high_y"] - extremes["low_y"],
                               extremes["high_y"]], axis=1)
    values[:, 1:3] /= FRAME_SIZE
    values[:, 3] /= FRAME_SIZE * FRAME_SIZE
    shapes /= FRAME_SIZE
    cell = np.zeros(scene.num_states * num_classes, dtype=np.int32)
    cell[cells] = np.arange(1, k + 1, dtype=np.int32)
    result = SceneBoxes(cell.reshape(scene.num_states, num_classes), values.astype(np.float32),
                        shapes.astype(np.float32), np.r_[0, counts].astype(np.int16))
    scene._cache[key] = result
    return result


class ObservationEncoder:
    """Encodes (scene, state, target) rows for the policy and the judge.

    embeddings: float32 [N, E] class vectors (row = class index); E is the model's
    embedding width. box_rule: ``largest`` (DITA) or ``mean`` (MJOLNIR-o).
    """

    def __init__(self, embeddings: np.ndarray, box_rule: str = "largest"):
        if box_rule not in BOX_RULES:
            raise DitaevalError(f"unknown box rule {box_rule!r}: use one of {', '.join(BOX_RULES)}")
        self.embeddings = np.ascontiguousarray(embeddings, dtype=np.float32)
        if self.embeddings.ndim != 2:
            raise DitaevalError(f"class embeddings must be [N, E], got shape {self.embeddings.shape}")
        self.box_rule = box_rule
        self.cosine = cosine_matrix(self.embeddings)  # [N targets, N classes]
        # The original's target row: the first class whose cosine to the target is >= 0.9.
        self.target_row = np.argmax(self.cosine >= TARGET_ROW_COSINE, axis=1).astype(np.int64)

    @property
    def num_classes(self) -> int:
        return self.embeddings.shape[0]

    @property
    def embed_dim(self) -> int:
        return self.embeddings.shape[1]

    def _check(self, scene: Scene) -> None:
        if scene.detected.shape[1] != self.num_classes:
            raise DitaevalError(f"{scene.name} has {scene.detected.shape[1]} classes, the encoder "
                                f"{self.num_classes}")

    def detection(self, scene: Scene, states) -> np.ndarray:
        """float32 [B, N]: 1 where the class is detected (objects_bb) in the state."""
        self._check(scene)
        key = "detection_f32"
        if key not in scene._cache:
            scene._cache[key] = scene.detected.astype(np.float32)
        return scene._cache[key][np.asarray(states, dtype=np.int64)]

    def context(self, scene: Scene, states, targets) -> np.ndarray:
        """float32 [B, N, 5]: the context matrix of each (state, target) row."""
        self._check(scene)
        boxes = scene_box_features(scene, self.box_rule)
        states = np.asarray(states, dtype=np.int64)
        out = np.empty((len(states), self.num_classes, 5), dtype=np.float32)
        out[:, :, :4] = boxes.features(states)
        out[:, :, 4] = self.cosine[np.asarray(targets, dtype=np.int64)]
        return out

    def target_detected(self, scene: Scene, states, targets) -> np.ndarray:
        """bool [B]: the target class has a box in the state."""
        return scene.detected[np.asarray(states, dtype=np.int64), np.asarray(targets, dtype=np.int64)]

    def frame_dim(self, scene: Scene) -> int:
        if scene.frame_features is None:
            raise DitaevalError(f"{scene.name} has no frame features (resnet18_featuremap.hdf5 or "
                                f"frame_features.hdf5): the judge needs them")
        return scene.frame_features.dim

    def judge_input(self, scene: Scene, states, targets, box_geometry: bool = False) -> np.ndarray:
        """float32 [B, C + E + F + 1]: the judge's view of each (state, target) row; C = 5, or
        9 with ``box_geometry`` (``JudgeConfig.box_geometry``: see the module docstring)."""
        self._check(scene)
        frame_dim = self.frame_dim(scene)
        states = np.asarray(states, dtype=np.int64)
        targets = np.asarray(targets, dtype=np.int64)
        boxes = scene_box_features(scene, self.box_rule)
        rows = self.target_row[targets]
        e = self.embed_dim
        c = 5 + (GEOMETRY_WIDTH if box_geometry else 0)
        out = np.empty((len(states), c + e + frame_dim + 1), dtype=np.float32)
        out[:, :4] = boxes.features(states, rows)
        out[:, 4] = self.cosine[targets, rows]
        if box_geometry:
            out[:, 5:8] = boxes.box_shapes(states, rows)
            out[:, 8] = scene.state_horizon[states] / HORIZON_STEP
        out[:, c:c + e] = self.embeddings[targets]
        out[:, c + e:c + e + frame_dim] = scene.frame_features.get(states)
        out[:, -1] = boxes.instance_counts(states, targets) / COUNT_SCALE
        return out
