"""Failure categories on constructed episode logs (one test per category and per tie rule)."""

from __future__ import annotations

import pandas as pd
import pytest

from ditaeval.errors import DitaevalError
from ditaeval.evaluate.action_mix import action_mix_table
from ditaeval.evaluate.failures import (
    FAILURE_CATEGORIES,
    GoalRegion,
    blocked_move_share,
    categorize,
    categorize_records,
    category_counts,
    examples,
    goal_region,
    write_failure_report,
)

MOVE, DONE = 0, 5
WIDE, NARROW = 40, 3  # goal positions of a wide and of a narrow goal region


def step(t, action=MOVE, detected=False, visible=False, decision="undetected", policy_action=None):
    return {"t": t, "state": f"0.00|0.00|0|{t}", "action": action, "p_lambda": 0.1, "p_d": None,
            "decision": decision, "policy_action": action if policy_action is None else policy_action,
            "detected": detected, "visible": visible}


def record(steps, ended_by, success=False, id=0, room="Kitchen", scene="FloorPlan21", agent="dita"):
    return {"id": id, "key": f"{scene}/{id}", "scene": scene, "room": room, "target": "Mug",
            "index": id, "start": steps[0]["state"], "optimal_length": 4, "max_steps": len(steps),
            "seed": 1, "agent": agent, "steps": steps,
            # Where the last action led: Done stays put, a move goes on (blocked only if told).
            "final_state": steps[-1]["state"] if ended_by == "done" else "9.00|9.00|0|0",
            "success": success, "length": len(steps), "spl": 0.0, "ended_by": ended_by}


def test_judge_veto_policy_done_at_visible_state_overruled():
    steps = [step(0), step(1, detected=True, visible=True, decision="judge_go", policy_action=DONE),
             step(2)]
    assert categorize(record(steps, "max_steps"), WIDE) == "judge_veto"


def test_judge_veto_wins_over_a_later_wrong_done():
    steps = [step(0, detected=True, visible=True, decision="judge_go", policy_action=DONE),
             step(1, action=DONE, detected=True, decision="judge_stop")]
    assert categorize(record(steps, "done"), WIDE) == "judge_veto"


def test_judge_go_at_a_visible_state_without_policy_done_is_no_veto():
    steps = [step(0, detected=True, visible=True, decision="judge_go", policy_action=MOVE), step(1)]
    assert categorize(record(steps, "max_steps"), WIDE) == "missed_stop"


def test_policy_done_vetoed_where_target_not_visible_is_no_veto():
    steps = [step(0, detected=True, decision="judge_go", policy_action=DONE), step(1)]
    assert categorize(record(steps, "max_steps"), WIDE) == "did_not_approach"


def test_stopped_on_nothing():
    steps = [step(0, detected=True), step(1, action=DONE, decision="policy")]
    assert categorize(record(steps, "done"), WIDE) == "stopped_on_nothing"


def test_stopped_too_early_detected_but_not_visible():
    steps = [step(0), step(1, action=DONE, detected=True, decision="fused")]
    assert categorize(record(steps, "done"), NARROW) == "stopped_too_early"


def test_done_after_passing_a_visible_state_is_a_stopping_error():
    steps = [step(0, detected=True, visible=True, decision="judge_stop"),
             step(1, action=DONE, detected=True, decision="fused")]
    assert categorize(record(steps, "done"), WIDE) == "stopped_too_early"


def test_missed_stop_visible_then_ran_out():
    steps = [step(0), step(1, detected=True, visible=True, decision="judge_stop"), step(2)]
    assert categorize(record(steps, "max_steps"), NARROW) == "missed_stop"


def test_needs_precise_path_narrow_goal_region():
    steps = [step(0), step(1, detected=True), step(2, detected=True)]
    assert categorize(record(steps, "max_steps"), NARROW) == "needs_precise_path"
    assert categorize(record(steps, "max_steps"), NARROW, narrow_goal_positions=2) == "did_not_approach"


def test_did_not_approach_wide_goal_region():
    steps = [step(0), step(1, detected=True), step(2)]
    assert categorize(record(steps, "max_steps"), WIDE) == "did_not_approach"


