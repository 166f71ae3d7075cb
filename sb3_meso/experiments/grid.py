"""
The grid of ``sb3-meso compare``: its arguments parsed and checked before any run starts, its runs, and their cost.

A wrong argument raises :class:`GridError` (:func:`validate_grid` lists every problem instead); the command line
(:mod:`sb3_meso.experiments.compare`) turns these into its messages and exit statuses.
"""

from __future__ import annotations

import inspect
import math
import re
from collections import Counter
from collections.abc import Sequence
from typing import Any

import yaml
from rich.console import Console

from sb3_meso.experiments.runner import RunSpec

DEFAULT_ALGOS = ("meso", "sac", "td3", "ppo")
DEFAULT_ENVS = ("Pendulum-v1",)
DEFAULT_EVAL_FREQ = 10_000
# Exact checkpoints of each run: at 10,000 steps the writes cost a small fraction of a percent of a run's time
# (benchmarks/checkpoint_cost.py), and a kill costs at most that many steps
DEFAULT_CHECKPOINT_FREQ = 10_000
# Evaluations per run when --eval-freq is not given and its default exceeds a budget
EVALUATIONS_PER_SHORT_RUN = 20
ON_POLICY_ALGOS = frozenset({"ppo", "a2c", "trpo", "ars", "ppo_lstm"})
# A variant's name is a folder of the results layout: one plain component, never "." or ".."
VARIANT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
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


class GridError(ValueError):
    """A grid argument that cannot be used, or a grid that a results folder refuses."""


def parse_per_env(
    values: Sequence[str] | None, envs: Sequence[str], default: int, option: str, minimum: int = 1
) -> dict[str, int]:
    """
    Parse ``N`` (every env) and ``ENV=N`` (one env) items; ``N`` is a whole number (``1e4`` is accepted).

    :param values: the option's items
    :param envs: the grid's environments
    :param default: the value for envs not given
    :param option: the option's name, for error messages
    :param minimum: the smallest value an item may give
    :return: ``{env: value}``
    :raises GridError: an item is not ``N`` or ``ENV=N`` with ``ENV`` one of ``envs`` and ``N >= minimum``
    """
    result = dict.fromkeys(envs, default)
    for item in values or ():
        env, sep, number = item.rpartition("=")
        try:
            parsed = float(number)
        except ValueError:
            parsed = math.nan
        if not parsed.is_integer():  # "abc", "nan", "inf", "1.5": not a count of steps
            raise GridError(f"{option}: {item!r} is not N or ENV=N with N a whole number")
        value = int(parsed)
        if value < minimum:
            raise GridError(f"{option}: {item!r} must be at least {minimum}")
        if not sep:
            result = dict.fromkeys(envs, value)
        elif env not in result:
            raise GridError(f"{option}: {env!r} is not one of --envs {list(envs)}")
        else:
            result[env] = value
    return result


def parse_algo_seeds(values: Sequence[str] | None, algos: Sequence[str], seeds: Sequence[int]) -> dict[str, list[int]]:
    """
    Parse ``ALGO=S1,S2,...`` items that give one algorithm its own seeds.

    :param values: the option's items
    :param algos: the grid's algorithms
    :param seeds: the seeds of algorithms not given
    :return: ``{algo: seeds}``
    :raises GridError: an item is not ``ALGO=S1,S2,...`` with ``ALGO`` one of ``algos`` and integer seeds, or an
        algorithm gets a seed twice or a negative one
    """
    result = {algo: list(seeds) for algo in algos}
    for item in values or ():
        algo, sep, seed_list = item.partition("=")
        if not sep or algo not in result:
            raise GridError(f"--algo-seeds: {item!r} is not ALGO=S1,S2,... with ALGO one of --algos {list(algos)}")
        try:
            result[algo] = [int(s) for s in seed_list.split(",") if s]
        except ValueError:
            raise GridError(f"--algo-seeds: {item!r} has a seed that is not an integer") from None
    for algo, algo_seeds in result.items():
        # A seed given twice would put two runs in one folder; a negative one is refused by numpy's seeding
        option = "--algo-seeds" if values and any(item.startswith(f"{algo}=") for item in values) else "--seeds"
        if twice := sorted(seed for seed, count in Counter(algo_seeds).items() if count > 1):
            raise GridError(f"{option}: {algo} is given seed {', '.join(map(str, twice))} more than once")
        if negative := [seed for seed in algo_seeds if seed < 0]:
            raise GridError(f"{option}: {algo} is given the negative seed {', '.join(map(str, negative))}")
    return result


