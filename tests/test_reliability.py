"""Bad input and faults through the command line: each is exit code 2, one line on stderr,
no traceback, and nothing written or lost that was not before."""

from __future__ import annotations

import fcntl
import json
import shutil
import socket
import struct
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_checks import one_line_error, processes_with
from typer.testing import CliRunner

from ditaeval.agents.checkpoints import HEADER_KEY, _metadata_sha256, read_checkpoint, tensors_sha256
from ditaeval.agents.judge.checkpoint import save_judge
from ditaeval.agents.judge.network import Judge, JudgeConfig
from ditaeval.agents.judge.training import judge_update
from ditaeval.cli import app
from ditaeval.errors import DitaevalError
from ditaeval.evaluate import runner as runner_module
from ditaeval.io import LOCK_FILE, dumps_json, exclusive_folder
from ditaeval.world.cache import cache_path, load_scene
from ditaeval.world.episodes import sample_episodes
from ditaeval.world.offline import parse_scene, source_hash
from ditaeval.world.source import World


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def run_args(data: Path, out: Path, cache_dir: Path, *extra) -> list:
    return ["run", "--split", "test", "--agent", "random", "--data-dir", data, "--per-scene", 4,
            "--out", out, "--cache-dir", cache_dir, *extra]


@pytest.fixture(scope="module")
def finished(tmp_path_factory, reference_data, cache_dir) -> Path:
    """A finished run of 4 episodes (random agent, the real FloorPlan227)."""
    out = tmp_path_factory.mktemp("reliability") / "random-227"
    assert invoke(*run_args(reference_data, out, cache_dir)).exit_code == 0
    return out


def copy_scene_data(reference_data: Path, target: Path) -> Path:
    """A writable copy of the reference data (a thor_v1_offline_data folder)."""
    shutil.copytree(reference_data, target)
    return target


# -- 1. NaN models -------------------------------------------------------------------------------
def nan_judge_file(tmp_path: Path, tiny_checkpoints) -> Path:
    """A judge checkpoint whose checksums are right but whose output bias is NaN (as a
    diverged training would have written it before weights were checked)."""
    from safetensors.torch import save

    tensors, metadata = read_checkpoint(tiny_checkpoints["judge"])
    tensors["final.bias"] = torch.full_like(tensors["final.bias"], float("nan"))
    metadata["tensors_sha256"] = tensors_sha256(tensors)
    metadata["metadata_sha256"] = _metadata_sha256(metadata)
    path = tmp_path / "nan-judge.safetensors"
    path.write_bytes(save(tensors, metadata={HEADER_KEY: dumps_json(metadata)}))
    return path


def test_a_nan_checkpoint_is_refused_written_loaded_and_run(tmp_path, tiny_checkpoints, tiny_data,
                                                             cache_dir):
    judge = Judge(JudgeConfig(embed_dim=16, frame_dim=8))
    with torch.no_grad():
        judge.final.weight[0, 0] = float("inf")
    with pytest.raises(DitaevalError, match="tensor final.weight holds NaN or infinite values"):
        save_judge(tmp_path / "never.safetensors", judge, np.zeros((101, 16), np.float32), "largest")
    assert not (tmp_path / "never.safetensors").exists()
    bad = nan_judge_file(tmp_path, tiny_checkpoints)
    one_line_error(invoke("checkpoints", "inspect", bad), "final.bias holds NaN")
    out = tmp_path / "run"
    one_line_error(invoke("run", "--split", "test", "--agent", "dita", "--data-dir", tiny_data,
                          "--policy", tiny_checkpoints["policy-largest"], "--judge", bad,
                          "--per-scene", 2, "--out", out, "--cache-dir", cache_dir), "final.bias holds NaN")
    assert not out.exists()


def test_an_imported_dat_with_nan_weights_is_refused(tmp_path):
    source = tmp_path / "judge.dat"
    torch.save({"expand1.weight": torch.full((32, 5), float("nan"))}, source)
    out = tmp_path / "judge.safetensors"
    one_line_error(invoke("checkpoints", "import", source, "--from", "judge", "--out", out),
                   "expand1.weight holds NaN")
    assert not out.exists()


