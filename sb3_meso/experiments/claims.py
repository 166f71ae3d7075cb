"""
The paper's claims, judged per task and across tasks: each claim's measure per run, the tests and verdict of one
cell, the claims tables, and Holm's correction over the cells an analysis plan names (or, without a plan, over every
cell, all of them exploratory).
"""

from __future__ import annotations

import dataclasses
import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from sb3_meso.experiments import aggregate
from sb3_meso.experiments.plan import AnalysisPlan
from sb3_meso.experiments.runs import FINAL_WINDOW, Run, control_per_step, final_return, stage_text
from sb3_meso.experiments.statistics import (
    MIN_SEEDS_FOR_CI,
    TEST_ALPHA,
    CellTests,
    cell_tests,
    cell_verdict,
)
from sb3_meso.experiments.tables import spread_text

# Q spikiness leaves out the evaluations at or before learning_starts and this many after it: the jump from the
# untrained critic to the first fitted one is warm-up, not the instability Fig. 7 shows
Q_WARMUP_EVALUATIONS = 2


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


def q_spikiness(run: Run) -> float:
    """
    The Q spikiness of a run (Fig. 7): the standard deviation of the changes of the replay batch's mean ``Qmin`` from
    one evaluation to the next (a spike is a large jump; a steady rise is not), over the evaluations after the
    warm-up (those at or before ``learning_starts`` and the ``Q_WARMUP_EVALUATIONS`` after it are left out), divided
    by the mean ``|Qmin|`` over those evaluations (a swing of 10 is large at a Q of 20 and small at 2000).

    :return: the spikiness; NaN with fewer than 3 evaluations left or at a mean level of 0
    """
    evaluations = run.evaluations
    after = evaluations[evaluations["timesteps"] > run.learning_starts].iloc[Q_WARMUP_EVALUATIONS:]
    q_values = after["q_min_mean"].dropna().to_numpy(dtype=np.float64)
    q_changes = np.diff(q_values)
    if len(q_changes) < 2 or not np.mean(np.abs(q_values)) > 0:
        return math.nan
    return float(np.std(q_changes) / np.mean(np.abs(q_values)))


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
    :param holm: the Holm-corrected verdict, filled in once the whole family is known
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
    The verdict of one cell (:func:`~sb3_meso.experiments.statistics.cell_verdict`: Welch's test and the exact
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
        return "too few seeds for a verdict", numbers, None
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
    :param comparison: ``comparison(algo, baseline, claim)``: the claim's :class:`~sb3_meso.experiments.aggregate.Comparison`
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


def p_value_text(p_value: float) -> str:
    """A p-value for the table."""
    if math.isnan(p_value):
        return "-"
    return "< 0.0001" if p_value < 1e-4 else f"{p_value:.2g}"


def tests_text(tests: CellTests | None) -> tuple[str, str]:
    """A judged cell's difference column (its 95% Welch t-interval and detectable difference) and p column."""
    if tests is None:
        return "-", "-"
    difference = f"{tests.difference:.4g} [{tests.low:.4g}, {tests.high:.4g}]; detectable: {tests.detectable:.3g}"
    exact = "exact" if tests.permutation_exact else "random splits"
    p_values = f"{p_value_text(tests.welch_p)} / {p_value_text(tests.permutation_p)} ({exact})"
    if not math.isnan(tests.paired_p):
        p_values += f"; paired t: {p_value_text(tests.paired_p)}"
    return difference, p_values


def claims_table(rows: Sequence[ClaimRow], totals: Sequence[ClaimRow], algo: str, baseline: str) -> list[str]:
    """The claims section's Markdown lines for ``algo`` against ``baseline``: per task and claim, then across tasks."""
    lines = [
        f"### {algo} vs {baseline}",
        "",
        f"| task | claim | plan | verdict | Holm-corrected verdict | mean [95% t-interval] (range below {MIN_SEEDS_FOR_CI} "
        f"seeds), {algo} vs {baseline}; across tasks: probability of improvement [95% CI] | difference [95% Welch "
        "t-interval]; detectable at 80% power | p: Welch / permutation |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in rows:
        difference, p_values = tests_text(row.tests)
        label = "planned" if row.planned else "exploratory"
        lines.append(
            f"| {row.task} | {row.claim.text} | {label} | **{row.verdict}** | {row.holm} | {row.numbers} | {difference} "
            f"| {p_values} |"
        )
    for row in totals:
        lines.append(f"| {row.task} | {row.claim.text} | outside the family | **{row.verdict}** | - | {row.numbers} | - | - |")
    return [*lines, ""]


def comparisons(runs: Sequence[Run], family_size: int = 1) -> ComparisonOf:
    """
    ``comparison(algo, baseline, claim)``: the claim's probability of improvement across every task of ``runs``
    (:func:`~sb3_meso.experiments.aggregate.compare`), each computed once (the claims table and the table of pairs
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


def plan_text(plan: AnalysisPlan | None, plan_problem: str) -> str:
    """The claims section's sentence on the analysis plan the verdicts follow."""
    if plan is None:
        return (
            f"**No analysis plan** ({plan_problem}): every verdict below is **exploratory**, and Holm's correction "
            "covers every judged cell."
        )
    pairs = ", ".join(f"{a} vs {b}" for a, b in plan.pairs)
    return (
        f"**Analysis plan**: `{plan.path.name}`, fixed at {plan.fixed_at.isoformat()}, before the first run started. "
        f"It names the pairs {pairs} and the claims {', '.join(plan.claims)}; those cells are **planned** and form "
        "Holm's family. Every other row is **exploratory**: shown with its verdict, outside the family."
    )


def claims_lines(
    runs: Sequence[Run],
    pairs: Sequence[tuple[str, str]],
    comparison: ComparisonOf,
    thresholds: Sequence[tuple[str, float]] = (),
    plan: AnalysisPlan | None = None,
    plan_problem: str = "no plan.yml in the results folder",
) -> tuple[list[str], pd.DataFrame]:
    """
    The claims section: its rules, the analysis plan, the number of cells in Holm's family, and one table per pair.

    :param runs: the finished runs that trained
    :param pairs: ``(algo, baseline)`` pairs with runs
    :param comparison: as :func:`comparisons` returns it, for ``runs``
    :param thresholds: ``(env, return)`` pairs of the steps-to-threshold claims (see :func:`claim_rows`)
    :param plan: the analysis plan, if the results folder has one fixed before its runs
    :param plan_problem: without a plan, why (no file, or a file fixed after the runs started)
    :return: the Markdown lines (without the lines for pairs that have no runs), and the table's rows as data
        (:func:`claims_frame`)
    """
    tables = [(algo, baseline, *claim_rows(runs, algo, baseline, comparison, thresholds, plan)) for algo, baseline in pairs]
    family = [(row, row.tests) for _, _, rows, _ in tables for row in rows if row.in_family and row.tests is not None]
    rejections = aggregate.holm_rejections([tests.welch_p for _, tests in family], TEST_ALPHA)
    for (row, _), rejected in zip(family, rejections, strict=True):
        # A cell whose permutation test does not separate stays inconclusive whatever its Welch p
        row.holm = f"**{row.verdict}**" if rejected else "**inconclusive**"
    lines = [
        "## The paper's claims",
        "",
        "Each claim per task, on the per-seed values: Welch's two-sided t-test and the two-sided permutation test of "
        "the difference of the means (exact: every split of the pooled seeds). **holds** when both give p < "
        f"{TEST_ALPHA} and the mean difference is in the claimed direction, **contradicted** when both do the other "
        f"way, **inconclusive** otherwise; below {MIN_SEEDS_FOR_CI} seeds per side the numbers (a range) are shown "
        "with no verdict. Where both sides ran the same seeds (and so the same evaluation seeds), the paired t-test's "
        "p is shown too; it is not part of the verdict. Return: the mean over the evaluations of the last "
        f"{FINAL_WINDOW:.0%} of the steps read (the last evaluation alone beside it); the other measures at the last "
        "evaluation, Q spikiness over the evaluations after the warm-up. Runs that did not train (0 gradient steps) "
        "are left out. Steps to a return threshold: the first evaluation at or above it; a run that did not reach it "
        "counts at the evaluation after its last, so it ranks after every run that did. At 5 seeds a side the exact "
        "permutation test cannot go below p = 2/252 = 0.0079.",
        "",
        plan_text(plan, plan_problem),
        "",
        f"**{len(family)} cells are in Holm's family.** The Holm-corrected verdict keeps a separation only if the "
        f"cell's Welch p survives Holm's step-down over all {len(family)} at a family-wise {TEST_ALPHA:.0%}. "
        "Beside each judged cell: the mean difference with its 95% Welch t-interval, and the difference Welch's test "
        "would detect with 80% power at the observed spread (an inconclusive cell could not have seen a smaller one). "
        "Measured error rates and coverage of these rules at 5 seeds: `docs/statistics.md`.",
        "",
        "Across tasks, one row per claim measured on every task: the probability of improvement in the claimed "
        "direction with its 95% stratified-bootstrap CI (see *Across tasks*). Its verdict comes from the CI at the "
        "Bonferroni level over every row across tasks of the report (the rows named in it): **holds** when that CI "
        "lies above 0.5, **contradicted** when it lies below, **inconclusive** when it contains or touches 0.5, or "
        f"when the verdict is not the same under each of the bootstrap seeds {aggregate.VERDICT_SEEDS[0]}-"
        f"{aggregate.VERDICT_SEEDS[-1]}; no verdict below {aggregate.AGGREGATE_MIN_SEEDS} seeds per task on a side or "
        "when a side misses a task. These rows are outside Holm's family.",
        "",
    ]
    for algo, baseline, rows, totals in tables:
        lines += claims_table(rows, totals, algo, baseline)
    return lines, claims_frame([(algo, baseline, row) for algo, baseline, rows, totals in tables for row in [*rows, *totals]])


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
            "holm": row.holm.strip("*"),
            "numbers": row.numbers,
        }
        tests = dataclasses.asdict(row.tests) if row.tests is not None else {}
        for key in ("difference", "low", "high", "detectable", "welch_p", "permutation_p", "permutation_exact", "paired_p"):
            record[key] = tests.get(key, math.nan)
        estimate = row.estimate or aggregate.Estimate(math.nan)
        record |= {"probability": estimate.point, "probability_low": estimate.low, "probability_high": estimate.high}
        records.append(record)
    return pd.DataFrame(records, columns=list(CLAIMS_DATA_COLUMNS))
