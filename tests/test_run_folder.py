"""The run-folder reader (ditaeval.evaluate.run_folder): a valid run, every kind of bad input
as a one-line error naming the file and line, unfinished runs, and the world of a run."""

from __future__ import annotations

import dataclasses
import json
import os
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from ditaeval.cli import app
from ditaeval.errors import DitaevalError
from ditaeval.evaluate.run_folder import latest_run, load_run, read_records, validate_record

EPISODES = 8


@pytest.fixture(scope="module")
def finished(tmp_path_factory, reference_data, cache_dir) -> Path:
    """A real `ditaeval run` (random agent, 8 episodes of the real FloorPlan227)."""
    from ditaeval.evaluate.runner import RunConfig, run

    out = tmp_path_factory.mktemp("run-folder") / "random-227"
    run(RunConfig(split=None, agent="random", scenes=["FloorPlan227"], per_scene=EPISODES,
                  data_dir=str(reference_data), bootstrap_resamples=20), out=out, cache_dir=cache_dir,
        progress=False)
    return out


def copy_run(source: Path, target: Path, episodes: bytes | None = None, manifest: bytes | None = None) -> Path:
    """A copy of the run folder ``source``, with other episodes.jsonl / manifest.json bytes."""
    target.mkdir(parents=True)
    for name in ("manifest.json", "episodes.jsonl", "summary.json"):
        (target / name).write_bytes((source / name).read_bytes())
    if episodes is not None:
        (target / "episodes.jsonl").write_bytes(episodes)
    if manifest is not None:
        (target / "manifest.json").write_bytes(manifest)
    return target


def one_line_error(folder: Path, **options) -> str:
    with pytest.raises(DitaevalError) as caught:
        load_run(folder, **options)
    message = str(caught.value)
    assert "\n" not in message
    return message


def lines_of(folder: Path) -> list[bytes]:
    return (folder / "episodes.jsonl").read_bytes().splitlines(keepends=True)


# -- a valid run -----------------------------------------------------------------------------------
def test_a_finished_run_reads_as_written(finished):
    run = load_run(finished)
    expected = [json.loads(line) for line in lines_of(finished)]
    assert list(run.records) == expected and len(expected) == EPISODES
    assert run.ids == list(range(EPISODES)) and run.name == "random-227"
    assert run.manifest == json.loads((finished / "manifest.json").read_text())
    assert run.checkpoints == {}  # the random agent has none
    assert run.record(3) is run.records[3]
    assert validate_record(expected[0], "here") is expected[0]
    with pytest.raises(DitaevalError, match=r"no episode 999 .* 8 episodes, ids 0..7"):
        run.record(999)


def test_checkpoints_as_recorded(finished, tmp_path):
    manifest = json.loads((finished / "manifest.json").read_text())
    manifest["checkpoints"] = {"policy": {"path": "checkpoints/dita/policy.safetensors", "sha256": "ab" * 32}}
    folder = copy_run(finished, tmp_path / "run", manifest=json.dumps(manifest).encode())
    checkpoint = load_run(folder).checkpoints["policy"]
    assert (checkpoint.path, checkpoint.sha256) == ("checkpoints/dita/policy.safetensors", "ab" * 32)


# -- bad input -------------------------------------------------------------------------------------
def _edit(line: int, **changes):
    """Replace fields of record ``line`` (1-based); a value of ... removes the field."""
    def edit(lines: list[bytes]) -> list[bytes]:
        record = json.loads(lines[line - 1])
        for name, value in changes.items():
            if value is ...:
                del record[name]
            else:
                record[name] = value
        lines[line - 1] = json.dumps(record).encode() + b"\n"
        return lines
    return edit


def _edit_step(line: int, step: int, **changes):
    def edit(lines: list[bytes]) -> list[bytes]:
        record = json.loads(lines[line - 1])
        for name, value in changes.items():
            if value is ...:
                del record["steps"][step][name]
            else:
                record["steps"][step][name] = value
        lines[line - 1] = json.dumps(record).encode() + b"\n"
        return lines
    return edit