@pytest.mark.parametrize("args", [
    ["train", "--agent", "dita", "--preset", "smoke", "--focal-gamma", "nan"],
    ["train", "--focal-gamma", "inf"],
    ["ablate", "gamma", "--learning-rate", "nan"],
    ["ablate", "gamma", "--learning-rate", "-1"],
], ids=["focal-gamma nan", "focal-gamma inf", "learning-rate nan", "learning-rate -1"])
def test_non_finite_training_options_are_usage_errors(tmp_path, args):
    one_line_error(invoke(*args, "--out", tmp_path / "out"), f"Invalid value for '{args[-2]}'")
    assert not (tmp_path / "out").exists()


def test_a_judge_update_stops_at_a_nan_loss_keeping_its_weights():
    torch.manual_seed(0)
    judge = Judge(JudgeConfig(embed_dim=4, frame_dim=3))
    optimizer = torch.optim.Adam(judge.parameters(), lr=1e-3)
    before = {name: value.clone() for name, value in judge.state_dict().items()}
    inputs = np.full((8, 5 + 4 + 3 + 1), np.nan, dtype=np.float32)
    with pytest.raises(DitaevalError, match="the judge's focal_loss is NaN or infinite"):
        judge_update(judge, optimizer, inputs, np.zeros(8, dtype=np.int64), gamma=0.7)
    for name, value in judge.state_dict().items():
        torch.testing.assert_close(value, before[name], rtol=0, atol=0)
    endless = torch.optim.SGD(judge.parameters(), lr=float("inf"))
    with pytest.raises(DitaevalError, match="the judge's weight .* is NaN or infinite"):
        judge_update(judge, endless, np.ones_like(inputs), np.zeros(8, dtype=np.int64), gamma=0.7)


@pytest.mark.slow
def test_training_stops_at_the_first_nan_keeping_the_last_good_state(reference_data, cache_dir, tmp_path,
                                                                       monkeypatch):
    from ditaeval.agents.mjolnir.checkpoint import load_policy
    from ditaeval.train import trainer as trainer_module
    from ditaeval.train.config import SMOKE
    from ditaeval.train.state import TrainOptions

    learners = []
    real_build_learner = trainer_module.build_learner
    monkeypatch.setattr(trainer_module, "build_learner",
                        lambda *args: learners.append(real_build_learner(*args)) or learners[-1])
    saved: dict[str, bytes] = {}

    def diverge_after_the_first_validation(event: dict) -> None:
        if "validation" in event and not saved:  # its checkpoint and resume.pt are written
            saved.update(snapshot(out))
            with torch.no_grad():
                next(learners[0].policy.parameters()).view(-1)[0] = float("nan")

    out = tmp_path / "train"
    options = TrainOptions(agent="mjolnir-o", config=SMOKE.with_overrides(val_interval_episodes=8), out=out,
                           data_dir=reference_data,
                           cache_dir=cache_dir, train_scenes=["FloorPlan227"], val_scenes=["FloorPlan227"])
    with pytest.raises(DitaevalError, match=r"training stopped: the policy's (weight )?[\w.]+ is NaN or infinite"):
        trainer_module.train(options, diverge_after_the_first_validation)
    after = snapshot(out)
    for name in ("policy.safetensors", "resume.pt"):  # the last good state, kept as it was
        assert after[name] == saved[name]
    load_policy(out / "policy.safetensors")


# -- 2. one writer per run folder ----------------------------------------------------------------
@pytest.mark.slow
def test_a_second_writer_of_a_run_folder_is_refused(finished, tmp_path, reference_data, cache_dir):
    out = tmp_path / "busy"
    args = run_args(reference_data, out, cache_dir)
    with exclusive_folder(out, "run"):  # another `ditaeval run` holds it (flock: per open file)
        one_line_error(invoke(*args), "another ditaeval process is writing this run now")
        assert [p.name for p in out.iterdir()] == [LOCK_FILE]
    assert invoke(*args).exit_code == 0  # released: the folder is usable
    before = snapshot(finished)
    with exclusive_folder(finished, "run"):
        one_line_error(invoke(*run_args(reference_data, finished, cache_dir, "--resume")),
                       "another ditaeval process")
    assert snapshot(finished) == before


