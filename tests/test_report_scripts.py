"""The report scripts' tables: scripts/navigation_table.py (one row per training of the
navigation screening, from the agent's own run, its oracle-stop run and the latter's
`ditaeval failures` files), scripts/navigation_goal.py (the study's goal checked on runs),
scripts/navigation_verdict.py (the screening's rule over
`ditaeval table --method`'s JSON) and scripts/seed_trainings.py (how each training seed was
made, from training.json); and that README's tables over training seeds are reports/seeds/'s.

The runs are synthetic (tests/test_method_level.py's writers); the failure counts and the
action mix are written as `ditaeval failures` lays them out, with designed values. The
trainings are the shipped checkpoints' folders.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from test_method_level import scene_records, write_run

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "navigation_table.py"


@pytest.fixture(scope="module")
def navigation_table():
    spec = importlib.util.spec_from_file_location("navigation_table", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def write_training(folder: Path, own_wins: list[int], oracle_wins: list[int]) -> Path:
    """own/ and oracle/ runs of 16 episodes, and oracle/'s failure counts and action mix."""
    write_run(folder / "own", scene_records(own_wins, "mjolnir-o"), "own")
    oracle = write_run(folder / "oracle", scene_records(oracle_wins, "mjolnir-o+oracle-stop"), "oracle")
    counts = [("all", "stuck_on_obstacle", 3), ("all", "wandering", 1), ("all", "missed_stop", 0),
              ("Kitchen", "stuck_on_obstacle", 9)]  # a room's row is not the overall count
    pd.DataFrame([{"agent": "mjolnir-o+oracle-stop", "room": room, "category": category, "count": count,
                   "share": 0.0} for room, category, count in counts]).to_csv(oracle / "failure_counts.csv",
                                                                              index=False)
    mix = [("all", "all_steps", 0.125, 0.8125, 0.625), ("all", "after_first_sight", 0.5, 0.5, 0.5),
           ("failed", "all_steps", 0.5, 0.5, 0.5)]
    pd.DataFrame([{"agent": "mjolnir-o+oracle-stop", "group": group, "scope": scope,
                   "rotate_left_of_turns": left, "blocked_move_share": blocked,
                   "distinct_states_per_step": distinct} for group, scope, left, blocked, distinct in mix]
                 ).to_csv(oracle / "action_mix.csv", index=False)
    return folder


def test_a_row_reads_both_runs_and_the_oracle_runs_failures(navigation_table, tmp_path):
    folder = write_training(tmp_path / "arm-s1", [4, 2, 0, 2], [4, 4, 2, 2])
    # own: 8 of 16 succeed (SR 50.0), SPL (1 + .5 + 1 + .5 + 1 + .5 + 1 + .5) / 16 = 37.5;
    # oracle: 12 of 16 (75.0); failures 4, 3 of them stuck; every oracle step's mix as written.
    expected = ["arm-s1", "50.0", "37.5", "75.0", "75.0 (3 of 4)", "81.2", "12.5", "0.62"]
    assert navigation_table.row("arm-s1", *navigation_table.run_folders(str(folder))) == expected
    named = navigation_table.run_folders(f"{folder / 'own'},{folder / 'oracle'}")
    assert named == (folder / "own", folder / "oracle")


@pytest.mark.slow
def test_the_script_prints_one_markdown_row_per_training(tmp_path):
    first = write_training(tmp_path / "a", [4, 4, 4, 4], [4, 4, 4, 4])
    second = write_training(tmp_path / "b", [0, 0, 0, 0], [1, 0, 0, 0])
    result = subprocess.run([sys.executable, str(SCRIPT), f"a={first}", f"b={second / 'own'},{second / 'oracle'}"],
                            capture_output=True, text=True, check=True)
    lines = result.stdout.splitlines()
    assert lines[0].startswith("| training | SR % | SPL % | oracle-stop SR %") and len(lines) == 4
    assert lines[2].startswith("| a | 100.0 | 75.0 | 100.0 |") and lines[3].startswith("| b | 0.0 | 0.0 | 6.2 |")
    usage = subprocess.run([sys.executable, str(SCRIPT), "no-equals-sign"], capture_output=True, text=True)
    assert usage.returncode != 0 and "NAME=FOLDER" in usage.stderr


def test_the_navigation_goal_reads_each_goal_off_the_runs(tmp_path):
    """scripts/navigation_goal.py: SR and SPL against their targets, the stuck share against
    half of the shipped run's, and each turn's share of the turns."""
    lever = write_training(tmp_path / "lever", [0, 0, 0, 0], [4, 4, 4, 2]) / "oracle"  # SR 87.5
    pd.DataFrame([{"agent": "mjolnir-o+oracle-stop", "room": "all", "category": category, "count": count,
                   "share": 0.0} for category, count in (("stuck_on_obstacle", 1), ("wandering", 3))]
                 ).to_csv(lever / "failure_counts.csv", index=False)  # stuck 1 of 4
    agent = write_training(tmp_path / "agent", [0, 0, 0, 0], [4, 2, 2, 2]) / "oracle"  # SR 62.5, SPL 46.9
    shipped = write_training(tmp_path / "shipped", [0, 0, 0, 0], [0, 0, 0, 0]) / "oracle"  # stuck 3 of 4
    script = ROOT / "scripts" / "navigation_goal.py"
    printed = subprocess.run([sys.executable, str(script), str(lever), str(agent), str(shipped)],
                             capture_output=True, text=True, check=True).stdout
    rows = [[cell.strip() for cell in line.strip("|").split("|")] for line in printed.splitlines()[2:]]
    assert [row[1:] for row in rows] == [
        ["SR >= 80.0", rows[0][2], "yes"], ["SR >= 70.0", rows[1][2], "no"], ["SPL >= 25.0", rows[2][2], "yes"],
        ["stuck share of the failures <= 37.5 (half of the shipped 75.0 (3 of 4))", "25.0 (1 of 4)", "yes"],
        ["each turn >= 10.0 of the turns", "RotateLeft 12.5", "yes"],
        ["each turn >= 10.0 of the turns", "RotateLeft 12.5", "yes"]]
    assert rows[0][2].startswith("87.5 [") and rows[1][2].startswith("62.5 [") and rows[2][2].startswith("46.9 [")
    usage = subprocess.run([sys.executable, str(script), str(lever)], capture_output=True, text=True)
    assert usage.returncode != 0 and "navigation_goal.py" in usage.stderr


