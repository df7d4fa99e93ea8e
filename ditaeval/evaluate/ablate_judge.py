"""Ablation of DITA's termination: what each part of eq. 2 is worth on DITA's policy.

Seven arms, every one with DITA's policy, run the same episodes with the same random
streams (paired); each is compared with ``judge`` (DITA as evaluated by default). Only how
Done is decided changes (``ARMS``); every eq. 2 arm goes through ``agents.control`` with
its own p_d (``agents/judge/stop_rules.py``). The box judge is calibrated on the train split
and cached in ``box_judge.json``.

What the arms imply, in SR points (rows sum to 100): the policy alone, + the gain from the
gate (gate - policy), + the judge over the gate (judge - gate), + the remaining
termination gap (oracle-judge - judge), + what eq. 2 loses against stopping at the first
sight (oracle-stop - oracle-judge), + the navigation gap (100 - oracle-stop).

Writes judge.md, judge.csv, judge_decomposition.csv, judge.json, judge.png.

A user's stop rule joins as one more arm (``--arm NAME=package.module:factory``,
``agents/judge/stop_rule_plugins.py``): eq. 2 with the rule's p_d, on the same episodes and random
streams, paired against ``judge`` like the others, and two more decomposition terms with it
in the judge's place (``NAME over the gate``, ``remaining termination gap after NAME``:
with the policy, gate, eq. 2 and navigation terms they sum to 100 too). Its spec is kept
in ``plugin_arms.json``; ``--resume`` adds a new arm to a finished ablation.

Over training seeds (``ditaeval ablate summary``): ``judge_seeds``.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd

from ditaeval.agents.judge.agent import DitaAgent
from ditaeval.agents.judge.checkpoint import load_judge
from ditaeval.agents.judge.control import DEFAULT_THRESHOLD
from ditaeval.agents.judge.stop_rule_plugins import PluginStopRule, load_stop_rule, probe_stop_rule
from ditaeval.agents.judge.stop_rules import (
    FALSE_STOP_COST,
    MIN_CELL_SAMPLES,
    BoxAreaRule,
    BoxCalibration,
    GateRule,
    OracleRule,
    calibrate_box_thresholds,
    detected_target_pairs,
)
from ditaeval.agents.mjolnir.checkpoint import load_policy
from ditaeval.agents.mjolnir.embeddings import embedding_hash
from ditaeval.agents.mjolnir.encoding import ObservationEncoder
from ditaeval.agents.registry import build_agent, resolve_checkpoints
from ditaeval.errors import DitaevalError
from ditaeval.evaluate.cells import (
    Cell,
    CellStore,
    cell_path,
    run_cells,
    spec_identities,
)
from ditaeval.evaluate.failures import save_figure
from ditaeval.evaluate.formatting import interval, per_thousand, percent
from ditaeval.evaluate.metrics import TABLE2_ROOMS, outcome_frame
from ditaeval.evaluate.paired_tables import (
    add_decision_rates,
    json_number,
    paired_table,
    table_markdown,
    write_table_csv,
)
from ditaeval.evaluate.stats import (
    paired_bootstrap,
    wilson_interval,
)
from ditaeval.evaluate.sweep import SweepEpisodes, SweepSetup, checkpoint_hashes
from ditaeval.evaluate.sweep_figures import bars_figure
from ditaeval.io import atomic_write_json, atomic_write_text
from ditaeval.schema import read_json
from ditaeval.world.classes import CLASS_INDEX, ROOM_LABELS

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
PLUGIN_ARMS_FILE = "plugin_arms.json"
ARM_NAME = re.compile(r"[a-z0-9][a-z0-9_.-]*")


def plugin_terms(name: str) -> tuple[tuple[str, str, str], ...]:
    """The decomposition terms of a plug-in arm: it in the judge's place (with the first two
    and last two terms of ``DECOMPOSITION`` they sum to 100)."""
    return ((f"{name} over the gate", "gate", name), (f"remaining termination gap after {name}", name, "oracle-judge"))


def parse_arms(values: list[str] | None) -> dict[str, str]:
    """``--arm NAME=package.module:factory`` options -> {NAME: spec}, names checked (new, unique)."""
    arms: dict[str, str] = {}
    for value in values or []:
        name, equals, spec = value.partition("=")
        if not equals or not spec:
            raise DitaevalError(f"--arm {value!r}: give NAME=package.module:factory (or NAME=ENTRY_POINT)")
        if not ARM_NAME.fullmatch(name):
            raise DitaevalError(f"--arm {value!r}: NAME is lower-case letters, digits, _ . - (a file name)")
        if name in ARMS or name in arms:
            raise DitaevalError(f"--arm {name}: {'an arm of the ablation' if name in ARMS else 'given twice'}; "
                                f"name the plug-in arm otherwise")
        arms[name] = spec
    return arms


def arm_cell(split: str, arm: str) -> Cell:
    """The cell of ``arm`` on ``split`` (its records: ``cells/<split>-arm=<arm>.jsonl``)."""
    return Cell(f"{split}-arm={arm}", split, {"arm": arm})


def arm_agent(arm: str, slots: int, checkpoints: dict[str, Path], calibration: BoxCalibration,
              plugins: dict[str, str] | None = None):
    """The agent of ``arm`` (``ARMS``, or a plug-in arm of ``plugins``: name -> spec) for
    ``slots`` slots, from DITA's checkpoints."""
    policy = load_policy(checkpoints["policy"])
    if plugins and arm in plugins:
        encoder = ObservationEncoder(policy.embeddings, policy.box_rule)
        rule = PluginStopRule(load_stop_rule(plugins[arm]), plugins[arm], policy.box_rule, DEFAULT_THRESHOLD)
        return DitaAgent(slots, policy.model, encoder, rule, name=f"dita+{arm}")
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
    remedy = "delete it to calibrate the box judge again"
    data = read_json(path, "a box-judge calibration", remedy)
    try:
        calibration = BoxCalibration.from_json(data)
    except (KeyError, TypeError, ValueError):
        raise DitaevalError(f"{path}: not a box-judge calibration; {remedy}") from None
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
                   "train_scene_content": episodes.world.describe(train_names)["scene_content"]}
    return CellStore(out, {"ablation": "judge", "split": split, "arms": list(ARMS),
                           "checkpoint_sha256": checkpoint_hashes(checkpoints),
                           "calibration": calibration, **episodes.fingerprint()})


