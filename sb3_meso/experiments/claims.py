"""
The paper's claims, judged per task and across tasks: each claim's measure per run, the verdict of one cell, the
claims tables and their Holm correction.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_meso.experiments import aggregate
from sb3_meso.experiments.runs import stage_text
from sb3_meso.experiments.statistics import N_RESAMPLES, bootstrap_ci, overlap_p_value
from sb3_meso.experiments.tables import spread_text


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


def comparisons(runs: Sequence[dict[str, Any]]) -> Any:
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
    :param comparison: as :func:`comparisons` returns it, for ``runs``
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
