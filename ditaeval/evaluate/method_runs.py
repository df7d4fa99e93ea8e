"""A method as several run folders, one per training seed, and its rliable-style estimates.

``--method NAME=RUN[,RUN...]`` (``parse_method``) names a method by its runs; ``load_method``
loads them (``run_folder.load_run``) and refuses runs that do not share the episode set (the
same episodes and world hash) and the same run twice (the same folder or checkpoints).

``Method.scores(metric)`` is rliable's score matrix, float [R, T]: the R runs x the T tasks,
a task one test scene (sorted by name), a score the run's SR (or SPL) over that scene's
episodes. ``method_summary``: per run SR and SPL over its episodes, then over the matrix the
mean (``stats.aggregate_mean``: equal to the mean of the runs' SR where every scene has
the same number of episodes, as ``--per-scene`` samples) and the IQM, each with a 95%
stratified bootstrap interval (runs resampled within every scene). ``improvement``: P(X > Y)
(``stats.probability_of_improvement``) and the difference of the means, each with its
interval, X's and Y's runs resampled independently within every scene, and the difference
with Welch's t interval over the runs (``stats.seed_difference_interval``). ``seed_count``:
from the spread of the runs' SR (SPL), how many training seeds an interval of
+- ``SEED_HALF_WIDTH`` around the method's mean would take.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ditaeval.errors import DitaevalError
from ditaeval.evaluate.formatting import interval, percent, signed_interval
from ditaeval.evaluate.metrics import outcome_frame
from ditaeval.evaluate.run_folder import Run, load_run, world_difference
from ditaeval.evaluate.stats import (
    CONFIDENCE,
    aggregate_mean,
    interquartile_mean,
    probability_of_improvement,
    seed_difference_interval,
    seed_sd_interval,
    seeds_for_half_width,
    stratified_bootstrap,
)

SPEC_FIELDS = ("scene", "room", "target", "index", "start", "optimal_length", "max_steps", "seed")
"""What makes two records the same episode (besides the key)."""
METRICS = {"sr": "success", "spl": "spl"}
"""A score's name -> its column of ``metrics.outcome_frame``."""
ESTIMATORS = {"mean": aggregate_mean, "iqm": interquartile_mean}
SEED_HALF_WIDTH = 0.02
"""The precision ``seed_count`` plans for: a 95% interval of +- 2 points of SR (SPL)."""
SEED_HALF_WIDTH_POINTS = f"{100 * SEED_HALF_WIDTH:g}"  # as the tables print it


def parse_method(text: str) -> tuple[str, list[Path]]:
    """``NAME=RUN[,RUN...]`` -> (NAME, the run folders); a one-line error otherwise."""
    name, equals, folders = text.partition("=")
    runs = [Path(part.strip()) for part in folders.split(",") if part.strip()]
    if not equals or not name.strip() or not runs:
        raise DitaevalError(f"--method {text!r}: expected NAME=RUN[,RUN...], e.g. "
                            "DITA=runs/dita-s0,runs/dita-s1 (one run folder per training seed)")
    return name.strip(), runs


def bootstrap_settings(run: Run) -> tuple[int, int]:
    """The bootstrap resamples and seed the run was made with (its manifest's config)."""
    config = run.manifest["config"]
    return config["bootstrap_resamples"], config["bootstrap_seed"]


def episode_set(run: Run) -> list[tuple]:
    """The run's episodes, each as (key, *SPEC_FIELDS), in file order."""
    return [(record["key"], *(record[name] for name in SPEC_FIELDS)) for record in run.records]


def scene_scores(records: list[dict] | tuple[dict, ...], metric: str) -> tuple[tuple[str, ...], np.ndarray]:
    """The scenes of ``records`` (sorted) and float [T]: the mean of ``metric`` (sr / spl) over
    each scene's episodes."""
    frame = outcome_frame(list(records))
    means = frame.groupby("scene", sort=True)[METRICS[metric]].mean()
    return tuple(means.index), means.to_numpy(np.float64)


