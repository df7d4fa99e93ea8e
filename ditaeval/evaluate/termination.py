"""Termination metrics: when an episode first saw its target, and how it stopped (or did not).

Everything is read from the steps of episode records (schema in docs/ARCHITECTURE.md). A
step's ``detected`` / ``visible`` describe its ``state``, the state *before* its action,
where the agent could act on it. The state after the last action (``final_state``) is not
counted: an episode that ran out of steps takes no action there, and Done does not move, so
an episode ended by Done ends in its Done step's state. Done ends an episode, so it is taken
at most once, at the last step. Steps count from 0 (``t``), as in the records.

Per episode (``episode_termination``):

- ``first_detected``: "first sight", the first ``t`` whose step has the target detected (in
  objects_bb); ``first_visible``: the first ``t`` with the target visible (in the visible
  map: within 1.5 m); -1 where never. The built-in world makes every visible state a
  detected one; offline AI2-THOR data need not (FloorPlan227 has visible states without the
  target's box), so there a first visible step may come before the first sight.
- ``steps_after_detected = length - first_detected``: the actions taken from the first sight
  on, that step's own and a final Done included (``length`` when the target is detected at
  the start); ``share_after_detected`` is that over ``length`` (the "navigate-to" share).
  Likewise ``steps_after_visible`` / ``share_after_visible`` from the first visible step.
- ``has_policy``: every step has ``policy_action >= 0`` (the oracle agent has none: -1).
  ``policy_done``: steps whose ``policy_action`` is Done, the policy's own Done choice with
  the episode's draw, whatever the agent then did (0 without a policy).
- ``done_taken``: steps whose ``action`` is Done (0 or 1).
- ``done_on_nothing``: Done taken with the target neither detected nor visible;
  ``done_too_far``: Done taken with the target detected but not visible (a Done at a
  visible state is the success).
- ``vetoes``: steps with decision ``judge_go`` and ``policy_action`` Done: the policy's draw
  was Done and DITA's judge said go on; ``vetoes_visible``: those at a visible state (the
  policy's Done would have succeeded there).
- ``fused``: steps with decision ``fused`` (Done because p_d + p_lambda >= the threshold).
- ``category``: one of ``TERMINATION_CATEGORIES``, the first that applies:
  ``stopped_at_target`` (Done at a visible state: the success), ``done_on_nothing``,
  ``done_too_far``; episodes that ran out of steps: ``ran_out_after_visible`` (visible at
  some step), ``ran_out_after_detected`` (detected at some step, never visible),
  ``ran_out_never_detected``.

``termination_metrics`` aggregates these over a group of episodes (pure functions of the
per-episode arrays); means and shares are over the episodes each section names.
"""

from __future__ import annotations

import math

import numpy as np

from ditaeval.world.scene import DONE

DIGITS = 6
TERMINATION_CATEGORIES: tuple[str, ...] = (
    "stopped_at_target",
    "done_on_nothing",
    "done_too_far",
    "ran_out_after_visible",
    "ran_out_after_detected",
    "ran_out_never_detected",
)
TERMINATION_LABELS = {
    "stopped_at_target": "Done with the target visible (success)",
    "done_on_nothing": "Done with the target neither detected nor visible",
    "done_too_far": "Done with the target detected but farther than 1.5 m",
    "ran_out_after_visible": "ran out of steps, target visible at some step",
    "ran_out_after_detected": "ran out of steps, target detected but never visible",
    "ran_out_never_detected": "ran out of steps, target never detected",
}
COLUMNS = ("success", "length", "first_detected", "first_visible", "has_policy", "policy_done",
           "done_taken", "done_on_nothing", "done_too_far", "vetoes", "vetoes_visible", "fused")


# -- one episode ---------------------------------------------------------------------------------
def first_true(flags) -> int:
    """Index of the first true entry of ``flags``; -1 if none."""
    flags = np.asarray(flags, dtype=bool)
    return int(np.argmax(flags)) if flags.any() else -1


