"""The built-in world: catalog, generated scenes, consistency with the offline format, CLI."""

from __future__ import annotations

import json
import os

import networkx as nx
import numpy as np
import pytest
from typer.testing import CliRunner

from ditaeval.cli import app
from ditaeval.errors import DitaevalError
from ditaeval.world import build
from ditaeval.world.build import build_builtin
from ditaeval.world.builtin import BUILTIN_SCENES, GENERATOR_VERSION, ensure_scene
from ditaeval.world.builtin.catalog import CATALOG, ROOM_PROGRAM
from ditaeval.world.builtin.generate import COMPLETE_MARKER, build_scene, write_scene
from ditaeval.world.builtin.render import frame_features
from ditaeval.world.builtin.stats import box_areas, realism
from ditaeval.world.cache import load_scene
from ditaeval.world.classes import CLASS_INDEX, CLASSES, ROOM_TARGETS, c2p_top3
from ditaeval.world.episodes import scene_targets, valid_starts
from ditaeval.world.offline import parse_scene
from ditaeval.world.scene import FRAME_SIZE, FrameFeatures
from ditaeval.world.source import World

LIVING = "FloorPlan227"
BATH = "FloorPlan421"
runner = CliRunner()


@pytest.fixture(scope="session")
def world(cache_dir) -> World:
    return World.open(None, cache_dir, 0)


@pytest.fixture(scope="session")
def living(world):
    return world.load(LIVING)


@pytest.fixture(scope="session")
def bath(world):
    return world.load(BATH)


def test_catalog_covers_the_101_classes_with_real_sizes():
    assert list(CATALOG) == sorted(CATALOG, key=CLASSES.index) and set(CATALOG) == set(CLASSES)
    for name, (width, height, depth, color, shape) in CATALOG.items():
        assert 0.005 <= min(width, height, depth) and max(width, height, depth) <= 2.5, name
        assert all(0 <= c <= 255 for c in color) and shape in ("box", "seat")
    assert CATALOG["Sofa"][0] > CATALOG["Television"][0] > CATALOG["RemoteControl"][0]


def test_room_programs_hold_every_target_with_c2p_parents():
    parents = c2p_top3()
    for room, program in ROOM_PROGRAM.items():
        kinds = {row[0] for row in program}
        assert set(ROOM_TARGETS[room]) <= kinds
        for kind, probability, low, high, placement, hosts in program:
            assert kind in CATALOG and 0 < probability <= 1 and 1 <= low <= high
            assert placement in ("wall", "free", "mount", "front", "cover", "on")
            if kind in ROOM_TARGETS[room] and placement in ("on", "mount"):
                assert set(hosts) <= set(parents[room][kind]), (room, kind)


def test_builtin_scene_names_and_contract():
    assert len(BUILTIN_SCENES) == 140 and BUILTIN_SCENES[0] == "FloorPlan1"
    assert "FloorPlan435" in BUILTIN_SCENES and isinstance(GENERATOR_VERSION, int)


@pytest.mark.slow
def test_navigation_follows_the_offline_rules(living, bath):
    for scene in (living, bath):
        # every state of every grid point: 8 rotations x 2 horizons
        assert scene.num_states == 16 * len(scene.grid_xyz)
        graph = scene.graph()
        assert nx.is_strongly_connected(graph)
        degree = (scene.next_state[:, :5] != np.arange(scene.num_states)[:, None]).sum(axis=1)
        assert set(np.unique(degree)) <= {3, 4} and (degree == 4).mean() > 0.4
    assert len(bath.grid_xyz) < len(living.grid_xyz)


@pytest.mark.slow
def test_visible_instances_are_detected_and_boxes_lie_in_the_frame(living, bath):
    for scene in (living, bath):
        known = scene.instance_class >= 0
        states, instances = np.nonzero(scene.visible[:, known])
        classes = scene.instance_class[known][instances]
        assert scene.detected[states, classes].all()
        assert scene.box_xyxy.min() >= 0 and scene.box_xyxy.max() <= FRAME_SIZE
        assert (scene.box_xyxy[:, 2] >= scene.box_xyxy[:, 0]).all()
        # boxes reported beyond the visibility distance, as in the real data
        more = scene.detected.sum(1) > scene.visible_class.sum(1)
        assert 0.3 < more.mean() < 0.95


@pytest.mark.slow
def test_scenes_hold_targets_with_valid_starts(living, bath):
    for scene in (living, bath):
        targets = scene_targets(scene)
        assert len(targets) >= 4, targets
        for target in targets:
            assert len(valid_starts(scene, CLASS_INDEX[target])) > 100


@pytest.mark.slow
def test_visible_boxes_are_much_larger_than_detected_not_visible(living, bath):
    # Large classes fill the frame when near (real FloorPlan227: Sofa 10710 vs 4602 px^2,
    # 2.3x); a bathroom is small, so its farthest detections lie just beyond the 1.5 m.
    for scene, factor in ((living, 2.0), (bath, 1.5)):
        for target in scene_targets(scene):
            visible, hidden = box_areas(scene, CLASS_INDEX[target])
            assert np.median(visible) > factor * np.median(hidden), (scene.name, target)
    tv, _ = box_areas(living, CLASS_INDEX["Television"])
    remote, _ = box_areas(living, CLASS_INDEX["RemoteControl"])
    assert np.median(tv) > 10 * np.median(remote)