def test_the_lock_is_released_when_its_process_dies(tmp_path):
    folder = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; from ditaeval.io import exclusive_folder\n"
        f"with exclusive_folder({str(folder)!r}, 'run'):\n    print('held', flush=True); time.sleep(60)")],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(DitaevalError, match="another ditaeval process"), exclusive_folder(folder, "run"):
            pass
    finally:
        holder.kill()
        holder.wait()
    with exclusive_folder(folder, "run"):  # the OS released the killed holder's lock
        with open(folder / LOCK_FILE) as handle, pytest.raises(BlockingIOError):
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)


# -- 3. bounded work -----------------------------------------------------------------------------
def test_unbounded_runs_are_refused_at_once(tmp_path, reference_data, cache_dir, monkeypatch):
    one_line_error(invoke("run", "--per-scene", 1_000_000_000, "--out", tmp_path / "a"),
                   "Invalid value for '--per-scene'", "10000")  # while parsing: nothing loaded
    monkeypatch.setattr(runner_module, "MAX_EPISODES", 10)
    one_line_error(invoke("run", "--split", "test", "--agent", "random", "--data-dir", reference_data,
                          "--per-scene", 11, "--out", tmp_path / "b", "--cache-dir", cache_dir),
                   "more than 10 episodes for one run")
    one_line_error(invoke("ablate", "threshold", "--values", "0:1000:0.001", "--out", tmp_path / "c"),
                   "a sweep takes at most")
    assert not any(tmp_path.iterdir())


# -- 4. episode records --------------------------------------------------------------------------
def _edited(finished: Path, target: Path, episodes: bytes) -> Path:
    shutil.copytree(finished, target)
    (target / "episodes.jsonl").write_bytes(episodes)
    return target


@pytest.mark.slow
@pytest.mark.parametrize("change", [
    {"success": "yes"}, {"spl": 5.0}, {"spl": float("nan")}, {"max_steps": 1},
], ids=["success yes", "spl 5", "spl NaN", "length beyond max_steps"])
def test_bad_records_are_refused_by_every_reader(finished, tmp_path, reference_data, cache_dir, change):
    lines = (finished / "episodes.jsonl").read_bytes().splitlines(keepends=True)
    record = json.loads(lines[1])
    record.update(change)
    folder = _edited(finished, tmp_path / "bad", b"".join([lines[0], json.dumps(record).encode() + b"\n",
                                                           *lines[2:]]))
    before = snapshot(folder)
    where = f"{folder / 'episodes.jsonl'}: line 2"
    for args in (["compare", finished, folder], ["report", folder, "--out", tmp_path / "report"],
                 ["failures", folder, "--cache-dir", cache_dir],
                 ["view", "episode", 0, "--run", folder, "--export-html", tmp_path / "x.html"],
                 run_args(reference_data, folder, cache_dir, "--resume")):
        one_line_error(invoke(*args), where)
    assert snapshot(folder) == before
    assert not (tmp_path / "report").exists() and not (tmp_path / "x.html").exists()


def test_a_binary_episodes_file_is_one_line_for_every_reader(finished, tmp_path, reference_data, cache_dir):
    folder = _edited(finished, tmp_path / "binary", bytes(range(256)) * 4)
    for args in (["compare", finished, folder], ["report", folder, "--out", tmp_path / "report"],
                 ["failures", folder, "--cache-dir", cache_dir],
                 ["view", "episode", 0, "--run", folder, "--export-html", tmp_path / "x.html"],
                 run_args(reference_data, folder, cache_dir, "--resume")):
        one_line_error(invoke(*args), str(folder / "episodes.jsonl"), "not UTF-8")


# -- 5. tracebacks in the readers ----------------------------------------------------------------
def _rewrite(path: Path, change) -> None:
    document = json.loads(path.read_text())
    change(document)
    path.write_text(json.dumps(document))