def _replace(line: int, data: bytes):
    def edit(lines: list[bytes]) -> list[bytes]:
        lines[line - 1] = data
        return lines
    return edit


BAD_EPISODES = {
    "not UTF-8": (_replace(3, b'{"id": 2, "key": "caf\xe9"}\n'), "line 3 is not UTF-8 text"),
    "binary": (_replace(2, b"\x00\x01\x02PNG\x1a\n"), "line 2 is not valid JSON"),
    "truncated last line": (lambda lines: lines[:-1] + [lines[-1][:40]], "line 8 is cut off"),
    "not an object": (_replace(1, b"[1, 2]\n"), "line 1 is not an episode record"),
    "missing field": (_edit(4, key=...), "line 4: the episode record lacks 'key'"),
    "id as text": (_edit(1, id="0"), "'id' is \"0\", not an integer >= 0"),
    "success as 1": (_edit(2, success=1), "'success' is 1, not true or false"),
    "spl above 1": (_edit(2, spl=1.5), "'spl' is 1.5, not a number in [0, 1]"),
    "spl NaN": (_edit(2, spl=float("nan")), "'spl' is NaN"),
    "length a float": (_edit(5, length=3.0), "'length' is 3.0, not an integer >= 0"),
    "optimal length 0": (_edit(5, optimal_length=0), "'optimal_length' is 0, not an integer >= 1"),
    "ended by timeout": (_edit(6, ended_by="timeout"), "'ended_by' is \"timeout\""),
    "steps not a list": (_edit(6, steps={}), "'steps' is {}, not a list of steps"),
    "step field missing": (_edit_step(7, 0, visible=...), "line 7: the episode record step 0 lacks 'visible'"),
    "step action 6": (_edit_step(7, 0, action=6), "step 0 'action' is 6, not an action 0..5"),
    "step probability": (_edit_step(7, 0, p_lambda="high"), "step 0 'p_lambda' is \"high\""),
    "step decision": (_edit_step(7, 0, decision="guess"), "step 0 'decision' is \"guess\", not one of policy"),
    "step t": (_edit_step(7, 0, t=5), "step 0 has 't' 5"),
    "length and steps": (_edit(8, length=10_000), "'length' is 10000, its 'steps' hold"),
    "repeated id": (_edit(3, id=1), "line 3: episode id 1 follows id 1"),
}


@pytest.mark.parametrize("case", BAD_EPISODES, ids=list(BAD_EPISODES))
def test_bad_episodes_are_one_line_naming_file_and_line(finished, tmp_path, case):
    edit, message = BAD_EPISODES[case]
    folder = copy_run(finished, tmp_path / "run", episodes=b"".join(edit(lines_of(finished))))
    error = one_line_error(folder)
    assert error.startswith(str(folder / "episodes.jsonl")) and message in error, error


def _manifest(change):
    def edit(manifest: dict) -> bytes:
        change(manifest)
        return json.dumps(manifest).encode()
    return edit


BAD_MANIFESTS = {
    "not JSON": (lambda m: b'{"command": ', "not valid JSON text"),
    "binary": (lambda m: b"\xff\xfe\x00\x00", "not valid JSON text"),
    "a list": (lambda m: b"[1, 2]", "not a ditaeval run manifest (not a JSON object)"),
    "no config": (_manifest(lambda m: m.pop("config")), "lacks 'config'"),
    "episodes as text": (_manifest(lambda m: m["config"].update(episodes="8")), "'config.episodes' is \"8\""),
    "unknown world": (_manifest(lambda m: m["world"].update(kind="cloud")), "'world.kind' is \"cloud\""),
    "offline without path": (_manifest(lambda m: m["world"].pop("path")), "lacks 'world.path'"),
    "checkpoint without hash": (_manifest(lambda m: m.update(checkpoints={"policy": {"path": "p"}})),
                                "lacks 'checkpoints.policy.sha256'"),
    "checkpoint not an object": (_manifest(lambda m: m.update(checkpoints={"policy": "p"})),
                                 "'checkpoints.policy' is \"p\", not an object"),
    "no scenes": (_manifest(lambda m: m.update(scenes=[])), "'scenes' is [], not a list of scene names"),
}


