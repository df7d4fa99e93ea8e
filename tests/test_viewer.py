"""The viewer's logic (runs, tracks, markers, shortest paths, drawing, GUI state) and its CLI.

The browser test is tests/test_viewer_browser.py.
"""

from __future__ import annotations

import json
import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from ditaeval.cli import app
from ditaeval.errors import DitaevalError
from ditaeval.evaluate.run_folder import load_run
from ditaeval.viewer.draw import camera_wxyz, class_color, floor_triangles, polyline, to_viser
from ditaeval.viewer.episode import MIN_ROTATIONS, episode_track, rotation_runs, shortest_path_to_goal
from ditaeval.viewer.frames import annotated_frame
from ditaeval.world.classes import CLASS_INDEX
from ditaeval.world.episodes import goal_states, optimal_lengths
from ditaeval.world.scene import LOOK_DOWN, MOVE_AHEAD, ROTATE_LEFT, ROTATE_RIGHT

R_EPISODE = 19  # random agent, FloorPlan227, seed 0: rotates 4 times in place at steps 12-15


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, reference_data, cache_dir) -> Path:
    """A real `ditaeval run` (random agent, 20 episodes of the real FloorPlan227)."""
    from ditaeval.evaluate.runner import RunConfig, run

    out = tmp_path_factory.mktemp("viewer") / "runs" / "random-227"
    run(RunConfig(split=None, agent="random", scenes=["FloorPlan227"], per_scene=20,
                  data_dir=str(reference_data), bootstrap_resamples=20), out=out, cache_dir=cache_dir,
        progress=False)
    return out


@pytest.fixture(scope="module")
def loaded(tiny_run, cache_dir):
    run = load_run(tiny_run)
    return run, run.open_world(cache_dir=cache_dir)


# -- markers and paths ---------------------------------------------------------------------------
def test_rotation_runs_need_four_consecutive_rotations():
    L, R, M, D = ROTATE_LEFT, ROTATE_RIGHT, MOVE_AHEAD, LOOK_DOWN
    assert MIN_ROTATIONS == 4
    assert rotation_runs([L, L, L]) == []
    assert rotation_runs([L, R, L, R]) == [(0, 3)]  # any mix of turns counts
    assert rotation_runs([M, L, L, L, L, L, M, R, R, R, R]) == [(1, 5), (7, 10)]  # a run at the very end
    assert rotation_runs([L, L, D, L, L]) == []  # a look breaks the run
    assert rotation_runs([L, L, L, M, L]) == []
    assert rotation_runs([]) == []


def test_shortest_path_reaches_the_nearest_goal(loaded):
    run, world = loaded
    scene = world.load("FloorPlan227")
    graph = scene.graph()
    for record in run.records[:5]:
        klass = CLASS_INDEX[record["target"]]
        start = scene.key_to_id[record["start"]]
        path = shortest_path_to_goal(scene, start, klass)
        assert path[0] == start and path[-1] in set(goal_states(scene, klass).tolist())
        assert len(path) == record["optimal_length"] == optimal_lengths(scene, klass)[start]  # moves + Done
        assert all(graph.has_edge(a, b) for a, b in zip(path[:-1], path[1:], strict=True))


def test_episode_track_markers_and_distances(loaded):
    run, world = loaded
    scene = world.load("FloorPlan227")
    record = run.record(R_EPISODE)
    track = episode_track(scene, record)
    assert len(track.states) == len(record["steps"]) + 1 == track.num_steps + 1
    assert scene.state_keys[track.states[-1]] == record["final_state"]
    assert [s["state"] for s in record["steps"]] == [scene.state_keys[s] for s in track.states[:-1]]
    assert track.distances[0] == record["optimal_length"] - 1
    labels = [m.label for m in track.markers]
    assert labels[0] == "S" and labels[-1] == "E" and "R" in labels
    for first, last in track.rotation_runs:  # an R run stays at one position
        assert len(set(scene.state_grid[track.states[first:last + 2]].tolist())) == 1
    for record in run.records:  # a success ends at a goal state
        if record["success"]:
            assert episode_track(scene, record).distances[-1] == 0


