"""
Statistics across tasks for ``sb3-meso report``, computed with rliable (Agarwal et al., 2021, "Deep Reinforcement
Learning at the Edge of the Statistical Precipice"), and Holm's correction for the report's per-task claim cells.

- *probability of improvement* ``P(A > B)``: on each task, the probability that a run of A scores above a run of B
  (ties count 1/2: the Mann-Whitney U statistic over ``n_A * n_B``), averaged over the tasks
  (``rliable.metrics.probability_of_improvement``);
- *IQM*: the interquartile mean (25% trimmed mean) of every run's normalised score, all tasks pooled
  (``rliable.metrics.aggregate_iqm``);
- *performance profile*: the fraction of runs whose normalised score exceeds ``tau``, over a range of ``tau``
  (``rliable.library.create_performance_profile``);
- their 95% CIs: percentile intervals of rliable's stratified bootstrap (``rliable.library.get_interval_estimates``):
  each algorithm's runs are resampled with replacement within each task, the tasks kept, ``AGGREGATE_REPS``
  replications drawn from NumPy's global RNG seeded with ``AGGREGATE_SEED`` for every estimate (rliable draws its
  resamples there, whatever ``random_state`` says), so each number is the same in every report.

A statistic over tasks needs the same number of runs on every task (rliable's score matrices are runs x tasks), and
gets a CI and a verdict from ``AGGREGATE_MIN_SEEDS`` runs per task and side on; below, only its point estimate.
"""

from __future__ import annotations

import contextlib
import functools
import math
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from types import ModuleType

import numpy as np
import pandas as pd

from sb3_meso.experiments.reference_scores import REFERENCE_SCORES

AGGREGATE_MIN_SEEDS = 5
# rliable's own choice for the probability of improvement and performance profiles; one number for every estimate
AGGREGATE_REPS = 2000
AGGREGATE_SEED = 0
# A verdict across tasks must come out the same under each of these bootstrap seeds: the probability of improvement
# of 5 seeds a side sits on a lattice (1/25 per task), so a CI's end can fall on 0.5 under one seed and not another
VERDICT_SEEDS = (0, 1, 2, 3, 4)
AGGREGATE_CONFIDENCE = 0.95
HOLM_ALPHA = 0.05
PROFILE_THRESHOLDS = 101


@functools.cache
def rliable_modules() -> tuple[ModuleType, ModuleType, ModuleType]:
    """
    rliable's ``library``, ``metrics`` and ``plot_utils``, imported on first use (they bring arch, seaborn and absl,
    which nothing else of ``sb3-meso`` needs).
    """
    from rliable import library, metrics, plot_utils

    return library, metrics, plot_utils


def rliable_version() -> str:
    """The installed rliable's version, for the report."""
    from importlib.metadata import version

    return version("rliable")


@contextlib.contextmanager
def _seeded_global_rng(seed: int) -> Iterator[None]:
    """
    NumPy's global RNG seeded with ``seed`` inside the block, and restored after it: rliable's stratified bootstraps
    draw from it (``np.random.choice``), so an estimate does not depend on what was drawn before it, and the caller's
    global random state is left as it was.
    """
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():
            # arch's resampling of constant data warns; its percentile interval is still the right (degenerate) one
            warnings.simplefilter("ignore", RuntimeWarning)
            yield
    finally:
        np.random.set_state(state)


@dataclass(frozen=True)
class Estimate:
    """
    A statistic with its 95% stratified-bootstrap CI.

    :param point: the statistic on the data
    :param low: the CI's lower end (NaN when there is none: below ``AGGREGATE_MIN_SEEDS`` runs per task)
    :param high: the CI's upper end (NaN likewise)
    """

    point: float
    low: float = math.nan
    high: float = math.nan

    @property
    def has_ci(self) -> bool:
        """Whether the estimate has a CI (it was bootstrapped)."""
        return not math.isnan(self.low)


