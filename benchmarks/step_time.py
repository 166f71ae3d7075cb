"""
Time one gradient step (``train(gradient_steps=1)``, as ``learn`` calls it) of SB3 SAC and MeSO in one process.

    python benchmarks/step_time.py                       # HalfCheetah-v5 sizes, batch 256, 1 thread
    python benchmarks/step_time.py --batch-sizes 256 1024 --envs HalfCheetah-v5 Humanoid-v5
    python benchmarks/step_time.py --variants "sb3-contrib TQC" "MeSOTQC (eager)" "MeSOTQC (compiled)"

The variants are timed in interleaved rounds (SAC, MeSO, ..., SAC, MeSO, ...) after a warm-up, so that a change
in machine load hits all of them alike; the figure is the median over rounds of the mean ms per step in a round.
The replay buffer holds random transitions of the env's shapes: the cost of a step does not depend on the data.
The first step of each variant is timed on its own: for the compiled variants it includes the compilation.
"""

import argparse
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import stable_baselines3
import torch as th
from sb3_contrib import TQC, CrossQ
from stable_baselines3 import SAC
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

import sb3_meso
from sb3_meso import MeSO, MeSOCrossQ, MeSOTQC

# Each variant: its algorithm class and the keyword arguments that set it apart.
VARIANTS: dict[str, tuple[type[OffPolicyAlgorithm], dict[str, Any]]] = {
    "SB3 SAC": (SAC, {}),
    "MeSO (SB3 layout, eager)": (MeSO, {"policy_kwargs": {"ensemble_critic": False}, "compile_update": False}),
    "MeSO (ensemble, eager)": (MeSO, {"compile_update": False}),
    # The default: ensemble critic, losses through torch.compile
    "MeSO (ensemble, compiled)": (MeSO, {"compile_update": True}),
    # Opt-in: the same, with the matrix products in bf16 (AMX)
    "MeSO (compiled, bf16)": (MeSO, {"compile_update": True, "bf16_matmul": True}),
    # MeSO on sb3-contrib's critics, against their parents (pass the parent first in --variants)
    "sb3-contrib TQC": (TQC, {}),
    "MeSOTQC (eager)": (MeSOTQC, {"compile_update": False}),
    "MeSOTQC (compiled)": (MeSOTQC, {"compile_update": True}),
    "sb3-contrib CrossQ": (CrossQ, {}),
    "MeSOCrossQ (eager)": (MeSOCrossQ, {}),
}
DEFAULT_LAYERS = "each algorithm's default (SAC, TQC: 256 256; CrossQ: actor 256 256, critics 1024 1024)"
# bf16 products need AMX or AVX-512-BF16; elsewhere the bf16 variant cannot run (MeSO refuses bf16_matmul=True)
BF16_SUPPORTED = th.ops.mkldnn._is_mkldnn_bf16_supported()
# What runs without --variants: SAC and MeSO's step (the bf16 one where this CPU has bf16 instructions)
DEFAULT_VARIANTS = [
    name
    for name, (algo_class, kwargs) in VARIANTS.items()
    if algo_class in (SAC, MeSO) and (BF16_SUPPORTED or not kwargs.get("bf16_matmul"))
]


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def fill_buffer(model: OffPolicyAlgorithm, n_transitions: int) -> None:
    rng = np.random.default_rng(0)
    buffer = model.replay_buffer
    assert buffer is not None
    obs_shape, action_dim = buffer.obs_shape, buffer.action_dim
    buffer.observations[:n_transitions] = rng.standard_normal((n_transitions, 1, *obs_shape))
    buffer.next_observations[:n_transitions] = rng.standard_normal((n_transitions, 1, *obs_shape))
    buffer.actions[:n_transitions] = rng.uniform(-1, 1, (n_transitions, 1, action_dim))
    buffer.rewards[:n_transitions] = rng.standard_normal((n_transitions, 1))
    buffer.pos = n_transitions


def prepare(
    name: str, env_id: str, batch_size: int, net_arch: list[int] | None = None, device: str = "cpu"
) -> OffPolicyAlgorithm:
    algo_class, kwargs = VARIANTS[name]
    kwargs = dict(kwargs)
    policy_kwargs = dict(kwargs.pop("policy_kwargs", {}))
    if net_arch is not None:
        policy_kwargs["net_arch"] = net_arch
    model = algo_class(
        "MlpPolicy",
        gym.make(env_id),
        batch_size=batch_size,
        buffer_size=20_000,
        device=device,
        seed=0,
        policy_kwargs=policy_kwargs,
        **kwargs,
    )
    fill_buffer(model, 10_000)
    model.set_logger(Logger(folder=None, output_formats=[]))
    model._current_progress_remaining = 0.5
    return model


CLOCKS = {"wall": time.perf_counter, "cpu": time.thread_time}


def time_steps(model: OffPolicyAlgorithm, n_steps: int, clock: Callable[[], float] = time.perf_counter) -> float:
    """Mean milliseconds per ``train(1)`` call over ``n_steps`` calls (on CUDA, until the GPU has finished them)."""
    start = clock()
    for _ in range(n_steps):
        model.train(gradient_steps=1, batch_size=model.batch_size)
    if model.device.type == "cuda":
        th.cuda.synchronize(model.device)
    return (clock() - start) * 1000 / n_steps


