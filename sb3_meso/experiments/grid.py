"""
The grid of ``sb3-meso compare``: its arguments parsed and checked before any run starts, its runs, and their cost;
the runs checked against the hyperparameters they will use (each trains, and stops at its budget), and each env's
evaluation schedule, the same for every algorithm and kept to a share of the training steps (:func:`plan_grid`).

A wrong argument raises :class:`GridError` (:func:`validate_grid` lists every problem instead); the command line
(:mod:`sb3_meso.experiments.compare`) turns these into its messages and exit statuses.
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import math
import re
from collections import Counter
from collections.abc import Iterable, Sequence
from typing import Any

import yaml

from sb3_meso.experiments.spec import RunSpec, zoo_hyperparams

DEFAULT_ALGOS = ("meso", "sac", "td3", "ppo")
DEFAULT_ENVS = ("Pendulum-v1",)
DEFAULT_EVAL_FREQ = 10_000
# Exact checkpoints of each run: at 10,000 steps the writes cost a small fraction of a percent of a run's time
# (benchmarks/checkpoint_cost.py), and a kill costs at most that many steps
DEFAULT_CHECKPOINT_FREQ = 10_000
# Evaluations per run when --eval-freq is not given and its default exceeds a budget
EVALUATIONS_PER_SHORT_RUN = 20
DEFAULT_N_EVAL_EPISODES = 5
# An automatic evaluation schedule costs at most this share of a run's training steps, each evaluation episode
# counted at the env's step limit (its most)
MAX_EVAL_SHARE = 0.25
# Evaluations (step 0 and the end included) an automatic schedule keeps before it runs fewer episodes per evaluation
MIN_EVALUATIONS = 5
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


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """
    The closest of ``choices`` to a mistyped ``word``, as a hint to append to a message.

    :param word: what was given
    :param choices: what it could have been
    :return: ``" (did you mean 'x'?)"``, or ``""`` where nothing is close
    """
    matches = difflib.get_close_matches(word, sorted(set(choices)), n=1)
    return f" (did you mean {matches[0]!r}?)" if matches else ""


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
        if not sep:
            raise GridError(f"--algo-seeds: {item!r} is not ALGO=S1,S2,... (no =)")
        if algo not in result:
            raise GridError(
                f"--algo-seeds: {item!r} is for {algo!r}, not one of --algos or --variant {list(algos)}"
                f"{did_you_mean(algo, algos)}"
            )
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
            message = parsed if isinstance(parsed, str) else _not_in_algos(item, algo, algos)
            if errors is None:
                raise GridError(message)
            errors.append(message)
        else:
            result[algo].update(parsed)
    return result


def _not_in_algos(item: str, algo: str, algos: Sequence[str]) -> str:
    """
    Why an override ``ALGO:KEY=VALUE`` whose ``ALGO`` is not in ``--algos`` is refused: a known algorithm that
    ``--algos`` leaves out (perhaps mistyped there), or an unknown name (perhaps mistyped here).

    :param item: the override
    :param algo: its ``ALGO``
    :param algos: the grid's algorithms
    :return: the message
    """
    known = _algorithm_classes()
    if algo in known:
        typos = [name for name in algos if name not in known and did_you_mean(name, [algo])]
        typo = f" ({typos[0]!r} there looks like a typo of {algo!r})" if typos else f": add {algo} to --algos"
        return f"--hyperparams: {item!r} is for {algo}, which is not in --algos {list(algos)}{typo}"
    return f"--hyperparams: {item!r} is for {algo!r}, not one of --algos {list(algos)}{did_you_mean(algo, [*algos, *known])}"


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
    classes = _algorithm_classes()
    variants = variants or {}
    for option, algo in [*(("--algos", a) for a in algos), *(("--variant", a) for a, _ in variants.values())]:
        if algo not in classes:
            hint = did_you_mean(algo, classes)
            errors.append(f"{option}: unknown algorithm {algo!r}{hint}; known: {', '.join(sorted(classes))}")
    known = {name.lower() for name in classes}
    for name, (algo, _) in variants.items():
        # "sac=meso:beta=0" would label MeSO runs "sac" in the results and the report
        if name.lower() in known:
            errors.append(f"--variant: the name {name!r} (a variant of {algo}) is an algorithm's name: give it its own")
    errors += [error for env_id in envs if (error := _check_env(env_id)) is not None]
    for label, (algo, overrides) in labelled_overrides(hyperparams, variants).items():
        if algo not in classes or not overrides:
            continue
        accepted = set(inspect.signature(classes[algo].__init__).parameters) - {"self", "env"}
        unknown = sorted(set(overrides) - accepted - ZOO_KEYS)
        if unknown:
            which = label if label == algo else f"{label} ({algo})"
            keys = ", ".join(f"{key!r}{did_you_mean(key, accepted | ZOO_KEYS)}" for key in unknown)
            errors.append(f"--hyperparams: {which} does not take {keys}")
        check = getattr(classes[algo], "check_parameters", None)
        if check is not None:
            errors += [f"--hyperparams: {label}: {message}" for message in check(**overrides)]
    return sorted(set(errors), key=errors.index)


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
        f"--hyperparams: {label}: bf16_matmul=True, but this machine's CPU has no bf16 matrix instructions (AMX or "
        "AVX-512-BF16), so its runs would fail; run the grid on a CPU that has them (or on dask workers that do)"
        for label, (_, overrides) in labelled_overrides(hyperparams, variants).items()
        if overrides.get("bf16_matmul") is True
    ]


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


def _setting(algo_class: type, hyperparams: dict[str, Any], key: str) -> Any:
    """A hyperparameter of a run: its value in ``hyperparams``, or the algorithm's default."""
    if key in hyperparams:
        return hyperparams[key]
    parameter = inspect.signature(algo_class.__init__).parameters.get(key)
    return None if parameter is None or parameter.default is inspect.Parameter.empty else parameter.default


