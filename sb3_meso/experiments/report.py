"""
``sb3-meso report RESULTS_DIR``: a Markdown report and the paper's figures from the files ``sb3-meso compare`` wrote.

For each environment, a table with one row per algorithm:

- *final return*: mean over seeds of the last evaluation's ``mean_return`` (after the full budget), with a 95%
  percentile-bootstrap confidence interval over seeds (``scipy.stats.bootstrap``, 10000 resamples, fixed seed) and
  the interquartile mean (``scipy.stats.trim_mean(x, 0.25)``, as rliable computes it) when there are at least
  ``IQM_MIN_SEEDS`` seeds;
- *action smoothness* and *control reward* of the last evaluation, mean over seeds;
- *wall time* of a run (``run.json``), mean over seeds.

Figures (PNG, under ``figures/``): learning curves with 95% bootstrap bands (Fig. 4), heatmaps of
``|a_t - a_{t-1}|`` of one evaluation episode per algorithm (Fig. 5), policy std (Fig. 6) and ``Qmin`` (Fig. 7) over
training. ``summary.csv`` holds the table's numbers unrounded.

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
from sb3_meso.experiments.store import ResultsStore, StoredRun

IQM_MIN_SEEDS = 5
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
    result = stats.bootstrap(
        (x,),
        np.mean,
        confidence_level=CONFIDENCE_LEVEL,
        n_resamples=N_RESAMPLES,
        method="percentile",
        rng=np.random.default_rng(BOOTSTRAP_SEED),
    )
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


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
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], list[tuple[Path, list[str]]]]:
    """
    Read every run of a results folder through :class:`~sb3_meso.experiments.store.ResultsStore`, which checks
    each run's place in the layout and each finished run's files against its integrity record and its budget; then
    keep the cells whose runs share one configuration (:func:`_pool_cells`).

    :param results_dir: the folder ``sb3-meso compare`` wrote
    :return: the usable finished runs (their ``run.json`` plus ``evaluations`` as a DataFrame, ``action_diffs``
        when present, and ``path``), the failed runs (their ``run.json`` and ``path``), and what was left out (its
        folder and why): runs incomplete or damaged, and cells whose runs have different settings
    """
    finished, failed, incomplete = [], [], []
    for stored in ResultsStore(results_dir).runs():
        if stored.problems or stored.info is None:
            incomplete.append((stored.path, stored.problems))
            continue
        if stored.info.get("status") != "ok":
            failed.append({**stored.info, "path": stored.path})
            continue
        # A variant (e.g. meso-pathwise) goes by its own name; "zoo_algo" keeps the algorithm it runs
        info = {**stored.info, "path": stored.path, "zoo_algo": stored.info["algo"]}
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
        finished.append((info, stored))
    pooled, mixed = _pool_cells(finished)
    return pooled, failed, incomplete + mixed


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


def summarize(runs: Sequence[dict[str, Any]]) -> pd.DataFrame:
    """
    The report's table: one row per (env, algo).

    :param runs: finished runs from :func:`load_runs`
    :return: columns ``env, algo, n_seeds, seeds, timesteps, final_return_mean, ci_low, ci_high, iqm,
        action_smoothness, ctrl_reward, wall_time_s``
    """
    rows = []
    for env in sorted({r["env_id"] for r in runs}):
        env_runs = [r for r in runs if r["env_id"] == env]
        for algo in _algo_order([r["algo"] for r in env_runs]):
            group = sorted((r for r in env_runs if r["algo"] == algo), key=lambda r: r["seed"])
            finals = [r["evaluations"].iloc[-1] for r in group]
            returns = [float(f["mean_return"]) for f in finals]
            low, high = bootstrap_ci(returns)
            rows.append(
                {
                    "env": env,
                    "algo": algo,
                    "n_seeds": len(group),
                    "seeds": " ".join(str(r["seed"]) for r in group),
                    "timesteps": int(max(f["timesteps"] for f in finals)),
                    "final_return_mean": float(np.mean(returns)),
                    "ci_low": low,
                    "ci_high": high,
                    "iqm": iqm(returns),
                    "action_smoothness": _nanmean([f["action_smoothness"] for f in finals]),
                    "ctrl_reward": _nanmean([f["ctrl_reward"] for f in finals]),
                    "wall_time_s": float(np.mean([r["wall_time_s"] for r in group])),
                }
            )
    return pd.DataFrame(rows)


def _num(value: float, fmt: str) -> str:
    return "n/a" if value is None or math.isnan(value) else format(value, fmt)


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
)
CLAIM_MIN_SEEDS = 5


def seed_measures(run: dict[str, Any]) -> dict[str, float]:
    """
    One run's value of each claim's measure: the last evaluation's return, action smoothness, control reward and
    policy std, and the Q spikiness, the standard deviation of the changes of the replay batch's mean ``Qmin``
    from one evaluation to the next over training (a spike is a large jump; a steady rise is not).
    """
    evaluations = run["evaluations"]
    final = evaluations.iloc[-1]
    q_changes = np.diff(evaluations["q_min_mean"].dropna().to_numpy(dtype=np.float64))
    return {
        "final_return": float(final["mean_return"]),
        "action_smoothness": float(final["action_smoothness"]),
        "ctrl_reward": float(final["ctrl_reward"]),
        "policy_std": float(final["policy_std"]),
        "q_spikiness": float(np.std(q_changes)) if len(q_changes) >= 2 else math.nan,
    }


def claim_verdict(values_a: Sequence[float], values_b: Sequence[float], higher: bool) -> tuple[str, str]:
    """
    ``holds`` (95% bootstrap CIs over seeds separate in the claimed direction), ``contradicted`` (they separate the
    other way) or ``inconclusive`` (they overlap); ``too few seeds for a verdict`` below ``CLAIM_MIN_SEEDS`` seeds
    on either side, ``n/a`` when a measure is missing.

    :return: the verdict and the numbers behind it
    """
    a = [v for v in values_a if not math.isnan(v)]
    b = [v for v in values_b if not math.isnan(v)]
    if not a or not b:
        return "n/a", "not measured"
    (low_a, high_a), (low_b, high_b) = bootstrap_ci(a), bootstrap_ci(b)
    numbers = (
        f"{np.mean(a):.4g} [{_num(low_a, '.4g')}, {_num(high_a, '.4g')}] vs "
        f"{np.mean(b):.4g} [{_num(low_b, '.4g')}, {_num(high_b, '.4g')}] ({len(a)} vs {len(b)} seeds)"
    )
    if min(len(a), len(b)) < CLAIM_MIN_SEEDS:
        return "too few seeds for a verdict", numbers
    if low_a > high_b:
        return ("holds" if higher else "contradicted"), numbers
    if high_a < low_b:
        return ("contradicted" if higher else "holds"), numbers
    return "inconclusive", numbers


def claims_table(runs: Sequence[dict[str, Any]], algo: str, baseline: str) -> list[str]:
    """The claims section's Markdown lines for ``algo`` against ``baseline``, one table row per task and claim."""
    lines = [
        f"### {algo} vs {baseline}",
        "",
        f"| task | claim | verdict | mean [95% CI], {algo} vs {baseline} |",
        "| --- | --- | --- | --- |",
    ]
    for env in sorted({r["env_id"] for r in runs}):
        env_runs = [r for r in runs if r["env_id"] == env]
        group = {name: [seed_measures(r) for r in env_runs if r["algo"] == name] for name in (algo, baseline)}
        if not group[algo] or not group[baseline]:
            lines.append(f"| {env} | (all) | n/a | no finished runs of {algo if not group[algo] else baseline} |")
            continue
        steps = max(int(r["evaluations"]["timesteps"].iloc[-1]) for r in env_runs if r["algo"] in (algo, baseline))
        for claim in CLAIMS:
            values = {name: [m[claim.measure] for m in measures] for name, measures in group.items()}
            verdict, numbers = claim_verdict(values[algo], values[baseline], claim.higher)
            lines.append(f"| {env} ({steps} steps) | {claim.text} | **{verdict}** | {numbers} |")
    return [*lines, ""]