def benchmark(
    env_id: str,
    batch_size: int,
    n_steps: int,
    n_rounds: int,
    n_warmup: int,
    clock: str = "wall",
    net_arch: list[int] | None = None,
    variants: list[str] | None = None,
    device: str = "cpu",
) -> tuple[dict[str, float], dict[str, float]]:
    """:return: the median ms per step of each variant, and the seconds its first step took (compilation included)"""
    models = {name: prepare(name, env_id, batch_size, net_arch, device) for name in variants or VARIANTS}
    first_step_s = {}
    for name, model in models.items():
        first_step_s[name] = time_steps(model, 1) / 1000
        time_steps(model, n_warmup)
    rounds: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(n_rounds):
        for name, model in models.items():
            rounds[name].append(time_steps(model, n_steps, CLOCKS[clock]))
    return {name: statistics.median(times) for name, times in rounds.items()}, first_step_s


def profile(
    env_id: str,
    batch_size: int,
    n_steps: int,
    n_warmup: int,
    variants: list[str],
    net_arch: list[int] | None = None,
    row_limit: int = 20,
) -> None:
    """Print where each variant's gradient step spends its time (torch profiler, operators by self CPU time)."""
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    for name in variants:
        model = prepare(name, env_id, batch_size, net_arch)
        time_steps(model, n_warmup)
        with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
            time_steps(model, n_steps)
        print(f"\n== {name}: {env_id}, batch {batch_size}, {n_steps} steps ==")
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=row_limit))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["HalfCheetah-v5"], help="env ids whose space sizes are used")
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=[256])
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    parser.add_argument("--steps", type=int, default=200, help="gradient steps per round")
    parser.add_argument("--rounds", type=int, default=7, help="interleaved timing rounds (median is reported)")
    parser.add_argument("--warmup", type=int, default=50, help="untimed gradient steps per variant first")
    parser.add_argument(
        "--clock",
        choices=list(CLOCKS),
        default="wall",
        help="wall: elapsed time (the figure to report); cpu: this thread's CPU time (steadier on a loaded machine)",
    )
    parser.add_argument(
        "--variants",
        nargs="+",
        choices=list(VARIANTS),
        default=DEFAULT_VARIANTS,
        help="what to time; the first is the baseline of the ratio column (default: SB3 SAC and MeSO's variants, "
        "SB3 SAC first)",
    )
    parser.add_argument("--profile", action="store_true", help="also print a torch-profiler table per variant")
    parser.add_argument(
        "--device", default="cpu", help="torch device of the networks (cpu, cuda); the replay buffer stays in RAM"
    )
    parser.add_argument(
        "--net-arch",
        nargs="+",
        type=int,
        help="hidden layer sizes of every network (default: SAC's 256 256); e.g. '--net-arch 8 8 --batch-sizes 8' "
        "makes the kernels nearly free, so the figure is the per-operator overhead of a step",
    )
    args = parser.parse_args(argv)

    th.set_num_threads(args.threads)
    print(
        f"torch {th.__version__}, stable-baselines3 {stable_baselines3.__version__}, sb3-meso {sb3_meso.__version__}, "
        f"{th.get_num_threads()} torch thread(s), CPU: {cpu_name()}, device: {args.device}"
        + (f" ({th.cuda.get_device_name(args.device)})" if args.device.startswith("cuda") else "")
    )
    print(
        f"{args.rounds} rounds x {args.steps} steps after {args.warmup} warm-up steps; "
        f"median {args.clock}-clock ms per gradient step; hidden layers {args.net_arch or DEFAULT_LAYERS}"
    )
    if not BF16_SUPPORTED:
        print("this CPU has no bf16 matrix instructions (AMX or AVX-512-BF16): the bf16 variant is left out")
    print(
        f"ratio: ms/step over {args.variants[0]}'s in the same run; first step s: the first train(1) call, "
        "which includes torch.compile's compilation for the compiled variants"
    )
    header = f"{'env':<16} {'batch':>5}  {'variant':<26} {'ms/step':>8}  {'ratio':>9}  {'first step s':>12}"
    print(header)
    print("-" * len(header))
    for env_id in args.envs:
        for batch_size in args.batch_sizes:
            times, first_step_s = benchmark(
                env_id,
                batch_size,
                args.steps,
                args.rounds,
                args.warmup,
                args.clock,
                args.net_arch,
                args.variants,
                args.device,
            )
            baseline = times[args.variants[0]]
            for name, ms in times.items():
                print(
                    f"{env_id:<16} {batch_size:>5}  {name:<26} {ms:>8.2f}  {ms / baseline:>9.3f}  {first_step_s[name]:>12.2f}"
                )
            if args.profile:
                profile(env_id, batch_size, args.steps, args.warmup, args.variants, args.net_arch)


if __name__ == "__main__":
    main()
