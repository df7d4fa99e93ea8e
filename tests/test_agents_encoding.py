"""Observation encoding on the real FloorPlan227 scene: box rules, batch == single rows."""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest

from ditaeval.agents.mjolnir.embeddings import builtin_embeddings, class_list_hash, embedding_hash
from ditaeval.agents.mjolnir.encoding import ObservationEncoder
from ditaeval.errors import DitaevalError
from ditaeval.world.cache import load_scene
from ditaeval.world.classes import CLASS_INDEX, CLASSES
from ditaeval.world.scene import FrameFeatures


@pytest.fixture(scope="module")
def scene(reference_data, cache_dir):
    return load_scene(reference_data / "FloorPlan227", cache_dir)


@pytest.fixture(scope="module")
def scene_with_frames(scene, tmp_path_factory):
    """The real scene plus small synthetic frame features (the sample has none)."""
    path = tmp_path_factory.mktemp("frames") / "frame_features.hdf5"
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as handle:
        for key in scene.state_keys:
            handle[key] = rng.standard_normal(12).astype(np.float32)
    copy = dataclasses.replace(scene, _cache={})
    copy.frame_features = FrameFeatures(path, scene.state_keys, 12)
    return copy


def test_builtin_embeddings_asset():
    vectors = builtin_embeddings()
    assert vectors.shape == (len(CLASSES), 384) and vectors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-5)
    assert len(embedding_hash(vectors)) == 64 and len(class_list_hash()) == 64
    # Every class is its own first row with cosine >= 0.9 (the judge's target row).
    assert np.array_equal(ObservationEncoder(vectors).target_row, np.arange(len(CLASSES)))


def hand_context_row(scene, state, cls, rule):
    boxes = scene.boxes_of(state).get(cls)
    if boxes is None:
        return np.zeros(4)
    boxes = boxes.astype(np.float64)
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    if rule == "largest":
        x1, y1, x2, y2 = boxes[int(np.argmax(areas))]
        return np.array([1, (x1 + x2) / 600, (y1 + y2) / 600, (x2 - x1) * (y2 - y1) / 90000])
    centres_x = (boxes[:, 0] + boxes[:, 2]) / 2
    centres_y = (boxes[:, 1] + boxes[:, 3]) / 2
    union = (boxes[:, 2].max() - boxes[:, 0].min()) * (boxes[:, 3].max() - boxes[:, 1].min())
    return np.array([1, centres_x.mean() / 300, centres_y.mean() / 300, union / 90000])


@pytest.mark.parametrize("rule", ["largest", "mean"])
def test_context_matches_hand_computation(scene, rule):
    encoder = ObservationEncoder(builtin_embeddings(), rule)
    counts = np.diff(scene.box_offsets)
    # states whose boxes include a class with several instances, so the rules differ
    multi = [s for s in np.flatnonzero(counts > 3)[:400].tolist()
             if any(len(b) > 1 for b in scene.boxes_of(s).values())][:20]
    assert multi
    target = CLASS_INDEX["Television"]
    context = encoder.context(scene, multi, np.full(len(multi), target))
    for row, state in enumerate(multi):
        for cls in range(len(CLASSES)):
            np.testing.assert_allclose(context[row, cls, :4], hand_context_row(scene, state, cls, rule),
                                       atol=1e-6)
        np.testing.assert_allclose(context[row, :, 4], encoder.cosine[target], atol=0)
    assert context[0, target, 4] == pytest.approx(1.0, abs=1e-6)


def test_box_rules_differ_on_multi_instance_classes(scene):
    largest = ObservationEncoder(builtin_embeddings(), "largest")
    mean = ObservationEncoder(builtin_embeddings(), "mean")
    states = np.arange(scene.num_states)
    targets = np.zeros(scene.num_states, dtype=np.int64)
    a, b = largest.context(scene, states, targets), mean.context(scene, states, targets)
    np.testing.assert_array_equal(a[..., 0], b[..., 0])
    assert np.abs(a[..., 3] - b[..., 3]).max() > 0


@pytest.mark.slow
def test_batched_equals_single_rows(scene_with_frames):
    scene = scene_with_frames
    encoder = ObservationEncoder(builtin_embeddings(), "largest")
    rng = np.random.default_rng(3)
    states = rng.integers(0, scene.num_states, 64)
    targets = rng.choice([CLASS_INDEX[t] for t in ("Television", "Laptop", "Vase", "ArmChair")], 64)
    batched = (encoder.detection(scene, states), encoder.context(scene, states, targets),
               encoder.judge_input(scene, states, targets),
               encoder.target_detected(scene, states, targets))
    for row in range(64):
        single = (encoder.detection(scene, states[row:row + 1]),
                  encoder.context(scene, states[row:row + 1], targets[row:row + 1]),
                  encoder.judge_input(scene, states[row:row + 1], targets[row:row + 1]),
                  encoder.target_detected(scene, states[row:row + 1], targets[row:row + 1]))
        for whole, one in zip(batched, single, strict=True):
            np.testing.assert_array_equal(whole[row:row + 1], one)


