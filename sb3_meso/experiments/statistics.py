"""
The report's statistics over seeds: the percentile-bootstrap interval of a mean (``scipy.stats.bootstrap``, fixed
seed), the overlap p-value of two such intervals, and the interquartile mean.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import stats

IQM_MIN_SEEDS = 5


# Below this many seeds a percentile bootstrap is little more than [min, max]: tables and figures show the range
MIN_SEEDS_FOR_CI = 5


CONFIDENCE_LEVEL = 0.95


N_RESAMPLES = 10_000


BOOTSTRAP_SEED = 0


def bootstrap_ci(values: Sequence[float]) -> tuple[float, float]:
    """
    95% percentile-bootstrap confidence interval of the mean.

    :param values: one value per seed
    :return: ``(low, high)``; ``(x, x)`` when all values are equal, NaNs with fewer than 2 values
    """
    x = np.asarray(values, dtype=np.float64)
    if len(x) < 2:
        return math.nan, math.nan
    if np.ptp(x) == 0:
        return float(x[0]), float(x[0])
    result = _bootstrap(x)
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def bootstrap_means(values: Sequence[float]) -> np.ndarray:
    """
    The bootstrap distribution behind :func:`bootstrap_ci`: the same call, seed and resamples.

    :param values: one value per seed (at least 2)
    :return: the ``N_RESAMPLES`` resampled means (all equal to the value when all values are equal)
    """
    x = np.asarray(values, dtype=np.float64)
    if np.ptp(x) == 0:
        return np.full(N_RESAMPLES, x[0])
    return np.asarray(_bootstrap(x).bootstrap_distribution, dtype=np.float64)


def _bootstrap(x: np.ndarray) -> Any:
    """The percentile bootstrap of the mean of ``x`` that the CIs and the p-values share (fixed seed and resamples)."""
    return stats.bootstrap(
        (x,),
        np.mean,
        confidence_level=CONFIDENCE_LEVEL,
        n_resamples=N_RESAMPLES,
        method="percentile",
        rng=np.random.default_rng(BOOTSTRAP_SEED),
    )


def _percentile_interval(means: np.ndarray, confidence: float) -> tuple[float, float]:
    # As scipy.stats.bootstrap computes its percentile interval, so that at CONFIDENCE_LEVEL it is bootstrap_ci's
    alpha = (1 - confidence) / 2
    low, high = stats.quantile(means, np.asarray([alpha, 1 - alpha]))
    return float(low), float(high)


def overlap_p_value(values_a: Sequence[float], values_b: Sequence[float], iterations: int = 50) -> float:
    """
    The p-value of the claims' per-task rule: the smallest level ``alpha`` at which the two ``1 - alpha``
    percentile-bootstrap intervals of the means (from the resamples of :func:`bootstrap_ci`) are disjoint, either way.
    At ``alpha = 0.05`` the test is the plain verdict's, so a cell separates exactly when ``p <= 0.05``; Holm's
    correction (:func:`~sb3_meso.experiments.aggregate.holm_rejections`) compares these p-values with smaller levels.

    :param values_a: one side's values, one per seed (at least 2)
    :param values_b: the other side's
    :param iterations: bisection steps (``alpha`` to within ``2 ** -iterations``)
    :return: ``p`` in ``[0, 1]``: 1 when even the medians of the two bootstrap distributions do not separate, 0 when
        even their full ranges are disjoint
    """
    means_a, means_b = bootstrap_means(values_a), bootstrap_means(values_b)

    def disjoint(confidence: float) -> bool:
        (low_a, high_a), (low_b, high_b) = _percentile_interval(means_a, confidence), _percentile_interval(means_b, confidence)
        return low_a > high_b or low_b > high_a

    # The intervals narrow as the confidence falls: disjoint at c, disjoint at every lower c. Bracket the largest
    # confidence at which they are disjoint, starting from CONFIDENCE_LEVEL itself (exactly the plain verdict's test)
    if disjoint(CONFIDENCE_LEVEL):
        if disjoint(1.0):
            return 0.0
        separated, overlapping = CONFIDENCE_LEVEL, 1.0
    else:
        if not disjoint(0.0):
            return 1.0
        separated, overlapping = 0.0, CONFIDENCE_LEVEL
    for _ in range(iterations):
        middle = (separated + overlapping) / 2
        separated, overlapping = (middle, overlapping) if disjoint(middle) else (separated, middle)
    return 1.0 - separated


def iqm(values: Sequence[float]) -> float:
    """
    Interquartile mean (mean of the middle 50%), NaN below ``IQM_MIN_SEEDS`` values.

    :param values: one value per seed
    :return: the IQM
    """
    x = np.asarray(values, dtype=np.float64)
    return float(stats.trim_mean(x, 0.25)) if len(x) >= IQM_MIN_SEEDS else math.nan


def nanmean(values: Sequence[float]) -> float:
    x = np.asarray(values, dtype=np.float64)
    return float(np.nanmean(x)) if np.any(~np.isnan(x)) else math.nan