def markdown_table(table: pd.DataFrame) -> str:
    """
    :param table: the rows of one env from :func:`summarize`
    :return: the Markdown table
    """
    lines = [
        "| algorithm | seeds | steps | final return (mean) | 95% CI | IQM | action smoothness | control reward "
        "| wall time / run (s) |",
        "| --- | ---: | ---: | ---: | --- | ---: | ---: | ---: | ---: |",
    ]
    for row in table.itertuples():
        ci = "n/a" if math.isnan(row.ci_low) else f"[{row.ci_low:.1f}, {row.ci_high:.1f}]"
        lines.append(
            f"| {row.algo} | {row.n_seeds} | {row.timesteps} | {row.final_return_mean:.1f} | {ci} | {_num(row.iqm, '.1f')} "
            f"| {_num(row.action_smoothness, '.4f')} | {_num(row.ctrl_reward, '.4f')} | {row.wall_time_s:.0f} |"
        )
    return "\n".join(lines)


def _curves(runs: Sequence[dict[str, Any]], column: str) -> dict[tuple[str, str], pd.DataFrame]:
    """``{(env, algo): DataFrame(timesteps, mean, low, high)}`` of ``column`` over seeds, at timesteps all seeds have."""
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
            low, high = bootstrap_ci(x)
            rows.append({"timesteps": t, "mean": float(np.mean(x)), "low": low, "high": high})
        result[(env, algo)] = pd.DataFrame(rows)
    return result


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