def _plugin_arms(out: Path, arms: dict[str, str]) -> None:
    """Record the plug-in arms' specs in ``plugin_arms.json``; refuse a name made with another spec."""
    path = Path(out) / PLUGIN_ARMS_FILE
    known = {}
    if path.is_file():
        known = read_json(path, "a record of plug-in arms", "delete it and the cells of its arms")
        if not all(isinstance(spec, str) for spec in known.values()):
            raise DitaevalError(f"{path}: not a record of plug-in arms (name -> spec); delete it and "
                                f"the cells of its arms")
    for name, spec in arms.items():
        if known.get(name, spec) != spec:
            raise DitaevalError(f"{out}: arm {name} was made with {known[name]}, not {spec}; name the arm "
                                f"otherwise, or delete {cell_path(out, arm_cell('*', name)).name} of each split")
    if arms and {**known, **arms} != known:
        atomic_write_json(path, {**known, **arms})


def judge_ablation(setup: SweepSetup, out: Path, split: str = "test", policy: Path | None = None,
                   judge: Path | None = None, cache_dir: Path | None = None,
                   resume: bool = False, arms: dict[str, str] | None = None) -> dict:
    """The seven termination arms (``ARMS``) and the plug-in arms ``arms`` (name -> spec,
    ``parse_arms``) on ``split``'s episodes, paired against ``judge``.

    policy / judge: DITA's checkpoints (default: the shipped ones). The box judge is
    calibrated on the train split (``setup.train_scenes`` if given). Resumable: finished
    cells and the calibration are reused with ``resume``. A plug-in rule is loaded and asked
    once (``probe_stop_rule``) before anything is written. Returns judge.json's content.
    """
    arms = dict(arms or {})
    for name in arms:
        if name in ARMS:
            raise DitaevalError(f"--arm {name}: an arm of the ablation; name the plug-in arm otherwise")
    if split not in SPLITS:
        raise DitaevalError(f"--split must be one of {', '.join(SPLITS)} (got {split!r}); the box "
                            "judge is calibrated on train")
    checkpoints = resolve_checkpoints("dita", policy, judge)
    box_rule = load_judge(checkpoints["judge"]).metadata["box_rule"]
    policy_box_rule = load_policy(checkpoints["policy"]).box_rule  # a broken policy fails before any file
    episodes = SweepEpisodes(setup, (split,), cache_dir, frame_features=True)
    train_names = episodes.scene_names("train", frame_features=False)
    if arms:  # a broken plug-in fails before anything is written
        first = episodes.specs[split][0]
        for spec in arms.values():
            probe_stop_rule(load_stop_rule(spec), spec, episodes.world.load(first.scene),
                            CLASS_INDEX[first.target], policy_box_rule, DEFAULT_THRESHOLD)
    store = _store(out, resume, split, episodes, checkpoints, train_names, box_rule)
    _plugin_arms(out, arms)
    calibration = box_calibration(out, episodes, train_names, box_rule)
    cells = [arm_cell(split, arm) for arm in [*ARMS, *arms]]

    def evaluate(cell: Cell, on_record):
        return episodes.evaluate(split, lambda slots: arm_agent(cell.settings["arm"], slots, checkpoints,
                                                                calibration, arms), on_record)

    results = run_cells(store, cells, lambda cell: spec_identities(episodes.specs[split]), evaluate, "judge ablation",
                        engine=setup.engine)
    by_arm = {cell.settings["arm"]: results[cell.name] for cell in cells}
    table = arm_table(by_arm, setup.bootstrap_resamples, setup.bootstrap_seed)
    terms = DECOMPOSITION + tuple(term for name in arms for term in plugin_terms(name))
    parts = decomposition(table, by_arm, setup.bootstrap_resamples, setup.bootstrap_seed, terms)
    descriptions = {**ARMS, **{name: f"eq. 2, p_d from the plug-in stop rule {spec}" for name, spec in arms.items()}}
    report = judge_report(table, parts, calibration, split, len(episodes.specs[split]), checkpoints,
                          train_names, descriptions)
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
    """``paired_tables.paired_table`` against ``judge`` plus fusion counts and SR per room."""
    table = add_decision_rates(paired_table(by_arm, REFERENCE, resamples, bootstrap_seed), by_arm, "fused")
    rooms = pd.DataFrame([room_columns(by_arm[arm]) for arm in table["setting"]], index=table.index)
    return pd.concat([table, rooms], axis=1)


