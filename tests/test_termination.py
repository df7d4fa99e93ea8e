"""Termination metrics on constructed episode records, every expected value worked out by hand.

The five episodes (T = length):
  A  dita, T=4, never detected; the policy drew Done at t=2 (not a veto: undetected); ran out.
  B  dita, T=4, detected from t=1, never visible; Done at t=3 (judge_stop): Done too far.
  C  dita, T=5, detected from t=1, visible at t=2 where the judge vetoed the policy's Done,
     vetoed again at t=3 (not visible), fused Done at t=4 (visible): success.
  D  oracle, T=3, no policy (policy_action -1), detected at t=1, Done at t=2 (visible): success.
  E  random, T=3, detected at t=1 only, Done at t=2 with nothing detected: Done on nothing.
"""

from __future__ import annotations

import numpy as np
import pytest

from ditaeval.evaluate.metrics import summarize, tables_csv, termination_markdown
from ditaeval.evaluate.termination import (
    TERMINATION_CATEGORIES,
    after_first,
    episode_termination,
    first_true,
    mean_where,
    termination_category,
    termination_columns,
    termination_metrics,
)
from ditaeval.viewer.app import termination_lines

MOVE, DONE = 0, 5


def step(t, action=MOVE, detected=False, visible=False, decision="undetected", policy_action=None):
    return {"t": t, "state": f"0.00|0.00|0|{t}", "action": action, "p_lambda": 0.1, "p_d": None,
            "decision": decision, "policy_action": action if policy_action is None else policy_action,
            "detected": detected, "visible": visible}


def record(id, steps, agent, success=False, room="Kitchen", optimal=4):
    return {"id": id, "key": f"FloorPlan1/{id}", "scene": "FloorPlan1" if room == "Kitchen" else "FloorPlan301",
            "room": room, "target": "Mug", "index": id, "start": steps[0]["state"],
            "optimal_length": optimal, "max_steps": 10, "seed": 1, "agent": agent, "steps": steps,
            "final_state": steps[-1]["state"], "success": success, "length": len(steps),
            "spl": 0.0, "ended_by": "done" if steps[-1]["action"] == DONE else "max_steps"}


def never_seen():
    return record(0, [step(0), step(1), step(2, policy_action=DONE), step(3)], "dita")


def stopped_too_far():
    return record(1, [step(0), step(1, detected=True, decision="judge_go"),
                      step(2, detected=True, decision="judge_go"),
                      step(3, action=DONE, detected=True, decision="judge_stop")], "dita", optimal=6)


def vetoed_then_succeeded():
    return record(2, [step(0), step(1, detected=True, decision="judge_go"),
                      step(2, detected=True, visible=True, decision="judge_go", policy_action=DONE),
                      step(3, detected=True, decision="judge_go", policy_action=DONE),
                      step(4, action=DONE, detected=True, visible=True, decision="fused",
                           policy_action=MOVE)], "dita", success=True, optimal=5)


def oracle_episode():
    return record(3, [step(0, decision="oracle", policy_action=-1),
                      step(1, detected=True, decision="oracle", policy_action=-1),
                      step(2, action=DONE, detected=True, visible=True, decision="oracle",
                           policy_action=-1)], "oracle", success=True, room="Bedroom", optimal=3)


def random_episode():
    return record(4, [step(0, decision="random"), step(1, detected=True, decision="random"),
                      step(2, action=DONE, decision="random")], "random", room="Bedroom")


def all_records():
    return [never_seen(), stopped_too_far(), vetoed_then_succeeded(), oracle_episode(), random_episode()]


def test_first_true_and_masked_means():
    assert first_true([False, True, True]) == 1 and first_true([False, False]) == -1
    assert first_true([]) == -1
    assert mean_where([1, 2, 6], [True, False, True]) == 3.5
    assert mean_where([1, 2], [False, False]) is None
    assert after_first(np.array([2, -1, 0]), np.array([4, 3, 5])) == {
        "episodes": 2, "mean_first_step": 1.0, "mean_steps_to_end": 3.5,
        "mean_share_of_length": 0.75}  # (2/4 + 5/5) / 2


