"""`ditaeval ablate threshold|box|gamma` end to end on the tiny world of conftest.py
(``tiny_data``, ``tiny_checkpoints``)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from ditaeval.cli import app


@pytest.fixture(scope="module")
def checkpoints(tiny_checkpoints):
    """The tiny world's checkpoints (conftest.py): policy-largest, policy-mean, judge."""
    return tiny_checkpoints


def invoke(*args):
    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output + repr(result.exception)
    return result


@pytest.mark.slow
def test_threshold_sweep_paired_and_equal_to_run_at_1_5(tmp_path, tiny_data, checkpoints, cache_dir):
    out = tmp_path / "sweep"
    common = ["--data-dir", tiny_data, "--cache-dir", cache_dir, "--per-scene", 2, "--seed", 1]
    invoke("ablate", "threshold", "--values", "1.0,1.5,2.0", "--policy", checkpoints["policy-largest"],
           "--judge", checkpoints["judge"], "--out", out, *common)
    table = pd.read_csv(out / "threshold.csv")
    for split in ("val", "test"):
        rows = table[table["split"] == split]
        assert rows["threshold"].tolist() == [1.0, 1.5, 2.0]
        assert rows["n"].tolist() == [2, 2, 2]
    report = json.loads((out / "threshold.json").read_text())
    assert report["best_on_val"] in (1.0, 1.5, 2.0)
    markdown = (out / "threshold.md").read_text()
    assert "Holm p" in markdown and (out / "threshold.png").stat().st_size > 0
    cells = {v: [json.loads(line) for line in (out / "cells" / f"test-threshold={v}.jsonl").open()]
             for v in ("1.0", "1.5", "2.0")}
    keys = {v: [(r["key"], r["seed"], r["start"]) for r in records] for v, records in cells.items()}
    assert keys["1.0"] == keys["1.5"] == keys["2.0"]  # identical episodes
    # A low threshold forces Done at the first detection: the episodes end sooner.
    assert (sum(r["length"] for r in cells["1.0"]) < sum(r["length"] for r in cells["2.0"]))

    run_dir = tmp_path / "run"
    invoke("run", "--split", "test", "--agent", "dita", "--policy", checkpoints["policy-largest"],
           "--judge", checkpoints["judge"], "--threshold", 1.5, "--out", run_dir, *common)
    assert (run_dir / "episodes.jsonl").read_bytes() == (out / "cells" / "test-threshold=1.5.jsonl").read_bytes()

    # Resumable: a lost cell is recomputed, the finished ones are reused, same results.
    (out / "cells" / "val-threshold=2.0.jsonl").unlink()
    before = (out / "cells" / "test-threshold=1.0.jsonl").stat().st_mtime_ns
    first = {name: (out / name).read_bytes() for name in ("threshold.csv", "threshold.md", "threshold.png",
                                                          "threshold.json")}
    invoke("ablate", "threshold", "--values", "1.0,1.5,2.0", "--policy", checkpoints["policy-largest"],
           "--judge", checkpoints["judge"], "--out", out, *common)
    assert (out / "cells" / "test-threshold=1.0.jsonl").stat().st_mtime_ns == before
    assert {name: (out / name).read_bytes() for name in first} == first  # byte-identical


@pytest.mark.slow
def test_threshold_sweep_refuses_other_checkpoints_in_the_same_folder(tmp_path, tiny_data, checkpoints,
                                                                      cache_dir):
    out = tmp_path / "sweep"
    out.mkdir()
    (out / "sweep.json").write_text('{"ablation": "threshold", "made": "with other checkpoints"}')
    common = ["--data-dir", tiny_data, "--cache-dir", cache_dir, "--per-scene", 1, "--out", out,
              "--judge", checkpoints["judge"], "--policy", checkpoints["policy-mean"]]
    result = CliRunner().invoke(app, ["ablate", "threshold", "--values", "1.5", *map(str, common)])
    assert result.exit_code == 2 and "other settings" in result.output
    assert not (out / "cells").exists()
    bad = CliRunner().invoke(app, ["ablate", "threshold", "--values", "x", *map(str, common)])
    assert bad.exit_code == 2 and "--values" in bad.output


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["mjolnir-o", "dita"])
def test_box_ablation_four_cells_on_the_same_episodes(tmp_path, tiny_data, checkpoints, cache_dir, agent):
    out = tmp_path / "box"
    extra = ["--judge", checkpoints["judge"]] if agent == "dita" else []
    invoke("ablate", "box", "--policy-largest", checkpoints["policy-largest"], "--policy-mean",
           checkpoints["policy-mean"], "--agent", agent, *extra, "--data-dir", tiny_data,
           "--cache-dir", cache_dir, "--per-scene", 2, "--out", out)
    table = pd.read_csv(out / "box.csv")
    assert table["setting"].tolist() == ["largest / largest", "largest / mean", "mean / largest",
                                         "mean / mean"]
    assert table["use"].tolist() == ["as trained", "swapped", "swapped", "as trained"]
    assert (table["n"] == 2).all()
    keys = [[json.loads(line)["key"] for line in path.open()] for path in sorted((out / "cells").iterdir())]
    assert all(k == keys[0] for k in keys)
    assert "swapped" in (out / "box.md").read_text() and (out / "box.png").is_file()


