"""Sweeps on Ray (``--engine ray``): the same files as the local engine, resumable, and a
failing cell reported while the others finish. Skipped only where the ``ray`` extra is
not installed (``.ci/run`` installs it)."""

from __future__ import annotations

import json
import sys

import pytest
from cli_checks import one_line_error
from typer.testing import CliRunner

from ditaeval.cli import app
from ditaeval.errors import DitaevalError
from ditaeval.evaluate import engines
from ditaeval.evaluate.cells import Cell, CellStore, run_cells
from ditaeval.evaluate.engines import Engine
from ditaeval.io import read_jsonl

ray = pytest.importorskip("ray", reason='the ray extra is not installed (pip install -e ".[ray]")')

SWEEP_FILES = ("threshold.csv", "threshold.md", "threshold.json", "threshold.png", "sweep.json")


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def ray_instance():
    """One local Ray instance with 2 CPUs for the module (started once: ~seconds)."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    # The workers cannot import this test module: ship its functions by value.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield
    ray.shutdown()


def _threshold_sweep(out, tiny_data, tiny_checkpoints, cache_dir, *engine):
    return invoke("ablate", "threshold", "--values", "1.0,1.5", "--policy", tiny_checkpoints["policy-largest"],
                  "--judge", tiny_checkpoints["judge"], "--data-dir", tiny_data, "--cache-dir", cache_dir,
                  "--per-scene", 2, "--seed", 1, "--out", out, *engine)


@pytest.mark.slow
@pytest.mark.xdist_group("ray")  # one Ray instance
def test_ray_sweep_files_equal_the_local_ones_and_resume(ray_instance, tmp_path, tiny_data,
                                                         tiny_checkpoints, cache_dir):
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    assert _threshold_sweep(local, tiny_data, tiny_checkpoints, cache_dir).exit_code == 0
    result = _threshold_sweep(on_ray, tiny_data, tiny_checkpoints, cache_dir, "--engine", "ray")
    assert result.exit_code == 0, result.output
    for name in SWEEP_FILES:
        assert (on_ray / name).read_bytes() == (local / name).read_bytes(), name
    cells = sorted(p.name for p in (local / "cells").iterdir())
    assert cells == sorted(p.name for p in (on_ray / "cells").iterdir()) and len(cells) == 4
    for name in cells:
        assert (on_ray / "cells" / name).read_bytes() == (local / "cells" / name).read_bytes()
    # An interrupted sweep: one cell lost. The rerun computes it alone (the others keep
    # their files untouched) and the tables come out the same.
    (on_ray / "cells" / "val-threshold=1.0.jsonl").unlink()
    kept = {p.name: p.stat().st_mtime_ns for p in (on_ray / "cells").iterdir()}
    assert _threshold_sweep(on_ray, tiny_data, tiny_checkpoints, cache_dir, "--engine", "ray").exit_code == 0
    assert {p.name: p.stat().st_mtime_ns for p in (on_ray / "cells").iterdir() if p.name in kept} == kept
    for name in SWEEP_FILES:
        assert (on_ray / name).read_bytes() == (local / name).read_bytes(), name


def _fails_on_b(cell: Cell, on_record):
    if cell.name == "b":
        raise ValueError("cell b cannot be evaluated")
    return [{"cell": cell.name, "value": cell.settings["value"]}]


@pytest.mark.slow
@pytest.mark.xdist_group("ray")  # one Ray instance
def test_a_failing_cell_is_reported_and_the_others_are_saved(ray_instance, tmp_path):
    store = CellStore(tmp_path, {"sweep": "synthetic"}, reader=read_jsonl, identity=lambda record: (record["cell"],))
    cells = [Cell(name, "test", {"value": k}) for k, name in enumerate("abc")]
    with pytest.raises(DitaevalError, match=r"1 of 3 cells failed on Ray \(first: b: ValueError: cell b"):
        run_cells(store, cells, lambda cell: [(cell.name,)], _fails_on_b, "synthetic", engine=Engine("ray"))
    assert store.done(cells[0]) and store.done(cells[2]) and not store.done(cells[1])
    assert [json.loads(line) for line in store.path(cells[2]).read_text().splitlines()] == [
        {"cell": "c", "value": 2}]


def test_engine_options_are_checked_before_any_work(tmp_path):
    result = invoke("ablate", "threshold", "--engine", "spark", "--out", tmp_path / "x")
    assert result.exit_code == 2 and "unknown engine 'spark'" in result.output
    assert not (tmp_path / "x").exists()
    result = invoke("ablate", "threshold", "--address", "auto", "--out", tmp_path / "y")
    assert result.exit_code == 2 and "--address applies to --engine ray only" in result.output


@pytest.mark.parametrize(("address", "fragment"), [("127.0.0.1:1", "no Ray cluster answers there"),
                                                   ("localhost", "give auto or HOST:PORT")])
def test_a_ray_address_that_does_not_answer_fails_at_once_in_one_line(tmp_path, address, fragment):
    import time

    started = time.monotonic()
    out = tmp_path / "x"
    result = invoke("ablate", "threshold", "--engine", "ray", "--address", address, "--out", out)
    assert time.monotonic() - started < 3 * engines.ADDRESS_TIMEOUT_SECONDS
    one_line_error(result, f"--address {address}" if ":" in address else "--address 'localhost'", fragment)
    assert not out.exists()


# -- ditaeval sweep train -------------------------------------------------------------------------
def _sweep_train(out, reference_data, cache_dir, *extra):
    return invoke("sweep", "train", "--agent", "mjolnir-o", "--preset", "smoke", "--episodes", 16, "--seeds", "0,1",
                  "--data-dir", reference_data, "--cache-dir", cache_dir, "--train-scenes", "FloorPlan227",
                  "--val-scenes", "FloorPlan227", "--out", out, *extra)


@pytest.mark.slow
@pytest.mark.xdist_group("ray")  # one Ray instance
def test_sweep_train_on_ray_equals_local_and_skips_finished_seeds(ray_instance, tmp_path, reference_data,
                                                                  cache_dir):
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    result = _sweep_train(local, reference_data, cache_dir)
    assert result.exit_code == 0, result.output
    assert _sweep_train(on_ray, reference_data, cache_dir, "--engine", "ray").exit_code == 0
    for name in ("train_sweep.csv", "train_sweep.md", "cells/seed=0.jsonl", "cells/seed=1.jsonl",
                 "seed-1/logs/val.jsonl", "seed-1/logs/train.jsonl"):
        assert (on_ray / name).read_bytes() == (local / name).read_bytes(), name
    from ditaeval.agents.checkpoints import read_checkpoint

    # The same weights (the metadata differs only in the --out each training recorded).
    weights = {(where, seed): read_checkpoint(where / f"seed-{seed}" / "policy.safetensors")[1]["tensors_sha256"]
               for where in (local, on_ray) for seed in (0, 1)}
    assert weights[local, 0] == weights[on_ray, 0] and weights[local, 1] == weights[on_ray, 1]
    assert weights[local, 0] != weights[local, 1]
    table = (local / "train_sweep.csv").read_text().splitlines()
    assert table[0].startswith("seed,best_val_sr") and len(table) == 3
    # Each seed's checkpoint records the single training that remakes it.
    _, metadata = read_checkpoint(local / "seed-1" / "policy.safetensors")
    assert "--seed 1" in metadata["training"]["command"] and "seed-1" in metadata["training"]["command"]
    # A rerun trains nothing: finished seeds are read back.
    kept = (on_ray / "seed-0" / "policy.safetensors").stat().st_mtime_ns
    assert _sweep_train(on_ray, reference_data, cache_dir, "--engine", "ray").exit_code == 0
    assert (on_ray / "seed-0" / "policy.safetensors").stat().st_mtime_ns == kept


@pytest.mark.slow
def test_sweep_train_refuses_a_damaged_or_foreign_training_in_a_seed_folder(tmp_path, reference_data, cache_dir):
    """A seed folder holding a damaged training.json, or another agent's or seed's training,
    is a one-line refusal, never a row of the table (and nothing is trained)."""
    out = tmp_path / "sweep"
    record = out / "seed-0" / "training.json"
    record.parent.mkdir(parents=True)
    foreign = {"best_val_sr": 0.5, "best_episodes": 8, "training": {"agent": "dita", "seed": 0},
               "steps": {"episodes": 8, "env_steps": 80, "updates": 1}}
    for content, fragment in (("{not json", f"{record}: not valid JSON text"),
                              (json.dumps(foreign), "holds a training of dita with seed 0, this sweep trains "
                                                    "mjolnir-o with seed 0"),
                              (json.dumps({**foreign, "best_val_sr": "high"}), "'best_val_sr' is \"high\"")):
        record.write_text(content)
        result = _sweep_train(out, reference_data, cache_dir)  # (its progress bar is on stderr too)
        assert result.exit_code == 2 and fragment in " ".join(result.output.split()), result.output
        assert "Traceback" not in result.output
    assert not (out / "seed-1").exists() and not (out / "train_sweep.csv").exists()


@pytest.mark.slow
def test_sweep_train_refuses_bad_seed_lists(tmp_path):
    for seeds, message in (("0,x", "comma-separated whole numbers"), ("1,1", "distinct seeds"),
                           ("-1", "distinct seeds")):
        result = invoke("sweep", "train", "--seeds", seeds, "--out", tmp_path / "s")
        assert result.exit_code == 2 and message in result.output, seeds
    assert not (tmp_path / "s").exists()
