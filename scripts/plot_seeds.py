"""Validation SR over training for several training folders (paper Fig. 6, one line per seed).

    python scripts/plot_seeds.py OUT.png checkpoints/dita runs/seeds/dita-s1 runs/seeds/dita-s2
"""

from __future__ import annotations

import sys
from pathlib import Path

from ditaeval.train.logs import plot_validation


def main() -> None:
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    out, runs = Path(sys.argv[1]), [Path(p) for p in sys.argv[2:]]
    plot_validation(runs, out, labels=[str(p) for p in runs])
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