def test_episode_track_rejects_a_record_of_other_data(loaded):
    run, world = loaded
    record = dict(run.record(0), start="99.00|99.00|0|0")
    record["steps"] = [dict(record["steps"][0], state="99.00|99.00|0|0")] + record["steps"][1:]
    with pytest.raises(DitaevalError, match="other data"):
        episode_track(world.load("FloorPlan227"), record)


# -- drawing helpers -----------------------------------------------------------------------------
def test_coordinates_and_camera_orientation():
    assert to_viser([1.0, 2.0, 3.0]).tolist() == [1.0, 3.0, 2.0]
    import viser.transforms as vtf

    for rotation, horizon, forward in ((0, 0, (0, 1, 0)), (90, 0, (1, 0, 0)), (180, 0, (0, -1, 0)),
                                       (270, 30, (-math.cos(math.radians(30)), 0, -0.5))):
        matrix = vtf.SO3(camera_wxyz(rotation, horizon)).as_matrix()
        np.testing.assert_allclose(matrix[:, 2], forward, atol=1e-9)  # OpenCV +z: where the agent looks
        assert matrix[2, 1] <= 0  # +y (image down) never points up
    assert class_color(3) != class_color(4) and class_color(-1) == (128, 128, 128)


@pytest.mark.parametrize("outline, area", [
    ([[0, 0], [4, 0], [4, 2], [3, 2], [3, 3], [0, 3]], 11.0),  # L-shaped: a fan from (0, 0)
    ([[3, 3], [0, 3], [0, 0], [4, 0], [4, 2], [3, 2]], 11.0),  # the same room, listed from the notch
    ([[0, 0], [3, 0], [3, 3], [2, 3], [2, 1], [1, 1], [1, 3], [0, 3]], 7.0),  # U-shaped: no fan, Delaunay
])
def test_floor_triangles_cover_the_room(outline, area):
    outline = np.array(outline, dtype=float)  # counter-clockwise
    corners = outline[floor_triangles(outline)]
    u, v = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    signed = 0.5 * (u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])
    assert np.all(signed >= 0) and signed.sum() == pytest.approx(area)


def test_polyline_drops_turns_in_place():
    points = np.array([[0, 0, 0], [0, 0, 0], [1, 0, 0], [1, 1, 0]], dtype=float)
    assert polyline(points).shape == (2, 2, 3)


def test_annotated_frame_draws_boxes():
    frame = np.zeros((64, 64, 3), dtype=np.uint8)
    image = annotated_frame(frame, {CLASS_INDEX["Sofa"]: np.array([[30, 30, 150, 150]]),
                                    CLASS_INDEX["Laptop"]: np.array([[200, 200, 280, 290]])},
                            target_class=CLASS_INDEX["Laptop"], size=240)
    assert image.shape == (240, 240, 3)
    assert tuple(image[24, 80]) == (255, 255, 255)  # the sofa's top edge (30 px of 300 -> 24 of 240)
    assert tuple(image[200, 161]) == (255, 190, 0)  # the target's left edge (200 -> 160), target colour
    assert image[100, 100].sum() == 0  # inside a box stays the frame


