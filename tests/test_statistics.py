"""
The report's per-cell statistics: each test against its textbook computation, and a seeded null simulation of the
whole verdict procedure at 5 seeds a side (per-cell false-positive rate, family-wise rate under Holm, coverage of the
intervals), with equal spreads and with one side's spread 4 times the other's.
"""

import math

import numpy as np
import pytest
from scipy import stats

from sb3_meso.experiments.reference_scores import REFERENCE_SCORES, random_policy_return
from sb3_meso.experiments.report.aggregate import holm_rejections
from sb3_meso.experiments.report.stats import (
    TEST_ALPHA,
    cell_tests,
    cell_verdict,
    paired_t_p_value,
    permutation_test,
    separates,
    t_interval,
    welch_test,
)

SEEDS = 5


def test_welch_matches_its_textbook_form():
    rng = np.random.default_rng(3)
    a, b = rng.normal(0, 1, size=(50, 5)), rng.normal(0.5, 3, size=(50, 4))
    welch = welch_test(a, b)
    scipy_result = stats.ttest_ind(a, b, equal_var=False, axis=-1)
    np.testing.assert_allclose(welch.p_value, scipy_result.pvalue, rtol=1e-12)
    np.testing.assert_allclose(welch.df, scipy_result.df, rtol=1e-12)
    low, high = welch.interval()
    interval = scipy_result.confidence_interval(0.95)
    np.testing.assert_allclose(low, interval.low, rtol=1e-10)
    np.testing.assert_allclose(high, interval.high, rtol=1e-10)
    # One cell by hand: means 3 and 8, variances 2.5 and 2.5, n 5 and 5: se 1, df 8
    one = welch_test(np.array([1.0, 2, 3, 4, 5]), np.array([6.0, 7, 8, 9, 10]))
    assert one.difference == -5 and one.standard_error == pytest.approx(1.0) and one.df == pytest.approx(8.0)
    assert one.p_value == pytest.approx(2 * stats.t.sf(5.0, 8))
    assert one.detectable() == pytest.approx(stats.t.ppf(0.975, 8) + stats.t.ppf(0.8, 8))
    # Constant sides: the difference is known exactly
    assert welch_test(np.full(5, 2.0), np.full(5, 2.0)).p_value == 1.0
    assert welch_test(np.full(5, 2.0), np.full(5, 3.0)).p_value == 0.0


def test_permutation_test_by_hand():
    # Complete separation at 5 vs 5: 2 of the 252 splits are as extreme
    p_value, exact = permutation_test(np.array([1.0, 2, 3, 4, 5]), np.array([6.0, 7, 8, 9, 10]))
    assert exact and p_value == pytest.approx(2 / 252)
    # 2 vs 2, by enumeration: pooled 0 1 2 3, a = 0 1 (diff -2); the 6 splits give diffs -2 -1 0 0 1 2: |d| >= 2 twice
    p_value, _ = permutation_test(np.array([0.0, 1.0]), np.array([2.0, 3.0]))
    assert p_value == pytest.approx(2 / 6)
    assert permutation_test(np.full(5, 1.0), np.full(5, 1.0))[0] == 1.0


def test_paired_test_and_t_interval_by_hand():
    a, b = np.array([1.0, 2.0, 4.0, 3.0, 6.0]), np.array([0.0, 1.5, 2.0, 3.5, 4.0])
    assert paired_t_p_value(a, b) == pytest.approx(stats.ttest_rel(a, b).pvalue)
    assert paired_t_p_value(a, a) == 1.0 and paired_t_p_value(a + 1, a) == 0.0
    low, high = t_interval([1.0, 2.0, 3.0, 4.0, 5.0])
    half = stats.t.ppf(0.975, 4) * math.sqrt(2.5 / 5)
    assert (low, high) == (pytest.approx(3 - half), pytest.approx(3 + half))
    assert t_interval([2.0, 2.0, 2.0]) == (2.0, 2.0) and all(math.isnan(v) for v in t_interval([1.0]))


def test_cell_verdict_needs_both_tests_in_the_claimed_direction():
    low, high = [1.0, 1.1, 1.2, 1.3, 1.4], [5.0, 5.1, 5.2, 5.3, 5.4]
    tests = cell_tests(high, low, paired=True)
    assert tests.difference == pytest.approx(4.0) and tests.permutation_p == pytest.approx(2 / 252)
    assert tests.paired_p == pytest.approx(0.0) and tests.low < 4.0 < tests.high
    assert cell_verdict(tests, higher=True) == "holds" and cell_verdict(tests, higher=False) == "contradicted"
    assert math.isnan(cell_tests(high, low, paired=False).paired_p)
    # Welch's p below 0.05 while the permutation test's is not: inconclusive
    assert not separates(0.01, 0.06) and not separates(0.06, 0.01) and separates(0.049, 0.049)
    # 4 vs 4 seeds: the exact permutation test cannot go below 2/70 = 0.029, so it can still separate; 3 vs 3 cannot
    assert permutation_test(np.array([1.0, 2, 3, 4]), np.array([5.0, 6, 7, 8]))[0] == pytest.approx(2 / 70)
    assert permutation_test(np.array([1.0, 2, 3]), np.array([5.0, 6, 7]))[0] == pytest.approx(0.1)


