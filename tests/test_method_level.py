"""Methods over training seeds through the command line: `table` and `compare` with
`--method NAME=RUN,RUN,...`, `ablate summary` over several judge ablations, the terminal
width of every table, `table --out`'s JSON path, and scripts/plot_seeds.py.

The run folders are synthetic: records of designed outcomes (so every score matrix is known)
written in the run-folder format through the project's writers (``record_line``,
``summarize``); they pass ``load_run``'s checks like a run of ``ditaeval run``.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from cli_checks import one_line_error
from scipy.stats import ttest_1samp, ttest_ind
from typer.testing import CliRunner

from ditaeval.cli import app
from ditaeval.evaluate.ablate_judge import ARMS, DECOMPOSITION
from ditaeval.evaluate.formatting import signed_interval
from ditaeval.evaluate.judge_seeds import seed_decomposition
from ditaeval.evaluate.metrics import summarize
from ditaeval.evaluate.rollout import record_line
from ditaeval.evaluate.stats import (
    aggregate_mean,
    interquartile_mean,
    probability_of_improvement,
    stratified_bootstrap,
)
from ditaeval.io import atomic_write_json, atomic_write_text

SCENES = ("FloorPlan201", "FloorPlan202", "FloorPlan203", "FloorPlan204")
PER_SCENE = 4
RESAMPLES = 300
# Successes out of PER_SCENE per (run, scene): the designed score matrices (runs x scenes).
DITA = np.array([[4, 2, 3, 1], [3, 2, 4, 0], [4, 1, 3, 2]])
BASE = np.array([[2, 2, 1, 0], [3, 1, 2, 1], [1, 2, 2, 0]])


def invoke(*args, width=80):
    return CliRunner().invoke(app, [str(a) for a in args], env={"COLUMNS": str(width)})


def ok(*args, width=80):
    result = invoke(*args, width=width)
    assert result.exit_code == 0, result.output + repr(result.exception)
    return result


# -- synthetic run folders ----------------------------------------------------------------------------
def episode(episode_id: int, scene: str, index: int, success: bool, detour: bool, agent: str, seed: int) -> dict:
    """A record of L = 5: a success walks 5 steps (SPL 1) or 10 with a detour (SPL 0.5), then
    Done at a visible state; a failure takes Done after 5 steps at a state it cannot see."""
    length = 10 if success and detour else 5
    steps = [{"t": t, "state": f"{t}|0|0|0", "action": 5 if t == length - 1 else 0, "p_lambda": None,
              "p_d": None, "decision": "policy", "policy_action": 5 if t == length - 1 else 0,
              "detected": success and t == length - 1, "visible": success and t == length - 1}
             for t in range(length)]
    return {"id": episode_id, "key": f"{scene}/{index}", "scene": scene, "room": "Living_Room",
            "target": "Television", "index": index, "start": "0|0|0|0", "optimal_length": 5,
            "max_steps": 200, "seed": seed, "agent": agent, "steps": steps, "final_state": f"{length}|0|0|0",
            "success": success, "length": length, "spl": (0.5 if detour else 1.0) if success else 0.0,
            "ended_by": "done"}


def scene_records(successes: list[int], agent: str, seed: int = 0, scenes=SCENES) -> list[dict]:
    """PER_SCENE episodes per scene; the first ``successes[t]`` of scene t succeed, every second
    success with a detour."""
    records = []
    for scene, wins in zip(scenes, successes, strict=True):
        for index in range(PER_SCENE):
            records.append(episode(len(records), scene, index, bool(index < wins), index % 2 == 1, agent, seed))
    return records


def write_run(folder: Path, records: list[dict], checkpoint: str, world_hash: str = "world-0") -> Path:
    """A finished run folder (manifest.json, episodes.jsonl, summary.json) of ``records``."""
    agent = records[0]["agent"]
    atomic_write_json(folder / "manifest.json", {
        "command": "synthetic run (tests/test_method_level.py)",
        "config": {"agent": agent, "episodes": len(records), "bootstrap_resamples": RESAMPLES, "bootstrap_seed": 0},
        "checkpoints": {"policy": {"path": f"{checkpoint}.safetensors", "sha256": checkpoint}},
        "world": {"kind": "offline", "hash": world_hash, "path": "/nonexistent"},
        "scenes": sorted({record["scene"] for record in records})})
    atomic_write_text(folder / "episodes.jsonl", "".join(record_line(r) + "\n" for r in records))
    atomic_write_json(folder / "summary.json", summarize(records, RESAMPLES, 0))
    return folder


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, list[Path]]:
    """Three runs (seeds) of each method, on the same 16 episodes."""
    root = tmp_path_factory.mktemp("seeds")
    return {name: [write_run(root / f"{name.lower()}-s{k}", scene_records(list(row), name.lower()), f"{name}-{k}")
                   for k, row in enumerate(counts)]
            for name, counts in (("DITA", DITA), ("BASE", BASE))}


def method(name: str, folders: list[Path]) -> str:
    return f"{name}={','.join(str(folder) for folder in folders)}"


def sr_matrix(counts: np.ndarray) -> np.ndarray:
    return counts / PER_SCENE


def spl_matrix(counts: np.ndarray) -> np.ndarray:
    """Successes 0, 2, ... walk straight (1), successes 1, 3, ... take the detour (0.5)."""
    return np.vectorize(lambda wins: sum(1.0 if i % 2 == 0 else 0.5 for i in range(wins)))(counts) / PER_SCENE


def as_tuple(estimate) -> tuple[float, float, float]:
    return (estimate.value, estimate.low, estimate.high)


def json_tuple(item: dict) -> tuple[float, float, float]:
    return (item["value"], item["low"], item["high"])


# -- table --method -----------------------------------------------------------------------------------
def test_table_of_methods_has_seeds_mean_iqm_and_probability_of_improvement(runs, tmp_path):
    out = tmp_path / "table.md"
    result = ok("table", "--method", method("DITA", runs["DITA"]), "--method", method("BASE", runs["BASE"]),
                "--against", "BASE", "--out", out)
    table = json.loads((tmp_path / "table.json").read_text())
    dita, base = table["methods"]
    assert [run["sr"] for run in dita["runs"]] == pytest.approx(DITA.sum(axis=1) / 16)
    assert [run["spl"] for run in base["runs"]] == pytest.approx(spl_matrix(BASE).mean(axis=1))
    for summary, counts in ((dita, DITA), (base, BASE)):
        for metric, matrix in (("sr", sr_matrix(counts)), ("spl", spl_matrix(counts))):
            assert summary[metric]["mean"]["value"] == pytest.approx(matrix.mean())
            for name, estimator in (("mean", aggregate_mean), ("iqm", interquartile_mean)):
                expected = stratified_bootstrap(estimator, (matrix,), RESAMPLES, 0)
                assert json_tuple(summary[metric][name]) == pytest.approx(as_tuple(expected))
    (improvement,) = table["improvement"]
    assert (improvement["x"], improvement["y"]) == ("DITA", "BASE")
    for metric, matrix in (("sr", sr_matrix), ("spl", spl_matrix)):
        expected = stratified_bootstrap(probability_of_improvement, (matrix(DITA), matrix(BASE)), RESAMPLES, 0)
        assert json_tuple(improvement[metric]["probability"]) == pytest.approx(as_tuple(expected))
        difference = stratified_bootstrap(lambda x, y: x.mean(axis=(-2, -1)) - y.mean(axis=(-2, -1)),
                                          (matrix(DITA), matrix(BASE)), RESAMPLES, 0)
        assert json_tuple(improvement[metric]["difference"]) == pytest.approx(as_tuple(difference))
        welch = ttest_ind(matrix(DITA).mean(axis=1), matrix(BASE).mean(axis=1), equal_var=False)
        assert json_tuple(improvement[metric]["difference_welch"]) == pytest.approx(
            (matrix(DITA).mean() - matrix(BASE).mean(), *welch.confidence_interval(0.95)))
    # the runs' rows: DITA's k-th run paired with BASE's k-th, Holm over the three pairs
    rows = table["rows"]
    assert [row["label"] for row in rows] == [f"{m} {m.lower()}-s{k}" for m in ("DITA", "BASE") for k in range(3)]
    for k, row in enumerate(rows[:3]):
        assert row["against_run"] == str(runs["BASE"][k])
        assert row["d_sr"]["difference"] == pytest.approx((DITA[k].sum() - BASE[k].sum()) / 16)
    assert all("mcnemar_p" not in row and row["against_run"] is None for row in rows[3:])
    assert max(row["holm_p"] for row in rows[:3]) >= max(row["mcnemar_p"] for row in rows[:3])
    markdown = out.read_text()
    for heading in ("## Runs (one per training seed)", "## Methods over training seeds",
                    "## Probability of improvement over BASE"):
        assert heading in markdown
    probability = improvement["sr"]["probability"]
    assert f"| P(DITA > BASE) | {probability['value']:.2f} [" in markdown
    assert f"{probability['value']:.2f} [{probability['low']:.2f}, " in result.stdout
    # SR per run 10, 9, 10 and 5, 7, 5 of 16: DITA - BASE = 12 / 48 = +25.0 points
    welch = improvement["sr"]["difference_welch"]
    assert (f"| DITA - BASE | {signed_interval(*json_tuple(improvement['sr']['difference']))} | "
            f"{signed_interval(*json_tuple(welch))} |") in markdown
    assert markdown.count("## Difference of the means over training seeds") == 1 and "+25.0 [" in markdown
    # DITA's runs' SR 10/16, 9/16, 10/16: sd sqrt(1/3) / 16 = 3.61 points. From a t table:
    # t(0.975, 14) 3.61 / sqrt(15) = 1.998 <= 2 < t(0.975, 13) 3.61 / sqrt(14) = 2.083; at the
    # chi-square lower end, 0.5207 sd = 1.879 points: t(0.975, 5) 1.879 / sqrt(6) = 1.972 <= 2 <
    # t(0.975, 4) 1.879 / sqrt(5) = 2.333.
    count = dita["sr"]["seed_count"]
    assert count["sd"]["value"] == pytest.approx(3 ** -0.5 / 16)
    assert count["sd"]["low"] == pytest.approx(3 ** -0.5 / 16 * 0.52066, rel=1e-4)
    assert (count["seeds"]["value"], count["seeds"]["low"]) == (15, 6) and count["seeds"]["high"] > 400
    assert "## Training seeds for a +-2-point interval" in markdown
    assert f"| DITA | 3 | 3.6 [1.9, 22.7] | 15 [6, {count['seeds']['high']}] |" in markdown


def test_compare_of_methods_reports_p_of_b_over_a_and_the_pairs(runs, tmp_path):
    out = tmp_path / "compare.md"
    result = ok("compare", "--method", method("BASE", runs["BASE"]), "--method", method("DITA", runs["DITA"][:2]),
                "--out", out)
    expected = stratified_bootstrap(probability_of_improvement, (sr_matrix(DITA[:2]), sr_matrix(BASE)), RESAMPLES, 0)
    cell = f"{expected.value:.2f} [{expected.low:.2f}, {expected.high:.2f}]"
    assert "P(DITA > BASE)" in result.stdout and cell in result.stdout
    markdown = out.read_text()
    assert markdown.startswith("# DITA vs BASE over training seeds") and f"| P(DITA > BASE) | {cell} |" in markdown
    pairs = [line for line in markdown.splitlines() if line.startswith("| base-s")]
    assert len(pairs) == 2 and pairs[0].startswith("| base-s0 / dita-s0 | 16 |")
    assert "1 run(s) without a partner" in markdown
    # B - A of the means: the bootstrap interval, then Welch's over the 2 and 3 runs' SR
    bootstrap = stratified_bootstrap(lambda b, a: b.mean(axis=(-2, -1)) - a.mean(axis=(-2, -1)),
                                     (sr_matrix(DITA[:2]), sr_matrix(BASE)), RESAMPLES, 0)
    welch = ttest_ind(sr_matrix(DITA[:2]).mean(axis=1), sr_matrix(BASE).mean(axis=1), equal_var=False)
    assert (f"| DITA - BASE | {signed_interval(*as_tuple(bootstrap))} | "
            f"{signed_interval(bootstrap.value, *welch.confidence_interval(0.95))} |") in markdown
    iqm = stratified_bootstrap(interquartile_mean, (sr_matrix(DITA[:2]),), RESAMPLES, 0)
    assert f"{100 * iqm.value:.1f} [{100 * iqm.low:.1f}, {100 * iqm.high:.1f}]" in markdown


def test_method_summary_of_one_run_is_a_point_for_the_seeds(runs):
    from ditaeval.evaluate.method_runs import load_method, method_summary

    summary = method_summary(load_method("one", runs["DITA"][:1]), RESAMPLES, 0)
    assert json_tuple(summary["sr"]["mean"]) == pytest.approx((DITA[0].sum() / 16,) * 3)
    assert summary["sr"]["seed_count"] is None and summary["spl"]["seed_count"] is None


def test_a_method_of_one_run_shows_no_interval_over_seeds(runs, tmp_path):
    """Resampling one run within each scene gives it back: its interval is a point, printed as
    "(1 seed)" instead; P(X > Y) keeps the interval of the side with several seeds."""
    out = tmp_path / "table.md"
    ok("table", "--method", method("DITA", runs["DITA"]), "--method", method("ONE", runs["BASE"][:1]),
       "--against", "DITA", "--out", out)
    markdown = out.read_text()
    table = json.loads((tmp_path / "table.json").read_text())
    dita, one = table["methods"]
    sr = 100 * BASE[0].sum() / 16
    assert one["sr"]["mean"]["low"] == one["sr"]["mean"]["high"] == pytest.approx(sr / 100)
    (row,) = [line for line in markdown.splitlines() if line.startswith("| ONE | 1 |")]
    assert f"| {sr:.1f} | {sr:.1f} (1 seed) | " in row and "[" not in row
    assert f"| {100 * dita['sr']['mean']['value']:.1f} [" in markdown  # three seeds: an interval
    (improvement,) = table["improvement"]
    assert improvement["runs"] == [1, 3]
    assert f"| P(ONE > DITA) | {improvement['sr']['probability']['value']:.2f} [" in markdown
    # one run on one side: the bootstrap difference holds DITA's seeds, Welch's t has no spread of ONE's
    assert improvement["sr"]["difference_welch"] is None
    difference = improvement["sr"]["difference"]
    assert f"| ONE - DITA | {signed_interval(*json_tuple(difference))} | - |" in markdown
    assert "(1 seed): a method of one run (one training seed) has no interval over seeds" in markdown
    compared = ok("compare", "--method", method("A", runs["BASE"][:1]), "--method", method("B", runs["DITA"][:1]),
                  "--out", tmp_path / "compare.md")
    p_sr = stratified_bootstrap(probability_of_improvement, (sr_matrix(DITA[:1]), sr_matrix(BASE[:1])),
                                RESAMPLES, 0)
    assert p_sr.low == p_sr.high == p_sr.value
    assert f"| P(B > A) | {p_sr.value:.2f} (1 seed) |" in (tmp_path / "compare.md").read_text()
    one_each = f"| B - A | {100 * (DITA[0].sum() - BASE[0].sum()) / 16:+.1f} (1 seed) | - |"
    assert one_each in (tmp_path / "compare.md").read_text()
    assert "has no interval over seeds" in " ".join(compared.stdout.split())


# -- the terminal: every line fits, no number is cut ------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("width", [80, 120])
def test_table_and_compare_fit_the_terminal(runs, width):
    dita, base = method("DITA", runs["DITA"]), method("BASE", runs["BASE"])
    outputs = [ok("table", *runs["DITA"], *runs["BASE"], "--against", runs["BASE"][0], width=width),
               ok("table", "--method", dita, "--method", base, "--against", "BASE", width=width),
               ok("compare", runs["BASE"][0], runs["DITA"][0], width=width),
               ok("compare", "--method", base, "--method", dita, width=width)]
    for result in outputs:
        lines = result.stdout.splitlines()
        assert max(len(line) for line in lines) <= width, "\n".join(line for line in lines if len(line) > width)
        assert "…" not in result.stdout
    widest = max(len(line) for result in outputs for line in result.stdout.splitlines())
    assert (widest > 80) == (width == 120)  # the wider terminal is used
    # every cell whole on one line: the runs' compare and the methods' summaries and P(X > Y)
    from ditaeval.evaluate.method_runs import difference_sections, improvement_table, load_method, summary_table
    from ditaeval.evaluate.method_table import method_level_table
    from ditaeval.evaluate.report import compare_cells, compare_runs

    table = method_level_table([load_method("DITA", runs["DITA"]), load_method("BASE", runs["BASE"])], "BASE")
    expected = [(outputs[2], compare_cells(compare_runs(runs["BASE"][0], runs["DITA"][0]))),
                (outputs[1], summary_table(table["methods"])[1] + improvement_table(table["improvement"])[1]
                 + difference_sections(table["improvement"])[0][2])]
    for result, rows in expected:
        lines = result.stdout.splitlines()
        for cell in (cell for row in rows for cell in row):
            assert any(cell in line for line in lines), cell


# -- bad input: one line each ------------------------------------------------------------------------
@pytest.mark.slow
def test_bad_methods_are_one_line(runs, tmp_path):
    dita, base = method("DITA", runs["DITA"]), method("BASE", runs["BASE"])
    for spec in ("DITA", "=x", "DITA="):
        one_line_error(invoke("table", "--method", spec), "expected NAME=RUN[,RUN...]")
    one_line_error(invoke("table", "--method", dita, "--method", method("DITA", runs["BASE"])), "must differ")
    one_line_error(invoke("table", "--method", f"X={tmp_path / 'none'}"), "no such run folder")
    one_line_error(invoke("table", runs["DITA"][0], "--method", base), "not both")
    one_line_error(invoke("table"), "give run folders or --method")
    one_line_error(invoke("table", "--method", dita, "--method", base, "--against", runs["BASE"][0]),
                   "--against names one of the methods", "DITA, BASE")
    one_line_error(invoke("table", "--method", method("X", [runs["DITA"][0], runs["DITA"][0]])), "same run")
    copy = write_run(tmp_path / "copy", scene_records(list(DITA[0]), "dita"), "DITA-0")  # same checkpoint
    one_line_error(invoke("table", "--method", method("X", [runs["DITA"][0], copy])), "same run")
    elsewhere = write_run(tmp_path / "elsewhere", scene_records(list(DITA[1]), "dita"), "W", world_hash="world-1")
    one_line_error(invoke("table", "--method", method("X", [runs["DITA"][0], elsewhere])), "other data")
    reseeded = write_run(tmp_path / "reseeded", scene_records(list(DITA[1]), "dita", seed=1), "R")
    one_line_error(invoke("table", "--method", method("X", [runs["DITA"][0], reseeded])),
                   "ran other episodes", "same --seed")
    fewer = write_run(tmp_path / "fewer", scene_records([1, 2, 3], "dita", scenes=SCENES[:3]), "F")
    one_line_error(invoke("compare", "--method", dita, "--method", f"F={fewer}"), "other data or scenes")
    one_line_error(invoke("compare", "--method", dita), "two --method options")
    one_line_error(invoke("compare", runs["DITA"][0], runs["BASE"][0], "--method", dita, "--method", base),
                   "not both")
    one_line_error(invoke("compare", runs["DITA"][0]), "give two run folders")


def test_runs_of_different_seeds_of_ditaeval_run_are_not_one_method(reference_data, cache_dir, tmp_path):
    """Two real `ditaeval run`s with different --seed sample different episodes."""
    folders = []
    for seed in (0, 1):
        folders.append(tmp_path / f"random-s{seed}")
        ok("run", "--split", "test", "--agent", "random", "--data-dir", reference_data, "--cache-dir", cache_dir,
           "--per-scene", 4, "--seed", seed, "--out", folders[-1])
    one_line_error(invoke("table", "--method", method("random", folders)), "ran other episodes")


# -- table --out: the JSON beside the markdown -----------------------------------------------------
def test_table_out_never_overwrites_the_markdown_with_its_json(runs, tmp_path):
    pair = [runs["DITA"][0], runs["BASE"][0]]
    for name in ("table.json", "TABLE.JSON"):
        one_line_error(invoke("table", *pair, "--out", tmp_path / name), "must not end in .json")
        one_line_error(invoke("table", "--method", method("DITA", runs["DITA"]), "--out", tmp_path / name),
                       "must not end in .json")
    assert not list(tmp_path.iterdir())
    ok("table", *pair, "--out", tmp_path / "table.md")
    ok("table", *pair, "--out", tmp_path / "plain")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain", "plain.json", "table.json", "table.md"]
    assert (tmp_path / "table.md").read_text().startswith("| method | SR [95% CI] |")
    assert (tmp_path / "plain").read_text() == (tmp_path / "table.md").read_text()
    assert json.loads((tmp_path / "table.json").read_text())["rows"][0]["run"] == str(pair[0])


# -- ablate summary: the termination decomposition over seeds -------------------------------------------
# Successes per (seed, arm, scene) on the same 16 episodes: arms improve on each other per scene.
ARM_COUNTS = {arm: np.clip(np.array([[0, 1, 0, 1], [1, 1, 1, 0], [0, 0, 1, 2]]) + level, 0, PER_SCENE)
              for level, arm in enumerate(ARMS)}


def write_ablation(folder: Path, seed: int, checkpoint: str | None = None, episodes: str = "specs-0") -> Path:
    """A finished judge ablation folder: sweep.json and one cell per arm."""
    atomic_write_json(folder / "sweep.json", {
        "ablation": "judge", "split": "test", "arms": list(ARMS),
        "checkpoint_sha256": {"policy": checkpoint or f"policy-{seed}", "judge": f"judge-{seed}"},
        "world": {"kind": "offline", "hash": "world-0"}, "episode_specs_sha256": {"test": episodes},
        "per_scene": PER_SCENE, "seed": 0})
    for arm, counts in ARM_COUNTS.items():
        records = scene_records(list(counts[seed]), arm)
        atomic_write_text(folder / "cells" / f"test-arm={arm}.jsonl", "".join(record_line(r) + "\n" for r in records))
    return folder


@pytest.fixture(scope="module")
def ablations(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("ablations")
    return [write_ablation(root / f"seed-{seed}", seed) for seed in range(3)]


def test_seed_decomposition_is_the_mean_of_each_term_over_seeds_and_scenes(ablations):
    rows = seed_decomposition(ablations, RESAMPLES, 0)
    assert [row["term"] for row in rows] == [term for term, _, _ in DECOMPOSITION]
    for row, (_, minus, plus) in zip(rows, DECOMPOSITION, strict=True):
        matrix = ((sr_matrix(ARM_COUNTS[plus]) if plus else 1.0)
                  - (sr_matrix(ARM_COUNTS[minus]) if minus else 0.0))  # [seeds, scenes]
        assert row["sr_seeds"] == pytest.approx(matrix.mean(axis=1))
        expected = stratified_bootstrap(aggregate_mean, (matrix,), RESAMPLES, 0)
        assert (row["sr"], row["sr_low"], row["sr_high"]) == pytest.approx(as_tuple(expected))
        for metric, per_seed in (("sr", matrix.mean(axis=1)), ("spl", np.array(row["spl_seeds"]))):
            if np.ptp(per_seed) > 0:  # the seeds as the sample: scipy's one-sample t interval
                over_seeds = ttest_1samp(per_seed, 0.0).confidence_interval(0.95)
                expected_t = (over_seeds.low, over_seeds.high)
            else:  # seeds that agree: the point
                expected_t = (per_seed[0], per_seed[0])
            assert (row[f"{metric}_t_low"], row[f"{metric}_t_high"]) == pytest.approx(expected_t)
    assert any(row["sr_t_low"] < row["sr_low"] for row in rows)  # three seeds: wider than the bootstrap
    assert sum(row["sr"] for row in rows) == pytest.approx(1.0)
    assert sum(row["spl"] for row in rows) == pytest.approx(1.0)
    assert rows[0]["sr"] == pytest.approx(sr_matrix(ARM_COUNTS["policy"]).mean())


@pytest.mark.parametrize("width", [80, 120])
def test_ablate_summary_prints_and_writes_the_table(ablations, tmp_path, width):
    result = ok("ablate", "summary", *ablations, "--out", tmp_path, width=width)
    assert max(len(line) for line in result.stdout.splitlines()) <= width
    assert "navigation gap" in result.stdout and "…" not in result.stdout
    table = pd.read_csv(tmp_path / "judge_seeds.csv")
    assert table["term"].tolist()[-1] == "navigation gap" and "sr_seed_2" in table
    markdown = (tmp_path / "judge_seeds.md").read_text()
    assert f"- seed 2: `{ablations[2]}`" in markdown and "| gain from the gate | gate - policy |" in markdown


def test_ablate_summary_refuses_folders_that_are_not_seeds_of_one_ablation(ablations, tmp_path):
    one_line_error(invoke("ablate", "summary", tmp_path), "not an ablation folder")
    one_line_error(invoke("ablate", "summary", tmp_path / "none"), "no such ablation folder")
    other = write_ablation(tmp_path / "other", 1, episodes="specs-1")
    one_line_error(invoke("ablate", "summary", ablations[0], other), "ran other episodes", "episode_specs_sha256")
    twice = write_ablation(tmp_path / "twice", 1, checkpoint="policy-0")
    twice_sweep = json.loads((twice / "sweep.json").read_text())
    twice_sweep["checkpoint_sha256"]["judge"] = "judge-0"
    atomic_write_json(twice / "sweep.json", twice_sweep)
    one_line_error(invoke("ablate", "summary", ablations[0], twice), "same checkpoints")
    unfinished = write_ablation(tmp_path / "unfinished", 2, checkpoint="policy-9")
    (unfinished / "cells" / "test-arm=oracle-stop.jsonl").unlink()
    one_line_error(invoke("ablate", "summary", ablations[0], unfinished), "arm oracle-stop is not finished",
                   "--resume")


# -- scripts/plot_seeds.py ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def plot_seeds():
    path = Path(__file__).resolve().parents[1] / "scripts" / "plot_seeds.py"
    spec = importlib.util.spec_from_file_location("plot_seeds", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_seed_band_interpolates_onto_the_shared_range(plot_seeds):
    curves = [([100, 200, 300, 400, 500], [0.1, 0.2, 0.3, 0.4, 0.5]), ([160, 340], [0.3, 0.5]), ([], [])]
    x, mean, low, high = plot_seeds.seed_band(curves)
    # where both curves with validations are defined, 160..340, and half an interval (50) beyond:
    # 100 is 60 before the second curve's first validation, so it stays out; 200 and 300 are in
    assert x.tolist() == [200, 300]
    # the second curve at 200 and 300: 0.3 + 0.2 * 40 / 180 and 0.3 + 0.2 * 140 / 180
    second = [0.3 + 0.2 * 40 / 180, 0.3 + 0.2 * 140 / 180]
    assert mean.tolist() == pytest.approx([(0.2 + second[0]) / 2, (0.3 + second[1]) / 2])
    assert low.tolist() == pytest.approx([0.2, 0.3]) and high.tolist() == pytest.approx(second)
    # seeds a few episodes apart keep their first and last validations, the later seed held there
    apart = [([4006, 8010, 12001], [0.1, 0.2, 0.3]), ([4072, 8050, 11990], [0.3, 0.4, 0.5])]
    x, mean, _, _ = plot_seeds.seed_band(apart)
    assert x.tolist() == [4006, 8010, 12001]
    assert mean.tolist()[0] == pytest.approx((0.1 + 0.3) / 2) and mean.tolist()[-1] == pytest.approx((0.3 + 0.5) / 2)
    assert all(len(part) == 0 for part in plot_seeds.seed_band([([], [])]))


def test_plot_seeds_reads_seed_folders_and_draws(plot_seeds, tmp_path, monkeypatch):
    for seed in (2, 0, 1):
        logs = tmp_path / "seeds" / "dita" / f"seed-{seed}" / "logs"
        logs.mkdir(parents=True)
        lines = [json.dumps({"episodes": 1000 * (i + 1), "sr": 0.1 * i + 0.01 * seed}) for i in range(4)]
        logs.joinpath("val.jsonl").write_text("\n".join(lines) + "\n")
    name, folders = plot_seeds.agent_seeds(str(tmp_path / "seeds" / "dita"))
    assert name == "dita" and [f.name for f in folders] == ["seed-0", "seed-1", "seed-2"]
    assert plot_seeds.agent_seeds(f"one={folders[0]}") == ("one", [folders[0]])
    assert plot_seeds.agent_seeds(str(folders[1])) == ("seed-1", [folders[1]])  # one training folder
    out = tmp_path / "seeds.png"
    monkeypatch.setattr("sys.argv", ["plot_seeds.py", str(out), str(tmp_path / "seeds" / "dita"),
                                     f"single={folders[0]}"])
    plot_seeds.main()
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_seeds_against_a_control_draws_a_panel_per_arm(plot_seeds, tmp_path, monkeypatch):
    folders = {}
    for arm, level in (("control", 0.2), ("feedback", 0.3), ("cost", 0.1)):
        for seed in (1, 2):
            logs = tmp_path / f"{arm}-s{seed}" / "logs"
            logs.mkdir(parents=True)
            lines = [json.dumps({"episodes": 4000 * (i + 1), "sr": level + 0.01 * i}) for i in range(3)]
            logs.joinpath("val.jsonl").write_text("\n".join(lines) + "\n")
        folders[arm] = f"{arm}={tmp_path / f'{arm}-s1'},{tmp_path / f'{arm}-s2'}"
    agents = [plot_seeds.agent_seeds(folders[arm]) for arm in ("control", "feedback", "cost")]
    figure = plot_seeds.against_figure(agents, "control")
    panels = [axis for axis in figure.axes if axis.get_visible()]
    assert [axis.get_title() for axis in panels] == ["feedback against control", "cost against control"]
    # each panel: the control's 2 seeds and mean, then the arm's; one scale up to the highest curve
    assert all(len(axis.get_lines()) == 6 for axis in panels)
    assert all(axis.get_ylim() == pytest.approx((0, 1.05 * 0.32)) for axis in panels)
    out = tmp_path / "levers.png"
    monkeypatch.setattr("sys.argv", ["plot_seeds.py", "--against", "control", str(out), *folders.values()])
    plot_seeds.main()
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(SystemExit, match="same name"):
        plot_seeds.against_figure([*agents, agents[1]], "control")
    with pytest.raises(SystemExit, match="no agent of that name"):
        plot_seeds.against_figure(agents, "baseline")
    with pytest.raises(SystemExit, match="at least one other agent"):
        plot_seeds.against_figure(agents[:1], "control")


def test_the_overall_row_alone_is_the_first_row_of_the_whole_comparison(runs):
    from ditaeval.evaluate.report import compare_runs

    whole = compare_runs(runs["BASE"][0], runs["DITA"][0])
    alone = compare_runs(runs["BASE"][0], runs["DITA"][0], all_only=True)
    assert len(whole["rows"]) > 1 and alone["rows"] == whole["rows"][:1]
