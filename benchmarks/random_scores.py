"""
The random policy's return on each task of the package's table of reference scores
(:data:`sb3_meso.experiments.reference_scores.REFERENCE_SCORES`): uniform random actions, the episodes seeded
0, 1, ..., and the action space seeded 0, so every run of this script prints the same numbers on the same versions of
gymnasium and MuJoCo. The table's ``random`` column is this script's output.

    python benchmarks/random_scores.py                 # every task of the table, 100 episodes each
    python benchmarks/random_scores.py --check         # exit 1 if a number differs from the table's
"""

import argparse
import sys

from sb3_meso.experiments.reference_scores import REFERENCE_SCORES, random_policy_return


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=sorted(REFERENCE_SCORES), help="tasks (default: the table's)")
    parser.add_argument("--check", action="store_true", help="exit 1 if a measured return differs from the table's")
    args = parser.parse_args(argv)
    differs = []
    print("| task | episodes | random policy's mean return | the table's |\n| --- | ---: | ---: | ---: |")
    for env_id in args.envs:
        score = REFERENCE_SCORES[env_id]
        measured = random_policy_return(env_id, score.random_episodes)
        print(f"| {env_id} | {score.random_episodes} | {measured:.3f} | {score.random:.3f} |", flush=True)
        if round(measured, 3) != round(score.random, 3):
            differs.append(env_id)
    if args.check and differs:
        print(f"random_scores: the table's random return differs on {', '.join(differs)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
