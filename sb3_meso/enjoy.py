"""
Evaluate a trained agent with the RL Zoo, MeSO included: ``python -m sb3_meso.enjoy --algo meso --env Hopper-v5 -f logs``.

Same flags as ``python -m rl_zoo3.enjoy``: this registers ``meso`` in the zoo, then runs the zoo's own ``enjoy()``.

An unknown algorithm, an unregistered env id, ``--env-kwargs`` the env does not take, and an experiment folder that
holds no model (a training that failed or has not finished) are one line of error, not the zoo's traceback.
"""

import argparse
import os
import sys

from sb3_meso.train import NamedStoreDict, algorithm_problem, environment_problem, first_problem
from sb3_meso.zoo import register_meso_in_zoo, run_zoo_command

PROG = "sb3-meso enjoy"

# The zoo's enjoy downloads a missing model from the Hugging Face hub when its folder's path has this in it
_HUB_FOLDER = "rl-trained-agents"


def _known_args(argv: list[str]) -> argparse.Namespace:
    """
    The values of the zoo's ``enjoy`` flags that choose the algorithm, the env and the model (the zoo's defaults
    when absent).

    :param argv: command line arguments, without the program name
    :return: the values, under the zoo's names
    :raises ZooArgumentError: an ``--env-kwargs`` value the zoo cannot evaluate
    """
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--algo", type=str, default="ppo")
    parser.add_argument("--env", type=str, default="CartPole-v1")
    parser.add_argument("-f", "--folder", type=str, default=_HUB_FOLDER)
    parser.add_argument("--exp-id", type=int, default=0)
    parser.add_argument("--load-best", action="store_true")
    parser.add_argument("--load-checkpoint", type=int)
    parser.add_argument("--load-last-checkpoint", action="store_true")
    parser.add_argument("--gym-packages", type=str, nargs="+", default=[])
    parser.add_argument("--env-kwargs", type=str, nargs="+", action=NamedStoreDict, default={})
    args, _ = parser.parse_known_args(argv)
    return args


def _has_model(args: argparse.Namespace, exp_id: int) -> bool:
    """Whether the zoo finds the model that ``args`` ask for in experiment ``exp_id`` (``-1``: ``<folder>/<algo>``)."""
    from huggingface_sb3 import EnvironmentName
    from rl_zoo3.utils import get_model_path

    try:
        get_model_path(
            exp_id,
            args.folder,
            args.algo,
            EnvironmentName(args.env),
            args.load_best,
            args.load_checkpoint,
            args.load_last_checkpoint,
        )
    except (AssertionError, ValueError):  # the zoo's answers: no such folder, no such file
        return False
    return True


def _model_file(args: argparse.Namespace, env_name: str) -> str:
    """The file that the zoo loads from an experiment folder, for the ``--load-*`` flags in ``args``."""
    if args.load_best:
        return "best_model.zip"
    if args.load_checkpoint is not None:
        return f"rl_model_{args.load_checkpoint}_steps.zip"
    if args.load_last_checkpoint:
        return "rl_model_<N>_steps.zip"
    return f"{env_name}.zip"


def model_problem(args: argparse.Namespace) -> str | None:
    """
    What is wrong with the experiment folder the zoo's ``enjoy`` would load (the latest, ``<folder>/<algo>/<env>_<N>``
    with the largest ``N``, unless ``--exp-id`` names one): that there is none, or that it holds no model, as a
    ``train`` that failed or is still running leaves it; the message names an earlier experiment that has one.

    :param args: the values of :func:`_known_args`
    :return: the message, or ``None`` when the model is there, or when the zoo would download it from the hub
    """
    from huggingface_sb3 import EnvironmentName
    from rl_zoo3.utils import get_latest_run_id

    if _HUB_FOLDER in args.folder:
        return None
    env_name = EnvironmentName(args.env)
    algo_folder = os.path.join(args.folder, args.algo)
    # The zoo's choice: the latest experiment, or the algorithm's folder itself where there is none
    exp_id = args.exp_id or get_latest_run_id(algo_folder, env_name) or -1
    if _has_model(args, exp_id):
        return None
    if exp_id < 0:
        return (
            f"-f/--folder: {algo_folder} holds no experiment of {args.algo} on {args.env} (no {env_name}_<N> folder "
            "with a model in it): train one first, or give the log folder that sb3-meso train wrote to"
        )
    log_path = os.path.join(algo_folder, f"{env_name}_{exp_id}")
    if not os.path.isdir(log_path):
        return f"--exp-id: {log_path} does not exist"
    earlier = next((earlier for earlier in range(exp_id - 1, 0, -1) if _has_model(args, earlier)), None)
    hint = f"; {os.path.join(algo_folder, f'{env_name}_{earlier}')} has one: pass --exp-id {earlier}" if earlier else ""
    return (
        f"{log_path} holds no model to load (no {_model_file(args, env_name)}: a training that failed or has not "
        f"finished leaves none){hint}"
    )


def check_arguments(argv: list[str]) -> str | None:
    """
    What the zoo's ``enjoy`` would raise a traceback for, found first: an unknown ``--algo``, the environment's
    arguments (as ``sb3-meso train`` checks them), and an experiment folder without the model (:func:`model_problem`).

    :param argv: command line arguments, without the program name (MeSO registered in the zoo)
    :return: the message, or ``None`` when they are fine
    """
    return first_problem(argv, _known_args, (algorithm_problem, environment_problem, model_problem))


def main(argv: list[str] | None = None) -> None:
    """
    Register MeSO in the zoo, then run ``rl_zoo3.enjoy.enjoy()`` on ``argv``.

    :param argv: command line arguments, without the program name (default: ``sys.argv[1:]``)
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    register_meso_in_zoo()
    from rl_zoo3.enjoy import enjoy

    if not {"-h", "--help"} & set(argv) and (problem := check_arguments(argv)) is not None:
        sys.exit(f"{PROG}: {problem}")
    run_zoo_command(enjoy, PROG, argv)


if __name__ == "__main__":
    main()