@pytest.mark.slow
def test_box_ablation_refuses_a_policy_given_for_the_wrong_rule(tmp_path, tiny_data, checkpoints, cache_dir):
    result = CliRunner().invoke(app, [str(a) for a in (
        "ablate", "box", "--policy-largest", checkpoints["policy-mean"], "--policy-mean",
        checkpoints["policy-mean"], "--data-dir", tiny_data, "--cache-dir", cache_dir,
        "--per-scene", 1, "--out", tmp_path / "box")])
    assert result.exit_code == 2 and "--policy-mean" in result.output


@pytest.mark.slow
def test_gamma_ablation_retrains_the_judge_per_gamma(tmp_path, tiny_data, checkpoints, cache_dir):
    out = tmp_path / "gamma"
    args = ["ablate", "gamma", "--values", "0,2", "--policy", checkpoints["policy-largest"],
            "--epochs", 2, "--judge-batch", 2, "--learning-rate", 1e-3, "--collect-per-scene", 40,
            "--train-scenes", "FloorPlan227", "--data-dir", tiny_data, "--cache-dir", cache_dir,
            "--per-scene", 2, "--out", out]
    invoke(*args)
    table = pd.read_csv(out / "gamma.csv")
    assert table["gamma"].tolist() == [0.0, 2.0]
    assert (table["n"] == 2).all() and (table["judge_updates"] > 0).all()
    for column in ("judge_precision", "judge_recall", "judge_auc", "judge_ece"):
        assert column in table.columns
    report = json.loads((out / "gamma.json").read_text())
    assert report["train_samples"] > 0 and report["heldout_samples"] > 0
    judges = sorted(p.name for p in (out / "judges").iterdir())
    key = report["judge_key"]
    assert judges == [f"gamma=0.0-{key}.safetensors", f"gamma=2.0-{key}.safetensors"]
    assert (out / "judges" / judges[0]).read_bytes() != (out / "judges" / judges[1]).read_bytes()
    assert (out / "gamma.png").is_file() and "ECE" in (out / "gamma.md").read_text()
    # Everything cached: a rerun reuses states, judges and cells and gives the same table.
    states = (out / "effective_states" / "train.npz").stat().st_mtime_ns
    first = (out / "gamma.csv").read_bytes()
    invoke(*args)
    assert (out / "effective_states" / "train.npz").stat().st_mtime_ns == states
    assert (out / "gamma.csv").read_bytes() == first
    # Other judge settings: the cached states are reused, new judges are trained.
    more_epochs = list(args)
    more_epochs[more_epochs.index("--epochs") + 1] = 3
    invoke(*more_epochs)
    assert (out / "effective_states" / "train.npz").stat().st_mtime_ns == states
    assert len(list((out / "judges").iterdir())) == 4
    # A damaged cache is a one-line refusal naming it, never a table: a cut-off states
    # archive, then a cached judge of another gamma under gamma 0's name.
    cached, table_now = out / "effective_states" / "val.npz", (out / "gamma.csv").read_bytes()
    kept = cached.read_bytes()
    cached.write_bytes(kept[: len(kept) // 2])
    refused(args, f"{cached}: not a readable .npz archive")
    cached.write_bytes(kept)
    (out / "judges" / judges[0]).write_bytes((out / "judges" / judges[1]).read_bytes())
    refused(args, f"{out / 'judges' / judges[0]}: a judge trained with other settings than focal gamma 0.0")
    assert (out / "gamma.csv").read_bytes() == table_now  # nothing written by the refused commands


def refused(args, fragment):
    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == 2 and fragment in " ".join(result.output.split()), result.output
    assert "Traceback" not in result.output


@pytest.mark.slow
def test_an_ablation_refused_on_a_broken_checkpoint_leaves_nothing(tmp_path, tiny_data, checkpoints, cache_dir):
    """The corrected command then starts clean (no sweep.json or calibration of the refused one)."""
    broken = tmp_path / "broken.safetensors"
    broken.write_bytes(b"not a checkpoint")
    common = ["--judge", checkpoints["judge"], "--data-dir", tiny_data, "--cache-dir", cache_dir, "--per-scene", 1]
    for name, extra in (("threshold", ["--values", "1.5"]),
                        ("judge", ["--train-scenes", "FloorPlan227", "--split", "val"])):
        out = tmp_path / name
        refused(["ablate", name, "--policy", broken, *common, *extra, "--out", out],
                f"{broken}: truncated or not a safetensors checkpoint")
        assert not out.exists(), sorted(out.rglob("*"))
    out = tmp_path / "threshold"
    invoke("ablate", "threshold", "--policy", checkpoints["policy-largest"], *common, "--values", "1.5", "--out", out)
    assert (out / "threshold.csv").is_file()


@pytest.mark.slow
def test_gamma_ablation_refuses_too_few_effective_states(tmp_path, tiny_data, checkpoints, cache_dir):
    result = CliRunner().invoke(app, [str(a) for a in (
        "ablate", "gamma", "--values", "0", "--policy", checkpoints["policy-largest"],
        "--judge-batch", 10000, "--collect-per-scene", 2, "--train-scenes", "FloorPlan227",
        "--data-dir", tiny_data, "--cache-dir", cache_dir, "--per-scene", 1, "--out", tmp_path / "g")])
    assert result.exit_code == 2 and "--judge-batch" in result.output


def test_gamma_ablation_refuses_an_unknown_area_scale(tmp_path):
    result = CliRunner().invoke(app, ["ablate", "gamma", "--area-scale", "cubic", "--out", str(tmp_path / "g")])
    assert result.exit_code == 2 and "--area-scale" in result.stderr and not (tmp_path / "g").exists()


@pytest.mark.parametrize("values", ["1:inf:1", "1,,2", "-1,1.5", "1.5,3"])
def test_threshold_sweep_bad_values_are_one_line(tmp_path, reference_data, values):
    out = tmp_path / "sweep"
    args = ["ablate", "threshold", "--values", values, "--data-dir", reference_data,
            "--val-scenes", "FloorPlan227", "--test-scenes", "FloorPlan227", "--per-scene", 1,
            "--out", out]
    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: --values '{values}'"), result.stderr
    assert not out.exists()


@pytest.mark.slow
@pytest.mark.parametrize("area_scale", ["linear", "log"])
def test_gamma_judges_are_trained_with_the_area_scale_asked_for(area_scale):

    from ditaeval.evaluate.ablate_gamma import JudgeTraining, train_judge

    rng = np.random.default_rng(0)
    inputs = rng.random((8, 5 + 3 + 4 + 1)).astype(np.float32)
    labels = np.array([0, 1] * 4)
    training = JudgeTraining(epochs=1, batch=4, area_scale=area_scale)
    judge, losses = train_judge(inputs, labels, embed_dim=3, frame_dim=4, gamma=0.7, training=training)
    assert judge.config.area_scale == area_scale and len(losses) == 2
    assert training.judge_key() != JudgeTraining(epochs=1, batch=4, area_scale="log" if area_scale == "linear"
                                                 else "linear").judge_key()


@pytest.mark.slow
def test_gamma_judges_read_box_geometry_when_asked():
    from ditaeval.evaluate.ablate_gamma import JudgeTraining, train_judge

    rng = np.random.default_rng(0)
    inputs = rng.random((8, 9 + 3 + 4 + 1)).astype(np.float32)  # row 5 + geometry 4 | E 3 | F 4 | count
    training = JudgeTraining(epochs=1, batch=4, area_scale="log", box_geometry=True)
    judge, losses = train_judge(inputs, np.array([0, 1] * 4), embed_dim=3, frame_dim=4, gamma=0.7, training=training)
    assert judge.config.box_geometry and judge.config.input_dim == inputs.shape[1] and len(losses) == 2
    plain = JudgeTraining(epochs=1, batch=4, area_scale="log")
    assert training.judge_key() != plain.judge_key()
    assert training.collect_settings() != plain.collect_settings()  # other judge inputs: other states cache


@pytest.mark.parametrize("values", ["1000", "-0.5,1"])
def test_gamma_values_take_the_bounds_of_train_focal_gamma(tmp_path, values):
    out = tmp_path / "gamma"
    result = CliRunner().invoke(app, ["ablate", "gamma", "--values", values, "--out", str(out)])
    assert result.exit_code == 2, result.output
    assert result.stderr.strip() == f"error: --values '{values}': every value must lie in 0 .. 10", result.stderr
    assert not out.exists()