def probability_of_improvement(
    scores_a: np.ndarray,
    scores_b: np.ndarray,
    with_ci: bool = True,
    seed: int = AGGREGATE_SEED,
    confidence: float = AGGREGATE_CONFIDENCE,
) -> Estimate:
    """
    ``P(A > B)`` averaged over tasks, with its stratified-bootstrap CI (the runs of A and of B resampled independently
    within each task).

    :param scores_a: A's scores, runs x tasks
    :param scores_b: B's scores, runs x tasks (the same tasks, in the same order; any number of runs)
    :param with_ci: whether to bootstrap the CI
    :param seed: the bootstrap's seed
    :param confidence: the CI's level
    :return: the estimate
    """
    library, metrics, _ = rliable_modules()
    if not with_ci:
        return Estimate(float(metrics.probability_of_improvement(scores_a, scores_b)))
    with _seeded_global_rng(seed):
        point, interval = library.get_interval_estimates(
            {"pair": [scores_a, scores_b]},
            metrics.probability_of_improvement,
            reps=AGGREGATE_REPS,
            confidence_interval_size=confidence,
        )
    low, high = np.ravel(interval["pair"])
    return Estimate(float(point["pair"]), float(low), float(high))


def interquartile_mean(scores: np.ndarray, with_ci: bool = True) -> Estimate:
    """
    The IQM of all the scores (runs x tasks, pooled), with its stratified-bootstrap CI.

    :param scores: runs x tasks
    :param with_ci: whether to bootstrap the CI
    :return: the estimate
    """
    library, metrics, _ = rliable_modules()
    if not with_ci:
        return Estimate(float(metrics.aggregate_iqm(scores)))
    with _seeded_global_rng(AGGREGATE_SEED):
        point, interval = library.get_interval_estimates(
            {"algo": scores},
            lambda x: np.array([metrics.aggregate_iqm(x)]),
            reps=AGGREGATE_REPS,
            confidence_interval_size=AGGREGATE_CONFIDENCE,
        )
    low, high = np.ravel(interval["algo"])
    return Estimate(float(np.ravel(point["algo"])[0]), float(low), float(high))


