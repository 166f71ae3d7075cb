"""
What a grid costs: before it runs, its runs, environment steps, gradient steps and hours, from the step times
``docs/performance.md`` measured (:func:`grid_cost`); while it runs, the time its unfinished runs still take, from
the rates its finished runs measured (:func:`time_left`). Both place the runs on the workers as the local backend
does, in the grid's order, each taken by the first worker free (:func:`schedule_length`).
"""

from __future__ import annotations

import dataclasses
import heapq
import math
from collections.abc import Mapping, Sequence
from typing import Any

from sb3_meso.experiments.evaluation import EvaluationPlan
from sb3_meso.experiments.spec import RunSpec
from sb3_meso.experiments.training_checks import setting

# One run on one torch thread, from docs/performance.md (a quiet 2-vCPU Xeon): SB3 SAC's gradient step on
# HalfCheetah-v5 sizes (2x256 networks) took 10.25 ms at batch 256 and 29.73 ms at batch 1024, a fixed part and a
# part per sample; its whole learn() ran 88.8 steps/s, about 1 ms an environment step beyond its gradient step; the
# first compiled step took 11-15 s from a cold cache, about what a run's start (a process, its imports) costs too.
GRADIENT_STEP_FIXED_S = 3.76e-3
GRADIENT_STEP_PER_SAMPLE_S = 2.54e-5
ENV_STEP_S = 1.0e-3
RUN_START_S = 15.0

# What the figures are, said with every estimate
BASIS = (
    "docs/performance.md's step times on one torch thread of a quiet 2-vCPU Xeon: a gradient step of 2x256 networks "
    f"{1e3 * GRADIENT_STEP_FIXED_S:.2f} ms + {1e6 * GRADIENT_STEP_PER_SAMPLE_S:.1f} us per sample of the batch, "
    f"{1e3 * ENV_STEP_S:.0f} ms an env step, {RUN_START_S:.0f} s a run to start; a loaded machine, larger networks or "
    "several threads per run change it"
)


@dataclasses.dataclass(frozen=True)
class RunCost:
    """
    What one run still has to do.

    :param spec: the run
    :param env_steps: its training steps left
    :param eval_steps: the env steps its evaluations left take at most
    :param gradient_steps: its gradient steps left
    :param batch_size: the samples of each gradient step
    """

    spec: RunSpec
    env_steps: int
    eval_steps: int
    gradient_steps: int
    batch_size: int

    @property
    def seconds(self) -> float:
        """Its time on one torch thread, by the figures of :data:`BASIS`."""
        step = GRADIENT_STEP_FIXED_S + GRADIENT_STEP_PER_SAMPLE_S * self.batch_size
        return RUN_START_S + (self.env_steps + self.eval_steps) * ENV_STEP_S + self.gradient_steps * step


@dataclasses.dataclass(frozen=True)
class GridCost:
    """
    What a grid still has to do, and its time on this machine.

    :param runs: the runs with something left to do, in the grid's order
    :param n_done: the runs that have nothing left (finished, or paused at their stage)
    :param n_workers: the runs that run at a time
    """

    runs: list[RunCost]
    n_done: int
    n_workers: int

    @property
    def wall_seconds(self) -> float:
        """The grid's time with :attr:`n_workers` runs at a time."""
        return schedule_length([run.seconds for run in self.runs], self.n_workers)

    def describe(self) -> str:
        """:return: one line: the runs, their steps and hours, and what the estimate is based on."""
        done = f" ({self.n_done} more have nothing left)" if self.n_done else ""
        env_steps = sum(run.env_steps for run in self.runs)
        eval_steps = sum(run.eval_steps for run in self.runs)
        gradient_steps = sum(run.gradient_steps for run in self.runs)
        run_hours = sum(run.seconds for run in self.runs) / 3600
        return (
            f"estimated compute: {len(self.runs)} runs{done}, {env_steps:,} env steps (and at most {eval_steps:,} "
            f"evaluating), {gradient_steps:,} gradient steps: {run_hours:.2f} run-hours, about "
            f"{self.wall_seconds / 3600:.2f} h with {self.n_workers} run{'s' if self.n_workers != 1 else ''} at a time "
            f"(from {BASIS})"
        )


def gradient_steps(algo_class: type, hyperparams: Mapping[str, Any], steps: int, episode_steps: int | None) -> tuple[int, int]:
    """
    The gradient steps a run makes in its first ``steps`` environment steps, as SB3 schedules them: off-policy,
    ``gradient_steps`` per collection (``-1``: one per step collected) after ``learning_starts``; on-policy,
    ``n_epochs`` passes of minibatches of ``batch_size`` over each rollout (one pass of one batch without them).

    :param algo_class: the run's algorithm
    :param hyperparams: its hyperparameters
    :param steps: environment steps
    :param episode_steps: the env's step limit, the length of a ``train_freq`` counted in episodes (``None``: 1000)
    :return: the count (0 for an algorithm that makes no gradient steps, as ARS), and the samples of each
    """
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
    from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

    n_envs = int(hyperparams.get("n_envs", 1))
    if issubclass(algo_class, OffPolicyAlgorithm):
        train_freq = setting(algo_class, hyperparams, "train_freq")
        frequency, unit = (train_freq, "step") if isinstance(train_freq, int) else tuple(train_freq)
        collected = int(frequency) * n_envs * (1 if unit == "step" else episode_steps or 1000)
        learning_starts = int(setting(algo_class, hyperparams, "learning_starts") or 0)
        per_collection = setting(algo_class, hyperparams, "gradient_steps")
        per_collection = 1 if per_collection is None else int(per_collection)
        updates = max(0, steps - learning_starts) // collected
        batch_size = int(setting(algo_class, hyperparams, "batch_size") or 1)
        return updates * (per_collection if per_collection >= 0 else collected), batch_size
    if issubclass(algo_class, OnPolicyAlgorithm):
        rollout = int(setting(algo_class, hyperparams, "n_steps")) * n_envs
        batch_size = int(setting(algo_class, hyperparams, "batch_size") or rollout)
        epochs = int(setting(algo_class, hyperparams, "n_epochs") or 1)
        return math.ceil(steps / rollout) * epochs * math.ceil(rollout / batch_size), batch_size
    return 0, 0


