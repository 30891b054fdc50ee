"""Aggregate statistics for the reports: IQM and stratified-bootstrap confidence intervals.

Route: our own stratified bootstrap (numpy), not rliable — rliable 1.2.0 pins ``arch<8``, which breaks with pandas 3
(measured on this stack, December 2026). It follows rliable's definitions (Agarwal et al., NeurIPS 2021):

- scores are grouped by task (here: maze); a bootstrap replicate resamples, *independently within each task*, as many
  runs as that task has, with replacement (stratified bootstrap), then applies the aggregate to the pooled replicate;
- IQM = the 25 %-trimmed mean of all pooled scores (``scipy.stats.trim_mean(x, 0.25)``, as rliable);
- the interval is the percentile interval of the replicates (rliable's default ``method="percentile"``).

With a single task the stratified bootstrap is the ordinary bootstrap, and the interval agrees with
``scipy.stats.bootstrap(..., method="percentile")`` (checked in tests/test_stats.py); the tests also check the
replicate distribution against exhaustive enumeration of all resamples on a small case.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from scipy import stats as _sps


def iqm(scores) -> float:
    """Interquartile mean: mean of the middle 50 % (``trim_mean(x, 0.25)`` over all values, as rliable)."""
    x = np.asarray(scores, dtype=float).ravel()
    if x.size == 0:
        return float("nan")
    return float(_sps.trim_mean(x, 0.25))


def mean(scores) -> float:
    x = np.asarray(scores, dtype=float).ravel()
    return float(x.mean()) if x.size else float("nan")


def median(scores) -> float:
    x = np.asarray(scores, dtype=float).ravel()
    return float(np.median(x)) if x.size else float("nan")


AGGREGATES: dict[str, Callable] = {"iqm": iqm, "mean": mean, "median": median}


@dataclass(frozen=True)
class Estimate:
    value: float
    low: float
    high: float
    n_runs: int
    n_tasks: int

    def fmt(self, digits: int = 1) -> str:
        if not np.isfinite(self.value):
            return "—"
        return f"{self.value:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"


def stratified_bootstrap_replicates(
    tasks: Sequence[Sequence[float]],
    statistic: Callable = iqm,
    reps: int = 2000,
    seed: int = 0,
) -> np.ndarray:
    """``reps`` bootstrap replicates of ``statistic`` over the pooled scores.

    ``tasks`` is a list of per-task score lists (runs of one task may number differently between tasks). Each replicate
    draws ``len(task)`` runs with replacement within every task and applies ``statistic`` to the concatenation.
    """
    arrays = [np.asarray(t, dtype=float).ravel() for t in tasks]
    arrays = [a for a in arrays if a.size]
    if not arrays:
        return np.full(reps, np.nan)
    rng = np.random.default_rng(seed)
    # one index matrix per task: [reps, n_task]
    pooled = np.concatenate(
        [a[rng.integers(0, a.size, size=(reps, a.size))] for a in arrays], axis=1
    )
    if statistic is iqm:  # vectorised fast path
        return _sps.trim_mean(pooled, 0.25, axis=1)
    if statistic is mean:
        return pooled.mean(axis=1)
    if statistic is median:
        return np.median(pooled, axis=1)
    return np.array([statistic(row) for row in pooled])


def stratified_bootstrap_ci(
    tasks: Sequence[Sequence[float]],
    statistic: Callable = iqm,
    reps: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> Estimate:
    """Point estimate on the pooled scores and the percentile ``confidence`` interval of the stratified bootstrap."""
    arrays = [np.asarray(t, dtype=float).ravel() for t in tasks]
    arrays = [a for a in arrays if a.size]
    n_runs = int(sum(a.size for a in arrays))
    if not arrays:
        return Estimate(float("nan"), float("nan"), float("nan"), 0, 0)
    point = float(statistic(np.concatenate(arrays)))
    reps_values = stratified_bootstrap_replicates(arrays, statistic, reps=reps, seed=seed)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(reps_values, [alpha, 1.0 - alpha])
    return Estimate(point, float(low), float(high), n_runs, len(arrays))
