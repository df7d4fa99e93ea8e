"""Property-based fuzzing of the readers of outside files: the offline scene reader
(``world/offline.py``, through ``ditaeval world info``), the run-folder reader
(``evaluate/run_folder.py``, through ``ditaeval compare``) and the ablation reader (its
``sweep.json`` and cells, through ``ditaeval ablate summary``). Any mutation of a valid
scene, run or ablation folder (a value replaced by any JSON value, an entry deleted, the
file cut or a byte changed) gives a result or a one-line error with exit code 2, never a
traceback.

Examples are few (``max_examples``) and small (a 3 x 3 grid cut out of the real FloorPlan227),
so the suite stays fast; hypothesis still shrinks any failure to a small mutation.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from ditaeval.cli import app

FUZZ = settings(max_examples=30, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow])
SCENE_FILES = ("graph.json", "grid.json", "visible_object_map.json", "objects_bb.json")
RUN_FILES = ("episodes.jsonl", "manifest.json")

JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=6),
    lambda children: st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=4), children, max_size=3),
    max_leaves=6)


def json_paths(value, prefix=()):
    """Every path (a tuple of keys and indices) to a value inside a JSON document, the root too."""
    yield prefix
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, child in items:
        yield from json_paths(child, (*prefix, key))


@st.composite
def document_mutation(draw, document):
    """``document`` with one value replaced by any JSON value, or one entry deleted."""
    paths = list(json_paths(document))
    path = paths[draw(st.integers(0, len(paths) - 1))]
    if not path:
        return draw(JSON_VALUES)
    mutated = json.loads(json.dumps(document))
    parent = mutated
    for key in path[:-1]:
        parent = parent[key]
    if draw(st.booleans()):
        parent[path[-1]] = draw(JSON_VALUES)
    else:
        del parent[path[-1]]
    return mutated


@st.composite
def byte_mutation(draw, data: bytes):
    """``data`` cut at some point, or with one byte changed."""
    position = draw(st.integers(0, max(len(data) - 1, 0)))
    if draw(st.booleans()):
        return data[:position]
    return data[:position] + bytes([draw(st.integers(0, 255))]) + data[position + 1:]


class Files(dict):
    """File name -> bytes, shown short in hypothesis' reports."""

    def __repr__(self) -> str:
        return f"<{', '.join(self)}>"


@contextlib.contextmanager
def mutated_copy(folder: Path, name: str, one_document: bool, data):
    """A temporary copy of ``folder`` whose file ``name`` is mutated: its bytes, else (a JSON
    document when ``one_document``, else one line of a JSON-lines file) a value of it."""
    content = (folder / name).read_bytes()
    if not data.draw(st.booleans()):
        content = data.draw(byte_mutation(content))
    elif one_document:
        content = json.dumps(data.draw(document_mutation(json.loads(content)))).encode()
    else:
        lines = content.splitlines(keepends=True)
        line = data.draw(st.integers(0, len(lines) - 1))
        lines[line] = json.dumps(data.draw(document_mutation(json.loads(lines[line])))).encode() + b"\n"
        content = b"".join(lines)
    with tempfile.TemporaryDirectory() as root:
        mutated = Path(root) / "mutated"
        shutil.copytree(folder, mutated)
        (mutated / name).write_bytes(content)
        yield mutated


def check_refusal(result) -> None:
    """A command's outcome: done, or refused with one line and exit code 2, never a traceback."""
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    assert result.exit_code in (0, 2), result.output
    if result.exit_code == 2:
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr


