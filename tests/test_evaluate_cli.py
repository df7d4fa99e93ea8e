"""`ditaeval run / compare / report` through the command line, on the FloorPlan227 sample."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from cli_checks import one_line_error, processes_with
from typer.testing import CliRunner

from ditaeval.agents import registry
from ditaeval.cli import app
from ditaeval.errors import DitaevalError
from ditaeval.evaluate import processes
from ditaeval.evaluate import runner as runner_module
from ditaeval.evaluate.runner import RunConfig, run
from ditaeval.io import read_jsonl
from ditaeval.world.episodes import sample_episodes
from ditaeval.world.scene import ACTIONS

RESULT_FILES = ("episodes.jsonl", "summary.json", "tables.md", "tables.csv")
PER_SCENE = 40


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def run_args(data, out, agent="random", *extra):
    return ["run", "--split", "test", "--agent", agent, "--data-dir", data,
            "--per-scene", PER_SCENE, "--out", out, *extra]


@pytest.fixture(scope="module")
def runs(reference_data, tmp_path_factory):
    """Two finished runs made through the CLI: random and oracle."""
    root = tmp_path_factory.mktemp("runs")
    for agent in ("random", "oracle"):
        result = invoke(*run_args(reference_data, root / agent, agent))
        assert result.exit_code == 0, result.output
    return root


def test_run_writes_the_run_folder(runs):
    folder = runs / "random"
    for name in (*RESULT_FILES, "manifest.json"):
        assert (folder / name).is_file()
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["command"].startswith("ditaeval run --split test --agent random")
    assert manifest["config"]["episodes"] == PER_SCENE and manifest["world"]["kind"] == "offline"
    assert set(manifest["versions"]) == {"python", "torch", "numpy", "ditaeval"}
    tables = (folder / "tables.md").read_text()
    assert "Table 1" in tables and tables.index("## Table 2") < tables.index("## Termination")
    csv = (folder / "tables.csv").read_text()
    assert csv.startswith("table,agent,group,metric,value")
    assert "\ntermination,random,all,ever_visible," in csv


def test_termination_section_recomputed_from_the_episode_log(runs):
    """The oracle walks a shortest path and takes Done at the first visible state; the random
    agent's own draw is its action, so its policy Done calls are its Done actions."""
    oracle = json.loads((runs / "oracle" / "summary.json").read_text())
    everything = oracle["termination"]["all"]
    assert everything["categories"]["stopped_at_target"] == everything["n"] == PER_SCENE
    assert everything["ever_visible"] == {"episodes": PER_SCENE, "share": 1.0, "sr": 1.0}
    assert everything["after_first_visible"]["mean_steps_to_end"] == 1.0
    assert everything["done_calls"]["policy_done_per_episode"] is None  # no policy
    assert everything["judge_vetoes"]["steps"] == everything["fused_done"]["episodes"] == 0

    random_summary = json.loads((runs / "random" / "summary.json").read_text())
    records = [json.loads(line) for line in (runs / "random" / "episodes.jsonl").read_text().splitlines()]
    for room, m in random_summary["termination"]["per_room"].items():
        rows = [r for r in records if r["room"] == room]
        calls = m["done_calls"]
        assert calls["policy_done_per_episode"] == calls["done_taken_per_episode"] == pytest.approx(
            random_summary["per_room"][room]["done_share"], abs=1e-6)
        seen = [r for r in rows if any(s["visible"] for s in r["steps"])]
        assert m["ever_visible"]["episodes"] == len(seen)
        dumb = [r for r in rows if r["ended_by"] == "done" and not r["success"]  # visible: success
                and not r["steps"][-1]["detected"]]  # (FloorPlan227 has visible, undetected states)
        assert m["done_on_nothing"]["episodes"] == len(dumb)
        assert sum(m["categories"].values()) == len(rows)