@dataclass(frozen=True)
class Method:
    """A method's name and its runs (one per training seed), checked to share their episodes."""

    name: str
    runs: tuple[Run, ...]

    @property
    def scenes(self) -> tuple[str, ...]:
        return scene_scores(self.runs[0].records, "sr")[0]

    def scores(self, metric: str) -> np.ndarray:
        """float [R, T]: run r's ``metric`` (sr / spl) on scene t (``scenes``' order)."""
        return np.stack([scene_scores(run.records, metric)[1] for run in self.runs])


def _hashes(run: Run) -> dict[str, str]:
    return {kind: checkpoint.sha256 for kind, checkpoint in run.checkpoints.items()}


def load_method(name: str, folders: list[Path]) -> Method:
    """The finished runs of ``folders``; refuses runs of other episodes or another world, and a
    run twice (the same folder, or a folder of the same checkpoints: not another seed)."""
    runs = [load_run(Path(folder)) for folder in folders]
    first = runs[0]
    for run in runs[1:]:
        difference = world_difference(first, run)
        if difference is not None:
            raise DitaevalError(f"method {name}: {run.folder} was run on other data than {first.folder} "
                                f"({difference}); a method's runs must share the episode set")
        if episode_set(run) != episode_set(first):
            raise DitaevalError(f"method {name}: {run.folder} ran other episodes than {first.folder}; "
                                "evaluate every seed with the same --seed, --per-scene and scenes")
    for index, run in enumerate(runs):
        for earlier in runs[:index]:
            if run.folder.resolve() == earlier.folder.resolve() or _hashes(run) == _hashes(earlier):
                raise DitaevalError(f"method {name}: {earlier.folder} and {run.folder} are the same run "
                                    "(same folder or checkpoints); give one run per training seed")
    return Method(name=name, runs=tuple(runs))


def check_same_tasks(methods: list[Method]) -> None:
    """Methods compared on tasks must share the world and the test scenes (one-line error)."""
    first = methods[0]
    for method in methods[1:]:
        difference = world_difference(first.runs[0], method.runs[0])
        if difference is not None or method.scenes != first.scenes:
            raise DitaevalError(f"methods {first.name} and {method.name} were run on other data or "
                                f"scenes ({difference or 'other scenes'}); method-level statistics need "
                                f"the same test scenes")


def _estimate_json(estimate) -> dict:
    return {"value": estimate.value, "low": estimate.low, "high": estimate.high}


def seed_count(per_run: list[float]) -> dict | None:
    """The runs' scores (one per training seed; None for one run) -> ``sd``: their standard
    deviation ``{value, low, high}`` (``stats.seed_sd_interval``) and ``seeds``: the seeds a
    +- ``SEED_HALF_WIDTH`` t interval of the mean needs at that sd and at its interval's ends
    (``stats.seeds_for_half_width``). The spread of one run's score over seeds holds the
    training's variance and the part of the test episodes' noise one seed does not share with
    another; the mean over n seeds on the same episodes averages both."""
    if len(per_run) < 2:
        return None
    sd = seed_sd_interval(np.asarray(per_run))
    return {"half_width": SEED_HALF_WIDTH, "sd": _estimate_json(sd),
            "seeds": {name: seeds_for_half_width(getattr(sd, name), SEED_HALF_WIDTH)
                      for name in ("value", "low", "high")}}


def method_summary(method: Method, resamples: int, seed: int) -> dict:
    """Per run: n, SR, SPL (over its episodes); per metric (sr, spl): ``mean`` and ``iqm`` over
    the score matrix, each ``{value, low, high}`` (95% stratified bootstrap), and
    ``seed_count`` of the runs' scores."""
    summary = {"method": method.name, "scenes": len(method.scenes), "confidence": CONFIDENCE,
               "runs": [{"run": str(run.folder), "agent": run.manifest["config"]["agent"], "n": len(run.records),
                         **{metric: float(outcome_frame(list(run.records))[column].mean())
                            for metric, column in METRICS.items()}} for run in method.runs]}
    for metric in METRICS:
        scores = method.scores(metric)
        summary[metric] = {name: _estimate_json(stratified_bootstrap(estimator, (scores,), resamples, seed))
                           for name, estimator in ESTIMATORS.items()}
        summary[metric]["seed_count"] = seed_count([run[metric] for run in summary["runs"]])
    return summary


