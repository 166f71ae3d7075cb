"""
The paper's claims, judged per task and across tasks: each claim's measure per run, the tests and verdict of one
cell, the claims tables as rows, and Holm's correction over the cells an analysis plan names (or, without a plan,
over every cell, all of them exploratory). The tables' Markdown is :mod:`~sb3_meso.experiments.report.markdown`'s.
"""

from __future__ import annotations

import dataclasses
import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from sb3_meso.experiments.report import aggregate
from sb3_meso.experiments.report.plan import AnalysisPlan
from sb3_meso.experiments.report.runs import FINAL_WINDOW, Run, control_per_step, final_return, stage_text
from sb3_meso.experiments.report.stats import (
    MIN_SEEDS_FOR_CI,
    TEST_ALPHA,
    CellTests,
    cell_tests,
    cell_verdict,
)
from sb3_meso.experiments.report.summary import spread_text

# Q spikiness leaves out the evaluations at or before learning_starts and this many after it: the jump from the
# untrained critic to the first fitted one is warm-up, not the instability Fig. 7 shows
Q_WARMUP_EVALUATIONS = 2
# The fewest evaluations after the warm-up that Q spikiness is computed from: two changes of Qmin, for their std
Q_MIN_EVALUATIONS = 3


@dataclass(frozen=True)
class Claim:
    """
    A measurable claim of the paper: algorithm A's per-seed ``measure`` is higher (or lower) than B's.

    :param text: the claim, with the paper's figure or table
    :param measure: key of :func:`seed_measures`
    :param higher: whether the claim is that A's value is higher
    """

    text: str
    measure: str
    higher: bool


CLAIMS = (
    Claim(
        f"return at least the baseline's (Fig. 4: mean over the evaluations of the last {FINAL_WINDOW:.0%} of the steps)",
        "final_return",
        higher=True,
    ),
    Claim("consecutive actions smoother (Fig. 5: lower mean abs(a_t - a_(t-1)))", "action_smoothness", higher=False),
    Claim("control cost lower (Table II: episode sum of `reward_ctrl` closer to 0)", "ctrl_reward", higher=True),
    Claim("control cost per step lower (`reward_ctrl` per step closer to 0)", "ctrl_per_step", higher=True),
    Claim("policy std above the baseline's (Fig. 6)", "policy_std", higher=True),
    Claim(
        "Q estimates less spiky (Fig. 7: std of the changes of Qmin between evaluations over their mean abs(Qmin), "
        f"warm-up left out: up to {Q_WARMUP_EVALUATIONS} evaluations after learning_starts)",
        "q_spikiness_relative",
        higher=False,
    ),
)


def threshold_claim(threshold: float) -> Claim:
    """The claim that A reaches a mean evaluation return of ``threshold`` in fewer steps than B (the paper's Humanoid)."""
    return Claim(f"steps to a return of {threshold:g} fewer", f"steps_to_{threshold:g}", higher=False)


def claim_names(thresholds: Sequence[float] = ()) -> list[str]:
    """The measure names a plan may list: every claim's, and ``steps_to_T`` for each threshold ``T``."""
    return [claim.measure for claim in CLAIMS] + [threshold_claim(t).measure for t in thresholds]


def steps_to_threshold(run: Run, threshold: float) -> tuple[float, bool]:
    """
    The first evaluation step at which a run's mean return is at or above ``threshold``, and whether it is censored:
    a run that never reached it (by its stage) counts at the evaluation after its last one (``eval_freq`` later),
    the earliest step it could still reach it at, so that it ranks after every run that reached it by then.

    :return: the step, and ``True`` when the run did not reach the threshold
    """
    evaluations = run.evaluations
    reached = evaluations.loc[evaluations["mean_return"] >= threshold, "timesteps"]
    if len(reached):
        return float(reached.iloc[0]), False
    timesteps = evaluations["timesteps"]
    # The run's evaluation interval (hand-made folders may not record it: then the last one's spacing)
    interval = run.eval_freq or (timesteps.iloc[-1] - timesteps.iloc[-2] if len(timesteps) > 1 else 1)
    return float(timesteps.iloc[-1] + interval), True


