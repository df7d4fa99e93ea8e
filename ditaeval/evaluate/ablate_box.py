"""Ablation of the box rule: largest vs mean box, each policy as trained and swapped."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from ditaeval.agents.judge.agent import DitaAgent
from ditaeval.agents.judge.checkpoint import load_judge
from ditaeval.agents.judge.control import DEFAULT_THRESHOLD
from ditaeval.agents.mjolnir.agent import PolicyAgent
from ditaeval.agents.mjolnir.checkpoint import load_policy
from ditaeval.agents.mjolnir.embeddings import embedding_hash
from ditaeval.agents.mjolnir.encoding import ObservationEncoder
from ditaeval.agents.registry import resolve_checkpoints
from ditaeval.errors import DitaevalError
from ditaeval.evaluate.cells import Cell, CellStore, run_cells, spec_identities
from ditaeval.evaluate.failures import save_figure
from ditaeval.evaluate.paired_tables import json_number, paired_table, table_markdown, write_table_csv
from ditaeval.evaluate.sweep import SweepEpisodes, SweepSetup, checkpoint_hashes
from ditaeval.evaluate.sweep_figures import bars_figure
from ditaeval.io import atomic_write_json, atomic_write_text

BOX_ROLES = ("largest", "mean")
REFERENCE = "largest / largest"  # the largest-box policy as trained


def box_agent(agent: str, slots: int, policy_path: Path, eval_rule: str, judge_path: Path | None):
    """``agent`` (mjolnir-o or dita) whose *policy* encoder uses ``eval_rule``; a dita judge
    keeps the box rule it was trained with, so only the policy's input changes."""
    policy = load_policy(policy_path)
    encoder = ObservationEncoder(policy.embeddings, eval_rule)
    if agent == "mjolnir-o":
        return PolicyAgent(slots, policy.model, encoder)
    judge = load_judge(judge_path, embedding_sha256=embedding_hash(policy.embeddings))
    judge_encoder = ObservationEncoder(policy.embeddings, judge.metadata["box_rule"])
    return DitaAgent(slots, policy.model, encoder, judge.model, judge_encoder, DEFAULT_THRESHOLD)


def _box_checkpoints(agent: str, policy_largest: Path | None, policy_mean: Path | None,
                     judge: Path | None) -> tuple[dict[str, Path], dict[str, Path]]:
    """(policy per trained rule, every checkpoint by kind); each policy must record its rule."""
    if agent not in ("mjolnir-o", "dita"):
        raise DitaevalError(f"--agent {agent!r}: the box ablation runs mjolnir-o (policy alone) "
                            "or dita (policy + judge)")
    policies = {"largest": policy_largest or resolve_checkpoints("dita")["policy"],
                "mean": policy_mean or resolve_checkpoints("mjolnir-o")["policy"]}
    for rule, path in policies.items():
        recorded = load_policy(path).box_rule
        if recorded != rule:
            raise DitaevalError(f"{path}: trained with the {recorded} box, given as the {rule}-box "
                                f"policy; pass it as --policy-{recorded}")
    checkpoints = {f"policy_{rule}": Path(path) for rule, path in policies.items()}
    if agent == "dita":
        checkpoints["judge"] = Path(judge) if judge else resolve_checkpoints("dita")["judge"]
    return policies, checkpoints


def box_ablation(setup: SweepSetup, out: Path, policy_largest: Path | None = None,
                 policy_mean: Path | None = None, agent: str = "mjolnir-o", judge: Path | None = None,
                 cache_dir: Path | None = None) -> dict:
    """Largest vs mean box, as trained and swapped at evaluation, on the same test episodes.

    policy_largest / policy_mean: policies trained with each rule (default: the shipped
    checkpoints/dita and checkpoints/mjolnir-o policies); each must record its rule.
    Four cells: (trained rule, evaluation rule). The reference of the paired tests is
    the largest-box policy as trained. Writes box.md, box.csv, box.json, box.png.
    """
    policies, checkpoints = _box_checkpoints(agent, policy_largest, policy_mean, judge)
    episodes = SweepEpisodes(setup, ("test",), cache_dir, frame_features=agent == "dita")
    store = CellStore(out, {"ablation": "box", "agent": agent,
                            "checkpoint_sha256": checkpoint_hashes(checkpoints),
                            **episodes.fingerprint()})
    combos = [(trained, evaluated) for trained in BOX_ROLES for evaluated in BOX_ROLES]
    cells = [Cell(f"test-trained={t}-eval={e}", "test", {"trained": t, "evaluated": e})
             for t, e in combos]

    def evaluate(cell: Cell, on_record):
        path = policies[cell.settings["trained"]]
        return episodes.evaluate("test", lambda slots: box_agent(
            agent, slots, path, cell.settings["evaluated"], checkpoints.get("judge")), on_record)

    results = run_cells(store, cells, lambda cell: spec_identities(episodes.specs["test"]), evaluate, "box ablation",
                        engine=setup.engine)
    labels = {cell.name: f"{cell.settings['trained']} / {cell.settings['evaluated']}" for cell in cells}
    table = paired_table({labels[c.name]: results[c.name] for c in cells}, REFERENCE,
                         setup.bootstrap_resamples, setup.bootstrap_seed)
    table.insert(1, "trained", [t for t, _ in combos])
    table.insert(2, "evaluated", [e for _, e in combos])
    table.insert(3, "use", ["as trained" if t == e else "swapped" for t, e in combos])
    out = Path(out)
    write_table_csv(out / "box.csv", table)
    report = {"ablation": "box", "agent": agent, "episodes": len(episodes.specs["test"]),
              "checkpoints": {k: str(v) for k, v in checkpoints.items()},
              "rows": [{k: row[k] if isinstance(row[k], str) else json_number(row[k])
                        for k in ("setting", "use", "n", "sr", "sr_low", "sr_high", "spl", "spl_low",
                                  "spl_high", "d_sr", "mcnemar_p", "holm_p")}
                       for row in table.to_dict("records")]}
    atomic_write_json(out / "box.json", report)
    save_figure(bars_figure(table, "policy trained with / box at evaluation",
                            "box rule: as trained and swapped"), out / "box.png")
    atomic_write_text(out / "box.md", box_markdown(table, agent))
    return report


def box_markdown(table: pd.DataFrame, agent: str) -> str:
    return "\n".join([
        f"# Ablation: largest vs mean box ({agent})", "",
        "Rows: the box rule the policy was trained with / the rule its encoder uses at "
        "evaluation; `swapped` rows use the other rule than in training. `mean / largest` is "
        "the mismatch of the original release (DITA's encoder with largest boxes running "
        "MJOLNIR-o weights trained with mean boxes). Same episodes and "
        "random streams in every row; tests against the largest-box policy as trained "
        "(McNemar exact, Holm-corrected; paired bootstrap differences). Percent, 95% intervals.",
        "", table_markdown(table.assign(setting=[f"{s} ({u})" for s, u in zip(
            table["setting"], table["use"], strict=True)]), "trained / evaluated",
            f"{REFERENCE} (as trained)"), "![box ablation](box.png)", ""])