@pytest.mark.parametrize("case", BAD_MANIFESTS, ids=list(BAD_MANIFESTS))
def test_bad_manifests_are_one_line_naming_the_file(finished, tmp_path, case):
    edit, message = BAD_MANIFESTS[case]
    manifest = json.loads((finished / "manifest.json").read_text())
    folder = copy_run(finished, tmp_path / "run", manifest=edit(manifest))
    error = one_line_error(folder, allow_unfinished=True)  # the viewer checks as much
    assert error.startswith(str(folder / "manifest.json")) and message in error, error


def test_missing_files_are_not_a_run_folder(finished, tmp_path):
    assert "not a run folder" in one_line_error(tmp_path / "nothing")
    folder = copy_run(finished, tmp_path / "run")
    (folder / "manifest.json").unlink()
    assert "not a run folder (needs manifest.json and episodes.jsonl" in one_line_error(folder)


# -- unfinished runs -------------------------------------------------------------------------------
def test_an_unfinished_run_is_for_the_viewer_only(finished, tmp_path):
    lines = lines_of(finished)
    half = copy_run(finished, tmp_path / "half", episodes=b"".join(lines[:3]))
    error = one_line_error(half)
    assert "3 of 8 episodes finished" in error and f"--resume --out {half}" in error
    assert load_run(half, allow_unfinished=True).ids == [0, 1, 2]

    killed = copy_run(finished, tmp_path / "killed", episodes=b"".join(lines[:3]) + lines[3][:25])
    assert "line 4 is cut off" in one_line_error(killed)
    assert load_run(killed, allow_unfinished=True).ids == [0, 1, 2]  # as `--resume` drops it
    with pytest.raises(DitaevalError, match="line 4 is cut off"):
        read_records(killed / "episodes.jsonl")
    assert len(read_records(killed / "episodes.jsonl", allow_cut_last_line=True)) == 3

    started = copy_run(finished, tmp_path / "started", episodes=b"")
    assert "holds no episode yet" in one_line_error(started, allow_unfinished=True)
    (started / "summary.json").unlink()
    assert "0 of 8 episodes finished" in one_line_error(started)


def test_more_episodes_than_planned_are_refused(finished, tmp_path):
    extra = json.loads(lines_of(finished)[-1])
    extra["id"] = EPISODES
    folder = copy_run(finished, tmp_path / "run",
                      episodes=b"".join(lines_of(finished)) + json.dumps(extra).encode() + b"\n")
    assert "holds 9 episodes, its manifest plans 8" in one_line_error(folder, allow_unfinished=True)


def test_latest_run_is_the_one_written_last(tmp_path, finished):
    with pytest.raises(DitaevalError, match="no run found"):
        latest_run(tmp_path / "runs")
    for name, stamp in (("old", 1_000_000), ("new", 2_000_000)):
        folder = copy_run(finished, tmp_path / "runs" / name)
        os.utime(folder / "episodes.jsonl", (stamp, stamp))
    assert latest_run(tmp_path / "runs").name == "new"


# -- the world of a run ----------------------------------------------------------------------------
def test_open_world_is_the_data_of_the_run(finished, reference_data, cache_dir):
    run = load_run(finished)
    world = run.open_world(cache_dir=cache_dir)
    assert world.kind == "offline" and world.root == reference_data.resolve() and run.scenes_match(world)
    assert run.open_world(reference_data, cache_dir).root == reference_data  # --data-dir: the same data


