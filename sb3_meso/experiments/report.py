"""
``sb3-meso report RESULTS_DIR``: a Markdown report and the paper's figures from the files ``sb3-meso compare`` wrote.

For each environment, a table with one row per algorithm:

- *final return*: mean over seeds of the last evaluation's ``mean_return`` (after the full budget), with a 95%
  percentile-bootstrap confidence interval over seeds (``scipy.stats.bootstrap``, 10000 resamples, fixed seed) from
  ``MIN_SEEDS_FOR_CI`` seeds on (with fewer, the range of the seeds, labelled as a range), and the interquartile mean
  (``scipy.stats.trim_mean(x, 0.25)``, as rliable computes it) when there are at least ``IQM_MIN_SEEDS`` seeds;
- *action smoothness* and *control reward* of the last evaluation, mean over seeds;
- *wall time* of a run (``run.json``), mean over seeds, and the environment and gradient steps it trained (``run.json``'s
  ``trained_steps`` and ``gradient_steps``; "not recorded" for runs written before they existed). A run that took no
  gradient step is marked "did not train" and kept out of the claims, the aggregates and the figures.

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
import io
import math
import os
import re
import secrets
import sys
import textwrap
import warnings
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.ticker import EngFormatter
from scipy import stats

from sb3_meso.callbacks import ACTION_DIFFS_FILE, EVALUATIONS_FILE
from sb3_meso.experiments import aggregate
from sb3_meso.experiments.store import ResultsStore, StoredRun

IQM_MIN_SEEDS = 5
# Below this many seeds a percentile bootstrap is little more than [min, max]: tables and figures show the range
MIN_SEEDS_FOR_CI = 5
CONFIDENCE_LEVEL = 0.95
N_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0
FIGURES_DIR = "figures"
FEW_POINTS = 25
REPORT_FILE = "report.md"
SUMMARY_FILE = "summary.csv"
FIGURE_FILES = {
    "curves": "fig4_learning_curves.png",
    "std": "fig6_policy_std.png",
    "q": "fig7_q_values.png",
    "profiles": "aggregate_performance_profiles.png",
    "sample_efficiency": "aggregate_sample_efficiency.png",
}
# The columns of evaluations.csv the tables and figures read
REPORTED_COLUMNS = ("timesteps", "mean_return", "action_smoothness", "ctrl_reward", "policy_std", "q_min_mean")


def heatmap_file(env_id: str) -> str:
    """
    :param env_id: an environment id
    :return: the file name of its Fig. 5 heatmap: a plain name in ``figures/`` whatever the id holds (a namespace's
        ``/`` or any other character outside letters, digits, ``.``, ``_`` and ``-`` becomes ``_``)
    """
    return "fig5_action_diffs_" + re.sub(r"[^\w.-]", "_", env_id, flags=re.ASCII) + ".png"


def bootstrap_ci(values: Sequence[float]) -> tuple[float, float]:
    """
    95% percentile-bootstrap confidence interval of the mean.

    :param values: one value per seed
    :return: ``(low, high)``; ``(x, x)`` when all values are equal, NaNs with fewer than 2 values
    """
    x = np.asarray(values, dtype=np.float64)
    if len(x) < 2:
        return math.nan, math.nan
    if np.ptp(x) == 0:
        return float(x[0]), float(x[0])
    result = _bootstrap(x)
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def bootstrap_means(values: Sequence[float]) -> np.ndarray:
    """
    The bootstrap distribution behind :func:`bootstrap_ci`: the same call, seed and resamples.

    :param values: one value per seed (at least 2)
    :return: the ``N_RESAMPLES`` resampled means (all equal to the value when all values are equal)
    """
    x = np.asarray(values, dtype=np.float64)
    if np.ptp(x) == 0:
        return np.full(N_RESAMPLES, x[0])
    return np.asarray(_bootstrap(x).bootstrap_distribution, dtype=np.float64)


def _bootstrap(x: np.ndarray) -> Any:
    """The percentile bootstrap of the mean of ``x`` that the CIs and the p-values share (fixed seed and resamples)."""
    return stats.bootstrap(
        (x,),
        np.mean,
        confidence_level=CONFIDENCE_LEVEL,
        n_resamples=N_RESAMPLES,
        method="percentile",
        rng=np.random.default_rng(BOOTSTRAP_SEED),
    )


def _percentile_interval(means: np.ndarray, confidence: float) -> tuple[float, float]:
    # As scipy.stats.bootstrap computes its percentile interval, so that at CONFIDENCE_LEVEL it is bootstrap_ci's
    alpha = (1 - confidence) / 2
    low, high = stats.quantile(means, np.asarray([alpha, 1 - alpha]))
    return float(low), float(high)


def overlap_p_value(values_a: Sequence[float], values_b: Sequence[float], iterations: int = 50) -> float:
    """
    The p-value of the claims' per-task rule: the smallest level ``alpha`` at which the two ``1 - alpha``
    percentile-bootstrap intervals of the means (from the resamples of :func:`bootstrap_ci`) are disjoint, either way.
    At ``alpha = 0.05`` the test is the plain verdict's, so a cell separates exactly when ``p <= 0.05``; Holm's
    correction (:func:`~sb3_meso.experiments.aggregate.holm_rejections`) compares these p-values with smaller levels.

    :param values_a: one side's values, one per seed (at least 2)
    :param values_b: the other side's
    :param iterations: bisection steps (``alpha`` to within ``2 ** -iterations``)
    :return: ``p`` in ``[0, 1]``: 1 when even the medians of the two bootstrap distributions do not separate, 0 when
        even their full ranges are disjoint
    """
    means_a, means_b = bootstrap_means(values_a), bootstrap_means(values_b)

    def disjoint(confidence: float) -> bool:
        (low_a, high_a), (low_b, high_b) = _percentile_interval(means_a, confidence), _percentile_interval(means_b, confidence)
        return low_a > high_b or low_b > high_a

    # The intervals narrow as the confidence falls: disjoint at c, disjoint at every lower c. Bracket the largest
    # confidence at which they are disjoint, starting from CONFIDENCE_LEVEL itself (exactly the plain verdict's test)
    if disjoint(CONFIDENCE_LEVEL):
        if disjoint(1.0):
            return 0.0
        separated, overlapping = CONFIDENCE_LEVEL, 1.0
    else:
        if not disjoint(0.0):
            return 1.0
        separated, overlapping = 0.0, CONFIDENCE_LEVEL
    for _ in range(iterations):
        middle = (separated + overlapping) / 2
        separated, overlapping = (middle, overlapping) if disjoint(middle) else (separated, middle)
    return 1.0 - separated


def iqm(values: Sequence[float]) -> float:
    """
    Interquartile mean (mean of the middle 50%), NaN below ``IQM_MIN_SEEDS`` values.

    :param values: one value per seed
    :return: the IQM
    """
    x = np.asarray(values, dtype=np.float64)
    return float(stats.trim_mean(x, 0.25)) if len(x) >= IQM_MIN_SEEDS else math.nan


def _nanmean(values: Sequence[float]) -> float:
    x = np.asarray(values, dtype=np.float64)
    return float(np.nanmean(x)) if np.any(~np.isnan(x)) else math.nan


def load_runs(
    results_dir: str | os.PathLike,
    at: int | None = None,
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], list[tuple[Path, list[str]]]]:
    """
    Read every run of a results folder through :class:`~sb3_meso.experiments.store.ResultsStore`, which checks
    each run's place in the layout and each finished or paused run's files against its integrity record and the
    step it reached; keep the cells whose runs share one configuration (:func:`_pool_cells`); and read each run at
    its stage (:func:`_at_stage`).

    :param results_dir: the folder ``sb3-meso compare`` wrote
    :param at: the step to read every run at (its evaluations up to it); default: per cell, the largest step that
        every run of the cell reached (a finished run reached its budget, a paused run the step it paused at)
    :return: the usable finished and paused runs (their ``run.json`` plus ``evaluations`` as a DataFrame up to the
        stage, ``action_diffs`` when present and of that stage, ``stage``, ``reached`` and ``path``), the failed runs
        (their ``run.json`` and ``path``), and what was left out (its folder and why): runs incomplete or damaged,
        cells whose runs have different settings, and runs that stopped before ``at``
    """
    finished, failed, incomplete = [], [], []
    for stored in ResultsStore(results_dir).runs():
        if stored.problems or stored.info is None:
            incomplete.append((stored.path, stored.problems))
            continue
        if not (stored.ok or stored.paused):
            failed.append({**stored.info, "path": stored.path})
            continue
        # A variant (e.g. meso-pathwise) goes by its own name; "zoo_algo" keeps the algorithm it runs
        info = {**stored.info, "path": stored.path, "zoo_algo": stored.info["algo"], "reached": stored.reached}
        info["algo"] = stored.info.get("variant") or stored.info["algo"]
        try:
            info["evaluations"] = _read_numbers(stored.path / EVALUATIONS_FILE, REPORTED_COLUMNS)
            diffs_file = stored.path / ACTION_DIFFS_FILE
            diffs = _read_numbers(diffs_file, ("timesteps",)) if diffs_file.is_file() else None
            # A header without rows records no episode: the heatmap says so, as for a run without the file
            info["action_diffs"] = diffs if diffs is not None and len(diffs) else None
        except (OSError, ValueError, pd.errors.ParserError) as error:
            incomplete.append((stored.path, [f"cannot be read: {type(error).__name__}: {error}"]))
            continue
        if stored.ok:
            # A run that trained past its budget (a rollout longer than the rest) is read whole
            info["reached"] = max(info["reached"], int(info["evaluations"]["timesteps"].max()))
        finished.append((info, stored))
    pooled, mixed = _pool_cells(finished)
    staged, short = _at_stage(pooled, at)
    return staged, failed, incomplete + mixed + short


def _at_stage(runs: Sequence[dict[str, Any]], at: int | None) -> tuple[list[dict[str, Any]], list[tuple[Path, list[str]]]]:
    """
    The runs read at their stage: ``at``, or by default each cell's largest step that all of its runs reached;
    each run's evaluations after it dropped, and its action differences kept only if they are of an evaluation
    at or before it (the file holds the latest evaluation's only). A run that reached less than ``at`` is left out.

    :return: the runs at their stage (``stage`` set), and those left out (folder, why)
    """
    cell_stage: dict[tuple[str, str], int] = {}
    for run in runs:
        cell = (run["env_id"], run["algo"])
        cell_stage[cell] = min(cell_stage.get(cell, run["reached"]), run["reached"])
    staged, short = [], []
    for run in runs:
        stage = at if at is not None else cell_stage[(run["env_id"], run["algo"])]
        if run["reached"] < stage:
            state = "paused" if run.get("status") == "paused" else "finished"
            short.append((run["path"], [f"{state} at step {run['reached']}, before the stage {stage} (--at)"]))
            continue
        evaluations = run["evaluations"]
        diffs = run["action_diffs"]
        staged.append(
            {
                **run,
                "stage": stage,
                "evaluations": evaluations[evaluations["timesteps"] <= stage].reset_index(drop=True),
                "action_diffs": diffs if diffs is not None and diffs["timesteps"].max() <= stage else None,
            }
        )
    return staged, short


def stage_text(runs: Sequence[dict[str, Any]]) -> str:
    """
    Where the runs are read in their schedules: ``at 200000 of 1000000 steps (20% of each run's schedule)``, or, when
    cells differ, each stage and budget; empty when every run is read at its whole budget.
    """
    stages = sorted({(int(r["stage"]), int(r["n_timesteps"])) for r in runs})
    if all(stage >= budget for stage, budget in stages):
        return ""
    if len(stages) == 1:
        ((stage, budget),) = stages
        return f"at {stage} of {budget} steps ({stage / budget:.0%} of each run's schedule)"
    return "at " + ", ".join(f"{stage} of {budget}" for stage, budget in stages) + " steps of the runs' schedules"


def _read_numbers(path: Path, columns: Sequence[str]) -> pd.DataFrame:
    """
    A CSV file of a run, with ``columns`` checked to be there and to hold numbers.

    :raises ValueError: naming the file and the columns that are not
    """
    table = pd.read_csv(path)
    bad = [name for name in columns if name not in table or not pd.api.types.is_numeric_dtype(table[name])]
    if bad:
        raise ValueError(f"{path.name}: column(s) {', '.join(bad)} missing or not numbers")
    return table


def _pool_cells(
    runs: Sequence[tuple[dict[str, Any], StoredRun]],
) -> tuple[list[dict[str, Any]], list[tuple[Path, list[str]]]]:
    """
    The runs whose cell (environment and algorithm or variant) holds one configuration, and the cells that mix
    several: the runs of such a cell are not averaged into one row (nothing says which configuration is the cell's),
    but left out, listed with each setting that differs and which seeds have which value.

    :param runs: the usable finished runs (as :func:`load_runs` returns them) with their stored run
    :return: the runs of one-configuration cells, in the given order, and the mixed cells (folder, why)
    """
    cells: dict[tuple[str, str], list[tuple[dict[str, Any], dict[str, str]]]] = defaultdict(list)
    for info, stored in runs:
        cells[(info["env_id"], info["algo"])].append((info, stored.settings))
    mixed, refused = [], set()
    for cell, group in cells.items():
        keys = sorted(set().union(*(settings for _, settings in group)))
        differing = [key for key in keys if len({settings.get(key) for _, settings in group}) > 1]
        if not differing:
            continue
        refused.add(cell)
        details = []
        for key in differing:
            seeds: dict[str | None, list[str]] = defaultdict(list)
            for info, settings in sorted(group, key=lambda run: run[0]["seed"]):
                seeds[settings.get(key)].append(str(info["seed"]))
            values = [
                f"{(value or '(not recorded)')[:60]} (seed{'s' * (len(s) > 1)} {' '.join(s)})" for value, s in seeds.items()
            ]
            details.append(f"{key}: {', '.join(values)}")
        reason = f"{len(group)} runs with different settings, not pooled into one row: {'; '.join(details)}"
        mixed.append((group[0][0]["path"].parent, [reason]))
    return [info for info, _ in runs if (info["env_id"], info["algo"]) not in refused], mixed


def _algo_order(algos: Sequence[str]) -> list[str]:
    unique = sorted(set(algos))
    return sorted(unique, key=lambda a: (a != "meso", a != "sac", a))


def _is_count(value: Any) -> bool:
    """Whether a ``run.json`` value is a count (a whole number >= 0; not a bool, which JSON keeps apart)."""
    return (
        isinstance(value, int | float)
        and not isinstance(value, bool)
        and math.isfinite(value)
        and value >= 0
        and value == int(value)
    )


def did_not_train(run: dict[str, Any]) -> bool:
    """
    Whether ``run`` recorded that it took no gradient step (``gradient_steps`` 0 in its ``run.json``): its last
    evaluation is an untrained policy's, not a result of training. Runs that do not record it are not judged so.
    """
    return _is_count(run.get("gradient_steps")) and run["gradient_steps"] == 0


def steps_text(runs: Sequence[dict[str, Any]], key: str) -> str:
    """
    What a cell's runs record under ``key`` (``trained_steps`` or ``gradient_steps``), for the table.

    :param runs: the runs of one cell
    :param key: the ``run.json`` key
    :return: the count (``low-high`` when the seeds differ), "not recorded" when no run records it, and the seeds
        that do not when only some do
    """
    counts = [int(r[key]) for r in runs if _is_count(r.get(key))]
    missing = [str(r["seed"]) for r in runs if not _is_count(r.get(key))]
    if not counts:
        return "not recorded"
    text = str(min(counts)) if min(counts) == max(counts) else f"{min(counts)}-{max(counts)}"
    return text + (f" (not recorded for seed{'s' * (len(missing) > 1)} {' '.join(missing)})" if missing else "")


def summarize(runs: Sequence[dict[str, Any]]) -> pd.DataFrame:
    """
    The report's table: one row per (env, algo), and a row of its own for the runs of a cell that did not train
    (:func:`did_not_train`).

    :param runs: finished runs from :func:`load_runs`
    :return: columns ``env, algo, n_seeds, seeds, timesteps, schedule`` (the runs' budget, which their schedules
        follow), ``final_return_mean, ci_low, ci_high, iqm,
        action_smoothness, ctrl_reward, wall_time_s, final_return_min, final_return_max, trained_steps,
        gradient_steps, did_not_train`` (``ci_low``/``ci_high``: the bootstrap CI whatever the number of seeds; the
        Markdown table shows the range instead below ``MIN_SEEDS_FOR_CI`` seeds)
    """
    rows = []
    for env in sorted({r["env_id"] for r in runs}):
        env_runs = [r for r in runs if r["env_id"] == env]
        for algo in _algo_order([r["algo"] for r in env_runs]):
            cell = sorted((r for r in env_runs if r["algo"] == algo), key=lambda r: r["seed"])
            for untrained in (False, True):
                group = [r for r in cell if did_not_train(r) == untrained]
                if group:
                    rows.append({"env": env, "algo": algo, **_row_numbers(group), "did_not_train": untrained})
    return pd.DataFrame(rows)


def _row_numbers(group: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The numbers of one row of :func:`summarize`, over the runs ``group``."""
    finals = [r["evaluations"].iloc[-1] for r in group]
    returns = [float(f["mean_return"]) for f in finals]
    low, high = bootstrap_ci(returns)
    return {
        "n_seeds": len(group),
        "seeds": " ".join(str(r["seed"]) for r in group),
        "timesteps": int(max(f["timesteps"] for f in finals)),
        "schedule": int(max(r["n_timesteps"] for r in group)),
        "final_return_mean": float(np.mean(returns)),
        "ci_low": low,
        "ci_high": high,
        "iqm": iqm(returns),
        "action_smoothness": _nanmean([f["action_smoothness"] for f in finals]),
        "ctrl_reward": _nanmean([f["ctrl_reward"] for f in finals]),
        "wall_time_s": float(np.mean([r["wall_time_s"] for r in group])),
        "final_return_min": float(np.min(returns)),
        "final_return_max": float(np.max(returns)),
        "trained_steps": steps_text(group, "trained_steps"),
        "gradient_steps": steps_text(group, "gradient_steps"),
    }


def _num(value: float, fmt: str) -> str:
    return "n/a" if value is None or math.isnan(value) else format(value, fmt)


def spread_text(values: Sequence[float], fmt: str) -> str:
    """
    The spread shown beside a mean over seeds: its 95% bootstrap CI ``[low, high]`` from ``MIN_SEEDS_FOR_CI`` seeds
    on, the range ``range [min, max]`` below (where a percentile bootstrap is little more than the range).

    :param values: one value per seed
    :param fmt: the numbers' format
    :return: the text
    """
    x = np.asarray(values, dtype=np.float64)
    if len(x) < MIN_SEEDS_FOR_CI:
        return f"range [{_num(float(np.min(x)), fmt)}, {_num(float(np.max(x)), fmt)}]" if len(x) else "n/a"
    low, high = bootstrap_ci(x)
    return f"[{_num(low, fmt)}, {_num(high, fmt)}]"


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
    Claim("return at least the baseline's (Fig. 4)", "final_return", higher=True),
    Claim("consecutive actions smoother (Fig. 5: lower mean abs(a_t - a_(t-1)))", "action_smoothness", higher=False),
    Claim("control cost lower (Table II: `reward_ctrl` closer to 0)", "ctrl_reward", higher=True),
    Claim("policy std above the baseline's (Fig. 6)", "policy_std", higher=True),
    Claim(
        "Q estimates less spiky (Fig. 7: lower std of the changes of Qmin between evaluations)", "q_spikiness", higher=False
    ),
    Claim(
        "Q estimates less spiky relative to their level (Fig. 7: the same std over the mean abs(Qmin) of the evaluations)",
        "q_spikiness_relative",
        higher=False,
    ),
)
CLAIM_MIN_SEEDS = 5


def threshold_claim(threshold: float) -> Claim:
    """The claim that A reaches a mean evaluation return of ``threshold`` in fewer steps than B (the paper's Humanoid)."""
    return Claim(f"steps to a return of {threshold:g} fewer", f"steps_to_{threshold:g}", higher=False)


def steps_to_threshold(run: dict[str, Any], threshold: float) -> tuple[float, bool]:
    """
    The first evaluation step at which a run's mean return is at or above ``threshold``, and whether it is censored:
    a run that never reached it (by its stage) counts at the evaluation after its last one (``eval_freq`` later),
    the earliest step it could still reach it at, so that it ranks after every run that reached it by then.

    :return: the step, and ``True`` when the run did not reach the threshold
    """
    evaluations = run["evaluations"]
    reached = evaluations.loc[evaluations["mean_return"] >= threshold, "timesteps"]
    if len(reached):
        return float(reached.iloc[0]), False
    timesteps = evaluations["timesteps"]
    # The run's evaluation interval (hand-made folders may not record it: then the last one's spacing)
    interval = run.get("eval_freq") or (timesteps.iloc[-1] - timesteps.iloc[-2] if len(timesteps) > 1 else 1)
    return float(timesteps.iloc[-1] + interval), True


def seed_measures(run: dict[str, Any], thresholds: Sequence[float] = ()) -> dict[str, float]:
    """
    One run's value of each claim's measure: the last evaluation's return, action smoothness, control reward and
    policy std, and the Q spikiness, the standard deviation of the changes of the replay batch's mean ``Qmin``
    from one evaluation to the next over training (a spike is a large jump; a steady rise is not), absolute and
    relative to the Q level (divided by the mean ``|Qmin|`` over the same evaluations: a swing of 10 is large at a Q
    of 20 and small at a Q of 2000); and the steps to each return threshold given (:func:`steps_to_threshold`).
    """
    evaluations = run["evaluations"]
    final = evaluations.iloc[-1]
    q_values = evaluations["q_min_mean"].dropna().to_numpy(dtype=np.float64)
    q_changes = np.diff(q_values)
    spikiness = float(np.std(q_changes)) if len(q_changes) >= 2 else math.nan
    q_level = float(np.mean(np.abs(q_values))) if len(q_values) else math.nan
    return {
        "final_return": float(final["mean_return"]),
        "action_smoothness": float(final["action_smoothness"]),
        "ctrl_reward": float(final["ctrl_reward"]),
        "policy_std": float(final["policy_std"]),
        "q_spikiness": spikiness,
        "q_spikiness_relative": spikiness / q_level if q_level > 0 else math.nan,
        **{threshold_claim(t).measure: steps_to_threshold(run, t)[0] for t in thresholds},
    }


def claim_verdict(values_a: Sequence[float], values_b: Sequence[float], higher: bool) -> tuple[str, str]:
    """
    ``holds`` (95% bootstrap CIs over seeds separate in the claimed direction), ``contradicted`` (they separate the
    other way) or ``inconclusive`` (they overlap); ``too few seeds for a verdict`` below ``CLAIM_MIN_SEEDS`` seeds
    on either side (that side's numbers then show its range, not a CI), ``n/a`` when a measure is missing.

    :return: the verdict and the numbers behind it
    """
    a = [v for v in values_a if not math.isnan(v)]
    b = [v for v in values_b if not math.isnan(v)]
    if not a or not b:
        return "n/a", "not measured"
    numbers = (
        f"{np.mean(a):.4g} {spread_text(a, '.4g')} vs {np.mean(b):.4g} {spread_text(b, '.4g')} ({len(a)} vs {len(b)} seeds)"
    )
    if min(len(a), len(b)) < CLAIM_MIN_SEEDS:
        return "too few seeds for a verdict", numbers
    (low_a, high_a), (low_b, high_b) = bootstrap_ci(a), bootstrap_ci(b)
    if low_a > high_b:
        return ("holds" if higher else "contradicted"), numbers
    if high_a < low_b:
        return ("contradicted" if higher else "holds"), numbers
    return "inconclusive", numbers


JUDGED = ("holds", "contradicted", "inconclusive")


@dataclass
class ClaimRow:
    """
    One row of a claims table.

    :param task: the task column (a task and its steps, or the aggregate's tasks)
    :param claim: the claim
    :param verdict: the plain verdict
    :param numbers: the numbers behind it, or why there are none
    :param p_value: a per-task cell's :func:`overlap_p_value` (NaN for a cell without a verdict and for aggregates)
    :param holm: the Holm-corrected verdict, filled in once the whole family is known
    """

    task: str
    claim: Claim
    verdict: str
    numbers: str
    p_value: float = math.nan
    holm: str = "-"

    @property
    def judged(self) -> bool:
        """Whether the row is one of the per-task cells with a verdict, which Holm's correction covers."""
        return not math.isnan(self.p_value)


def claim_rows(
    runs: Sequence[dict[str, Any]],
    algo: str,
    baseline: str,
    comparison: Any,
    thresholds: Sequence[tuple[str, float]] = (),
) -> tuple[list[ClaimRow], list[ClaimRow]]:
    """
    The claims of ``algo`` against ``baseline``: one row per task and claim, and one per claim across tasks.

    :param runs: the finished (or paused) runs that trained, at their stage
    :param comparison: ``comparison(algo, baseline, claim)``: the claim's :class:`~sb3_meso.experiments.aggregate.Comparison`
        across every task of ``runs``
    :param thresholds: ``(env, return)`` pairs: on that task, also the claim that ``algo`` reaches the return in
        fewer steps (:func:`steps_to_threshold`; per task only)
    :return: the per-task rows and the aggregate rows
    """
    rows = []
    envs = sorted({r["env_id"] for r in runs})
    for env in envs:
        env_runs = [r for r in runs if r["env_id"] == env]
        env_thresholds = [t for name, t in thresholds if name == env]
        cells = {
            name: sorted((r for r in env_runs if r["algo"] == name), key=lambda r: r["seed"]) for name in (algo, baseline)
        }
        group = {name: [seed_measures(r, env_thresholds) for r in cell] for name, cell in cells.items()}
        if not group[algo] or not group[baseline]:
            rows.append(
                ClaimRow(env, Claim("(all)", "", True), "n/a", f"no finished runs of {algo if not group[algo] else baseline}")
            )
            continue
        pair_runs = [*cells[algo], *cells[baseline]]
        stage = stage_text(pair_runs)
        steps = stage or f"{max(int(r['evaluations']['timesteps'].iloc[-1]) for r in pair_runs)} steps"
        judged: list[tuple[Claim, float | None]] = [(claim, None) for claim in CLAIMS]
        judged += [(threshold_claim(t), t) for t in env_thresholds]
        for claim, threshold in judged:
            values = {name: [m[claim.measure] for m in measures] for name, measures in group.items()}
            verdict, numbers = claim_verdict(values[algo], values[baseline], claim.higher)
            if threshold is not None:
                censored = {name: sum(steps_to_threshold(r, threshold)[1] for r in cell) for name, cell in cells.items()}
                numbers += (
                    f"; not reached by {censored[algo]} of {len(cells[algo])} vs {censored[baseline]} of "
                    f"{len(cells[baseline])} seeds (counted at their next evaluation)"
                )
            p_value = math.nan
            if verdict in JUDGED:
                p_value = overlap_p_value(*([v for v in values[name] if not math.isnan(v)] for name in (algo, baseline)))
            rows.append(ClaimRow(f"{env} ({steps})", claim, verdict, numbers, p_value))
    totals = [
        ClaimRow(f"across {len(envs)} task{'s' * (len(envs) > 1)}", claim, result.verdict, result.text)
        for claim in CLAIMS
        for result in [comparison(algo, baseline, claim)]
    ]
    return rows, totals


def p_value_text(p_value: float) -> str:
    """A p-value for the table (below the bootstrap's resolution, ``1 / N_RESAMPLES``, as a bound)."""
    if math.isnan(p_value):
        return "-"
    return f"< {1 / N_RESAMPLES:g}" if p_value < 1 / N_RESAMPLES else f"{p_value:.2g}"


def claims_table(rows: Sequence[ClaimRow], totals: Sequence[ClaimRow], algo: str, baseline: str) -> list[str]:
    """The claims section's Markdown lines for ``algo`` against ``baseline``: per task and claim, then across tasks."""
    lines = [
        f"### {algo} vs {baseline}",
        "",
        f"| task | claim | verdict | Holm-corrected verdict | mean [95% CI] (range below {CLAIM_MIN_SEEDS} seeds), {algo} vs "
        f"{baseline}; across tasks: probability of improvement [95% CI] | p |",
        "| --- | --- | --- | --- | --- | ---: |",
    ]
    for row in [*rows, *totals]:
        lines.append(
            f"| {row.task} | {row.claim.text} | **{row.verdict}** | {row.holm} | {row.numbers} | {p_value_text(row.p_value)} |"
        )
    return [*lines, ""]


def markdown_table(table: pd.DataFrame) -> str:
    """
    :param table: the rows of one env from :func:`summarize`
    :return: the Markdown table
    """
    lines = [
        f"| algorithm | seeds | steps | final return (mean) | 95% CI (range below {MIN_SEEDS_FOR_CI} seeds) | IQM "
        "| action smoothness | control reward | wall time / run (s) | trained env steps | gradient steps |",
        "| --- | ---: | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for row in table.itertuples():
        if row.n_seeds < MIN_SEEDS_FOR_CI:
            spread = f"range [{row.final_return_min:.1f}, {row.final_return_max:.1f}]"
        else:
            spread = "n/a" if math.isnan(row.ci_low) else f"[{row.ci_low:.1f}, {row.ci_high:.1f}]"
        name = f"{row.algo} (**did not train**)" if row.did_not_train else row.algo
        lines.append(
            f"| {name} | {row.n_seeds} | {row.timesteps} | {row.final_return_mean:.1f} | {spread} | {_num(row.iqm, '.1f')} "
            f"| {_num(row.action_smoothness, '.4f')} | {_num(row.ctrl_reward, '.4f')} | {row.wall_time_s:.0f} "
            f"| {row.trained_steps} | {row.gradient_steps} |"
        )
    return "\n".join(lines)


def _curves(runs: Sequence[dict[str, Any]], column: str) -> dict[tuple[str, str], pd.DataFrame]:
    """
    ``{(env, algo): DataFrame(timesteps, mean, low, high)}`` of ``column`` over seeds, at timesteps all seeds have:
    the band is the 95% bootstrap CI where ``MIN_SEEDS_FOR_CI`` seeds or more have a value, their range below.
    """
    result = {}
    for env, algo in sorted({(r["env_id"], r["algo"]) for r in runs}):
        group = [r for r in runs if r["env_id"] == env and r["algo"] == algo]
        wide = pd.concat(
            [r["evaluations"].set_index("timesteps")[column].rename(r["seed"]) for r in group], axis=1, join="inner"
        )
        wide = wide.dropna(how="all")
        if wide.empty:
            continue
        rows = []
        for t, values in wide.iterrows():
            x = values.dropna().to_numpy()
            low, high = bootstrap_ci(x) if len(x) >= MIN_SEEDS_FOR_CI else (float(np.min(x)), float(np.max(x)))
            rows.append({"timesteps": t, "mean": float(np.mean(x)), "low": low, "high": high})
        result[(env, algo)] = pd.DataFrame(rows)
    return result


def _seed_counts(runs: Sequence[dict[str, Any]]) -> dict[tuple[str, str], int]:
    """The number of runs of each ``(env, algo)`` cell."""
    counts: dict[tuple[str, str], int] = defaultdict(int)
    for run in runs:
        counts[(run["env_id"], run["algo"])] += 1
    return dict(counts)


def band_note(seed_counts: Sequence[int]) -> str:
    """
    What the bands of a figure over cells with these numbers of seeds are, for its title.

    :param seed_counts: one number of seeds per cell drawn
    :return: the band's description: a 95% bootstrap CI only where every cell has ``MIN_SEEDS_FOR_CI`` seeds
    """
    few = [n for n in seed_counts if n < MIN_SEEDS_FOR_CI]
    if not few:
        return "band: 95% bootstrap CI over seeds"
    if len(few) == len(seed_counts):
        return f"band: range of the seeds (min to max; below {MIN_SEEDS_FOR_CI} seeds, no CI)"
    return f"band: 95% bootstrap CI over seeds, or the range (min to max) for a curve of fewer than {MIN_SEEDS_FOR_CI} seeds"


# Policies whose "std" is the same quantity: the std of a diagonal Gaussian before a tanh squashing (SB3's
# SquashedDiagGaussianDistribution, whose std depends on the state). PPO, A2C and TRPO sample an unsquashed
# Gaussian in action units (by default with one learned std per action dimension, the same in every state): a std
# of 0.5 there is not a std of 0.5 here. Any other algorithm gets a row of its own: nothing says what its std means.
POLICY_FAMILIES = (
    ("squashed Gaussian (std before tanh)", frozenset({"meso", "meso_tqc", "meso_crossq", "sac", "tqc", "crossq"})),
    ("unsquashed Gaussian (std in action units)", frozenset({"ppo", "a2c", "trpo"})),
)


def policy_families(runs: Sequence[dict[str, Any]]) -> list[tuple[str, list[str]]]:
    """
    The rows of the policy-std figure: each kind of policy whose std means one thing, with its algorithms (a
    variant goes with the algorithm it runs, ``zoo_algo``), in :data:`POLICY_FAMILIES` order, then any other
    algorithm alone.

    :param runs: the runs drawn (those with a policy std)
    :return: ``(label, algorithms)`` per row
    """
    zoo_algo = {r["algo"]: r.get("zoo_algo", r["algo"]) for r in runs}
    rows = []
    for label, members in POLICY_FAMILIES:
        algos = _algo_order([a for a, base in zoo_algo.items() if base in members])
        if algos:
            rows.append((label, algos))
    known = set().union(*(members for _, members in POLICY_FAMILIES))
    rows += [
        (f"{algo}: a policy of its own kind", [algo])
        for algo in _algo_order([a for a, b in zoo_algo.items() if b not in known])
    ]
    return rows


def _colors(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One colour per algorithm, the same in every figure."""
    palette = plt.get_cmap("tab10").colors
    return {algo: palette[i % len(palette)] for i, algo in enumerate(_algo_order([r["algo"] for r in runs]))}


def _write_file(path: Path, data: bytes) -> None:
    """
    Write ``path`` anew: into a temporary file beside it, then renamed over it. A symbolic link in its place is so
    replaced, not followed (a crafted results folder cannot make the report overwrite a file elsewhere), and no
    reader ever sees half a file.

    :param path: the file
    :param data: its content
    """
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    # O_EXCL: the temporary name is created here, never an existing file or a link planted under that name
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as file:
            file.write(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _save_figure(fig: Any, path: Path) -> None:
    """Write ``fig`` as a PNG file (through :func:`_write_file`) and close it."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    _write_file(path, buffer.getvalue())


def _figures_folder(output_dir: Path) -> Path:
    """
    ``output_dir/figures``, created. A symbolic link in its place is removed first (its target is not touched):
    writing through it would write outside the output folder.
    """
    figures = output_dir / FIGURES_DIR
    if figures.is_symlink():
        figures.unlink()
    figures.mkdir(parents=True, exist_ok=True)
    return figures


def _plot_over_training(
    runs: Sequence[dict[str, Any]],
    column: str,
    ylabel: str,
    title: str,
    path: Path,
    rows: Sequence[tuple[str, Sequence[str]]] | None = None,
) -> None:
    """
    ``column`` over training, one panel per environment: mean over seeds and its band (:func:`_curves`). The title
    gets the band's description (:func:`band_note`), and a curve of fewer than ``MIN_SEEDS_FOR_CI`` seeds says so in
    its legend.

    :param rows: one row of panels per ``(label, algorithms)`` (default: one row, every algorithm)
    """
    envs = sorted({r["env_id"] for r in runs})
    colors = _colors(runs)
    curves = _curves(runs, column)
    counts = _seed_counts(runs)
    rows = rows if rows else [("", _algo_order([r["algo"] for r in runs]))]
    n_cols = max(1, len(envs))
    fig, axes = plt.subplots(len(rows), n_cols, figsize=(5 * n_cols, 3.8 * len(rows)), squeeze=False)
    for (label, members), axes_row in zip(rows, axes, strict=True):
        for ax, env in zip(axes_row, envs, strict=False):
            algos = _algo_order([a for e, a in curves if e == env and a in members])
            for algo in algos:
                curve = curves[(env, algo)]
                n = counts[(env, algo)]
                name = f"{algo} ({n} seed{'s' * (n > 1)}: range)" if n < MIN_SEEDS_FOR_CI else algo
                # Markers where a curve has few points, so that a short grid's curves stay visible
                marker = "o" if len(curve) <= FEW_POINTS else None
                ax.plot(curve["timesteps"], curve["mean"], label=name, color=colors[algo], marker=marker, markersize=4)
                if curve["low"].notna().any():
                    ax.fill_between(curve["timesteps"], curve["low"], curve["high"], color=colors[algo], alpha=0.2)
            if not algos:
                ax.text(0.5, 0.5, "no data for this metric", ha="center", va="center", transform=ax.transAxes)
            else:
                ax.legend(fontsize="small")
            ax.set_title(f"{env}: {label}" if label else env, fontsize=10 if label else None)
            ax.set_xlabel("environment steps")
            # "20 k", not "20000": full step counts run into each other on a narrow panel
            ax.xaxis.set_major_formatter(EngFormatter())
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3)
    drawn = [counts[cell] for cell in curves if any(cell[1] in members for _, members in rows)]
    # Wrapped to the figure's width (about 11 characters per inch): a long title is cut at both edges, not shrunk
    fig.suptitle(textwrap.fill(f"{title}; {band_note(drawn)}" if drawn else title, width=55 * n_cols))
    fig.tight_layout()
    _save_figure(fig, path)


def _plot_heatmap(runs: Sequence[dict[str, Any]], env: str, path: Path) -> None:
    group = [r for r in runs if r["env_id"] == env and r["action_diffs"] is not None]
    algos = _algo_order([r["algo"] for r in group])
    panels = []
    for algo in algos:
        run = min((r for r in group if r["algo"] == algo), key=lambda r: r["seed"])
        diffs = run["action_diffs"]
        panels.append((algo, run, diffs[[c for c in diffs.columns if c.startswith("d_")]].to_numpy().T))
    vmax = max((float(np.max(p)) for _, _, p in panels if p.size), default=1.0) or 1.0
    fig, axes = plt.subplots(max(1, len(panels)), 1, figsize=(9, 1.2 + 1.4 * max(1, len(panels))), squeeze=False, sharex=True)
    image = None
    for ax, (algo, run, data) in zip(axes[:, 0], panels, strict=False):
        if data.size:
            # column j holds |a_(j+1) - a_j|: episode steps t = 1 .. T-1 on the x axis
            extent = (0.5, data.shape[1] + 0.5, data.shape[0] - 0.5, -0.5)
            image = ax.imshow(data, aspect="auto", interpolation="nearest", cmap="viridis", vmin=0.0, vmax=vmax, extent=extent)
        ax.set_ylabel(f"{algo}\naction dim")
        ax.set_yticks(range(data.shape[0]))
        smooth = float(data.mean()) if data.size else math.nan
        ax.set_title(
            f"{algo}, seed {run['seed']}, step {int(run['action_diffs']['timesteps'].iloc[0])}: mean {smooth:.4f}", fontsize=9
        )
    if not panels:
        axes[0, 0].text(0.5, 0.5, "no action differences recorded", ha="center", va="center")
    axes[-1, 0].set_xlabel("episode step t")
    fig.suptitle(f"{env}: |a_t - a_(t-1)| in one deterministic evaluation episode")
    fig.tight_layout()
    if image is not None:
        fig.colorbar(image, ax=axes[:, 0].tolist(), shrink=0.9, label="|a_t - a_(t-1)|")
    _save_figure(fig, path)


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


def _comparisons(runs: Sequence[dict[str, Any]]) -> Any:
    """
    ``comparison(algo, baseline, claim)``: the claim's probability of improvement across every task of ``runs``
    (:func:`~sb3_meso.experiments.aggregate.compare`), each computed once (the claims table and the table of pairs
    share the return's).
    """
    tasks = sorted({r["env_id"] for r in runs})
    measures: dict[tuple[str, str], list[dict[str, float]]] = defaultdict(list)
    for run in sorted(runs, key=lambda r: r["seed"]):
        measures[(run["env_id"], run["algo"])].append(seed_measures(run))
    cache: dict[tuple[str, str, str, bool], aggregate.Comparison] = {}

    def comparison(algo: str, baseline: str, claim: Claim) -> aggregate.Comparison:
        key = (algo, baseline, claim.measure, claim.higher)
        if key not in cache:
            values = {
                name: {task: [m[claim.measure] for m in measures.get((task, name), [])] for task in tasks}
                for name in (algo, baseline)
            }
            cache[key] = aggregate.compare(values[algo], values[baseline], tasks, (algo, baseline), claim.higher)
        return cache[key]

    return comparison


def _aggregate_band_note(seeds_per_task: Sequence[int]) -> str:
    """The bands of an aggregate figure, for its title (a band only from ``AGGREGATE_MIN_SEEDS`` seeds per task)."""
    few = [n for n in seeds_per_task if n < aggregate.AGGREGATE_MIN_SEEDS]
    if not few:
        return "band: 95% stratified-bootstrap CI"
    if len(few) == len(seeds_per_task):
        return f"no band: below {aggregate.AGGREGATE_MIN_SEEDS} seeds per task"
    return f"band: 95% stratified-bootstrap CI, none for fewer than {aggregate.AGGREGATE_MIN_SEEDS} seeds per task"


# Characters of a title line in a 7.5-inch aggregate figure at 10 points
AGGREGATE_TITLE_WIDTH = 90


def _plot_profiles(matrices: dict[str, np.ndarray], colors: dict[str, Any], n_tasks: int, path: Path) -> None:
    """Performance profiles of the normalised final returns (``matrices``: runs x tasks per algorithm), with rliable."""
    _, _, plot_utils = aggregate.rliable_modules()
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    if matrices:
        scores = np.concatenate([m.ravel() for m in matrices.values()])
        # From below the worst run (or 0) to above the best (or 1): every run's score lies on the axis
        thresholds = np.linspace(min(0.0, float(scores.min())), max(1.0, float(scores.max())), aggregate.PROFILE_THRESHOLDS)
        profiles, bands, label_colors = {}, {}, {}
        for algo, matrix in matrices.items():
            n = matrix.shape[0]
            with_ci = n >= aggregate.AGGREGATE_MIN_SEEDS
            label = algo if with_ci else f"{algo} ({n} seed{'s' * (n > 1)} per task: no band)"
            profiles[label], band = aggregate.performance_profile(matrix, thresholds, with_ci=with_ci)
            label_colors[label] = colors[algo]
            if band is not None:
                bands[label] = band
        plot_utils.plot_performance_profiles(
            profiles,
            thresholds,
            performance_profile_cis=bands,
            colors=label_colors,
            ax=ax,
            xlabel="normalised final return (tau)",
            ylabel="fraction of runs with score > tau",
            labelsize="medium",
            ticklabelsize="small",
        )
        ax.legend(fontsize="small")
        note = _aggregate_band_note([m.shape[0] for m in matrices.values()])
    else:
        note = _mark_no_data(ax)
    _finish_aggregate_figure(fig, ax, f"Performance profiles over {_tasks(n_tasks)}, all runs pooled ({note})", path)


def _mark_no_data(ax: Any) -> str:
    """Say on an aggregate figure's axes that it has nothing to draw; return the title's note."""
    ax.text(0.5, 0.5, "no algorithm with runs on every task", ha="center", va="center", transform=ax.transAxes)
    return "no data"


def _tasks(n_tasks: int) -> str:
    return f"{n_tasks} task{'s' * (n_tasks > 1)}"


def _finish_aggregate_figure(fig: Any, ax: Any, title: str, path: Path) -> None:
    ax.set_title(textwrap.fill(title, width=AGGREGATE_TITLE_WIDTH), fontsize=10)
    fig.tight_layout()
    _save_figure(fig, path)


def _plot_sample_efficiency(
    curves: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]],
    colors: dict[str, Any],
    n_tasks: int,
    path: Path,
) -> None:
    """The IQM of the normalised return over training (``curves``: steps, IQM, band, seeds per task), with rliable."""
    _, _, plot_utils = aggregate.rliable_modules()
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for algo, (steps, point, low, high, n) in curves.items():
        with_ci = n >= aggregate.AGGREGATE_MIN_SEEDS
        label = algo if with_ci else f"{algo} ({n} seed{'s' * (n > 1)} per task: no band)"
        # A curve without a CI gets a band of zero width: rliable's plot draws one for every curve
        band = (low, high) if with_ci else (point, point)
        plot_utils.plot_sample_efficiency_curve(
            steps,
            {label: point},
            {label: band},
            algorithms=[label],
            colors={label: colors[algo]},
            ax=ax,
            xlabel="environment steps (those at which every task was evaluated)",
            ylabel="IQM of normalised return",
            labelsize="medium",
            ticklabelsize="small",
            marker="o" if len(steps) <= FEW_POINTS else None,
        )
    if curves:
        ax.legend(fontsize="small")
        ax.xaxis.set_major_formatter(EngFormatter())
        note = _aggregate_band_note([curve[4] for curve in curves.values()])
    else:
        note = _mark_no_data(ax)
    title = f"Sample efficiency: IQM of normalised return over {_tasks(n_tasks)} ({note})"
    _finish_aggregate_figure(fig, ax, title, path)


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
    :param comparison: as :func:`_comparisons` returns it, for ``runs``
    :param figures: the figures folder
    :param rel: its path relative to the report
    :return: the section's Markdown lines
    """
    tasks = sorted({r["env_id"] for r in runs})
    algos = _algo_order([r["algo"] for r in runs])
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
    colors = _colors(runs)
    _plot_profiles(matrices, colors, len(tasks), figures / FIGURE_FILES["profiles"])
    _plot_sample_efficiency(curves, colors, len(tasks), figures / FIGURE_FILES["sample_efficiency"])
    lines += [
        "",
        f"![Performance profiles of normalised final return]({rel}/{FIGURE_FILES['profiles']})",
        "",
        f"![Sample efficiency: IQM of normalised return over training]({rel}/{FIGURE_FILES['sample_efficiency']})",
        "",
    ]
    return lines


def claims_lines(
    runs: Sequence[dict[str, Any]],
    pairs: Sequence[tuple[str, str]],
    comparison: Any,
    thresholds: Sequence[tuple[str, float]] = (),
) -> list[str]:
    """
    The claims section: its rules, the number of cells it judges, and one table per pair with its Holm column.

    :param runs: the finished runs that trained
    :param pairs: ``(algo, baseline)`` pairs with runs
    :param comparison: as :func:`_comparisons` returns it, for ``runs``
    :param thresholds: ``(env, return)`` pairs of the steps-to-threshold claims (see :func:`claim_rows`)
    :return: the Markdown lines (without the lines for pairs that have no runs)
    """
    tables = [(algo, baseline, *claim_rows(runs, algo, baseline, comparison, thresholds)) for algo, baseline in pairs]
    judged = [row for _, _, rows, _ in tables for row in rows if row.judged]
    for row, rejected in zip(judged, aggregate.holm_rejections([row.p_value for row in judged]), strict=True):
        row.holm = f"**{row.verdict}**" if rejected else "**inconclusive**"
    alpha = aggregate.HOLM_ALPHA
    lines = [
        "## The paper's claims",
        "",
        "Each claim per task: **holds** when the 95% bootstrap CIs over seeds separate in the claimed direction, "
        f"**contradicted** when they separate the other way, **inconclusive** when they overlap; below "
        f"{CLAIM_MIN_SEEDS} seeds per side the numbers (a range, not a CI) are shown with no verdict. Measured at the "
        "last evaluation (Q spikiness: over all evaluations), at the steps shown, which may be far below the paper's "
        "1M. Runs that did not train (0 gradient steps) are left out. Steps to a return threshold (where asked): "
        "the first evaluation at or above it; a run that did not reach it counts at the evaluation after its last, "
        "the earliest it could still reach it at, so it ranks after every run that did.",
        "",
        f"**{len(judged)} per-task cells are judged** here (every pair together): if no claim were true, about "
        f"{len(judged) * alpha:.1f} of them would still separate by chance at a 5% error rate per cell (fewer with "
        "this rule: two disjoint 95% intervals are a stricter test than one test at 5%). The Holm-corrected "
        f"verdict keeps a separation only if it survives Holm's step-down over all {len(judged)} cells at a "
        f"family-wise {alpha:.0%}, on each cell's p: the smallest level at which its two bootstrap intervals are "
        "disjoint (so p <= 0.05 exactly when the plain verdict separates).",
        "",
        "Across tasks, one row per claim measured on every task: the probability of improvement in the claimed "
        "direction with its 95% stratified-bootstrap CI (see *Across tasks*); **holds** when the whole CI lies "
        "above 0.5, **contradicted** when it lies below, **inconclusive** when it contains or touches 0.5; no verdict "
        f"below {aggregate.AGGREGATE_MIN_SEEDS} seeds per task on a side or when a side misses a task. These rows are "
        "outside the Holm family.",
        "",
    ]
    for algo, baseline, rows, totals in tables:
        lines += claims_table(rows, totals, algo, baseline)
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
        reached; see :func:`load_runs`)
    :param thresholds: ``(env, return)`` pairs: also judge the steps each run took to that mean return on that task
    :return: the path of ``report.md``, and what was left out (folder, reasons): runs incomplete or damaged, and
        cells whose runs have different settings
    :raises SystemExit: with a one-line message, when ``results_dir`` is not a folder or holds no usable finished
        run (nothing is written)
    :raises OSError: the output cannot be written
    :raises ValueError: a threshold names a task without runs (nothing is written)
    """
    results_dir = Path(results_dir)
    if not results_dir.is_dir():
        raise SystemExit(f"sb3-meso report: {results_dir} is not a folder (nothing was written)")
    output_dir = Path(output_dir) if output_dir is not None else results_dir
    runs, failed, incomplete = load_runs(results_dir, at)
    if not runs:
        reasons = "".join(f"\n  {path}: {'; '.join(problems)}" for path, problems in incomplete)
        raise SystemExit(f"sb3-meso report: no usable finished runs under {results_dir}{reasons}")
    if unknown := sorted({env for env, _ in thresholds} - {r["env_id"] for r in runs}):
        raise ValueError(f"--threshold names {', '.join(unknown)}, which has no usable runs in {results_dir}")
    stage = stage_text(runs)
    in_stage = f" ({stage})" if stage else ""
    figures = _figures_folder(output_dir)
    # A link in the place of figures/ (now replaced) is the report's own output, not a run the results folder lacks
    incomplete = [(path, problems) for path, problems in incomplete if path != figures]
    table = summarize(runs)
    _write_file(output_dir / SUMMARY_FILE, table.to_csv(index=False).encode())
    # A run that did not train is no result of training: the tables mark it, nothing else pools it
    trained = [r for r in runs if not did_not_train(r)]

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        _plot_over_training(
            trained,
            "mean_return",
            "mean eval return",
            f"Fig. 4: learning curves (mean over seeds){in_stage}",
            figures / FIGURE_FILES["curves"],
        )
        std_runs = [r for r in trained if r["evaluations"]["policy_std"].notna().any()]
        families = policy_families(std_runs)
        _plot_over_training(
            trained,
            "policy_std",
            "mean policy std",
            f"Fig. 6: policy std{in_stage} (replay batch; on-policy: eval states), one row of panels per kind of policy "
            "(a std means something else in each): " + "; ".join(f"{label}: {', '.join(algos)}" for label, algos in families),
            figures / FIGURE_FILES["std"],
            rows=families,
        )
        _plot_over_training(
            trained,
            "q_min_mean",
            "mean Qmin(s, a)",
            f"Fig. 7: Q estimate over a replay batch{in_stage}",
            figures / FIGURE_FILES["q"],
        )
        for env in table["env"].unique():
            _plot_heatmap(trained, env, figures / heatmap_file(env))

    rel = os.path.relpath(figures, output_dir)
    untrained = sorted(f"`{r['algo']}/{r['env_id']}/{r['seed']}`" for r in runs if did_not_train(r))
    n_paused = sum(r.get("status") == "paused" for r in runs)
    lines = [
        "# sb3-meso comparison report",
        "",
        f"Results: `{results_dir}`: {len(runs) - n_paused} finished run(s), {n_paused} paused, {len(failed)} failed, "
        f"{len(incomplete)} incomplete or damaged (left out).",
        "",
    ]
    if stage:
        lines += [
            f"**Read {stage}**: every measure below is of the evaluations up to that step, in runs whose schedules "
            "(alpha', learning-rate schedules) are those of their whole budget: the runs stopped early, not runs of a "
            "shorter budget.",
            "",
        ]
    lines += [
        "Final return: mean over seeds of the deterministic policy's mean return at the last evaluation (after the "
        f"whole budget); 95% CI: percentile bootstrap over seeds ({N_RESAMPLES} resamples, seed {BOOTSTRAP_SEED}), "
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
    comparison = _comparisons(trained)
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
        _plot_profiles({}, {}, 0, figures / FIGURE_FILES["profiles"])
        _plot_sample_efficiency({}, {}, 0, figures / FIGURE_FILES["sample_efficiency"])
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
    _write_file(report, "\n".join(lines).encode())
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
    except ValueError as error:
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


if __name__ == "__main__":
    main()
