"""Ablation of DITA's termination: what each part of eq. 2 is worth on DITA's policy.

Seven arms, every one with DITA's policy, run the same episodes with the same random
streams (paired); each is compared with ``judge`` (DITA as evaluated by default). Only how
Done is decided changes (``ARMS``); every eq. 2 arm goes through ``agents.control`` with
its own p_d (``agents/stop_rules.py``). The box judge is calibrated on the train split
and cached in ``box_judge.json``.

What the arms imply, in SR points (rows sum to 100): the policy alone, + the gain from the
gate (gate - policy), + the judge over the gate (judge - gate), + the remaining
termination gap (oracle-judge - judge), + what eq. 2 loses against stopping at the first
sight (oracle-stop - oracle-judge), + the navigation gap (100 - oracle-stop).

Writes judge.md, judge.csv, judge_decomposition.csv, judge.json, judge.png.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from ditaeval.agents.agents import DitaAgent, build_agent
from ditaeval.agents.checkpoints import load_judge, load_policy
from ditaeval.agents.embeddings import embedding_hash
from ditaeval.agents.encoding import ObservationEncoder
from ditaeval.agents.shipped import resolve_checkpoints
from ditaeval.agents.stop_rules import (
    FALSE_STOP_COST,
    MIN_CELL_SAMPLES,
    BoxAreaRule,
    BoxCalibration,
    GateRule,
    OracleRule,
    calibrate_box_thresholds,
    detected_target_pairs,
)
from ditaeval.errors import DitaevalError
from ditaeval.evaluate.failures import save_figure
from ditaeval.evaluate.metrics import TABLE2_ROOMS, outcome_frame
from ditaeval.evaluate.stats import paired_bootstrap, wilson_interval
from ditaeval.evaluate.sweep import (
    Cell,
    CellStore,
    SweepEpisodes,
    SweepSetup,
    add_decision_rates,
    bars_figure,
    checkpoint_hashes,
    interval,
    json_number,
    paired_table,
    pct,
    per_thousand,
    run_cells,
    table_markdown,
    write_table_csv,
)
from ditaeval.io import atomic_write_json, atomic_write_text
from ditaeval.world.classes import ROOM_LABELS

ARMS = {
    "policy": "the policy alone, its own Done (as agent mjolnir-o)",
    "gate": "eq. 2 with p_d = 1 where the target is detected: Done only while it is detected "
            "(P_con there, and Done where p_lambda >= threshold - 1), P_sub elsewhere",
    "judge": "DITA as evaluated by default: eq. 2, the judge's stop / go on sampled",
    "judge-argmax": "eq. 2, the judge's stop / go on by argmax (stop iff p_d >= 0.5), as the "
                    "original code",
    "box-judge": "eq. 2, p_d = 1 iff the target's box area reaches a per-class, per-horizon "
                 "threshold calibrated on train (box_judge.json), else 0",
    "oracle-judge": "eq. 2, p_d = 1 iff the target is visible: the best any judge can do in "
                    "eq. 2 on this policy",
    "oracle-stop": "Done at the first visible state, moves from P_sub (as agent "
                   "mjolnir-o+oracle-stop)",
}
REFERENCE = "judge"
SPLITS = ("val", "test")
CALIBRATION_FILE = "box_judge.json"
RULES = {"gate": GateRule, "oracle-judge": OracleRule}
# (term, arm subtracted, arm added): None = 0 on the left, 100 on the right.
DECOMPOSITION = (
    ("policy alone", None, "policy"),
    ("gain from the gate", "policy", "gate"),
    ("judge over the gate", "gate", "judge"),
    ("remaining termination gap", "judge", "oracle-judge"),
    ("eq. 2 vs stopping at first sight", "oracle-judge", "oracle-stop"),
    ("navigation gap", "oracle-stop", None),
)


def arm_agent(arm: str, slots: int, checkpoints: dict[str, Path], calibration: BoxCalibration):
    """The agent of ``arm`` (``ARMS``) for ``slots`` slots, from DITA's checkpoints."""
    policy = load_policy(checkpoints["policy"])
    if arm in ("policy", "oracle-stop"):
        return build_agent("mjolnir-o" if arm == "policy" else "mjolnir-o+oracle-stop", slots,
                           policy=policy)
    judge = load_judge(checkpoints["judge"], embedding_sha256=embedding_hash(policy.embeddings))
    if arm == "judge":
        return build_agent("dita", slots, policy=policy, judge=judge)
    encoder = ObservationEncoder(policy.embeddings, policy.box_rule)
    if arm == "judge-argmax":
        judge_encoder = ObservationEncoder(policy.embeddings, judge.metadata["box_rule"])
        return DitaAgent(slots, policy.model, encoder, judge.model, judge_encoder,
                         judge_draw="argmax", name="dita+judge-argmax")
    rule = BoxAreaRule(calibration) if arm == "box-judge" else RULES[arm]()
    return DitaAgent(slots, policy.model, encoder, rule, name=f"dita+{arm}")


