"""
The items of ``sb3-meso compare``'s command line parsed and checked (``ENV=N``, ``ALGO=S1,S2``, ``ALGO:KEY=VALUE``,
``NAME=ALGO:KEY=VALUE``), before any run starts: a wrong item raises :class:`GridError`, naming the setting it came
from, which the command line turns into its message and exit status.

The library's messages name a grid's settings by their field names in backquotes (`` `n_timesteps` ``, the
parameter names of :func:`~sb3_meso.experiments.grid.build_grid` and its neighbours); a command line shows its own
options in their place (:func:`as_options`).
"""

from __future__ import annotations

import difflib
import math
import re
from collections import Counter
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import yaml

# A variant's name is a folder of the results layout: one plain component, never "." or ".."
VARIANT_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


# The longest name of one folder on the file systems the runs write to (ext4, xfs, tmpfs: 255 bytes)
MAX_NAME_BYTES = 255


# The largest seed numpy's and gymnasium's seeding take
MAX_SEED = 2**32 - 1


# A setting named in a library message: its field name in backquotes
FIELD = re.compile(r"`([a-z][a-z0-9_]*)`")


class GridError(ValueError):
    """A grid argument that cannot be used, or a grid that a results folder refuses."""


def as_options(message: str, options: Mapping[str, str]) -> str:
    """
    A library message as a command line shows it: each setting named by its field (`` `n_timesteps` ``) named by
    the option that gives it (``--n-timesteps``).

    :param message: the library's message
    :param options: ``{field: option}``
    :return: the message (a field without an option is left as it is)
    """
    return FIELD.sub(lambda match: options.get(match[1], match[0]), message)


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """
    The closest of ``choices`` to a mistyped ``word``, as a hint to append to a message.

    :param word: what was given
    :param choices: what it could have been
    :return: ``" (did you mean 'x'?)"``, or ``""`` where nothing is close
    """
    matches = difflib.get_close_matches(word, sorted(set(choices)), n=1)
    return f" (did you mean {matches[0]!r}?)" if matches else ""


def zoo_algorithm_classes() -> dict[str, type]:
    from rl_zoo3.utils import ALGOS

    from sb3_meso.zoo import register_meso_in_zoo

    register_meso_in_zoo()
    return dict(ALGOS)