def iqm_curve(scores: np.ndarray, with_ci: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    The IQM at each evaluation step, with its stratified-bootstrap band (rliable's sample-efficiency curve).

    :param scores: runs x tasks x steps
    :param with_ci: whether to bootstrap the band (without: NaN bands)
    :return: the IQM, the band's lower and upper ends, one value per step
    """
    library, metrics, _ = rliable_modules()

    def per_step(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x[..., step]) for step in range(x.shape[-1])])

    if not with_ci:
        nan = np.full(scores.shape[-1], math.nan)
        return per_step(scores), nan, nan.copy()
    with _seeded_global_rng(AGGREGATE_SEED):
        point, interval = library.get_interval_estimates(
            {"algo": scores}, per_step, reps=AGGREGATE_REPS, confidence_interval_size=AGGREGATE_CONFIDENCE
        )
    return np.asarray(point["algo"]), np.asarray(interval["algo"][0]), np.asarray(interval["algo"][1])


def performance_profile(
    scores: np.ndarray, thresholds: np.ndarray, with_ci: bool = True
) -> tuple[np.ndarray, np.ndarray | None]:
    """
    The fraction of runs (all tasks pooled) whose score exceeds each threshold, with its stratified-bootstrap band.

    :param scores: runs x tasks
    :param thresholds: the thresholds ``tau``
    :param with_ci: whether to bootstrap the band
    :return: the profile, and its band (2 x thresholds) or None
    """
    library, _, _ = rliable_modules()
    if not with_ci:
        return np.asarray(library.score_distributions(scores, thresholds), dtype=np.float64), None
    with _seeded_global_rng(AGGREGATE_SEED):
        profiles, bands = library.create_performance_profile(
            {"algo": scores}, thresholds, reps=AGGREGATE_REPS, confidence_interval_size=AGGREGATE_CONFIDENCE
        )
    return np.asarray(profiles["algo"], dtype=np.float64), np.asarray(bands["algo"], dtype=np.float64)


def aggregate_verdict(low: float, high: float) -> str:
    """
    The verdict of a probability of improvement's CI: ``holds`` when the whole CI lies above 0.5, ``contradicted``
    when it lies below, ``inconclusive`` otherwise (a CI that touches 0.5 includes it).

    :param low: the CI's lower end
    :param high: the CI's upper end
    :return: the verdict
    """
    if low > 0.5:
        return "holds"
    if high < 0.5:
        return "contradicted"
    return "inconclusive"


def holm_rejections(p_values: Sequence[float], alpha: float = HOLM_ALPHA) -> list[bool]:
    """
    Holm's step-down procedure (S. Holm, 1979, "A simple sequentially rejective multiple test procedure",
    Scandinavian Journal of Statistics 6: 65-70): order the ``m`` p-values from the smallest; reject the hypothesis
    of the ``k``-th smallest (``k = 1 .. m``) while ``p_(k) <= alpha / (m - k + 1)``, and keep it and every later one
    from the first that is not. The probability of rejecting any true hypothesis is at most ``alpha``, however the
    tests depend on each other.

    :param p_values: one p-value per hypothesis
    :param alpha: the family-wise error rate
    :return: for each hypothesis, in the given order, whether it is rejected
    """
    m = len(p_values)
    rejected = [False] * m
    # sorted() is stable: equal p-values keep their order, and each faces its own (growing) threshold
    for rank, index in enumerate(sorted(range(m), key=lambda i: p_values[i])):
        if not p_values[index] <= alpha / (m - rank):
            break
        rejected[index] = True
    return rejected


@dataclass(frozen=True)
class TaskScale:
    """
    How one task's returns are normalised: ``(return - zero) / (one - zero)``, on fixed anchors
    (:data:`~sb3_meso.experiments.reference_scores.REFERENCE_SCORES`), the same whatever algorithms a grid holds.

    :param zero: the random policy's return
    :param one: the reference score
    :param source: where the reference comes from
    """

    zero: float
    one: float
    source: str

    def normalise(self, returns: np.ndarray | float) -> np.ndarray | float:
        """:return: ``returns`` on this task's scale (0: the random policy, 1: the reference)"""
        return (returns - self.zero) / (self.one - self.zero)


def task_scales(tasks: Sequence[str]) -> dict[str, TaskScale | str]:
    """
    Each task's normalisation (:class:`TaskScale`), or why it has none (no entry in the table of reference scores).

    :param tasks: the tasks
    :return: per task, its scale or the reason it has none
    """
    scales: dict[str, TaskScale | str] = {}
    for task in tasks:
        score = REFERENCE_SCORES.get(task)
        if score is None:
            scales[task] = "no reference score for it in sb3_meso/experiments/reference_scores.py"
        else:
            scales[task] = TaskScale(zero=score.random, one=score.reference, source=score.source)
    return scales


def score_matrix(values_by_task: Mapping[str, Sequence[float]], tasks: Sequence[str]) -> tuple[np.ndarray | None, str]:
    """
    rliable's runs x tasks matrix of one algorithm's values (NaNs left out), or why there is none.

    :param values_by_task: per task, one value per run
    :param tasks: the tasks, in the matrix's column order
    :return: the matrix, or None and the reason: a task without a value, or tasks with different numbers of runs
    """
    columns = {task: [x for x in values_by_task.get(task, ()) if not math.isnan(x)] for task in tasks}
    missing = [task for task, column in columns.items() if not column]
    if missing:
        return None, f"no value on {', '.join(missing)}"
    counts = {task: len(column) for task, column in columns.items()}
    if len(set(counts.values())) > 1:
        return None, "different numbers of runs per task (" + ", ".join(f"{t}: {n}" for t, n in counts.items()) + ")"
    return np.column_stack([np.asarray(columns[task], dtype=np.float64) for task in tasks]), ""


@dataclass(frozen=True)
class Comparison:
    """
    ``P(A better than B)`` over tasks, judged.

    :param verdict: ``holds`` / ``contradicted`` / ``inconclusive`` (:func:`aggregate_verdict`), ``no verdict`` (below
        ``AGGREGATE_MIN_SEEDS`` runs per task on a side, a task missing for one side, or different numbers of runs
        per task) or ``n/a`` (measured on neither side on some task)
    :param text: the numbers, or why there are none
    :param estimate: the probability of improvement (None when it cannot be computed)
    """

    verdict: str
    text: str
    estimate: Estimate | None = None


def compare(
    values_a: Mapping[str, Sequence[float]],
    values_b: Mapping[str, Sequence[float]],
    tasks: Sequence[str],
    names: tuple[str, str],
    higher: bool = True,
    family_size: int = 1,
) -> Comparison:
    """
    The probability that A does better than B across ``tasks`` (``P(A > B)``, or ``P(A < B)`` when lower is better),
    with its 95% CI, and its verdict: from the CI at the Bonferroni level ``1 - 0.05 / family_size`` (the report's
    rows across tasks together), which must give the same verdict under every seed of ``VERDICT_SEEDS``, or the row is
    inconclusive and says so.

    :param values_a: A's values per task, one per run
    :param values_b: B's values per task, one per run
    :param tasks: every task the comparison must cover
    :param names: the names of A and B
    :param higher: whether higher values are better
    :param family_size: how many rows across tasks the report judges (Bonferroni's correction over them)
    :return: the comparison
    """
    label = f"P({names[0]} {'>' if higher else '<'} {names[1]})"
    (a, why_a), (b, why_b) = score_matrix(values_a, tasks), score_matrix(values_b, tasks)
    unmeasured = [
        task
        for task in tasks
        if not any(not math.isnan(x) for x in values_a.get(task, ()))
        and not any(not math.isnan(x) for x in values_b.get(task, ()))
    ]
    if unmeasured:
        return Comparison("n/a", f"not measured on {', '.join(unmeasured)}")
    if a is None or b is None:
        why = "; ".join(f"{name}: {why}" for name, why in zip(names, (why_a, why_b), strict=True) if why)
        return Comparison("no verdict", f"{label} not computed: {why}")
    sign = 1.0 if higher else -1.0
    seeds = f"{len(tasks)} task{'s' * (len(tasks) > 1)}, {a.shape[0]} vs {b.shape[0]} seeds per task"
    if min(a.shape[0], b.shape[0]) < AGGREGATE_MIN_SEEDS:
        estimate = probability_of_improvement(sign * a, sign * b, with_ci=False)
        return Comparison(
            "no verdict",
            f"{label} = {estimate.point:.3f} ({seeds}; no CI and no verdict below {AGGREGATE_MIN_SEEDS} seeds per side)",
            estimate,
        )
    estimate = probability_of_improvement(sign * a, sign * b)
    level = 1 - (1 - AGGREGATE_CONFIDENCE) / family_size
    verdicts = [
        aggregate_verdict(corrected.low, corrected.high)
        for seed in VERDICT_SEEDS
        for corrected in [probability_of_improvement(sign * a, sign * b, seed=seed, confidence=level)]
    ]
    stable = len(set(verdicts)) == 1
    verdict = verdicts[0] if stable else "inconclusive"
    counts = "" if stable else ": no (" + ", ".join(f"{v} under {verdicts.count(v)}" for v in sorted(set(verdicts))) + ")"
    stability = (
        f"; verdict at the {level:.2%} level (Bonferroni over {family_size} rows), the same under bootstrap seeds "
        f"{VERDICT_SEEDS[0]}-{VERDICT_SEEDS[-1]}{counts}"
    )
    return Comparison(
        verdict,
        f"{label} = {estimate.point:.3f} [{estimate.low:.3f}, {estimate.high:.3f}] ({seeds}{stability})",
        estimate,
    )


def common_steps(curves: Sequence[pd.Series]) -> np.ndarray:
    """
    :param curves: one run's return per evaluation step each (indexed by step)
    :return: the steps at which every one of them was evaluated, ascending
    """
    steps = set(curves[0].dropna().index) if curves else set()
    for curve in curves[1:]:
        steps &= set(curve.dropna().index)
    return np.array(sorted(steps), dtype=np.int64)


def normalised_curves(
    curves_by_task: Mapping[str, Sequence[pd.Series]], tasks: Sequence[str], scales: Mapping[str, TaskScale]
) -> tuple[np.ndarray, np.ndarray] | None:
    """
    One algorithm's normalised returns over training, as rliable's runs x tasks x steps array.

    :param curves_by_task: per task, each run's return per evaluation step
    :param tasks: the tasks (each must have a scale)
    :param scales: the tasks' normalisation
    :return: the steps every run on every task was evaluated at, and the array; None when a task has no run or the
        tasks have different numbers of runs
    """
    if any(not curves_by_task.get(task) for task in tasks) or len({len(curves_by_task[task]) for task in tasks}) > 1:
        return None
    steps = common_steps([curve for task in tasks for curve in curves_by_task[task]])
    if not len(steps):
        return None
    array = np.stack(
        [
            np.column_stack(
                [scales[task].normalise(curve.loc[steps].to_numpy(dtype=np.float64)) for curve in curves_by_task[task]]
            ).T
            for task in tasks
        ],
        axis=1,
    )
    return steps, array
