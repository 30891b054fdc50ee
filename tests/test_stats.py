"""bench.report.stats: IQM and the stratified bootstrap, against known values, brute force and scipy."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats as sps

from bench.report import stats


def test_iqm_known_values():
    # 8 values: trim 2 from each end -> mean of 3..6
    assert stats.iqm([1, 2, 3, 4, 5, 6, 7, 100]) == pytest.approx(4.5)
    # outliers on both ends do not move it
    assert stats.iqm([-1e9, 2, 3, 4, 5, 1e9, 3.5, 4.5]) == pytest.approx(np.mean([3, 3.5, 4, 4.5]))
    assert stats.iqm([7.0]) == 7.0
    assert np.isnan(stats.iqm([]))


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=4, max_size=40))
def test_iqm_is_a_trimmed_mean_between_quartiles(xs):
    x = np.sort(np.asarray(xs))
    k = int(0.25 * len(x))
    assert stats.iqm(xs) == pytest.approx(x[k: len(x) - k].mean(), abs=1e-9)
    assert x[0] - 1e-9 <= stats.iqm(xs) <= x[-1] + 1e-9


def _exact_bootstrap_distribution(tasks, statistic):
    """All equally likely stratified resamples (product over tasks of n^n index tuples)."""
    per_task = [list(itertools.product(range(len(t)), repeat=len(t))) for t in tasks]
    values = []
    for combo in itertools.product(*per_task):
        pooled = np.concatenate([np.asarray(t)[list(idx)] for t, idx in zip(tasks, combo)])
        values.append(statistic(pooled))
    return np.asarray(values)


@pytest.mark.parametrize("statistic", [stats.mean, stats.iqm])
def test_stratified_bootstrap_matches_brute_force(statistic):
    tasks = [[0.0, 10.0, 40.0], [100.0, 120.0, 200.0]]  # 27 * 27 = 729 equally likely resamples
    exact = _exact_bootstrap_distribution(tasks, statistic)
    mc = stats.stratified_bootstrap_replicates(tasks, statistic, reps=40000, seed=1)
    # same distribution: mean, spread and quantiles agree within Monte-Carlo error
    assert mc.mean() == pytest.approx(exact.mean(), abs=0.5)
    assert mc.std() == pytest.approx(exact.std(), rel=0.03)
    for q in (0.025, 0.25, 0.5, 0.75, 0.975):
        assert np.quantile(mc, q) == pytest.approx(np.quantile(exact, q), abs=3.0)
    est = stats.stratified_bootstrap_ci(tasks, statistic, reps=40000, seed=1)
    assert est.low == pytest.approx(np.quantile(exact, 0.025), abs=3.0)
    assert est.high == pytest.approx(np.quantile(exact, 0.975), abs=3.0)
    assert est.value == pytest.approx(statistic(np.concatenate(tasks)))
    assert (est.n_runs, est.n_tasks) == (6, 2)


def test_stratification_never_mixes_tasks():
    # task A is all 0, task B all 100, with 2 and 6 runs: every stratified replicate of the mean is exactly 75,
    # whereas an unstratified bootstrap of the pooled 8 values would vary.
    tasks = [[0.0, 0.0], [100.0] * 6]
    reps = stats.stratified_bootstrap_replicates(tasks, stats.mean, reps=500, seed=0)
    assert np.allclose(reps, 75.0)
    est = stats.stratified_bootstrap_ci(tasks, stats.mean, reps=500)
    assert est.low == est.high == pytest.approx(75.0)


def test_single_task_agrees_with_scipy_percentile_bootstrap():
    rng = np.random.default_rng(0)
    x = rng.normal(50, 20, size=25)
    ours = stats.stratified_bootstrap_ci([x], stats.mean, reps=20000, seed=3)
    ref = sps.bootstrap((x,), np.mean, n_resamples=20000, method="percentile", confidence_level=0.95,
                        random_state=np.random.default_rng(4)).confidence_interval
    assert ours.low == pytest.approx(ref.low, abs=0.6)
    assert ours.high == pytest.approx(ref.high, abs=0.6)


def test_ci_contains_point_and_shrinks_with_more_runs():
    rng = np.random.default_rng(0)
    small = [rng.normal(0, 1, 3) for _ in range(3)]
    large = [rng.normal(0, 1, 60) for _ in range(3)]
    a = stats.stratified_bootstrap_ci(small)
    b = stats.stratified_bootstrap_ci(large)
    assert a.low <= a.value <= a.high
    assert (b.high - b.low) < (a.high - a.low)


def test_empty_and_format():
    est = stats.stratified_bootstrap_ci([[], []])
    assert np.isnan(est.value) and est.fmt() == "—"
    assert stats.stratified_bootstrap_ci([[1.0, 2.0, 3.0, 4.0]]).fmt(1).startswith("2.5 [")
