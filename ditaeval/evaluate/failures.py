"""Why did an episode fail? One category per failed episode, read from its log.

A failed episode is a record of ``episodes.jsonl`` (schema in docs/ARCHITECTURE.md) with
``success == false``. ``categorize`` walks the decision order below and returns the first
category that applies, so every failed episode gets exactly one category. The order puts
the most specific, most actionable explanation first: an error of the judge, then errors
of stopping (the paper's subject), then errors of navigation, refined by the scene.

1. ``judge_veto``: at some step the target was visible, the policy alone chose Done
   (``policy_action == 5``) and the judge overruled it (``decision == "judge_go"``). With
   the same draws the policy alone would have succeeded at that step.
2. ``stopped_on_nothing``: the episode ended by Done and the target was not detected at
   the Done state (not in objects_bb at all).
3. ``stopped_too_early``: the episode ended by Done while the target was detected but not
   visible, i.e. farther than 1.5 m (a Done at a visible state is a success).
4. ``missed_stop``: the episode ran out of steps although the target was visible at some
   step (the agent could have taken Done there and succeeded).
5. ``stuck_on_obstacle``: the episode ran out of steps, the target was detected at some
   step but never visible, and from the first detection on at least ``stuck_share``
   (default half) of the agent's MoveAhead actions were blocked: the state did not change
   (something stood in the way). The agent saw the target and kept walking into what was
   between them: its observation after a blocked move is the one before it, so a policy
   that does not remember its last move repeats it.
6. ``needs_precise_path``: the episode ran out of steps, the target was detected at some
   step but never visible, and the goal region of (scene, target) is narrow: its goal
   states (where the target is visible) cover at most ``narrow_goal_positions`` of the
   scene's 0.25 m grid positions (default 20, i.e. 1.25 m^2: under a fifth of the ~7 m^2
   disc of radius 1.5 m from which an unobstructed object is visible). The paper's
   failure case: the agent sees the target but must reach a small patch of floor to be
   close enough (built-in kitchens FloorPlan31-35, generator v3, world seed 0: 4 of 27
   (scene, target) pairs are narrow by this rule, 10-19 positions; the real FloorPlan227:
   none, its goal regions cover 50-117).
7. ``did_not_approach``: the episode ran out of steps, the target was detected at some
   step but never visible (and its goal region is not narrow).
8. ``never_detected``: the episode ran out of steps and the target was never detected.

Beside the categories the report shows how each agent moves (``action_mix.py``): its
action mix over all steps and after first sight, the RotateLeft share of its turns, its
distinct states per step and its blocked MoveAhead share, for all and for failed
episodes, so a one-handed or cycling agent shows in any run.

Consequences of the order: an episode that passed a visible state and later took Done
far from the target is a stopping error (2 or 3), not a missed stop; a judge veto wins
over every other explanation. Visibility and detection are read from the steps only
(``steps[t]["state"]`` is where the agent could act); the state after the last action of
an episode that ran out is not counted, since no Done could be taken there.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ditaeval.errors import DitaevalError
from ditaeval.evaluate.action_mix import blocked_moves, episode_motion, first_sight, mix_markdown
from ditaeval.evaluate.formatting import percent
from ditaeval.evaluate.run_folder import validate_record
from ditaeval.evaluate.terminal import markdown_table
from ditaeval.io import atomic_write_bytes, atomic_write_text
from ditaeval.world.classes import CLASS_INDEX, ROOM_LABELS, ROOMS
from ditaeval.world.episodes import goal_states
from ditaeval.world.scene import DONE, GRID_STEP

FAILURE_CATEGORIES: tuple[str, ...] = (
    "judge_veto",
    "stopped_on_nothing",
    "stopped_too_early",
    "missed_stop",
    "stuck_on_obstacle",
    "needs_precise_path",
    "did_not_approach",
    "never_detected",
)
CATEGORY_LABELS = {
    "judge_veto": "judge vetoed a correct Done",
    "stopped_on_nothing": "Done, target not detected",
    "stopped_too_early": "Done, target detected but farther than 1.5 m",
    "missed_stop": "target visible at some step, ran out of steps",
    "stuck_on_obstacle": "target detected, never visible, most moves after first sight blocked",
    "needs_precise_path": "target seen, narrow goal region never reached",
    "did_not_approach": "target detected, never visible (did not approach)",
    "never_detected": "target never detected",
}
DEFAULT_NARROW_GOAL_POSITIONS = 20
DEFAULT_STUCK_SHARE = 0.5


def blocked_move_share(record: dict) -> float | None:
    """Of the MoveAhead actions from the first step with the target detected on, the share
    that left the state unchanged (blocked); None when no such move was taken. A step's
    next state is the next step's ``state``, the last step's the record's ``final_state``."""
    first = first_sight(record)
    if first is None:
        return None
    blocked = blocked_moves(record, first)
    return sum(blocked) / len(blocked) if blocked else None