def check_counts(n_workers: int | None, n_threads: int | None, n_eval_episodes: int) -> list[str]:
    """
    What is wrong with the grid's counts, checked before the results folder's lock is taken.

    :param n_workers: ``--n-workers`` (``None``: the default)
    :param n_threads: ``--n-threads`` (``None``: the default)
    :param n_eval_episodes: ``--n-eval-episodes``
    :return: one message per count below 1
    """
    counts = {"--n-workers": n_workers, "--n-threads": n_threads, "--n-eval-episodes": n_eval_episodes}
    return [f"{option} must be at least 1, got {value}" for option, value in counts.items() if value is not None and value < 1]


def parse_hyperparams(
    values: Sequence[str] | None, algos: Sequence[str], errors: list[str] | None = None
) -> dict[str, dict[str, Any]]:
    """
    Parse ``ALGO:KEY=VALUE`` hyperparameter overrides (the value is read as YAML, like the zoo's files).

    :param values: the option's items
    :param algos: the grid's algorithms
    :param errors: where to append what is wrong (default: raise :class:`GridError` at the first)
    :return: ``{algo: {key: value}}``
    """
    result: dict[str, dict[str, Any]] = {algo: {} for algo in algos}
    for item in values or ():
        algo, _, _ = item.partition(":")
        parsed = _parse_override(item, "--hyperparams", item)
        if isinstance(parsed, str) or algo not in result:
            other = f"--hyperparams: {item!r} is for {algo!r}, not one of --algos {list(algos)}"
            message = parsed if isinstance(parsed, str) else other
            if errors is None:
                raise GridError(message)
            errors.append(message)
        else:
            result[algo].update(parsed)
    return result


def _parse_override(override: str, option: str, item: str) -> dict[str, Any] | str:
    """
    ``ALGO:KEY=VALUE`` read into ``{KEY: VALUE}`` (VALUE as YAML), or what is wrong with it.

    :param override: the ``ALGO:KEY=VALUE`` text
    :param option: the option it comes from, for the message
    :param item: the option's whole item, for the message
    :return: ``{KEY: VALUE}``, or the message
    """
    target, sep, value = override.partition("=")
    algo, colon, key = target.partition(":")
    form = "NAME=ALGO:KEY=VALUE" if option == "--variant" else "ALGO:KEY=VALUE"
    # name what is missing: "meso:" lacks its KEY, it is not a value that is not YAML
    if not colon:
        missing = "ALGO: before KEY" if sep else ":KEY=VALUE"
    elif not algo or not key:
        missing = "ALGO" if not algo else "KEY" if sep else "KEY=VALUE"
    else:
        missing = "" if sep else "=VALUE"
    if missing:
        return f"{option}: {item!r} is not {form} (no {missing})"
    try:
        return {key: yaml.safe_load(value)}
    except yaml.YAMLError as error:
        first_line = str(error).splitlines()[0]
        return f"{option}: the value of {item!r} is not valid YAML ({first_line})"


def parse_variants(
    values: Sequence[str] | None, algos: Sequence[str], errors: list[str] | None = None
) -> dict[str, tuple[str, dict[str, Any]]]:
    """
    Parse ``NAME=ALGO:KEY=VALUE`` items: a variant ``NAME`` of algorithm ``ALGO`` with one hyperparameter changed
    (repeat the item with the same ``NAME`` to change several). A variant runs besides ``--algos``, with the base
    algorithm's ``--hyperparams`` plus its own, and goes by ``NAME`` in the results folder and the report.

    :param values: the option's items
    :param algos: the grid's algorithms (a variant may not take one of their names; :func:`validate_grid` refuses
        every known algorithm's name)
    :param errors: where to append what is wrong (default: raise :class:`GridError` at the first)
    :return: ``{name: (algo, {key: value})}``
    """
    result: dict[str, tuple[str, dict[str, Any]]] = {}
    for item in values or ():
        name, sep, rest = item.partition("=")
        algo = rest.partition(":")[0]
        overrides = _parse_override(rest, "--variant", item)
        if not sep or not name:
            message = f"--variant: {item!r} is not NAME=ALGO:KEY=VALUE (no {'NAME' if sep else '=ALGO:KEY=VALUE'})"
        elif not VARIANT_NAME.fullmatch(name):
            message = (
                f"--variant: the name {name!r} is not a folder name: letters, digits and _ . - only, starting "
                "with a letter or digit"
            )
        elif name.lower() in map(str.lower, algos):
            message = f"--variant: the name {name!r} is one of --algos {list(algos)}: give the variant its own name"
        elif isinstance(overrides, str):
            message = overrides
        else:
            if name in result and result[name][0] != algo:
                message = f"--variant: {name!r} is given as a variant of both {result[name][0]!r} and {algo!r}"
            else:
                result.setdefault(name, (algo, {}))[1].update(overrides)
                continue
        if errors is None:
            raise GridError(message)
        errors.append(message)
    return result


