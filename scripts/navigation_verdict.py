"""The screening's rule applied to its oracle-stop table (reports/navigation/README.md).

    python scripts/navigation_verdict.py reports/navigation/screening-oracle.json [SEEDS]

A lever beats its control when, with every one of the SEEDS training seeds (default 2), its
oracle-stop SR is above the control's of the same seed and the paired McNemar test rejects
at 0.05 after Holm's adjustment. The JSON is ``ditaeval table --method ARM=... --against
control``'s: each arm's run k paired with the control's run k (``rows``: ``d_sr``,
``holm_p``). Prints one markdown row per lever: the seeds paired, the SR difference per
seed with its interval, the Holm p per seed, and the verdict: "no" as soon as one paired
seed fails (the rule asks every seed to pass, so the seeds still to come cannot change it),
"yes" when all SEEDS pass, "not yet" while those paired pass and seeds are missing.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ditaeval.evaluate.formatting import p_value, signed_interval
from ditaeval.evaluate.terminal import markdown_table

HEADER = ["lever", "seeds paired", "oracle-stop SR - control, per seed [95% CI]", "Holm p per seed",
          "beats the control"]
ALPHA = 0.05


def verdicts(table: dict, seeds: int = 2) -> list[dict]:
    """One item per arm other than ``table["against"]``, in the table's order: its paired rows'
    SR differences and Holm p-values, and ``beats``: True, False, or None (fewer than
    ``seeds`` pairs, each of them passing)."""
    arms: dict[str, list[dict]] = {}
    for row in table["rows"]:
        if row["method"] != table["against"]:
            arms.setdefault(row["method"], []).append(row)
    items = []
    for arm, rows in arms.items():
        paired = [row for row in rows if row.get("against_run")]
        passes = all(row["d_sr"]["difference"] > 0 and row["holm_p"] < ALPHA for row in paired)
        beats = passes if not passes or len(paired) >= seeds else None
        items.append({"lever": arm, "paired": paired, "beats": beats})
    return items


def verdict_rows(items: list[dict]) -> list[list[str]]:
    verdict = {True: "yes", False: "no", None: "not yet"}
    return [[item["lever"], str(len(item["paired"])),
             "; ".join(signed_interval(row["d_sr"]["difference"], row["d_sr"]["low"], row["d_sr"]["high"])
                       for row in item["paired"]) or "-",
             "; ".join(p_value(row["holm_p"]) for row in item["paired"]) or "-", verdict[item["beats"]]]
            for item in items]


def main() -> None:
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    table = json.loads(Path(sys.argv[1]).read_text())
    seeds = int(sys.argv[2]) if len(sys.argv) == 3 else 2
    print(markdown_table(HEADER, verdict_rows(verdicts(table, seeds))), end="")


if __name__ == "__main__":
    main()