@pytest.mark.slow
def test_frame_features_are_a_fixed_function_of_the_frame(living):
    assert living.frame_features is not None and living.frame_features.dim == 256
    rows = living.frame_features.get([0, 1, 0])
    assert rows.shape == (3, 256) and np.array_equal(rows[0], rows[2])
    import h5py

    with h5py.File(living.folder / "frames.hdf5", "r") as handle:
        frame = handle[living.state_keys[1]][()]
    assert frame.dtype == np.uint8 and frame.shape == (64, 64, 3)
    assert np.allclose(frame_features(frame[None])[0], rows[1])
    geometry = json.loads((living.folder / "geometry.json").read_text())
    assert geometry["scene"] == LIVING and geometry["camera"]["frame_size"] == FRAME_SIZE
    assert len(geometry["instances"]) == living.num_instances
    assert {i["object_id"] for i in geometry["instances"]} == set(living.object_ids)


@pytest.mark.slow
def test_same_seed_gives_byte_identical_files(tmp_path, bath):
    first, second = tmp_path / "a", tmp_path / "b"
    built = build_scene(BATH, 0)
    write_scene(built, first, 0)
    write_scene(build_scene(BATH, 0), second, 0)
    names = sorted(p.name for p in first.iterdir())
    assert "graph.json" in names and "frames.hdf5" in names
    for name in names:
        assert (first / name).read_bytes() == (second / name).read_bytes(), name
    # ... and the cached copy of the session was built the same way
    assert (bath.folder / "objects_bb.json").read_bytes() == (first / "objects_bb.json").read_bytes()
    other = build_scene(BATH, 1)
    assert other["boxes"] != built["boxes"]


@pytest.mark.slow
def test_ensure_scene_is_a_no_op_on_a_complete_folder(world, bath):
    folder = world.scene_folder(BATH)
    before = {p.name: p.stat().st_mtime_ns for p in folder.iterdir()}
    assert ensure_scene(BATH, 0, folder) == folder
    assert {p.name: p.stat().st_mtime_ns for p in folder.iterdir()} == before
    assert not [p for p in folder.parent.iterdir() if p.name.startswith(".")]


@pytest.mark.slow
def test_cli_build_export_and_read_back(tmp_path, cache_dir, living):
    result = runner.invoke(app, ["world", "build", "--scenes", LIVING, "--cache-dir", str(cache_dir)])
    assert result.exit_code == 0, result.output
    assert "0 built, 1 cached" in result.output
    out = tmp_path / "export"
    result = runner.invoke(app, ["world", "export", "--scene", LIVING, "--out", str(out),
                                 "--cache-dir", str(cache_dir)])
    assert result.exit_code == 0, result.output
    assert not (out / LIVING / COMPLETE_MARKER).exists()
    exported = parse_scene(out / LIVING)  # validates every link against the move rules
    assert exported.state_keys == living.state_keys
    assert np.array_equal(exported.next_state, living.next_state)
    result = runner.invoke(app, ["world", "info", "--data-dir", str(out), "--scene", LIVING, "--json",
                                 "--cache-dir", str(cache_dir)])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["states"] == living.num_states
    again = runner.invoke(app, ["world", "export", "--scene", LIVING, "--out", str(out),
                                "--cache-dir", str(cache_dir)])
    assert again.exit_code == 2 and "exists" in again.output


@pytest.mark.slow
def test_parallel_build_writes_the_same_files_as_one_process(tmp_path, world, living, bath):
    parallel = World.open(None, tmp_path / "cache", 0)
    seconds = build_builtin(parallel, [LIVING, BATH], jobs=2, progress=False)
    assert set(seconds) == {LIVING, BATH} and all(s > 0 for s in seconds.values())
    for name in (LIVING, BATH):  # the session world built them in this process, one by one
        ours, theirs = parallel.scene_folder(name), world.scene_folder(name)
        files = sorted(p.relative_to(theirs) for p in theirs.rglob("*") if p.is_file())
        assert files == sorted(p.relative_to(ours) for p in ours.rglob("*") if p.is_file())
        assert all((ours / f).read_bytes() == (theirs / f).read_bytes() for f in files)
    cached = sorted((tmp_path / "cache" / "scenes").glob("*.npz"))
    assert len(cached) == 2
    assert all(f.read_bytes() == (world.cache_dir / "scenes" / f.name).read_bytes() for f in cached)