def _stuck_steps(blocked_moves: int, free_moves: int):
    """Undetected first step, then the target detected: ``blocked_moves`` MoveAheads that
    leave the state as it was, then ``free_moves`` that change it (the last one leads to
    the record's ``final_state``)."""
    steps = [step(0)]
    state = "0.00|0.25|0|0"
    for t in range(1, 1 + blocked_moves + free_moves):
        steps.append({**step(t, detected=True), "state": state})
        if t > blocked_moves:  # a move that went through: the next step is elsewhere
            state = f"0.00|{0.25 * (t + 1):.2f}|0|0"
    return steps


def test_stuck_on_obstacle_most_moves_after_first_sight_blocked():
    stuck = record(_stuck_steps(blocked_moves=3, free_moves=1), "max_steps")
    assert blocked_move_share(stuck) == pytest.approx(3 / 4)  # the last move went through
    assert categorize(stuck, WIDE) == "stuck_on_obstacle"
    assert categorize(stuck, NARROW) == "stuck_on_obstacle"  # the agent's error comes first
    assert categorize(stuck, WIDE, stuck_share=0.8) == "did_not_approach"
    moving = record(_stuck_steps(blocked_moves=1, free_moves=3), "max_steps")
    assert blocked_move_share(moving) == pytest.approx(1 / 4)
    assert categorize(moving, WIDE) == "did_not_approach"
    # Moves before the first detection do not count; no move after it: no share.
    turning = record([step(0), step(1, detected=True, action=2)], "max_steps")
    assert blocked_move_share(turning) is None and categorize(turning, WIDE) == "did_not_approach"
    assert blocked_move_share(record([step(0), step(1)], "max_steps")) is None


def test_never_detected():
    steps = [step(0), step(1), step(2)]
    assert categorize(record(steps, "max_steps"), NARROW) == "never_detected"


@pytest.mark.parametrize("bad", [
    lambda r: r.update(success=True),
    lambda r: r.update(steps=[]),
    lambda r: r.pop("steps"),
    lambda r: r["steps"][-1].pop("visible"),
    lambda r: r.update(ended_by="timeout"),
])
def test_bad_records_are_refused_with_one_line(bad):
    rec = record([step(0), step(1)], "max_steps")
    bad(rec)
    with pytest.raises(DitaevalError) as err:
        categorize(rec, WIDE)
    assert "\n" not in str(err.value)


def test_inconsistent_done_logs_are_refused():
    visible_done = record([step(0), step(1, action=DONE, detected=True, visible=True)], "done")
    with pytest.raises(DitaevalError, match="inconsistent"):
        categorize(visible_done, WIDE)
    not_done = record([step(0), step(1)], "done")
    with pytest.raises(DitaevalError, match="inconsistent"):
        categorize(not_done, WIDE)


def _mixed_records():
    made = [
        record([step(0, detected=True, visible=True, decision="judge_go", policy_action=DONE), step(1)],
               "max_steps", id=0, room="Kitchen"),
        record([step(0), step(1, action=DONE, decision="policy")], "done", id=1, room="Kitchen"),
        record([step(0), step(1, action=DONE, detected=True)], "done", id=2, room="Bedroom",
               scene="FloorPlan321"),
        record([step(0, detected=True, visible=True), step(1)], "max_steps", id=3, room="Bedroom",
               scene="FloorPlan321"),
        record(_stuck_steps(3, 1), "max_steps", id=8, room="Kitchen"),
        record([step(0, detected=True), step(1)], "max_steps", id=4, room="Kitchen", scene="FloorPlan22"),
        record([step(0, detected=True), step(1)], "max_steps", id=5, room="Kitchen"),
        record([step(0), step(1)], "max_steps", id=6, room="Kitchen"),
        record([step(0, detected=True, visible=True), step(1, action=DONE, detected=True, visible=True)],
               "done", success=True, id=7, room="Kitchen"),
    ]
    regions = {("FloorPlan21", "Mug"): GoalRegion(states=90, positions=WIDE),
               ("FloorPlan22", "Mug"): GoalRegion(states=6, positions=NARROW),
               ("FloorPlan321", "Mug"): GoalRegion(states=90, positions=WIDE)}
    return made, regions


