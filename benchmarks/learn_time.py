"""
Time a whole ``learn()`` (env steps, replay, gradient steps, logging) of SB3 SAC and MeSO in one process.

    python benchmarks/learn_time.py                          # HalfCheetah-v5, 20k steps, 1 torch thread
    python benchmarks/learn_time.py --env Hopper-v5 --timesteps 5000

Each variant runs with the same seed and ``learning_starts``, one after the other. The figure is environment steps
per second over the whole ``learn`` call, less the compilation: the compiled variants compile at their first
``train()`` call, and the time that call took beyond the median ``train()`` call is reported on its own.
"""

import argparse
import statistics
import time
from typing import Any

import stable_baselines3
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

import sb3_meso
from sb3_meso import MeSO

ALGORITHMS: dict[str, tuple[type[OffPolicyAlgorithm], dict[str, Any]]] = {
    "SB3 SAC": (SAC, {}),
    "MeSO (SB3 layout, eager)": (MeSO, {"policy_kwargs": {"ensemble_critic": False}, "compile_update": False}),
    # The default: ensemble critic, compiled losses
    "MeSO (default)": (MeSO, {"compile_update": True}),
    "MeSO (default, bf16)": (MeSO, {"compile_update": True, "bf16_matmul": True}),
}


def run_learn(algo_name: str, env_id: str, timesteps: int, learning_starts: int, seed: int) -> tuple[float, float]:
    """:return: steps per second without the compilation, and the compilation's seconds"""
    algo_class, kwargs = ALGORITHMS[algo_name]
    model = algo_class("MlpPolicy", env_id, learning_starts=learning_starts, seed=seed, device="cpu", **kwargs)
    train_times: list[float] = []
    train = model.train

    def timed_train(*args: Any, **kwargs: Any) -> None:
        start = time.perf_counter()
        train(*args, **kwargs)
        train_times.append(time.perf_counter() - start)

    model.train = timed_train  # type: ignore[method-assign]
    start = time.perf_counter()
    model.learn(timesteps)
    total = time.perf_counter() - start
    compile_s = max(train_times[0] - statistics.median(train_times), 0.0) if train_times else 0.0
    return timesteps / (total - compile_s), compile_s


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
    results = {name: run_learn(name, args.env, args.timesteps, args.learning_starts, args.seed) for name in args.algos}
    baseline = results["SB3 SAC"][0] if "SB3 SAC" in results else None
    for name, (fps, compile_s) in results.items():
        ratio = f"{fps / baseline:.3f}x SB3 SAC's speed" if baseline else ""
        print(f"{name:<26} {fps:8.1f} steps/s  {ratio:<24} compilation {compile_s:5.1f} s")


if __name__ == "__main__":
    main()
