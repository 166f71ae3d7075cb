"""
The report's figures: learning curves (Fig. 4), action-difference heatmaps (Fig. 5), policy std (Fig. 6), Q (Fig. 7)
and the two aggregate figures. They are drawn on :class:`matplotlib.figure.Figure` objects, with no pyplot state
and no backend to set, and written as PNG files through :func:`~sb3_meso.files.write_file`.
"""

from __future__ import annotations

import io
import math
import re
import textwrap
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import pandas as pd
from matplotlib.figure import Figure
from matplotlib.ticker import EngFormatter

from sb3_meso.experiments.report import aggregate
from sb3_meso.experiments.report.runs import Run
from sb3_meso.experiments.report.stats import MIN_SEEDS_FOR_CI, t_interval
from sb3_meso.experiments.report.summary import algo_order
from sb3_meso.files import write_file

FIGURES_DIR = "figures"


FEW_POINTS = 25


FIGURE_FILES = {
    "curves": "fig4_learning_curves.png",
    "std": "fig6_policy_std.png",
    "q": "fig7_q_values.png",
    "profiles": "aggregate_performance_profiles.png",
    "sample_efficiency": "aggregate_sample_efficiency.png",
}


def heatmap_file(env_id: str) -> str:
    """
    :param env_id: an environment id
    :return: the file name of its Fig. 5 heatmap: a plain name in ``figures/`` whatever the id holds (a namespace's
        ``/`` or any other character outside letters, digits, ``.``, ``_`` and ``-`` becomes ``_``)
    """
    return "fig5_action_diffs_" + re.sub(r"[^\w.-]", "_", env_id, flags=re.ASCII) + ".png"


def _curves(runs: Sequence[Run], column: str) -> dict[tuple[str, str], pd.DataFrame]:
    """
    ``{(env, algo): DataFrame(timesteps, mean, low, high)}`` of ``column`` over seeds, at timesteps all seeds have:
    the band is the 95% t-interval of the mean where ``MIN_SEEDS_FOR_CI`` seeds or more have a value, their range below.
    """
    result = {}
    for env, algo in sorted({(r.env_id, r.algo) for r in runs}):
        group = [r for r in runs if r.env_id == env and r.algo == algo]
        wide = pd.concat([r.evaluations.set_index("timesteps")[column].rename(r.seed) for r in group], axis=1, join="inner")
        wide = wide.dropna(how="all")
        if wide.empty:
            continue
        rows = []
        for t, values in wide.iterrows():
            x = values.dropna().to_numpy()
            low, high = t_interval(x) if len(x) >= MIN_SEEDS_FOR_CI else (float(np.min(x)), float(np.max(x)))
            rows.append({"timesteps": t, "mean": float(np.mean(x)), "low": low, "high": high})
        result[(env, algo)] = pd.DataFrame(rows)
    return result


def _seed_counts(runs: Sequence[Run]) -> dict[tuple[str, str], int]:
    """The number of runs of each ``(env, algo)`` cell."""
    counts: dict[tuple[str, str], int] = defaultdict(int)
    for run in runs:
        counts[(run.env_id, run.algo)] += 1
    return dict(counts)


def band_note(seed_counts: Sequence[int]) -> str:
    """
    What the bands of a figure over cells with these numbers of seeds are, for its title.

    :param seed_counts: one number of seeds per cell drawn
    :return: the band's description: a 95% t-interval only where every cell has ``MIN_SEEDS_FOR_CI`` seeds
    """
    few = [n for n in seed_counts if n < MIN_SEEDS_FOR_CI]
    if not few:
        return "band: 95% t-interval of the mean over seeds"
    if len(few) == len(seed_counts):
        return f"band: range of the seeds (min to max; below {MIN_SEEDS_FOR_CI} seeds, no CI)"
    return (
        f"band: 95% t-interval of the mean over seeds, or the range (min to max) for a curve of fewer than "
        f"{MIN_SEEDS_FOR_CI} seeds"
    )


# Policies whose "std" is the same quantity: the std of a diagonal Gaussian before a tanh squashing (SB3's
# SquashedDiagGaussianDistribution, whose std depends on the state). PPO, A2C and TRPO sample an unsquashed
# Gaussian in action units (by default with one learned std per action dimension, the same in every state): a std
# of 0.5 there is not a std of 0.5 here. Any other algorithm gets a row of its own: nothing says what its std means.
POLICY_FAMILIES = (
    ("squashed Gaussian (std before tanh)", frozenset({"meso", "meso_tqc", "meso_crossq", "sac", "tqc", "crossq"})),
    ("unsquashed Gaussian (std in action units)", frozenset({"ppo", "a2c", "trpo"})),
)


def policy_families(runs: Sequence[Run]) -> list[tuple[str, list[str]]]:
    """
    The rows of the policy-std figure: each kind of policy whose std means one thing, with its algorithms (a
    variant goes with the algorithm it runs, ``zoo_algo``), in :data:`POLICY_FAMILIES` order, then any other
    algorithm alone.

    :param runs: the runs drawn (those with a policy std)
    :return: ``(label, algorithms)`` per row
    """
    zoo_algo = {r.algo: r.zoo_algo for r in runs}
    rows = []
    for label, members in POLICY_FAMILIES:
        algos = algo_order([a for a, base in zoo_algo.items() if base in members])
        if algos:
            rows.append((label, algos))
    known = set().union(*(members for _, members in POLICY_FAMILIES))
    rows += [
        (f"{algo}: a policy of its own kind", [algo])
        for algo in algo_order([a for a, b in zoo_algo.items() if b not in known])
    ]
    return rows


