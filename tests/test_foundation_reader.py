"""The offline-data reader, the scene arrays and the cache, on the real FloorPlan227."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import networkx as nx
import numpy as np
import pytest

from ditaeval.errors import DitaevalError
from ditaeval.world.cache import cache_path, load_scene, resolve_cache_dir
from ditaeval.world.classes import CLASS_INDEX
from ditaeval.world.offline import parse_scene, source_hash
from ditaeval.world.scene import ACTIONS, DONE


@pytest.fixture(scope="module")
def fp227(reference_data):
    return parse_scene(reference_data / "FloorPlan227")


@pytest.mark.slow
def test_counts_match_the_raw_files(fp227, reference_data):
    assert fp227.num_states == 4256
    assert len(fp227.grid_xyz) == 266
    assert fp227.graph().number_of_edges() == 15836
    raw = json.loads((reference_data / "FloorPlan227" / "visible_object_map.json").read_text())
    assert fp227.num_instances == len(raw)


@pytest.mark.slow
def test_transition_table_agrees_with_graph_json_edge_for_edge(fp227, reference_data):
    doc = json.loads((reference_data / "FloorPlan227" / "graph.json").read_text())
    raw = nx.node_link_graph(doc, edges="links")
    ours = {(fp227.state_keys[s], fp227.state_keys[t]) for s, t in fp227.graph().edges}
    assert ours == set(raw.edges)
    # Done and blocked moves stay in place; every other entry is a graph edge.
    assert (fp227.next_state[:, DONE] == np.arange(fp227.num_states)).all()
    for state in range(0, fp227.num_states, 97):
        key = fp227.state_keys[state]
        for action in range(len(ACTIONS) - 1):
            target = fp227.state_keys[fp227.next_state[state, action]]
            assert target == key or raw.has_edge(key, target)


def test_move_semantics_on_one_state(fp227):
    state = fp227.state_id("-1.50|4.50|180|0")
    keys = [fp227.state_keys[s] for s in fp227.next_state[state]]
    assert keys[0] == "-1.50|4.25|180|0"  # MoveAhead at 180 degrees: z - 0.25
    assert keys[1] == "-1.50|4.50|135|0"
    assert keys[2] == "-1.50|4.50|225|0"
    assert keys[3] == "-1.50|4.50|180|0"  # LookUp at horizon 0 is blocked
    assert keys[4] == "-1.50|4.50|180|30"


def test_visible_instances_and_boxes(fp227, reference_data):
    raw_visible = json.loads((reference_data / "FloorPlan227" / "visible_object_map.json").read_text())
    sofa = "Sofa|-03.33|+00.02|+03.63"
    index = fp227.object_ids.index(sofa)
    assert set(np.flatnonzero(fp227.visible[:, index])) == {fp227.state_id(k) for k in raw_visible[sofa]}
    np.testing.assert_allclose(fp227.instance_xyz[index], [-3.33, 0.02, 3.63], atol=1e-6)
    raw_boxes = json.loads((reference_data / "FloorPlan227" / "objects_bb.json").read_text())
    state = fp227.state_id("-1.50|4.50|180|0")
    boxes = fp227.boxes_of(state)
    drawer = boxes[CLASS_INDEX["Drawer"]]
    assert drawer.tolist() == np.array(raw_boxes["-1.50|4.50|180|0"]["Drawer"]).reshape(-1, 4).tolist()
    assert fp227.detected[state, CLASS_INDEX["Television"]]
    # Boxes are reported at any distance: most states list more types than are visible.
    # (docs/ORIGINAL.md, Offline data, says 2005 of 4256 by a definition it does not give; counting types
    # in objects_bb against types in the visible map gives 3115.)
    raw_types = {k: set(v) for k, v in raw_boxes.items()}
    visible_types = {k: set() for k in raw_boxes}
    for object_id, keys in raw_visible.items():
        for key in keys:
            visible_types[key].add(object_id.split("|")[0])
    more = sum(len(raw_types[k]) > len(visible_types[k]) for k in raw_boxes)
    assert more == 3115


@pytest.mark.slow
def test_cache_roundtrip_and_rebuild_on_change(reference_data, tmp_path):
    folder = tmp_path / "FloorPlan227"
    shutil.copytree(reference_data / "FloorPlan227", folder)
    cache = tmp_path / "cache"
    first = load_scene(folder, cache)
    path = cache_path(cache, folder, source_hash(folder))
    assert path.is_file()
    second = load_scene(folder, cache)
    for name in ("next_state", "visible", "box_xyxy", "box_offsets", "instance_xyz", "state_xz"):
        np.testing.assert_array_equal(getattr(first, name), getattr(second, name))
    assert first.state_keys == second.state_keys and first.object_ids == second.object_ids
    # Editing a source file changes the key: the scene is parsed again, the stale file goes.
    boxes = json.loads((folder / "objects_bb.json").read_text())
    boxes["-1.50|4.50|180|0"]["Television"] = [0, 0, 10, 10]
    (folder / "objects_bb.json").write_text(json.dumps(boxes))
    third = load_scene(folder, cache)
    assert third.source_hash != first.source_hash
    assert not path.exists()
    state = third.state_id("-1.50|4.50|180|0")
    assert third.boxes_of(state)[CLASS_INDEX["Television"]].tolist() == [[0, 0, 10, 10]]
    # A corrupt cache file is not trusted: it is rebuilt.
    new_path = cache_path(cache, folder, third.source_hash)
    new_path.write_bytes(b"not an npz")
    fourth = load_scene(folder, cache)
    np.testing.assert_array_equal(fourth.next_state, third.next_state)


def test_cache_dir_precedence(tmp_path, monkeypatch):
    monkeypatch.setenv("DITAEVAL_CACHE", str(tmp_path / "env"))
    assert resolve_cache_dir(tmp_path / "flag") == tmp_path / "flag"
    assert resolve_cache_dir(None) == tmp_path / "env"
    monkeypatch.delenv("DITAEVAL_CACHE")
    assert "ditaeval" in str(resolve_cache_dir(None))


def _broken_copy(reference_data: Path, tmp_path: Path, name: str, mutate) -> Path:
    folder = tmp_path / "FloorPlan227"
    shutil.copytree(reference_data / "FloorPlan227", folder)
    mutate(folder / name)
    return folder


@pytest.mark.parametrize(
    ("name", "mutate", "message"),
    [
        ("graph.json", lambda p: p.write_bytes(p.read_bytes()[:5000]), "malformed JSON"),
        ("grid.json", lambda p: p.unlink(), "file missing"),
        ("objects_bb.json", lambda p: p.write_text(json.dumps({"9.99|9.99|0|0": {}})), "not in graph.json"),
        ("objects_bb.json", lambda p: p.write_text(json.dumps({"-1.50|4.50|180|0": {"Sofa": [20, 0, 10, 5]}})),
         "x2 < x1"),
        ("visible_object_map.json", lambda p: p.write_text(json.dumps({"Sofa|+0.00|+0.00|+0.00": ["1|2|0|0"]})),
         "not in graph.json"),
        ("graph.json", lambda p: p.write_text(json.dumps({"nodes": [{"id": "a|b"}], "links": []})),
         "not a state key"),
    ],
)
def test_bad_data_is_refused_with_one_line(reference_data, tmp_path, name, mutate, message):
    folder = _broken_copy(reference_data, tmp_path, name, mutate)
    with pytest.raises(DitaevalError) as caught:
        parse_scene(folder)
    text = str(caught.value)
    assert message in text and name in text and "\n" not in text


@pytest.mark.slow
def test_illegal_edge_is_refused(reference_data, tmp_path):
    def add_jump(path):
        doc = json.loads(path.read_text())
        doc["links"].append({"source": "-1.50|4.50|180|0", "target": "-1.50|4.50|0|0"})
        path.write_text(json.dumps(doc))

    folder = _broken_copy(reference_data, tmp_path, "graph.json", add_jump)
    with pytest.raises(DitaevalError, match="not a move the navigation rules allow"):
        parse_scene(folder)


@pytest.mark.slow
def test_frame_features_are_kept_as_one_mapped_array_beside_the_cache(tiny_data, tmp_path):
    """The first load reads every hdf5 row once into ``<scene>-...-frames-....npy``; later
    loads map that array (no hdf5 read); an edited hdf5 or a broken array is read again."""
    import h5py

    folder = tmp_path / "FloorPlan227"
    shutil.copytree(tiny_data / "FloorPlan227", folder, symlinks=True)
    cache = tmp_path / "cache"
    first = load_scene(folder, cache)
    arrays = list((cache / "scenes").glob("FloorPlan227-*-frames-*.npy"))
    assert len(arrays) == 1
    with h5py.File(folder / "frame_features.hdf5", "r") as handle:
        expected = np.stack([np.asarray(handle[key]) for key in first.state_keys])
    states = [0, 7, len(first.state_keys) - 1, 7]
    np.testing.assert_array_equal(first.frame_features.get(states), expected[states])

    second = load_scene(folder, cache)
    assert isinstance(second.frame_features._rows, np.memmap)  # mapped at load, not read
    np.testing.assert_array_equal(second.frame_features.get(states), expected[states])

    with h5py.File(folder / "frame_features.hdf5", "r+") as handle:  # edited: other values
        handle[first.state_keys[7]][...] = np.full(expected.shape[1], 3.0, dtype=np.float32)
    edited = load_scene(folder, cache)
    assert edited.frame_features.get([7])[0].tolist() == [3.0] * expected.shape[1]
    assert len(list((cache / "scenes").glob("FloorPlan227-*-frames-*.npy"))) == 1  # old one gone

    (array,) = (cache / "scenes").glob("FloorPlan227-*-frames-*.npy")
    array.write_bytes(array.read_bytes()[:100])  # truncated: rebuilt from the hdf5
    rebuilt = load_scene(folder, cache)
    assert rebuilt.frame_features.get([7])[0].tolist() == [3.0] * expected.shape[1]
    np.testing.assert_array_equal(rebuilt.frame_features.get([0]), expected[[0]])

    edited_rows = np.load(array)
    edited_rows[9] = np.nan  # an edited array file: the row read is refused, by its state
    np.save(array, edited_rows)
    with pytest.raises(DitaevalError, match=f"features of state {first.state_keys[9]} hold NaN"):
        load_scene(folder, cache).frame_features.get([0, 9])