def test_every_failed_episode_gets_exactly_one_category_and_counts_sum():
    records, regions = _mixed_records()
    failures = categorize_records(records, regions)
    assert failures["id"].tolist() == [0, 1, 2, 3, 4, 5, 6, 8]  # the success is left out
    order = {name: index for index, name in enumerate(FAILURE_CATEGORIES)}
    assert sorted(failures["category"], key=order.get) == list(FAILURE_CATEGORIES)
    assert failures.set_index("id").loc[8, "category"] == "stuck_on_obstacle"
    counts = category_counts(failures)
    overall = counts[counts["room"] == "all"]
    assert overall["count"].sum() == 8
    assert overall["share"].sum() == pytest.approx(1.0)
    kitchen = counts[counts["room"] == "Kitchen"].set_index("category")
    assert kitchen["count"].sum() == 6
    assert kitchen.loc["stopped_too_early", "count"] == 0
    assert examples(failures)["needs_precise_path"] == [4]


def _report(out, records, regions, name="tiny"):
    failures = categorize_records(records, regions)
    return write_failure_report(out, failures, category_counts(failures), action_mix_table(records), name, 10)


@pytest.mark.slow
def test_report_files_are_written(tmp_path):
    records, regions = _mixed_records()
    paths = _report(tmp_path, records, regions)
    for path in paths:
        assert path.is_file() and path.stat().st_size > 0
    markdown = (tmp_path / "failures.md").read_text()
    for category in FAILURE_CATEGORIES:
        assert f"`{category}`" in markdown
    table = pd.read_csv(tmp_path / "failures.csv")
    assert len(table) == 8 and set(table["category"]) == set(FAILURE_CATEGORIES)
    stuck = table.set_index("id").loc[8]
    assert stuck["blocked_move_share"] == pytest.approx(0.75)
    # Its 5 steps stand in 2 distinct states (4 moves, the first 3 blocked); it never turned.
    assert stuck["distinct_states_per_step"] == pytest.approx(2 / 5) and pd.isna(stuck["rotate_left_of_turns"])
    first = (tmp_path / "failures.png").read_bytes()
    _report(tmp_path, records, regions)
    assert (tmp_path / "failures.png").read_bytes() == first  # byte-stable


def test_the_report_shows_how_each_agent_moves(tmp_path):
    records, regions = _mixed_records()
    never_seen, seen_at_start = records[7], records[5]  # episodes 6 and 4
    never_seen["steps"][0]["action"], never_seen["steps"][1]["action"] = 1, 2  # RotateLeft, RotateRight
    seen_at_start["steps"][1]["action"] = 2  # RotateRight, after first sight
    _report(tmp_path, records, regions)
    mix = pd.read_csv(tmp_path / "action_mix.csv").set_index(["agent", "group", "scope"])
    every = mix.loc[("dita", "all", "all_steps")]
    assert every["episodes"] == 9 and every["steps"] == 21
    assert every["RotateLeft"] == pytest.approx(round(1 / 21, 6))
    assert every["rotate_left_of_turns"] == pytest.approx(round(1 / 3, 6))
    after = mix.loc[("dita", "all", "after_first_sight")]
    assert after["RotateRight"] == pytest.approx(round(1 / 15, 6)) and after["RotateLeft"] == 0
    assert after["rotate_left_of_turns"] == 0  # after first sight it turned right only
    assert mix.loc[("dita", "failed", "all_steps"), "episodes"] == 8
    markdown = (tmp_path / "failures.md").read_text()
    assert "## How the agents move" in markdown and "| RotateLeft / turns % | 33.3 | 0.0 | 0.0 |" in markdown


def test_goal_region_of_the_real_scene(reference_data, cache_dir):
    from ditaeval.world.source import World

    scene = World.open(reference_data, cache_dir).load("FloorPlan227")
    region = goal_region(scene, "Television")
    assert 0 < region.positions <= region.states
    assert region.area_m2 == pytest.approx(region.positions * 0.0625)