def box_calibration(out: Path, episodes: SweepEpisodes, train_names: list[str],
                    box_rule: str) -> BoxCalibration:
    """The box judge's thresholds, calibrated once on ``train_names`` and cached in
    ``box_judge.json`` (``stop_rules.calibrate_box_thresholds``). A fresh calibration is
    read back through the same JSON as a cached one, so both give the same thresholds."""
    path = Path(out) / CALIBRATION_FILE
    if not path.is_file():
        pairs = detected_target_pairs([episodes.world.load(name) for name in train_names], box_rule)
        calibration = calibrate_box_thresholds(pairs, box_rule)
        atomic_write_json(path, {"train_scenes": train_names, **calibration.to_json()})
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        calibration = BoxCalibration.from_json(data)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
        raise DitaevalError(f"{path} is corrupt; delete it to calibrate the box judge again") from None
    if data.get("train_scenes") != train_names or calibration.box_rule != box_rule:
        raise DitaevalError(f"{path} was calibrated on other scenes or another box rule; delete it "
                            "or choose another --out")
    return calibration


def _store(out: Path, resume: bool, split: str, episodes: SweepEpisodes, checkpoints: dict[str, Path],
           train_names: list[str], box_rule: str) -> CellStore:
    """The ablation folder; an existing one only with ``resume``."""
    if (Path(out) / "sweep.json").is_file() and not resume:
        raise DitaevalError(f"{out} already holds an ablation; pass --resume to finish or reuse it, "
                            "or choose another --out")
    calibration = {"train_scenes": train_names, "box_rule": box_rule, "min_samples": MIN_CELL_SAMPLES,
                   "false_stop_cost": FALSE_STOP_COST,
                   "train_world_sha256": episodes.world.describe(train_names)["hash"]}
    return CellStore(out, {"ablation": "judge", "split": split, "arms": list(ARMS),
                           "checkpoint_sha256": checkpoint_hashes(checkpoints),
                           "calibration": calibration, **episodes.fingerprint()})


def judge_ablation(setup: SweepSetup, out: Path, split: str = "test", policy: Path | None = None,
                   judge: Path | None = None, cache_dir: Path | None = None,
                   resume: bool = False) -> dict:
    """The seven termination arms (``ARMS``) on ``split``'s episodes, paired against ``judge``.

    policy / judge: DITA's checkpoints (default: the shipped ones). The box judge is
    calibrated on the train split (``setup.train_scenes`` if given). Resumable: finished
    cells and the calibration are reused with ``resume``. Returns judge.json's content.
    """
    if split not in SPLITS:
        raise DitaevalError(f"--split must be one of {', '.join(SPLITS)} (got {split!r}); the box "
                            "judge is calibrated on train")
    checkpoints = resolve_checkpoints("dita", policy, judge)
    box_rule = load_judge(checkpoints["judge"]).metadata["box_rule"]
    episodes = SweepEpisodes(setup, (split,), cache_dir, frame_features=True)
    train_names = episodes.scene_names("train", frame_features=False)
    store = _store(out, resume, split, episodes, checkpoints, train_names, box_rule)
    calibration = box_calibration(out, episodes, train_names, box_rule)
    cells = [Cell(f"{split}-arm={arm}", split, {"arm": arm}) for arm in ARMS]

    def evaluate(cell: Cell, on_record):
        return episodes.evaluate(split, lambda slots: arm_agent(cell.settings["arm"], slots, checkpoints,
                                                                calibration), on_record)

    results = run_cells(store, cells, lambda cell: len(episodes.specs[split]), evaluate, "judge ablation",
                        engine=setup.engine)
    by_arm = {cell.settings["arm"]: results[cell.name] for cell in cells}
    table = arm_table(by_arm, setup.bootstrap_resamples, setup.bootstrap_seed)
    parts = decomposition(table, by_arm, setup.bootstrap_resamples, setup.bootstrap_seed)
    report = judge_report(table, parts, calibration, split, len(episodes.specs[split]), checkpoints,
                          train_names)
    out = Path(out)
    write_table_csv(out / "judge.csv", table)
    write_table_csv(out / "judge_decomposition.csv", parts)
    atomic_write_json(out / "judge.json", report)
    save_figure(bars_figure(table, "arm (DITA's policy)", f"termination arms on {split}"),
                out / "judge.png")
    atomic_write_text(out / "judge.md", judge_markdown(table, parts, report))
    return report