@dataclass(frozen=True)
class GoalRegion:
    """Where the target of (scene, target) counts as found.

    states:    number of goal states (target visible)
    positions: number of distinct grid positions among them
    area_m2:   positions * 0.25 m * 0.25 m, the floor area the agent must reach
    """

    states: int
    positions: int

    @property
    def area_m2(self) -> float:
        return self.positions * GRID_STEP * GRID_STEP


def goal_region(scene, target: str) -> GoalRegion:
    """The goal region of ``target`` (a class name) in ``scene``."""
    goals = goal_states(scene, CLASS_INDEX[target])
    return GoalRegion(states=int(len(goals)), positions=int(len(np.unique(scene.state_grid[goals]))))


def goal_regions(world, records: list[dict]) -> dict[tuple[str, str], GoalRegion]:
    """Goal regions of every (scene, target) that occurs in ``records``."""
    pairs = sorted({(r["scene"], r["target"]) for r in records})
    return {(scene, target): goal_region(world.load(scene), target) for scene, target in pairs}


def categorize(record: dict, goal_positions: int,
               narrow_goal_positions: int = DEFAULT_NARROW_GOAL_POSITIONS,
               stuck_share: float = DEFAULT_STUCK_SHARE) -> str:
    """The failure category of one failed episode (see the module docstring for the order).

    record:                one episodes.jsonl record with ``success == false``
    goal_positions:        grid positions covered by the goal states of (scene, target)
    narrow_goal_positions: a goal region with at most this many positions is narrow
    stuck_share:           ``blocked_move_share`` from which a run-out episode is stuck
    """
    validate_record(record, f"episode {record.get('id', '?')}")
    if record["success"]:
        raise DitaevalError(f"episode {record['id']} succeeded; only failed episodes have a "
                            "failure category")
    steps = record["steps"]
    if not steps:
        raise DitaevalError(f"episode {record['id']} has no steps; the log is truncated")
    visible = np.array([bool(s["visible"]) for s in steps])
    detected = np.array([bool(s["detected"]) for s in steps])
    vetoed = [bool(s["visible"]) and s["policy_action"] == DONE and s["decision"] == "judge_go"
              for s in steps]
    if any(vetoed):
        return "judge_veto"
    if record["ended_by"] == "done":
        last = steps[-1]
        if last["action"] != DONE:
            raise DitaevalError(f"episode {record['id']} ended by Done but its last action is "
                                f"{last['action']}; the log is inconsistent")
        if last["visible"]:
            raise DitaevalError(f"episode {record['id']} took Done at a visible state but is "
                                "logged as a failure; the log is inconsistent")
        return "stopped_too_early" if last["detected"] else "stopped_on_nothing"
    if visible.any():
        return "missed_stop"
    if detected.any():
        blocked = blocked_move_share(record)
        if blocked is not None and blocked >= stuck_share:
            return "stuck_on_obstacle"
        return "needs_precise_path" if goal_positions <= narrow_goal_positions else "did_not_approach"
    return "never_detected"