def decomposition(table: pd.DataFrame, by_arm: dict[str, list[dict]], resamples: int,
                  bootstrap_seed: int, terms: tuple[tuple[str, str | None, str | None], ...] = DECOMPOSITION
                  ) -> pd.DataFrame:
    """The ``terms`` (default ``DECOMPOSITION``; plus ``plugin_terms`` of plug-in arms) as
    fractions (``DECOMPOSITION``'s sum to 1) with 95% intervals: differences of
    two arms by the paired bootstrap; the first and last terms from an arm's own interval
    (SR: Wilson; SPL: scene-then-episode bootstrap), the last one as 1 - the arm's."""
    rows_of = table.set_index("setting")
    frames = {arm: outcome_frame(records) for arm, records in by_arm.items()}
    rows = []
    for term, minus, plus in terms:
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
                 episodes: int, checkpoints: dict[str, Path], train_names: list[str],
                 descriptions: dict[str, str] = ARMS) -> dict:
    """The content of judge.json (``descriptions``: arm -> what it is, the plug-in arms too)."""
    keys = ("n", "sr", "sr_low", "sr_high", "spl", "spl_low", "spl_high", "sr_long", "d_sr",
            "d_sr_low", "d_sr_high", "mcnemar_p", "holm_p", "fused_per_1000_steps")
    sources = pd.Series(calibration.sources[calibration.samples.sum(axis=1) > 0].ravel()).value_counts()
    return {
        "ablation": "judge", "split": split, "episodes": episodes, "reference": REFERENCE,
        "arms": {arm: {"description": descriptions[arm], **{k: json_number(row[k]) for k in keys}}
                 for arm, row in zip(table["setting"], table.to_dict("records"), strict=True)},
        "decomposition": [{k: v if isinstance(v, str) else json_number(v) for k, v in row.items()}
                          for row in parts.to_dict("records")],
        "box_judge": {"train_scenes": len(train_names), "pairs": int(calibration.samples.sum()),
                      "box_rule": calibration.box_rule,
                      "cells_by_source": {k: int(v) for k, v in sorted(sources.items())}},
        "checkpoints": {kind: str(path) for kind, path in checkpoints.items()},
    }


