"""
What exact checkpoints cost: ``learn`` with and without :class:`~sb3_meso.checkpoint.ExactCheckpointCallback`, in one
process, and the size of a checkpoint and the time to resume from it.

    python benchmarks/checkpoint_cost.py                          # HalfCheetah-v5, 6000 steps, every 2000 steps
    python benchmarks/checkpoint_cost.py --steps 20000 --checkpoint-freq 10000
    python benchmarks/checkpoint_cost.py --env Humanoid-v5 --steps 200000 --pause-at 100000 --learning-starts 200000

With ``--pause-at N`` a third run is paused at step N (``ExactCheckpointCallback(pause_at=N)``), then continued from
its checkpoint with :func:`~sb3_meso.checkpoint.load_checkpoint` in the same process: the figures are the pause's
checkpoint write, the continue's load, the disk the paused run holds, and the paused-and-continued run's wall time
against the run with checkpoints that never paused (whose parameters it must equal, which is checked). A
``--learning-starts`` at the budget takes no gradient step, to measure a large replay buffer's cost quickly.

Both runs are the same seed and settings (``learning_starts`` 1000, MeSO's defaults otherwise, eager step unless
``--compiled``), so they do the same work but for the checkpoints. Two figures: the difference of their wall times
(noisy on a shared machine), and the time spent inside the checkpoint writes over the run's wall time (steady).
"""

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_meso import MeSO
from sb3_meso.checkpoint import ExactCheckpointCallback, TrainingPaused, checkpoint_dirs, load_checkpoint


def folder_bytes(path: Path) -> int:
    return sum(file.stat().st_size for file in path.rglob("*") if file.is_file())


def timed(function, durations: list[float]):
    """``function``, appending the seconds each call takes to ``durations``."""

    def timed_function(*args, **kwargs):
        start = time.perf_counter()
        try:
            return function(*args, **kwargs)
        finally:
            durations.append(time.perf_counter() - start)

    return timed_function


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--steps", type=int, default=6000)
    parser.add_argument("--checkpoint-freq", type=int, default=2000)
    parser.add_argument("--compiled", action="store_true", help="the compiled step (default: eager)")
    parser.add_argument("--pause-at", type=int, default=None, help="also pause a run at this step and continue it")
    parser.add_argument("--learning-starts", type=int, default=1000)
    args = parser.parse_args()
    th.set_num_threads(1)
    kwargs = dict(learning_starts=args.learning_starts, seed=0, compile_update=args.compiled)
    root = Path(tempfile.mkdtemp(prefix="sb3_meso_checkpoint_cost_"))
    try:
        times = {}
        save_times: list[float] = []
        for name in ("without", "with"):
            model = MeSO("MlpPolicy", make_vec_env(args.env, n_envs=1, seed=0), **kwargs)
            callback = ExactCheckpointCallback(root / "run", args.checkpoint_freq) if name == "with" else None
            if callback is not None:
                callback.save = timed(callback.save, save_times)
            start = time.perf_counter()
            model.learn(args.steps, callback=callback)
            times[name] = time.perf_counter() - start
        start = time.perf_counter()
        load_checkpoint(root / "run", MeSO, make_vec_env(args.env, n_envs=1, seed=0))
        resume_s = time.perf_counter() - start
        checkpoint = checkpoint_dirs(root / "run")[-1]
        print(f"{args.env}, {args.steps} steps, a checkpoint every {args.checkpoint_freq} steps, torch {th.__version__}")
        print(f"learn without checkpoints: {times['without']:.1f} s; with: {times['with']:.1f} s")
        print(
            f"overhead: {100 * (times['with'] - times['without']) / times['without']:+.2f}% of the run's wall time "
            f"(difference of the two runs); the {len(save_times)} checkpoints themselves took {sum(save_times):.2f} s, "
            f"{100 * sum(save_times) / times['with']:.2f}% of the run with them (max {max(save_times):.3f} s each)"
        )
        print(
            f"on disk: {folder_bytes(root / 'run') / 2**20:.1f} MiB in all "
            f"(model and state {folder_bytes(checkpoint) / 2**20:.1f} MiB, replay buffer chunks "
            f"{folder_bytes(root / 'run' / 'replay_buffer') / 2**20:.1f} MiB); resume (load and restore): {resume_s:.2f} s"
        )
        if args.pause_at is not None:
            pause_and_continue(args, kwargs, root, times["with"], model)
    finally:
        shutil.rmtree(root)


def pause_and_continue(args: argparse.Namespace, kwargs: dict, root: Path, with_s: float, never_paused: MeSO) -> None:
    """Pause a run at ``--pause-at`` and continue it; print what the pause and the continue cost."""
    save_times: list[float] = []
    model = MeSO("MlpPolicy", make_vec_env(args.env, n_envs=1, seed=0), **kwargs)
    callback = ExactCheckpointCallback(root / "paused", args.checkpoint_freq, pause_at=args.pause_at)
    callback.save = timed(callback.save, save_times)
    start = time.perf_counter()
    try:
        model.learn(args.steps, callback=callback)
    except TrainingPaused as paused:
        step = paused.step
    first_stage_s = time.perf_counter() - start
    disk = folder_bytes(root / "paused")
    del model
    start = time.perf_counter()
    model, callback = load_checkpoint(root / "paused", MeSO, make_vec_env(args.env, n_envs=1, seed=0))
    load_s = time.perf_counter() - start
    model.learn(model._total_timesteps - model.num_timesteps, callback=callback, reset_num_timesteps=False)
    continued_s = time.perf_counter() - start
    same = all(
        th.equal(a, b)
        for a, b in zip(model.policy.state_dict().values(), never_paused.policy.state_dict().values(), strict=True)
    )
    print(
        f"paused at step {step}: its checkpoint took {save_times[-1]:.2f} s to write; the paused run holds "
        f"{disk / 2**20:.1f} MiB; the continue's load took {load_s:.2f} s; paused and continued: "
        f"{first_stage_s + continued_s:.1f} s against {with_s:.1f} s never paused "
        f"({first_stage_s + continued_s - with_s:+.1f} s); parameters equal to the run that never paused: {same}"
    )


if __name__ == "__main__":
    main()