def parse_per_env(
    values: Sequence[str] | None, envs: Sequence[str], default: int, field: str, minimum: int = 1
) -> dict[str, int]:
    """
    Parse ``N`` (every env) and ``ENV=N`` (one env) items; ``N`` is a whole number (``1e4`` is accepted).

    :param values: the option's items
    :param envs: the grid's environments
    :param default: the value for envs not given
    :param field: the setting's name, for error messages (``n_timesteps``)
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
            raise GridError(f"`{field}`: {item!r} is not N or ENV=N with N a whole number")
        value = int(parsed)
        if value < minimum:
            raise GridError(f"`{field}`: {item!r} must be at least {minimum}")
        if not sep:
            result = dict.fromkeys(envs, value)
        elif env not in result:
            raise GridError(f"`{field}`: {env!r} is not one of `envs` {list(envs)}")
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
            raise GridError(f"`algo_seeds`: {item!r} is not ALGO=S1,S2,... (no =)")
        if algo not in result:
            raise GridError(
                f"`algo_seeds`: {item!r} is for {algo!r}, not one of `algos` or `variants` {list(algos)}"
                f"{did_you_mean(algo, algos)}"
            )
        try:
            result[algo] = [int(s) for s in seed_list.split(",") if s]
        except ValueError:
            raise GridError(f"`algo_seeds`: {item!r} has a seed that is not an integer") from None
    for algo, algo_seeds in result.items():
        # A seed given twice would put two runs in one folder; a negative one is refused by numpy's seeding
        field = "algo_seeds" if values and any(item.startswith(f"{algo}=") for item in values) else "seeds"
        if twice := sorted(seed for seed, count in Counter(algo_seeds).items() if count > 1):
            raise GridError(f"`{field}`: {algo} is given seed {', '.join(map(str, twice))} more than once")
        if negative := [seed for seed in algo_seeds if seed < 0]:
            raise GridError(f"`{field}`: {algo} is given the negative seed {', '.join(map(str, negative))}")
        # numpy and gymnasium take seeds below 2**32; a larger one would fail inside the run, after its folder exists
        if too_large := [seed for seed in algo_seeds if seed > MAX_SEED]:
            raise GridError(f"`{field}`: {algo} is given the seed {', '.join(map(str, too_large))}, above {MAX_SEED}")
    return result


def check_counts(n_workers: int | None, n_threads: int | None, n_eval_episodes: int) -> list[str]:
    """
    What is wrong with the grid's counts, checked before the results folder's lock is taken.

    :param n_workers: ``--n-workers`` (``None``: the default)
    :param n_threads: ``--n-threads`` (``None``: the default)
    :param n_eval_episodes: ``--n-eval-episodes``
    :return: one message per count below 1
    """
    counts = {"n_workers": n_workers, "n_threads": n_threads, "n_eval_episodes": n_eval_episodes}
    return [f"`{field}` must be at least 1, got {value}" for field, value in counts.items() if value is not None and value < 1]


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
        parsed = _parse_override(item, "hyperparams", item)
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
    known = zoo_algorithm_classes()
    if algo in known:
        typos = [name for name in algos if name not in known and did_you_mean(name, [algo])]
        typo = f" ({typos[0]!r} there looks like a typo of {algo!r})" if typos else f": add {algo} to `algos`"
        return f"`hyperparams`: {item!r} is for {algo}, which is not in `algos` {list(algos)}{typo}"
    return f"`hyperparams`: {item!r} is for {algo!r}, not one of `algos` {list(algos)}{did_you_mean(algo, [*algos, *known])}"


def _parse_override(override: str, field: str, item: str) -> dict[str, Any] | str:
    """
    ``ALGO:KEY=VALUE`` read into ``{KEY: VALUE}`` (VALUE as YAML), or what is wrong with it.

    :param override: the ``ALGO:KEY=VALUE`` text
    :param field: the setting it comes from (``hyperparams``, ``variants``), for the message
    :param item: the setting's whole item, for the message
    :return: ``{KEY: VALUE}``, or the message
    """
    target, sep, value = override.partition("=")
    algo, colon, key = target.partition(":")
    form = "NAME=ALGO:KEY=VALUE" if field == "variants" else "ALGO:KEY=VALUE"
    # name what is missing: "meso:" lacks its KEY, it is not a value that is not YAML
    if not colon:
        missing = "ALGO: before KEY" if sep else ":KEY=VALUE"
    elif not algo or not key:
        missing = "ALGO" if not algo else "KEY" if sep else "KEY=VALUE"
    else:
        missing = "" if sep else "=VALUE"
    if missing:
        return f"`{field}`: {item!r} is not {form} (no {missing})"
    try:
        parsed = yaml.safe_load(value)
    except yaml.YAMLError as error:
        first_line = str(error).splitlines()[0]
        return f"`{field}`: the value of {item!r} is not valid YAML ({first_line})"
    if isinstance(parsed, str) and (number := _as_number(parsed)) is not None:
        # YAML 1.1, which the zoo's files are read with, takes 1e2 or 3e-4 (no dot, or no exponent sign) as text
        return (
            f"`{field}`: the value {value!r} of {item!r} reads as the text {parsed!r}, not a number (YAML 1.1 needs "
            f"a dot and a signed exponent): write {_yaml_number(number)}"
        )
    return {key: parsed}


def _as_number(text: str) -> float | None:
    """``text`` as a finite float, if Python reads it as one (``1e2``, ``3E-4``), else None."""
    try:
        number = float(text)
    except ValueError:
        return None
    return number if math.isfinite(number) else None


def _yaml_number(number: float) -> str:
    """``number`` written so that YAML 1.1 reads it as a number: an integer as such, else with a dot and sign."""
    if number == int(number) and abs(number) < 1e15:
        return str(int(number))
    text = repr(number)
    return text if "e" not in text else f"{number:.6e}"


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
        overrides = _parse_override(rest, "variants", item)
        if not sep or not name:
            message = f"`variants`: {item!r} is not NAME=ALGO:KEY=VALUE (no {'NAME' if sep else '=ALGO:KEY=VALUE'})"
        elif not VARIANT_NAME.fullmatch(name):
            message = (
                f"`variants`: the name {name!r} is not a folder name: letters, digits and _ . - only, starting "
                "with a letter or digit"
            )
        elif len(name.encode()) > MAX_NAME_BYTES:
            message = (
                f"`variants`: the name {name[:40]!r}... is {len(name.encode())} bytes long, longer than a folder name "
                f"may be ({MAX_NAME_BYTES}): give a shorter name"
            )
        elif name.lower() in map(str.lower, algos):
            message = f"`variants`: the name {name!r} is one of `algos` {list(algos)}: give the variant its own name"
        elif isinstance(overrides, str):
            message = overrides
        else:
            if name in result and result[name][0] != algo:
                message = f"`variants`: {name!r} is given as a variant of both {result[name][0]!r} and {algo!r}"
            else:
                result.setdefault(name, (algo, {}))[1].update(overrides)
                continue
        if errors is None:
            raise GridError(message)
        errors.append(message)
    return result
