"""Interval estimates and paired tests, as small pure functions over arrays (rliable style).

- ``wilson_interval``: the Wilson score interval of a success rate (scipy's binomtest).
- ``hierarchical_bootstrap``: a percentile interval of a mean that resamples groups
  (scenes) with replacement, then episodes with replacement within each drawn group, so
  the interval reflects that episodes of one scene are not independent.
- ``mcnemar_exact``: McNemar's exact test on paired successes (binomial test on the
  discordant pairs).
- ``paired_bootstrap``: the same hierarchical bootstrap applied to per-episode differences
  of two runs on the same episodes.
- ``holm_adjust``: Holm's step-down adjusted p-values (family-wise error control).
- ``auc_score``: the ROC AUC of scores against binary labels (Mann-Whitney U / (n+ n-)).
- ``reliability_bins``, ``expected_calibration_error``: calibration of probabilities.
- ``precision_recall``: precision and recall of the positive class.

Method-level estimates over several training runs (Agarwal et al., "Deep RL at the Edge of
the Statistical Precipice", NeurIPS 2021, and their ``rliable``), on a score matrix
``scores[run, task]`` (here: a run's SR or SPL on one test scene):

- ``aggregate_mean``: the mean over tasks of each task's mean over runs.
- ``interquartile_mean``: the mean of the middle half of all runs x tasks scores.
- ``probability_of_improvement``: P(X > Y) + P(X = Y) / 2 between the runs of two methods on
  a task, averaged over tasks.
- ``stratified_bootstrap``: a statistic with its percentile interval over resamples that draw
  each matrix's runs with replacement within every task (tasks are kept), each matrix
  independently.

How many training seeds a method needs (the power analysis of Colas, Sigaud and Oudeyer, "How
Many Random Seeds?", 2018), from the scores of the seeds at hand, float [R]:

- ``seed_sd_interval``: their sample standard deviation with its chi-square interval.
- ``seeds_for_half_width``: the fewest seeds whose Student-t interval of the mean is at most
  +- a given half width, for seeds of a given standard deviation.
- ``seed_mean_interval``: the mean over seeds with its Student-t interval, the seeds the sample.
- ``seed_difference_interval``: the difference of two methods' means over seeds with Welch's
  t interval, the seeds alone the sample (the test episodes held fixed).

rliable itself is not used: ``pip install rliable==1.2.0`` installs cleanly (no downgrade), but
its bootstrap (``rliable.library``) needs ``arch<8``, whose 7.2 does not import with pandas 3
(and arch 8 and 9 refuse the ``random_state`` rliable passes), so these estimators are written
here and tested against ``rliable.metrics`` (and ``rliable.library`` where it imports).

Every random draw comes from ``np.random.default_rng(seed)``: same inputs, same interval.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.stats import binomtest, chi2, norm, rankdata, t

DEFAULT_RESAMPLES = 2000
DEFAULT_BOOTSTRAP_SEED = 0
CONFIDENCE = 0.95


def wilson_interval(successes: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval of ``successes / n``; (nan, nan) when ``n == 0``."""
    if n <= 0:
        return (float("nan"), float("nan"))
    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence,
                                                           method="wilson")
    return (float(ci.low), float(ci.high))


