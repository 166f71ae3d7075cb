"""
Whether each run of a grid can train within its budget, read from the hyperparameters it will use: an off-policy
``learning_starts`` below the budget, a rollout that divides it (:func:`check_training`).
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Mapping, Sequence
from typing import Any

from sb3_meso.experiments.arguments import zoo_algorithm_classes
from sb3_meso.experiments.spec import RunSpec, zoo_hyperparams


def cell_hyperparams(specs: Sequence[RunSpec]) -> dict[tuple[str, str], tuple[RunSpec, dict[str, Any]]]:
    """
    The hyperparameters each cell (algorithm or variant x env) of a grid will train with, read from the zoo before
    any run starts (:func:`~sb3_meso.experiments.spec.zoo_hyperparams`; the seeds of a cell share them).

    :param specs: the grid's runs
    :return: ``{(label, env_id): (a run of the cell, its hyperparameters)}``, without the cells whose hyperparameters
        the zoo cannot find (their runs fail, saying why)
    """
    cells: dict[tuple[str, str], tuple[RunSpec, dict[str, Any]]] = {}
    read: set[tuple[str, str]] = set()
    for spec in specs:
        if (spec.label, spec.env_id) in read:
            continue
        read.add((spec.label, spec.env_id))
        hyperparams = zoo_hyperparams(spec)
        if hyperparams is not None:
            cells[spec.label, spec.env_id] = (spec, hyperparams)
    return cells


def run_budget(spec: RunSpec, hyperparams: dict[str, Any]) -> int:
    """
    :param spec: a run
    :param hyperparams: its hyperparameters (:func:`cell_hyperparams`)
    :return: the environment steps it is to train: its ``n_timesteps``, or its hyperparameter file's (0 if neither)
    """
    try:
        return spec.n_timesteps or int(float(hyperparams.get("n_timesteps", 0)))
    except (TypeError, ValueError):
        return 0


def setting(algo_class: type, hyperparams: Mapping[str, Any], key: str) -> Any:
    """
    A hyperparameter of a run: its value in ``hyperparams``, or the algorithm's default.

    :param algo_class: the run's algorithm
    :param hyperparams: its hyperparameters
    :param key: the hyperparameter
    :return: the value (``None``: neither gives one)
    """
    if key in hyperparams:
        return hyperparams[key]
    parameter = inspect.signature(algo_class.__init__).parameters.get(key)
    return None if parameter is None or parameter.default is inspect.Parameter.empty else parameter.default


def steps_per_collection(algo_class: type, hyperparams: dict[str, Any]) -> tuple[int, str] | None:
    """
    The environment steps a run collects between two updates, which SB3 completes even past the budget, with how
    they come about: an on-policy rollout (``n_steps`` x ``n_envs``), or an off-policy ``train_freq`` in steps
    times ``n_envs``.

    :param algo_class: the run's algorithm
    :param hyperparams: its hyperparameters (:func:`cell_hyperparams`)
    :return: ``(steps, explanation)``, or ``None`` where it is not a fixed number of steps (a ``train_freq`` in
        episodes, an algorithm that is neither on- nor off-policy)
    """
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
    from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

    n_envs = int(hyperparams.get("n_envs", 1))
    if issubclass(algo_class, OnPolicyAlgorithm):
        n_steps = int(setting(algo_class, hyperparams, "n_steps"))
        return n_steps * n_envs, f"its rollouts are n_steps {n_steps} x n_envs {n_envs} = {n_steps * n_envs} steps"
    if issubclass(algo_class, OffPolicyAlgorithm):
        train_freq = setting(algo_class, hyperparams, "train_freq")
        frequency, unit = (train_freq, "step") if isinstance(train_freq, int) else tuple(train_freq)
        if unit != "step" or frequency * n_envs == 1:
            return None
        return frequency * n_envs, (
            f"it collects train_freq {frequency} x n_envs {n_envs} = {frequency * n_envs} steps between updates"
        )
    return None


def _rollout_fix(label: str, algo: str, key: str, value: int) -> str:
    """The setting of one hyperparameter of a cell: ``hyperparams`` for an algorithm, ``variants`` for a variant."""
    return f"`hyperparams` {algo}:{key}={value}" if label == algo else f"`variants` {label}={algo}:{key}={value}"


def _n_steps_dividing(budget: int, n_envs: int, n_steps: int) -> int | None:
    """The ``n_steps`` closest to ``n_steps`` whose rollout (``n_steps * n_envs``) divides ``budget``, if one does."""
    if budget % n_envs:
        return None
    per_env = budget // n_envs
    divisors = [d for d in range(1, math.isqrt(per_env) + 1) if per_env % d == 0]
    candidates = {*divisors, *(per_env // d for d in divisors)}
    return min(candidates, key=lambda d: (abs(d - n_steps), -d))


def check_training(
    specs: Sequence[RunSpec],
    cells: dict[tuple[str, str], tuple[RunSpec, dict[str, Any]]],
    allow_untrained: bool = False,
) -> tuple[list[str], list[str]]:
    """
    What keeps a grid's runs from training within their budget, found from their hyperparameters before any run
    starts, so that every algorithm of a grid trains, stops at its budget, and is evaluated at the same steps:

    - a run that cannot train within its budget: an off-policy ``learning_starts`` at or above the budget (no
      gradient step), or a rollout (on-policy ``n_steps`` x ``n_envs``, off-policy ``train_freq`` x ``n_envs``)
      longer than the budget (SB3 completes it, past the budget, before the first update). ``allow_untrained``
      runs it anyway, with a warning;
    - a budget that is not a multiple of the run's rollout: SB3 completes the last rollout, training past the
      budget.

    :param specs: the grid's runs
    :param cells: their hyperparameters (:func:`cell_hyperparams`)
    :param allow_untrained: run the runs that cannot train (a warning instead of a refusal)
    :return: ``(refusals, warnings)``: one message per cell (algorithm or variant x env) of each
    """
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
    from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

    classes = zoo_algorithm_classes()
    n_envs_in_grid = len({spec.env_id for spec in specs})
    refusals: list[str] = []
    warnings: list[str] = []
    for (label, env), (spec, hyperparams) in cells.items():
        budget = run_budget(spec, hyperparams)
        algo_class = classes.get(spec.algo)
        if not budget or algo_class is None:
            continue
        run = f"{label} on {env}"

        def budget_option(steps: int, env: str = env) -> str:
            return f"`n_timesteps` {steps}" if n_envs_in_grid == 1 else f"`n_timesteps` {env}={steps}"

        untrained = None
        batch_size = setting(algo_class, hyperparams, "batch_size")
        if isinstance(batch_size, int | float) and not isinstance(batch_size, bool) and batch_size < 1:
            refusals.append(
                f"{run}: batch_size {batch_size} is below 1, so no gradient step could take a sample; give at least 1 "
                f"({_rollout_fix(label, spec.algo, 'batch_size', 256)})"
            )
            continue
        learning_starts = setting(algo_class, hyperparams, "learning_starts")
        collection = steps_per_collection(algo_class, hyperparams)
        n_envs = int(hyperparams.get("n_envs", 1))
        n_steps = None  # an on-policy n_steps whose rollouts divide the budget, to suggest
        if collection is not None and issubclass(algo_class, OnPolicyAlgorithm):
            n_steps = _n_steps_dividing(budget, n_envs, int(setting(algo_class, hyperparams, "n_steps")))
        if issubclass(algo_class, OffPolicyAlgorithm) and learning_starts is not None and learning_starts >= budget:
            learning_starts = int(learning_starts)
            untrained = (
                f"{run} cannot train within its budget: its learning_starts is {learning_starts}, not below its "
                f"{budget}-step budget, so it makes no gradient step; lower it "
                f"({_rollout_fix(label, spec.algo, 'learning_starts', max(1, budget // 10))}), give a larger budget "
                f"({budget_option(2 * learning_starts)})"
            )
        elif collection is not None and collection[0] > budget:
            steps, how = collection
            fix = f"shorten its rollouts ({_rollout_fix(label, spec.algo, 'n_steps', n_steps)}), " if n_steps else ""
            untrained = (
                f"{run} cannot train within its budget: {how}, longer than its {budget}-step budget, and SB3 updates "
                f"only after a whole one (it would run {steps} steps); {fix}give a budget of a whole number of them "
                f"({budget_option(steps)})"
            )
        if collection is not None and collection[0] <= budget and budget % collection[0]:
            steps, how = collection
            below, above = budget // steps * steps, -(-budget // steps) * steps
            fix = f", or rollouts that divide it ({_rollout_fix(label, spec.algo, 'n_steps', n_steps)})" if n_steps else ""
            options = f"the nearest are {below} and {above}: {budget_option(below)} or {budget_option(above)}"
            if spec.n_timesteps:
                refusals.append(
                    f"{run} would train past its budget: {how}, and SB3 completes the last one, so its {budget}-step "
                    f"budget would become {above} steps; give a budget that is a multiple of {steps} ({options}){fix}"
                )
            else:  # the zoo's own budget, which the zoo trains past as well
                warnings.append(
                    f"{run} trains {above} steps, past the zoo's {budget}-step budget: {how}, and SB3 completes the "
                    f"last one; to stop it at a budget, give one that is a multiple of {steps} ({options}){fix}"
                )
        if untrained is not None:
            if allow_untrained:
                warnings.append(f"{untrained.replace(' cannot train', ' will not train', 1)}; run anyway (`allow_untrained`)")
            else:
                refusals.append(f"{untrained}, or run it anyway (`allow_untrained`)")
    return refusals, warnings