def run_cost(
    spec: RunSpec, algo_class: type | None, hyperparams: Mapping[str, Any], evaluation: EvaluationPlan, reached: int = 0
) -> RunCost:
    """
    What a run still has to do: from ``reached`` to its stage (``until``) or its budget.

    :param spec: the run, with its budget
    :param algo_class: its algorithm (``None``: unknown, no gradient steps counted)
    :param hyperparams: its hyperparameters (``{}``: the zoo finds none)
    :param evaluation: its env's evaluation schedule
    :param reached: the step it was paused at (0: it starts from the beginning)
    :return: its steps left
    """
    budget = spec.n_timesteps or int(float(hyperparams.get("n_timesteps", 0) or 0))
    end = min(spec.until, budget) if spec.until else budget
    episode_steps = evaluation.episode_steps
    grads, batch_size = 0, 0
    if algo_class is not None and hyperparams:
        grads, batch_size = gradient_steps(algo_class, hyperparams, end, episode_steps)
        grads -= gradient_steps(algo_class, hyperparams, reached, episode_steps)[0]
    share = (end - reached) / budget if budget else 0.0
    return RunCost(spec, max(0, end - reached), round((evaluation.eval_steps or 0) * share), max(0, grads), batch_size)


def grid_cost(
    specs: Sequence[RunSpec],
    hyperparams: Mapping[tuple[str, str], Mapping[str, Any]],
    evaluations: Mapping[str, EvaluationPlan],
    n_workers: int,
    reached: Mapping[tuple[str, str, int], int | None] | None = None,
) -> GridCost:
    """
    What a grid still has to do.

    :param specs: the grid's runs, in the order they start
    :param hyperparams: each cell's hyperparameters, ``{(label, env_id): hyperparameters}``
    :param evaluations: each env's evaluation schedule
    :param n_workers: the runs that run at a time
    :param reached: ``{run key: step}`` of the runs the results folder already holds: a finished run's budget, a
        paused run's stage (``None``: it has to start again)
    :return: the runs left, with their steps and time
    """
    from sb3_meso.experiments.arguments import zoo_algorithm_classes

    classes = zoo_algorithm_classes()
    reached = reached or {}
    runs, n_done = [], 0
    for spec in specs:
        cost = run_cost(
            spec,
            classes.get(spec.algo),
            hyperparams.get((spec.label, spec.env_id), {}),
            evaluations[spec.env_id],
            reached.get(spec.key) or 0,
        )
        if cost.env_steps:
            runs.append(cost)
        else:
            n_done += 1
    return GridCost(runs, n_done, n_workers)


def schedule_length(durations: Sequence[float], n_workers: int, busy: Sequence[float] = ()) -> float:
    """
    The time runs take on ``n_workers`` workers, started in order, each by the first worker free (as the local
    backend starts them), after the runs in flight.

    :param durations: the time of each run not started, in the order they start
    :param n_workers: the runs that run at a time
    :param busy: the time each run in flight still takes
    :return: the time until the last run ends
    """
    free = [*busy, *[0.0] * max(0, n_workers - len(busy))]
    heapq.heapify(free)
    for duration in durations:
        heapq.heappush(free, heapq.heappop(free) + duration)
    return max(free, default=0.0)


def time_left(
    pending: Sequence[tuple[str, float]],
    running: Sequence[tuple[str, float, float]],
    finished: Sequence[tuple[str, float, float]],
    n_workers: int,
) -> float | None:
    """
    The time a grid's unfinished runs still take, from the rates its finished runs measured: each run's time is its
    relative cost (:func:`~sb3_meso.experiments.grid.estimated_cost`) at the seconds per unit of cost of the
    finished runs of its algorithm or variant, or of all finished runs where none of its own has finished; a run in
    flight has already spent its seconds so far.

    :param pending: ``(label, cost)`` of each run not started, in the order they start
    :param running: ``(label, cost, seconds so far)`` of each run in flight
    :param finished: ``(label, cost, seconds it took)`` of each run finished in this invocation
    :param n_workers: the runs that run at a time
    :return: seconds, or ``None`` before any run has finished (no rate measured yet)
    """
    total_cost = sum(cost for _, cost, _ in finished)
    if not total_cost:
        return None
    overall = sum(seconds for _, _, seconds in finished) / total_cost
    costs: dict[str, float] = {}
    seconds: dict[str, float] = {}
    for label, cost, took in finished:
        costs[label] = costs.get(label, 0.0) + cost
        seconds[label] = seconds.get(label, 0.0) + took
    rates = {label: seconds[label] / cost for label, cost in costs.items() if cost}

    def expected(label: str, cost: float) -> float:
        return cost * rates.get(label, overall)

    busy = [max(0.0, expected(label, cost) - spent) for label, cost, spent in running]
    return schedule_length([expected(label, cost) for label, cost in pending], n_workers, busy)
