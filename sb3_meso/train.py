"""
Train with the RL Zoo, MeSO included: ``python -m sb3_meso.train --algo meso --env HalfCheetah-v5``.

Same flags as ``python -m rl_zoo3.train``: this registers ``meso`` in the zoo, then runs the zoo's own ``train()``.
With ``--algo meso`` and no ``--conf-file``, the hyperparameters come from the shipped ``meso.yml``;
every other algorithm reads the zoo's own ``hyperparams/<algo>.yml``.
"""

import argparse
import sys

from sb3_meso.zoo import default_conf_file, register_meso_in_zoo, run_zoo_command


def _algo_from_argv(argv: list[str]) -> str:
    """
    The ``--algo`` value the zoo's parser will see (the zoo's default, ``ppo``, when absent).

    :param argv: command line arguments, without the program name
    :return: the algorithm name
    """
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--algo", type=str, default="ppo")
    args, _ = parser.parse_known_args(argv)
    return args.algo


def main(argv: list[str] | None = None) -> None:
    """
    Register MeSO in the zoo, then run ``rl_zoo3.train.train()`` on ``argv``.

    :param argv: command line arguments, without the program name (default: ``sys.argv[1:]``)
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    register_meso_in_zoo()
    from rl_zoo3.train import train

    conf_file = default_conf_file(_algo_from_argv(argv))
    if conf_file is not None:
        # Put first: a --conf-file given by the user comes later on the command line and wins (argparse keeps the last).
        argv = ["--conf-file", conf_file, *argv]
    run_zoo_command(train, "sb3_meso.train", argv)


if __name__ == "__main__":
    main()
