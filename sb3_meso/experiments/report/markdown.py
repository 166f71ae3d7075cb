"""
The report's Markdown: every section of ``report.md``, rendered from the numbers the other modules of the report
compute (:mod:`~sb3_meso.experiments.report.summary`, :mod:`~sb3_meso.experiments.report.claims`) and the figures'
file names (:mod:`~sb3_meso.experiments.report.figures`). Nothing here computes a statistic.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from sb3_meso.experiments.report import aggregate
from sb3_meso.experiments.report.claims import ClaimsTable, JudgedClaims
from sb3_meso.experiments.report.figures import FIGURE_FILES, heatmap_file
from sb3_meso.experiments.report.plan import AnalysisPlan
from sb3_meso.experiments.report.runs import FINAL_WINDOW, FailedRun, Run, machines_text
from sb3_meso.experiments.report.stats import IQM_MIN_SEEDS, MIN_SEEDS_FOR_CI, TEST_ALPHA, CellTests
from sb3_meso.experiments.report.summary import AcrossTasks, number_text

# --- per task ----------------------------------------------------------------------------------------------------


def markdown_table(table: pd.DataFrame) -> str:
    """
    :param table: the rows of one env from :func:`summarize`
    :return: the Markdown table
    """
    lines = [
        f"| algorithm | seeds | steps | final return (mean, last {FINAL_WINDOW:.0%}) | 95% t-interval (range below "
        f"{MIN_SEEDS_FOR_CI} seeds) | IQM | last evaluation | action smoothness | control reward | control reward, "
        "Table II (max over seeds) | control reward per step | wall time / run (s) | trained env steps | gradient steps |",
        "| --- | ---: | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for row in table.itertuples():
        if row.n_seeds < MIN_SEEDS_FOR_CI:
            spread = f"range [{row.final_return_min:.1f}, {row.final_return_max:.1f}]"
        else:
            spread = "n/a" if math.isnan(row.ci_low) else f"[{row.ci_low:.1f}, {row.ci_high:.1f}]"
        name = f"{row.algo} (**did not train**)" if row.did_not_train else row.algo
        lines.append(
            f"| {name} | {row.n_seeds} | {row.timesteps} | {row.final_return_mean:.1f} | {spread} "
            f"| {number_text(row.iqm, '.1f')} | {row.final_return_last:.1f} "
            f"| {number_text(row.action_smoothness, '.4f')} | {number_text(row.ctrl_reward, '.4f')} "
            f"| {number_text(row.ctrl_reward_max, '.4f')} | {number_text(row.ctrl_per_step, '.5f')} "
            f"| {wall_time_text(row.wall_time_s, row.wall_time_resumed_s)} "
            f"| {row.trained_steps} | {row.gradient_steps} |"
        )
    return "\n".join(lines)


def wall_time_text(wall_time_s: float, resumed_s: float) -> str:
    """A cell's wall time, with the part after resumes beside it (or that only the last attempts are known)."""
    if math.isnan(resumed_s):
        return f"{wall_time_s:.0f} (last attempts only)"
    return f"{wall_time_s:.0f} ({resumed_s:.0f} resumed)" if resumed_s > 0 else f"{wall_time_s:.0f}"


# --- claims ----------------------------------------------------------------------------------------------------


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


