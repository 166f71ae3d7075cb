"""
Train with the RL Zoo, MeSO included: ``python -m sb3_meso.train --algo meso --env HalfCheetah-v5``.

Same flags as ``python -m rl_zoo3.train``: this registers ``meso`` in the zoo, then runs the zoo's own ``train()``.
With ``--algo meso`` and no ``--conf-file``, the hyperparameters come from the shipped ``meso.yml``;
every other algorithm reads the zoo's own ``hyperparams/<algo>.yml``.

An unknown algorithm, ``--hyperparams`` the algorithm does not take or whose values it refuses, an unregistered env
id, ``--env-kwargs`` the env does not take, and an env without hyperparameters in the file are one line of error
(with a "did you mean"), not the zoo's traceback.
"""

import argparse
import difflib
import importlib
import sys
from collections.abc import Callable, Iterable
from typing import Any

import gymnasium as gym
from rl_zoo3.utils import StoreDict

from sb3_meso.common.parameters import keyword_names
from sb3_meso.zoo import default_conf_file, register_meso_in_zoo, run_zoo_command

PROG = "sb3-meso train"

# The keywords ``gym.make`` takes itself; every other one goes to the env's constructor
_MAKE_KEYWORDS = ("max_episode_steps", "disable_env_checker")


class ZooArgumentError(Exception):
    """A zoo command line argument that the zoo would answer with a traceback; the message is one line."""


class NamedStoreDict(StoreDict):
    """
    The zoo's ``KEY:VALUE`` action (it evaluates each value as Python), whose errors name the option and what is
    wrong: :class:`ZooArgumentError` instead of whatever Python's ``eval`` raised.
    """

    def __call__(
        self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any, option_string: Any = None
    ) -> None:
        try:
            super().__call__(parser, namespace, values, option_string)
        except Exception as error:  # the zoo evaluates the values: any error of Python's
            option = max(self.option_strings, key=len)
            raise ZooArgumentError(
                f"{option}: a value is not a Python literal the zoo can read ({type(error).__name__}: {error})"
            ) from error


def _known_args(argv: list[str]) -> argparse.Namespace:
    """
    The ``--algo``, ``--env``, ``--gym-packages``, ``--hyperparams`` and ``--env-kwargs`` values the zoo's parser
    will see (the zoo's defaults when absent).

    :param argv: command line arguments, without the program name
    :return: ``algo``, ``env``, ``gym_packages``, ``hyperparams`` and ``env_kwargs``
    :raises ZooArgumentError: a ``--hyperparams`` or ``--env-kwargs`` value the zoo cannot evaluate
    """
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--algo", type=str, default="ppo")
    parser.add_argument("--env", type=str, default="CartPole-v1")
    parser.add_argument("--gym-packages", type=str, nargs="+", default=[])
    # As the zoo reads them
    parser.add_argument("-params", "--hyperparams", type=str, nargs="+", action=NamedStoreDict, default={})
    parser.add_argument("--env-kwargs", type=str, nargs="+", action=NamedStoreDict, default={})
    args, _ = parser.parse_known_args(argv)
    return args


def _algo_from_argv(argv: list[str]) -> str:
    """
    The ``--algo`` value the zoo's parser will see (the zoo's default, ``ppo``, when absent).

    :param argv: command line arguments, without the program name
    :return: the algorithm name
    """
    return _known_args(argv).algo