def _steps_per_collection(algo_class: type, hyperparams: dict[str, Any]) -> tuple[int, str] | None:
    """
    The environment steps a run collects between two updates, which SB3 completes even past the budget, with how
    they come about: an on-policy rollout (``n_steps`` x ``n_envs``), or an off-policy ``train_freq`` in steps
    times ``n_envs``.

    :return: ``(steps, explanation)``, or ``None`` where it is not a fixed number of steps (a ``train_freq`` in
        episodes, an algorithm that is neither on- nor off-policy)
    """
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
    from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

    n_envs = int(hyperparams.get("n_envs", 1))
    if issubclass(algo_class, OnPolicyAlgorithm):
        n_steps = int(_setting(algo_class, hyperparams, "n_steps"))
        return n_steps * n_envs, f"its rollouts are n_steps {n_steps} x n_envs {n_envs} = {n_steps * n_envs} steps"
    if issubclass(algo_class, OffPolicyAlgorithm):
        train_freq = _setting(algo_class, hyperparams, "train_freq")
        frequency, unit = (train_freq, "step") if isinstance(train_freq, int) else tuple(train_freq)
        if unit != "step" or frequency * n_envs == 1:
            return None
        return frequency * n_envs, (
            f"it collects train_freq {frequency} x n_envs {n_envs} = {frequency * n_envs} steps between updates"
        )
    return None


def _rollout_fix(label: str, algo: str, key: str, value: int) -> str:
    """The option that sets one hyperparameter of a cell: ``--hyperparams`` for an algorithm, ``--variant`` for a variant."""
    return f"--hyperparams {algo}:{key}={value}" if label == algo else f"--variant {label}={algo}:{key}={value}"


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

    classes = _algorithm_classes()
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
            return f"--n-timesteps {steps}" if n_envs_in_grid == 1 else f"--n-timesteps {env}={steps}"

        untrained = None
        learning_starts = _setting(algo_class, hyperparams, "learning_starts")
        collection = _steps_per_collection(algo_class, hyperparams)
        n_envs = int(hyperparams.get("n_envs", 1))
        n_steps = None  # an on-policy n_steps whose rollouts divide the budget, to suggest
        if collection is not None and issubclass(algo_class, OnPolicyAlgorithm):
            n_steps = _n_steps_dividing(budget, n_envs, int(_setting(algo_class, hyperparams, "n_steps")))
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
                warnings.append(f"{untrained.replace(' cannot train', ' will not train', 1)}; run anyway (--allow-untrained)")
            else:
                refusals.append(f"{untrained}, or run it anyway (--allow-untrained)")
    return refusals, warnings