def termination_category(done: bool, done_detected: bool, done_visible: bool, ever_detected: bool,
                         ever_visible: bool) -> str:
    """The first category of ``TERMINATION_CATEGORIES`` that applies (see the module docstring)."""
    if done:
        if done_visible:
            return "stopped_at_target"
        return "done_too_far" if done_detected else "done_on_nothing"
    if ever_visible:
        return "ran_out_after_visible"
    return "ran_out_after_detected" if ever_detected else "ran_out_never_detected"


def episode_termination(record: dict) -> dict:
    """The per-episode figures of the module docstring, from one record's steps."""
    steps = record["steps"]
    action = np.array([s["action"] for s in steps], dtype=np.int64)
    policy_action = np.array([s["policy_action"] for s in steps], dtype=np.int64)
    decision = np.array([s["decision"] for s in steps], dtype=object)
    detected = np.array([s["detected"] for s in steps], dtype=bool)
    visible = np.array([s["visible"] for s in steps], dtype=bool)
    length = len(steps)
    done = action == DONE
    vetoes = (decision == "judge_go") & (policy_action == DONE)
    has_policy = bool(length and (policy_action >= 0).all())
    first_detected, first_visible = first_true(detected), first_true(visible)
    figures = {
        "success": bool(record["success"]), "length": length,
        "first_detected": first_detected, "first_visible": first_visible,
        "steps_after_detected": length - first_detected if first_detected >= 0 else None,
        "steps_after_visible": length - first_visible if first_visible >= 0 else None,
        "has_policy": has_policy,
        "policy_done": int((policy_action == DONE).sum()) if has_policy else 0,
        "done_taken": int(done.sum()),
        "done_on_nothing": int((done & ~detected & ~visible).sum()),
        "done_too_far": int((done & detected & ~visible).sum()),
        "vetoes": int(vetoes.sum()), "vetoes_visible": int((vetoes & visible).sum()),
        "fused": int((decision == "fused").sum()),
    }
    last = length - 1
    figures["category"] = termination_category(
        bool(length and done[last]), bool(length and detected[last]), bool(length and visible[last]),
        first_detected >= 0, first_visible >= 0)
    return figures


def termination_columns(records: list[dict]) -> dict[str, np.ndarray]:
    """The per-episode figures of ``records`` as arrays [n] (``COLUMNS`` and ``category``)."""
    rows = [episode_termination(record) for record in records]
    columns = {name: np.array([row[name] for row in rows], dtype=np.int64) for name in COLUMNS}
    for name in ("success", "has_policy"):
        columns[name] = columns[name].astype(bool)
    columns["category"] = np.array([row["category"] for row in rows], dtype=object)
    return columns


# -- a group of episodes -------------------------------------------------------------------------
def _round(value: float | None) -> float | None:
    return None if value is None or math.isnan(value) else round(float(value), DIGITS)


def ratio(numerator: float, denominator: float) -> float | None:
    """numerator / denominator, rounded; None where the denominator is 0."""
    return _round(numerator / denominator) if denominator else None


def mean_where(values: np.ndarray, mask: np.ndarray) -> float | None:
    """The mean of ``values[mask]``, rounded; None where ``mask`` selects nothing."""
    mask = np.asarray(mask, dtype=bool)
    return _round(np.asarray(values, dtype=np.float64)[mask].mean()) if mask.any() else None


def after_first(first: np.ndarray, length: np.ndarray) -> dict:
    """From a first step on (``first >= 0``) to the end: episodes, mean first step, mean steps
    to the end (``length - first``) and the mean of their shares of ``length``."""
    seen = np.asarray(first) >= 0
    steps = np.asarray(length) - np.asarray(first)
    share = steps / np.maximum(np.asarray(length), 1)
    return {"episodes": int(seen.sum()), "mean_first_step": mean_where(first, seen),
            "mean_steps_to_end": mean_where(steps, seen),
            "mean_share_of_length": mean_where(share, seen)}


def episode_count(flags: np.ndarray, n: int) -> dict:
    """Episodes where ``flags`` holds and their share of the n episodes."""
    count = int(np.asarray(flags, dtype=bool).sum())
    return {"episodes": count, "share": ratio(count, n)}


