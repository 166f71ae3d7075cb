"""
How far MeSO's bf16 and fp32 gradients are from a float64 computation of the same step, at points of a training run.

    python benchmarks/bf16_gradients.py                      # HalfCheetah-v5, 30k steps, 5 points, seed 0
    python benchmarks/bf16_gradients.py --env Hopper-v5 --out benchmarks/results/bf16_parity/gradient_errors.csv

One MeSO run (package defaults, ``learning_starts`` 10000, as the bf16 parity grid) trains in fp32. At each point
(a step count) a callback draws one batch and the step's noise, then computes the critic loss's gradient (Eq. 18)
with respect to the critics and the actor loss's (Eq. 15/16) with respect to the actor three times, with the same
parameters, batch and noise: in float64 (a float64 copy of the networks), in fp32, and in fp32 with bf16 matrix
products (``bf16_matmul``'s context). The figure is the relative error ``||g - g64|| / ||g64||`` over all of a
network's gradients. The measurement saves and restores NumPy's and torch's random generators, so the run trains
as it would without it. bf16 needs a CPU with AMX or AVX-512-BF16; elsewhere only the fp32 column is computed.
"""

import argparse
import contextlib
import copy
import csv
import platform
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

import sb3_meso
from sb3_meso import MeSO
from sb3_meso.common.compilation import bf16_float32_matmuls

BF16_SUPPORTED = th.ops.mkldnn._is_mkldnn_bf16_supported()
PRECISIONS = ("fp32", "bf16") if BF16_SUPPORTED else ("fp32",)
COLUMNS = ["timesteps", "network", "precision", "relative_error", "gradient_norm_float64", "loss", "loss_float64"]


@contextlib.contextmanager
def networks_of(model: MeSO, policy: Any) -> Iterator[None]:
    """``model``'s losses computed with ``policy``'s networks (e.g. a float64 copy), then its own again."""
    saved = model.policy, model.actor, model.critic, model.critic_target
    model.policy, model.actor, model.critic, model.critic_target = policy, policy.actor, policy.critic, policy.critic_target
    try:
        yield
    finally:
        model.policy, model.actor, model.critic, model.critic_target = saved


def float64_copy(policy: Any) -> Any:
    """
    A float64 copy of ``policy``. SB3's observation preprocessing casts observations to float32, which loses nothing
    (the replay buffer holds float32), so the copy's features extractors cast them back to float64.
    """
    policy64 = copy.deepcopy(policy).double()
    for module in policy64.modules():
        if isinstance(module, BaseFeaturesExtractor):
            module.register_forward_pre_hook(lambda _, inputs: tuple(map(_as_float64, inputs)))
    return policy64


def _as_float64(value: Any) -> Any:
    if isinstance(value, th.Tensor) and value.is_floating_point():
        return value.double()
    if isinstance(value, tuple):
        return type(value)(*map(_as_float64, value)) if hasattr(value, "_fields") else tuple(map(_as_float64, value))
    return value


def loss_gradients(model: MeSO, replay_data: Any, noise: Any, ent_coef: th.Tensor) -> dict[str, tuple[float, th.Tensor]]:
    """Each loss's value and its gradient (flattened) with respect to the network it trains, at today's parameters."""
    alpha_prime = ent_coef * model.alpha_prime_factor()
    critic_loss, _ = model._critic_loss(replay_data, noise.next_state, alpha_prime)
    actor_loss, _ = model._actor_loss(replay_data.observations, noise.actor, noise.extra, ent_coef)
    gradients = {}
    for name, loss, network in (("critic", critic_loss, model.critic), ("actor", actor_loss, model.actor)):
        parameters = [param for param in network.parameters() if param.requires_grad]
        grads = th.autograd.grad(loss, parameters, allow_unused=True)
        flat = th.cat([(g if g is not None else th.zeros_like(p)).reshape(-1) for g, p in zip(grads, parameters, strict=True)])
        gradients[name] = (loss.item(), flat.double())
    return gradients


