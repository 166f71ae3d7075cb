"""
The runs a report reads: every verified finished or paused run of a results folder
(:class:`~sb3_meso.experiments.store.ResultsStore`), pooled into cells of one configuration, each read at its stage
of its schedule, as a :class:`Run` (the failed ones as a :class:`FailedRun`), built from its ``run.json`` here only.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_meso.evaluation_files import ACTION_DIFFS_FILE, EVALUATIONS_FILE
from sb3_meso.experiments.store import ResultsStore, StoredRun, differing_settings

# The columns of evaluations.csv the tables and figures read
REPORTED_COLUMNS = ("timesteps", "mean_return", "action_smoothness", "ctrl_reward", "policy_std", "q_min_mean")


# Final performance: the mean over the evaluations in the last FINAL_WINDOW of the steps a run is read at
FINAL_WINDOW = 0.1


@dataclass(frozen=True, eq=False)
class Run:
    """
    One usable finished or paused run as the report reads it (built by :func:`load_runs` only).

    :param env_id: its environment
    :param algo: the name the report gives it: its variant's (``meso-pathwise``), else its algorithm's
    :param zoo_algo: the algorithm it runs (a variant's base algorithm)
    :param seed: its seed
    :param path: its folder
    :param evaluations: its ``evaluations.csv`` (the :data:`REPORTED_COLUMNS` checked to be numbers), up to ``stage``
    :param action_diffs: its ``action_diffs.csv``, when present, with rows, and of an evaluation at or before ``stage``
    :param stage: the step it is read at
    :param reached: the step it reached (a finished run its budget or its last evaluation, a paused run its stage)
    :param n_timesteps: its budget, which its schedules follow
    :param paused: whether it is paused (``status`` ``paused``) rather than finished
    :param wall_time_s: its wall time (:func:`wall_time`)
    :param resumed_wall_time_s: the part of it after resumes (:func:`resumed_wall_time`; NaN: not known)
    :param stage_cpus: the CPU model of each of its recorded stages that names one
    :param trained_steps: the environment steps it recorded training (None: not recorded)
    :param gradient_steps: the gradient steps it recorded taking (None: not recorded)
    :param eval_freq: its evaluation interval (None: not recorded)
    :param learning_starts: its ``learning_starts`` hyperparameter (0 when it records none)
    :param started_at: when it started, as ``run.json`` records it (None: not recorded)
    """

    env_id: str
    algo: str
    zoo_algo: str
    seed: int
    path: Path
    evaluations: pd.DataFrame
    action_diffs: pd.DataFrame | None
    stage: int
    reached: int
    n_timesteps: int
    paused: bool = False
    wall_time_s: float = math.nan
    resumed_wall_time_s: float = 0.0
    stage_cpus: tuple[str, ...] = ()
    trained_steps: int | None = None
    gradient_steps: int | None = None
    eval_freq: int | None = None
    learning_starts: int = 0
    started_at: str | None = None

    @property
    def did_not_train(self) -> bool:
        """
        Whether it recorded that it took no gradient step: its last evaluation is an untrained policy's, not a result
        of training. A run that does not record it is not judged so.
        """
        return self.gradient_steps == 0


@dataclass(frozen=True)
class FailedRun:
    """
    A committed run that failed, as the report lists it.

    :param env_id: its environment
    :param algo: its algorithm, as ``run.json`` records it
    :param seed: its seed
    :param path: its folder
    :param error: the error it recorded (None: none recorded)
    :param started_at: when it started (None: not recorded)
    """

    env_id: str
    algo: str
    seed: int
    path: Path
    error: str | None = None
    started_at: str | None = None


def load_runs(
    results_dir: str | os.PathLike,
    at: int | None = None,
) -> tuple[list[Run], list[FailedRun], list[tuple[Path, list[str]]]]:
    """
    Read every run of a results folder through :class:`~sb3_meso.experiments.store.ResultsStore`, which checks
    each run's place in the layout and each finished or paused run's files against its integrity record and the
    step it reached; keep the cells whose runs share one configuration (:func:`_pool_cells`); and read each run at
    its stage (:func:`_at_stage`).

    :param results_dir: the folder ``sb3-meso compare`` wrote
    :param at: the step to read every run at (its evaluations up to it); default: per cell, the largest step that
        every run of the cell reached (a finished run reached its budget, a paused run the step it paused at)
    :return: the usable finished and paused runs, each at its stage, the failed runs, and what was left out (its
        folder and why): runs incomplete or damaged, cells whose runs have different settings, and runs that
        stopped before ``at``
    """
    finished, failed, incomplete = [], [], []
    for stored in ResultsStore(results_dir).runs():
        if stored.problems or stored.info is None:
            incomplete.append((stored.path, stored.problems))
            continue
        if not (stored.ok or stored.paused):
            failed.append(_failed_run(stored))
            continue
        try:
            evaluations = _read_numbers(stored.path / EVALUATIONS_FILE, REPORTED_COLUMNS)
            diffs_file = stored.path / ACTION_DIFFS_FILE
            diffs = _read_numbers(diffs_file, ("timesteps",)) if diffs_file.is_file() else None
        except (OSError, ValueError, pd.errors.ParserError) as error:
            incomplete.append((stored.path, [f"cannot be read: {type(error).__name__}: {error}"]))
            continue
        # A header without rows records no episode: the heatmap says so, as for a run without the file
        finished.append((_run(stored, evaluations, diffs if diffs is not None and len(diffs) else None), stored))
    pooled, mixed = _pool_cells(finished)
    staged, short = _at_stage(pooled, at)
    return staged, failed, incomplete + mixed + short


def _text(info: Mapping[str, Any], key: str) -> str | None:
    """A ``run.json`` value as text (None where it is missing or null)."""
    return None if info.get(key) is None else str(info[key])


def _failed_run(stored: StoredRun) -> FailedRun:
    """A failed stored run (its ``run.json`` passed the layout check, so its names and seed are there)."""
    info = stored.info or {}
    return FailedRun(
        env_id=info["env_id"],
        algo=info["algo"],
        seed=info["seed"],
        path=stored.path,
        error=_text(info, "error"),
        started_at=_text(info, "started_at"),
    )


def _run(stored: StoredRun, evaluations: pd.DataFrame, action_diffs: pd.DataFrame | None) -> Run:
    """A usable stored run with its files read, at the step it reached (its stage is set by :func:`_at_stage`)."""
    info = stored.info or {}
    reached = int(stored.reached or 0)
    if stored.ok:
        # A run that trained past its budget (a rollout longer than the rest) is read whole
        reached = max(reached, int(evaluations["timesteps"].max()))
    stages = info.get("stages") if isinstance(info.get("stages"), list) else []
    hyperparams = info.get("hyperparams")
    learning_starts = hyperparams.get("learning_starts", 0) if isinstance(hyperparams, dict) else 0
    return Run(
        env_id=info["env_id"],
        # A variant (e.g. meso-pathwise) goes by its own name; zoo_algo keeps the algorithm it runs
        algo=info.get("variant") or info["algo"],
        zoo_algo=info["algo"],
        seed=info["seed"],
        path=stored.path,
        evaluations=evaluations,
        action_diffs=action_diffs,
        stage=reached,
        reached=reached,
        n_timesteps=int(info["n_timesteps"]),
        paused=stored.paused,
        wall_time_s=wall_time(info),
        resumed_wall_time_s=resumed_wall_time(info),
        stage_cpus=tuple(str(s["cpu"]) for s in stages if isinstance(s, dict) and s.get("cpu")),
        trained_steps=_count(info.get("trained_steps")),
        gradient_steps=_count(info.get("gradient_steps")),
        eval_freq=info.get("eval_freq") or None,
        learning_starts=int(learning_starts) if _is_number(learning_starts) else 0,
        started_at=_text(info, "started_at"),
    )


def _at_stage(runs: Sequence[Run], at: int | None) -> tuple[list[Run], list[tuple[Path, list[str]]]]:
    """
    The runs read at their stage: ``at``, or by default each cell's largest step that all of its runs reached;
    each run's evaluations after it dropped, and its action differences kept only if they are of an evaluation
    at or before it (the file holds the latest evaluation's only). A run that reached less than ``at`` is left out.

    :return: the runs at their stage, and those left out (folder, why)
    """
    cell_stage: dict[tuple[str, str], int] = {}
    for run in runs:
        cell = (run.env_id, run.algo)
        cell_stage[cell] = min(cell_stage.get(cell, run.reached), run.reached)
    staged, short = [], []
    for run in runs:
        stage = at if at is not None else cell_stage[(run.env_id, run.algo)]
        if run.reached < stage:
            state = "paused" if run.paused else "finished"
            short.append((run.path, [f"{state} at step {run.reached}, before the stage {stage} (--at)"]))
            continue
        evaluations = run.evaluations
        diffs = run.action_diffs
        staged.append(
            dataclasses.replace(
                run,
                stage=stage,
                evaluations=evaluations[evaluations["timesteps"] <= stage].reset_index(drop=True),
                action_diffs=diffs if diffs is not None and diffs["timesteps"].max() <= stage else None,
            )
        )
    return staged, short


def final_window(run: Run) -> pd.DataFrame:
    """
    The evaluations of a run's last ``FINAL_WINDOW`` of steps: those at or after ``stage - FINAL_WINDOW * stage``
    (rounded to a step), where ``stage`` is the step the run is read at (its budget, or its stage); at least the last
    evaluation. At a stage of 100000 with an evaluation every 10000 steps: those at 90000 and 100000.
    """
    evaluations = run.evaluations
    stage = int(run.stage)
    window = evaluations[evaluations["timesteps"] >= stage - round(FINAL_WINDOW * stage)]
    return window if len(window) else evaluations.iloc[[-1]]


def final_return(run: Run) -> float:
    """A run's final return: its mean evaluation return over its final window (:func:`final_window`)."""
    return float(final_window(run)["mean_return"].mean())


def control_per_step(evaluation: pd.Series) -> float:
    """
    An evaluation's control reward per step: its mean episode sum of ``reward_ctrl`` over its mean episode length,
    which is the sum over all its episodes' steps over their number (episodes that fall early cost less in sum, not
    per step); NaN without a length.
    """
    length = float(evaluation.get("mean_ep_length", math.nan))
    return float(evaluation["ctrl_reward"]) / length if length > 0 else math.nan


def wall_time(info: Mapping[str, Any]) -> float:
    """
    A run's wall time from its ``run.json``: the sum over its recorded stages (every attempt: those that reached a
    pause or the end, and those a stop cut off, to the last step they recorded), else its ``wall_time_s`` (runs
    written before stages were recorded; the time of their last attempt only).
    """
    stages = _timed_stages(info)
    return float(sum(s["wall_time_s"] for s in stages)) if stages else float(info["wall_time_s"])


def resumed_wall_time(info: Mapping[str, Any]) -> float:
    """
    The part of :func:`wall_time` spent in attempts that continued the run from a checkpoint (after a pause or a
    stop); NaN for a run that records a resume but no stages, whose earlier attempts' time is not known.
    """
    stages = _timed_stages(info)
    if not stages:
        return math.nan if info.get("resumed") else 0.0
    return float(sum(s["wall_time_s"] for s in stages if s.get("from_step", 0) > 0))


def _timed_stages(info: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    """A run's stage records, if every one of them has its wall time (else none: the sum would miss a part)."""
    stages = info.get("stages")
    if isinstance(stages, list) and stages and all(isinstance(s, dict) and _is_number(s.get("wall_time_s")) for s in stages):
        return stages
    return []


def machines_text(runs: Sequence[Run]) -> str:
    """The CPU models the runs' recorded stages ran on, with how many stages each: ``AMD EPYC (12 stages)``."""
    counts: dict[str, int] = defaultdict(int)
    for run in runs:
        for cpu in run.stage_cpus:
            counts[cpu] += 1
    return "; ".join(f"{cpu} ({n} stage{'s' * (n > 1)})" for cpu, n in sorted(counts.items()))


def stage_text(runs: Sequence[Run]) -> str:
    """
    Where the runs are read in their schedules: ``at 200000 of 1000000 steps (20% of each run's schedule)``, or, when
    cells differ, each stage and budget; empty when every run is read at its whole budget.
    """
    stages = sorted({(r.stage, r.n_timesteps) for r in runs})
    if all(stage >= budget for stage, budget in stages):
        return ""
    if len(stages) == 1:
        ((stage, budget),) = stages
        return f"at {stage} of {budget} steps ({stage / budget:.0%} of each run's schedule)"
    return "at " + ", ".join(f"{stage} of {budget}" for stage, budget in stages) + " steps of the runs' schedules"


def _read_numbers(path: Path, columns: Sequence[str]) -> pd.DataFrame:
    """
    A CSV file of a run, with ``columns`` checked to be there and to hold numbers: none infinite, and the steps and
    returns none missing.

    :raises ValueError: naming the file and the columns that are not
    """
    table = pd.read_csv(path)
    bad = [name for name in columns if name not in table or not pd.api.types.is_numeric_dtype(table[name])]
    if bad:
        raise ValueError(f"{path.name}: column(s) {', '.join(bad)} missing or not numbers")
    # A measure may be missing (NaN: no reward_ctrl, no critic), never infinite; the steps and returns never missing
    infinite = [name for name in columns if np.isinf(table[name].to_numpy(dtype=np.float64)).any()]
    missing = [name for name in ("timesteps", "mean_return") if name in columns and table[name].isna().any()]
    if infinite or missing:
        what = [f"{name} infinite" for name in infinite] + [f"{name} missing (NaN)" for name in missing]
        raise ValueError(f"{path.name}: {', '.join(what)} in some row")
    return table


def _pool_cells(runs: Sequence[tuple[Run, StoredRun]]) -> tuple[list[Run], list[tuple[Path, list[str]]]]:
    """
    The runs whose cell (environment and algorithm or variant) holds one configuration, and the cells that mix
    several: the runs of such a cell are not averaged into one row (nothing says which configuration is the cell's),
    but left out, listed with each setting that differs and which seeds have which value.

    :param runs: the usable finished runs (as :func:`load_runs` returns them) with their stored run
    :return: the runs of one-configuration cells, in the given order, and the mixed cells (folder, why)
    """
    cells: dict[tuple[str, str], list[tuple[Run, dict[str, str]]]] = defaultdict(list)
    for run, stored in runs:
        cells[(run.env_id, run.algo)].append((run, stored.settings))
    mixed, refused = [], set()
    for cell, group in cells.items():
        differing = differing_settings(*(settings for _, settings in group))
        if not differing:
            continue
        refused.add(cell)
        details = []
        for key in differing:
            seeds: dict[str | None, list[str]] = defaultdict(list)
            for run, settings in sorted(group, key=lambda pair: pair[0].seed):
                seeds[settings.get(key)].append(str(run.seed))
            values = [
                f"{(value or '(not recorded)')[:60]} (seed{'s' * (len(s) > 1)} {' '.join(s)})" for value, s in seeds.items()
            ]
            details.append(f"{key}: {', '.join(values)}")
        reason = f"{len(group)} runs with different settings, not pooled into one row: {'; '.join(details)}"
        mixed.append((group[0][0].path.parent, [reason]))
    return [run for run, _ in runs if (run.env_id, run.algo) not in refused], mixed


def _is_number(value: Any) -> bool:
    # JSON's true and false are not numbers, although Python's bool is an int
    return isinstance(value, int | float) and not isinstance(value, bool)


def _count(value: Any) -> int | None:
    """A ``run.json`` value that is a count (a whole number >= 0, not a bool), as an int; None for any other."""
    if _is_number(value) and math.isfinite(value) and value >= 0 and value == int(value):
        return int(value)
    return None
