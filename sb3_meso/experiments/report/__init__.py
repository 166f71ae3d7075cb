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

Across tasks (:mod:`~sb3_meso.experiments.report.aggregate`, with rliable): the probability of improvement of every pair of
algorithms, the IQM of normalised final return, performance profiles and sample-efficiency curves. The claims
section judges each claim per task (Welch's test and the exact permutation test) and across tasks, and corrects
the per-task verdicts for their number (Holm); a results folder's ``plan.yml``
(:mod:`~sb3_meso.experiments.report.plan`), fixed before its runs, names the cells it judges, and every other is exploratory.

Figures (PNG, under ``figures/``): learning curves with 95% t-interval bands (Fig. 4), heatmaps of
``|a_t - a_{t-1}|`` of one evaluation episode per algorithm (Fig. 5), policy std (Fig. 6, one row of panels per kind
of policy) and ``Qmin`` (Fig. 7) over training, and the two aggregate figures. ``summary.csv`` holds the table's
numbers unrounded, ``claims.csv`` the claims tables', and ``report.json`` both as JSON
(:mod:`~sb3_meso.experiments.report.data`).

Only verified runs are read (:class:`~sb3_meso.experiments.store.ResultsStore`), and a row pools the seeds of one
configuration only: a cell whose runs record different settings (budget, hyperparameters, package versions) is
left out and listed with the settings that differ. Every file is written anew inside the output folder.

The modules, one job each:

- :mod:`~sb3_meso.experiments.report.runs`: the runs a report reads, pooled into frozen ``Run`` records, each at
  its stage;
- :mod:`~sb3_meso.experiments.report.stats`: per-task statistics (t-intervals, Welch's and the permutation test);
- :mod:`~sb3_meso.experiments.report.aggregate`: across tasks, with rliable (IQM, probability of improvement,
  profiles), and Holm's correction;
- :mod:`~sb3_meso.experiments.report.claims`: the claims, their verdicts and the multiplicity correction, as rows;
- :mod:`~sb3_meso.experiments.report.plan`: a results folder's analysis plan (``plan.yml``);
- :mod:`~sb3_meso.experiments.report.summary`: the tables as data (per task, and across tasks);
- :mod:`~sb3_meso.experiments.report.figures`: the figures, drawn on ``matplotlib.figure.Figure`` (no backend
  switched);
- :mod:`~sb3_meso.experiments.report.markdown`: ``report.md``'s text;
- :mod:`~sb3_meso.experiments.report.data`: the report's numbers as data (``report.json``), read without pandas;
- :mod:`~sb3_meso.experiments.report.build`: :func:`write_report`, which puts them together;
- :mod:`~sb3_meso.experiments.report.cli`: ``sb3-meso report`` (argparse and exit status).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # what __getattr__ loads, for type checkers and the layout tests' scan of the imports
    from sb3_meso.experiments.report.build import CLAIMS_FILE, REPORT_FILE, SUMMARY_FILE, ReportError, write_report
    from sb3_meso.experiments.report.cli import main

# Loaded on first use (PEP 562), so that reading a report's data (``report.data``, the standard library only) does
# not load pandas and matplotlib with the rest of the report
_EXPORTS = {
    "CLAIMS_FILE": "build",
    "REPORT_FILE": "build",
    "SUMMARY_FILE": "build",
    "ReportError": "build",
    "write_report": "build",
    "main": "cli",
}

__all__ = ["CLAIMS_FILE", "REPORT_FILE", "SUMMARY_FILE", "ReportError", "main", "write_report"]


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