def test_oracle_run_has_sr_and_spl_one(runs):
    summary = json.loads((runs / "oracle" / "summary.json").read_text())
    assert summary["all"]["sr"] == 1.0 and summary["all"]["spl"] == 1.0
    assert summary["L>=5"]["sr"] == 1.0 and summary["L>=5"]["spl"] == 1.0


def wilson(k, n, z=1.959963984540054):
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return [round(centre - half, 6), round(centre + half, 6)]


@pytest.mark.parametrize("agent", ["random", "oracle"])
def test_summary_recomputed_from_the_episode_log(runs, agent):
    """An independent recomputation from episodes.jsonl (steps only) matches summary.json."""
    folder = runs / agent
    records = [json.loads(line) for line in (folder / "episodes.jsonl").read_text().splitlines()]
    summary = json.loads((folder / "summary.json").read_text())

    def figures(rows):
        wins = [r["steps"][-1]["action"] == 5 and r["steps"][-1]["visible"] for r in rows]
        lengths = [len(r["steps"]) for r in rows]
        spl = [w * r["optimal_length"] / max(n, r["optimal_length"])
               for w, n, r in zip(wins, lengths, rows, strict=True)]
        return {"n": len(rows), "successes": sum(wins), "sr": round(sum(wins) / len(rows), 6),
                "spl": round(sum(spl) / len(rows), 6),
                "mean_length": round(sum(lengths) / len(rows), 6),
                "done_share": round(sum(r["steps"][-1]["action"] == 5 for r in rows) / len(rows), 6),
                "sr_ci": wilson(sum(wins), len(rows))}

    def check(expected, got):
        for name, value in expected.items():
            assert got[name] == pytest.approx(value, abs=2e-6), name

    check(figures(records), summary["all"])
    check(figures([r for r in records if r["optimal_length"] >= 5]), summary["L>=5"])
    for group, column in (("per_room", "room"), ("per_target", "target"), ("per_scene", "scene")):
        values = sorted({r[column] for r in records})
        assert sorted(summary[group]) == values
        for value in values:
            check(figures([r for r in records if r[column] == value]), summary[group][value])
    assert summary["episodes"] == len(records) == PER_SCENE


def test_same_seed_gives_identical_files_for_any_batch_size(runs, reference_data, tmp_path):
    result = invoke(*run_args(reference_data, tmp_path / "again", "random", "--batch-size", 3))
    assert result.exit_code == 0, result.output
    for name in RESULT_FILES:
        assert (tmp_path / "again" / name).read_bytes() == (runs / "random" / name).read_bytes(), name
    other = invoke(*run_args(reference_data, tmp_path / "seed1", "random", "--seed", 1))
    assert other.exit_code == 0
    assert (tmp_path / "seed1" / "episodes.jsonl").read_bytes() != (
        runs / "random" / "episodes.jsonl").read_bytes()


@pytest.mark.slow
def test_a_run_on_two_processes_writes_the_files_of_one(cache_dir, tmp_path, monkeypatch):
    """The shipped DITA on a built-in scene: episodes dealt to two processes (one spawned)
    give the bytes of one process."""
    monkeypatch.setattr(processes, "MIN_EPISODES_PER_PROCESS", 10)
    common = ["run", "--scenes", "FloorPlan227", "--per-scene", 30, "--cache-dir", cache_dir]
    one = invoke(*common, "--out", tmp_path / "one", "--jobs", 1)
    two = invoke(*common, "--out", tmp_path / "two", "--jobs", 2)
    assert one.exit_code == 0 and two.exit_code == 0, one.output + two.output
    for name in RESULT_FILES:
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes(), name
    monkeypatch.setattr(processes, "MIN_EPISODES_PER_PROCESS", 200)
    assert processes.processes_for(1000, 2) == 2 and processes.processes_for(1000, 8) == 5
    assert processes.processes_for(150, 2) == 1  # a process is not worth starting for 150
    bad = invoke(*common, "--out", tmp_path / "bad", "--jobs", 0)
    one_line_error(bad, "--jobs")