def gradient_errors(model: MeSO, batch_size: int) -> list[dict[str, Any]]:
    """One batch's gradients in float64, fp32 and (where it runs) bf16, and the relative errors of the last two."""
    np_state, th_state = np.random.get_state(), th.get_rng_state()
    try:
        replay_data = model.replay_buffer.sample(batch_size, env=model._vec_normalize_env)
        noise = model._draw_noise(replay_data.actions, update_actor=True)
    finally:
        np.random.set_state(np_state)
        th.set_rng_state(th_state)
    log_ent_coef = model.log_ent_coef
    ent_coef = th.exp(log_ent_coef.detach()) if log_ent_coef is not None else model.ent_coef_tensor
    with networks_of(model, float64_copy(model.policy)):
        reference = loss_gradients(model, _as_float64(replay_data), _as_float64(noise), ent_coef.double())
    rows = []
    for precision in PRECISIONS:
        with bf16_float32_matmuls() if precision == "bf16" else contextlib.nullcontext():
            gradients = loss_gradients(model, replay_data, noise, ent_coef)
        for network, (loss, gradient) in gradients.items():
            loss64, gradient64 = reference[network]
            norm64 = gradient64.norm().item()
            rows.append(
                {
                    "timesteps": model.num_timesteps,
                    "network": network,
                    "precision": precision,
                    "relative_error": (gradient - gradient64).norm().item() / norm64,
                    "gradient_norm_float64": norm64,
                    "loss": loss,
                    "loss_float64": loss64,
                }
            )
    return rows


class GradientErrorsAt(BaseCallback):
    """Measures :func:`gradient_errors` when the run reaches each of ``points`` (environment steps)."""

    def __init__(self, points: list[int], batch_size: int):
        super().__init__()
        self.points = set(points)
        self.batch_size = batch_size
        self.rows: list[dict[str, Any]] = []

    def _on_step(self) -> bool:
        if self.num_timesteps in self.points:
            rows = gradient_errors(self.model, self.batch_size)  # type: ignore[arg-type]
            for row in rows:
                print(
                    f"{row['timesteps']:>9}  {row['network']:<6}  {row['precision']:<4}  {row['relative_error']:>12.3e}"
                    f"  {row['loss']:>12.5g}  {row['loss_float64']:>12.5g}",
                    flush=True,
                )
            self.rows += rows
        return True


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-timesteps", type=int, default=30_000)
    parser.add_argument("--learning-starts", type=int, default=10_000)
    parser.add_argument(
        "--points", nargs="+", type=int, help="steps at which to measure (default: 5 points from learning_starts on)"
    )
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--out", type=Path, help="CSV file for the figures (default: printed only)")
    args = parser.parse_args(argv)
    points = args.points or [int(p) for p in np.linspace(args.learning_starts + 1, args.n_timesteps, 5)]
    if not all(args.learning_starts < point <= args.n_timesteps for point in points):
        parser.error(f"--points must lie after --learning-starts ({args.learning_starts}) and up to --n-timesteps")

    th.set_num_threads(1)
    print(
        f"torch {th.__version__}, sb3-meso {sb3_meso.__version__}, CPU: {platform.processor() or platform.machine()}; "
        f"{args.env}, seed {args.seed}, {args.n_timesteps} steps, batch {args.batch_size}, points {points}"
    )
    if not BF16_SUPPORTED:
        print("this CPU has no bf16 matrix instructions (AMX or AVX-512-BF16): only the fp32 errors are computed")
    print(f"{'timesteps':>9}  {'net':<6}  {'prec':<4}  {'rel. error':>12}  {'loss':>12}  {'loss float64':>12}")
    model = MeSO(
        "MlpPolicy", gym.make(args.env), learning_starts=args.learning_starts, batch_size=args.batch_size, seed=args.seed
    )
    callback = GradientErrorsAt(points, args.batch_size)
    model.learn(args.n_timesteps, callback=callback)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with args.out.open("w", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=COLUMNS)
            writer.writeheader()
            writer.writerows(callback.rows)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
