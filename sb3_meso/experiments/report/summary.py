"""
The report's per-task table: one row per algorithm (final return with its spread, IQM, smoothness, control reward,
wall time, steps trained), as a DataFrame (``summary.csv``; Markdown in
:mod:`~sb3_meso.experiments.report.markdown`), and the text of its numbers.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from sb3_meso.experiments.report import aggregate
from sb3_meso.experiments.report.runs import Run, control_per_step, final_return
from sb3_meso.experiments.report.stats import MIN_SEEDS_FOR_CI, iqm, nanmean, t_interval


def algo_order(algos: Sequence[str]) -> list[str]:
    """The algorithms in the order of every table and figure: ``meso``, then ``sac``, then the others by name."""
    unique = sorted(set(algos))
    return sorted(unique, key=lambda a: (a != "meso", a != "sac", a))


def steps_text(recorded: Sequence[tuple[int, int | None]]) -> str:
    """
    What a cell's runs record of a count (``trained_steps`` or ``gradient_steps``), for the table.

    :param recorded: ``(seed, count)`` per run of the cell, the count None where the run does not record it
    :return: the count (``low-high`` when the seeds differ), "not recorded" when no run records it, and the seeds
        that do not when only some do
    """
    counts = [count for _, count in recorded if count is not None]
    missing = [str(seed) for seed, count in recorded if count is None]
    if not counts:
        return "not recorded"
    text = str(min(counts)) if min(counts) == max(counts) else f"{min(counts)}-{max(counts)}"
    return text + (f" (not recorded for seed{'s' * (len(missing) > 1)} {' '.join(missing)})" if missing else "")


def summarize(runs: Sequence[Run]) -> pd.DataFrame:
    """
    The report's table: one row per (env, algo), and a row of its own for the runs of a cell that did not train
    (:attr:`~sb3_meso.experiments.report.runs.Run.did_not_train`).

    :param runs: finished runs from :func:`~sb3_meso.experiments.report.runs.load_runs`
    :return: columns ``env, algo, n_seeds, seeds, timesteps, schedule`` (the runs' budget, which their schedules
        follow), ``final_return_mean`` (mean over seeds of each run's mean return over its final window,
        :func:`~sb3_meso.experiments.report.runs.final_window`), ``ci_low, ci_high, iqm, final_return_last`` (the last
        evaluation alone), ``action_smoothness, ctrl_reward, ctrl_reward_max`` (Table II: the largest over the seeds
        of their 10-episode mean, as the paper reports it), ``ctrl_per_step, wall_time_s,
        wall_time_resumed_s`` (the part after resumes), ``final_return_min,
        final_return_max, trained_steps, gradient_steps, did_not_train`` (``ci_low``/``ci_high``: the t-interval
        whatever the number of seeds; the Markdown table shows the range instead below ``MIN_SEEDS_FOR_CI`` seeds)
    """
    rows = []
    for env in sorted({r.env_id for r in runs}):
        env_runs = [r for r in runs if r.env_id == env]
        for algo in algo_order([r.algo for r in env_runs]):
            cell = sorted((r for r in env_runs if r.algo == algo), key=lambda r: r.seed)
            for untrained in (False, True):
                group = [r for r in cell if r.did_not_train == untrained]
                if group:
                    rows.append({"env": env, "algo": algo, **_row_numbers(group), "did_not_train": untrained})
    return pd.DataFrame(rows)


def _row_numbers(group: Sequence[Run]) -> dict[str, Any]:
    """The numbers of one row of :func:`summarize`, over the runs ``group``."""
    finals = [r.evaluations.iloc[-1] for r in group]
    returns = [final_return(r) for r in group]
    ctrl = [float(f["ctrl_reward"]) for f in finals]
    low, high = t_interval(returns)
    return {
        "n_seeds": len(group),
        "seeds": " ".join(str(r.seed) for r in group),
        "timesteps": int(max(f["timesteps"] for f in finals)),
        "schedule": int(max(r.n_timesteps for r in group)),
        "final_return_mean": float(np.mean(returns)),
        "ci_low": low,
        "ci_high": high,
        "iqm": iqm(returns),
        "final_return_last": float(np.mean([f["mean_return"] for f in finals])),
        "action_smoothness": nanmean([f["action_smoothness"] for f in finals]),
        "ctrl_reward": nanmean(ctrl),
        "ctrl_reward_max": float(np.nanmax(ctrl)) if not np.all(np.isnan(ctrl)) else math.nan,
        "ctrl_per_step": nanmean([control_per_step(f) for f in finals]),
        "wall_time_s": float(np.mean([r.wall_time_s for r in group])),
        # NaN when a run's earlier attempts are not recorded (its wall time is then its last attempt's)
        "wall_time_resumed_s": float(np.mean([r.resumed_wall_time_s for r in group])),
        "final_return_min": float(np.min(returns)),
        "final_return_max": float(np.max(returns)),
        "trained_steps": steps_text([(r.seed, r.trained_steps) for r in group]),
        "gradient_steps": steps_text([(r.seed, r.gradient_steps) for r in group]),
    }


def number_text(value: float, fmt: str) -> str:
    return "n/a" if value is None or math.isnan(value) else format(value, fmt)


def spread_text(values: Sequence[float], fmt: str) -> str:
    """
    The spread shown beside a mean over seeds: its 95% t-interval ``[low, high]`` from ``MIN_SEEDS_FOR_CI`` seeds on,
    the range ``range [min, max]`` below.

    :param values: one value per seed
    :param fmt: the numbers' format
    :return: the text
    """
    x = np.asarray(values, dtype=np.float64)
    if len(x) < MIN_SEEDS_FOR_CI:
        return f"range [{number_text(float(np.min(x)), fmt)}, {number_text(float(np.max(x)), fmt)}]" if len(x) else "n/a"
    low, high = t_interval(x)
    return f"[{number_text(low, fmt)}, {number_text(high, fmt)}]"


# --- across tasks -------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class IqmRow:
    """
    One algorithm's IQM of normalised final return across tasks.

    :param algo: the algorithm
    :param seeds: runs per task (None when there is no score matrix)
    :param estimate: the IQM, with its CI from ``AGGREGATE_MIN_SEEDS`` runs per task (None without a score matrix)
    :param score_range: the lowest and highest normalised score (for an IQM without a CI)
    :param why: why there is no IQM
    """

    algo: str
    seeds: int | None = None
    estimate: aggregate.Estimate | None = None
    score_range: tuple[float, float] = (math.nan, math.nan)
    why: str = ""


@dataclass(frozen=True)
class AcrossTasks:
    """
    The numbers across tasks: each task's normalisation, each algorithm's IQM, the probability of improvement of every
    pair on final return, and what the two aggregate figures draw.

    :param tasks: the tasks
    :param scales: each task's normalisation (:func:`~sb3_meso.experiments.report.aggregate.task_scales`)
    :param iqm: one row per algorithm, in the tables' order
    :param pairs: ``(a, b, comparison)`` for the claims pairs, then every other pair
    :param matrices: each algorithm's normalised score matrix (runs x tasks), where it has one
    :param curves: each algorithm's IQM curve over training: ``(steps, iqm, low, high, runs per task)``
    """

    tasks: list[str]
    scales: dict[str, Any]
    iqm: list[IqmRow]
    pairs: list[tuple[str, str, aggregate.Comparison]]
    matrices: dict[str, np.ndarray]
    curves: dict[str, tuple[Any, ...]]


def final_returns(runs: Sequence[Run]) -> dict[tuple[str, str], list[float]]:
    """Each ``(env, algo)`` cell's final returns (the mean over each run's final window), one per run."""
    finals: dict[tuple[str, str], list[float]] = defaultdict(list)
    for run in sorted(runs, key=lambda r: r.seed):
        finals[(run.env_id, run.algo)].append(final_return(run))
    return dict(finals)


def other_pairs(algos: Sequence[str], pairs: Sequence[tuple[str, str]]) -> list[tuple[str, str]]:
    """The pairs of ``algos`` that no claims pair covers (either way round), for the table of probabilities of improvement."""
    covered = {frozenset(pair) for pair in pairs}
    return [(a, b) for i, a in enumerate(algos) for b in algos[i + 1 :] if frozenset((a, b)) not in covered]


def across_tasks(
    runs: Sequence[Run],
    pairs: Sequence[tuple[str, str]],
    return_comparison: Callable[[str, str], aggregate.Comparison],
) -> AcrossTasks:
    """
    The numbers across tasks (:class:`AcrossTasks`).

    :param runs: the finished runs that trained (every statistic is over them)
    :param pairs: the claims pairs, listed first among the pairs
    :param return_comparison: ``(a, b)``: the probability of improvement of ``a`` over ``b`` on final return
        (the claims' comparison, so that both tables share it)
    """
    tasks = sorted({r.env_id for r in runs})
    algos = algo_order([r.algo for r in runs])
    finals = final_returns(runs)
    scales = aggregate.task_scales(tasks)
    unscaled = [task for task in tasks if isinstance(scales[task], str)]
    min_seeds = aggregate.AGGREGATE_MIN_SEEDS
    rows, matrices = [], {}
    for algo in algos:
        if unscaled:
            rows.append(IqmRow(algo, why=f"no normalisation on {', '.join(unscaled)}"))
            continue
        normalised = {task: [float(scales[task].normalise(v)) for v in finals.get((task, algo), [])] for task in tasks}
        matrix, why = aggregate.score_matrix(normalised, tasks)
        if matrix is None:
            rows.append(IqmRow(algo, why=why))
            continue
        matrices[algo] = matrix
        n = matrix.shape[0]
        estimate = aggregate.interquartile_mean(matrix, with_ci=n >= min_seeds)
        rows.append(IqmRow(algo, n, estimate, (float(matrix.min()), float(matrix.max()))))
    compared = [(a, b, return_comparison(a, b)) for a, b in [*pairs, *other_pairs(algos, pairs)]]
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
    return AcrossTasks(tasks, scales, rows, compared, matrices, curves)