def _group_layout(groups: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stable order that puts each group's episodes together, group start offsets, sizes."""
    _, codes = np.unique(np.asarray(groups), return_inverse=True)
    order = np.argsort(codes, kind="stable")
    sizes = np.bincount(codes)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    return order, starts, sizes


def bootstrap_means(values: np.ndarray, groups: np.ndarray, resamples: int = DEFAULT_RESAMPLES,
                    seed: int = DEFAULT_BOOTSTRAP_SEED) -> np.ndarray:
    """float64 [resamples]: means of hierarchical resamples (groups, then members).

    values: float [n], one per episode; groups: [n] labels (e.g. scene names).
    Resample r draws G groups with replacement (``rng.integers(G, size=(R, G))``), then for
    each drawn group of size m, m members with replacement (``floor(u * m)`` with u from
    one ``rng.random`` call, in resample, drawn-group, member order). The mean weights
    every drawn episode equally.
    """
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if len(values) == 0:
        return np.full(resamples, np.nan)
    order, starts, sizes = _group_layout(groups)
    sorted_values = values[order]
    rng = np.random.default_rng(seed)
    picked = rng.integers(len(sizes), size=(resamples, len(sizes)))  # [R, G] group draws
    counts = sizes[picked].reshape(-1)  # members to draw for each (resample, drawn group)
    draws_start = np.repeat(starts[picked].reshape(-1), counts)
    draws_size = np.repeat(counts, counts)
    members = draws_start + np.floor(rng.random(counts.sum()) * draws_size).astype(np.int64)
    resample_of_draw = np.repeat(np.arange(resamples), counts.reshape(resamples, -1).sum(axis=1))
    totals = np.bincount(resample_of_draw, weights=sorted_values[members], minlength=resamples)
    return totals / counts.reshape(resamples, -1).sum(axis=1)


def percentile_interval(samples: np.ndarray, confidence: float = CONFIDENCE) -> tuple[float, float]:
    if np.isnan(samples).any():
        return (float("nan"), float("nan"))
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(samples, [tail, 1.0 - tail])
    return (float(low), float(high))


def hierarchical_bootstrap(values: np.ndarray, groups: np.ndarray,
                           resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_BOOTSTRAP_SEED,
                           confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Percentile interval of the mean of ``values`` (groups, then members, resampled)."""
    return percentile_interval(bootstrap_means(values, groups, resamples, seed), confidence)


@dataclass(frozen=True)
class McNemarResult:
    """a_only: pairs where only A succeeded; b_only: only B; p_value: exact, two-sided."""

    n: int
    a_only: int
    b_only: int
    p_value: float


def mcnemar_exact(success_a: np.ndarray, success_b: np.ndarray) -> McNemarResult:
    """McNemar's exact test: under H0 a discordant pair favours A or B with probability 1/2."""
    a = np.asarray(success_a, dtype=bool)
    b = np.asarray(success_b, dtype=bool)
    a_only = int((a & ~b).sum())
    b_only = int((~a & b).sum())
    discordant = a_only + b_only
    p_value = 1.0 if discordant == 0 else float(binomtest(a_only, discordant, 0.5).pvalue)
    return McNemarResult(n=len(a), a_only=a_only, b_only=b_only, p_value=p_value)


@dataclass(frozen=True)
class PairedDifference:
    """Mean of (B - A) over paired episodes and its hierarchical-bootstrap interval."""

    n: int
    difference: float
    low: float
    high: float


def paired_bootstrap(values_a: np.ndarray, values_b: np.ndarray, groups: np.ndarray,
                     resamples: int = DEFAULT_RESAMPLES, seed: int = DEFAULT_BOOTSTRAP_SEED,
                     confidence: float = CONFIDENCE) -> PairedDifference:
    """B minus A on the same episodes; both runs are resampled with the same draws."""
    diff = np.asarray(values_b, dtype=np.float64) - np.asarray(values_a, dtype=np.float64)
    low, high = hierarchical_bootstrap(diff, groups, resamples, seed, confidence)
    return PairedDifference(n=len(diff), difference=float(diff.mean()) if len(diff) else float("nan"),
                            low=low, high=high)


def holm_adjust(p_values) -> np.ndarray:
    """Holm's step-down adjusted p-values (family-wise error control), in input order.

    Sorted ascending p_(1) <= ... <= p_(m): adjusted p_(i) = max_{j <= i} min(1, (m - j + 1)
    p_(j)). Reject H_i at level alpha where the adjusted p-value is <= alpha.
    """
    p = np.asarray(p_values, dtype=np.float64)
    m = len(p)
    if m == 0:
        return p
    order = np.argsort(p, kind="stable")
    scaled = np.minimum(1.0, (m - np.arange(m)) * p[order])
    adjusted = np.empty(m)
    adjusted[order] = np.maximum.accumulate(scaled)
    return adjusted


def auc_score(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve: P(score of a positive > score of a negative), ties 1/2.

    The Mann-Whitney U of the positives, U = R+ - n+ (n+ + 1) / 2 with R+ the sum of their
    ranks among all scores (ties: average rank), divided by n+ n-. NaN when a class is absent.
    """
    scores = np.asarray(scores, dtype=np.float64)
    labels = np.asarray(labels, dtype=bool)
    positives, negatives = scores[labels], scores[~labels]
    if len(positives) == 0 or len(negatives) == 0:
        return float("nan")
    n_pos = len(positives)
    rank_sum = rankdata(np.concatenate([positives, negatives]))[:n_pos].sum()
    return float(rank_sum - n_pos * (n_pos + 1) / 2) / (n_pos * len(negatives))


def reliability_bins(probs: np.ndarray, labels: np.ndarray, bins: int = 10) -> pd.DataFrame:
    """Equal-width bins of predicted P(positive): count, mean prediction, observed rate.

    Columns low, high, count, mean_prob, observed; one row per bin. A probability of
    exactly 1 goes into the last bin. Empty bins have NaN means.
    """
    probs = np.asarray(probs, dtype=np.float64)
    labels = np.asarray(labels, dtype=np.float64)
    index = np.minimum((probs * bins).astype(np.int64), bins - 1)
    count = np.bincount(index, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        confidence = np.bincount(index, weights=probs, minlength=bins) / count
        observed = np.bincount(index, weights=labels, minlength=bins) / count
    edges = np.linspace(0.0, 1.0, bins + 1)
    return pd.DataFrame({"low": edges[:-1], "high": edges[1:], "count": count,
                         "mean_prob": confidence, "observed": observed})


def expected_calibration_error(probs: np.ndarray, labels: np.ndarray, bins: int = 10) -> float:
    """ECE: sum over bins of (bin share) * |observed rate - mean prediction|; NaN if empty."""
    table = reliability_bins(probs, labels, bins)
    total = table["count"].sum()
    if total == 0:
        return float("nan")
    used = table[table["count"] > 0]
    return float((used["count"] / total * (used["observed"] - used["mean_prob"]).abs()).sum())


def precision_recall(predicted: np.ndarray, labels: np.ndarray) -> tuple[float, float]:
    """Precision and recall of the positive class; NaN where undefined (0 / 0)."""
    predicted = np.asarray(predicted, dtype=bool)
    labels = np.asarray(labels, dtype=bool)
    true_positive = int((predicted & labels).sum())
    precision = true_positive / int(predicted.sum()) if predicted.any() else float("nan")
    recall = true_positive / int(labels.sum()) if labels.any() else float("nan")
    return precision, recall


# -- method-level estimates over training runs (rliable) ----------------------------------------
BOOTSTRAP_CHUNK = 250
"""Resamples a statistic is evaluated on at once (bounds the memory of the [B, Rx, Ry, T] pairs)."""


def aggregate_mean(scores: np.ndarray) -> np.ndarray:
    """float [..., R, T] -> [...]: the mean over the T tasks of each task's mean over the R runs
    (``rliable.metrics.aggregate_mean``)."""
    return np.asarray(scores, dtype=np.float64).mean(axis=-2).mean(axis=-1)


def interquartile_mean(scores: np.ndarray) -> np.ndarray:
    """float [..., R, T] -> [...]: the interquartile mean (IQM) of the R T scores of each matrix.

    The n = R T scores sorted, floor(n / 4) dropped at each end, the rest averaged: scipy's
    ``trim_mean(scores, 0.25, axis=None)``, as ``rliable.metrics.aggregate_iqm``.
    """
    scores = np.asarray(scores, dtype=np.float64)
    flat = np.sort(scores.reshape(*scores.shape[:-2], -1), axis=-1)
    cut = int(0.25 * flat.shape[-1])
    return flat[..., cut:flat.shape[-1] - cut].mean(axis=-1)


def probability_of_improvement(scores_x: np.ndarray, scores_y: np.ndarray) -> np.ndarray:
    """float [..., Rx, T] and [..., Ry, T] -> [...]: P(X > Y) of method X over method Y.

    Per task t: the share of the Rx Ry pairs of runs (i, j) with x[i, t] > y[j, t], ties counted
    1/2 (the Mann-Whitney U of X over Rx Ry); then the mean over tasks
    (``rliable.metrics.probability_of_improvement``). 0.5 when X and Y are the same runs.
    """
    x = np.asarray(scores_x, dtype=np.float64)[..., :, None, :]  # [..., Rx, 1, T]
    y = np.asarray(scores_y, dtype=np.float64)[..., None, :, :]  # [..., 1, Ry, T]
    per_task = ((x > y) + 0.5 * (x == y)).mean(axis=(-3, -2))  # [..., T]
    return per_task.mean(axis=-1)


def stratified_resamples(scores: np.ndarray, resamples: int, rng: np.random.Generator) -> np.ndarray:
    """float [R, T] -> [resamples, R, T]: every task's column of R runs drawn with replacement
    (``rng.integers(R, size=(resamples, R, T))``; rliable's ``StratifiedBootstrap``)."""
    scores = np.asarray(scores, dtype=np.float64)
    runs, tasks = scores.shape
    picked = rng.integers(runs, size=(resamples, runs, tasks))
    return scores[picked, np.arange(tasks)]


@dataclass(frozen=True)
class IntervalEstimate:
    """A point estimate and its interval (a percentile bootstrap or a Student-t interval)."""

    value: float
    low: float
    high: float


def stratified_bootstrap(statistic, score_matrices: tuple[np.ndarray, ...], resamples: int = DEFAULT_RESAMPLES,
                         seed: int = DEFAULT_BOOTSTRAP_SEED, confidence: float = CONFIDENCE) -> IntervalEstimate:
    """``statistic(*score_matrices)`` with its percentile interval over stratified resamples.

    score_matrices: float [R_i, T] each (one per method; the same T tasks). Each resample draws
    every matrix's runs within each task (``stratified_resamples``, matrix by matrix from one
    ``default_rng(seed)``), independently across matrices (rliable's
    ``StratifiedIndependentBootstrap``). statistic: float [B, R_i, T] ... -> [B] (also called
    on the matrices as given, without the B axis, for the point estimate).
    """
    matrices = [np.asarray(m, dtype=np.float64) for m in score_matrices]
    if len({m.shape[1] for m in matrices}) != 1:
        raise ValueError("score matrices of different task counts")
    rng = np.random.default_rng(seed)
    drawn = [stratified_resamples(m, resamples, rng) for m in matrices]
    samples = np.concatenate([statistic(*(d[start:start + BOOTSTRAP_CHUNK] for d in drawn))
                              for start in range(0, resamples, BOOTSTRAP_CHUNK)])
    low, high = percentile_interval(samples, confidence)
    return IntervalEstimate(value=float(statistic(*matrices)), low=low, high=high)


# -- how many training seeds --------------------------------------------------------------------
def seed_sd_interval(per_seed: np.ndarray, confidence: float = CONFIDENCE) -> IntervalEstimate:
    """float [R] (R >= 2 seeds' scores) -> their sample standard deviation s (ddof 1) with its
    interval for normally distributed seeds: s sqrt((R - 1) / q) for q the (1 + c) / 2 and the
    (1 - c) / 2 quantiles of chi-square with R - 1 degrees of freedom. With 3 seeds it spans
    0.52 s to 6.3 s at 95%: three seeds cannot pin a seed variance down."""
    scores = np.asarray(per_seed, dtype=np.float64).reshape(-1)
    if len(scores) < 2:
        raise ValueError("a standard deviation over seeds needs two seeds or more")
    degrees = len(scores) - 1
    sd = float(scores.std(ddof=1))
    return IntervalEstimate(value=sd, low=sd * float(np.sqrt(degrees / chi2.ppf((1 + confidence) / 2, degrees))),
                            high=sd * float(np.sqrt(degrees / chi2.ppf((1 - confidence) / 2, degrees))))


def seeds_for_half_width(sd: float, half_width: float, confidence: float = CONFIDENCE) -> int:
    """The fewest seeds n >= 2 whose Student-t interval of the mean over seeds,
    mean +- t_{(1 + c) / 2, n - 1} sd / sqrt(n), is at most +- ``half_width``, for seeds of
    standard deviation ``sd`` (in the units of ``half_width``)."""
    if half_width <= 0:
        raise ValueError("the half width must be positive")
    # The normal interval is narrower than the t interval at every n: start where it fits.
    seeds = max(2, int(np.ceil((norm.ppf((1 + confidence) / 2) * sd / half_width) ** 2)))
    while t.ppf((1 + confidence) / 2, seeds - 1) * sd / np.sqrt(seeds) > half_width:
        seeds += 1
    return seeds


def seed_mean_interval(per_seed: np.ndarray, confidence: float = CONFIDENCE) -> IntervalEstimate:
    """float [R] (R >= 2 seeds' scores) -> their mean with its Student-t interval,
    mean +- t_{(1 + c) / 2, R - 1} s / sqrt(R) (scipy's ``t.interval``): with 3 seeds
    t = 4.30, so an interval over seeds is wide unless the seeds agree."""
    scores = np.asarray(per_seed, dtype=np.float64).reshape(-1)
    if len(scores) < 2:
        raise ValueError("an interval over seeds needs two seeds or more")
    mean, sem = float(scores.mean()), float(scores.std(ddof=1) / np.sqrt(len(scores)))
    if np.ptp(scores) == 0:  # exact: equal floats can leave a variance of 1e-33
        return IntervalEstimate(value=mean, low=mean, high=mean)
    low, high = t.interval(confidence, len(scores) - 1, loc=mean, scale=sem)
    return IntervalEstimate(value=mean, low=float(low), high=float(high))


def seed_difference_interval(per_seed_x: np.ndarray, per_seed_y: np.ndarray,
                             confidence: float = CONFIDENCE) -> IntervalEstimate:
    """float [Rx] and [Ry] (each >= 2 seeds' scores) -> mean(x) - mean(y) with Welch's t
    interval: the difference +- t_{(1 + c) / 2, df} sqrt(v_x + v_y), v = s^2 / R, df by
    Welch-Satterthwaite, (v_x + v_y)^2 / (v_x^2 / (Rx - 1) + v_y^2 / (Ry - 1)) (scipy's
    ``ttest_ind(equal_var=False).confidence_interval``, which warns where one side's seeds
    agree). Unlike the stratified bootstrap, which redraws only the seeds at hand, it widens
    with few seeds (df 2 to 4 for three seeds each). Seeds that agree on both sides give the
    point itself."""
    x = np.asarray(per_seed_x, dtype=np.float64).reshape(-1)
    y = np.asarray(per_seed_y, dtype=np.float64).reshape(-1)
    if min(len(x), len(y)) < 2:
        raise ValueError("a difference over seeds needs two seeds or more on each side")
    difference = float(x.mean() - y.mean())
    variance_x, variance_y = x.var(ddof=1) / len(x), y.var(ddof=1) / len(y)
    if np.ptp(x) == 0 and np.ptp(y) == 0:  # exact: equal floats can leave a variance of 1e-33
        return IntervalEstimate(value=difference, low=difference, high=difference)
    degrees = (variance_x + variance_y) ** 2 / (variance_x ** 2 / (len(x) - 1) + variance_y ** 2 / (len(y) - 1))
    half = float(t.ppf((1 + confidence) / 2, degrees) * np.sqrt(variance_x + variance_y))
    return IntervalEstimate(value=difference, low=difference - half, high=difference + half)