def _q_after_warmup(run: Run) -> np.ndarray:
    """The replay batch's mean ``Qmin`` at each evaluation after the warm-up (see :func:`q_spikiness`)."""
    evaluations = run.evaluations
    after = evaluations[evaluations["timesteps"] > run.learning_starts].iloc[Q_WARMUP_EVALUATIONS:]
    return after["q_min_mean"].dropna().to_numpy(dtype=np.float64)


def q_spikiness(run: Run) -> float:
    """
    The Q spikiness of a run (Fig. 7): the standard deviation of the changes of the replay batch's mean ``Qmin`` from
    one evaluation to the next (a spike is a large jump; a steady rise is not), over the evaluations after the
    warm-up (those at or before ``learning_starts`` and the ``Q_WARMUP_EVALUATIONS`` after it are left out), divided
    by the mean ``|Qmin|`` over those evaluations (a swing of 10 is large at a Q of 20 and small at 2000).

    :return: the spikiness; NaN with fewer than ``Q_MIN_EVALUATIONS`` evaluations left or at a mean level of 0
    """
    q_values = _q_after_warmup(run)
    if len(q_values) < Q_MIN_EVALUATIONS or not np.mean(np.abs(q_values)) > 0:
        return math.nan
    return float(np.std(np.diff(q_values)) / np.mean(np.abs(q_values)))


def why_not_measured(measure: str, runs: Sequence[Run]) -> str:
    """
    Why ``runs`` have no value of a claim's ``measure`` (:func:`seed_measures`), and what would give one.

    :param measure: the claim's measure
    :param runs: the runs without a value
    :return: the reason, for the claims table
    """
    if measure == "q_spikiness_relative":
        counts = sorted(len(_q_after_warmup(run)) for run in runs)
        if counts[0] >= Q_MIN_EVALUATIONS:
            return "the mean abs(Qmin) after the warm-up is 0"
        have = str(counts[0]) if counts[0] == counts[-1] else f"{counts[0]}-{counts[-1]}"
        return (
            f"Q spikiness needs {Q_MIN_EVALUATIONS} evaluations with a Qmin after the warm-up (after learning_starts, "
            f"less the first {Q_WARMUP_EVALUATIONS}), and these runs have {have}; more frequent evaluations measure it"
        )
    if measure in ("ctrl_reward", "ctrl_per_step"):
        return "the env reports no `reward_ctrl`"
    return f"the runs' last evaluations record no {measure}"


def seed_measures(run: Run, thresholds: Sequence[float] = ()) -> dict[str, float]:
    """
    One run's value of each claim's measure: the return over its final window (:func:`final_return`) and at its last
    evaluation alone (``final_return_last``); the last evaluation's action smoothness, control reward (the episode
    sum) and control reward per step (the episode sum over the mean episode length), and policy std; the Q spikiness
    (:func:`q_spikiness`); and the steps to each return threshold given (:func:`steps_to_threshold`).
    """
    final = run.evaluations.iloc[-1]
    return {
        "final_return": final_return(run),
        "final_return_last": float(final["mean_return"]),
        "action_smoothness": float(final["action_smoothness"]),
        "ctrl_reward": float(final["ctrl_reward"]),
        "ctrl_per_step": control_per_step(final),
        "policy_std": float(final["policy_std"]),
        "q_spikiness_relative": q_spikiness(run),
        **{threshold_claim(t).measure: steps_to_threshold(run, t)[0] for t in thresholds},
    }


JUDGED = ("holds", "contradicted", "inconclusive")


# comparison(algo, baseline, claim): the claim's probability of improvement across a report's tasks, judged
ComparisonOf = Callable[[str, str, Claim], aggregate.Comparison]