@dataclasses.dataclass(frozen=True)
class EvaluationPlan:
    """
    When the runs of one env are evaluated, the same for every algorithm and variant of the grid.

    :param eval_freq: environment steps between evaluations (after the one at step 0; one more at the end)
    :param n_eval_episodes: episodes per evaluation
    :param budget: the shortest training budget of the env's runs (0: not known)
    :param episode_steps: the env's step limit, what an evaluation episode costs at most (``None``: no limit)
    :param chosen: what was chosen automatically: ``"eval_freq"``, ``"n_eval_episodes"``, both or neither
    :param budgets_differ: the env's runs have budgets longer than ``budget`` too (evaluated at the same steps,
        up to their own end)
    """

    eval_freq: int
    n_eval_episodes: int
    budget: int
    episode_steps: int | None
    chosen: frozenset[str] = frozenset()
    budgets_differ: bool = False

    @property
    def n_evaluations(self) -> int:
        """Evaluations of a run of ``budget`` steps: at step 0, every ``eval_freq`` steps, and at the end."""
        return 1 + math.ceil(self.budget / self.eval_freq) if self.budget else 0

    @property
    def eval_steps(self) -> int | None:
        """Environment steps the evaluations take at most (``None``: not known)."""
        if not self.budget or not self.episode_steps:
            return None
        return self.n_evaluations * self.n_eval_episodes * self.episode_steps

    @property
    def share(self) -> float | None:
        """``eval_steps`` over the training steps (``None``: not known)."""
        return None if self.eval_steps is None else self.eval_steps / self.budget

    def describe(self, env_id: str) -> str:
        """:return: one line: the schedule, its cost and share, and how it was chosen."""
        if self.chosen and self.share is not None and self.share > MAX_EVAL_SHARE:
            # even the fewest evaluations (at step 0 and the end, one episode) cost more on so short a budget
            how = f"{' and '.join(sorted(self.chosen))} chosen as the least evaluation, still above {MAX_EVAL_SHARE:.0%}"
        elif self.chosen:
            how = f"{' and '.join(sorted(self.chosen))} chosen to keep evaluation to at most {MAX_EVAL_SHARE:.0%}"
        else:
            how = "--eval-freq and --n-eval-episodes as given"
        episodes = f"{self.n_eval_episodes} episode{'s' if self.n_eval_episodes != 1 else ''}"
        line = f"evaluation on {env_id}: every {self.eval_freq} steps, {episodes} each"
        if self.eval_steps is None:
            unknown = "the env has no step limit" if self.budget else "the budget is the zoo's, not known here"
            return f"{line} ({how}; its cost is not known: {unknown})"
        return (
            f"{line}: {self.n_evaluations} evaluations, at most {self.eval_steps} env steps, {self.share:.0%} of the "
            f"{self.budget} training steps{' of its shortest run' if self.budgets_differ else ''} ({how})"
        )