@pytest.mark.parametrize("flags, category", [
    ((True, False, True, True, True), "stopped_at_target"),  # visible wins over not detected
    ((True, False, False, True, False), "done_on_nothing"),
    ((True, True, False, True, False), "done_too_far"),
    ((False, False, False, True, True), "ran_out_after_visible"),
    ((False, False, False, True, False), "ran_out_after_detected"),
    ((False, False, False, False, False), "ran_out_never_detected"),
])
def test_category_decision_order(flags, category):
    assert termination_category(*flags) == category


@pytest.mark.parametrize("make, expected", [
    (never_seen, {"first_detected": -1, "first_visible": -1, "steps_after_detected": None,
                  "steps_after_visible": None, "has_policy": True, "policy_done": 1, "done_taken": 0,
                  "done_on_nothing": 0, "done_too_far": 0, "vetoes": 0, "vetoes_visible": 0,
                  "fused": 0, "category": "ran_out_never_detected"}),
    (stopped_too_far, {"first_detected": 1, "first_visible": -1, "steps_after_detected": 3,
                       "steps_after_visible": None, "has_policy": True, "policy_done": 1,
                       "done_taken": 1, "done_on_nothing": 0, "done_too_far": 1, "vetoes": 0,
                       "vetoes_visible": 0, "fused": 0, "category": "done_too_far"}),
    (vetoed_then_succeeded, {"first_detected": 1, "first_visible": 2, "steps_after_detected": 4,
                             "steps_after_visible": 3, "has_policy": True, "policy_done": 2,
                             "done_taken": 1, "done_on_nothing": 0, "done_too_far": 0, "vetoes": 2,
                             "vetoes_visible": 1, "fused": 1, "category": "stopped_at_target"}),
    (oracle_episode, {"first_detected": 1, "first_visible": 2, "steps_after_detected": 2,
                      "steps_after_visible": 1, "has_policy": False, "policy_done": 0,
                      "done_taken": 1, "done_on_nothing": 0, "done_too_far": 0, "vetoes": 0,
                      "vetoes_visible": 0, "fused": 0, "category": "stopped_at_target"}),
    (random_episode, {"first_detected": 1, "first_visible": -1, "steps_after_detected": 2,
                      "steps_after_visible": None, "has_policy": True, "policy_done": 1,
                      "done_taken": 1, "done_on_nothing": 1, "done_too_far": 0, "vetoes": 0,
                      "vetoes_visible": 0, "fused": 0, "category": "done_on_nothing"}),
])
def test_one_episode(make, expected):
    figures = episode_termination(make())
    assert {name: figures[name] for name in expected} == expected


def test_group_of_the_five_episodes():
    m = termination_metrics(termination_columns(all_records()))
    assert m == {
        "n": 5,
        "ever_detected": {"episodes": 4, "share": 0.8},  # B C D E
        "ever_visible": {"episodes": 2, "share": 0.4, "sr": 1.0},  # C D, both succeeded
        # first sight at t=1 in B C D E; steps to the end 3 4 2 2; shares 3/4 4/5 2/3 2/3
        "after_first_detected": {"episodes": 4, "mean_first_step": 1.0, "mean_steps_to_end": 2.75,
                                 "mean_share_of_length": 0.720833},
        # first visible at t=2 in C (3 of 5 steps left) and D (1 of 3)
        "after_first_visible": {"episodes": 2, "mean_first_step": 2.0, "mean_steps_to_end": 2.0,
                                "mean_share_of_length": 0.466667},
        # with a policy: A B C E, policy Done draws 1 + 1 + 2 + 1; Done taken in B C D E
        "done_calls": {"episodes_with_policy": 4, "policy_done_per_episode": 1.25,
                       "done_taken_per_episode": 0.8},
        "done_on_nothing": {"episodes": 1, "share": 0.2},  # E
        "done_too_far": {"episodes": 1, "share": 0.2},  # B
        "judge_vetoes": {"steps": 2, "at_visible": 1, "episodes": 1, "share": 0.2, "per_episode": 0.4},
        "fused_done": {"episodes": 1, "share": 0.2},  # C
        "categories": {"stopped_at_target": 2, "done_on_nothing": 1, "done_too_far": 1,
                       "ran_out_after_visible": 0, "ran_out_after_detected": 0,
                       "ran_out_never_detected": 1},
    }