@dataclass
class ClaimRow:
    """
    One row of a claims table.

    :param task: the task column (a task and its steps, or the aggregate's tasks)
    :param claim: the claim
    :param verdict: the plain verdict
    :param numbers: the numbers behind it, or why there are none
    :param tests: a judged per-task cell's tests (None for a cell without a verdict and for aggregates)
    :param planned: whether the analysis plan names the cell (False: exploratory)
    :param in_family: whether Holm's correction covers it (the planned cells; without a plan, every judged cell)
    :param holm: the Holm-corrected verdict, filled in once the whole family is known (``-`` outside it)
    :param estimate: a row across tasks' probability of improvement (None for the per-task rows, and when it cannot
        be computed)
    """

    task: str
    claim: Claim
    verdict: str
    numbers: str
    tests: CellTests | None = None
    planned: bool = False
    in_family: bool = False
    holm: str = "-"
    estimate: aggregate.Estimate | None = None


def claim_verdict(
    values_a: Sequence[float], values_b: Sequence[float], higher: bool, paired: bool = False
) -> tuple[str, str, CellTests | None]:
    """
    The verdict of one cell (:func:`~sb3_meso.experiments.report.stats.cell_verdict`: Welch's test and the exact
    permutation test both at p < 0.05 in the claimed direction); ``too few seeds for a verdict`` below
    ``MIN_SEEDS_FOR_CI`` seeds on either side (the numbers then show each side's range), ``n/a`` when a measure is
    missing.

    :param paired: whether both lists are the same seeds in the same order (the paired test is then shown too)
    :return: the verdict, the numbers behind it, and the cell's tests (None without a verdict)
    """
    a = [v for v in values_a if not math.isnan(v)]
    b = [v for v in values_b if not math.isnan(v)]
    if not a or not b:
        return "n/a", "not measured", None
    numbers = (
        f"{np.mean(a):.4g} {spread_text(a, '.4g')} vs {np.mean(b):.4g} {spread_text(b, '.4g')} ({len(a)} vs {len(b)} seeds)"
    )
    if min(len(a), len(b)) < MIN_SEEDS_FOR_CI:
        return "too few seeds for a verdict", f"{numbers}; a verdict needs {MIN_SEEDS_FOR_CI} seeds a side", None
    # Pairs survive only if neither side lost a seed to a missing value
    tests = cell_tests(a, b, paired=paired and len(a) == len(values_a) == len(values_b) == len(b))
    return cell_verdict(tests, higher), numbers, tests