def termination_metrics(columns: dict[str, np.ndarray]) -> dict:
    """The ``termination`` figures of ``summary.json`` for one group of n episodes."""
    n = int(len(columns["length"]))
    success, length = columns["success"], columns["length"]
    ever_detected, ever_visible = columns["first_detected"] >= 0, columns["first_visible"] >= 0
    with_policy = columns["has_policy"]
    vetoed = columns["vetoes"] > 0
    return {
        "n": n,
        "ever_detected": episode_count(ever_detected, n),
        "ever_visible": {**episode_count(ever_visible, n),
                         "sr": ratio(int((success & ever_visible).sum()), int(ever_visible.sum()))},
        "after_first_detected": after_first(columns["first_detected"], length),
        "after_first_visible": after_first(columns["first_visible"], length),
        "done_calls": {"episodes_with_policy": int(with_policy.sum()),
                       "policy_done_per_episode": mean_where(columns["policy_done"], with_policy),
                       "done_taken_per_episode": ratio(int(columns["done_taken"].sum()), n)},
        "done_on_nothing": episode_count(columns["done_on_nothing"] > 0, n),
        "done_too_far": episode_count(columns["done_too_far"] > 0, n),
        "judge_vetoes": {"steps": int(columns["vetoes"].sum()),
                         "at_visible": int(columns["vetoes_visible"].sum()),
                         **episode_count(vetoed, n),
                         "per_episode": ratio(int(columns["vetoes"].sum()), n)},
        "fused_done": episode_count(columns["fused"] > 0, n),
        "categories": {c: int((columns["category"] == c).sum()) for c in TERMINATION_CATEGORIES},
    }


def select(columns: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    """The rows of ``columns`` where ``mask`` holds."""
    return {name: values[mask] for name, values in columns.items()}


def termination_summary(records: list[dict], long_episode: int) -> dict:
    """``summary.json``'s ``termination``: all episodes, L >= ``long_episode``, per room,
    target and scene (groups sorted by name, as the rest of the summary)."""
    columns = termination_columns(records)
    optimal = np.array([r["optimal_length"] for r in records], dtype=np.int64)

    def per(field: str) -> dict:
        values = np.array([r[field] for r in records], dtype=object)
        return {value: termination_metrics(select(columns, values == value))
                for value in sorted(set(values.tolist()))}

    return {"all": termination_metrics(columns),
            f"L>={long_episode}": termination_metrics(select(columns, optimal >= long_episode)),
            "per_room": per("room"), "per_target": per("target"), "per_scene": per("scene")}


def flat_metrics(metrics: dict) -> list[tuple[str, float | None, int]]:
    """(metric, value, n) rows of one group's figures for ``tables.csv``: shares of episodes
    and means, each with the number of episodes it is over."""
    n = metrics["n"]
    visible, calls, vetoes = metrics["ever_visible"], metrics["done_calls"], metrics["judge_vetoes"]
    rows = [("ever_detected", metrics["ever_detected"]["share"], n),
            ("ever_visible", visible["share"], n),
            ("sr_given_visible", visible["sr"], visible["episodes"])]
    for kind in ("detected", "visible"):
        after = metrics[f"after_first_{kind}"]
        rows += [(f"first_{kind}_step", after["mean_first_step"], after["episodes"]),
                 (f"steps_after_{kind}", after["mean_steps_to_end"], after["episodes"]),
                 (f"share_after_{kind}", after["mean_share_of_length"], after["episodes"])]
    rows += [("policy_done_per_episode", calls["policy_done_per_episode"],
              calls["episodes_with_policy"]),
             ("done_taken_per_episode", calls["done_taken_per_episode"], n),
             ("done_on_nothing", metrics["done_on_nothing"]["share"], n),
             ("done_too_far", metrics["done_too_far"]["share"], n),
             ("judge_veto_episodes", vetoes["share"], n),
             ("judge_vetoes_per_episode", vetoes["per_episode"], n),
             ("fused_done", metrics["fused_done"]["share"], n)]
    rows += [(f"category:{name}", ratio(count, n), n) for name, count in metrics["categories"].items()]
    return rows