@pytest.mark.slow
def test_a_failing_evaluation_process_is_one_line(cache_dir, tmp_path):
    from ditaeval.world.source import World

    world = World.open(None, cache_dir)
    specs = sample_episodes(world, ["FloorPlan227"], 4, 0)
    recipe = processes.AgentRecipe("dita", {"policy": tmp_path / "missing.safetensors",
                                            "judge": tmp_path / "missing.safetensors"}, 1.5, None, cache_dir, 0)
    with pytest.raises(DitaevalError, match="an evaluation process failed: .*missing.safetensors"):
        processes.evaluate_in_processes(world, registry.make_agent("random", 8, {}, 1.5), recipe, specs, 8, 2)


@pytest.mark.slow
@pytest.mark.parametrize("jobs", [1, 2])
def test_progress_hears_of_episodes_as_they_end_and_the_file_gets_them_in_order(cache_dir, jobs):
    """A long early episode holds back the in-order records; the progress display does not wait."""
    from ditaeval.evaluate.rollout import evaluate_episodes
    from ditaeval.world.source import World

    world = World.open(None, cache_dir)
    specs = sample_episodes(world, ["FloorPlan227"], 24, 0)
    agent = registry.make_agent("random", 8, {}, 1.5)
    recipe = processes.AgentRecipe("random", {}, 1.5, None, cache_dir, 0)
    in_order, as_they_end = [], []
    if jobs == 1:
        evaluate_episodes(world, specs, agent, 8, on_record=in_order.append, on_finished=as_they_end.append)
    else:
        processes.evaluate_in_processes(world, agent, recipe, specs, 8, jobs, on_record=in_order.append,
                                        on_finished=as_they_end.append)
    assert [r["id"] for r in in_order] == [spec.id for spec in specs]
    assert sorted(r["id"] for r in as_they_end) == [spec.id for spec in specs]
    assert [r["id"] for r in as_they_end] != [r["id"] for r in in_order]  # some ended before earlier ones


class Interrupt:
    def __init__(self, after: int):
        self.after, self.count = after, 0

    def __call__(self, record):
        self.count += 1
        if self.count == self.after:
            raise KeyboardInterrupt


@pytest.mark.slow
def test_interrupted_run_resumes_to_identical_files(runs, reference_data, tmp_path):
    out = tmp_path / "cut"
    config = RunConfig(split="test", agent="random", per_scene=PER_SCENE, data_dir=str(reference_data))
    with pytest.raises(KeyboardInterrupt):
        run(config, out=out, batch_size=4, progress=False, on_record=Interrupt(13))
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 13
    assert not (out / "summary.json").exists()
    with open(out / "episodes.jsonl", "a") as handle:  # a write cut short by a kill
        handle.write('{"id": 13, "key": "FloorPl')
    result = invoke(*run_args(reference_data, out, "random", "--resume", "--batch-size", 64))
    assert result.exit_code == 0, result.output
    assert f"{PER_SCENE} episodes ({PER_SCENE - 13} new)" in result.stdout
    for name in RESULT_FILES:
        assert (out / name).read_bytes() == (runs / "random" / name).read_bytes(), name
    again = invoke(*run_args(reference_data, out, "random", "--resume"))  # finished: nothing new
    assert again.exit_code == 0 and "(0 new)" in again.stdout
    assert (out / "summary.json").read_bytes() == (runs / "random" / "summary.json").read_bytes()


@pytest.mark.slow
def test_ctrl_c_during_a_command_is_one_line(reference_data, tmp_path, monkeypatch):
    original = runner_module.append_line

    def append_then_interrupt(path, line):
        original(path, line)
        raise KeyboardInterrupt

    monkeypatch.setattr(runner_module, "append_line", append_then_interrupt)
    result = invoke(*run_args(reference_data, tmp_path / "x"))
    assert result.exit_code == 130 and "--resume" in result.stderr and "Traceback" not in result.output