@pytest.mark.slow
def test_judge_input_layout(scene_with_frames):
    scene = scene_with_frames
    encoder = ObservationEncoder(builtin_embeddings(), "largest")
    target = CLASS_INDEX["Television"]
    state = int(np.flatnonzero(scene.detected[:, target])[0])
    judge_input = encoder.judge_input(scene, [state], [target])[0]
    e = encoder.embed_dim
    assert judge_input.shape == (5 + e + 12 + 1,)
    np.testing.assert_array_equal(judge_input[:5], encoder.context(scene, [state], [target])[0, target])
    np.testing.assert_array_equal(judge_input[5:5 + e], encoder.embeddings[target])
    np.testing.assert_array_equal(judge_input[5 + e:-1], scene.frame_features.get([state])[0])
    assert judge_input[-1] == pytest.approx(len(scene.boxes_of(state)[target]) / 10)
    assert encoder.target_detected(scene, [state], [target])[0]


@pytest.mark.slow
@pytest.mark.parametrize("box_rule", ["largest", "mean"])
def test_judge_input_box_geometry_columns(scene_with_frames, box_rule):
    """With box_geometry the row gains the chosen box's width, height, bottom edge and the
    horizon; the other columns are those without it, shifted by four."""
    scene = scene_with_frames
    encoder = ObservationEncoder(builtin_embeddings(), box_rule)
    target = CLASS_INDEX["Vase"]
    states = np.flatnonzero(scene.detected[:, target])[:40]
    several = [s for s in states if len(scene.boxes_of(s)[target]) > 1]
    assert several, "the fixture has states with several vases"
    plain = encoder.judge_input(scene, states, np.full(len(states), target))
    wide = encoder.judge_input(scene, states, np.full(len(states), target), box_geometry=True)
    assert wide.shape == (len(states), plain.shape[1] + 4)
    np.testing.assert_array_equal(wide[:, :5], plain[:, :5])
    np.testing.assert_array_equal(wide[:, 9:], plain[:, 5:])
    for row, state in enumerate(states):
        boxes = scene.boxes_of(state)[target].astype(np.float64)
        if box_rule == "largest":
            x1, y1, x2, y2 = boxes[np.argmax((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]))]
        else:  # the union box
            x1, y1, x2, y2 = boxes[:, 0].min(), boxes[:, 1].min(), boxes[:, 2].max(), boxes[:, 3].max()
        np.testing.assert_allclose(wide[row, 5:8], np.array([x2 - x1, y2 - y1, y2]) / 300, rtol=1e-6)
        assert wide[row, 8] == scene.state_horizon[state] / 30
        np.testing.assert_allclose(wide[row, 3], (x2 - x1) * (y2 - y1) / 300 ** 2, rtol=1e-6)
    undetected = int(np.flatnonzero(~scene.detected[:, target])[0])
    np.testing.assert_array_equal(encoder.judge_input(scene, [undetected], [target], True)[0, 5:8], 0.0)


def test_judge_input_without_frame_features_is_one_line_error(scene):
    encoder = ObservationEncoder(builtin_embeddings(), "largest")
    with pytest.raises(DitaevalError, match="no frame features"):
        encoder.judge_input(scene, [0], [0])


def test_unknown_box_rule():
    with pytest.raises(DitaevalError, match="unknown box rule"):
        ObservationEncoder(builtin_embeddings(), "median")


def test_glove_file_is_used_when_given(tmp_path):
    from ditaeval.agents.mjolnir.embeddings import class_embeddings

    rng = np.random.default_rng(0)
    vectors = rng.standard_normal((len(CLASSES), 300)).astype(np.float32)
    path = tmp_path / "glove_thorv1_300.hdf5"
    with h5py.File(path, "w") as handle:
        for name, vector in zip(CLASSES, vectors, strict=True):
            handle[name] = vector
    np.testing.assert_array_equal(class_embeddings(path), vectors)
    assert ObservationEncoder(class_embeddings(path)).embed_dim == 300
    with h5py.File(path, "a") as handle:
        del handle["Television"]
    with pytest.raises(DitaevalError, match="no vector for class Television"):
        class_embeddings(path)
    (tmp_path / "junk.hdf5").write_bytes(b"not hdf5")
    with pytest.raises(DitaevalError, match="not a readable hdf5"):
        class_embeddings(tmp_path / "junk.hdf5")
