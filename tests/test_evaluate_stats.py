"""Intervals and paired tests against known values and literal reference computations."""

from __future__ import annotations

import importlib
import itertools
import math

import numpy as np
import pytest
from scipy.stats import mannwhitneyu, ttest_ind

from ditaeval.evaluate.metrics import group_metrics, spl_values, summarize
from ditaeval.evaluate.stats import (
    aggregate_mean,
    auc_score,
    bootstrap_means,
    expected_calibration_error,
    hierarchical_bootstrap,
    holm_adjust,
    interquartile_mean,
    mcnemar_exact,
    paired_bootstrap,
    precision_recall,
    probability_of_improvement,
    reliability_bins,
    seed_difference_interval,
    seed_mean_interval,
    seed_sd_interval,
    seeds_for_half_width,
    stratified_bootstrap,
    stratified_resamples,
    wilson_interval,
)


def wilson_formula(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The textbook Wilson score interval."""
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


@pytest.mark.parametrize("k,n", [(8, 10), (0, 25), (25, 25), (714, 1000), (1, 3)])
def test_wilson_matches_the_formula(k, n):
    low, high = wilson_interval(k, n)
    ref_low, ref_high = wilson_formula(k, n)
    assert low == pytest.approx(ref_low, abs=1e-9) and high == pytest.approx(ref_high, abs=1e-9)


def test_wilson_known_value_and_empty():
    assert wilson_interval(8, 10) == pytest.approx((0.490162, 0.943318), abs=1e-6)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))


def test_mcnemar_exact_known_values():
    a = np.array([1] * 1 + [0] * 9 + [1] * 5 + [0] * 5, dtype=bool)
    b = np.array([0] * 1 + [1] * 9 + [1] * 5 + [0] * 5, dtype=bool)
    result = mcnemar_exact(a, b)
    assert (result.n, result.a_only, result.b_only) == (20, 1, 9)
    assert result.p_value == pytest.approx(2 * (1 + 10) / 1024)  # 2 * P(X <= 1), X ~ Bin(10, 1/2)
    assert mcnemar_exact(a, a).p_value == 1.0
    assert mcnemar_exact(np.ones(6, bool), np.zeros(6, bool)).p_value == pytest.approx(2 / 64)


def literal_bootstrap_means(values, groups, resamples, seed):
    """Resample by resample, group by group, member by member, with the documented draws."""
    labels = sorted(set(groups))
    members = [[v for v, g in zip(values, groups, strict=True) if g == label] for label in labels]
    rng = np.random.default_rng(seed)
    picked = rng.integers(len(labels), size=(resamples, len(labels)))
    total_draws = sum(len(members[g]) for g in picked.reshape(-1))
    uniforms = iter(rng.random(total_draws).tolist())
    means = []
    for r in range(resamples):
        drawn = []
        for g in picked[r]:
            group = members[g]
            for _ in range(len(group)):
                drawn.append(group[int(next(uniforms) * len(group))])
        means.append(sum(drawn) / len(drawn))
    return np.array(means)


def test_hierarchical_bootstrap_equals_the_literal_loop():
    rng = np.random.default_rng(3)
    groups = np.array(["s2"] * 7 + ["s0"] * 3 + ["s1"] * 12 + ["s0"] * 2)
    values = rng.random(len(groups))
    fast = bootstrap_means(values, groups, resamples=300, seed=11)
    slow = literal_bootstrap_means(values.tolist(), groups.tolist(), 300, 11)
    np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-12)


def test_bootstrap_is_seeded_and_degenerate_on_constants():
    values = np.random.default_rng(0).random(50)
    groups = np.repeat(np.arange(5), 10)
    assert hierarchical_bootstrap(values, groups, seed=4) == hierarchical_bootstrap(values, groups, seed=4)
    assert hierarchical_bootstrap(values, groups, seed=4) != hierarchical_bootstrap(values, groups, seed=5)
    assert hierarchical_bootstrap(np.full(20, 0.25), np.arange(20) % 4) == (0.25, 0.25)


def test_one_group_bootstrap_approaches_the_normal_interval():
    values = np.random.default_rng(1).random(2000)
    low, high = hierarchical_bootstrap(values, np.zeros(2000), resamples=2000, seed=0)
    half = 1.96 * values.std(ddof=1) / math.sqrt(len(values))
    assert low == pytest.approx(values.mean() - half, abs=0.15 * half)
    assert high == pytest.approx(values.mean() + half, abs=0.15 * half)


def test_scene_resampling_widens_the_interval_when_scenes_differ():
    # Two kinds of scenes: all-success and all-failure. Resampling scenes sees that.
    values = np.repeat([1.0, 0.0, 1.0, 0.0, 1.0, 0.0], 30)
    scenes = np.repeat(np.arange(6), 30)
    scene_low, scene_high = hierarchical_bootstrap(values, scenes, seed=0)
    flat_low, flat_high = hierarchical_bootstrap(values, np.arange(len(values)), seed=0)
    assert scene_high - scene_low > 2 * (flat_high - flat_low)


def test_paired_bootstrap_difference():
    a = np.array([1, 0, 1, 0, 1, 0, 1, 0], dtype=float)
    same = paired_bootstrap(a, a, np.arange(8) % 2)
    assert (same.difference, same.low, same.high) == (0.0, 0.0, 0.0)
    better = paired_bootstrap(a, np.ones(8), np.arange(8) % 4)
    assert better.difference == 0.5 and 0.0 <= better.low <= 0.5 <= better.high <= 1.0


def test_holm_worked_examples():
    # Holm (1979) as in the Wikipedia worked example: m = 4, sorted 0.005, 0.01, 0.03, 0.04
    # -> 4 * 0.005 = 0.02, 3 * 0.01 = 0.03, 2 * 0.03 = 0.06, max(0.06, 1 * 0.04) = 0.06.
    adjusted = holm_adjust([0.01, 0.04, 0.03, 0.005])
    np.testing.assert_allclose(adjusted, [0.03, 0.06, 0.06, 0.02])
    assert (adjusted <= 0.05).tolist() == [True, False, False, True]  # H1 and H4 rejected
    # R: p.adjust(c(0.01, 0.02, 0.03, 0.04, 0.05), "holm") = 0.05 0.08 0.09 0.09 0.09
    np.testing.assert_allclose(holm_adjust([0.01, 0.02, 0.03, 0.04, 0.05]), [0.05, 0.08, 0.09, 0.09, 0.09])
    np.testing.assert_allclose(holm_adjust([0.5, 0.9]), [1.0, 1.0])  # capped at 1
    np.testing.assert_allclose(holm_adjust([0.01, 0.01]), [0.02, 0.02])  # ties
    assert len(holm_adjust([])) == 0


def literal_holm(p_values):
    """Step down through the sorted p-values, as the procedure is written."""
    m = len(p_values)
    order = sorted(range(m), key=lambda i: p_values[i])
    adjusted, running = [0.0] * m, 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p_values[i]))
        adjusted[i] = running
    return adjusted


def test_holm_equals_the_literal_step_down():
    rng = np.random.default_rng(0)
    p = rng.random(12) ** 3
    adjusted = holm_adjust(p)
    np.testing.assert_allclose(adjusted, literal_holm(p.tolist()), rtol=0, atol=1e-15)
    assert np.all(adjusted >= p) and np.all(adjusted <= np.minimum(1, len(p) * p) + 1e-15)


@pytest.mark.parametrize("seed", range(4))
def test_auc_is_mann_whitney_u_over_pairs(seed):
    rng = np.random.default_rng(seed)
    n = 20 + 15 * seed
    scores = np.round(rng.random(n), 1)  # ties on purpose
    labels = rng.random(n) < 0.4
    positives, negatives = scores[labels], scores[~labels]
    u = mannwhitneyu(positives, negatives, alternative="two-sided").statistic
    assert auc_score(scores, labels) == pytest.approx(u / (len(positives) * len(negatives)), abs=1e-12)
    pairs = list(itertools.product(positives, negatives))  # a tie counts one half
    expected = np.mean([1.0 if a > b else 0.5 if a == b else 0.0 for a, b in pairs])
    assert auc_score(scores, labels) == pytest.approx(expected, abs=1e-12)


def test_auc_known_values():
    assert auc_score([0.9, 0.8, 0.1], [True, True, False]) == 1.0
    assert auc_score([0.1, 0.2, 0.9], [True, True, False]) == 0.0
    assert auc_score([0.5, 0.5, 0.5, 0.5], [True, False, True, False]) == 0.5
    assert auc_score([0.2, 0.6, 0.4, 0.8], [False, True, True, False]) == 0.5  # 2 of 4 pairs
    assert np.isnan(auc_score([0.1, 0.2], [True, True]))


def test_reliability_bins_and_ece_by_hand():
    # 4 bins of width 0.25; 1.0 goes into the last bin.
    probs = np.array([0.1, 0.2, 0.3, 0.6, 0.9, 1.0])
    labels = np.array([0, 0, 1, 1, 1, 0])
    table = reliability_bins(probs, labels, bins=4)
    np.testing.assert_allclose(table["low"], [0.0, 0.25, 0.5, 0.75])
    np.testing.assert_allclose(table["high"], [0.25, 0.5, 0.75, 1.0])
    assert table["count"].tolist() == [2, 1, 1, 2]
    np.testing.assert_allclose(table["mean_prob"], [0.15, 0.3, 0.6, 0.95])
    np.testing.assert_allclose(table["observed"], [0.0, 1.0, 1.0, 0.5])
    # (2 * |0 - 0.15| + |1 - 0.3| + |1 - 0.6| + 2 * |0.5 - 0.95|) / 6 = 2.3 / 6
    assert expected_calibration_error(probs, labels, bins=4) == pytest.approx(2.3 / 6)


def test_calibration_with_empty_bins():
    probs = np.array([0.05, 0.05, 0.95, 0.95, 1.0])
    labels = np.array([0, 1, 1, 1, 1])
    table = reliability_bins(probs, labels, bins=10)
    assert table["count"].tolist() == [2, 0, 0, 0, 0, 0, 0, 0, 0, 3]
    assert table["mean_prob"].iloc[1:9].isna().all() and table["observed"].iloc[1:9].isna().all()
    # bin 0: |0.5 - 0.05| * 2/5; bin 9: |1 - (0.95+0.95+1)/3| * 3/5
    expected = 0.45 * 2 / 5 + abs(1 - 2.9 / 3) * 3 / 5
    assert expected_calibration_error(probs, labels, bins=10) == pytest.approx(expected)
    assert expected_calibration_error(np.array([0.3, 0.7]), np.array([0, 1]), bins=2) == pytest.approx(0.3)
    assert np.isnan(expected_calibration_error(np.array([]), np.array([])))


def test_precision_recall():
    assert precision_recall([1, 1, 0, 0], [1, 0, 1, 0]) == (0.5, 0.5)
    assert precision_recall([1, 1, 1, 0], [1, 1, 0, 0]) == (2 / 3, 1.0)
    precision, recall = precision_recall([0, 0], [1, 0])
    assert np.isnan(precision) and recall == 0.0


def test_group_metrics_and_spl():
    success = np.array([True, False, True, True])
    length = np.array([4, 200, 10, 3])
    optimal = np.array([4, 6, 5, 3])
    spl = spl_values(success, length, optimal)
    np.testing.assert_allclose(spl, [1.0, 0.0, 0.5, 1.0])
    m = group_metrics(success, spl, length, np.array([True, False, True, True]), np.zeros(4))
    assert m["n"] == 4 and m["successes"] == 3 and m["sr"] == 0.75 and m["spl"] == 0.625
    assert m["mean_length"] == 54.25 and m["done_share"] == 0.75
    assert m["sr_ci"] == [round(v, 6) for v in wilson_interval(3, 4)]


def test_summarize_groups_and_room_average():
    def record(i, room, scene, target, success, optimal):
        steps = [{"t": t, "action": 5 if success and t == optimal else 0, "policy_action": 0,
                  "decision": "policy", "detected": success and t == optimal,
                  "visible": success and t == optimal} for t in range(optimal + 1)]
        return {"id": i, "key": f"{scene}/{i}", "scene": scene, "room": room, "target": target,
                "optimal_length": optimal, "success": success, "length": optimal + 1, "steps": steps,
                "spl": round(success * optimal / (optimal + 1), 6),
                "ended_by": "done" if success else "max_steps", "agent": "x"}

    records = [record(0, "Kitchen", "FloorPlan21", "Mug", True, 3),
               record(1, "Kitchen", "FloorPlan21", "Apple", False, 6),
               record(2, "Bedroom", "FloorPlan321", "CD", True, 8),
               record(3, "Bedroom", "FloorPlan322", "CD", True, 2)]
    summary = summarize(records, resamples=200)
    assert summary["all"]["n"] == 4 and summary["all"]["sr"] == 0.75
    assert summary["L>=5"]["n"] == 2 and summary["L>=5"]["sr"] == 0.5
    assert summary["per_room"]["Kitchen"]["sr"] == 0.5 and summary["per_room"]["Bedroom"]["sr"] == 1.0
    assert summary["per_target"]["CD"]["n"] == 2 and set(summary["per_scene"]) == {
        "FloorPlan21", "FloorPlan321", "FloorPlan322"}
    assert summary["room_average"] == {"rooms": 2, "sr": 0.75, "spl": round(
        (summary["per_room"]["Kitchen"]["spl"] + summary["per_room"]["Bedroom"]["spl"]) / 2, 6)}
    assert summary["all"]["done_share"] == 0.75
    termination = summary["termination"]  # the successes see the target only at their Done step
    assert termination["all"]["ever_visible"] == {"episodes": 3, "share": 0.75, "sr": 1.0}
    assert termination["per_room"]["Kitchen"]["categories"]["ran_out_never_detected"] == 1


# -- method-level estimates over training runs (rliable) ---------------------------------------------
# 3 runs x 4 tasks, and a second method of 2 runs; the expected values by hand below.
RUNS_X = np.array([[0.2, 0.5, 0.9, 0.4],
                   [0.6, 0.5, 0.7, 0.0],
                   [0.4, 0.3, 1.0, 0.8]])
RUNS_Y = np.array([[0.4, 0.5, 0.8, 0.1],
                   [0.1, 0.6, 0.9, 0.4]])


def test_mean_and_iqm_by_hand():
    assert aggregate_mean(RUNS_X) == pytest.approx((2.0 + 1.8 + 2.5) / 12)  # the row sums over 12
    # sorted: 0.0 0.2 0.3 | 0.4 0.4 0.5 0.5 0.6 0.7 | 0.8 0.9 1.0 (12 scores: 3 cut at each end)
    assert interquartile_mean(RUNS_X) == pytest.approx((0.4 + 0.4 + 0.5 + 0.5 + 0.6 + 0.7) / 6)
    # 8 scores: 2 cut at each end of 0.1 0.1 | 0.4 0.4 0.5 0.6 | 0.8 0.9
    assert interquartile_mean(RUNS_Y) == pytest.approx((0.4 + 0.4 + 0.5 + 0.6) / 4)
    batch = np.stack([RUNS_X, RUNS_X[::-1], np.zeros((3, 4))])  # a leading batch axis
    assert interquartile_mean(batch) == pytest.approx([31 / 60, 31 / 60, 0.0])
    assert aggregate_mean(batch) == pytest.approx([0.525, 0.525, 0.0])


def test_probability_of_improvement_by_hand():
    # Per task the 6 pairs (x, y), ties 1/2: task 0 {.2 .6 .4} vs {.4 .1}: 0 + 1 + 1 + 1 + .5 + 1;
    # task 1 {.5 .5 .3} vs {.5 .6}: .5 + 0 + .5 + 0 + 0 + 0; tasks 2 and 3: 3.5 each.
    expected = (4.5 + 1.0 + 3.5 + 3.5) / 6 / 4
    assert probability_of_improvement(RUNS_X, RUNS_Y) == pytest.approx(expected)
    assert probability_of_improvement(RUNS_Y, RUNS_X) == pytest.approx(1 - expected)
    assert probability_of_improvement(RUNS_X, RUNS_X) == pytest.approx(0.5)
    assert probability_of_improvement(RUNS_X + 1, RUNS_Y) == 1.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_probability_of_improvement_is_the_mann_whitney_u_per_task(seed):
    rng = np.random.default_rng(seed)
    x, y = rng.integers(0, 5, (5, 7)) / 4, rng.integers(0, 5, (3, 7)) / 4  # with ties
    per_task = [mannwhitneyu(x[:, t], y[:, t]).statistic / 15 for t in range(7)]
    assert probability_of_improvement(x, y) == pytest.approx(np.mean(per_task))
    labels = np.r_[np.ones(5, bool), np.zeros(3, bool)]
    assert probability_of_improvement(x, y) == pytest.approx(
        np.mean([auc_score(np.r_[x[:, t], y[:, t]], labels) for t in range(7)]))


def test_stratified_resamples_draw_runs_within_each_task():
    picked = np.random.default_rng(5).integers(3, size=(40, 3, 4))  # the documented draws
    drawn = stratified_resamples(RUNS_X, 40, np.random.default_rng(5))
    assert drawn.shape == (40, 3, 4)
    for b, r, t in itertools.product(range(40), range(3), range(4)):
        assert drawn[b, r, t] == RUNS_X[picked[b, r, t], t]


def test_stratified_bootstrap_is_seeded_and_keeps_the_tasks():
    estimate = stratified_bootstrap(aggregate_mean, (RUNS_X,), resamples=500, seed=3)
    assert estimate == stratified_bootstrap(aggregate_mean, (RUNS_X,), resamples=500, seed=3)
    assert estimate != stratified_bootstrap(aggregate_mean, (RUNS_X,), resamples=500, seed=4)
    assert estimate.value == pytest.approx(0.525) and estimate.low < 0.525 < estimate.high
    # the smallest and largest possible means: every task's lowest (highest) run three times
    assert estimate.low >= RUNS_X.min(axis=0).mean() and estimate.high <= RUNS_X.max(axis=0).mean()
    # runs that agree within every task: nothing to resample (tasks are not resampled)
    same = np.tile([[0.1, 0.9, 0.4, 0.4]], (3, 1))
    assert stratified_bootstrap(aggregate_mean, (same,), resamples=200).low == pytest.approx(0.45)
    assert stratified_bootstrap(interquartile_mean, (RUNS_X[:1],), resamples=200).high == pytest.approx(
        interquartile_mean(RUNS_X[:1]))  # one run: a point


def test_stratified_bootstrap_of_two_methods_resamples_each_independently():
    estimate = stratified_bootstrap(probability_of_improvement, (RUNS_X, RUNS_Y), resamples=300, seed=2)
    rng = np.random.default_rng(2)
    drawn_x, drawn_y = stratified_resamples(RUNS_X, 300, rng), stratified_resamples(RUNS_Y, 300, rng)
    literal = [probability_of_improvement(drawn_x[b], drawn_y[b]) for b in range(300)]
    assert (estimate.low, estimate.high) == pytest.approx(tuple(np.quantile(literal, [0.025, 0.975])))
    assert estimate.value == pytest.approx(12.5 / 24)


def test_stratified_bootstrap_interval_covers_the_mean():
    """Runs drawn around a known per-task mean: the 95% interval of the aggregate mean covers
    the true mean in most of 200 repetitions (a percentile interval of 8 runs: a little under 95%)."""
    rng = np.random.default_rng(0)
    task_means = rng.random(6)
    covered = 0
    for repetition in range(200):
        scores = task_means + 0.2 * rng.standard_normal((8, 6))
        estimate = stratified_bootstrap(aggregate_mean, (scores,), resamples=400, seed=repetition)
        covered += estimate.low <= task_means.mean() <= estimate.high
    assert 0.85 <= covered / 200 <= 0.99


def _rliable(module: str):
    """rliable's ``module``, or a skip: the package is optional (``rliable.library`` also needs an
    ``arch`` that imports with this pandas)."""
    try:
        return importlib.import_module(f"rliable.{module}")
    except Exception as err:  # ImportError, or arch 7's TypeError with pandas 3
        pytest.skip(f"rliable.{module} does not import: {type(err).__name__}: {err}")


@pytest.mark.parametrize("seed", [0, 1])
def test_point_estimates_equal_rliable(seed):
    metrics = _rliable("metrics")
    rng = np.random.default_rng(seed)
    x, y = rng.integers(0, 9, (5, 11)) / 8, rng.integers(0, 9, (4, 11)) / 8
    assert interquartile_mean(x) == pytest.approx(metrics.aggregate_iqm(x))
    assert aggregate_mean(x) == pytest.approx(metrics.aggregate_mean(x))
    assert probability_of_improvement(x, y) == pytest.approx(metrics.probability_of_improvement(x, y))
    assert probability_of_improvement(x, x) == pytest.approx(metrics.probability_of_improvement(x, x))


def test_intervals_agree_with_rliable_stratified_bootstrap():
    library, metrics = _rliable("library"), _rliable("metrics")
    rng = np.random.default_rng(7)
    x = rng.random((5, 10))
    y = x - 0.1 + 0.1 * rng.random((5, 10))
    np.random.seed(0)  # rliable draws its resamples from numpy's global generator
    _, theirs = library.get_interval_estimates(
        {"x": x}, lambda s: np.array([metrics.aggregate_iqm(s), metrics.aggregate_mean(s)]), reps=2000)
    ours = [stratified_bootstrap(f, (x,), resamples=2000) for f in (interquartile_mean, aggregate_mean)]
    for column, estimate in enumerate(ours):
        assert (estimate.low, estimate.high) == pytest.approx(tuple(theirs["x"][:, column]), abs=0.02)
    np.random.seed(0)
    _, theirs = library.get_interval_estimates(
        {"xy": (x, y)}, lambda a, b: np.array([metrics.probability_of_improvement(a, b)]), reps=1000)
    ours = stratified_bootstrap(probability_of_improvement, (x, y), resamples=1000)
    assert (ours.low, ours.high) == pytest.approx(tuple(theirs["xy"][:, 0]), abs=0.04)


# -- how many seeds: closed forms of chi-square and t with 1 and 2 degrees of freedom -------------
def test_seed_sd_interval_by_the_chi_square_of_two_degrees():
    # chi-square with 2 degrees of freedom: P(X <= x) = 1 - exp(-x / 2), so q(p) = -2 ln(1 - p).
    estimate = seed_sd_interval(np.array([0.50, 0.55, 0.60]))
    assert estimate.value == pytest.approx(0.05)
    assert estimate.low == pytest.approx(0.05 * (2 / (-2 * math.log(0.025))) ** 0.5)
    assert estimate.high == pytest.approx(0.05 * (2 / (-2 * math.log(0.975))) ** 0.5)
    with pytest.raises(ValueError, match="two seeds"):
        seed_sd_interval(np.array([0.5]))


def test_seeds_for_half_width_by_the_t_of_one_and_two_degrees():
    # t(0.975, 1) = tan(0.475 pi) = 12.706; t(0.975, 2) = 0.95 / sqrt(2 0.975 0.025) = 4.303.
    t1, t2 = math.tan(0.475 * math.pi), 0.95 / math.sqrt(2 * 0.975 * 0.025)
    assert seeds_for_half_width(0.01, 0.1) == 2  # 12.706 0.01 / sqrt(2) = 0.090
    assert t1 * 0.02 / math.sqrt(2) > 0.1 >= t2 * 0.02 / math.sqrt(3)
    assert seeds_for_half_width(0.02, 0.1) == 3
    assert seeds_for_half_width(0.0, 0.02) == 2
    # t tables: t(0.975, 25) = 2.0595, t(0.975, 26) = 2.0555: 2.0595 5 / sqrt(26) = 2.020 > 2,
    # 2.0555 5 / sqrt(27) = 1.978 <= 2 (points).
    assert seeds_for_half_width(5.0, 2.0) == 27
    assert seeds_for_half_width(0.05, 0.02) == 27
    with pytest.raises(ValueError, match="positive"):
        seeds_for_half_width(0.05, 0.0)


def test_seed_difference_interval_is_welch_t_with_two_degrees_where_one_side_agrees():
    # y without spread: Welch's df = (s_x^2 / 3)^2 / ((s_x^2 / 3)^2 / 2) = 2, and
    # t(0.975, 2) = 0.95 / sqrt(2 0.975 0.025) = 4.303, so 0.15 +- 4.303 0.05 / sqrt(3).
    half = 0.95 / math.sqrt(2 * 0.975 * 0.025) * 0.05 / math.sqrt(3)
    estimate = seed_difference_interval(np.array([0.50, 0.55, 0.60]), np.array([0.40, 0.40, 0.40]))
    assert (estimate.value, estimate.low, estimate.high) == pytest.approx((0.15, 0.15 - half, 0.15 + half))
    swapped = seed_difference_interval(np.array([0.40, 0.40, 0.40]), np.array([0.50, 0.55, 0.60]))
    assert (swapped.low, swapped.high) == pytest.approx((-0.15 - half, -0.15 + half))
    point = seed_difference_interval(np.array([0.5, 0.5]), np.array([0.3, 0.3, 0.3]))
    assert (point.value, point.low, point.high) == pytest.approx((0.2, 0.2, 0.2))
    with pytest.raises(ValueError, match="two seeds"):
        seed_difference_interval(np.array([0.5]), np.array([0.4, 0.5]))


def test_seed_difference_interval_agrees_with_scipys_welch_test():
    x, y = np.array([0.575, 0.543, 0.55]), np.array([0.558, 0.454, 0.50, 0.47])
    theirs = ttest_ind(x, y, equal_var=False).confidence_interval(0.95)
    ours = seed_difference_interval(x, y)
    assert (ours.low, ours.high) == pytest.approx((theirs.low, theirs.high))


def test_seed_mean_interval_by_the_t_of_two_degrees():
    # t(0.975, 2) = 4.303: 0.55 +- 4.303 0.05 / sqrt(3)
    half = 0.95 / math.sqrt(2 * 0.975 * 0.025) * 0.05 / math.sqrt(3)
    estimate = seed_mean_interval(np.array([0.50, 0.55, 0.60]))
    assert (estimate.value, estimate.low, estimate.high) == pytest.approx((0.55, 0.55 - half, 0.55 + half))
    assert (seed_mean_interval(np.array([0.3, 0.3])).low, seed_mean_interval(np.array([0.3, 0.3])).high) == (0.3, 0.3)
    with pytest.raises(ValueError, match="two seeds"):
        seed_mean_interval(np.array([0.5]))