def test_compare_writes_markdown(runs, tmp_path):
    out = tmp_path / "cmp.md"
    result = invoke("compare", runs / "random", runs / "oracle", "--out", out)
    assert result.exit_code == 0, result.output
    text = out.read_text()
    assert "McNemar" in text and "| all | 40 |" in text and "| L>=5 |" in text
    assert "Living room" in text
    random_sr = json.loads((runs / "random" / "summary.json").read_text())["all"]["sr"]
    assert f"+{100 * (1 - random_sr):.1f} [" in text  # oracle minus random


def test_table_rows_pair_every_run_against_the_reference(runs, tmp_path):
    out = tmp_path / "table1.md"
    result = invoke("table", runs / "random", runs / "oracle", "--against", runs / "random", "--out", out)
    assert result.exit_code == 0, result.output
    lines = out.read_text().splitlines()
    assert lines[0].startswith("| method | SR [95% CI] |") and "SR vs random" in lines[0]
    random_row, oracle_row = lines[2], lines[3]
    assert random_row.startswith("| random |") and random_row.endswith("| - | - |")  # the reference itself
    summary = json.loads((runs / "random" / "summary.json").read_text())["all"]
    assert f"| {100 * summary['sr']:.1f} [" in random_row
    assert oracle_row.startswith("| oracle | 100.0 [") and f"+{100 * (1 - summary['sr']):.1f} [" in oracle_row
    rows = json.loads(out.with_suffix(".json").read_text())["rows"]
    assert rows[1]["only_this"] == round(40 * (1 - summary["sr"])) and rows[1]["only_reference"] == 0
    assert rows[1]["holm_p"] == rows[1]["mcnemar_p"]  # one comparison: Holm leaves it
    missing = invoke("table", runs / "random", tmp_path / "nope")
    assert missing.exit_code != 0 and "no such run folder" in missing.output


