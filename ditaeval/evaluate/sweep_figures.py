"""The figures of the ablations: matplotlib without a display, bars of SR / SPL with their
intervals.
"""

from __future__ import annotations

import numpy as np
import pandas as pd


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def bars_figure(table: pd.DataFrame, xlabel: str, title: str):
    """SR and SPL per setting as bars with 95% intervals."""
    plt = pyplot()
    figure, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    x = np.arange(len(table))
    for axis, metric, name in ((axes[0], "sr", "success rate"), (axes[1], "spl", "SPL")):
        y, error = percent_with_errors(table, metric)
        axis.bar(x, y, yerr=error, capsize=4, color="tab:blue")
        axis.set_xticks(x, table["setting"].tolist(), rotation=15, fontsize=8)
        axis.set_xlabel(xlabel)
        axis.set_ylabel(f"{name} (%)")
        axis.set_title(f"{title}: {name}", fontsize=10)
    figure.tight_layout()
    return figure


def percent_with_errors(table: pd.DataFrame, metric: str) -> tuple[np.ndarray, list[np.ndarray]]:
    """``table[metric]`` in percent and the matplotlib ``yerr`` of its 95% interval."""
    y = table[metric].to_numpy() * 100
    return y, [y - table[f"{metric}_low"].to_numpy() * 100, table[f"{metric}_high"].to_numpy() * 100 - y]