@pytest.mark.slow
def test_a_non_finite_box_is_one_line(reference_data, tmp_path, cache_dir):
    data = copy_scene_data(reference_data, tmp_path / "data")
    boxes = data / "FloorPlan227" / "objects_bb.json"
    commands = (["world", "info", "--data-dir", data, "--scene", "FloorPlan227"],
                ["episodes", "--split", "test", "--data-dir", data],
                ["run", "--split", "test", "--agent", "random", "--data-dir", data, "--out", tmp_path / "r"])
    for value, checked in ((float("nan"), commands), (float("inf"), commands[:1])):
        def poison(document, value=value):
            by_type = next(iter(document.values()))
            by_type[next(iter(by_type))][0] = value
        _rewrite(boxes, poison)
        for args in checked:
            one_line_error(invoke(*args, "--cache-dir", cache_dir), str(boxes), "finite numbers")
    assert not (tmp_path / "r").exists()


def test_a_deeply_nested_graph_is_one_line(reference_data, tmp_path, cache_dir):
    data = copy_scene_data(reference_data, tmp_path / "data")
    graph = data / "FloorPlan227" / "graph.json"
    graph.write_text("[" * 100_000 + "]" * 100_000)
    one_line_error(invoke("world", "info", "--data-dir", data, "--scene", "FloorPlan227", "--cache-dir",
                          cache_dir), str(graph), "nested too deeply")


@pytest.mark.slow
def test_a_cache_file_of_wrong_shapes_is_parsed_again(reference_data, tmp_path):
    folder = reference_data / "FloorPlan227"
    path = cache_path(tmp_path, folder, source_hash(folder))
    expected = load_scene(folder, tmp_path)  # parses and writes the cache file
    with np.load(path) as data:
        arrays = dict(data)
    arrays["next_state"] = arrays["next_state"][:, :3]
    arrays["state_grid"] = np.full_like(arrays["state_grid"], 10**6)  # indices past the grid
    np.savez(path, **arrays)
    scene = load_scene(folder, tmp_path)
    assert np.array_equal(scene.next_state, expected.next_state)
    assert np.array_equal(scene.state_grid, expected.state_grid)
    with np.load(path) as data:  # and the cache file was rewritten
        assert data["next_state"].shape == expected.next_state.shape


def _features(data: Path, rows) -> Path:
    import h5py

    keys = parse_scene(data / "FloorPlan227").state_keys
    path = data / "FloorPlan227" / "frame_features.hdf5"
    with h5py.File(path, "w") as handle:
        for index, key in enumerate(keys):
            handle[key] = rows(index)
    return path


@pytest.mark.slow
def test_frame_features_of_different_widths_are_one_line(reference_data, tmp_path):
    data = copy_scene_data(reference_data, tmp_path / "data")
    path = _features(data, lambda index: np.ones(8 if index else 6, dtype=np.float32))
    # Every row is read and checked when the scene loads, before a run writes anything.
    with pytest.raises(DitaevalError, match=r"state .* has 8 features, the first state 6; every state") as error:
        World.open(data, tmp_path / "cache").load("FloorPlan227")
    assert str(error.value).startswith(str(path)) and "\n" not in str(error.value)
    assert not list((tmp_path / "cache").rglob("*frames*.npy"))  # nothing half-made kept


def test_the_viewer_refuses_bad_ports_and_warns_of_other_hosts(finished, tmp_path):
    for port in ("-1", "65536"):
        one_line_error(invoke("view", "episode", 0, "--run", finished, f"--port={port}"),
                       "Invalid value for '--port'")
    from ditaeval.viewer.app import is_loopback, start_server

    with socket.socket() as taken:
        try:
            taken.bind(("127.0.0.1", 65535))
        except OSError:
            pass  # busy already
        with pytest.raises(DitaevalError, match="no free port from --port up to 65535"):
            start_server("127.0.0.1", 65535, "test")
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and not is_loopback("0.0.0.0")


