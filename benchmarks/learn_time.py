"""
Time a whole ``learn()`` (env steps, replay, gradient steps, logging) of SB3 SAC and MeSO in one process.

    python benchmarks/learn_time.py                          # HalfCheetah-v5, 20k steps, 1 torch thread
    python benchmarks/learn_time.py --env Hopper-v5 --timesteps 5000

Both run with their defaults (MeSO: the fast path, i.e. the ensemble critic and the fused update), the same seed
and ``learning_starts``, one after the other; the figure is environment steps per second over the whole ``learn`` call.
"""

import argparse
import time

import stable_baselines3
import torch as th
from stable_baselines3 import SAC

import sb3_meso
from sb3_meso import MeSO

ALGORITHMS = {
    "SB3 SAC": (SAC, {}),
    "MeSO (SB3 layout)": (MeSO, {"policy_kwargs": {"ensemble_critic": False}}),
    "MeSO (fast path)": (MeSO, {}),
}


def steps_per_second(algo_name: str, env_id: str, timesteps: int, learning_starts: int, seed: int) -> float:
    algo_class, kwargs = ALGORITHMS[algo_name]
    model = algo_class("MlpPolicy", env_id, learning_starts=learning_starts, seed=seed, device="cpu", **kwargs)
    start = time.perf_counter()
    model.learn(timesteps)
    return timesteps / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--timesteps", type=int, default=20_000)
    parser.add_argument("--learning-starts", type=int, default=100)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--algos", nargs="+", choices=list(ALGORITHMS), default=list(ALGORITHMS))
    args = parser.parse_args(argv)

    th.set_num_threads(args.threads)
    print(
        f"torch {th.__version__}, stable-baselines3 {stable_baselines3.__version__}, sb3-meso {sb3_meso.__version__}, "
        f"{th.get_num_threads()} torch thread(s); {args.env}, {args.timesteps} steps, learning_starts={args.learning_starts}"
    )
    results = {name: steps_per_second(name, args.env, args.timesteps, args.learning_starts, args.seed) for name in args.algos}
    baseline = results.get("SB3 SAC")
    for name, fps in results.items():
        ratio = f"{fps / baseline:.3f}x SB3 SAC's speed" if baseline else ""
        print(f"{name:<20} {fps:8.1f} steps/s  {ratio}")


if __name__ == "__main__":
    main()
