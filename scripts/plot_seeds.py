"""Validation SR over training for several seeds per agent (paper Fig. 6): every seed's curve,
their mean and the band from the lowest to the highest seed.

    python scripts/plot_seeds.py OUT.png runs/seeds/dita runs/seeds/mjolnir-o
    python scripts/plot_seeds.py OUT.png dita=checkpoints/dita,runs/seeds/dita/seed-1,runs/seeds/dita/seed-2
    python scripts/plot_seeds.py --against control OUT.png control=A,B feedback=C,D cost=E,F

Each argument after OUT.png is one agent: NAME=TRAINING_DIR[,TRAINING_DIR...] (each a
`ditaeval train --out` folder with logs/val.jsonl), or a folder whose seed-<k>/ subfolders are
its seeds (the agent named after the folder, seeds in the order of k), or one training folder
(an agent of one seed, as this script took before). The mean and the band
are drawn where every seed has validated: each seed's curve is interpolated linearly onto the
first seed's validation points in that range. With `--against NAME`, one panel per other agent,
each drawn with NAME's seeds (a study of arms against one control).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np

from ditaeval.evaluate.failures import save_figure
from ditaeval.evaluate.sweep_figures import pyplot
from ditaeval.train.logs import validation_curves

SEED_FOLDER = re.compile(r"seed-(\d+)")

Curve = tuple[list[int], list[float]]  # (training episodes, validation SR) of one seed


def agent_seeds(argument: str) -> tuple[str, list[Path]]:
    """One agent's name and training folders: NAME=DIR[,DIR...], a folder of seed-<k>/, or one
    training folder."""
    name, equals, folders = argument.partition("=")
    if equals:
        return name, [Path(folder) for folder in folders.split(",") if folder]
    root = Path(argument)
    if (root / "logs" / "val.jsonl").is_file():
        return root.name, [root]
    seeds = sorted((int(match.group(1)), path) for path in root.glob("seed-*")
                   if path.is_dir() and (match := SEED_FOLDER.fullmatch(path.name)))
    if not seeds:
        sys.exit(f"{root}: no seed-<k>/ folders; give NAME=TRAINING_DIR[,TRAINING_DIR...] instead")
    return root.name, [path for _, path in seeds]


def seed_band(curves: list[Curve]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """x, mean, low, high (float [P] each): the seeds' SR at the first curve's episodes within
    the range every curve covers (linear interpolation), their mean, minimum and maximum.

    Seeds validate a few episodes apart (a validation follows the update that passes its
    episode count), so the range reaches half a validation interval past where the curves
    overlap, each curve held at its end value there: the first and last validations stay in.
    Curves without a validation are left out; empty arrays when nothing overlaps."""
    drawn = [(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)) for x, y in curves if x]
    if not drawn:
        return (np.empty(0),) * 4
    first = drawn[0][0]
    slack = float(np.median(np.diff(first))) / 2 if len(first) > 1 else 0.0
    start, end = max(x[0] for x, _ in drawn) - slack, min(x[-1] for x, _ in drawn) + slack
    grid = first[(first >= start) & (first <= end)]
    values = np.stack([np.interp(grid, x, y) for x, y in drawn])  # [seeds, P]
    return grid, values.mean(axis=0), values.min(axis=0), values.max(axis=0)


def draw_agent(axis, name: str, folders: list[Path], colour: str) -> float:
    """One agent on AXIS: every seed's validation SR thin, the mean bold, the min-max band.
    Returns the highest SR drawn (0 without a validation)."""
    curves = validation_curves(folders)
    for episodes, sr in curves:
        axis.plot(episodes, sr, color=colour, alpha=0.35, linewidth=0.8)
    x, mean, low, high = seed_band(curves)
    seeds = sum(1 for episodes, _ in curves if episodes)
    axis.fill_between(x, low, high, color=colour, alpha=0.18, linewidth=0)
    axis.plot(x, mean, color=colour, linewidth=2,
              label=f"{name}: mean of {seeds} seeds, band min-max" if seeds > 1 else f"{name}: one seed")
    return max((max(sr) for _, sr in curves if sr), default=0.0)


def label_axis(axis, title: str, top: float = 1.0) -> None:
    """Axis labels, the title and the legend; SR from 0 to TOP."""
    axis.set_xlabel("training episodes")
    axis.set_ylabel("validation SR")
    axis.set_ylim(0, top)
    axis.set_title(title, fontsize=10)
    axis.legend(frameon=False, fontsize=8)


def seeds_figure(agents: list[tuple[str, list[Path]]]):
    """Every agent on one axis, a colour each."""
    plt = pyplot()
    figure, axis = plt.subplots(figsize=(7, 4))
    for index, (name, folders) in enumerate(agents):
        draw_agent(axis, name, folders, f"C{index}")
    label_axis(axis, "Validation success rate over training seeds")
    figure.tight_layout()
    return figure


def against_figure(agents: list[tuple[str, list[Path]]], reference: str):
    """One panel per agent other than REFERENCE, each with REFERENCE's seeds drawn in grey."""
    named = dict(agents)
    if len(named) < len(agents):
        sys.exit("--against: two agents of the same name; give each NAME= once")
    if reference not in named:
        sys.exit(f"--against {reference}: no agent of that name; name one of {', '.join(named)}")
    arms = [(name, folders) for name, folders in agents if name != reference]
    if not arms:
        sys.exit(f"--against {reference}: give at least one other agent")
    plt = pyplot()
    columns = min(2, len(arms))
    rows = -(-len(arms) // columns)
    figure, axes = plt.subplots(rows, columns, figsize=(5.5 * columns, 3.6 * rows), squeeze=False)
    panels, unused = list(axes.flat)[:len(arms)], list(axes.flat)[len(arms):]
    highest = 0.0
    for index, (axis, (name, folders)) in enumerate(zip(panels, arms, strict=True)):
        highest = max(highest, draw_agent(axis, reference, named[reference], "0.45"),
                      draw_agent(axis, name, folders, f"C{index}"))
    # One SR scale for every panel, up to the highest curve (a short budget stays far below 1).
    top = min(1.0, max(0.05, 1.05 * highest))
    for axis, (name, _) in zip(panels, arms, strict=True):
        label_axis(axis, f"{name} against {reference}", top=top)
    for axis in unused:
        axis.set_visible(False)
    figure.tight_layout()
    return figure


def main() -> None:
    arguments = sys.argv[1:]
    reference = None
    if arguments[:1] == ["--against"]:
        if len(arguments) < 2:
            sys.exit(__doc__)
        reference, arguments = arguments[1], arguments[2:]
    if len(arguments) < 2:
        sys.exit(__doc__)
    out = Path(arguments[0])
    agents = [agent_seeds(argument) for argument in arguments[1:]]
    figure = seeds_figure(agents) if reference is None else against_figure(agents, reference)
    save_figure(figure, out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