# -- 6. silent acceptance ------------------------------------------------------------------------
@pytest.mark.parametrize("value", ["nan", "inf", "-1", "2.5"])
def test_a_threshold_out_of_range_is_a_usage_error(tmp_path, value):
    one_line_error(invoke("run", f"--threshold={value}", "--out", tmp_path / "run"),
                   "Invalid value for '--threshold'")
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_a_grid_point_at_infinity_is_one_line(reference_data, tmp_path, cache_dir):
    data = copy_scene_data(reference_data, tmp_path / "data")
    grid = data / "FloorPlan227" / "grid.json"
    _rewrite(grid, lambda points: points[0].update(y=float("inf")))
    one_line_error(invoke("world", "info", "--data-dir", data, "--scene", "FloorPlan227", "--cache-dir",
                          cache_dir), str(grid), "is not finite")


@pytest.mark.slow
def test_frame_features_of_nans_are_refused_on_load(reference_data, tmp_path, cache_dir):
    data = copy_scene_data(reference_data, tmp_path / "data")
    path = _features(data, lambda index: np.full(8, np.nan, dtype=np.float32))
    one_line_error(invoke("world", "info", "--data-dir", data, "--scene", "FloorPlan227", "--cache-dir",
                          cache_dir), str(path), "hold NaN or infinite values")


@pytest.mark.slow
def test_failures_on_other_data_is_refused(finished, reference_data, tmp_path, cache_dir):
    data = copy_scene_data(reference_data, tmp_path / "data")
    visible = data / "FloorPlan227" / "visible_object_map.json"
    _rewrite(visible, lambda document: document[next(iter(document))].pop())  # one goal state fewer
    before = snapshot(finished)
    one_line_error(invoke("failures", finished, "--data-dir", data, "--cache-dir", cache_dir),
                   "differ from those")
    assert snapshot(finished) == before


# -- 7. seeds ------------------------------------------------------------------------------------
@pytest.mark.parametrize("args", [["run", f"--seed={2**32}"], ["run", "--seed=-1"], ["episodes", f"--seed={2**32}"],
                                  ["run", f"--world-seed={2**32}"], ["train", f"--seed={2**40}"]])
def test_seeds_beyond_32_bits_are_refused(tmp_path, args):
    out = ["--out", tmp_path / "o"] if args[0] != "episodes" else []
    one_line_error(invoke(*args, *out), f"Invalid value for '{args[1].split('=')[0]}'")
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
def test_seeds_never_alias(reference_data, cache_dir):
    world = World.open(reference_data, cache_dir)
    assert sample_episodes(world, ["FloorPlan227"], 3, 2**32 - 1) != sample_episodes(world, ["FloorPlan227"], 3, 0)
    for seed in (2**32, -1):
        with pytest.raises(DitaevalError, match="does not fit in 32 bits"):
            sample_episodes(world, ["FloorPlan227"], 3, seed)
    with pytest.raises(DitaevalError, match="--world-seed 4294967296 does not fit"):
        World.open(None, cache_dir, 2**32)


# -- 8. original .dat ----------------------------------------------------------------------------
def test_a_dat_failing_its_zip_crc_is_refused(tmp_path):
    source = tmp_path / "judge.dat"
    torch.save({"expand1.weight": torch.ones(32, 5)}, source)
    with zipfile.ZipFile(source) as archive:
        member = next(info for info in archive.infolist() if info.filename.endswith("/data/0"))
    raw = bytearray(source.read_bytes())
    header = member.header_offset  # the local header: 30 bytes, then its name and extra field
    name_length, extra_length = struct.unpack("<HH", raw[header + 26:header + 30])
    raw[header + 30 + name_length + extra_length + 7] ^= 0x40  # a bit of a weight: torch.load would load it
    source.write_bytes(bytes(raw))
    out = tmp_path / "judge.safetensors"
    one_line_error(invoke("checkpoints", "import", source, "--from", "judge", "--out", out),
                   "fails its zip CRC check")
    assert not out.exists()


# -- 9. a training killed before its first resume state ------------------------------------------
def test_a_training_killed_before_its_first_state_can_be_started_over(tmp_path):
    from ditaeval.train.config import preset
    from ditaeval.train.state import TrainOptions
    from ditaeval.train.trainer import _check_out_folder

    out = tmp_path / "train"
    (out / "logs").mkdir(parents=True)
    (out / "logs" / "train.jsonl").write_text('{"update": 1}\n')
    options = TrainOptions(agent="mjolnir-o", config=preset("smoke"), out=out)
    _check_out_folder(options)  # a plain rerun starts it over
    one_line_error(invoke("train", "--agent", "mjolnir-o", "--preset", "smoke", "--out", out, "--resume"),
                   "resume.pt missing", "train again without --resume")
    (out / "notes.txt").write_text("mine")  # not a training's: refused as before
    with pytest.raises(DitaevalError, match="already holds files"):
        _check_out_folder(options)


