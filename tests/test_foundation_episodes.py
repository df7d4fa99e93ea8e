"""Optimal lengths, seeded episodes and the `world info` / `episodes` commands."""

from __future__ import annotations

import json
import subprocess
import sys

import networkx as nx
import numpy as np
import pytest
from typer.testing import CliRunner

from ditaeval.cli import app
from ditaeval.world.classes import CLASS_INDEX, ROOM_TARGETS, room_of, split_of, split_scene_names
from ditaeval.world.episodes import UNREACHABLE, optimal_lengths, scene_episodes
from ditaeval.world.offline import parse_scene

runner = CliRunner()


def _episodes(reference_data, *extra):
    result = runner.invoke(app, ["episodes", "--data-dir", str(reference_data), "--scenes",
                                 "FloorPlan227", "--json", *extra])
    assert result.exit_code == 0, result.output
    return result.stdout


def test_world_info_reports_the_real_scene(reference_data):
    result = runner.invoke(app, ["world", "info", "--data-dir", str(reference_data), "--scene",
                                 "FloorPlan227", "--json"])
    assert result.exit_code == 0, result.output
    info = json.loads(result.stdout)
    assert (info["states"], info["grid_points"], info["edges"]) == (4256, 266, 15836)
    assert set(info["targets"]) == set(ROOM_TARGETS["Living_Room"])
    for row in info["targets"].values():
        assert row["goal_states"] > 0 and row["reachable_starts"] > 0
        assert 0.5 <= row["share_L_ge_5"] <= 0.8  # the real living room, as documented


@pytest.mark.slow
def test_optimal_lengths_match_an_independent_recomputation(reference_data):
    """Rebuild the graph from the raw JSON with networkx and recompute L for each episode."""
    folder = reference_data / "FloorPlan227"
    graph = nx.node_link_graph(json.loads((folder / "graph.json").read_text()), edges="links")
    visible = json.loads((folder / "visible_object_map.json").read_text())
    specs = [json.loads(line) for line in _episodes(reference_data, "--per-scene", "12").splitlines()]
    assert len(specs) == 12
    for spec in specs:
        goals = {key for oid, keys in visible.items() if oid.split("|")[0] == spec["target"] for key in keys}
        assert spec["start"] not in goals and spec["start"].endswith("|0")
        distances = nx.single_source_shortest_path_length(graph, spec["start"])  # moves, to every reachable state
        assert spec["optimal_length"] == min(distances[goal] + 1 for goal in goals if goal in distances)  # states
        assert spec["max_steps"] == 200 and spec["room"] == "Living_Room"


@pytest.mark.slow
def test_optimal_lengths_equal_networkx_breadth_first_layers_from_every_state(reference_data):
    scene = parse_scene(reference_data / "FloorPlan227")
    reverse = scene.graph().reverse(copy=False)
    for klass in np.flatnonzero(scene.visible_class.any(axis=0)):
        expected = np.full(scene.num_states, UNREACHABLE)
        goals = np.flatnonzero(scene.visible_class[:, klass]).tolist()
        for distance, layer in enumerate(nx.bfs_layers(reverse, goals)):
            expected[layer] = distance + 1
        assert np.array_equal(optimal_lengths(scene, int(klass)), expected), klass


def test_same_command_twice_is_byte_identical_and_prefix_stable(reference_data):
    first = _episodes(reference_data, "--per-scene", "8", "--seed", "3")
    assert first == _episodes(reference_data, "--per-scene", "8", "--seed", "3")
    longer = _episodes(reference_data, "--per-scene", "20", "--seed", "3")
    assert longer.splitlines()[:8] == first.splitlines()
    other_seed = _episodes(reference_data, "--per-scene", "8", "--seed", "4")
    assert other_seed != first


@pytest.mark.slow
def test_unreachable_is_explicit(reference_data):
    scene = parse_scene(reference_data / "FloorPlan227")
    lengths = optimal_lengths(scene, CLASS_INDEX["Television"])
    assert lengths.dtype == np.int32 and not np.isnan(lengths.astype(float)).any()
    assert (lengths[scene.visible_class[:, CLASS_INDEX["Television"]]] == 1).all()
    absent = optimal_lengths(scene, CLASS_INDEX["Toilet"])  # no toilet in a living room
    assert (absent == UNREACHABLE).all()
    specs = scene_episodes(scene, 5, seed=0)
    assert all(spec.optimal_length >= 2 for spec in specs)


def test_splits_and_rooms():
    assert room_of("FloorPlan227") == "Living_Room" and split_of("FloorPlan227") == "test"
    assert room_of("FloorPlan5") == "Kitchen" and split_of("FloorPlan33") == "val"
    test = split_scene_names("test")
    assert len(test) == 40 and test[0] == "FloorPlan21" and test[-1] == "FloorPlan430"
    assert len(split_scene_names("train")) == 80


def _console(*args):
    return subprocess.run([sys.executable, "-m", "ditaeval.cli", *args], capture_output=True, text=True,
                          timeout=120)


@pytest.mark.slow
def test_bad_input_is_one_line_without_traceback(reference_data, tmp_path):
    broken = tmp_path / "data" / "FloorPlan227"
    broken.mkdir(parents=True)
    for name in ("graph.json", "grid.json", "visible_object_map.json", "objects_bb.json"):
        (broken / name).write_bytes((reference_data / "FloorPlan227" / name).read_bytes())
    (broken / "objects_bb.json").write_bytes((broken / "objects_bb.json").read_bytes()[:1000])
    cases = [
        ["world", "info", "--data-dir", str(tmp_path / "data"), "--scene", "FloorPlan227"],
        ["world", "info", "--data-dir", str(reference_data), "--scene", "FloorPlan999"],
        ["episodes", "--data-dir", str(tmp_path / "missing")],
        ["episodes", "--data-dir", str(reference_data), "--split", "train"],
    ]
    for args in cases:
        done = _console(*args)
        assert done.returncode != 0, args
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), (args, done.stderr)
        assert "Traceback" not in done.stderr