# -- tables -----------------------------------------------------------------------------------
def room_columns(records: list[dict]) -> dict:
    """Per room of Table 2: n, SR and its Wilson 95% interval (NaN where the room is absent)."""
    frame = outcome_frame(records)
    row = {}
    for room in TABLE2_ROOMS:
        success = frame.loc[frame["room"] == room, "success"].to_numpy()
        low, high = wilson_interval(int(success.sum()), len(success))
        row[f"n_{room}"] = len(success)
        row[f"sr_{room}"] = success.mean() if len(success) else float("nan")
        row[f"sr_{room}_low"], row[f"sr_{room}_high"] = low, high
    return row


def arm_table(by_arm: dict[str, list[dict]], resamples: int, bootstrap_seed: int) -> pd.DataFrame:
    """``sweep.paired_table`` against ``judge`` plus fusion counts and SR per room."""
    table = add_decision_rates(paired_table(by_arm, REFERENCE, resamples, bootstrap_seed), by_arm, "fused")
    rooms = pd.DataFrame([room_columns(by_arm[arm]) for arm in table["setting"]], index=table.index)
    return pd.concat([table, rooms], axis=1)


def decomposition(table: pd.DataFrame, by_arm: dict[str, list[dict]], resamples: int,
                  bootstrap_seed: int) -> pd.DataFrame:
    """The terms of ``DECOMPOSITION`` as fractions (sum: 1) with 95% intervals: differences of
    two arms by the paired bootstrap; the first and last terms from an arm's own interval
    (SR: Wilson; SPL: scene-then-episode bootstrap), the last one as 1 - the arm's."""
    rows_of = table.set_index("setting")
    frames = {arm: outcome_frame(records) for arm, records in by_arm.items()}
    rows = []
    for term, minus, plus in DECOMPOSITION:
        row = {"term": term, "formula": f"{plus or '100'} - {minus or '0'}"}
        for metric, column in (("sr", "success"), ("spl", "spl")):
            if minus is not None and plus is not None:
                diff = paired_bootstrap(frames[minus][column].to_numpy(np.float64),
                                        frames[plus][column].to_numpy(np.float64),
                                        frames[plus]["scene"].to_numpy(), resamples, bootstrap_seed)
                value, low, high, kind = diff.difference, diff.low, diff.high, "paired bootstrap"
            else:
                arm = rows_of.loc[plus or minus]
                value, low, high = arm[metric], arm[f"{metric}_low"], arm[f"{metric}_high"]
                kind = "Wilson" if metric == "sr" else "bootstrap"
                if plus is None:
                    value, low, high, kind = 1.0 - value, 1.0 - high, 1.0 - low, f"1 - {kind}"
            row.update({metric: value, f"{metric}_low": low, f"{metric}_high": high,
                        f"{metric}_interval": kind})
        rows.append(row)
    return pd.DataFrame(rows)