def mean_difference(scores_x: np.ndarray, scores_y: np.ndarray) -> np.ndarray:
    """float [..., Rx, T] and [..., Ry, T] -> [...]: ``aggregate_mean`` of X minus that of Y."""
    return aggregate_mean(scores_x) - aggregate_mean(scores_y)


def improvement(x: Method, y: Method, resamples: int, seed: int) -> dict:
    """X against Y on their shared test scenes, per metric (sr, spl): ``probability`` P(X > Y),
    ``difference`` mean(X) - mean(Y) (each ``{value, low, high}``, 95% stratified bootstrap),
    ``difference_welch`` the same difference with Welch's t interval over the runs' scores,
    a run's score its mean over the scenes (None unless both have two runs or more); ``runs``:
    X's and Y's run counts."""
    check_same_tasks([x, y])
    result = {"x": x.name, "y": y.name, "runs": [len(x.runs), len(y.runs)]}
    for metric in METRICS:
        scores = (x.scores(metric), y.scores(metric))
        result[metric] = {
            "probability": _estimate_json(stratified_bootstrap(probability_of_improvement, scores, resamples, seed)),
            "difference": _estimate_json(stratified_bootstrap(mean_difference, scores, resamples, seed)),
            "difference_welch": (_estimate_json(seed_difference_interval(*(m.mean(axis=-1) for m in scores)))
                                 if min(len(x.runs), len(y.runs)) > 1 else None)}
    return result


def run_pairs(a: Method, b: Method) -> list[tuple[Run, Run]]:
    """The per-checkpoint pairs: A's k-th run with B's k-th run, as listed (the shorter list's)."""
    return list(zip(a.runs, b.runs, strict=False))


# -- tables (cells as strings; ``terminal.text_table`` / ``markdown_table`` lay them out) --------
ONE_SEED = "(1 seed)"
"""In place of an interval over seeds where one run has none: resampling one run within each
scene gives that run back, so its interval would be a point, which reads as certainty."""


ONE_SEED_NOTE = (f"{ONE_SEED}: a method of one run (one training seed) has no interval over seeds; "
                 "P(X > Y) of two such methods has none either.")


def one_seed_notes(summaries: list[dict]) -> list[str]:
    """``[ONE_SEED_NOTE]`` where a method has one run, else []."""
    return [ONE_SEED_NOTE] if any(len(summary["runs"]) == 1 for summary in summaries) else []


def _with_interval(estimate: dict, scale: float = 100.0, seeds: bool = True) -> str:
    """``{value, low, high}`` of a fraction: percent (scale 100) or a probability (scale 1);
    ``seeds`` False: the value and ``ONE_SEED``, no interval."""
    probability = scale == 1.0
    value = f"{estimate['value']:.2f}" if probability else percent(estimate["value"])
    if not seeds:
        return f"{value} {ONE_SEED}"
    if probability:
        return f"{value} [{estimate['low']:.2f}, {estimate['high']:.2f}]"
    return f"{value} {interval((estimate['low'], estimate['high']))}"


def summary_table(summaries: list[dict]) -> tuple[list[str], list[list[str]]]:
    """Headers and one row per ``method_summary``: runs, per-run SR, SR mean and IQM with their
    intervals (a method of one run: ``ONE_SEED``), the same for SPL (percent)."""
    headers = ["method", "runs"]
    for metric in ("SR", "SPL"):
        headers += [f"{metric} per run", f"{metric} mean [95% CI]", f"{metric} IQM [95% CI]"]
    rows = []
    for summary in summaries:
        cells = [summary["method"], str(len(summary["runs"]))]
        for metric in METRICS:
            cells += [" ".join(percent(run[metric]) for run in summary["runs"]),
                      *(_with_interval(summary[metric][name], seeds=len(summary["runs"]) > 1)
                        for name in ESTIMATORS)]
        rows.append(cells)
    return headers, rows