def test_a_run_without_failures_still_gets_its_report(tmp_path):
    records, regions = _mixed_records()
    successes = [r for r in records if r["success"]]
    assert categorize_records(successes, regions).empty
    _report(tmp_path, successes, regions, "perfect")
    assert "0 failed episodes" in (tmp_path / "failures.md").read_text()
    assert (tmp_path / "failures.png").stat().st_size > 0


@pytest.mark.slow
def test_failures_command_on_a_real_run(tmp_path, reference_data, cache_dir):
    """`ditaeval failures RUN` on a random-agent run: one category per failure, sums match."""
    import json

    from typer.testing import CliRunner

    from ditaeval.cli import app
    from ditaeval.evaluate.runner import RunConfig, run

    out = tmp_path / "run"
    run(RunConfig(split=None, agent="random", scenes=["FloorPlan227"], per_scene=6, seed=3,
                  data_dir=str(reference_data), bootstrap_resamples=50), out=out, batch_size=4,
        cache_dir=cache_dir, progress=False)
    result = CliRunner().invoke(app, ["failures", str(out), "--json", "--cache-dir", str(cache_dir)])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    summary = json.loads((out / "summary.json").read_text())
    failed = summary["all"]["n"] - summary["all"]["successes"]
    assert report["failures"] == failed > 0
    overall = [row for row in report["counts"] if row["room"] == "all"]
    assert sum(row["count"] for row in overall) == failed
    table = pd.read_csv(out / "failures.csv")
    assert len(table) == failed and table["id"].is_unique
    assert (out / "failures.md").is_file() and (out / "failures.png").is_file()
    assert {row["group"] for row in report["action_mix"]} == {"all", "failed"}
    mix = pd.read_csv(out / "action_mix.csv")
    lengths = [json.loads(line)["length"] for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert mix.loc[mix["scope"] == "all_steps", "steps"].iloc[0] == sum(lengths)  # every step counted
    printed = CliRunner().invoke(app, ["failures", str(out), "--cache-dir", str(cache_dir)],
                                 env={"COLUMNS": "80"})
    assert printed.exit_code == 0 and "never_detected" in printed.output
    assert "how random moves" in printed.output and "RotateLeft / turns" in printed.output
    # At most 80 columns, but for a line holding one word alone: the run's path, kept whole.
    assert all(len(line) <= 80 or len(line.split()) == 1 for line in printed.output.splitlines())
    summary["all"]["successes"] += 1
    (out / "summary.json").write_text(json.dumps(summary))
    stale = CliRunner().invoke(app, ["failures", str(out), "--cache-dir", str(cache_dir)])
    assert stale.exit_code == 2 and "counts" in stale.output
    (out / "summary.json").write_text("{not json")
    broken = CliRunner().invoke(app, ["failures", str(out), "--cache-dir", str(cache_dir)])
    assert broken.exit_code == 2 and "summary.json: not valid JSON text" in broken.output


def test_failures_command_refuses_a_missing_run(tmp_path):
    from typer.testing import CliRunner

    from ditaeval.cli import app

    result = CliRunner().invoke(app, ["failures", str(tmp_path / "nope")])
    assert result.exit_code == 2
    assert "not a run folder" in result.output


def test_failures_command_refuses_a_negative_example_count(tmp_path, reference_data, cache_dir):
    from typer.testing import CliRunner

    from ditaeval.cli import app
    from ditaeval.evaluate.runner import RunConfig, run

    out = tmp_path / "run"
    run(RunConfig(split=None, agent="random", scenes=["FloorPlan227"], per_scene=2, seed=3,
                  data_dir=str(reference_data), bootstrap_resamples=50), out=out, batch_size=2,
        cache_dir=cache_dir, progress=False)
    before = sorted(p.name for p in out.iterdir())
    result = CliRunner().invoke(app, ["failures", str(out), "--examples", "-1",
                                      "--cache-dir", str(cache_dir)])
    assert result.exit_code == 2, result.output
    assert result.stderr.strip().startswith("error: Invalid value for '--examples': Input should be "
                                            "greater than or equal to 0")
    assert sorted(p.name for p in out.iterdir()) == before