def claim_rows(
    runs: Sequence[Run],
    algo: str,
    baseline: str,
    comparison: ComparisonOf,
    thresholds: Sequence[tuple[str, float]] = (),
    plan: AnalysisPlan | None = None,
) -> tuple[list[ClaimRow], list[ClaimRow]]:
    """
    The claims of ``algo`` against ``baseline``: one row per task and claim, and one per claim across tasks.

    :param runs: the finished (or paused) runs that trained, at their stage
    :param comparison: ``comparison(algo, baseline, claim)``: the claim's
        :class:`~sb3_meso.experiments.report.aggregate.Comparison`
        across every task of ``runs``
    :param thresholds: ``(env, return)`` pairs: on that task, also the claim that ``algo`` reaches the return in
        fewer steps (:func:`steps_to_threshold`; per task only)
    :param plan: the analysis plan (the cells it names are planned, the others exploratory); None: no plan, every
        cell exploratory and every judged cell in Holm's family
    :return: the per-task rows and the aggregate rows
    """
    rows = []
    envs = sorted({r.env_id for r in runs})
    for env in envs:
        env_runs = [r for r in runs if r.env_id == env]
        env_thresholds = [t for name, t in thresholds if name == env]
        cells = {name: sorted((r for r in env_runs if r.algo == name), key=lambda r: r.seed) for name in (algo, baseline)}
        group = {name: [seed_measures(r, env_thresholds) for r in cell] for name, cell in cells.items()}
        if not group[algo] or not group[baseline]:
            rows.append(
                ClaimRow(env, Claim("(all)", "", True), "n/a", f"no finished runs of {algo if not group[algo] else baseline}")
            )
            continue
        # The runs of both sides share seeds (and so their evaluation seeds): the paired test applies
        paired = [r.seed for r in cells[algo]] == [r.seed for r in cells[baseline]]
        pair_runs = [*cells[algo], *cells[baseline]]
        stage = stage_text(pair_runs)
        steps = stage or f"{max(int(r.evaluations['timesteps'].iloc[-1]) for r in pair_runs)} steps"
        judged: list[tuple[Claim, float | None]] = [(claim, None) for claim in CLAIMS]
        judged += [(threshold_claim(t), t) for t in env_thresholds]
        for claim, threshold in judged:
            values = {name: [m[claim.measure] for m in measures] for name, measures in group.items()}
            verdict, numbers, tests = claim_verdict(values[algo], values[baseline], claim.higher, paired)
            if verdict == "n/a":  # a side has no value at all: say why
                unmeasured = [name for name in (algo, baseline) if all(math.isnan(v) for v in values[name])]
                numbers = "; ".join(
                    f"not measured for {name}: {why_not_measured(claim.measure, cells[name])}" for name in unmeasured
                )
            if claim.measure == "final_return":
                last = {name: np.mean([m["final_return_last"] for m in measures]) for name, measures in group.items()}
                numbers += f"; last evaluation alone: {last[algo]:.4g} vs {last[baseline]:.4g}"
            if threshold is not None:
                censored = {name: sum(steps_to_threshold(r, threshold)[1] for r in cell) for name, cell in cells.items()}
                numbers += (
                    f"; not reached by {censored[algo]} of {len(cells[algo])} vs {censored[baseline]} of "
                    f"{len(cells[baseline])} seeds (counted at their next evaluation)"
                )
            planned = plan is not None and plan.names((algo, baseline), claim.measure)
            in_family = tests is not None and (planned or plan is None)
            rows.append(ClaimRow(f"{env} ({steps})", claim, verdict, numbers, tests, planned, in_family))
    totals = [
        ClaimRow(
            f"across {len(envs)} task{'s' * (len(envs) > 1)}", claim, result.verdict, result.text, estimate=result.estimate
        )
        for claim in CLAIMS
        for result in [comparison(algo, baseline, claim)]
    ]
    return rows, totals


def comparisons(runs: Sequence[Run], family_size: int = 1) -> ComparisonOf:
    """
    ``comparison(algo, baseline, claim)``: the claim's probability of improvement across every task of ``runs``
    (:func:`~sb3_meso.experiments.report.aggregate.compare`), each computed once (the claims table and the table of pairs
    share the return's).

    :param family_size: how many rows across tasks the report judges, for their Bonferroni correction
    """
    tasks = sorted({r.env_id for r in runs})
    measures: dict[tuple[str, str], list[dict[str, float]]] = defaultdict(list)
    for run in sorted(runs, key=lambda r: r.seed):
        measures[(run.env_id, run.algo)].append(seed_measures(run))
    cache: dict[tuple[str, str, str, bool], aggregate.Comparison] = {}

    def comparison(algo: str, baseline: str, claim: Claim) -> aggregate.Comparison:
        key = (algo, baseline, claim.measure, claim.higher)
        if key not in cache:
            values = {
                name: {task: [m[claim.measure] for m in measures.get((task, name), [])] for task in tasks}
                for name in (algo, baseline)
            }
            cache[key] = aggregate.compare(values[algo], values[baseline], tasks, (algo, baseline), claim.higher, family_size)
        return cache[key]

    return comparison


@dataclass(frozen=True)
class ClaimsTable:
    """
    The claims of one pair: ``algo`` against ``baseline``, per task and claim (``rows``) and across tasks (``totals``).
    """

    algo: str
    baseline: str
    rows: list[ClaimRow]
    totals: list[ClaimRow]


