"""
Evaluate a trained agent with the RL Zoo, MeSO included: ``python -m sb3_meso.enjoy --algo meso --env Hopper-v5 -f logs``.

Same flags as ``python -m rl_zoo3.enjoy``: this registers ``meso`` in the zoo, then runs the zoo's own ``enjoy()``.
"""

import sys

from sb3_meso.zoo import register_meso_in_zoo, run_zoo_command


def main(argv: list[str] | None = None) -> None:
    """
    Register MeSO in the zoo, then run ``rl_zoo3.enjoy.enjoy()`` on ``argv``.

    :param argv: command line arguments, without the program name (default: ``sys.argv[1:]``)
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    register_meso_in_zoo()
    from rl_zoo3.enjoy import enjoy

    run_zoo_command(enjoy, "sb3_meso.enjoy", argv)


if __name__ == "__main__":
    main()