@pytest.mark.slow
def test_seed_trainings_reads_each_training_json(tmp_path):
    script = ROOT / "scripts" / "seed_trainings.py"
    folders = [ROOT / "checkpoints" / "dita", ROOT / "checkpoints" / "mjolnir-o"]
    result = subprocess.run([sys.executable, str(script), *map(str, folders)], capture_output=True, text=True,
                            check=True)
    lines = result.stdout.splitlines()
    assert len(lines) == 4 and lines[0].startswith("| training | agent | seed | preset | episodes |")
    for line, folder in zip(lines[2:], folders, strict=True):
        record = json.loads((folder / "training.json").read_text())
        cells = [cell.strip() for cell in line.strip("|").split("|")]
        assert cells[1:5] == [record["training"]["agent"], "0", "reduced", str(record["steps"]["episodes"])]
        assert cells[5] == f"{100 * record['best_val_sr']:.1f} ({record['best_episodes']})"
        assert cells[6] == record["gcn_dtype"] == "bfloat16"
        assert float(cells[7]) == pytest.approx(record["cpu_seconds"] / 3600, abs=0.005)
    missing = subprocess.run([sys.executable, str(script), str(tmp_path)], capture_output=True, text=True)
    assert missing.returncode != 0 and f"no training.json in {tmp_path}" in missing.stderr


def report_section(markdown: str, title: str) -> str:
    """The table under ``## title`` of a report's markdown (up to the next blank line)."""
    heading = f"## {title}\n\n"
    assert heading in markdown, f"no section {title!r}"
    return markdown.split(heading, 1)[1].split("\n\n", 1)[0].rstrip("\n")


def test_the_readme_shows_the_seed_reports_method_tables():
    """README's tables over training seeds are those of reports/seeds/ (the methods' rows and
    DITA - MJOLNIR-o), not copies typed by hand that go stale when the reports are made again."""
    readme = (ROOT / "README.md").read_text()
    for report, title in (("table1-methods.md", "Methods over training seeds"),
                          ("compare-dita-vs-mjolnir-o.md", "Difference of the means over training seeds")):
        table = report_section((ROOT / "reports" / "seeds" / report).read_text(), title)
        assert table.count("\n") >= 2 and table in readme, title


def test_the_navigation_verdict_applies_the_screening_rule(tmp_path):
    """Both seeds above the control with Holm p < 0.05: yes; one seed below: no; one seed
    paired of two: not yet if it passes, no if it fails (the second cannot rescue it). The
    table is `ditaeval table --method`'s JSON of synthetic runs."""
    from typer.testing import CliRunner

    from ditaeval.cli import app

    designs = {"control": [[0, 0, 0, 0], [1, 0, 0, 0]], "better": [[4, 4, 4, 4], [4, 4, 3, 4]],
               "mixed": [[4, 4, 4, 4], [0, 0, 0, 0]], "single": [[4, 4, 4, 4]],
               "single-even": [[0, 0, 0, 0]]}
    methods = []
    for arm, seeds in designs.items():
        folders = [write_run(tmp_path / f"{arm}-s{k + 1}", scene_records(wins, "mjolnir-o"), f"{arm}-{k}")
                   for k, wins in enumerate(seeds)]
        methods += ["--method", f"{arm}={','.join(map(str, folders))}"]
    result = CliRunner().invoke(app, ["table", *methods, "--against", "control", "--out", str(tmp_path / "oracle.md")])
    assert result.exit_code == 0, result.output
    script = ROOT / "scripts" / "navigation_verdict.py"
    printed = subprocess.run([sys.executable, str(script), str(tmp_path / "oracle.json")], capture_output=True,
                             text=True, check=True).stdout
    rows = {cells[0]: cells for cells in ([c.strip() for c in line.strip("|").split("|")]
                                          for line in printed.splitlines()[2:])}
    assert list(rows) == ["better", "mixed", "single", "single-even"]
    # better: 16 of 16 and 15 of 16 against 0 and 1 of 16 (McNemar 2 / 2^16 and 2 / 2^14 before Holm)
    assert rows["better"][1] == "2" and rows["better"][2].startswith("+100.0 [") and rows["better"][4] == "yes"
    assert "; +87.5 [" in rows["better"][2] and rows["better"][3].count("; ") == 1  # one p per seed
    assert rows["mixed"][4] == "no" and "; -6.2 [" in rows["mixed"][2]
    assert rows["single"][1] == "1" and rows["single"][2].startswith("+100.0 [") and rows["single"][4] == "not yet"
    even = rows["single-even"]
    assert even[1] == "1" and even[2].startswith("+0.0 [") and even[4] == "no"
    usage = subprocess.run([sys.executable, str(script)], capture_output=True, text=True)
    assert usage.returncode != 0 and "navigation_verdict.py" in usage.stderr
