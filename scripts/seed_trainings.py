"""How each training was made (reports/seeds/ and reports/navigation/ trainings.md): one markdown row
per training.

    python scripts/seed_trainings.py FOLDER [FOLDER ...]

Each FOLDER is a `ditaeval train --out` folder, or a kept checkpoint folder, with its
training.json. Columns: agent, seed, preset, the episodes trained, the best validation SR
and the episodes it came at (the kept checkpoint), the dtype of the GCN's GEMMs, and the CPU
and wall hours (summed over resumes). Under `gcn_precision auto` the dtype is bfloat16 on a
CPU with bfloat16 units and float32 elsewhere, so seeds of one method trained on different
machines can differ in it.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ditaeval.evaluate.formatting import percent
from ditaeval.evaluate.terminal import markdown_table

HEADER = ["training", "agent", "seed", "preset", "episodes", "best val SR % (at episodes)", "GCN GEMMs",
          "CPU h", "wall h"]


def row(folder: Path) -> list[str]:
    record = json.loads((folder / "training.json").read_text())
    training = record["training"]
    return [str(folder), training["agent"], str(training["seed"]), training["preset"],
            str(record["steps"]["episodes"]), f"{percent(record['best_val_sr'])} ({record['best_episodes']})",
            record["gcn_dtype"], f"{record['cpu_seconds'] / 3600:.2f}", f"{record['wall_seconds'] / 3600:.2f}"]


def main() -> None:
    folders = [Path(argument) for argument in sys.argv[1:]]
    if not folders:
        sys.exit(__doc__)
    missing = [str(folder) for folder in folders if not (folder / "training.json").is_file()]
    if missing:
        sys.exit(f"no training.json in {', '.join(missing)}: give finished `ditaeval train --out` folders")
    print(markdown_table(HEADER, [row(folder) for folder in folders]), end="")


if __name__ == "__main__":
    main()