def test_a_world_of_another_version_or_data_is_refused(finished, tmp_path, cache_dir):
    from ditaeval.world.builtin import GENERATOR_VERSION

    run = load_run(finished)
    old = dataclasses.replace(run, manifest={**run.manifest, "world": {
        "kind": "builtin", "scenes": 1, "hash": "0" * 64, "world_seed": 0,
        "generator_version": GENERATOR_VERSION - 1}})
    with pytest.raises(DitaevalError, match=f"version {GENERATOR_VERSION - 1} of the built-in world, "
                                            f"this is version {GENERATOR_VERSION}; rerun `ditaeval run`"):
        old.open_world(cache_dir=cache_dir)
    gone = dataclasses.replace(run, manifest={**run.manifest, "world": {
        **run.manifest["world"], "path": str(tmp_path / "moved")}})
    with pytest.raises(DitaevalError, match="which is not there any more; pass --data-dir"):
        gone.open_world(cache_dir=cache_dir)
    content = {name: "0" * 64 for name in run.manifest["world"]["scene_content"]}
    older = {key: value for key, value in run.manifest["world"].items() if key != "scene_content"}
    for world_record in ({**run.manifest["world"], "scene_content": content},  # other frames or arrays
                         {**older, "hash": "0" * 64}):  # a manifest without content hashes: other files
        other = dataclasses.replace(run, manifest={**run.manifest, "world": world_record})
        with pytest.raises(DitaevalError, match=re.escape(f"differ from those {finished} was made on")) as caught:
            other.open_world(cache_dir=cache_dir)
        assert "\n" not in str(caught.value)
        world = other.open_world(cache_dir=cache_dir, check_scenes=False)  # the viewer: it warns later
        assert not other.scenes_match(world)
    assert dataclasses.replace(run, manifest={**run.manifest, "world": older}).scenes_match(world)


# -- through the command line ----------------------------------------------------------------------
def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def test_commands_refuse_bad_run_folders_with_one_line(finished, tmp_path, cache_dir):
    killed = copy_run(finished, tmp_path / "killed", episodes=b"".join(lines_of(finished)[:-1]) + b'{"id": 7')
    for args in (["report", killed, "--out", tmp_path / "report"], ["compare", finished, killed],
                 ["failures", killed, "--cache-dir", cache_dir]):
        result = invoke(*args)
        assert result.exit_code == 2, result.output
        assert result.stderr.strip() == (f"error: {killed / 'episodes.jsonl'}: line 8 is cut off (no newline "
                                         f"at its end): the run was interrupted; finish it with `ditaeval run "
                                         f"... --resume --out {killed}`")
    manifest = json.loads((finished / "manifest.json").read_text())
    manifest["world"]["scene_content"] = {name: "0" * 64 for name in manifest["world"]["scene_content"]}
    other = copy_run(finished, tmp_path / "other", manifest=json.dumps(manifest).encode())
    result = invoke("failures", other, "--cache-dir", cache_dir)
    assert result.exit_code == 2 and "differ from those" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not (other / "failures.md").exists()


def test_the_viewer_shows_an_unfinished_run(finished, tmp_path, cache_dir):
    killed = copy_run(finished, tmp_path / "runs" / "killed",
                      episodes=b"".join(lines_of(finished)[:2]) + b'{"id": 2, "ke')
    out = tmp_path / "episode.html"
    result = invoke("view", "episode", 1, "--run", killed, "--export-html", out, "--cache-dir", cache_dir)
    assert result.exit_code == 0, result.output
    assert out.read_text().startswith("<!doctype html>")
    result = invoke("view", "episode", 2, "--run", killed, "--export-html", out, "--cache-dir", cache_dir)
    assert result.exit_code == 2 and "no episode 2" in result.stderr and "ids 0..1" in result.stderr


