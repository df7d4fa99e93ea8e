"""Validation SR of several training folders side by side, as a markdown table (one row
per validation point, one column per run): the learning curves of reports/training/.

    python scripts/variant_table.py NAME=RUN_DIR [NAME=RUN_DIR ...]
"""

from __future__ import annotations

import sys
from pathlib import Path

from ditaeval.train.logs import read


def main() -> None:
    pairs = [argument.split("=", 1) for argument in sys.argv[1:]]
    if not pairs or any(len(pair) != 2 for pair in pairs):
        sys.exit(__doc__)
    curves = {name: read(Path(folder), "val") for name, folder in pairs}
    rows = max(len(records) for records in curves.values())
    print("| validation | " + " | ".join(f"{name}: episodes, SR / SPL %" for name in curves) + " |")
    print("|---:|" + "---:|" * len(curves))
    for index in range(rows):
        cells = []
        for records in curves.values():
            if index < len(records):
                record = records[index]
                cells.append(f"{record['episodes']}: {100 * record['sr']:.1f} / {100 * record['spl']:.1f}")
            else:
                cells.append("")
        print(f"| {index + 1} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