def claims_table(table: ClaimsTable) -> list[str]:
    """The claims section's Markdown lines for one pair: per task and claim, then across tasks."""
    algo, baseline = table.algo, table.baseline
    lines = [
        f"### {algo} vs {baseline}",
        "",
        f"| task | claim | plan | verdict | Holm-corrected verdict | mean [95% t-interval] (range below {MIN_SEEDS_FOR_CI} "
        f"seeds), {algo} vs {baseline}; across tasks: probability of improvement [95% CI] | difference [95% Welch "
        "t-interval]; detectable at 80% power | p: Welch / permutation |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row in table.rows:
        difference, p_values = tests_text(row.tests)
        label = "planned" if row.planned else "exploratory"
        holm = row.holm if row.holm == "-" else f"**{row.holm}**"
        lines.append(
            f"| {row.task} | {row.claim.text} | {label} | **{row.verdict}** | {holm} | {row.numbers} | {difference} "
            f"| {p_values} |"
        )
    for row in table.totals:
        lines.append(f"| {row.task} | {row.claim.text} | outside the family | **{row.verdict}** | - | {row.numbers} | - | - |")
    return [*lines, ""]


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


def claims_lines(judged: JudgedClaims, plan: AnalysisPlan | None, plan_problem: str) -> list[str]:
    """
    The claims section: its rules, the analysis plan, the number of cells in Holm's family, and one table per pair.

    :param judged: the claims tables (:func:`~sb3_meso.experiments.report.claims.judge_claims`)
    :param plan: the analysis plan, if the results folder has one fixed before its runs
    :param plan_problem: without a plan, why (no file, or a file fixed after the runs started)
    :return: the Markdown lines (without the lines for pairs that have no runs)
    """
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
        f"**{judged.family_size} cells are in Holm's family.** The Holm-corrected verdict keeps a separation only if the "
        f"cell's Welch p survives Holm's step-down over all {judged.family_size} at a family-wise {TEST_ALPHA:.0%}. "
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
    for table in judged.tables:
        lines += claims_table(table)
    return lines


# --- across tasks -------------------------------------------------------------------------------------------------


def across_tasks_lines(across: AcrossTasks, rel: str) -> list[str]:
    """
    The section across tasks: the normalisation, the IQM of normalised final return, the probability of improvement
    of every pair, and the links to the performance profiles and the sample-efficiency curves.

    :param across: the numbers (:func:`~sb3_meso.experiments.report.summary.across_tasks`)
    :param rel: the figures folder's path relative to the report
    """
    min_seeds = aggregate.AGGREGATE_MIN_SEEDS
    lines = [
        "## Across tasks",
        "",
        f"Computed with rliable {aggregate.rliable_version()} over the {len(across.tasks)} task(s) of this grid. Each "
        f"run's final return (its mean over the last {FINAL_WINDOW:.0%} of the steps) is normalised per task on fixed "
        "anchors: **0 is a uniform random policy's return** and **1 a published reference score**, the RL Baselines3 "
        "Zoo's SAC where it has one (`sb3_meso/experiments/reference_scores.py`; the zoo ran the MuJoCo tasks' -v3 "
        "versions). The scale is the same whatever algorithms a grid holds. 95% CIs: stratified bootstrap (each "
        f"algorithm's runs resampled within each task), {aggregate.AGGREGATE_REPS} replications, NumPy's global RNG "
        f"seeded with {aggregate.AGGREGATE_SEED} for every estimate. A statistic needs the same number of runs on "
        f"every task; from {min_seeds} seeds per task it gets a CI, below only its value. A probability of "
        "improvement P(A > B) is the chance that a run of A ends above a run of B on a task (ties count 1/2), "
        "averaged over tasks; it needs no normalisation.",
        "",
        "| task | 0: random policy's return | 1: reference score | source of the reference |",
        "| --- | ---: | ---: | --- |",
    ]
    for task in across.tasks:
        scale = across.scales[task]
        if isinstance(scale, str):
            lines.append(f"| {task} | n/a | n/a | {scale} |")
        else:
            lines.append(f"| {task} | {scale.zero:.1f} | {scale.one:.1f} | {scale.source} |")
    lines += [
        "",
        "### IQM of normalised final return",
        "",
        f"| algorithm | seeds per task | IQM | 95% CI (range of the scores below {min_seeds} seeds per task) |",
        "| --- | ---: | ---: | --- |",
    ]
    for row in across.iqm:
        if row.estimate is None:
            lines.append(f"| {row.algo} | - | n/a | {row.why} |")
            continue
        low, high = row.score_range
        estimate = row.estimate
        spread = f"[{estimate.low:.3f}, {estimate.high:.3f}]" if estimate.has_ci else f"range [{low:.3f}, {high:.3f}] (no CI)"
        lines.append(f"| {row.algo} | {row.seeds} | {estimate.point:.3f} | {spread} |")
    lines += ["", "### Probability of improvement on final return", ""]
    if not across.pairs:
        lines.append(f"One algorithm ({', '.join(row.algo for row in across.iqm)}): no pair to compare.")
    else:
        lines += [
            "Every pair of algorithms of the grid, the claims pairs first. The verdict judges the CI at the Bonferroni "
            "level over the report's rows across tasks against 0.5, under each of 5 bootstrap seeds: wholly above (A "
            "better), wholly below (B better), or containing or touching 0.5, or not the same under every seed "
            "(inconclusive).",
            "",
            "| A vs B | P(A > B) [95% CI] | verdict |",
            "| --- | --- | --- |",
        ]
    for a, b, result in across.pairs:
        verdict = {"holds": f"{a} better", "contradicted": f"{b} better"}.get(result.verdict, result.verdict)
        lines.append(f"| {a} vs {b} | {result.text} | **{verdict}** |")
    lines += [
        "",
        f"![Performance profiles of normalised final return]({rel}/{FIGURE_FILES['profiles']})",
        "",
        f"![Sample efficiency: IQM of normalised return over training]({rel}/{FIGURE_FILES['sample_efficiency']})",
        "",
    ]
    return lines


# --- the report's frame -------------------------------------------------------------------------------------------


def header_lines(
    results_dir: Path, runs: Sequence[Run], n_failed: int, n_left_out: int, stage: str, untrained: Sequence[str]
) -> list[str]:
    """
    The report's title, what it read (runs finished, paused, failed, left out; their machines; the stage it reads
    them at) and how to read its tables.

    :param results_dir: the results folder
    :param runs: the usable runs
    :param n_failed: how many runs failed
    :param n_left_out: how many runs are incomplete or damaged
    :param stage: the stage the runs are read at (``""``: their budgets)
    :param untrained: the runs that took no gradient step, as ``algo/env/seed``
    """
    n_paused = sum(r.paused for r in runs)
    lines = [
        "# sb3-meso comparison report",
        "",
        f"Results: `{results_dir}`: {len(runs) - n_paused} finished run(s), "
        + (f"{n_paused} paused, " if n_paused else "")
        + f"{n_failed} failed, {n_left_out} incomplete or damaged (left out).",
        "",
    ]
    if machines := machines_text(runs):
        lines += [f"Machines (each run's stages, from `run.json`): {machines}.", ""]
    if stage:
        lines += [
            f"**Read {stage}**: every measure below is of the evaluations up to that step, in runs whose schedules "
            "(alpha', learning-rate schedules) are those of their whole budget: the runs stopped early, not runs of a "
            "shorter budget.",
            "",
        ]
    lines += [
        "Final return: mean over seeds of each run's mean return (deterministic policy) over its evaluations in the "
        f"last {FINAL_WINDOW:.0%} of the steps it is read at (its budget, or the stage named above); the last "
        "evaluation alone beside it. 95% t-interval: Student's t-interval of the mean over seeds, "
        f"from {MIN_SEEDS_FOR_CI} seeds on; with fewer seeds, the range [min, max] of the seeds instead, labelled "
        f"`range`, and no interval; IQM: interquartile mean over seeds, shown from {IQM_MIN_SEEDS} seeds on. Action "
        "smoothness: mean |a_t - a_(t-1)| in env action units (lower is smoother); control reward: episode sum of "
        "`reward_ctrl` (closer to 0 is cheaper; n/a when the env does not report it), mean over seeds, and as the "
        "paper's Table II reports it, the largest (closest to 0) over the seeds, and per step (the episode sum over "
        "the mean episode length); all at the last evaluation. Wall time: the sum over a run's attempts (those that "
        "reached a pause or the end, and those a stop cut off, to the last step they recorded), mean over seeds, with "
        "the part in attempts that continued from a checkpoint in brackets (`resumed`); `last attempts only` where a "
        "run records a resume but not its earlier attempts. Trained env steps and gradient steps: as each run's "
        '`run.json` records them ("not '
        'recorded" for runs written before it did); a run with 0 gradient steps is marked **did not train**, in a '
        "row of its own, and left out of the claims, the aggregates across tasks and the figures.",
        "",
    ]
    if untrained:
        lines += [f"Did not train (0 gradient steps): {', '.join(untrained)}.", ""]
    return lines


def task_lines(table: pd.DataFrame, rel: str) -> list[str]:
    """One section per env: its table (:func:`markdown_table`) and its action-difference heatmap."""
    lines = []
    for env in table["env"].unique():
        lines += [f"## {env}", "", markdown_table(table[table["env"] == env]), ""]
        lines += [f"![{env}: consecutive action differences]({rel}/{heatmap_file(env)})", ""]
    return lines


def no_claims_lines(without_runs: Sequence[tuple[str, str, str]]) -> list[str]:
    """A line for each claims pair without runs: ``(algo, baseline, why)``."""
    return [line for a, b, why in without_runs for line in (f"No claims table for `{a}` vs `{b}`: {why}.", "")]


def figures_lines(rel: str) -> list[str]:
    """The links to Figs. 4, 6 and 7."""
    return [
        "## Figures",
        "",
        f"![Fig. 4 learning curves]({rel}/{FIGURE_FILES['curves']})",
        "",
        f"![Fig. 6 policy std]({rel}/{FIGURE_FILES['std']})",
        "",
        f"![Fig. 7 Q values]({rel}/{FIGURE_FILES['q']})",
        "",
    ]


def left_out_lines(failed: Sequence[FailedRun], incomplete: Sequence[tuple[Path, list[str]]], output_dir: Path) -> list[str]:
    """The failed runs (with their logs) and the runs left out as incomplete or damaged, paths relative to the report."""
    lines = []
    if failed:
        lines += ["## Failed runs", ""]
        for run in failed:
            log = os.path.relpath(run.path / "log.txt", output_dir)
            lines.append(f"- `{run.algo}/{run.env_id}/{run.seed}`: {run.error or '?'} (log: `{log}`)")
        lines.append("")
    if incomplete:
        lines += ["## Incomplete or damaged runs (left out of every table and figure)", ""]
        lines += [f"- `{os.path.relpath(path, output_dir)}`: {'; '.join(problems)}" for path, problems in incomplete]
        lines.append("")
    return lines
