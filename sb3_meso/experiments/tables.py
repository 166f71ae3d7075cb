"""
The report's per-task table: one row per algorithm (final return with its spread, IQM, smoothness, control reward,
wall time, steps trained), as a DataFrame (``summary.csv``) and as Markdown.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from sb3_meso.experiments.runs import FINAL_WINDOW, Run, control_per_step, final_return
from sb3_meso.experiments.statistics import MIN_SEEDS_FOR_CI, iqm, nanmean, t_interval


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
    (:attr:`~sb3_meso.experiments.runs.Run.did_not_train`).

    :param runs: finished runs from :func:`~sb3_meso.experiments.runs.load_runs`
    :return: columns ``env, algo, n_seeds, seeds, timesteps, schedule`` (the runs' budget, which their schedules
        follow), ``final_return_mean`` (mean over seeds of each run's mean return over its final window,
        :func:`~sb3_meso.experiments.runs.final_window`), ``ci_low, ci_high, iqm, final_return_last`` (the last
        evaluation alone), ``action_smoothness, ctrl_reward, ctrl_reward_max`` (Table II: the largest over the seeds
        of their 10-episode mean, as the paper reports it), ``ctrl_per_step, wall_time_s, final_return_min,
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
            f"| {number_text(row.ctrl_reward_max, '.4f')} | {number_text(row.ctrl_per_step, '.5f')} | {row.wall_time_s:.0f} "
            f"| {row.trained_steps} | {row.gradient_steps} |"
        )
    return "\n".join(lines)
