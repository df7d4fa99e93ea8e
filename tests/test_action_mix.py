"""How agents move (evaluate/action_mix.py) on hand-made episode records with known answers,
and the terminal report of ``ditaeval failures`` at 80 columns."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from ditaeval.evaluate.action_mix import (
    action_mix,
    action_mix_table,
    blocked_moves,
    distinct_states_per_step,
    first_sight,
    json_rows,
    mix_cells,
    next_states,
    turn_left_share,
)
from ditaeval.evaluate.failure_commands import report_text
from ditaeval.evaluate.failures import GoalRegion, categorize_records, category_counts

MOVE, LEFT, RIGHT, UP, DOWN, DONE = range(6)


def episode(moves, detected_from=None, success=False, agent="mjolnir-o", id=0, room="Kitchen"):
    """A record of (action, state) steps; the target detected from step ``detected_from`` on.
    ``moves`` ends with the final state: [(action, state), ..., final_state]."""
    *steps, final = moves
    made = [{"t": t, "state": state, "action": action, "p_lambda": 0.1, "p_d": None, "decision": "policy",
             "policy_action": action, "detected": detected_from is not None and t >= detected_from,
             "visible": False} for t, (action, state) in enumerate(steps)]
    return {"id": id, "key": f"FloorPlan21/{id}", "scene": "FloorPlan21", "room": room, "target": "Mug",
            "index": id, "start": steps[0][1], "optimal_length": 3, "max_steps": len(steps), "seed": 1,
            "agent": agent, "steps": made, "final_state": final, "success": success, "length": len(steps),
            "spl": 0.5 if success else 0.0, "ended_by": "done" if steps[-1][0] == DONE else "max_steps"}


# A one-handed agent that walks into walls after seeing the target (from step 2): 8 steps in
# 5 states, 4 of its 5 MoveAheads blocked (c -> c twice, e -> e twice; d -> e went through).
ONE_HANDED = episode([(RIGHT, "a"), (RIGHT, "b"), (MOVE, "c"), (MOVE, "c"), (RIGHT, "c"), (MOVE, "d"),
                      (MOVE, "e"), (MOVE, "e"), "e"], detected_from=2)
# A two-handed one that succeeds: 4 steps in 4 states, never blocked.
TWO_HANDED = episode([(LEFT, "p"), (RIGHT, "q"), (MOVE, "r"), (DONE, "s"), "s"], detected_from=1, success=True,
                     id=1)


def test_per_episode_figures():
    assert first_sight(ONE_HANDED) == 2 and first_sight(episode([(MOVE, "a"), "b"])) is None
    assert next_states(ONE_HANDED) == ["b", "c", "c", "c", "d", "e", "e", "e"]
    assert blocked_moves(ONE_HANDED) == [True, True, False, True, True]
    assert blocked_moves(ONE_HANDED, first=5) == [False, True, True]
    assert turn_left_share([RIGHT, RIGHT, MOVE]) == 0.0 and turn_left_share([LEFT, RIGHT]) == 0.5
    assert turn_left_share([MOVE, UP]) is None
    assert distinct_states_per_step(ONE_HANDED) == pytest.approx(5 / 8)
    assert distinct_states_per_step(ONE_HANDED, first=2) == pytest.approx(3 / 6)  # c, d, e
    assert distinct_states_per_step(ONE_HANDED, first=8) is None


def test_the_mix_of_a_group_pools_the_steps():
    overall = action_mix([ONE_HANDED, TWO_HANDED])
    assert (overall.episodes, overall.steps) == (2, 12)
    assert overall.shares == pytest.approx([6 / 12, 1 / 12, 4 / 12, 0, 0, 1 / 12], abs=1e-6)
    assert overall.rotate_left_of_turns == pytest.approx(1 / 5, abs=1e-6)
    assert overall.distinct_states_per_step == pytest.approx((5 / 8 + 4 / 4) / 2, abs=1e-6)
    assert overall.blocked_move_share == pytest.approx(4 / 6, abs=1e-6)  # 4 of the 6 MoveAheads
    after = action_mix([ONE_HANDED, TWO_HANDED], "after_first_sight")
    assert (after.episodes, after.steps) == (2, 9)  # 6 steps of the first, 3 of the second
    assert after.shares[MOVE] == pytest.approx(6 / 9, abs=1e-6) and after.rotate_left_of_turns == 0.0
    assert after.distinct_states_per_step == pytest.approx((3 / 6 + 3 / 3) / 2, abs=1e-6)
    assert after.blocked_move_share == pytest.approx(4 / 6, abs=1e-6)
    nothing = action_mix([episode([(MOVE, "a"), "b"])], "after_first_sight")
    assert (nothing.episodes, nothing.steps, nothing.shares, nothing.blocked_move_share) == (0, 0, None, None)
    with pytest.raises(ValueError, match="unknown scope"):
        action_mix([ONE_HANDED], "before")


def test_the_table_has_every_agent_group_and_scope():
    other = episode([(LEFT, "x"), (LEFT, "y"), "z"], agent="dita", id=2)
    table = action_mix_table([ONE_HANDED, TWO_HANDED, other])
    assert list(table[["agent", "group", "scope"]].itertuples(index=False, name=None)) == [
        (agent, group, scope) for agent in ("dita", "mjolnir-o") for group in ("all", "failed")
        for scope in ("all_steps", "after_first_sight")]
    rows = table.set_index(["agent", "group", "scope"])
    assert rows.loc[("mjolnir-o", "failed", "all_steps"), "episodes"] == 1  # the success is not in it
    assert rows.loc[("dita", "all", "all_steps"), "rotate_left_of_turns"] == 1.0
    assert rows.loc[("dita", "all", "after_first_sight"), "steps"] == 0  # never saw its target
    assert all(value is None or not (isinstance(value, float) and math.isnan(value))
               for row in json_rows(table) for value in row.values())


def test_the_report_cells_of_an_agent():
    headers, rows = mix_cells(action_mix_table([ONE_HANDED, TWO_HANDED]), "mjolnir-o")
    assert headers == ["", "all steps", "after sight", "failed, after sight"]
    cells = {row[0]: row[1:] for row in rows}
    assert cells["MoveAhead %"] == ["50.0", "66.7", "83.3"]
    assert cells["RotateLeft / turns %"] == ["20.0", "0.0", "0.0"]
    assert cells["distinct states / step"] == ["0.81", "0.75", "0.50"]
    assert cells["blocked MoveAhead %"] == ["66.7", "66.7", "80.0"]
    assert cells["episodes"] == ["2", "2", "1"] and cells["steps"] == ["12", "9", "6"]
    never_turned = mix_cells(action_mix_table([episode([(MOVE, "a"), "b"])]), "mjolnir-o")[1]
    assert {row[0]: row[1:] for row in never_turned}["RotateLeft / turns %"] == ["-", "-", "-"]


def test_the_terminal_report_fits_80_columns_without_cutting_a_number():
    """Four rooms, counts in the thousands and long example lists: the tables wrap, every
    figure printed stays whole."""
    rooms = ["Kitchen", "Living_Room", "Bedroom", "Bathroom"]
    records = [episode([(RIGHT, "a"), (MOVE, "b"), "b"], detected_from=k % 2 or None, id=k, room=rooms[k % 4])
               for k in range(40)]
    failures = categorize_records(records, {("FloorPlan21", "Mug"): GoalRegion(states=90, positions=40)})
    counts = category_counts(failures)
    counts["count"] = counts["count"] * 1013  # four-digit counts
    text = report_text(Path("runs/mjolnir-o-test-s0"), 40_520, failures, counts, action_mix_table(records), 40,
                       [Path("runs/failures.md")], 80)
    assert max(len(line) for line in text.splitlines()) <= 80
    words = set(re.split(r"[\s,]+", text))
    expected = {f"{n} ({100 * s:.1f}%)".split()[0] for n, s in zip(counts["count"], counts["share"], strict=True)}
    expected |= {f"({100 * s:.1f}%)" for s in counts["share"]}
    expected |= {str(i) for i in failures["id"]}  # every example id (40 asked per category)
    assert expected <= words
    assert "RotateLeft / turns %" in text and "how mjolnir-o moves" in text
