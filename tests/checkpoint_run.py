"""
A MeSO run on Pendulum-v1 with exact checkpoints that kills itself with SIGKILL where it is told to:
``python checkpoint_run.py SAVE_PATH OUT [--kill-at-step N] [--kill-in-save K]`` starts the run, or resumes it
from SAVE_PATH's latest checkpoint when there is one; a finished run writes its parameters to OUT.
"""

import argparse
import os
import signal

import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_meso import MeSO
from sb3_meso import checkpoint as checkpoint_module
from sb3_meso.checkpoint import ExactCheckpointCallback, checkpoint_dirs, load_checkpoint

TOTAL, FREQ = 400, 60
KWARGS = dict(learning_starts=50, batch_size=32, policy_kwargs=dict(net_arch=[16, 16]), seed=0, compile_update=False)


class KillAt(BaseCallback):
    def __init__(self, at_step: int):
        super().__init__()
        self.at_step = at_step

    def _on_step(self) -> bool:
        if self.num_timesteps == self.at_step:
            os.kill(os.getpid(), signal.SIGKILL)
        return True


def kill_in_save(nth_save: int) -> None:
    """SIGKILL in the middle of the ``nth_save``-th checkpoint written by this process, after its model file."""
    calls = {"n": 0}
    write = checkpoint_module.write_file

    def write_then_maybe_die(path, data):
        write(path, data)
        if path.name == checkpoint_module.STATE_FILE:
            calls["n"] += 1
            if calls["n"] == nth_save:
                os.kill(os.getpid(), signal.SIGKILL)

    checkpoint_module.write_file = write_then_maybe_die


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("save_path")
    parser.add_argument("out")
    parser.add_argument("--kill-at-step", type=int)
    parser.add_argument("--kill-in-save", type=int)
    args = parser.parse_args()
    th.set_num_threads(1)
    if args.kill_in_save:
        kill_in_save(args.kill_in_save)
    env = make_vec_env("Pendulum-v1", n_envs=1, seed=0)
    if checkpoint_dirs(args.save_path):
        model, checkpoints = load_checkpoint(args.save_path, MeSO, env)
        remaining, reset = model._total_timesteps - model.num_timesteps, False
    else:
        model, checkpoints = MeSO("MlpPolicy", env, **KWARGS), ExactCheckpointCallback(args.save_path, FREQ)
        remaining, reset = TOTAL, True
    callbacks = [checkpoints] + ([KillAt(args.kill_at_step)] if args.kill_at_step else [])
    model.learn(remaining, callback=callbacks, reset_num_timesteps=reset)
    th.save(model.get_parameters(), args.out)


if __name__ == "__main__":
    main()