def _term_line(row: dict) -> str:
    """A decomposition term as a row of judge.md's table."""
    return (f"| {row['term']} | {row['formula']} | {term_cell(row, 'sr')} | {term_cell(row, 'spl')} | "
            f"{row['sr_interval']} / {row['spl_interval']} |")


def _count(number: int) -> str:
    """A small count as a word (judge.md reads "the six other arms"), a larger one in digits."""
    words = ("no", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten")
    return words[number] if number < len(words) else str(number)


def term_cell(row: dict, metric: str) -> str:
    """A value of ``row`` in points with its interval (``<metric>_low``, ``_high``)."""
    return f"{percent(row[metric])} {interval((row[f'{metric}_low'], row[f'{metric}_high']))}"


def judge_markdown(table: pd.DataFrame, parts: pd.DataFrame, report: dict) -> str:
    rooms = [room for room in TABLE2_ROOMS if (table[f"n_{room}"] > 0).any()]
    box = report["box_judge"]
    lines = [f"# Ablation: how DITA terminates ({report['split']}, {report['episodes']} episodes)", "",
             "Every arm runs DITA's policy on the same episodes with the same random streams; "
             "only how Done is decided changes. Tests against `judge`: McNemar's exact test on "
             f"success, Holm-corrected over the {_count(len(table) - 1)} other arms; paired scene-then-episode "
             "bootstrap "
             "for the differences. Percent, 95% intervals (SR: Wilson; SPL: bootstrap over "
             "scenes, then episodes). `fused / 1000 steps`: how often eq. 2's fusion rule fired.", ""]
    lines += [f"- `{arm}`: {info['description']}" for arm, info in report["arms"].items()]
    lines += ["", table_markdown(table, "arm", REFERENCE, (
        ("fused / 1000 steps", lambda row: per_thousand(row["fused_per_1000_steps"])),)), "",
        "## SR per room", "", "| arm | " + " | ".join(f"{ROOM_LABELS[r]} SR" for r in rooms) + " |",
        "|---|" + "---:|" * len(rooms)]
    for row in table.to_dict("records"):
        lines.append(f"| {row['setting']} | " + " | ".join(
            f"{term_cell(row, f'sr_{room}')} (n={row[f'n_{room}']})" for room in rooms) + " |")
    header = ["| term | arms | SR points | SPL points | interval |", "|---|---|---:|---:|---|"]
    records = parts.to_dict("records")
    lines += ["", "## What the arms imply (points; the rows sum to 100)", "", *header,
              *map(_term_line, records[:len(DECOMPOSITION)])]
    if len(records) > len(DECOMPOSITION):
        lines += ["", "## With a plug-in stop rule in the judge's place", "",
                  "Each plug-in arm's two terms replace `judge over the gate` and `remaining termination gap`: "
                  "with the policy alone, the gain from the gate, eq. 2 vs stopping at first sight and the "
                  "navigation gap they sum to 100.", "", *header, *map(_term_line, records[len(DECOMPOSITION):])]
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