def _algorithm_classes() -> dict[str, type]:
    from rl_zoo3.utils import ALGOS

    from sb3_meso.zoo import register_meso_in_zoo

    register_meso_in_zoo()
    return dict(ALGOS)


def _check_env(env_id: str) -> str | None:
    import gymnasium as gym

    from sb3_meso.zoo import register_meso_in_zoo

    register_meso_in_zoo()
    try:
        gym.spec(env_id)
    except gym.error.Error as error:
        return f"--envs: {error}"
    return None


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
    classes = _algorithm_classes()
    variants = variants or {}
    for option, algo in [*(("--algos", a) for a in algos), *(("--variant", a) for a, _ in variants.values())]:
        if algo not in classes:
            errors.append(f"{option}: unknown algorithm {algo!r} (known: {', '.join(sorted(classes))})")
    known = {name.lower() for name in classes}
    for name, (algo, _) in variants.items():
        # "sac=meso:beta=0" would label MeSO runs "sac" in the results and the report
        if name.lower() in known:
            errors.append(f"--variant: the name {name!r} (a variant of {algo}) is an algorithm's name: give it its own")
    errors += [error for env_id in envs if (error := _check_env(env_id)) is not None]
    variant_overrides = {name: (algo, {**hyperparams.get(algo, {}), **own}) for name, (algo, own) in variants.items()}
    for label, (algo, overrides) in {**{a: (a, o) for a, o in hyperparams.items()}, **variant_overrides}.items():
        if algo not in classes or not overrides:
            continue
        accepted = set(inspect.signature(classes[algo].__init__).parameters) - {"self", "env"}
        unknown = sorted(set(overrides) - accepted - ZOO_KEYS)
        if unknown:
            which = label if label == algo else f"{label} ({algo})"
            errors.append(f"--hyperparams: {which} does not take {', '.join(map(repr, unknown))}")
        check = getattr(classes[algo], "check_parameters", None)
        if check is not None:
            errors += [f"--hyperparams: {label}: {message}" for message in check(**overrides)]
    return sorted(set(errors), key=errors.index)


def eval_freq_per_env(
    values: Sequence[str] | None, envs: Sequence[str], n_timesteps: dict[str, int], console: Console | None = None
) -> dict[str, int]:
    """
    ``--eval-freq`` per env. Where the option is not given and its default exceeds a budget, an interval that gives
    about ``EVALUATIONS_PER_SHORT_RUN`` evaluations is used instead, so short grids still draw curves; where a given
    interval exceeds a budget, a warning says that only the final evaluation will be made.
    """
    eval_freq = parse_per_env(values, envs, DEFAULT_EVAL_FREQ, "--eval-freq", minimum=1)
    for env in envs:
        budget = n_timesteps[env]
        if not budget or eval_freq[env] <= budget:
            continue
        if values:
            message = f"--eval-freq {eval_freq[env]} exceeds the {budget}-step budget of {env}: only the final evaluation"
        else:
            eval_freq[env] = max(1, budget // EVALUATIONS_PER_SHORT_RUN)
            message = (
                f"the default --eval-freq {DEFAULT_EVAL_FREQ} exceeds the {budget}-step budget of {env}: "
                f"evaluating every {eval_freq[env]} steps instead"
            )
        (console or Console(stderr=True)).print(f"[yellow]warning[/yellow]: {message}", highlight=False, soft_wrap=True)
    return eval_freq


def build_grid(
    algos: Sequence[str],
    envs: Sequence[str],
    seeds: dict[str, list[int]],
    n_timesteps: dict[str, int],
    eval_freq: dict[str, int],
    n_eval_episodes: int = 5,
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
    :param n_eval_episodes: episodes per evaluation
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
            n_eval_episodes=n_eval_episodes,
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
        f"{names[folder]} is asked for {count} times (check --seeds, --algo-seeds, --algos, --envs): one run folder "
        "holds one run"
        for folder, count in counts.items()
        if count > 1
    ]


def estimated_cost(spec: RunSpec) -> float:
    """
    Relative cost of a run, to order the grid and estimate the time left.

    :param spec: the run
    :return: its budget, weighted by 4 for off-policy algorithms (one gradient step per env step)
    """
    steps = spec.n_timesteps or 1_000_000
    return steps * (1.0 if spec.algo in ON_POLICY_ALGOS else 4.0)
