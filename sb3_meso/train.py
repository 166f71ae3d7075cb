"""
Train with the RL Zoo, MeSO included: ``python -m sb3_meso.train --algo meso --env HalfCheetah-v5``.

Same flags as ``python -m rl_zoo3.train``: this registers ``meso`` in the zoo, then runs the zoo's own ``train()``.
With ``--algo meso`` and no ``--conf-file``, the hyperparameters come from the shipped ``meso.yml``;
every other algorithm reads the zoo's own ``hyperparams/<algo>.yml``.

An unknown algorithm, an unregistered env id or an env without hyperparameters in the file is one line of error
(with a "did you mean"), not the zoo's traceback.
"""

import argparse
import difflib
import importlib
import sys

from sb3_meso.zoo import default_conf_file, register_meso_in_zoo, run_zoo_command

PROG = "sb3-meso train"


def _known_args(argv: list[str]) -> argparse.Namespace:
    """
    The ``--algo``, ``--env``, ``--gym-packages`` and ``--hyperparams`` values the zoo's parser will see (the zoo's
    defaults when absent).

    :param argv: command line arguments, without the program name
    :return: ``algo``, ``env``, ``gym_packages`` and ``hyperparams``
    :raises Exception: whatever the zoo's ``StoreDict`` raises on a ``--hyperparams`` value it cannot evaluate
    """
    from rl_zoo3.utils import StoreDict

    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--algo", type=str, default="ppo")
    parser.add_argument("--env", type=str, default="CartPole-v1")
    parser.add_argument("--gym-packages", type=str, nargs="+", default=[])
    # As the zoo reads them (its StoreDict evaluates each KEY:VALUE's value as Python)
    parser.add_argument("-params", "--hyperparams", type=str, nargs="+", action=StoreDict, default={})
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


def check_arguments(argv: list[str]) -> str | None:
    """
    What the zoo would raise a traceback for, found first: an unknown ``--algo``, an ``--env`` that is not
    registered (once the ``--gym-packages`` are imported), a ``--gym-packages`` module that is not installed, and
    ``--hyperparams`` that the algorithm does not take or whose values it refuses (the messages and "did you mean"
    of ``sb3-meso compare``).

    :param argv: command line arguments, without the program name (MeSO registered in the zoo)
    :return: the message, or ``None`` when they are fine
    """
    import gymnasium as gym
    from rl_zoo3.utils import ALGOS

    from sb3_meso.experiments.arguments import as_options
    from sb3_meso.experiments.grid import hyperparameter_problems

    try:
        args = _known_args(argv)
    except Exception as error:  # the zoo's StoreDict evaluates the values: any error of Python's
        return f"--hyperparams: a value is not a Python literal the zoo can read ({type(error).__name__}: {error})"
    if args.algo not in ALGOS:
        return f"--algo: unknown algorithm {args.algo!r}{_did_you_mean(args.algo, list(ALGOS))}; known: {', '.join(ALGOS)}"
    if problems := hyperparameter_problems(args.algo, args.algo, ALGOS[args.algo], args.hyperparams):
        return as_options("; ".join(problems), {"hyperparams": "--hyperparams"})
    for module in args.gym_packages:
        try:
            importlib.import_module(module)
        except ImportError as error:
            return f"--gym-packages: {module!r} cannot be imported ({error})"
    try:
        gym.spec(args.env)
    except gym.error.Error as error:
        return f"--env: {args.env!r} is not a registered environment id: {error}"
    return None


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
