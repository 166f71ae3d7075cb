"""
``sb3-meso report RESULTS_DIR``: a Markdown report and the paper's figures from the files ``sb3-meso compare`` wrote.

For each environment, a table with one row per algorithm:

- *final return*: mean over seeds of the last evaluation's ``mean_return`` (after the full budget), with a 95%
  percentile-bootstrap confidence interval over seeds (``scipy.stats.bootstrap``, 10000 resamples, fixed seed) from
  ``MIN_SEEDS_FOR_CI`` seeds on (with fewer, the range of the seeds, labelled as a range), and the interquartile mean
  (``scipy.stats.trim_mean(x, 0.25)``, as rliable computes it) when there are at least ``IQM_MIN_SEEDS`` seeds;
- *action smoothness* and *control reward* of the last evaluation, mean over seeds;
- *wall time* of a run (``run.json``: the sum of its stages where it records them), mean over seeds, and the
  environment and gradient steps it trained (``run.json``'s ``trained_steps`` and ``gradient_steps``; "not recorded"
  for runs written before they existed). A run that took no gradient step is marked "did not train" and kept out of
  the claims, the aggregates and the figures.

Across tasks (:mod:`sb3_meso.experiments.aggregate`, with rliable): the probability of improvement of every pair of
algorithms, the IQM of normalised final return, performance profiles and sample-efficiency curves. The claims
section judges each claim per task and across tasks, and corrects the per-task verdicts for their number (Holm).

Figures (PNG, under ``figures/``): learning curves with 95% bootstrap bands (Fig. 4), heatmaps of
``|a_t - a_{t-1}|`` of one evaluation episode per algorithm (Fig. 5), policy std (Fig. 6, one row of panels per kind
of policy) and ``Qmin`` (Fig. 7) over training, and the two aggregate figures. ``summary.csv`` holds the table's
numbers unrounded.

Only verified runs are read (:class:`~sb3_meso.experiments.store.ResultsStore`), and a row pools the seeds of one
configuration only: a cell whose runs record different settings (budget, hyperparameters, package versions) is
left out and listed with the settings that differ. Every file is written anew inside the output folder.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import warnings
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_meso.experiments import aggregate
from sb3_meso.experiments.claims import CLAIMS, claims_lines, comparisons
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
from sb3_meso.experiments.files import write_file
from sb3_meso.experiments.runs import did_not_train, load_runs, machines_text, stage_text
from sb3_meso.experiments.statistics import BOOTSTRAP_SEED, IQM_MIN_SEEDS, MIN_SEEDS_FOR_CI, N_RESAMPLES
from sb3_meso.experiments.tables import algo_order, markdown_table, summarize

REPORT_FILE = "report.md"


SUMMARY_FILE = "summary.csv"


class ReportError(ValueError):
    """The report cannot be written as asked: the results folder is not a folder, holds no usable run, or a
    threshold names a task without runs (nothing is written)."""


def _final_returns(runs: Sequence[dict[str, Any]]) -> dict[tuple[str, str], list[float]]:
    """Each ``(env, algo)`` cell's final returns, one per run."""
    finals: dict[tuple[str, str], list[float]] = defaultdict(list)
    for run in sorted(runs, key=lambda r: r["seed"]):
        finals[(run["env_id"], run["algo"])].append(float(run["evaluations"]["mean_return"].iloc[-1]))
    return dict(finals)


def _step0_returns(runs: Sequence[dict[str, Any]]) -> dict[str, list[float]]:
    """Each env's returns of the evaluation at step 0 (the untrained policy), one per run that has one."""
    returns: dict[str, list[float]] = defaultdict(list)
    for run in runs:
        evaluations = run["evaluations"]
        at_zero = evaluations.loc[evaluations["timesteps"] == 0, "mean_return"]
        if len(at_zero):
            returns[run["env_id"]].append(float(at_zero.iloc[0]))
    return dict(returns)