# -- the offline scene reader ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_scene(reference_data, tmp_path_factory) -> Files:
    """The files of a valid scene: FloorPlan227's states on the 3 x 3 grid points around its
    first state, with their links, visibility and boxes."""
    source = reference_data / "FloorPlan227"
    graph, grid, visible, boxes = (json.loads((source / name).read_text()) for name in SCENE_FILES)
    points = {(round(p["x"], 2), round(p["z"], 2)) for p in grid
              if abs(p["x"] + 1.5) <= 0.26 and abs(p["z"] - 4.5) <= 0.26}

    def kept(key: str) -> bool:
        x, z = key.split("|")[:2]
        return (round(float(x), 2), round(float(z), 2)) in points

    graph["nodes"] = [node for node in graph["nodes"] if kept(node["id"])]
    graph["links"] = [link for link in graph["links"] if kept(link["source"]) and kept(link["target"])]
    grid = [p for p in grid if (round(p["x"], 2), round(p["z"], 2)) in points]
    visible = {object_id: [k for k in keys if kept(k)] for object_id, keys in visible.items()}
    boxes = {key: by_type for key, by_type in boxes.items() if kept(key)}
    files = Files({name: json.dumps(document).encode() for name, document in
                   zip(SCENE_FILES, (graph, grid, visible, boxes), strict=True)})
    folder = tmp_path_factory.mktemp("small") / "FloorPlan227"
    folder.mkdir()
    for name, data in files.items():
        (folder / name).write_bytes(data)
    assert world_info(folder.parent).exit_code == 0  # the unmutated scene is valid
    return files


def world_info(data: Path):
    return CliRunner().invoke(app, ["world", "info", "--data-dir", str(data), "--scene", "FloorPlan227",
                                    "--cache-dir", str(data / "cache"), "--json"])


@pytest.mark.slow
@FUZZ
@given(data=st.data())
def test_any_mutation_of_a_scene_is_read_or_refused_with_one_line(small_scene, data):
    name = data.draw(st.sampled_from(SCENE_FILES))
    files = dict(small_scene)
    if data.draw(st.booleans()):
        files[name] = json.dumps(data.draw(document_mutation(json.loads(files[name])))).encode()
    else:
        files[name] = data.draw(byte_mutation(files[name]))
    with tempfile.TemporaryDirectory() as root:
        folder = Path(root) / "FloorPlan227"
        folder.mkdir()
        for file, content in files.items():
            (folder / file).write_bytes(content)
        check_refusal(world_info(Path(root)))


# -- the run-folder reader ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_run(reference_data, cache_dir, tmp_path_factory) -> Path:
    """A valid run folder: 3 episodes of the random agent on the real FloorPlan227."""
    from ditaeval.evaluate.runner import RunConfig, run

    out = tmp_path_factory.mktemp("fuzz-run") / "random"
    run(RunConfig(split=None, agent="random", scenes=["FloorPlan227"], per_scene=3,
                  data_dir=str(reference_data), bootstrap_resamples=20), out=out, cache_dir=cache_dir,
        progress=False)
    return out


@pytest.mark.slow
@FUZZ
@given(data=st.data())
def test_any_mutation_of_a_run_folder_is_read_or_refused_with_one_line(small_run, data):
    name = data.draw(st.sampled_from(RUN_FILES))
    with mutated_copy(small_run, name, name == "manifest.json", data) as mutated:
        check_refusal(CliRunner().invoke(app, ["compare", str(small_run), str(mutated)]))


# -- the ablation reader (cells and sweep.json, through `ablate summary`) ------------------------
@pytest.fixture(scope="module")
def small_ablation(tiny_data, tiny_checkpoints, cache_dir, tmp_path_factory) -> Path:
    """A finished judge ablation: 1 episode per test scene of the tiny world."""
    out = tmp_path_factory.mktemp("fuzz-ablation") / "judge"
    result = CliRunner().invoke(app, [str(a) for a in (
        "ablate", "judge", "--policy", tiny_checkpoints["policy-largest"], "--judge", tiny_checkpoints["judge"],
        "--data-dir", tiny_data, "--cache-dir", cache_dir, "--train-scenes", "FloorPlan231", "--per-scene", 2,
        "--out", out)])
    assert result.exit_code == 0, result.output
    return out


@pytest.mark.slow
@FUZZ
@given(data=st.data())
def test_any_mutation_of_an_ablation_is_read_or_refused_with_one_line(small_ablation, data):
    cells = sorted(p.relative_to(small_ablation).as_posix() for p in (small_ablation / "cells").iterdir())
    name = data.draw(st.sampled_from(["sweep.json", *cells]))
    with mutated_copy(small_ablation, name, name == "sweep.json", data) as mutated:
        check_refusal(CliRunner().invoke(app, ["ablate", "summary", str(mutated)]))