# -- 10. argument-parse errors -------------------------------------------------------------------
@pytest.mark.parametrize("args", [["run", "--bogus"], ["nope"], ["run", "--per-scene", "x"],
                                  ["view", "episode"], ["world", "info", "--scene"]])
def test_usage_errors_are_one_line(args):
    one_line_error(invoke(*args))


@pytest.mark.slow
def test_usage_errors_of_the_console_script_are_one_line_before_heavy_imports():
    result = subprocess.run([sys.executable, "-m", "ditaeval.cli", "run", "--split", "nope"],
                            capture_output=True, text=True)
    assert result.returncode == 2 and result.stderr.strip() == (
        "error: unknown split 'nope': use one of train, test, val")
    result = subprocess.run([sys.executable, "-m", "ditaeval.cli", "run", "--threshold", "nan"],
                            capture_output=True, text=True)
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1
    for args in (["run", "--split", "nope"], ["run", "--agent", "nope"], ["run", "--seed", "-5"]):
        probe = ("import sys\nfrom ditaeval.cli import main\nsys.argv = ['ditaeval', *sys.argv[1:]]\n"
                 "try:\n    main()\nexcept SystemExit:\n    pass\nprint('torch' in sys.modules)")
        imported = subprocess.run([sys.executable, "-c", probe, *args], capture_output=True, text=True).stdout
        assert imported.strip() == "False", args  # torch (seconds to import) is not loaded to refuse them


# -- output paths: no writer destroys what is there ----------------------------------------------
def _writers(finished: Path, target: Path) -> dict[str, list]:
    """Every command that writes a file the user names, writing ``target``."""
    return {
        "compare --out": ["compare", finished, finished, "--out", target],
        "table --out": ["table", finished, "--out", target],
        "view --export-html": ["view", "episode", 0, "--run", finished, "--export-html", target],
        "checkpoints calibrate-servo --out": ["checkpoints", "calibrate-servo", "--out", target],
        "checkpoints import --out": ["checkpoints", "import", finished / "absent.dat", "--from", "judge",
                                     "--out", target],
    }


@pytest.mark.parametrize("writer", ["compare --out", "table --out", "view --export-html",
                                    "checkpoints calibrate-servo --out", "checkpoints import --out"])
def test_no_writer_replaces_a_folder_fifo_or_link(finished, tmp_path, writer):
    import os

    fifo, folder, link = tmp_path / "fifo", tmp_path / "folder", tmp_path / "link"
    os.mkfifo(fifo)
    folder.mkdir()
    (tmp_path / "kept.txt").write_text("kept")
    link.symlink_to(tmp_path / "kept.txt")
    for target, kind in ((fifo, "a device, FIFO or socket"), (folder, "a folder"), (link, "a link")):
        one_line_error(invoke(*_writers(finished, target)[writer]), str(target), kind)
    assert fifo.is_fifo() and folder.is_dir() and link.is_symlink()
    assert (tmp_path / "kept.txt").read_text() == "kept"


@pytest.mark.parametrize("writer", ["compare --out", "table --out", "view --export-html",
                                    "checkpoints calibrate-servo --out", "checkpoints import --out"])
def test_no_writer_writes_into_a_run_folder(finished, tmp_path, writer):
    run = tmp_path / "run"
    shutil.copytree(finished, run)
    before = snapshot(run)
    for name in ("episodes.jsonl", "manifest.md", "new.md"):  # a run's file, a name beside one, a new one
        one_line_error(invoke(*_writers(run, run / name)[writer]), "is a run folder", "write the file elsewhere")
    assert snapshot(run) == before