# -- the viewer itself (a real viser server, no browser) -----------------------------------------
@pytest.mark.slow
def test_viewer_state_follows_slider_picker_and_filters(loaded):
    from ditaeval.viewer.app import serve

    run, world = loaded
    viewer, url, _ = serve(run, world, R_EPISODE, port=0)
    try:
        assert url.startswith("http://127.0.0.1:")
        track = viewer._shown.track
        from ditaeval.viewer.app import termination_lines

        first_sight = next((s["t"] for s in track.record["steps"] if s["detected"]), None)
        assert f"first sight (target detected): {'never' if first_sight is None else f'step {first_sight}'}" \
            in viewer.summary.content  # the episode panel's termination lines
        assert all(line in viewer.summary.content for line in termination_lines(track.record))
        assert viewer.slider.max == track.num_steps
        viewer.slider.value = 3  # as a browser would: the callback moves the agent
        assert "**Step 3**" in viewer.step_panel.content
        expected_wxyz, expected_position = viewer._agent.wxyz, viewer._agent.position
        from ditaeval.viewer.draw import agent_pose

        wxyz, position = agent_pose(viewer.scene, int(track.states[3]), viewer.camera)
        np.testing.assert_allclose(expected_position, position)
        np.testing.assert_allclose(expected_wxyz, wxyz)
        viewer.set_step(track.num_steps)
        assert "Final state" in viewer.step_panel.content

        viewer.outcome.value = "failure"  # the filter jumps to a matching episode; next/previous skip others
        failures = [r["id"] for r in run.records if not r["success"]]
        assert viewer.filtered_ids() == failures
        assert viewer.picker.options == tuple(str(i) for i in failures)
        assert int(viewer._shown.track.record["id"]) in failures
        viewer.show_episode(failures[1])
        viewer._advance(+1)
        assert int(viewer._shown.track.record["id"]) == failures[2]
        viewer._advance(-1)
        viewer._advance(-1)
        assert int(viewer._shown.track.record["id"]) == failures[0]
        viewer.outcome.value = "all"
        viewer.picker.value = "4"  # picking an id shows it
        assert int(viewer._shown.track.record["id"]) == 4 and viewer.slider.value == 0

        from ditaeval.viewer.app import failure_categories

        categories = failure_categories(world, list(run.records))
        assert set(categories) == set(failures)
        viewer.set_categories(categories)
        first = sorted(set(categories.values()))[0]
        viewer.category.value = first
        assert viewer.filtered_ids() == sorted(i for i, c in categories.items() if c == first)

        viewer.playing.value = True  # playback advances the slider by itself
        viewer.speed.value = 10.0
        deadline = time.monotonic() + 5
        while viewer.slider.value == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert viewer.slider.value > 0
    finally:
        viewer.close()


# -- the command line ----------------------------------------------------------------------------
runner = CliRunner()


@pytest.mark.slow
def test_cli_errors_are_one_line(tiny_run, tmp_path, monkeypatch):
    result = runner.invoke(app, ["view", "episode", "999", "--run", str(tiny_run)])
    assert result.exit_code == 2 and "no episode 999" in result.output and "Traceback" not in result.output
    result = runner.invoke(app, ["view", "episode", "0", "--run", str(tmp_path / "missing")])
    assert result.exit_code == 2 and "not a run folder" in result.output
    monkeypatch.chdir(tmp_path)  # no runs/ here
    result = runner.invoke(app, ["view", "episode", "0"])
    assert result.exit_code == 2 and "no run found under runs/" in result.output
    result = runner.invoke(app, ["view", "episode", "0", "--run", str(tiny_run), "--host", "no.such.host.invalid",
                                 "--export-html", str(tmp_path / "x.html")])
    assert result.exit_code == 0  # export needs no host: it always serves on loopback
    result = runner.invoke(app, ["view", "episode", "0", "--run", str(tiny_run), "--host", "no.such.host.invalid"])
    assert result.exit_code == 2 and "host" in result.output and len(result.output.strip().splitlines()) == 1


