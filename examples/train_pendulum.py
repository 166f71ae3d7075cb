"""
Train MeSO on Pendulum-v1 for a short budget, print its evaluation return and save a learning curve.

    python examples/train_pendulum.py                      # 6000 steps, 2-3 minutes on one CPU core
    python examples/train_pendulum.py --timesteps 20000 --output-dir runs/pendulum
"""

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_meso import MeSO


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timesteps", type=int, default=6000)
    parser.add_argument("--eval-freq", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output-dir", type=Path, default=Path("examples/output"))
    args = parser.parse_args(argv)
    args.output_dir.mkdir(parents=True, exist_ok=True)
    th.set_num_threads(1)

    # The zoo's SAC settings for Pendulum-v1 (learning_rate 1e-3) plus MeSO's defaults (beta=0.7, alpha' annealed).
    model = MeSO("MlpPolicy", "Pendulum-v1", learning_rate=1e-3, seed=args.seed, verbose=0)
    eval_env = make_vec_env("Pendulum-v1", n_envs=1, seed=args.seed + 1000)
    evaluation = EvalCallback(eval_env, eval_freq=args.eval_freq, n_eval_episodes=5, log_path=str(args.output_dir), verbose=0)
    model.learn(args.timesteps, callback=evaluation, progress_bar=True)

    mean_return, std_return = evaluate_policy(model, eval_env, n_eval_episodes=10, deterministic=True)
    print(
        f"MeSO on Pendulum-v1 after {args.timesteps} steps: "
        f"evaluation return {mean_return:.1f} +/- {std_return:.1f} (10 episodes)"
    )

    log = np.load(args.output_dir / "evaluations.npz")
    returns = log["results"]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(log["timesteps"], returns.mean(axis=1), label="MeSO (mean of 5 episodes)")
    ax.fill_between(log["timesteps"], returns.min(axis=1), returns.max(axis=1), alpha=0.25, label="min-max")
    ax.set(xlabel="timesteps", ylabel="evaluation return", title="MeSO on Pendulum-v1")
    ax.legend(loc="lower right")
    fig.tight_layout()
    plot_path = args.output_dir / "learning_curve.png"
    fig.savefig(plot_path, dpi=120)
    model.save(args.output_dir / "meso_pendulum")
    print(f"learning curve: {plot_path}; model: {args.output_dir / 'meso_pendulum.zip'}")


if __name__ == "__main__":
    main()