def procedure_rejections(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The report's per-cell rule on cells ``(..., seeds)``: whether each separates, and its Welch p-value (Holm's)."""
    welch = welch_test(a, b)
    permutation_p, _ = permutation_test(a, b)
    return separates(welch.p_value, permutation_p), welch.p_value


def null_rates(rule, rng: np.random.Generator, cells: int = 10_000, families: int = 5_000, family_size: int = 12):
    """
    The rates of a cell rule on null data (no true difference), 5 seeds a side, normal values:

    :param rule: ``rule(a, b) -> (separated, p_values)`` on cells stacked along the first axis
    :return: per-cell rate with equal spreads, per-cell rate with one side's spread 4x, and the family-wise rate of
        Holm's correction on ``p_values`` (a cell counts when it separates and survives Holm) over families of
        ``family_size`` independent cells, half of them with the 4x spread
    """
    equal, _ = rule(rng.normal(size=(cells, SEEDS)), rng.normal(size=(cells, SEEDS)))
    unequal, _ = rule(rng.normal(size=(cells, SEEDS)), 4 * rng.normal(size=(cells, SEEDS)))
    scale = np.where(np.arange(family_size) % 2 == 1, 4.0, 1.0)[None, :, None]
    separated, p_values = rule(
        rng.normal(size=(families, family_size, SEEDS)), scale * rng.normal(size=(families, family_size, SEEDS))
    )
    any_false = [
        any(s and h for s, h in zip(row_separated, holm_rejections(list(row_p)), strict=True))
        for row_separated, row_p in zip(separated, p_values, strict=True)
    ]
    return float(np.mean(equal)), float(np.mean(unequal)), float(np.mean(any_false))


def test_null_simulation_false_positive_rates():
    """
    The procedure's error rates on null data, at the sizes below (seed 0): 0.040 per cell with equal spreads, 0.049
    with one side's spread 4x, 0.051 family-wise over 12 cells under Holm (half of them 4x). With 4 times as many
    cells (seeds 0-2), 0.039-0.040, 0.052-0.055 and 0.052-0.056: Welch's approximation at 4-5 degrees of freedom is
    slightly liberal when one side's spread is 4x (the permutation test alone would be 0.077 there). Each bound is
    the nominal 5% plus 3 Monte Carlo standard errors of its number of draws; the old rule (disjoint percentile
    bootstrap intervals, Holm on their overlap "p") gave 0.086 per cell at 4x and 0.18-0.36 family-wise.
    """
    per_cell_equal, per_cell_unequal, family_wise = null_rates(procedure_rejections, np.random.default_rng(0))

    def bound(draws: int) -> float:
        return TEST_ALPHA + 3 * math.sqrt(TEST_ALPHA * (1 - TEST_ALPHA) / draws)

    assert per_cell_equal <= bound(10_000)
    assert per_cell_unequal <= bound(10_000)
    assert family_wise <= bound(5_000)


def test_null_simulation_interval_coverage():
    """
    Coverage at 5 seeds a side, normal values: the Welch t-interval of the mean difference and the t-interval of one
    cell's mean (measured here: 0.958 with equal spreads and 0.947 with 4x, and 0.952; each at least 0.94).
    """
    rng = np.random.default_rng(1)
    for spread in (1.0, 4.0):
        low, high = welch_test(rng.normal(size=(10_000, SEEDS)), spread * rng.normal(size=(10_000, SEEDS))).interval()
        assert np.mean((low < 0) & (high > 0)) >= 0.94
    covered = [t_interval(x)[0] < 0 < t_interval(x)[1] for x in rng.normal(size=(4_000, SEEDS))]
    assert 0.94 <= np.mean(covered) <= 0.96


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "InvertedPendulum-v5", "Humanoid-v5"])
def test_the_tables_random_policy_returns_are_measured(env_id):
    """The random policy's returns of the table of reference scores are what benchmarks/random_scores.py measures."""
    score = REFERENCE_SCORES[env_id]
    assert round(random_policy_return(env_id, score.random_episodes), 3) == pytest.approx(score.random, abs=1e-9)
    assert score.reference > score.random