def categorize_records(records: list[dict], regions: dict[tuple[str, str], GoalRegion],
                       narrow_goal_positions: int = DEFAULT_NARROW_GOAL_POSITIONS,
                       stuck_share: float = DEFAULT_STUCK_SHARE) -> pd.DataFrame:
    """One row per failed episode: id, key, scene, room, target, agent, category, goal
    stats, the share of blocked moves after first sight (empty: none taken), and how it
    moved (``action_mix.episode_motion``: RotateLeft share of its turns, distinct states
    per step; empty where undefined)."""
    rows = []
    for record in records:
        if record.get("success"):
            continue
        region = regions[(record["scene"], record["target"])]
        rows.append({
            "id": int(record["id"]), "key": record.get("key", ""), "scene": record["scene"],
            "room": record["room"], "target": record["target"], "agent": record["agent"],
            "category": categorize(record, region.positions, narrow_goal_positions, stuck_share),
            "goal_positions": region.positions, "goal_states": region.states,
            "blocked_move_share": blocked_move_share(record), **episode_motion(record),
            "ended_by": record["ended_by"], "length": int(record.get("length", len(record["steps"]))),
            "optimal_length": int(record.get("optimal_length", -1)),
        })
    columns = ["id", "key", "scene", "room", "target", "agent", "category", "goal_positions",
               "goal_states", "blocked_move_share", "rotate_left_of_turns", "distinct_states_per_step",
               "ended_by", "length", "optimal_length"]
    return pd.DataFrame(rows, columns=columns).sort_values("id", kind="stable").reset_index(drop=True)


def category_counts(failures: pd.DataFrame) -> pd.DataFrame:
    """Counts and shares per agent and room, plus an ``all`` room, every category listed.

    Columns: agent, room, category, count, share (count / failures of that agent and room).
    """
    rows = []
    for agent in sorted(failures["agent"].unique()):
        of_agent = failures[failures["agent"] == agent]
        rooms = [room for room in ROOMS if room in set(of_agent["room"])]
        rooms += sorted(set(of_agent["room"]) - set(ROOMS))
        for room in [*rooms, "all"]:
            part = of_agent if room == "all" else of_agent[of_agent["room"] == room]
            for category in FAILURE_CATEGORIES:
                count = int((part["category"] == category).sum())
                rows.append({"agent": agent, "room": room, "category": category, "count": count,
                             "share": round(count / len(part), 6) if len(part) else 0.0})
    return pd.DataFrame(rows, columns=["agent", "room", "category", "count", "share"])


def category_cells(counts: pd.DataFrame, agent: str) -> tuple[list[str], list[list[str]]]:
    """The agent's category table (rows of ``category_counts``): headers (category, then the
    rooms and ``all``) and one row per category of "count (share%)" cells, in decision order.
    The markdown page and the terminal print the same cells."""
    part = counts[counts["agent"] == agent]
    rooms = list(dict.fromkeys(part["room"]))
    cell = {(row["room"], row["category"]): f"{row['count']} ({percent(row['share'])}%)"
            for row in part.to_dict("records")}
    rows = [[category, *(cell[(room, category)] for room in rooms)] for category in FAILURE_CATEGORIES]
    return ["category", *(ROOM_LABELS.get(room, room) for room in rooms)], rows


def examples(failures: pd.DataFrame, per_category: int = 5) -> dict[str, list[int]]:
    """The first ``per_category`` episode ids of each category (ids ascending)."""
    return {category: failures.loc[failures["category"] == category, "id"].head(per_category).tolist()
            for category in FAILURE_CATEGORIES}


def save_figure(figure, path: Path) -> None:
    """Write a matplotlib figure as PNG atomically, without metadata (byte-stable)."""
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=120, metadata={"Software": None})
    plt.close(figure)
    atomic_write_bytes(path, buffer.getvalue())