def _plot_over_training(runs: Sequence[dict[str, Any]], column: str, ylabel: str, title: str, path: Path) -> None:
    envs = sorted({r["env_id"] for r in runs})
    colors = _colors(runs)
    curves = _curves(runs, column)
    fig, axes = plt.subplots(1, max(1, len(envs)), figsize=(5 * max(1, len(envs)), 3.8), squeeze=False)
    for ax, env in zip(axes[0], envs, strict=False):
        algos = _algo_order([a for e, a in curves if e == env])
        for algo in algos:
            curve = curves[(env, algo)]
            # Markers where a curve has few points, so that a short grid's curves stay visible
            marker = "o" if len(curve) <= FEW_POINTS else None
            ax.plot(curve["timesteps"], curve["mean"], label=algo, color=colors[algo], marker=marker, markersize=4)
            if curve["low"].notna().any():
                ax.fill_between(curve["timesteps"], curve["low"], curve["high"], color=colors[algo], alpha=0.2)
        if not algos:
            ax.text(0.5, 0.5, "no data for this metric", ha="center", va="center", transform=ax.transAxes)
        else:
            ax.legend(fontsize="small")
        ax.set_title(env)
        ax.set_xlabel("environment steps")
        # "20 k", not "20000": full step counts run into each other on a narrow panel
        ax.xaxis.set_major_formatter(EngFormatter())
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    fig.suptitle(title)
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