def _did_you_mean(word: str, choices: list[str]) -> str:
    close = difflib.get_close_matches(word, choices, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def algorithm_problem(args: argparse.Namespace) -> str | None:
    """
    What is wrong with the ``--algo`` value (MeSO registered in the zoo).

    :param args: the command line's values, ``algo`` among them
    :return: the message, or ``None`` when the zoo knows the algorithm
    """
    from rl_zoo3.utils import ALGOS

    if args.algo not in ALGOS:
        return f"--algo: unknown algorithm {args.algo!r}{_did_you_mean(args.algo, list(ALGOS))}; known: {', '.join(ALGOS)}"
    return None


def hyperparameter_problem(args: argparse.Namespace) -> str | None:
    """
    ``--hyperparams`` that the algorithm does not take or whose values it refuses, with the messages and "did you
    mean" of ``sb3-meso compare``.

    :param args: the command line's values, ``algo`` (one the zoo knows) and ``hyperparams`` among them
    :return: the messages, or ``None`` when they are fine
    """
    from rl_zoo3.utils import ALGOS

    from sb3_meso.experiments.arguments import as_options
    from sb3_meso.experiments.grid import hyperparameter_problems

    problems = hyperparameter_problems(args.algo, args.algo, ALGOS[args.algo], args.hyperparams)
    return as_options("; ".join(problems), {"hyperparams": "--hyperparams"}) if problems else None


def environment_problem(args: argparse.Namespace) -> str | None:
    """
    What the zoo would raise a traceback for in its environment's arguments: a ``--gym-packages`` module that is not
    installed, an ``--env`` that is not registered (once those modules are imported), and ``--env-kwargs`` keys that
    the env's constructor does not take (with a "did you mean").

    :param args: the command line's values, ``env``, ``gym_packages`` and ``env_kwargs`` among them
    :return: the message, or ``None`` when they are fine
    """
    for module in args.gym_packages:
        try:
            importlib.import_module(module)
        except ImportError as error:
            return f"--gym-packages: {module!r} cannot be imported ({error})"
    try:
        spec = gym.spec(args.env)
    except gym.error.Error as error:
        return f"--env: {args.env!r} is not a registered environment id: {error}"
    try:
        creator = spec.entry_point if callable(spec.entry_point) else gym.envs.registration.load_env_creator(spec.entry_point)
    except Exception:  # an env whose module cannot load fails in the zoo, with the module's own error
        return None
    accepted = keyword_names(creator)
    if accepted is None:
        return None
    accepted += _MAKE_KEYWORDS
    if unknown := [key for key in args.env_kwargs if key not in accepted]:
        keys = ", ".join(f"{key!r}{_did_you_mean(key, accepted)}" for key in unknown)
        return f"--env-kwargs: {args.env} does not take {keys}"
    return None


def first_problem(
    argv: list[str],
    known_args: Callable[[list[str]], argparse.Namespace],
    checks: Iterable[Callable[[argparse.Namespace], str | None]],
) -> str | None:
    """
    The first of a zoo command's problems that the zoo would answer with a traceback.

    :param argv: command line arguments, without the program name (MeSO registered in the zoo)
    :param known_args: reads the values the checks need from ``argv``
    :param checks: each returns a message, or ``None``; in order, each may rely on the ones before it
    :return: the message, or ``None`` when there is none
    """
    try:
        args = known_args(argv)
    except ZooArgumentError as error:
        return str(error)
    return next((problem for check in checks if (problem := check(args)) is not None), None)


def check_arguments(argv: list[str]) -> str | None:
    """
    What the zoo's ``train`` would raise a traceback for, found first: an unknown ``--algo``, bad ``--hyperparams``
    (:func:`hyperparameter_problem`) and the environment's arguments (:func:`environment_problem`).

    :param argv: command line arguments, without the program name (MeSO registered in the zoo)
    :return: the message, or ``None`` when they are fine
    """
    return first_problem(argv, _known_args, (algorithm_problem, hyperparameter_problem, environment_problem))


def main(argv: list[str] | None = None) -> None:
    """
    Register MeSO in the zoo, then run ``rl_zoo3.train.train()`` on ``argv``.

    :param argv: command line arguments, without the program name (default: ``sys.argv[1:]``)
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    register_meso_in_zoo()
    from rl_zoo3.train import train

    if not {"-h", "--help"} & set(argv) and (problem := check_arguments(argv)) is not None:
        sys.exit(f"{PROG}: {problem}")
    conf_file = default_conf_file(_algo_from_argv(argv))
    if conf_file is not None:
        # Put first: a --conf-file given by the user comes later on the command line and wins (argparse keeps the last).
        argv = ["--conf-file", conf_file, *argv]
    try:
        run_zoo_command(train, PROG, argv)
    except ValueError as error:
        # the zoo's ExperimentManager: no entry for the env (and no `default`) in the hyperparameter file
        if not str(error).startswith("Hyperparameters not found"):
            raise
        sys.exit(f"{PROG}: {error}: give the env an entry there, or another --conf-file")


if __name__ == "__main__":
    main()
