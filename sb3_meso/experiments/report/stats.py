"""
The report's statistics over seeds, as pure functions of the per-seed values:

- the Student t-interval of one cell's mean (:func:`t_interval`);
- the tests of one per-task cell, A's seeds against B's (:func:`cell_tests`): Welch's two-sided t-test with its
  t-interval of the mean difference, the exact two-sided permutation test of the difference of the means, the paired
  t-test where both sides ran the same seeds, and the difference the cell could have detected at 80% power;
- the verdict rule of one cell (:func:`cell_verdict`) and its Holm-corrected form
  (:func:`~sb3_meso.experiments.report.aggregate.holm_rejections` on the Welch p-values of a family);
- the interquartile mean.

Every test function takes arrays whose last axis holds the seeds, so the null simulation of the test suite runs the
report's own functions on thousands of made-up cells at once.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

IQM_MIN_SEEDS = 5


# Below this many seeds tables and figures show the range [min, max] of the seeds, and the claims give no verdict
MIN_SEEDS_FOR_CI = 5


CONFIDENCE_LEVEL = 0.95


# The per-cell level of both tests of a verdict, and the family-wise level of Holm's correction
TEST_ALPHA = 0.05


# The power at which a cell's minimum detectable difference is computed
POWER = 0.8


# Up to this many splits of the pooled seeds the permutation test enumerates all of them (5 vs 5: 252); beyond it, it
# draws PERMUTATION_RESAMPLES of them from a generator seeded with PERMUTATION_SEED
EXACT_SPLITS_LIMIT = 200_000


PERMUTATION_RESAMPLES = 99_999


PERMUTATION_SEED = 0


def t_interval(values: Sequence[float] | np.ndarray, confidence: float = CONFIDENCE_LEVEL) -> tuple[float, float]:
    """
    The Student t-interval of the mean, ``mean -/+ t_(n-1) * s / sqrt(n)``: exact coverage for normal seeds
    (``tests/test_statistics.py`` measures it at 5 seeds).

    :param values: one value per seed
    :param confidence: the interval's level
    :return: ``(low, high)``; ``(x, x)`` when all values are equal, NaNs with fewer than 2 values
    """
    x = np.asarray(values, dtype=np.float64)
    if len(x) < 2:
        return math.nan, math.nan
    if np.ptp(x) == 0:
        return float(x[0]), float(x[0])
    half = stats.t.ppf((1 + confidence) / 2, len(x) - 1) * stats.sem(x)
    return float(np.mean(x) - half), float(np.mean(x) + half)


@dataclass(frozen=True)
class WelchTest:
    """
    Welch's two-sided t-test of ``mean(a) - mean(b)``, elementwise over the leading axes.

    :param difference: ``mean(a) - mean(b)``
    :param standard_error: ``sqrt(var(a) / n_a + var(b) / n_b)`` (sample variances)
    :param df: the Welch-Satterthwaite degrees of freedom
    :param p_value: two-sided; 1 when both sides are constant and equal, 0 when they are constant and differ
    """

    difference: np.ndarray
    standard_error: np.ndarray
    df: np.ndarray
    p_value: np.ndarray

    def interval(self, confidence: float = CONFIDENCE_LEVEL) -> tuple[np.ndarray, np.ndarray]:
        """The t-interval of the difference, ``difference -/+ t_df * standard_error``."""
        half = stats.t.ppf((1 + confidence) / 2, self.df) * self.standard_error
        return self.difference - half, self.difference + half

    def detectable(self, alpha: float = TEST_ALPHA, power: float = POWER) -> np.ndarray:
        """
        The minimum detectable difference: the true difference that the two-sided test at ``alpha`` would detect
        with probability ``power``, at the observed spread, ``(t_(1 - alpha/2, df) + t_(power, df)) * standard_error``.
        """
        return (stats.t.ppf(1 - alpha / 2, self.df) + stats.t.ppf(power, self.df)) * self.standard_error


def welch_test(a: np.ndarray, b: np.ndarray) -> WelchTest:
    """
    Welch's t-test of the seeds ``a`` against ``b`` along their last axis (at least 2 values each).

    :param a: A's values, ``(..., n_a)``
    :param b: B's values, ``(..., n_b)``
    :return: the test, elementwise over the leading axes
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    n_a, n_b = a.shape[-1], b.shape[-1]
    var_a, var_b = np.var(a, axis=-1, ddof=1) / n_a, np.var(b, axis=-1, ddof=1) / n_b
    difference = np.mean(a, axis=-1) - np.mean(b, axis=-1)
    standard_error = np.sqrt(var_a + var_b)
    with np.errstate(divide="ignore", invalid="ignore"):
        df = (var_a + var_b) ** 2 / (var_a**2 / (n_a - 1) + var_b**2 / (n_b - 1))
        statistic = difference / standard_error
    spread = standard_error > 0
    # Both sides constant: the difference is known exactly (p 0 if it is not 0, 1 if it is); df is then moot
    df = np.where(spread, df, np.inf)
    p_value = np.where(
        spread, 2 * stats.t.sf(np.abs(np.where(spread, statistic, 0.0)), df), np.where(difference == 0, 1.0, 0.0)
    )
    return WelchTest(difference, standard_error, df, p_value)


