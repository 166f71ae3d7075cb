"""
``sb3-meso report RESULTS_DIR``: a Markdown report and the paper's figures from the files ``sb3-meso compare`` wrote.

For each environment, a table with one row per algorithm:

- *final return*: mean over seeds of each run's mean return over the evaluations of its last ``FINAL_WINDOW`` of
  steps, with the 95% Student t-interval of the mean from ``MIN_SEEDS_FOR_CI`` seeds on (with fewer, the range of
  the seeds, labelled as a range), the interquartile mean (``scipy.stats.trim_mean(x, 0.25)``, as rliable computes
  it) when there are at least ``IQM_MIN_SEEDS`` seeds, and the last evaluation alone;
- *action smoothness* and *control reward* of the last evaluation, mean over seeds; the control reward also as
  Table II gives it (the largest over the seeds) and per step;
- *wall time* of a run (``run.json``: the sum of its stages where it records them), mean over seeds, and the
  environment and gradient steps it trained (``run.json``'s ``trained_steps`` and ``gradient_steps``; "not recorded"
  for runs written before they existed). A run that took no gradient step is marked "did not train" and kept out of
  the claims, the aggregates and the figures.

Across tasks (:mod:`sb3_meso.experiments.aggregate`, with rliable): the probability of improvement of every pair of
algorithms, the IQM of normalised final return, performance profiles and sample-efficiency curves. The claims
section judges each claim per task (Welch's test and the exact permutation test) and across tasks, and corrects
the per-task verdicts for their number (Holm); a results folder's ``plan.yml``
(:mod:`~sb3_meso.experiments.plan`), fixed before its runs, names the cells it judges, and every other is exploratory.

Figures (PNG, under ``figures/``): learning curves with 95% t-interval bands (Fig. 4), heatmaps of
``|a_t - a_{t-1}|`` of one evaluation episode per algorithm (Fig. 5), policy std (Fig. 6, one row of panels per kind
of policy) and ``Qmin`` (Fig. 7) over training, and the two aggregate figures. ``summary.csv`` holds the table's
numbers unrounded, ``claims.csv`` the claims tables', and ``report.json`` both as JSON
(:mod:`~sb3_meso.experiments.report_data`).

Only verified runs are read (:class:`~sb3_meso.experiments.store.ResultsStore`), and a row pools the seeds of one
configuration only: a cell whose runs record different settings (budget, hyperparameters, package versions) is
left out and listed with the settings that differ. Every file is written anew inside the output folder.
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import sys
import warnings
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from sb3_meso.experiments import aggregate
from sb3_meso.experiments.claims import (
    CLAIMS,
    CLAIMS_COLUMNS,
    CLAIMS_DATA_COLUMNS,
    ComparisonOf,
    claim_names,
    claims_frame,
    claims_lines,
    comparisons,
)
from sb3_meso.experiments.figures import (
    FIGURE_FILES,
    algo_colors,
    figures_folder,
    heatmap_file,
    plot_heatmap,
    plot_over_training,
    plot_profiles,
    plot_sample_efficiency,
    policy_families,
)
from sb3_meso.experiments.plan import PLAN_FILE, AnalysisPlan, PlanError, read_plan
from sb3_meso.experiments.report_data import REPORT_DATA_FILE, ReportData
from sb3_meso.experiments.runs import FINAL_WINDOW, FailedRun, Run, final_return, load_runs, machines_text, stage_text
from sb3_meso.experiments.statistics import IQM_MIN_SEEDS, MIN_SEEDS_FOR_CI
from sb3_meso.experiments.tables import algo_order, markdown_table, summarize
from sb3_meso.files import write_file

REPORT_FILE = "report.md"


SUMMARY_FILE = "summary.csv"


# The claims tables as data, one row per pair, task and claim (written when the report has a claims pair with runs)
CLAIMS_FILE = "claims.csv"


class ReportError(ValueError):
    """The report cannot be written as asked: the results folder is not a folder, holds no usable run, or a
    threshold names a task without runs (nothing is written)."""


def _final_returns(runs: Sequence[Run]) -> dict[tuple[str, str], list[float]]:
    """Each ``(env, algo)`` cell's final returns (the mean over each run's final window), one per run."""
    finals: dict[tuple[str, str], list[float]] = defaultdict(list)
    for run in sorted(runs, key=lambda r: r.seed):
        finals[(run.env_id, run.algo)].append(final_return(run))
    return dict(finals)


def _other_pairs(algos: Sequence[str], pairs: Sequence[tuple[str, str]]) -> list[tuple[str, str]]:
    """The pairs of ``algos`` that no claims pair covers (either way round), for the table of probabilities of improvement."""
    covered = {frozenset(pair) for pair in pairs}
    return [(a, b) for i, a in enumerate(algos) for b in algos[i + 1 :] if frozenset((a, b)) not in covered]


def aggregate_lines(
    runs: Sequence[Run],
    pairs: Sequence[tuple[str, str]],
    comparison: ComparisonOf,
    figures: Path,
    rel: str,
) -> list[str]:
    """
    The section across tasks, and its two figures: the normalisation, the IQM of normalised final return, the
    probability of improvement of every pair, the performance profiles and the sample-efficiency curves.

    :param runs: the finished runs that trained (every statistic is over them)
    :param pairs: the claims pairs, listed first among the pairs
    :param comparison: as :func:`~sb3_meso.experiments.claims.comparisons` returns it, for ``runs``
    :param figures: the figures folder
    :param rel: its path relative to the report
    :return: the section's Markdown lines
    """
    tasks = sorted({r.env_id for r in runs})
    algos = algo_order([r.algo for r in runs])
    finals = _final_returns(runs)
    scales = aggregate.task_scales(tasks)
    unscaled = [task for task in tasks if isinstance(scales[task], str)]
    min_seeds = aggregate.AGGREGATE_MIN_SEEDS
    lines = [
        "## Across tasks",
        "",
        f"Computed with rliable {aggregate.rliable_version()} over the {len(tasks)} task(s) of this grid. Each "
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
    for task in tasks:
        scale = scales[task]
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
    matrices: dict[str, np.ndarray] = {}
    for algo in algos:
        if unscaled:
            lines.append(f"| {algo} | - | n/a | no normalisation on {', '.join(unscaled)} |")
            continue
        normalised = {task: [float(scales[task].normalise(v)) for v in finals.get((task, algo), [])] for task in tasks}
        matrix, why = aggregate.score_matrix(normalised, tasks)
        if matrix is None:
            lines.append(f"| {algo} | - | n/a | {why} |")
            continue
        matrices[algo] = matrix
        n = matrix.shape[0]
        estimate = aggregate.interquartile_mean(matrix, with_ci=n >= min_seeds)
        spread = (
            f"[{estimate.low:.3f}, {estimate.high:.3f}]"
            if estimate.has_ci
            else f"range [{matrix.min():.3f}, {matrix.max():.3f}] (no CI)"
        )
        lines.append(f"| {algo} | {n} | {estimate.point:.3f} | {spread} |")
    others = _other_pairs(algos, pairs)
    lines += ["", "### Probability of improvement on final return", ""]
    if not [*pairs, *others]:
        lines.append(f"One algorithm ({', '.join(algos)}): no pair to compare.")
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
    for a, b in [*pairs, *others]:
        result = comparison(a, b, CLAIMS[0])
        verdict = {"holds": f"{a} better", "contradicted": f"{b} better"}.get(result.verdict, result.verdict)
        lines.append(f"| {a} vs {b} | {result.text} | **{verdict}** |")
    curves = {}
    for algo in matrices:
        by_task = {
            task: [r.evaluations.set_index("timesteps")["mean_return"] for r in runs if r.env_id == task and r.algo == algo]
            for task in tasks
        }
        normalised_curves = aggregate.normalised_curves(by_task, tasks, scales)
        if normalised_curves is not None:
            steps, array = normalised_curves
            curves[algo] = (steps, *aggregate.iqm_curve(array, with_ci=array.shape[0] >= min_seeds), array.shape[0])
    colors = algo_colors(runs)
    plot_profiles(matrices, colors, len(tasks), figures / FIGURE_FILES["profiles"])
    plot_sample_efficiency(curves, colors, len(tasks), figures / FIGURE_FILES["sample_efficiency"])
    lines += [
        "",
        f"![Performance profiles of normalised final return]({rel}/{FIGURE_FILES['profiles']})",
        "",
        f"![Sample efficiency: IQM of normalised return over training]({rel}/{FIGURE_FILES['sample_efficiency']})",
        "",
    ]
    return lines


def _plan_before_runs(results_dir: Path, runs: Sequence[Run | FailedRun]) -> tuple[AnalysisPlan | None, str]:
    """
    The results folder's analysis plan, if it was fixed before the first of ``runs`` started; else None and why.

    :raises PlanError: the plan cannot be followed, or names a claim the report does not know
    """
    plan = read_plan(results_dir)
    if plan is None:
        return None, f"no {PLAN_FILE} in the results folder"
    known = claim_names([t for _, t in plan.thresholds])
    if unknown := [c for c in plan.claims if c not in known]:
        raise PlanError(f"{plan.path}: claim(s) {', '.join(unknown)} unknown; the report's: {', '.join(known)}")
    try:
        # A run without one (None) gives "", which is no time
        starts = [datetime.datetime.fromisoformat(r.started_at or "") for r in runs]
        if any(start.tzinfo is None for start in starts):
            raise ValueError("a start time without a time zone")
    except ValueError:
        # Without every run's start, nothing shows that the plan came first
        return None, f"{PLAN_FILE} cannot be checked against the runs: not every run.json records a valid started_at"
    started = min(starts, default=None)
    if started is not None and started <= plan.fixed_at:
        return None, (
            f"{PLAN_FILE} was fixed at {plan.fixed_at.isoformat()}, after the first run started ({started.isoformat()})"
        )
    return plan, ""


def write_report(
    results_dir: str | os.PathLike,
    output_dir: str | os.PathLike | None = None,
    claims: Sequence[tuple[str, str]] | None = None,
    at: int | None = None,
    thresholds: Sequence[tuple[str, float]] = (),
) -> tuple[Path, list[tuple[Path, list[str]]]]:
    """
    Write ``report.md``, ``summary.csv``, ``claims.csv`` (with a claims pair that has runs), ``report.json`` and the
    figures, each as a new file (a symbolic link in the place of one,
    or of ``figures/``, is replaced, never written through).

    :param results_dir: the folder ``sb3-meso compare`` wrote
    :param output_dir: where to write (default: ``results_dir``)
    :param claims: ``(algorithm, baseline)`` pairs whose claims table to write (a pair without runs gets a line saying
        so); default: the pairs of the folder's ``plan.yml``, else ``meso`` vs ``sac``
    :param at: judge every run at this step of its schedule (default: each cell at the largest step all of its runs
        reached; see :func:`~sb3_meso.experiments.runs.load_runs`)
    :param thresholds: ``(env, return)`` pairs: also judge the steps each run took to that mean return on that task
        (with the plan's thresholds)
    :return: the path of ``report.md``, and what was left out (folder, reasons): runs incomplete or damaged, and
        cells whose runs have different settings
    :raises ReportError: ``results_dir`` is not a folder or holds no usable run, a threshold names a task without
        runs, or its ``plan.yml`` is not a plan the report can follow (nothing is written)
    :raises OSError: the output cannot be written
    """
    results_dir = Path(results_dir)
    if not results_dir.is_dir():
        raise ReportError(f"{results_dir} is not a folder")
    output_dir = Path(output_dir) if output_dir is not None else results_dir
    runs, failed, incomplete = load_runs(results_dir, at)
    if not runs:
        reasons = "".join(f"\n  {path}: {'; '.join(problems)}" for path, problems in incomplete)
        raise ReportError(f"no usable finished runs under {results_dir}{reasons}")
    try:
        plan, plan_problem = _plan_before_runs(results_dir, [*runs, *failed])
    except PlanError as error:
        raise ReportError(str(error)) from None
    if plan is not None:
        claims = claims if claims is not None else plan.pairs
        thresholds = [*plan.thresholds, *(t for t in thresholds if t not in plan.thresholds)]
    claims = claims if claims is not None else (("meso", "sac"),)
    if unknown := sorted({env for env, _ in thresholds} - {r.env_id for r in runs}):
        raise ReportError(f"--threshold names {', '.join(unknown)}, which has no usable runs in {results_dir}")
    stage = stage_text(runs)
    in_stage = f" ({stage})" if stage else ""
    figures = figures_folder(output_dir)
    # A link in the place of figures/ (now replaced) is the report's own output, not a run the results folder lacks
    incomplete = [(path, problems) for path, problems in incomplete if path != figures]
    table = summarize(runs)
    write_file(output_dir / SUMMARY_FILE, table.to_csv(index=False).encode())
    # A run that did not train is no result of training: the tables mark it, nothing else pools it
    trained = [r for r in runs if not r.did_not_train]

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        plot_over_training(
            trained,
            "mean_return",
            "mean eval return",
            f"Fig. 4: learning curves (mean over seeds){in_stage}",
            figures / FIGURE_FILES["curves"],
        )
        std_runs = [r for r in trained if r.evaluations["policy_std"].notna().any()]
        families = policy_families(std_runs)
        plot_over_training(
            trained,
            "policy_std",
            "mean policy std",
            f"Fig. 6: policy std{in_stage} (replay batch; on-policy: eval states), one row of panels per kind of policy "
            "(a std means something else in each): " + "; ".join(f"{label}: {', '.join(algos)}" for label, algos in families),
            figures / FIGURE_FILES["std"],
            rows=families,
        )
        plot_over_training(
            trained,
            "q_min_mean",
            "mean Qmin(s, a)",
            f"Fig. 7: Q estimate over a replay batch{in_stage}",
            figures / FIGURE_FILES["q"],
        )
        for env in table["env"].unique():
            plot_heatmap(trained, env, figures / heatmap_file(env))

    rel = os.path.relpath(figures, output_dir)
    untrained = sorted(f"`{r.algo}/{r.env_id}/{r.seed}`" for r in runs if r.did_not_train)
    n_paused = sum(r.paused for r in runs)
    lines = [
        "# sb3-meso comparison report",
        "",
        f"Results: `{results_dir}`: {len(runs) - n_paused} finished run(s), "
        + (f"{n_paused} paused, " if n_paused else "")
        + f"{len(failed)} failed, {len(incomplete)} incomplete or damaged (left out).",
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
        "the mean episode length); all at the last evaluation. Trained env steps and gradient steps: as each run's "
        '`run.json` records them ("not '
        'recorded" for runs written before it did); a run with 0 gradient steps is marked **did not train**, in a '
        "row of its own, and left out of the claims, the aggregates across tasks and the figures.",
        "",
    ]
    if untrained:
        lines += [f"Did not train (0 gradient steps): {', '.join(untrained)}.", ""]
    for env in table["env"].unique():
        env_table = table[table["env"] == env]
        lines += [f"## {env}", "", markdown_table(env_table), ""]
        lines += [f"![{env}: consecutive action differences]({rel}/{heatmap_file(env)})", ""]
    present = {r.algo for r in trained}
    pairs = [(a, b) for a, b in claims if a in present and b in present]
    # A requested pair without runs (a typo, or a grid not finished yet) is named, so its table is not silently absent
    without_runs = [
        (a, b, "no finished runs of " + " or ".join(f"`{name}`" for name in (a, b) if name not in present))
        for a, b in claims
        if (a, b) not in pairs
    ]
    # The rows across tasks a report judges: each claim of each claims pair, and return for every other pair of the
    # grid's algorithms (the table of probabilities of improvement); Bonferroni corrects over them
    family_size = len(pairs) * len(CLAIMS) + len(_other_pairs(algo_order(list(present)), pairs))
    comparison = comparisons(trained, family_size=max(1, family_size))
    if trained:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            lines += aggregate_lines(trained, pairs, comparison, figures, rel)
    claims_file = output_dir / CLAIMS_FILE
    if pairs or without_runs:
        claims_section, claims_data = (
            claims_lines(trained, pairs, comparison, thresholds, plan, plan_problem)
            if pairs
            else (["## The paper's claims", ""], claims_frame([]))
        )
        lines += claims_section
        for a, b, why in without_runs:
            lines += [f"No claims table for `{a}` vs `{b}`: {why}.", ""]
        missing = pd.DataFrame(
            [{"algo": a, "baseline": b, "verdict": "no claims table", "numbers": why} for a, b, why in without_runs]
        )
        claims_rows = pd.concat([claims_data, missing], ignore_index=True).reindex(columns=list(CLAIMS_DATA_COLUMNS))
        write_file(claims_file, claims_rows[list(CLAIMS_COLUMNS)].to_csv(index=False).encode())
    else:
        claims_rows = claims_frame([])
        if claims_file.is_file() or claims_file.is_symlink():
            # No pair asked: an earlier report's claims must not stand beside this report
            claims_file.unlink()
    lines += [
        "## Figures",
        "",
        f"![Fig. 4 learning curves]({rel}/{FIGURE_FILES['curves']})",
        "",
        f"![Fig. 6 policy std]({rel}/{FIGURE_FILES['std']})",
        "",
        f"![Fig. 7 Q values]({rel}/{FIGURE_FILES['q']})",
        "",
    ]
    if not trained:
        # No aggregate section was written: the figures still exist, so that every link of every report resolves
        plot_profiles({}, {}, 0, figures / FIGURE_FILES["profiles"])
        plot_sample_efficiency({}, {}, 0, figures / FIGURE_FILES["sample_efficiency"])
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
    data = ReportData(
        summary=tuple(table.to_dict("records")),
        claims=tuple(claims_rows.to_dict("records")),
        runs={"finished": len(runs) - n_paused, "paused": n_paused, "failed": len(failed), "left_out": len(incomplete)},
    )
    write_file(output_dir / REPORT_DATA_FILE, data.to_json())
    report = output_dir / REPORT_FILE
    write_file(report, "\n".join(lines).encode())
    return report, incomplete


def main(argv: list[str] | None = None) -> None:
    """
    Entry point of ``sb3-meso report`` / ``python -m sb3_meso.experiments.report``.

    :param argv: command-line arguments (default: ``sys.argv[1:]``)
    """
    parser = argparse.ArgumentParser(prog="sb3-meso report", description="Markdown report and figures of a compare grid.")
    parser.add_argument("results_dir", help="the folder `sb3-meso compare` wrote")
    parser.add_argument("--output-dir", default=None, help="where to write report.md and figures/ (default: RESULTS_DIR)")
    parser.add_argument(
        "--claims",
        nargs="+",
        default=None,
        metavar="ALGO:BASELINE",
        help="pairs whose claims table to write (default: the pairs of RESULTS_DIR/plan.yml, else meso:sac); names as "
        "in the report, variants included; a pair or claim the plan does not name is exploratory",
    )
    parser.add_argument(
        "--at",
        type=int,
        default=None,
        metavar="STEP",
        help="judge every run at this step of its schedule, on its evaluations up to it; runs that stopped before it "
        "are left out and listed (default: each cell at the largest step all of its runs reached)",
    )
    parser.add_argument(
        "--threshold",
        nargs="+",
        action="extend",
        default=[],
        metavar="ENV=RETURN",
        help="also judge the steps to a mean evaluation return on a task (e.g. Humanoid-v5=5000; repeatable): a run "
        "that did not reach it counts at its next evaluation, after every run that did",
    )
    parser.add_argument(
        "--strict",
        action="store_true",
        help="exit with status 1 if any run is incomplete or damaged, or a cell mixes settings (left out either way)",
    )
    args = parser.parse_args(argv)
    pairs: list[tuple[str, str]] = []
    for item in args.claims or []:
        algo, sep, baseline = item.partition(":")
        if not sep or not algo or not baseline:
            parser.error(f"--claims: {item!r} is not ALGO:BASELINE")
        pairs.append((algo, baseline))
    if args.at is not None and args.at < 0:
        parser.error(f"--at must be a step >= 0, got {args.at}")
    thresholds = []
    for item in args.threshold:
        env, sep, value = item.rpartition("=")
        try:
            threshold = float(value)
        except ValueError:
            threshold = math.nan
        if not sep or not env or not math.isfinite(threshold):
            parser.error(f"--threshold: {item!r} is not ENV=RETURN (a number)")
        thresholds.append((env, threshold))
    try:
        report, incomplete = write_report(
            args.results_dir, args.output_dir, pairs if args.claims is not None else None, args.at, thresholds
        )
    except ReportError as error:
        raise SystemExit(f"sb3-meso report: {error} (nothing was written)") from None
    except OSError as error:
        # An output folder that is a file, below a file or read-only: one line, as for an unusable results folder
        output = args.output_dir or args.results_dir
        raise SystemExit(f"sb3-meso report: cannot write the report into {output} ({error})") from None
    for path, problems in incomplete:
        print(f"left out {path}: {'; '.join(problems)}", file=sys.stderr)
    print(f"wrote {report}")
    if incomplete and args.strict:
        sys.exit(1)