@pytest.mark.slow
def test_a_scene_built_here_is_cached_as_its_files_read_back(tmp_path, monkeypatch):
    fresh = World.open(None, tmp_path / "fresh", 0)

    def no_read_back(self):
        raise AssertionError("the builder read its own feature file back")

    with monkeypatch.context() as patch:
        patch.setattr(FrameFeatures, "_read_all", no_read_back)
        build_builtin(fresh, [BATH], jobs=1, progress=False)  # keeps the rows it wrote
    read_back = load_scene(fresh.scene_folder(BATH), tmp_path / "read")  # parses the files
    kept = sorted(p.name for p in (tmp_path / "fresh" / "scenes").iterdir())
    assert kept == sorted(p.name for p in (tmp_path / "read" / "scenes").iterdir())
    assert any(name.endswith(".npy") for name in kept) and any(name.endswith(".npz") for name in kept)
    for name in kept:
        assert ((tmp_path / "fresh" / "scenes" / name).read_bytes()
                == (tmp_path / "read" / "scenes" / name).read_bytes()), name
    assert np.array_equal(fresh.load(BATH).frame_features.get([0, 5]), read_back.frame_features.get([0, 5]))


@pytest.mark.slow
def test_kept_feature_rows_are_checked_like_read_ones(tmp_path, bath):
    rows = bath.frame_features.get(np.arange(bath.num_states))
    keys = list(bath.state_keys)
    written = {"frame_features.hdf5": (keys[::-1], rows[::-1])}  # any order: matched by key
    scene = parse_scene(bath.folder, array_dir=tmp_path, written=written)
    assert np.array_equal(scene.frame_features.get(np.arange(bath.num_states)), rows)
    bad = rows.copy()
    bad[3, 0] = np.nan
    with pytest.raises(DitaevalError, match=f"state {keys[3]} hold NaN"):
        parse_scene(bath.folder, written={"frame_features.hdf5": (keys, bad)})
    with pytest.raises(DitaevalError, match="no features for state"):
        parse_scene(bath.folder, written={"frame_features.hdf5": (keys[1:], rows[1:])})


def test_build_uses_every_cpu_by_default(tmp_path, monkeypatch):
    used = []
    monkeypatch.setattr(build, "default_jobs", lambda: 3)
    monkeypatch.setattr(build, "_build_in_processes", lambda tasks, jobs, done: used.append(jobs))
    build.build_builtin(World.open(None, tmp_path, 0), [LIVING, BATH, "FloorPlan1", "FloorPlan2"],
                        progress=False)
    assert used == [3]


def test_default_jobs_is_the_cpus_this_process_may_use():
    assert build.default_jobs() == len(os.sched_getaffinity(0))


def test_cli_rejects_bad_input(cache_dir):
    result = runner.invoke(app, ["world", "build", "--scenes", "FloorPlan999", "--cache-dir", str(cache_dir)])
    assert result.exit_code == 2 and "unknown scene" in result.output
    result = runner.invoke(app, ["world", "build", "--split", "test", "--jobs", "0",
                                 "--cache-dir", str(cache_dir)])
    assert result.exit_code == 2 and "--jobs" in result.output


@pytest.mark.slow
def test_episodes_on_the_builtin_world(cache_dir, living, bath):
    result = runner.invoke(app, ["episodes", "--scenes", LIVING, "--scenes", BATH, "--per-scene", "5",
                                 "--json", "--cache-dir", str(cache_dir)])
    assert result.exit_code == 0, result.output
    specs = [json.loads(line) for line in result.output.splitlines()]
    assert len(specs) == 10 and all(s["optimal_length"] >= 2 for s in specs)


@pytest.mark.slow
def test_compare_against_floorplan227(reference_data, cache_dir, living):
    result = runner.invoke(app, ["world", "compare", "--reference", str(reference_data), "--builtin-scenes",
                                 LIVING, "--json", "--cache-dir", str(cache_dir)])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    ours, real = report["builtin"], report["reference"]
    assert real["reachable_points"] == 266 and real["states"] == 4256
    assert 0.4 * real["reachable_points"] < ours["reachable_points"] < 2.0 * real["reachable_points"]
    assert abs(ours["out_degree"]["4"] - real["out_degree"]["4"]) < 0.2
    assert abs(ours["share_more_types_than_visible"] - real["share_more_types_than_visible"]) < 0.2
    for target in ("Television", "RemoteControl"):
        assert ours["targets"][target]["area_ratio"] > 2.5
        assert 0.3 < ours["targets"][target]["share_L_ge_5"] <= 1.0
    assert ours["targets"]["Television"]["visible_median_area"] > 10 * ours["targets"]["RemoteControl"][
        "visible_median_area"]
    # the real figures these are calibrated against
    assert real["targets"]["Television"]["visible_median_area"] == 19440
    assert real["targets"]["RemoteControl"]["visible_median_area"] == 216
    plain = runner.invoke(app, ["world", "compare", "--reference", str(reference_data), "--builtin-scenes",
                                LIVING, "--cache-dir", str(cache_dir)])
    assert plain.exit_code == 0 and "share_more_types_than_visible" in plain.output


@pytest.mark.slow
def test_realism_statistics_on_the_real_scene(reference_data):
    stats = realism([parse_scene(reference_data / "FloorPlan227")])
    assert stats["out_degree"] == {"3": round(1188 / 4256, 4), "4": round(3068 / 4256, 4)}
    assert stats["targets"]["Television"]["not_visible_median_area"] == 3723
    assert 0.5 <= stats["targets"]["ArmChair"]["share_L_ge_5"] <= 0.8