def test_no_folder_writer_writes_into_another_commands_folder(finished, tmp_path, reference_data, cache_dir):
    """A run, an ablation, a sweep or a seed summary written into a folder of another kind
    would mix with its files: one line, nothing written."""
    run, training, ablation = tmp_path / "run", tmp_path / "training", tmp_path / "ablation"
    shutil.copytree(finished, run)
    for folder, marker in ((training, "training.json"), (ablation, "sweep.json")):
        folder.mkdir()
        (folder / marker).write_text("{}")
    before = {folder: snapshot(folder) for folder in (run, training, ablation)}
    data = ["--data-dir", reference_data, "--cache-dir", cache_dir]
    for args, refusal in (
            (run_args(reference_data, training, cache_dir), f"--out {training}: is a training folder"),
            (run_args(reference_data, ablation, cache_dir), "is a sweep or ablation folder"),
            (["ablate", "threshold", *data, "--out", run], f"--out {run}: is a run folder"),
            (["ablate", "judge", *data, "--out", training], "is a training folder"),
            (["sweep", "train", "--seeds", "0", *data, "--out", run], "is a run folder"),
            (["ablate", "summary", ablation, "--out", run], "is a run folder"),
            (["ablate", "summary", ablation, "--out", ablation], "is a sweep or ablation folder")):
        result = invoke(*args)
        assert result.exit_code == 2 and refusal in " ".join(result.output.split()), (args, result.output)
        assert "Traceback" not in result.output
    assert {folder: snapshot(folder) for folder in (run, training, ablation)} == before


def test_report_refuses_a_run_folder_as_its_folder(finished, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(finished, run)
    before = snapshot(run)
    one_line_error(invoke("report", run, "--out", run), "is a run folder")
    one_line_error(invoke("report", run, "--out", run / "summary.json"), "is not a folder")
    assert snapshot(run) == before


def test_table_json_beside_the_markdown_never_lands_on_a_run_file(finished, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(finished, run)
    before = snapshot(run)
    one_line_error(invoke("table", run, "--out", run / "manifest.md"), "is a run folder")
    one_line_error(invoke("table", run, "--out", tmp_path / "t.json"), "must not end in .json")
    assert snapshot(run) == before and not (tmp_path / "t.json").exists()


# -- no process outlives its command ---------------------------------------------------------------
def _kill_once_its_workers_run(args: list[str], tmp_path: Path, workers: int) -> None:
    """Start ``ditaeval ARGS``, SIGKILL it once ``workers`` processes of its own run, and
    check that none of them survives it."""
    import os
    import signal
    import time

    mark = f"DITAEVAL_TEST_PARENT={tmp_path}"
    parent = subprocess.Popen([sys.executable, "-m", "ditaeval.cli", *args], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, env={**os.environ, "OMP_NUM_THREADS": "1",
                                                              "DITAEVAL_TEST_PARENT": str(tmp_path)})
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and parent.poll() is None:
        if len([pid for pid in processes_with(mark) if pid != parent.pid]) >= workers:
            break
        time.sleep(0.05)
    children = [pid for pid in processes_with(mark) if pid != parent.pid]
    assert len(children) >= workers and parent.poll() is None, "the command ended before its workers ran"
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 30
    while processes_with(mark) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not processes_with(mark), "a worker process outlived its killed command"


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="reads /proc")
def test_a_killed_world_build_takes_its_build_workers_with_it(tmp_path):
    _kill_once_its_workers_run(["world", "build", "--scenes", "FloorPlan1,FloorPlan2,FloorPlan3,FloorPlan4",
                                "--jobs", "2", "--cache-dir", str(tmp_path / "cache")], tmp_path, workers=2)


@pytest.mark.slow
@pytest.mark.skipif(sys.platform != "linux", reason="reads /proc")
def test_a_killed_training_on_two_processes_takes_its_ranks_with_it(tmp_path, reference_data, cache_dir):
    _kill_once_its_workers_run(["train", "--agent", "mjolnir-o", "--preset", "smoke", "--episodes", "100000",
                                "--data-dir", str(reference_data), "--cache-dir", str(cache_dir),
                                "--train-scenes", "FloorPlan227", "--val-scenes", "FloorPlan227",
                                "--nproc", "2", "--out", str(tmp_path / "train")], tmp_path, workers=2)