def aggregate_lines(
    runs: Sequence[dict[str, Any]],
    all_runs: Sequence[dict[str, Any]],
    pairs: Sequence[tuple[str, str]],
    comparison: Any,
    figures: Path,
    rel: str,
) -> list[str]:
    """
    The section across tasks, and its two figures: the normalisation, the IQM of normalised final return, the
    probability of improvement of every pair, the performance profiles and the sample-efficiency curves.

    :param runs: the finished runs that trained (every statistic is over them)
    :param all_runs: every finished run (the untrained policy's return is the step-0 evaluation of each)
    :param pairs: the claims pairs, listed first among the pairs
    :param comparison: as :func:`~sb3_meso.experiments.claims.comparisons` returns it, for ``runs``
    :param figures: the figures folder
    :param rel: its path relative to the report
    :return: the section's Markdown lines
    """
    tasks = sorted({r["env_id"] for r in runs})
    algos = algo_order([r["algo"] for r in runs])
    finals = _final_returns(runs)
    scales = aggregate.task_scales(_step0_returns([r for r in all_runs if r["env_id"] in tasks]), finals)
    unscaled = [task for task in tasks if isinstance(scales[task], str)]
    min_seeds = aggregate.AGGREGATE_MIN_SEEDS
    lines = [
        "## Across tasks",
        "",
        f"Computed with rliable {aggregate.rliable_version()} over the {len(tasks)} task(s) of this grid. Each "
        "algorithm's final return is normalised per task: **0 is the untrained policy's return** (the evaluation "
        "at step 0, mean over every run of the task) and **1 is the best mean final return (over seeds) of any "
        "algorithm on the task in this grid**; so the scale depends on the algorithms in the grid. 95% CIs: "
        f"stratified bootstrap (each algorithm's runs resampled within each task), {aggregate.AGGREGATE_REPS} "
        f"replications, NumPy's global RNG seeded with {aggregate.AGGREGATE_SEED} for every estimate. A statistic "
        f"needs the same number of runs on every task; from {min_seeds} seeds per task it gets a CI, below only its "
        "value. A probability of improvement P(A > B) is the chance that a run of A ends above a run of B on a "
        "task (ties count 1/2), averaged over tasks; it needs no normalisation.",
        "",
        "| task | 0: untrained policy (step-0 return, mean over runs) | 1: best mean final return (algorithm) |",
        "| --- | ---: | ---: |",
    ]
    for task in tasks:
        scale = scales[task]
        if isinstance(scale, str):
            lines.append(f"| {task} | n/a | n/a: {scale} |")
        else:
            lines.append(f"| {task} | {scale.zero:.1f} ({scale.zero_runs} runs) | {scale.one:.1f} ({scale.one_algo}) |")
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
    covered = {frozenset(pair) for pair in pairs}
    others = [(a, b) for i, a in enumerate(algos) for b in algos[i + 1 :] if frozenset((a, b)) not in covered]
    lines += ["", "### Probability of improvement on final return", ""]
    if not [*pairs, *others]:
        lines.append(f"One algorithm ({', '.join(algos)}): no pair to compare.")
    else:
        lines += [
            "Every pair of algorithms of the grid, the claims pairs first. The CI is judged against 0.5: wholly above "
            "(A better), wholly below (B better), or containing or touching 0.5 (inconclusive).",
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
            task: [
                r["evaluations"].set_index("timesteps")["mean_return"]
                for r in runs
                if r["env_id"] == task and r["algo"] == algo
            ]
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


def write_report(
    results_dir: str | os.PathLike,
    output_dir: str | os.PathLike | None = None,
    claims: Sequence[tuple[str, str]] = (("meso", "sac"),),
    at: int | None = None,
    thresholds: Sequence[tuple[str, float]] = (),
) -> tuple[Path, list[tuple[Path, list[str]]]]:
    """
    Write ``report.md``, ``summary.csv`` and the figures, each as a new file (a symbolic link in the place of one,
    or of ``figures/``, is replaced, never written through).

    :param results_dir: the folder ``sb3-meso compare`` wrote
    :param output_dir: where to write (default: ``results_dir``)
    :param claims: ``(algorithm, baseline)`` pairs whose claims table to write (a pair without runs gets a line saying so)
    :param at: judge every run at this step of its schedule (default: each cell at the largest step all of its runs
        reached; see :func:`~sb3_meso.experiments.runs.load_runs`)
    :param thresholds: ``(env, return)`` pairs: also judge the steps each run took to that mean return on that task
    :return: the path of ``report.md``, and what was left out (folder, reasons): runs incomplete or damaged, and
        cells whose runs have different settings
    :raises ReportError: ``results_dir`` is not a folder or holds no usable run, or a threshold names a task without
        runs (nothing is written)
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
    if unknown := sorted({env for env, _ in thresholds} - {r["env_id"] for r in runs}):
        raise ReportError(f"--threshold names {', '.join(unknown)}, which has no usable runs in {results_dir}")
    stage = stage_text(runs)
    in_stage = f" ({stage})" if stage else ""
    figures = figures_folder(output_dir)
    # A link in the place of figures/ (now replaced) is the report's own output, not a run the results folder lacks
    incomplete = [(path, problems) for path, problems in incomplete if path != figures]
    table = summarize(runs)
    write_file(output_dir / SUMMARY_FILE, table.to_csv(index=False).encode())
    # A run that did not train is no result of training: the tables mark it, nothing else pools it
    trained = [r for r in runs if not did_not_train(r)]

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        plot_over_training(
            trained,
            "mean_return",
            "mean eval return",
            f"Fig. 4: learning curves (mean over seeds){in_stage}",
            figures / FIGURE_FILES["curves"],
        )
        std_runs = [r for r in trained if r["evaluations"]["policy_std"].notna().any()]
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
    untrained = sorted(f"`{r['algo']}/{r['env_id']}/{r['seed']}`" for r in runs if did_not_train(r))
    n_paused = sum(r.get("status") == "paused" for r in runs)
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
        "Final return: mean over seeds of the deterministic policy's mean return at the last evaluation (at or before "
        "the step each run is read at: its budget, or the stage named above); 95% CI: percentile bootstrap over seeds "
        f"({N_RESAMPLES} resamples, seed {BOOTSTRAP_SEED}), "
        f"from {MIN_SEEDS_FOR_CI} seeds on; with fewer seeds, the range [min, max] of the seeds instead, labelled "
        f"`range`, and no CI; IQM: interquartile mean over seeds, shown from {IQM_MIN_SEEDS} seeds on. Action "
        "smoothness: mean |a_t - a_(t-1)| in env action units (lower is smoother); control reward: episode sum of "
        "`reward_ctrl` (closer to 0 is cheaper; n/a when the env does not report it); both at the last evaluation, "
        "mean over seeds. Trained env steps and gradient steps: as each run's `run.json` records them (\"not "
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
    present = {r["algo"] for r in trained}
    pairs = [(a, b) for a, b in claims if a in present and b in present]
    # A requested pair without runs (a typo, or a grid not finished yet) is named, so its table is not silently absent
    without_runs = [
        f"No claims table for `{a}` vs `{b}`: no finished runs of "
        + " or ".join(f"`{name}`" for name in (a, b) if name not in present)
        + "."
        for a, b in claims
        if (a, b) not in pairs
    ]
    comparison = comparisons(trained)
    if trained:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            lines += aggregate_lines(trained, runs, pairs, comparison, figures, rel)
    if pairs or without_runs:
        lines += claims_lines(trained, pairs, comparison, thresholds) if pairs else ["## The paper's claims", ""]
        for line in without_runs:
            lines += [line, ""]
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
            log = os.path.relpath(run["path"] / "log.txt", output_dir)
            lines.append(f"- `{run['algo']}/{run['env_id']}/{run['seed']}`: {run.get('error', '?')} (log: `{log}`)")
        lines.append("")
    if incomplete:
        lines += ["## Incomplete or damaged runs (left out of every table and figure)", ""]
        lines += [f"- `{os.path.relpath(path, output_dir)}`: {'; '.join(problems)}" for path, problems in incomplete]
        lines.append("")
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
        default=["meso:sac"],
        metavar="ALGO:BASELINE",
        help="pairs whose claims table to write (default: %(default)s); names as in the report, variants included",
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
    pairs = []
    for item in args.claims:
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
        report, incomplete = write_report(args.results_dir, args.output_dir, pairs, args.at, thresholds)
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