@dataclass(frozen=True)
class JudgedClaims:
    """
    Every claims table of a report, with Holm's correction over its family applied.

    :param tables: one per pair with runs
    :param family_size: how many judged cells Holm's correction covers
    """

    tables: list[ClaimsTable]
    family_size: int

    def frame(self) -> pd.DataFrame:
        """Every row of every table as data (:func:`claims_frame`)."""
        return claims_frame([(t.algo, t.baseline, row) for t in self.tables for row in [*t.rows, *t.totals]])


def judge_claims(
    runs: Sequence[Run],
    pairs: Sequence[tuple[str, str]],
    comparison: ComparisonOf,
    thresholds: Sequence[tuple[str, float]] = (),
    plan: AnalysisPlan | None = None,
) -> JudgedClaims:
    """
    The claims tables of ``pairs``, each cell judged, and Holm's correction over the family (the planned cells; without
    a plan, every judged cell).

    :param runs: the finished runs that trained
    :param pairs: ``(algo, baseline)`` pairs with runs
    :param comparison: as :func:`comparisons` returns it, for ``runs``
    :param thresholds: ``(env, return)`` pairs of the steps-to-threshold claims (see :func:`claim_rows`)
    :param plan: the analysis plan, if the results folder has one fixed before its runs
    """
    tables = [ClaimsTable(a, b, *claim_rows(runs, a, b, comparison, thresholds, plan)) for a, b in pairs]
    family = [(row, row.tests) for table in tables for row in table.rows if row.in_family and row.tests is not None]
    rejections = aggregate.holm_rejections([tests.welch_p for _, tests in family], TEST_ALPHA)
    for (row, _), rejected in zip(family, rejections, strict=True):
        # A cell whose permutation test does not separate stays inconclusive whatever its Welch p
        row.holm = row.verdict if rejected else "inconclusive"
    return JudgedClaims(tables, len(family))


# The columns of claims.csv, in order
CLAIMS_COLUMNS = (
    "algo",
    "baseline",
    "task",
    "measure",
    "claim",
    "plan",
    "verdict",
    "holm",
    "numbers",
    "difference",
    "low",
    "high",
    "detectable",
    "welch_p",
    "permutation_p",
    "permutation_exact",
    "paired_p",
)


# The claims tables' data (report.json): claims.csv's columns, and a row across tasks' probability of improvement
CLAIMS_DATA_COLUMNS = (*CLAIMS_COLUMNS, "probability", "probability_low", "probability_high")


def claims_frame(rows: Sequence[tuple[str, str, ClaimRow]]) -> pd.DataFrame:
    """
    The claims tables as data (``claims.csv``): one row per pair, task and claim, with the unrounded numbers of its
    tests (empty for cells without a verdict and for the rows across tasks, whose probability of improvement is in
    ``numbers``).

    :param rows: ``(algorithm, baseline, row)``
    :return: columns ``algo, baseline, task, measure, claim, plan`` (``planned``, ``exploratory`` or ``outside the
        family``), ``verdict, holm, numbers, difference, low, high, detectable, welch_p, permutation_p,
        permutation_exact, paired_p`` (those of ``claims.csv``), and ``probability, probability_low,
        probability_high`` (a row across tasks' probability of improvement and its 95% CI; NaN for the others)
    """
    records = []
    for algo, baseline, row in rows:
        across = row.task.startswith("across ")
        plan = "outside the family" if across else "planned" if row.planned else "exploratory"
        record = {
            "algo": algo,
            "baseline": baseline,
            "task": row.task,
            "measure": row.claim.measure,
            "claim": row.claim.text,
            "plan": plan,
            "verdict": row.verdict,
            "holm": row.holm,
            "numbers": row.numbers,
        }
        tests = dataclasses.asdict(row.tests) if row.tests is not None else {}
        for key in ("difference", "low", "high", "detectable", "welch_p", "permutation_p", "permutation_exact", "paired_p"):
            record[key] = tests.get(key, math.nan)
        estimate = row.estimate or aggregate.Estimate(math.nan)
        record |= {"probability": estimate.point, "probability_low": estimate.low, "probability_high": estimate.high}
        records.append(record)
    return pd.DataFrame(records, columns=list(CLAIMS_DATA_COLUMNS))