def algo_colors(runs: Sequence[Run]) -> dict[str, Any]:
    """One colour per algorithm, the same in every figure."""
    palette = matplotlib.colormaps["tab10"].colors
    return {algo: palette[i % len(palette)] for i, algo in enumerate(algo_order([r.algo for r in runs]))}


def save_figure(fig: Any, path: Path) -> None:
    """Write ``fig`` as a PNG file (through :func:`~sb3_meso.files.write_file`)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    write_file(path, buffer.getvalue())


def figures_folder(output_dir: Path) -> Path:
    """
    ``output_dir/figures``, created. A symbolic link in its place is removed first (its target is not touched):
    writing through it would write outside the output folder.
    """
    figures = output_dir / FIGURES_DIR
    if figures.is_symlink():
        figures.unlink()
    figures.mkdir(parents=True, exist_ok=True)
    return figures


def plot_over_training(
    runs: Sequence[Run],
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
    envs = sorted({r.env_id for r in runs})
    colors = algo_colors(runs)
    curves = _curves(runs, column)
    counts = _seed_counts(runs)
    rows = rows if rows else [("", algo_order([r.algo for r in runs]))]
    n_cols = max(1, len(envs))
    fig = Figure(figsize=(5 * n_cols, 3.8 * len(rows)))
    axes = fig.subplots(len(rows), n_cols, squeeze=False)
    for (label, members), axes_row in zip(rows, axes, strict=True):
        for ax, env in zip(axes_row, envs, strict=False):
            algos = algo_order([a for e, a in curves if e == env and a in members])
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
    save_figure(fig, path)


# Fig. 5 draws this many consecutive action differences of an episode, as the paper does
HEATMAP_STEPS = 50


def plot_heatmap(runs: Sequence[Run], env: str, path: Path) -> None:
    """
    Fig. 5 as the paper draws it: ``|a_t - a_(t-1)|`` over ``HEATMAP_STEPS`` consecutive steps (t = 1 .. 50 of the
    recorded evaluation episode of each algorithm's lowest seed, fewer if it ended sooner) by action dimension, one
    panel per algorithm, on one colour scale normalised within the environment (divided by the largest value of its
    panels, so 1 is the env's largest change).
    """
    group = [r for r in runs if r.env_id == env and r.action_diffs is not None]
    algos = algo_order([r.algo for r in group])
    panels = []
    for algo in algos:
        run = min((r for r in group if r.algo == algo), key=lambda r: r.seed)
        diffs = run.action_diffs.iloc[:HEATMAP_STEPS]
        panels.append((algo, run, diffs[[c for c in diffs.columns if c.startswith("d_")]].to_numpy().T))
    scale = max((float(np.max(p)) for _, _, p in panels if p.size), default=1.0) or 1.0
    fig = Figure(figsize=(9, 1.2 + 1.4 * max(1, len(panels))))
    axes = fig.subplots(max(1, len(panels)), 1, squeeze=False, sharex=True)
    image = None
    for ax, (algo, run, data) in zip(axes[:, 0], panels, strict=False):
        if data.size:
            # column j holds |a_(j+1) - a_j|: episode steps t = 1 .. T-1 on the x axis
            extent = (0.5, data.shape[1] + 0.5, data.shape[0] - 0.5, -0.5)
            image = ax.imshow(
                data / scale, aspect="auto", interpolation="nearest", cmap="viridis", vmin=0.0, vmax=1.0, extent=extent
            )
        ax.set_ylabel(f"{algo}\naction dim")
        ax.set_yticks(range(data.shape[0]))
        smooth = float(data.mean()) if data.size else math.nan
        ax.set_title(
            f"{algo}, seed {run.seed}, step {int(run.action_diffs['timesteps'].iloc[0])}: mean {smooth:.4f} over "
            f"{data.shape[1]} steps",
            fontsize=9,
        )
    if not panels:
        axes[0, 0].text(0.5, 0.5, "no action differences recorded", ha="center", va="center")
    axes[-1, 0].set_xlabel("episode step t")
    fig.suptitle(
        f"Fig. 5, {env}: |a_t - a_(t-1)| over the first {HEATMAP_STEPS} steps of a deterministic evaluation episode, "
        f"normalised within the env (1 = {scale:.3g})"
    )
    fig.tight_layout()
    if image is not None:
        fig.colorbar(image, ax=axes[:, 0].tolist(), shrink=0.9, label="|a_t - a_(t-1)| / env's largest")
    save_figure(fig, path)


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


def plot_profiles(matrices: dict[str, np.ndarray], colors: dict[str, Any], n_tasks: int, path: Path) -> None:
    """Performance profiles of the normalised final returns (``matrices``: runs x tasks per algorithm), with rliable."""
    _, _, plot_utils = aggregate.rliable_modules()
    fig = Figure(figsize=(7.5, 4.8))
    ax = fig.subplots()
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
    save_figure(fig, path)


def plot_sample_efficiency(
    curves: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]],
    colors: dict[str, Any],
    n_tasks: int,
    path: Path,
) -> None:
    """The IQM of the normalised return over training (``curves``: steps, IQM, band, seeds per task), with rliable."""
    _, _, plot_utils = aggregate.rliable_modules()
    fig = Figure(figsize=(7.5, 4.8))
    ax = fig.subplots()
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