# -- the data a run was made on ---------------------------------------------------------------------
@pytest.mark.slow
def test_the_scene_content_hash_covers_frame_features_and_cached_arrays(tiny_data, tmp_path):
    """Frame features edited in the hdf5, or a cached array edited in place, change a scene's
    content hash; the hash of its JSON source files does not see either."""
    import shutil

    import h5py
    import numpy as np

    from ditaeval.world.source import World

    data = tmp_path / "data"
    shutil.copytree(tiny_data, data, symlinks=True)  # the JSON files stay links; the features are copied
    cache = tmp_path / "cache"
    before = World.open(data, cache).describe(["FloorPlan227"])
    features = data / "FloorPlan227" / "frame_features.hdf5"
    with h5py.File(features, "r+") as handle:
        key = sorted(handle.keys())[0]
        handle[key][...] = np.asarray(handle[key]) + 1.0
    edited = World.open(data, cache).describe(["FloorPlan227"])
    assert edited["hash"] == before["hash"]  # the JSON files are the same
    assert edited["scene_content"] != before["scene_content"]
    (array,) = (cache / "scenes").glob("FloorPlan227-*-frames-*.npy")
    rows = np.load(array, mmap_mode="r+")
    rows[0, 0] += 1.0  # the kept array changed in place: same name, same size
    rows.flush()
    del rows
    assert World.open(data, cache).describe(["FloorPlan227"])["scene_content"] != edited["scene_content"]


def other_data_run(finished: Path, target: Path) -> Path:
    """A copy of ``finished`` whose manifest records another content for its scene."""
    manifest = json.loads((finished / "manifest.json").read_text())
    manifest["world"]["scene_content"] = {name: "0" * 64 for name in manifest["world"]["scene_content"]}
    return copy_run(finished, target, manifest=json.dumps(manifest).encode())


def test_compare_and_table_refuse_runs_on_other_data(finished, tmp_path):
    other = other_data_run(finished, tmp_path / "other")
    for args in (["compare", finished, other], ["table", finished, other, "--against", finished],
                 ["table", "--method", f"A={finished}", "--method", f"B={other}"]):
        result = invoke(*args)
        assert result.exit_code == 2, result.output
        error = result.stderr.strip()
        assert len(error.splitlines()) == 1 and "other data" in error and "FloorPlan227" in error, error


def test_table_says_when_a_row_is_paired_on_fewer_episodes(finished, tmp_path, reference_data, cache_dir):
    from ditaeval.evaluate.runner import RunConfig, run

    fewer = tmp_path / "fewer"
    run(RunConfig(split=None, agent="random", scenes=["FloorPlan227"], per_scene=EPISODES // 2,
                  data_dir=str(reference_data), bootstrap_resamples=20), out=fewer, cache_dir=cache_dir,
        progress=False)
    out = tmp_path / "table.md"
    result = invoke("table", finished, fewer, "--against", finished, "--out", out)
    assert result.exit_code == 0, result.output
    note = (f"paired on the {EPISODES // 2} episodes it shares with the reference (it ran {EPISODES // 2}, "
            f"the reference {EPISODES})")
    assert note in " ".join(result.output.split()) and note in out.read_text()
    assert json.loads(out.with_suffix(".json").read_text())["rows"][1]["paired_n"] == EPISODES // 2
    alone = invoke("table", finished, "--against", finished)
    assert alone.exit_code == 0 and "Note:" not in alone.output


def test_a_summary_that_is_not_of_the_runs_episodes_is_refused(finished, tmp_path):
    summary = json.loads((finished / "summary.json").read_text())
    for edit, fragment in ((lambda s: s["all"].update(sr="yes"), "'all.sr' is \"yes\""),
                           (lambda s: s["all"].update(successes=s["all"]["successes"] + 1), "successes"),
                           (lambda s: s.pop("L>=5"), "lacks 'L>=5'")):
        changed = json.loads(json.dumps(summary))
        edit(changed)
        folder = copy_run(finished, tmp_path / f"run-{len(list(tmp_path.iterdir()))}")
        (folder / "summary.json").write_text(json.dumps(changed))
        result = invoke("table", folder)
        assert result.exit_code == 2 and fragment in result.stderr, result.output
        assert len(result.stderr.strip().splitlines()) == 1