def judge_report(table: pd.DataFrame, parts: pd.DataFrame, calibration: BoxCalibration, split: str,
                 episodes: int, checkpoints: dict[str, Path], train_names: list[str]) -> dict:
    """The content of judge.json."""
    keys = ("n", "sr", "sr_low", "sr_high", "spl", "spl_low", "spl_high", "sr_long", "d_sr",
            "d_sr_low", "d_sr_high", "mcnemar_p", "holm_p", "fused_per_1000_steps")
    sources = pd.Series(calibration.sources[calibration.samples.sum(axis=1) > 0].ravel()).value_counts()
    return {
        "ablation": "judge", "split": split, "episodes": episodes, "reference": REFERENCE,
        "arms": {arm: {"description": ARMS[arm], **{k: json_number(row[k]) for k in keys}}
                 for arm, row in zip(table["setting"], table.to_dict("records"), strict=True)},
        "decomposition": [{k: v if isinstance(v, str) else json_number(v) for k, v in row.items()}
                          for row in parts.to_dict("records")],
        "box_judge": {"train_scenes": len(train_names), "pairs": int(calibration.samples.sum()),
                      "box_rule": calibration.box_rule,
                      "cells_by_source": {k: int(v) for k, v in sorted(sources.items())}},
        "checkpoints": {kind: str(path) for kind, path in checkpoints.items()},
    }


def _points(row: dict, metric: str) -> str:
    return f"{pct(row[metric])} {interval(row[f'{metric}_low'], row[f'{metric}_high'])}"


def judge_markdown(table: pd.DataFrame, parts: pd.DataFrame, report: dict) -> str:
    rooms = [room for room in TABLE2_ROOMS if (table[f"n_{room}"] > 0).any()]
    box = report["box_judge"]
    lines = [f"# Ablation: how DITA terminates ({report['split']}, {report['episodes']} episodes)", "",
             "Every arm runs DITA's policy on the same episodes with the same random streams; "
             "only how Done is decided changes. Tests against `judge`: McNemar's exact test on "
             "success, Holm-corrected over the six other arms; paired scene-then-episode bootstrap "
             "for the differences. Percent, 95% intervals (SR: Wilson; SPL: bootstrap over "
             "scenes, then episodes). `fused / 1000 steps`: how often eq. 2's fusion rule fired.", ""]
    lines += [f"- `{arm}`: {text}" for arm, text in ARMS.items()]
    lines += ["", table_markdown(table, "arm", REFERENCE, (
        ("fused / 1000 steps", lambda row: per_thousand(row["fused_per_1000_steps"])),)), "",
        "## SR per room", "", "| arm | " + " | ".join(f"{ROOM_LABELS[r]} SR" for r in rooms) + " |",
        "|---|" + "---:|" * len(rooms)]
    for row in table.to_dict("records"):
        lines.append(f"| {row['setting']} | " + " | ".join(
            f"{_points(row, f'sr_{room}')} (n={row[f'n_{room}']})" for room in rooms) + " |")
    lines += ["", "## What the arms imply (points; the rows sum to 100)", "",
              "| term | arms | SR points | SPL points | interval |", "|---|---|---:|---:|---|"]
    for row in parts.to_dict("records"):
        lines.append(f"| {row['term']} | {row['formula']} | {_points(row, 'sr')} | "
                     f"{_points(row, 'spl')} | {row['sr_interval']} / {row['spl_interval']} |")
    sources = ", ".join(f"{box['cells_by_source'].get(source, 0)} {source}"
                        for source in ("cell", "class", "global"))
    lines += ["", f"Box judge: calibrated on {box['pairs']} (state, target) pairs with the target "
              f"detected in {box['train_scenes']} train scene(s) ({box['box_rule']} box); per "
              f"(class, horizon) the area threshold maximising TP + TN - {FALSE_STOP_COST} FP; a "
              f"cell with fewer than {MIN_CELL_SAMPLES} pairs takes its class's threshold, a class "
              f"with fewer the global one (thresholds of the seen classes' cells by source: "
              f"{sources}). Thresholds in `{CALIBRATION_FILE}`.", "",
              "![SR and SPL per arm](judge.png)", ""]
    return "\n".join(lines)
