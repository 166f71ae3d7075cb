"""
The grid of ``sb3-meso compare``: its algorithms, variants and envs checked against the zoo, its runs assembled
(:func:`build_grid`), checked that each can train within its budget and given each env's evaluation schedule
(:func:`plan_grid`), and their cost. The command line's items are parsed by :mod:`~sb3_meso.experiments.arguments`,
the schedule is :mod:`~sb3_meso.experiments.evaluation`'s, the checks :mod:`~sb3_meso.experiments.training_checks`'.

A wrong argument raises :class:`~sb3_meso.experiments.arguments.GridError` (:func:`validate_grid` lists every
problem instead); the command line (:mod:`sb3_meso.experiments.compare`) turns these into its messages and exit
statuses.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections import Counter
from collections.abc import Sequence
from typing import Any

from sb3_meso.experiments.arguments import GridError, did_you_mean, parse_per_env, zoo_algorithm_classes
from sb3_meso.experiments.budgets import EnvBudget, equal_budgets
from sb3_meso.experiments.evaluation import (
    DEFAULT_EVAL_FREQ,
    DEFAULT_N_EVAL_EPISODES,
    EvaluationPlan,
    episode_step_limits,
    evaluation_warnings,
    plan_evaluations,
)
from sb3_meso.experiments.spec import RunSpec
from sb3_meso.experiments.training_checks import cell_hyperparams, check_training, run_budget

DEFAULT_ALGOS = ("meso", "sac", "td3", "ppo")


DEFAULT_ENVS = ("Pendulum-v1",)


# Exact checkpoints of each run: at 10,000 steps the writes cost a small fraction of a percent of a run's time
# (benchmarks/checkpoint_cost.py), and a kill costs at most that many steps
DEFAULT_CHECKPOINT_FREQ = 10_000


ON_POLICY_ALGOS = frozenset({"ppo", "a2c", "trpo", "ars", "ppo_lstm"})


# Zoo hyperparameter-file keys that the zoo consumes itself (not constructor arguments)
ZOO_KEYS = frozenset(
    {
        "n_timesteps",
        "policy",
        "n_envs",
        "normalize",
        "normalize_kwargs",
        "frame_stack",
        "env_wrapper",
        "vec_env_wrapper",
        "callback",
        "env_kwargs",
        "monitor_kwargs",
        "noise_type",
        "noise_std",
    }
)


def _check_env(env_id: str) -> str | None:
    import gymnasium as gym

    from sb3_meso.zoo import register_meso_in_zoo

    register_meso_in_zoo()
    try:
        gym.spec(env_id)
    except gym.error.Error as error:
        return f"`envs`: {error}"
    return None


def labelled_overrides(
    hyperparams: dict[str, dict[str, Any]], variants: dict[str, tuple[str, dict[str, Any]]] | None = None
) -> dict[str, tuple[str, dict[str, Any]]]:
    """
    Each algorithm's and variant's name, with the algorithm it runs and the overrides it trains with: an
    algorithm's own, and for a variant its algorithm's overrides with the variant's own on top.
    """
    own = {algo: (algo, overrides) for algo, overrides in hyperparams.items()}
    return own | {name: (algo, {**hyperparams.get(algo, {}), **extra}) for name, (algo, extra) in (variants or {}).items()}


def validate_grid(
    algos: Sequence[str],
    envs: Sequence[str],
    hyperparams: dict[str, dict[str, Any]],
    variants: dict[str, tuple[str, dict[str, Any]]] | None = None,
) -> list[str]:
    """
    Everything wrong with a grid's algorithms, variants, environments and hyperparameter overrides, found before any
    run starts: unknown algorithms, unregistered environment ids (with the registry's "did you mean"), keys that the
    algorithm's constructor does not take, and MeSO values that MeSO's own checks refuse.

    :return: one message per problem (empty when the grid is valid)
    """
    errors = []
    classes = zoo_algorithm_classes()
    variants = variants or {}
    for field, algo in [*(("algos", a) for a in algos), *(("variants", a) for a, _ in variants.values())]:
        if algo not in classes:
            hint = did_you_mean(algo, classes)
            errors.append(f"`{field}`: unknown algorithm {algo!r}{hint}; known: {', '.join(sorted(classes))}")
    known = {name.lower() for name in classes}
    for name, (algo, _) in variants.items():
        # "sac=meso:beta=0" would label MeSO runs "sac" in the results and the report
        if name.lower() in known:
            errors.append(f"`variants`: the name {name!r} (a variant of {algo}) is an algorithm's name: give it its own")
    errors += [error for env_id in envs if (error := _check_env(env_id)) is not None]
    for label, (algo, overrides) in labelled_overrides(hyperparams, variants).items():
        if algo in classes and overrides:
            errors += hyperparameter_problems(label, algo, classes[algo], overrides)
    return sorted(set(errors), key=errors.index)


def hyperparameter_problems(label: str, algo: str, algo_class: type, overrides: dict[str, Any]) -> list[str]:
    """
    What is wrong with hyperparameter overrides of one algorithm (``compare``'s and ``train``'s ``--hyperparams``):
    keys that neither its constructor nor the zoo takes (with a "did you mean"), and values its own checks refuse
    (MeSO's ``check_parameters``).

    :param label: the name the runs go by (the algorithm, or a variant of it)
    :param algo: the algorithm
    :param algo_class: its class
    :param overrides: ``{key: value}``
    :return: one message per problem
    """
    problems = []
    accepted = set(inspect.signature(algo_class.__init__).parameters) - {"self", "env"}
    unknown = sorted(set(overrides) - accepted - ZOO_KEYS)
    if unknown:
        which = label if label == algo else f"{label} ({algo})"
        keys = ", ".join(f"{key!r}{did_you_mean(key, accepted | ZOO_KEYS)}" for key in unknown)
        problems.append(f"`hyperparams`: {which} does not take {keys}")
    check = getattr(algo_class, "check_parameters", None)
    if check is not None:
        problems += [f"`hyperparams`: {label}: {message}" for message in check(**overrides)]
    return problems


def unrunnable_here(
    hyperparams: dict[str, dict[str, Any]], variants: dict[str, tuple[str, dict[str, Any]]] | None = None
) -> list[str]:
    """
    Settings that this machine cannot run, for a grid whose runs run here (the local backend): ``bf16_matmul=True``
    on a CPU without bf16 matrix instructions, where every such run would fail after the others had trained.

    :return: one message per algorithm or variant that asks for it (empty when all can run)
    """
    import torch as th

    if th.ops.mkldnn._is_mkldnn_bf16_supported():
        return []
    return [
        f"`hyperparams`: {label}: bf16_matmul=True, but this machine's CPU has no bf16 matrix instructions (AMX or "
        "AVX-512-BF16), so its runs would fail; run the grid on a CPU that has them (or on dask workers that do)"
        for label, (_, overrides) in labelled_overrides(hyperparams, variants).items()
        if overrides.get("bf16_matmul") is True
    ]


@dataclasses.dataclass(frozen=True)
class GridPlan:
    """
    A grid checked against the hyperparameters its runs will use (:func:`plan_grid`).

    :param specs: the runs, with their env's evaluation schedule
    :param evaluations: each env's evaluation schedule
    :param refusals: why the grid cannot run as given (empty when it can)
    :param warnings: what is unusual about it, and runs anyway
    :param budgets: each env's budget, the same for all its runs (:func:`~sb3_meso.experiments.budgets.equal_budgets`)
    :param hyperparams: each cell's hyperparameters, ``{(label, env_id): hyperparameters}``, where the zoo finds them
    """

    specs: list[RunSpec]
    evaluations: dict[str, EvaluationPlan]
    refusals: list[str]
    warnings: list[str]
    budgets: dict[str, EnvBudget] = dataclasses.field(default_factory=dict)
    hyperparams: dict[tuple[str, str], dict[str, Any]] = dataclasses.field(default_factory=dict)


def plan_grid(
    specs: Sequence[RunSpec],
    envs: Sequence[str],
    eval_freq: Sequence[str] | None = None,
    n_eval_episodes: int | None = None,
    allow_untrained: bool = False,
) -> GridPlan:
    """
    Give every run of an env one budget (:func:`~sb3_meso.experiments.budgets.equal_budgets`: the given one, or
    where none is, the zoo's largest among the env's algorithms, rounded up to whole collections), check the grid
    against the hyperparameters its runs will use, before any run starts (:func:`check_training`), and give each env
    its evaluation schedule (:func:`plan_evaluations`), the same for every algorithm.

    :param specs: the grid's runs (:func:`build_grid`; their budgets where ``0``, and their evaluation settings, are
        replaced)
    :param envs: the grid's environments
    :param eval_freq: ``--eval-freq`` items (``None``: chosen)
    :param n_eval_episodes: ``--n-eval-episodes`` (``None``: chosen)
    :param allow_untrained: run the runs that cannot train within their budget (``--allow-untrained``)
    :return: the runs, the schedules, the refusals and the warnings
    :raises GridError: an ``--eval-freq`` item is not ``N`` or ``ENV=N``
    """
    parse_per_env(eval_freq, envs, DEFAULT_EVAL_FREQ, "eval_freq", minimum=1)  # refused before the zoo is read
    cells = cell_hyperparams(specs)
    specs, equal = equal_budgets(specs, cells)
    resolved = {(spec.label, spec.env_id): spec for spec in specs}
    cells = {cell: (resolved[cell], hyperparams) for cell, (_, hyperparams) in cells.items()}
    refusals, warnings = check_training(specs, cells, allow_untrained)
    env_budgets: dict[str, set[int]] = {env: set() for env in envs}
    n_envs: dict[str, dict[str, int]] = {env: {} for env in envs}
    for (label, env), (spec, hyperparams) in cells.items():
        if budget := run_budget(spec, hyperparams):
            env_budgets[env].add(budget)
        n_envs[env][label] = int(hyperparams.get("n_envs", 1))
    for spec in specs:  # a run whose hyperparameters the zoo cannot find still has its given budget
        if (spec.label, spec.env_id) not in cells and spec.n_timesteps:
            env_budgets[spec.env_id].add(spec.n_timesteps)
    budgets = {env: min(values) for env, values in env_budgets.items() if values}
    evaluations = plan_evaluations(eval_freq, n_eval_episodes, envs, budgets, episode_step_limits(envs), n_envs)
    evaluations = {
        env: dataclasses.replace(plan, budgets_differ=len(env_budgets[env]) > 1) for env, plan in evaluations.items()
    }
    warnings += evaluation_warnings(evaluations, n_envs)
    planned = [
        dataclasses.replace(
            spec, eval_freq=evaluations[spec.env_id].eval_freq, n_eval_episodes=evaluations[spec.env_id].n_eval_episodes
        )
        for spec in specs
    ]
    hyperparams = {cell: hyperparams for cell, (_, hyperparams) in cells.items()}
    return GridPlan(planned, evaluations, refusals, warnings, equal, hyperparams)


def build_grid(
    algos: Sequence[str],
    envs: Sequence[str],
    seeds: dict[str, list[int]],
    n_timesteps: dict[str, int],
    eval_freq: dict[str, int],
    n_eval_episodes: int | dict[str, int] = DEFAULT_N_EVAL_EPISODES,
    n_threads: int = 1,
    hyperparams: dict[str, dict[str, Any]] | None = None,
    save_model: bool = True,
    tensorboard: bool = False,
    device: str = "auto",
    variants: dict[str, tuple[str, dict[str, Any]]] | None = None,
    checkpoint_freq: int = 0,
) -> list[RunSpec]:
    """
    The grid's runs, most expensive first (so the last runs of a parallel grid are short ones).

    :param algos: zoo algorithm names
    :param envs: environment ids
    :param seeds: seeds per algorithm
    :param n_timesteps: training budget per env (0 = the zoo's)
    :param eval_freq: evaluation interval per env, in env steps
    :param n_eval_episodes: episodes per evaluation, for every env or per env
    :param n_threads: torch threads per run
    :param hyperparams: overrides per algorithm
    :param save_model: save each trained model
    :param tensorboard: write TensorBoard logs
    :param device: torch device
    :param variants: ``{name: (algo, hyperparameter overrides)}`` (see :func:`parse_variants`), run with the base
        algorithm's overrides plus their own, and the seeds ``seeds[name]`` (default: the base algorithm's)
    :param checkpoint_freq: environment steps between a run's exact checkpoints (0: none)
    :return: the runs
    :raises GridError: two runs would share a run folder (a seed, algorithm or env given twice)
    """
    hyperparams = hyperparams or {}
    cells = [(algo, "", hyperparams.get(algo, {}), seeds[algo]) for algo in algos]
    cells += [
        (algo, name, {**hyperparams.get(algo, {}), **own}, seeds.get(name, seeds.get(algo, [])))
        for name, (algo, own) in (variants or {}).items()
    ]
    specs = [
        RunSpec(
            algo=algo,
            env_id=env,
            seed=seed,
            n_timesteps=n_timesteps[env],
            eval_freq=eval_freq[env],
            n_eval_episodes=n_eval_episodes[env] if isinstance(n_eval_episodes, dict) else n_eval_episodes,
            n_threads=n_threads,
            hyperparams=tuple(sorted(overrides.items())),
            save_model=save_model,
            tensorboard=tensorboard,
            device=device,
            variant=variant,
            checkpoint_freq=checkpoint_freq,
        )
        for env in envs
        for algo, variant, overrides, cell_seeds in cells
        for seed in cell_seeds
    ]
    if duplicates := duplicate_runs(specs):
        raise GridError("; ".join(duplicates))
    return sorted(specs, key=estimated_cost, reverse=True)


def duplicate_runs(specs: Sequence[RunSpec]) -> list[str]:
    """
    Runs of a grid that would share a run folder: two processes in one folder corrupt it (a seed, an algorithm or
    an env given twice, or two ids that name one folder).

    :return: one message per shared folder (empty when every run has its own)
    """
    counts = Counter(spec.relative_dir() for spec in specs)
    names = {spec.relative_dir(): spec.name for spec in specs}
    return [
        f"{names[folder]} is asked for {count} times (check `seeds`, `algo_seeds`, `algos`, `envs`): one run folder "
        "holds one run"
        for folder, count in counts.items()
        if count > 1
    ]


def estimated_cost(spec: RunSpec) -> float:
    """
    Relative cost of a run, to order the grid and estimate the time left.

    :param spec: the run
    :return: its budget (to its stage, with ``until``), weighted by 4 for off-policy algorithms (one gradient step per
        env step)
    """
    steps = spec.n_timesteps or 1_000_000
    if spec.until:
        steps = min(steps, spec.until)
    return steps * (1.0 if spec.algo in ON_POLICY_ALGOS else 4.0)