@pytest.mark.slow
def test_without_run_view_says_what_it_opens_and_prefers_the_main_job(tiny_run, tmp_path, monkeypatch):
    import shutil

    monkeypatch.chdir(tmp_path)
    runs = tmp_path / "runs"
    shutil.copytree(tiny_run, runs / "dita-test-s0")
    shutil.copytree(tiny_run, runs / "newer")
    (runs / "newer" / "episodes.jsonl").touch()  # written last
    page = tmp_path / "page.html"
    result = runner.invoke(app, ["view", "episode", "0", "--export-html", str(page)])
    assert result.exit_code == 0, result.output
    assert "no --run given: opening runs/dita-test-s0 (the main job's run" in result.stderr
    shutil.rmtree(runs / "dita-test-s0")
    result = runner.invoke(app, ["view", "episode", "0", "--export-html", str(page)])
    assert result.exit_code == 0, result.output
    assert "no --run given: opening runs/newer (the run written last under runs/)" in result.stderr


@pytest.mark.slow
def test_export_html_is_a_standalone_page(tiny_run, tmp_path):
    out = tmp_path / "episode.html"
    result = runner.invoke(app, ["view", "episode", str(R_EPISODE), "--run", str(tiny_run), "--export-html", str(out)])
    assert result.exit_code == 0, result.output
    page = out.read_text()
    assert page.startswith("<!doctype html>") and "window.__VISER_EMBED_DATA__=" in page
    import base64

    import msgspec
    import zstandard

    payload = base64.b64decode(page.split('window.__VISER_EMBED_DATA__="')[1].split('"')[0])
    inner = zstandard.ZstdDecompressor().decompress(payload[8:], max_output_size=int.from_bytes(payload[:8], "little"))
    recording = msgspec.msgpack.decode(inner[8:8 + int.from_bytes(inner[:8], "little")])
    messages = [message for _, message in recording["messages"]]
    labels = {m["props"]["text"] for m in messages if m["type"] == "LabelMessage" and "marker_labels" in m["name"]}
    assert labels == {"S", "E", "R"}
    steps = len(load_run(tiny_run).record(R_EPISODE)["steps"])
    assert recording["durationSeconds"] == pytest.approx((steps + 1) * 0.5)  # the agent replayed step by step


def test_busy_port_moves_to_the_next_free_one(loaded):
    from ditaeval.viewer.app import serve

    run, world = loaded
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        busy_port = holder.getsockname()[1]
        viewer, url, busy = serve(run, world, 0, port=busy_port)
        try:
            assert busy and viewer.server.get_port() != busy_port and url.endswith(f":{viewer.server.get_port()}")
        finally:
            viewer.close()


def test_manifest_names_the_data_source(tiny_run, reference_data):
    manifest = json.loads((tiny_run / "manifest.json").read_text())
    assert manifest["world"]["kind"] == "offline"
    assert Path(manifest["world"]["path"]) == reference_data.resolve()


@pytest.mark.slow
def test_viewer_on_the_builtin_world_shows_room_and_frames(tmp_path, cache_dir):
    from ditaeval.evaluate.runner import RunConfig, run
    from ditaeval.viewer.app import serve
    from ditaeval.viewer.draw import read_geometry
    from ditaeval.viewer.frames import FrameSource, state_frame

    out = tmp_path / "runs" / "builtin"
    run(RunConfig(split=None, agent="oracle", scenes=["FloorPlan227"], per_scene=3, bootstrap_resamples=20),
        out=out, cache_dir=cache_dir, progress=False)
    loaded_run = load_run(out)
    world = loaded_run.open_world(cache_dir=cache_dir)
    assert world.kind == "builtin"
    viewer, _, _ = serve(loaded_run, world, 0, port=0)
    try:
        assert viewer.frame.visible and not viewer.no_frame.visible
        scene, track = viewer.scene, viewer._shown.track
        expected = state_frame(FrameSource(world.scene_folder(scene.name)), scene, int(track.states[0]),
                               track.target_class)
        np.testing.assert_array_equal(viewer.frame.image, expected)
        assert read_geometry(world.scene_folder(scene.name))["walls"]
        viewer.set_step(track.num_steps)  # the oracle ends at a goal: 0 moves left
        assert "distance to the nearest goal: 0 moves" in viewer.step_panel.content
    finally:
        viewer.close()