def failure_figure(counts: pd.DataFrame):
    """Grouped horizontal bars: share of each category among the failures, per room."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    agents = sorted(counts["agent"].unique())
    if not agents:
        figure, axis = plt.subplots(figsize=(5, 2))
        axis.text(0.5, 0.5, "no failed episodes", ha="center", va="center")
        axis.set_axis_off()
        return figure
    figure, axes = plt.subplots(1, len(agents), figsize=(7 * len(agents), 4.2), squeeze=False)
    for axis, agent in zip(axes[0], agents, strict=True):
        part = counts[counts["agent"] == agent]
        rooms = list(dict.fromkeys(part["room"]))
        height = 0.8 / len(rooms)
        positions = np.arange(len(FAILURE_CATEGORIES))
        for k, room in enumerate(rooms):
            shares = part[part["room"] == room].set_index("category").loc[list(FAILURE_CATEGORIES),
                                                                          "share"]
            axis.barh(positions + k * height, shares.to_numpy() * 100, height=height,
                      label=ROOM_LABELS.get(room, room))
        axis.set_yticks(positions + 0.4 - height / 2, FAILURE_CATEGORIES)
        axis.invert_yaxis()
        axis.set_xlabel("share of failed episodes (%)")
        axis.set_title(f"failure categories: {agent}")
        axis.legend(fontsize=8)
    figure.tight_layout()
    return figure


def failure_markdown(failures: pd.DataFrame, counts: pd.DataFrame, mix: pd.DataFrame, run_name: str,
                     narrow_goal_positions: int, per_category: int = 5,
                     stuck_share: float = DEFAULT_STUCK_SHARE) -> str:
    """The markdown page: decision order, counts and shares per room, example ids, and each
    agent's action mix (``mix``: ``action_mix.action_mix_table`` of the run's records)."""
    lines = [f"# Failure analysis: {run_name}", "",
             f"{len(failures)} failed episodes, one category each, assigned in this order "
             "(the first that applies):", ""]
    for number, category in enumerate(FAILURE_CATEGORIES, start=1):
        lines.append(f"{number}. `{category}`: {CATEGORY_LABELS[category]}")
    lines += ["", f"Narrow goal region: at most {narrow_goal_positions} grid positions "
              f"({narrow_goal_positions * GRID_STEP * GRID_STEP:.3f} m^2) where the target is "
              f"visible. Stuck: at least {100 * stuck_share:g}% of the MoveAhead actions from the "
              "first detection on were blocked (the state did not change); `blocked_move_share` "
              "in failures.csv.", ""]
    for agent in sorted(counts["agent"].unique()):
        headers, rows = category_cells(counts, agent)
        lines += [f"## {agent}", "", markdown_table(headers, [[f"`{row[0]}`", *row[1:]] for row in rows])]
        of_agent = failures[failures["agent"] == agent]
        lines += ["Example episodes (open with `ditaeval view episode ID --run RUN`):", ""]
        for category, ids in examples(of_agent, per_category).items():
            lines.append(f"- `{category}`: {', '.join(map(str, ids)) if ids else '-'}")
        lines.append("")
    lines += mix_markdown(mix, "action_mix.csv")
    lines += ["![failure categories](failures.png)", ""]
    return "\n".join(lines)


def write_failure_report(out_dir: Path, failures: pd.DataFrame, counts: pd.DataFrame, mix: pd.DataFrame,
                         run_name: str, narrow_goal_positions: int,
                         stuck_share: float = DEFAULT_STUCK_SHARE) -> list[Path]:
    """Write failures.md, failures.csv (per episode), failure_counts.csv, action_mix.csv
    (``action_mix.action_mix_table``) and failures.png."""
    out_dir = Path(out_dir)
    paths = [out_dir / "failures.md", out_dir / "failures.csv", out_dir / "failure_counts.csv",
             out_dir / "action_mix.csv", out_dir / "failures.png"]
    atomic_write_text(paths[0], failure_markdown(failures, counts, mix, run_name, narrow_goal_positions,
                                                 stuck_share=stuck_share))
    atomic_write_text(paths[1], failures.to_csv(index=False, lineterminator="\n"))
    atomic_write_text(paths[2], counts.to_csv(index=False, lineterminator="\n"))
    atomic_write_text(paths[3], mix.to_csv(index=False, lineterminator="\n"))
    save_figure(failure_figure(counts), paths[4])
    return paths