def test_empty_group_and_oracle_only_group():
    empty = termination_metrics(termination_columns([]))
    assert empty["n"] == 0 and empty["ever_visible"] == {"episodes": 0, "share": None, "sr": None}
    assert empty["done_calls"]["policy_done_per_episode"] is None
    assert set(empty["categories"]) == set(TERMINATION_CATEGORIES)
    oracle = termination_metrics(termination_columns([oracle_episode()]))
    assert oracle["done_calls"] == {"episodes_with_policy": 0, "policy_done_per_episode": None,
                                    "done_taken_per_episode": 1.0}


def test_summary_groups_tables_and_csv():
    records = [{**r, "agent": "x"} for r in all_records()]  # one agent: one row label
    summary = summarize(records, resamples=20)
    termination = summary["termination"]
    assert termination["all"]["n"] == 5 and set(termination["per_room"]) == {"Bedroom", "Kitchen"}
    bedroom = termination["per_room"]["Bedroom"]  # D (oracle) and E (random)
    assert bedroom["ever_visible"] == {"episodes": 1, "share": 0.5, "sr": 1.0}
    assert bedroom["done_calls"] == {"episodes_with_policy": 1, "policy_done_per_episode": 1.0,
                                     "done_taken_per_episode": 1.0}
    long = termination["L>=5"]  # B (L=6) and C (L=5)
    assert long["n"] == 2 and long["after_first_detected"]["mean_steps_to_end"] == 3.5
    assert set(termination["per_scene"]) == {"FloorPlan1", "FloorPlan301"}
    assert termination["per_target"]["Mug"] == termination["all"]

    rows = termination_markdown([summary]).splitlines()
    assert rows[2] == ("| x | All | 5 | 4 (80.0%) | 2 (40.0%) | 100.0% | 2.8 (72.1%) "
                       "| 2.0 (46.7%) | 1.25 | 0.80 | 1 (20.0%) | 1 (20.0%) | 2 in 1 (20.0%) "
                       "| 1 (20.0%) |")
    assert rows[3].startswith("| x | Bedroom | 2 | 2 (100.0%) | 1 (50.0%) | 100.0% |")
    assert len(rows) == 2 + 3  # header, rule, All, Bedroom, Kitchen
    csv = tables_csv([summary]).splitlines()
    termination_rows = [line for line in csv if line.startswith("termination,")]
    assert len(termination_rows) == 4 * 22  # all, L>=5, 2 rooms x 16 figures + 6 categories
    assert csv[-len(termination_rows):] == termination_rows  # after Tables 1 and 2
    for line in ("termination,x,all,sr_given_visible,1.000000,,,2",
                 "termination,x,all,share_after_visible,0.466667,,,2",
                 "termination,x,all,policy_done_per_episode,1.250000,,,4",
                 "termination,x,all,category:done_too_far,0.200000,,,5",
                 "termination,x,Bedroom,first_visible_step,2.000000,,,1"):
        assert line in termination_rows, line


def test_viewer_panel_lines():
    assert termination_lines(vetoed_then_succeeded()) == [
        "termination: **stopped_at_target** (Done with the target visible (success))",
        "first sight (target detected): step 1 · first visible: step 2",
        "policy Done calls: 2 · Done taken: 1 · fused Done: 1",
        "judge vetoes: 2 (1 with the target visible)"]
    lines = termination_lines(oracle_episode())
    assert lines[2] == "policy Done calls: n/a (no policy) · Done taken: 1 · fused Done: 0"
    assert termination_lines(never_seen())[1] == "first sight (target detected): never · first visible: never"