def write_report(
    results_dir: str | os.PathLike,
    output_dir: str | os.PathLike | None = None,
    claims: Sequence[tuple[str, str]] = (("meso", "sac"),),
) -> tuple[Path, list[tuple[Path, list[str]]]]:
    """
    Write ``report.md``, ``summary.csv`` and the figures, each as a new file (a symbolic link in the place of one,
    or of ``figures/``, is replaced, never written through).

    :param results_dir: the folder ``sb3-meso compare`` wrote
    :param output_dir: where to write (default: ``results_dir``)
    :param claims: ``(algorithm, baseline)`` pairs whose claims table to write (a pair without runs gets a line saying so)
    :return: the path of ``report.md``, and what was left out (folder, reasons): runs incomplete or damaged, and
        cells whose runs have different settings
    :raises SystemExit: with a one-line message, when ``results_dir`` is not a folder or holds no usable finished
        run (nothing is written)
    :raises OSError: the output cannot be written
    """
    results_dir = Path(results_dir)
    if not results_dir.is_dir():
        raise SystemExit(f"sb3-meso report: {results_dir} is not a folder (nothing was written)")
    output_dir = Path(output_dir) if output_dir is not None else results_dir
    runs, failed, incomplete = load_runs(results_dir)
    if not runs:
        reasons = "".join(f"\n  {path}: {'; '.join(problems)}" for path, problems in incomplete)
        raise SystemExit(f"sb3-meso report: no usable finished runs under {results_dir}{reasons}")
    figures = _figures_folder(output_dir)
    # A link in the place of figures/ (now replaced) is the report's own output, not a run the results folder lacks
    incomplete = [(path, problems) for path, problems in incomplete if path != figures]
    table = summarize(runs)
    _write_file(output_dir / SUMMARY_FILE, table.to_csv(index=False).encode())

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        _plot_over_training(
            runs,
            "mean_return",
            "mean eval return",
            "Fig. 4: learning curves (mean, 95% bootstrap CI over seeds)",
            figures / FIGURE_FILES["curves"],
        )
        _plot_over_training(
            runs,
            "policy_std",
            "mean policy std",
            "Fig. 6: policy std (replay batch; on-policy: eval states)",
            figures / FIGURE_FILES["std"],
        )
        _plot_over_training(
            runs, "q_min_mean", "mean Qmin(s, a)", "Fig. 7: Q estimate over a replay batch", figures / FIGURE_FILES["q"]
        )
        for env in table["env"].unique():
            _plot_heatmap(runs, env, figures / heatmap_file(env))

    rel = os.path.relpath(figures, output_dir)
    lines = [
        "# sb3-meso comparison report",
        "",
        f"Results: `{results_dir}`: {len(runs)} finished run(s), {len(failed)} failed, "
        f"{len(incomplete)} incomplete or damaged (left out).",
        "",
        "Final return: mean over seeds of the deterministic policy's mean return at the last evaluation (after the "
        f"whole budget); 95% CI: percentile bootstrap over seeds ({N_RESAMPLES} resamples); IQM: interquartile mean "
        f"over seeds, shown from {IQM_MIN_SEEDS} seeds on. Action smoothness: mean |a_t - a_(t-1)| in env action "
        "units (lower is smoother); control reward: episode sum of `reward_ctrl` (closer to 0 is cheaper; n/a when the "
        "env does not report it); both at the last evaluation, mean over seeds.",
        "",
    ]
    for env in table["env"].unique():
        env_table = table[table["env"] == env]
        lines += [f"## {env}", "", markdown_table(env_table), ""]
        lines += [f"![{env}: consecutive action differences]({rel}/{heatmap_file(env)})", ""]
    present = {r["algo"] for r in runs}
    pairs = [(a, b) for a, b in claims if a in present and b in present]
    # A requested pair without runs (a typo, or a grid not finished yet) is named, so its table is not silently absent
    without_runs = [
        f"No claims table for `{a}` vs `{b}`: no finished runs of "
        + " or ".join(f"`{name}`" for name in (a, b) if name not in present)
        + "."
        for a, b in claims
        if (a, b) not in pairs
    ]
    if pairs or without_runs:
        lines += [
            "## The paper's claims",
            "",
            f"Each claim per task: **holds** when the 95% bootstrap CIs over seeds separate in the claimed direction, "
            f"**contradicted** when they separate the other way, **inconclusive** when they overlap; below "
            f"{CLAIM_MIN_SEEDS} seeds per side the numbers are shown with no verdict. Measured at the last evaluation "
            "(Q spikiness: over all evaluations), at the steps shown, which may be far below the paper's 1M.",
            "",
        ]
        for algo, baseline in pairs:
            lines += claims_table(runs, algo, baseline)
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
    try:
        report, incomplete = write_report(args.results_dir, args.output_dir, pairs)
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