@pytest.mark.slow
def test_report_writes_markdown_and_figures(runs, tmp_path):
    out = tmp_path / "report"
    result = invoke("report", runs / "random", "--out", out)
    assert result.exit_code == 0, result.output
    text = (out / "report.md").read_text()
    assert "## Table 1" in text and "## Table 2" in text and "(sr_spl_by_room.png)" in text
    assert "## Termination" in text and "| ran_out_never_detected |" in text
    # How the agent moves: its turn balance, counted here from the records' actions.
    actions = [step["action"] for record in read_jsonl(runs / "random" / "episodes.jsonl")
               for step in record["steps"]]
    left, right = actions.count(ACTIONS.index("RotateLeft")), actions.count(ACTIONS.index("RotateRight"))
    assert "## How the agents move" in text and "### random" in text
    assert f"| RotateLeft / turns % | {100 * left / (left + right):.1f} |" in text
    for name in ("sr_spl_by_room.png", "length_by_outcome.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    first = {p.name: p.read_bytes() for p in out.iterdir()}
    assert invoke("report", runs / "random", "--out", out).exit_code == 0
    assert {p.name: p.read_bytes() for p in out.iterdir()} == first


@pytest.mark.slow
def test_error_cases_are_one_line(runs, reference_data, tmp_path, monkeypatch):
    data = reference_data
    one_line_error(invoke(*run_args(data, tmp_path / "a", "walker")), "unknown agent")
    one_line_error(invoke("run", "--split", "holdout", "--agent", "random", "--data-dir", data),
                   "unknown split")
    one_line_error(invoke("run", "--agent", "random", "--data-dir", data, "--scenes",
                          "FloorPlan230"), "unknown scene FloorPlan230")
    one_line_error(invoke(*run_args(data, tmp_path / "b", "dita")),
                   "dita cannot run", "frame features", "mjolnir-o", "random", "oracle")
    one_line_error(invoke(*run_args(data, tmp_path / "c", "mjolnir-o", "--policy",
                                    tmp_path / "none.safetensors")), "no such policy checkpoint")
    one_line_error(invoke(*run_args(data, tmp_path / "d", "random", "--policy", "x")),
                   "does not apply")
    one_line_error(invoke(*run_args(data, runs / "random", "random", "--seed", 3)), "other settings", "seed")
    one_line_error(invoke(*run_args(data, runs / "random", "random", "--resume", "--seed", 3)),
                   "other settings", "seed")
    one_line_error(invoke(*run_args(data, tmp_path / "e", "random", "--per-scene", 0)),
                   "per-scene")
    one_line_error(invoke("compare", runs / "random", tmp_path), "not a run folder")
    one_line_error(invoke("report", tmp_path / "nothing"), "no such run folder")
    monkeypatch.setattr(registry, "checkpoint_roots", lambda: [tmp_path / "checkpoints"])
    one_line_error(invoke(*run_args(data, tmp_path / "f", "mjolnir-o")),
                   "checkpoints/mjolnir-o/policy.safetensors",
                   "ditaeval train --agent mjolnir-o")
    for folder in "abcdef":  # no error left files behind
        assert not (tmp_path / folder).exists()


def test_rerunning_a_finished_run_prints_its_results_and_changes_nothing(runs, reference_data):
    folder = runs / "random"
    before = {name: (folder / name).read_bytes() for name in (*RESULT_FILES, "manifest.json")}
    result = invoke(*run_args(reference_data, folder))
    assert result.exit_code == 0, result.output
    assert "was already complete" in result.output and "nothing was run" in result.output
    summary = json.loads(before["summary.json"])
    assert f"{100 * summary['all']['sr']:.1f} [" in result.output
    assert {name: (folder / name).read_bytes() for name in before} == before


def test_an_unfinished_run_without_resume_is_refused(reference_data, tmp_path):
    config = RunConfig(split="test", agent="random", per_scene=PER_SCENE, data_dir=str(reference_data))
    with pytest.raises(KeyboardInterrupt):
        run(config, out=tmp_path / "half", progress=False, on_record=Interrupt(5))
    one_line_error(invoke(*run_args(reference_data, tmp_path / "half")), "unfinished run", "--resume")
    result = invoke(*run_args(reference_data, tmp_path / "half", "random", "--resume"))
    assert result.exit_code == 0, result.output
    (tmp_path / "half" / "summary.json").unlink()  # a kill between the last episode and the summary
    one_line_error(invoke(*run_args(reference_data, tmp_path / "half")), "every episode but no readable summary",
                   "--resume")


@pytest.mark.parametrize("columns", [80, 120])
def test_run_output_fits_the_terminal_and_splits_no_number(reference_data, tmp_path, monkeypatch, columns):
    monkeypatch.chdir(tmp_path)
    out = Path("runs") / "random"
    result = CliRunner().invoke(app, [str(a) for a in run_args(reference_data, out)],
                                env={"COLUMNS": str(columns)})
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert all(len(line) <= columns for line in lines), max(lines, key=len)
    summary = json.loads((out / "summary.json").read_text())
    for group in (summary["all"], summary["L>=5"], *summary["per_room"].values()):
        sr_low, sr_high = group["sr_ci"]
        assert f"{100 * group['sr']:.1f} [{100 * sr_low:.1f}, {100 * sr_high:.1f}]" in result.stdout
    assert str(out / "tables.md") in result.stdout


def test_unfinished_run_is_refused_by_compare(reference_data, tmp_path, runs):
    config = RunConfig(split="test", agent="random", per_scene=PER_SCENE, data_dir=str(reference_data))
    with pytest.raises(KeyboardInterrupt):
        run(config, out=tmp_path / "half", progress=False, on_record=Interrupt(5))
    one_line_error(invoke("compare", tmp_path / "half", runs / "random"), "--resume")


def test_default_out_folder_name(reference_data, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = invoke("run", "--agent", "oracle", "--data-dir", reference_data, "--per-scene", 3)
    assert result.exit_code == 0, result.output
    assert (Path("runs") / "oracle-test-s0" / "summary.json").is_file()


@pytest.mark.slow
def test_killed_process_resumes_to_identical_files(reference_data, tmp_path):
    """SIGKILL a real `ditaeval run` once it has logged episodes, then --resume it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    args = ["--agent", "oracle", "--data-dir", str(reference_data), "--per-scene", "2500"]
    killed = tmp_path / "killed"
    mark = f"DITAEVAL_TEST_KILLED_RUN={tmp_path}"  # inherited by its evaluation processes
    process = subprocess.Popen([sys.executable, "-m", "ditaeval.cli", "run", *args, "--batch-size", "1",
                                "--out", str(killed), "--jobs", "2"], stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL,
                               env={**os.environ, "OMP_NUM_THREADS": "1", "DITAEVAL_TEST_KILLED_RUN": str(tmp_path)})
    log = killed / "episodes.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and process.poll() is None:
        if log.is_file() and log.stat().st_size > 0:
            break
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()
    if sys.platform == "linux":  # its spawned evaluation process (2500 episodes: two) ends with it
        deadline = time.monotonic() + 30
        while processes_with(mark) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not processes_with(mark), "an evaluation process outlived the killed run"
    logged = len(log.read_text().splitlines())
    assert 0 < logged < 2500 and not (killed / "summary.json").exists(), "the run ended before the kill"
    resumed = invoke("run", *args, "--resume", "--out", killed)
    assert resumed.exit_code == 0, resumed.output
    whole = invoke("run", *args, "--out", tmp_path / "whole")
    assert whole.exit_code == 0, whole.output
    for name in RESULT_FILES:
        assert (killed / name).read_bytes() == (tmp_path / "whole" / name).read_bytes(), name


def _copy_run(source: Path, target: Path) -> Path:
    target.mkdir()
    for name in (*RESULT_FILES, "manifest.json"):
        (target / name).write_bytes((source / name).read_bytes())
    return target


@pytest.mark.parametrize("command", ["report", "compare", "failures"])
def test_run_files_of_the_wrong_shape_are_one_line(runs, reference_data, tmp_path, command):
    lines = (runs / "random" / "episodes.jsonl").read_text().splitlines()
    not_a_manifest = _copy_run(runs / "random", tmp_path / "manifest-list")
    (not_a_manifest / "manifest.json").write_text("[1, 2]\n")
    not_records = _copy_run(runs / "random", tmp_path / "records-list")
    (not_records / "episodes.jsonl").write_text("[1, 2]\n")
    keyless = _copy_run(runs / "random", tmp_path / "keyless")
    first = json.loads(lines[0])
    del first["key"]
    (keyless / "episodes.jsonl").write_text("\n".join([json.dumps(first), *lines[1:]]) + "\n")
    cases = [(not_a_manifest, "not a ditaeval run manifest"),
             (not_records, "line 1 is not an episode record"), (keyless, "lacks 'key'")]
    for folder, message in cases:
        before = {p.name: p.read_bytes() for p in folder.iterdir()}
        args = {"report": ["report", folder, "--out", tmp_path / "report"],
                "compare": ["compare", runs / "random", folder],
                "failures": ["failures", folder, "--data-dir", reference_data]}[command]
        one_line_error(invoke(*args), str(folder), message)
        assert {p.name: p.read_bytes() for p in folder.iterdir()} == before


def test_bad_batch_size_split_and_out_path_are_one_line(reference_data, tmp_path):
    out = tmp_path / "run"
    one_line_error(invoke(*run_args(reference_data, out, "random", "--batch-size", 0)),
                   "--batch-size", "greater than or equal to 1")
    one_line_error(invoke("run", "--split", "nope", "--scenes", "FloorPlan227", "--data-dir",
                          reference_data, "--per-scene", 2, "--out", out), "unknown split 'nope'")
    assert not out.exists()
    a_file = tmp_path / "notes.txt"
    a_file.write_text("keep me\n")
    one_line_error(invoke(*run_args(reference_data, a_file, "random")), str(a_file))
    assert a_file.read_text() == "keep me\n"