SEED_COUNT_TITLE = f"Training seeds for a +-{SEED_HALF_WIDTH_POINTS}-point interval"
SEED_COUNT_NOTE = (f"Seeds for +-{SEED_HALF_WIDTH_POINTS}: the fewest n with t(0.975, n - 1) sd / sqrt(n) <= "
                   f"{SEED_HALF_WIDTH_POINTS} points, sd the standard deviation of the runs' SR (SPL) over "
                   "their episodes, at the sd and at the ends of its chi-square 95% interval.")


def seed_count_sections(summaries: list[dict]) -> list[tuple[str, list[str], list[list[str]]]]:
    """``[(SEED_COUNT_TITLE, headers, rows)]`` of ``seed_count_table``, or [] where no method
    has two runs."""
    headers, rows = seed_count_table(summaries)
    return [(SEED_COUNT_TITLE, headers, rows)] if rows else []


def seed_count_table(summaries: list[dict]) -> tuple[list[str], list[list[str]]]:
    """Headers and one row per ``method_summary`` of two runs or more: the runs, then per metric
    the sd over seeds (points) [95% CI] and the seeds a +- 2-point interval needs [at the CI's ends]."""
    headers = ["method", "runs"]
    for metric in ("SR", "SPL"):
        headers += [f"{metric} sd over seeds [95% CI]", f"seeds for {metric} +-{SEED_HALF_WIDTH_POINTS}"]
    rows = []
    for summary in summaries:
        if summary["sr"]["seed_count"] is None:
            continue
        cells = [summary["method"], str(len(summary["runs"]))]
        for metric in METRICS:
            count = summary[metric]["seed_count"]
            cells += [_with_interval(count["sd"]),
                      f"{count['seeds']['value']} [{count['seeds']['low']}, {count['seeds']['high']}]"]
        rows.append(cells)
    return headers, rows


def improvement_table(improvements: list[dict]) -> tuple[list[str], list[list[str]]]:
    """Headers and one row per ``improvement``: P(X > Y) of SR and of SPL with intervals (one
    run each: ``ONE_SEED``; one run on one side: the interval holds the other side's seeds)."""
    return (["probability of improvement", "SR [95% CI]", "SPL [95% CI]"],
            [[f"P({item['x']} > {item['y']})",
              *(_with_interval(item[metric]["probability"], 1.0, seeds=max(item["runs"]) > 1)
                for metric in METRICS)]
             for item in improvements])


DIFFERENCE_TITLE = "Difference of the means over training seeds"
DIFFERENCE_NOTE = ("X - Y: the first named method's mean minus the second's, in points, with the stratified "
                   "bootstrap interval (the runs at hand redrawn within each scene) and Welch's t interval "
                   "over the runs' scores, a run's score its mean over the scenes (the training seeds as the "
                   "sample: wider with few seeds; - where a side has one run).")


def _signed_cell(estimate: dict | None) -> str:
    """``{value, low, high}`` of a difference in points with its interval; None: ``-``."""
    return "-" if estimate is None else signed_interval(estimate["value"], estimate["low"], estimate["high"])


def _difference_cell(estimate: dict, seeds: bool) -> str:
    """The bootstrap difference in points; two one-run methods: the value and ``ONE_SEED``."""
    return _signed_cell(estimate) if seeds else f"{100 * estimate['value']:+.1f} {ONE_SEED}"


def difference_sections(improvements: list[dict]) -> list[tuple[str, list[str], list[list[str]]]]:
    """``[(DIFFERENCE_TITLE, headers, rows)]``, a row per ``improvement``: X - Y of SR and SPL
    with the bootstrap and the Welch interval; [] where there is no improvement."""
    headers = ["difference"]
    for metric in ("SR", "SPL"):
        headers += [f"{metric} [bootstrap 95% CI]", f"{metric} [Welch t 95% CI]"]
    rows = [[f"{item['x']} - {item['y']}",
             *(cell for metric in METRICS for cell in (
                 _difference_cell(item[metric]["difference"], seeds=max(item["runs"]) > 1),
                 _signed_cell(item[metric]["difference_welch"])))]
            for item in improvements]
    return [(DIFFERENCE_TITLE, headers, rows)] if rows else []