def _mean_difference(x: np.ndarray, y: np.ndarray, axis: int) -> np.ndarray:
    return np.mean(x, axis=axis) - np.mean(y, axis=axis)


def permutation_test(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, bool]:
    """
    The two-sided permutation test of ``mean(a) - mean(b)`` along the last axis (``scipy.stats.permutation_test``,
    independent samples): exact, over every split of the pooled values into groups of ``n_a`` and ``n_b``, up to
    ``EXACT_SPLITS_LIMIT`` splits; beyond, ``PERMUTATION_RESAMPLES`` random splits from a fixed seed. Exact at 5
    vs 5 seeds, its smallest p-value is ``2 / 252``.

    :param a: A's values, ``(..., n_a)``
    :param b: B's values, ``(..., n_b)``
    :return: the p-values (elementwise over the leading axes), and whether they are exact
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    exact = math.comb(a.shape[-1] + b.shape[-1], a.shape[-1]) <= EXACT_SPLITS_LIMIT
    result = stats.permutation_test(
        (a, b),
        _mean_difference,
        permutation_type="independent",
        vectorized=True,
        n_resamples=np.inf if exact else PERMUTATION_RESAMPLES,
        alternative="two-sided",
        axis=-1,
        rng=np.random.default_rng(PERMUTATION_SEED),
    )
    return np.minimum(np.asarray(result.pvalue, dtype=np.float64), 1.0), exact


def paired_t_p_value(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """
    The paired two-sided t-test of ``a - b`` along the last axis, seed by seed (the same seeds, in the same order);
    1 when every difference is 0, 0 when they are all equal and not 0.
    """
    differences = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    spread = np.ptp(differences, axis=-1) > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        p_value = stats.ttest_1samp(np.where(spread[..., None], differences, 0.0), 0.0, axis=-1).pvalue
    return np.where(spread, p_value, np.where(np.all(differences == 0, axis=-1), 1.0, 0.0))


@dataclass(frozen=True)
class CellTests:
    """
    The tests of one per-task cell: A's values against B's, one per seed.

    :param n_a: A's seeds
    :param n_b: B's seeds
    :param difference: ``mean(A) - mean(B)``
    :param low: the lower end of the difference's 95% Welch t-interval
    :param high: its upper end
    :param detectable: the difference detectable at 80% power by Welch's test at 5% (:meth:`WelchTest.detectable`)
    :param welch_p: Welch's two-sided p-value
    :param permutation_p: the permutation test's two-sided p-value
    :param permutation_exact: whether it enumerated every split
    :param paired_p: the paired t-test's p-value where both sides ran the same seeds (NaN otherwise)
    """

    n_a: int
    n_b: int
    difference: float
    low: float
    high: float
    detectable: float
    welch_p: float
    permutation_p: float
    permutation_exact: bool
    paired_p: float


def cell_tests(values_a: Sequence[float], values_b: Sequence[float], paired: bool) -> CellTests:
    """
    :param values_a: A's values, one per seed (at least 2)
    :param values_b: B's values, one per seed (at least 2)
    :param paired: whether the two lists are the same seeds in the same order (then the paired test is run too; they
        must have the same length)
    :return: the cell's tests
    """
    a, b = np.asarray(values_a, dtype=np.float64), np.asarray(values_b, dtype=np.float64)
    welch = welch_test(a, b)
    low, high = welch.interval()
    permutation_p, exact = permutation_test(a, b)
    return CellTests(
        n_a=len(a),
        n_b=len(b),
        difference=float(welch.difference),
        low=float(low),
        high=float(high),
        detectable=float(welch.detectable()),
        welch_p=float(welch.p_value),
        permutation_p=float(permutation_p),
        permutation_exact=exact,
        paired_p=float(paired_t_p_value(a, b)) if paired else math.nan,
    )


def separates(welch_p: np.ndarray | float, permutation_p: np.ndarray | float, alpha: float = TEST_ALPHA) -> np.ndarray:
    """
    The per-cell rule: a cell separates when both Welch's test and the permutation test give ``p < alpha``. The
    direction is the sign of the mean difference, which both tests share (so the rule is a level-``alpha`` test
    whenever either test is).
    """
    return (np.asarray(welch_p) < alpha) & (np.asarray(permutation_p) < alpha)


def cell_verdict(tests: CellTests, higher: bool) -> str:
    """
    ``holds`` when the cell separates (:func:`separates`) in the claimed direction (``mean(A) > mean(B)`` when
    ``higher``), ``contradicted`` when it separates the other way, ``inconclusive`` otherwise.
    """
    if not separates(tests.welch_p, tests.permutation_p):
        return "inconclusive"
    return "holds" if (tests.difference > 0) == higher else "contradicted"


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
