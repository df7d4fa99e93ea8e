"""How an agent moves: its action mix, its turn balance and how often it revisits states.

Read from the steps of episode records (schema in docs/ARCHITECTURE.md), so any run shows
whether its agent turns one way only (one-handed) or walks in circles and into walls
(cycling). Two scopes per episode: ``all_steps``, and ``after_first_sight``: the steps from
the first one with the target detected on (that step included; episodes that never detect
the target have none). Per scope, over a group of episodes:

- ``shares``: each action's share of the scope's steps (the order of ``ACTIONS``), pooled
  over the episodes;
- ``rotate_left_of_turns``: RotateLeft / (RotateLeft + RotateRight), pooled (0.5 is
  balanced; None without a turn);
- ``distinct_states_per_step``: per episode, the distinct ``state`` values of the scope's
  steps over its steps (1: never in the same pose twice), the mean over the episodes;
- ``blocked_move_share``: the MoveAhead steps whose next state is their own (blocked),
  pooled over the episodes (None without a MoveAhead). A step's next state is the next
  step's ``state``, the last step's the record's ``final_state``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pandas as pd

from ditaeval.evaluate.formatting import percent
from ditaeval.evaluate.terminal import markdown_table
from ditaeval.evaluate.termination import first_true
from ditaeval.world.scene import ACTIONS, MOVE_AHEAD, ROTATE_LEFT, ROTATE_RIGHT

SCOPES = ("all_steps", "after_first_sight")
SCOPE_LABELS = {"all_steps": "all steps", "after_first_sight": "after first sight"}
GROUPS = ("all", "failed")  # every episode of the agent, its failed ones
DIGITS = 6
# What the report shows of an agent's mix: (group, scope, column header).
REPORT_COLUMNS = (("all", "all_steps", "all steps"), ("all", "after_first_sight", "after sight"),
                  ("failed", "after_first_sight", "failed, after sight"))


def first_sight(record: dict) -> int | None:
    """The first step index with the target detected; None when never."""
    index = first_true([step["detected"] for step in record["steps"]])
    return None if index < 0 else index


def scope_start(record: dict, scope: str) -> int | None:
    """The first step of ``scope`` in the episode (None: the scope has no step)."""
    if scope not in SCOPES:
        raise ValueError(f"unknown scope {scope!r}: use one of {', '.join(SCOPES)}")
    return 0 if scope == "all_steps" else first_sight(record)


def next_states(record: dict) -> list[str]:
    """The state after each step's action: the next step's ``state``, then ``final_state``."""
    return [step["state"] for step in record["steps"][1:]] + [record["final_state"]]


def blocked_moves(record: dict, first: int = 0) -> list[bool]:
    """For each MoveAhead from step ``first`` on: whether it was blocked (the state stayed)."""
    steps, after = record["steps"], next_states(record)
    return [steps[t]["state"] == after[t] for t in range(first, len(steps)) if steps[t]["action"] == MOVE_AHEAD]


def turn_left_share(actions: list[int]) -> float | None:
    """RotateLeft over the rotations among ``actions``; None without a rotation."""
    left, right = actions.count(ROTATE_LEFT), actions.count(ROTATE_RIGHT)
    return left / (left + right) if left + right else None


def distinct_states_per_step(record: dict, first: int = 0) -> float | None:
    """Distinct states of the steps from ``first`` on, over their number (None: no step)."""
    states = [step["state"] for step in record["steps"][first:]]
    return len(set(states)) / len(states) if states else None


@dataclass(frozen=True)
class ActionMix:
    """The figures of one scope over a group of episodes (see the module docstring).

    episodes: the episodes with a step in the scope; steps: their steps in it.
    """

    episodes: int
    steps: int
    shares: tuple[float, ...] | None
    rotate_left_of_turns: float | None
    distinct_states_per_step: float | None
    blocked_move_share: float | None

    def to_row(self) -> dict:
        """The flat row of ``action_mix.csv`` (action shares under the action names)."""
        shares = self.shares or (None,) * len(ACTIONS)
        return {"episodes": self.episodes, "steps": self.steps, **dict(zip(ACTIONS, shares, strict=True)),
                "rotate_left_of_turns": self.rotate_left_of_turns,
                "distinct_states_per_step": self.distinct_states_per_step,
                "blocked_move_share": self.blocked_move_share}


def _rounded(value: float | None) -> float | None:
    return None if value is None else round(value, DIGITS)


def action_mix(records: list[dict], scope: str = "all_steps") -> ActionMix:
    """The action mix of ``records`` in ``scope``; shares and means rounded to 6 digits."""
    actions: list[int] = []
    distinct: list[float] = []
    blocked: list[bool] = []
    for record in records:
        first = scope_start(record, scope)
        if first is None or first >= len(record["steps"]):
            continue
        actions += [step["action"] for step in record["steps"][first:]]
        distinct.append(distinct_states_per_step(record, first))
        blocked += blocked_moves(record, first)
    if not actions:
        return ActionMix(0, 0, None, None, None, None)
    shares = tuple(round(actions.count(a) / len(actions), DIGITS) for a in range(len(ACTIONS)))
    return ActionMix(episodes=len(distinct), steps=len(actions), shares=shares,
                     rotate_left_of_turns=_rounded(turn_left_share(actions)),
                     distinct_states_per_step=_rounded(sum(distinct) / len(distinct)),
                     blocked_move_share=_rounded(sum(blocked) / len(blocked) if blocked else None))


def group_records(records: list[dict], group: str) -> list[dict]:
    """The records of ``group``: ``all``, or ``failed`` (``success`` false)."""
    if group not in GROUPS:
        raise ValueError(f"unknown group {group!r}: use one of {', '.join(GROUPS)}")
    return list(records) if group == "all" else [r for r in records if not r["success"]]


def action_mix_table(records: list[dict]) -> pd.DataFrame:
    """One row per agent, group (all episodes, failed ones) and scope: the ``ActionMix``
    figures, agents sorted (``action_mix.csv``)."""
    rows = []
    for agent in sorted({r["agent"] for r in records}):
        of_agent = [r for r in records if r["agent"] == agent]
        for group in GROUPS:
            chosen = group_records(of_agent, group)
            for scope in SCOPES:
                rows.append({"agent": agent, "group": group, "scope": scope,
                             **action_mix(chosen, scope).to_row()})
    columns = ["agent", "group", "scope", "episodes", "steps", *ACTIONS, "rotate_left_of_turns",
               "distinct_states_per_step", "blocked_move_share"]
    return pd.DataFrame(rows, columns=columns)


def episode_motion(record: dict) -> dict:
    """Per-episode columns of failures.csv: the RotateLeft share of its turns and its
    distinct states per step, over the whole episode."""
    return {"rotate_left_of_turns": _rounded(turn_left_share([s["action"] for s in record["steps"]])),
            "distinct_states_per_step": _rounded(distinct_states_per_step(record))}


def _missing(value) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value))


def _share(value) -> str:
    """A share as percent with one decimal (``formatting.percent``); ``-`` where undefined."""
    return percent(None if _missing(value) else value)


def mix_cells(mix: pd.DataFrame, agent: str) -> tuple[list[str], list[list[str]]]:
    """The report's table of one agent's mix (rows of ``action_mix_table``): the headers (a
    label column, then ``REPORT_COLUMNS``) and rows of cells: each action's share (%), the
    RotateLeft share of turns (%), distinct states per step, the blocked MoveAhead share
    (%) and the episode and step counts. The markdown page and the terminal print the same
    cells (``terminal.markdown_table`` / ``text_table``)."""
    part = mix[mix["agent"] == agent].set_index(["group", "scope"])
    picked = [part.loc[(group, scope)] for group, scope, _ in REPORT_COLUMNS]
    rows = [[f"{name} %", *(_share(row[name]) for row in picked)] for name in ACTIONS]
    rows += [["RotateLeft / turns %", *(_share(row["rotate_left_of_turns"]) for row in picked)],
             ["distinct states / step", *("-" if _missing(row["distinct_states_per_step"])
                                          else f"{row['distinct_states_per_step']:.2f}" for row in picked)],
             ["blocked MoveAhead %", *(_share(row["blocked_move_share"]) for row in picked)],
             ["episodes", *(str(int(row["episodes"])) for row in picked)],
             ["steps", *(str(int(row["steps"])) for row in picked)]]
    return ["", *(header for *_, header in REPORT_COLUMNS)], rows


def mix_markdown(mix: pd.DataFrame, where: str) -> list[str]:
    """The "How the agents move" section of a markdown page: one table per agent of ``mix``
    (``action_mix_table``'s rows; ``mix_cells``), ``where`` naming the file that holds them."""
    lines = ["## How the agents move", "",
             "Action shares of the steps; after first sight: from the first step with the target "
             "detected on. RotateLeft / turns: 50% is balanced, near 0 or 100% one-handed; distinct "
             "states / step: 1 never revisits a pose, low values cycle; blocked MoveAhead: the "
             f"MoveAhead actions that left the state unchanged ({where}).", ""]
    for agent in sorted(mix["agent"].unique()):
        lines += [f"### {agent}", "", markdown_table(*mix_cells(mix, agent))]
    return lines


def json_rows(table: pd.DataFrame) -> list[dict]:
    """The rows of ``table`` for JSON: undefined figures (NaN) as null."""
    return [{key: None if _missing(value) else value for key, value in row.items()}
            for row in table.to_dict("records")]
