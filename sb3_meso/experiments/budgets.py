"""
One training budget per env, the same for every algorithm and variant of a grid (:func:`equal_budgets`): the
given ``n_timesteps``, or, where an env has none, the largest of the zoo's budgets among the env's algorithms,
rounded up to a whole number of every run's collection (an on-policy rollout, an off-policy ``train_freq`` x
``n_envs``), which SB3 completes even past a budget. No algorithm then trains less than the zoo tuned it for, and
none trains more than the others.

Library messages name the grid's settings by their field names in backquotes (`` `n_timesteps` ``); the command
line shows its options instead (:func:`~sb3_meso.experiments.arguments.as_options`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

from sb3_meso.experiments.arguments import zoo_algorithm_classes
from sb3_meso.experiments.spec import RunSpec
from sb3_meso.experiments.training_checks import run_budget, steps_per_collection


@dataclasses.dataclass(frozen=True)
class EnvBudget:
    """
    The budget every run of one env trains, and the zoo's budgets it replaces.

    :param env_id: the env
    :param n_timesteps: the budget of each of its runs
    :param given: the budget was given (`` `n_timesteps` ``), not chosen by the rule
    :param zoo_budgets: each algorithm's or variant's budget in its hyperparameter file (where it has one)
    :param collections: the steps of each run's collection, where it is longer than one step (the rounding's reason)
    """

    env_id: str
    n_timesteps: int
    given: bool
    zoo_budgets: dict[str, int]
    collections: dict[str, int] = dataclasses.field(default_factory=dict)

    def describe(self) -> str:
        """:return: one line: the budget, how it was chosen, and each algorithm whose zoo budget differs from it."""
        line = f"budget on {self.env_id}: {self.n_timesteps} steps for every algorithm"
        if self.given:
            line += " (`n_timesteps` as given)"
        else:
            largest = max(self.zoo_budgets.values())
            owners = ", ".join(sorted(label for label, steps in self.zoo_budgets.items() if steps == largest))
            line += f" (the largest zoo budget, {largest} ({owners})"
            if self.n_timesteps != largest:
                rounding = ", ".join(f"{label}'s {steps}" for label, steps in sorted(self.collections.items()))
                line += f", rounded up to a whole number of {rounding}-step collections, which SB3 completes"
            line += "; give `n_timesteps` to choose another)"
        differ = {label: steps for label, steps in sorted(self.zoo_budgets.items()) if steps != self.n_timesteps}
        if differ:
            line += "; the zoo's budget differs for " + ", ".join(f"{label} ({steps})" for label, steps in differ.items())
        return line


def equal_budgets(
    specs: Sequence[RunSpec], cells: dict[tuple[str, str], tuple[RunSpec, dict[str, Any]]]
) -> tuple[list[RunSpec], dict[str, EnvBudget]]:
    """
    Give every run of an env one budget: its given ``n_timesteps``, or where it has none (``0``), the largest of
    the zoo's budgets among the env's cells, rounded up to a multiple of every cell's collection.

    :param specs: the grid's runs
    :param cells: their hyperparameters (:func:`~sb3_meso.experiments.training_checks.cell_hyperparams`)
    :return: the runs with their budgets, and each env's budget (an env none of whose cells the zoo finds, and
        whose budget is not given, is left out, its runs keeping ``0``)
    """
    classes = zoo_algorithm_classes()
    zoo_budgets: dict[str, dict[str, int]] = {}
    collections: dict[str, dict[str, int]] = {}
    given: dict[str, int] = {}
    for spec in specs:
        if spec.n_timesteps:
            given[spec.env_id] = spec.n_timesteps
    for (label, env), (spec, hyperparams) in cells.items():
        if zoo_budget := run_budget(dataclasses.replace(spec, n_timesteps=0), hyperparams):
            zoo_budgets.setdefault(env, {})[label] = zoo_budget
        algo_class = classes.get(spec.algo)
        collection = None if algo_class is None else steps_per_collection(algo_class, hyperparams)
        if collection is not None and collection[0] > 1:
            collections.setdefault(env, {})[label] = collection[0]
    budgets = {}
    for env in dict.fromkeys(spec.env_id for spec in specs):
        if env in given:
            budgets[env] = EnvBudget(env, given[env], True, zoo_budgets.get(env, {}))
        elif zoo_budgets.get(env):
            multiple = math.lcm(1, *collections.get(env, {}).values())
            steps = -(-max(zoo_budgets[env].values()) // multiple) * multiple
            budgets[env] = EnvBudget(env, steps, False, zoo_budgets[env], collections.get(env, {}))
    resolved = [
        dataclasses.replace(spec, n_timesteps=budgets[spec.env_id].n_timesteps) if spec.env_id in budgets else spec
        for spec in specs
    ]
    return resolved, budgets
