"""
:func:`write_report`: reads a results folder's runs, has the other modules compute and render, and writes
``report.md``, ``summary.csv``, ``claims.csv``, ``report.json`` and the figures. Errors are :class:`ReportError`;
the command line (:mod:`~sb3_meso.experiments.report.cli`) turns them into its exit status.
"""

from __future__ import annotations

import datetime
import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from sb3_meso.experiments.report import markdown
from sb3_meso.experiments.report.claims import (
    CLAIMS,
    CLAIMS_COLUMNS,
    CLAIMS_DATA_COLUMNS,
    claim_names,
    claims_frame,
    comparisons,
    judge_claims,
)
from sb3_meso.experiments.report.data import REPORT_DATA_FILE, ReportData
from sb3_meso.experiments.report.figures import (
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
from sb3_meso.experiments.report.plan import PLAN_FILE, AnalysisPlan, PlanError, read_plan
from sb3_meso.experiments.report.runs import FailedRun, Run, load_runs, stage_text
from sb3_meso.experiments.report.summary import across_tasks, algo_order, other_pairs, summarize
from sb3_meso.files import write_file

REPORT_FILE = "report.md"


SUMMARY_FILE = "summary.csv"


# The claims tables as data, one row per pair, task and claim (written when the report has a claims pair with runs)
CLAIMS_FILE = "claims.csv"


class ReportError(ValueError):
    """The report cannot be written as asked: the results folder is not a folder, holds no usable run, or a
    threshold names a task without runs (nothing is written)."""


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
        reached; see :func:`~sb3_meso.experiments.report.runs.load_runs`)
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
        raise ReportError(f"`threshold` names {', '.join(unknown)}, which has no usable runs in {results_dir}")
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
    lines = markdown.header_lines(results_dir, runs, len(failed), len(incomplete), stage, untrained)
    lines += markdown.task_lines(table, rel)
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
    family_size = len(pairs) * len(CLAIMS) + len(other_pairs(algo_order(list(present)), pairs))
    comparison = comparisons(trained, family_size=max(1, family_size))
    if trained:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            across = across_tasks(trained, pairs, lambda a, b: comparison(a, b, CLAIMS[0]))
            colors = algo_colors(trained)
            plot_profiles(across.matrices, colors, len(across.tasks), figures / FIGURE_FILES["profiles"])
            plot_sample_efficiency(across.curves, colors, len(across.tasks), figures / FIGURE_FILES["sample_efficiency"])
        lines += markdown.across_tasks_lines(across, rel)
    claims_file = output_dir / CLAIMS_FILE
    if pairs or without_runs:
        judged = judge_claims(trained, pairs, comparison, thresholds, plan)
        lines += markdown.claims_lines(judged, plan, plan_problem) if pairs else ["## The paper's claims", ""]
        lines += markdown.no_claims_lines(without_runs)
        missing = pd.DataFrame(
            [{"algo": a, "baseline": b, "verdict": "no claims table", "numbers": why} for a, b, why in without_runs]
        )
        claims_rows = pd.concat([judged.frame(), missing], ignore_index=True).reindex(columns=list(CLAIMS_DATA_COLUMNS))
        write_file(claims_file, claims_rows[list(CLAIMS_COLUMNS)].to_csv(index=False).encode())
    else:
        claims_rows = claims_frame([])
        if claims_file.is_file() or claims_file.is_symlink():
            # No pair asked: an earlier report's claims must not stand beside this report
            claims_file.unlink()
    lines += markdown.figures_lines(rel)
    if not trained:
        # No aggregate section was written: the figures still exist, so that every link of every report resolves
        plot_profiles({}, {}, 0, figures / FIGURE_FILES["profiles"])
        plot_sample_efficiency({}, {}, 0, figures / FIGURE_FILES["sample_efficiency"])
    lines += markdown.left_out_lines(failed, incomplete, output_dir)
    n_paused = sum(r.paused for r in runs)
    data = ReportData(
        summary=tuple(table.to_dict("records")),
        claims=tuple(claims_rows.to_dict("records")),
        runs={"finished": len(runs) - n_paused, "paused": n_paused, "failed": len(failed), "left_out": len(incomplete)},
    )
    write_file(output_dir / REPORT_DATA_FILE, data.to_json())
    report = output_dir / REPORT_FILE
    write_file(report, "\n".join(lines).encode())
    return report, incomplete