def _round_interval(minimum: int, multiple: int) -> int:
    """The smallest interval >= ``minimum`` with two significant digits that is a multiple of ``multiple``."""
    magnitude = 10 ** max(0, len(str(minimum)) - 2)
    step = math.lcm(magnitude, multiple)
    return -(-minimum // step) * step


def plan_evaluations(
    eval_freq: Sequence[str] | None,
    n_eval_episodes: int | None,
    envs: Sequence[str],
    budgets: dict[str, int],
    episode_steps: dict[str, int | None],
    n_envs: dict[str, dict[str, int]] | None = None,
) -> dict[str, EvaluationPlan]:
    """
    The evaluation schedule of each env, the same for all its runs: what is given (``--eval-freq``,
    ``--n-eval-episodes``) is used as given; what is not is chosen so that evaluation costs at most
    ``MAX_EVAL_SHARE`` (25%) of the training steps, each episode counted at the env's step limit:

    - the interval: ``DEFAULT_EVAL_FREQ``, or about ``EVALUATIONS_PER_SHORT_RUN`` evaluations on a shorter budget,
      made longer where that costs more than the share (a round number, and a multiple of the ``n_envs`` of the
      env's runs, so that each algorithm is evaluated at the same steps);
    - the episodes: ``DEFAULT_N_EVAL_EPISODES``, fewer (down to 1) where fewer than ``MIN_EVALUATIONS``
      evaluations would fit the share.

    On a budget too short for even one episode at the start and one at the end within the share, the schedule is
    those two evaluations of one episode.

    :param eval_freq: ``--eval-freq`` items (``None``: not given)
    :param n_eval_episodes: ``--n-eval-episodes`` (``None``: not given)
    :param envs: the grid's environments
    :param budgets: the shortest training budget of each env's runs (0: not known)
    :param episode_steps: each env's step limit (``None``: none)
    :param n_envs: ``{env: {algorithm or variant: n_envs}}`` of the grid's runs (default: 1 each)
    :return: ``{env: plan}``
    :raises GridError: an ``--eval-freq`` item is not ``N`` or ``ENV=N``
    """
    parsed = parse_per_env(eval_freq, envs, DEFAULT_EVAL_FREQ, "--eval-freq", minimum=1)
    # an item N gives every env its interval, ENV=N one env
    named = {item.rpartition("=")[0] for item in eval_freq or ()}
    given = {env: parsed[env] for env in envs if "" in named or env in named}
    plans = {}
    for env in envs:
        budget, limit = budgets.get(env, 0), episode_steps.get(env)
        multiple = math.lcm(1, *(n_envs or {}).get(env, {}).values())
        episodes = n_eval_episodes or DEFAULT_N_EVAL_EPISODES
        if env in given:
            freq = given[env]
        elif budget and budget < DEFAULT_EVAL_FREQ:
            freq = _round_interval(max(1, budget // EVALUATIONS_PER_SHORT_RUN), multiple)
        else:
            freq = _round_interval(DEFAULT_EVAL_FREQ, multiple)
        chosen = {name for name, value in (("eval_freq", env in given), ("n_eval_episodes", n_eval_episodes)) if not value}
        plan = EvaluationPlan(freq, episodes, budget, limit)
        if chosen and budget and limit and plan.share is not None and plan.share > MAX_EVAL_SHARE:
            allowed = int(MAX_EVAL_SHARE * budget) // limit  # evaluation episodes within the share
            if "eval_freq" in chosen:
                if "n_eval_episodes" in chosen:
                    episodes = max(1, min(episodes, allowed // MIN_EVALUATIONS))
                most = allowed // episodes  # evaluations within the share
                freq = budget if most <= 2 else min(budget, _round_interval(math.ceil(budget / (most - 1)), multiple))
            else:
                episodes = max(1, min(episodes, allowed // plan.n_evaluations))
        plans[env] = EvaluationPlan(freq, episodes, budget, limit, frozenset(chosen))
    return plans


def evaluation_warnings(plans: dict[str, EvaluationPlan], n_envs: dict[str, dict[str, int]] | None = None) -> list[str]:
    """
    What is unusual about an evaluation schedule: evaluation costing more than ``MAX_EVAL_SHARE`` of the training
    steps, an interval longer than the budget, or one that a run stepping several envs at once cannot meet exactly.

    :param plans: the schedules (:func:`plan_evaluations`)
    :param n_envs: ``{env: {algorithm or variant: n_envs}}`` of the grid's runs
    :return: one message per problem
    """
    warnings = []
    for env, plan in plans.items():
        if plan.share is not None and plan.share > MAX_EVAL_SHARE:
            if plan.chosen:
                why = "even one episode at the start and one at the end cost more on so short a budget"
            else:
                why = "fewer episodes (--n-eval-episodes) or a longer interval (--eval-freq) cost less"
            warnings.append(
                f"evaluation on {env} costs {plan.share:.0%} of the {plan.budget} training steps, above "
                f"{MAX_EVAL_SHARE:.0%}: {why}"
            )
        if plan.budget and plan.eval_freq > plan.budget:
            warnings.append(
                f"--eval-freq {plan.eval_freq} exceeds the {plan.budget}-step budget of {env}: only the evaluations at "
                "the start and the final one"
            )
        for label, count in sorted((n_envs or {}).get(env, {}).items()):
            if count > 1 and plan.eval_freq % count:
                warnings.append(
                    f"--eval-freq {plan.eval_freq} on {env} is not a multiple of n_envs {count} of {label}, which steps "
                    f"{count} envs at once: {label} is evaluated at its first step at or after each multiple of "
                    f"{plan.eval_freq}, the others at the multiple"
                )
    return warnings


def episode_step_limits(envs: Sequence[str]) -> dict[str, int | None]:
    """
    :param envs: registered environment ids
    :return: each env's step limit (its registration's ``max_episode_steps``; ``None``: none)
    """
    import gymnasium as gym

    return {env: gym.spec(env).max_episode_steps for env in envs}


@dataclasses.dataclass(frozen=True)
class GridPlan:
    """
    A grid checked against the hyperparameters its runs will use (:func:`plan_grid`).

    :param specs: the runs, with their env's evaluation schedule
    :param evaluations: each env's evaluation schedule
    :param refusals: why the grid cannot run as given (empty when it can)
    :param warnings: what is unusual about it, and runs anyway
    """

    specs: list[RunSpec]
    evaluations: dict[str, EvaluationPlan]
    refusals: list[str]
    warnings: list[str]


def plan_grid(
    specs: Sequence[RunSpec],
    envs: Sequence[str],
    eval_freq: Sequence[str] | None = None,
    n_eval_episodes: int | None = None,
    allow_untrained: bool = False,
) -> GridPlan:
    """
    Check a grid against the hyperparameters its runs will use, before any run starts (:func:`check_training`),
    and give each env its evaluation schedule (:func:`plan_evaluations`), the same for every algorithm.

    :param specs: the grid's runs (:func:`build_grid`; their evaluation settings are replaced)
    :param envs: the grid's environments
    :param eval_freq: ``--eval-freq`` items (``None``: chosen)
    :param n_eval_episodes: ``--n-eval-episodes`` (``None``: chosen)
    :param allow_untrained: run the runs that cannot train within their budget (``--allow-untrained``)
    :return: the runs, the schedules, the refusals and the warnings
    :raises GridError: an ``--eval-freq`` item is not ``N`` or ``ENV=N``
    """
    parse_per_env(eval_freq, envs, DEFAULT_EVAL_FREQ, "--eval-freq", minimum=1)  # refused before the zoo is read
    cells = cell_hyperparams(specs)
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
    return GridPlan(planned, evaluations, refusals, warnings)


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
        f"{names[folder]} is asked for {count} times (check --seeds, --algo-seeds, --algos, --envs): one run folder "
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
