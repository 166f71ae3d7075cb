"""
Faults for the tests of ``sb3-meso compare``: a run that raises, or whose process kills itself with SIGKILL at an
environment step or in the middle of a checkpoint write, as an env variable names it. ``install`` patches them into
the runner of the process it runs in; ``conftest.py`` installs them in the test processes, and ``sitecustomize.py``
(beside this file, on ``PYTHONPATH``) in every process the tests start, so that compare's workers have them too.
"""

import os
import signal

# "ALGO/ENV/SEED": that run raises (the crash path without a broken env)
FAIL_ENV_VAR = "SB3_MESO_COMPARE_FAIL"
# "<run name>@<step>" or "<run name>@checkpoint<K>", several separated by commas: that run's process kills itself at
# that environment step, or in the middle of the K-th checkpoint it writes
KILL_ENV_VAR = "SB3_MESO_COMPARE_KILL"


def _kill_at(step: int) -> None:
    """SIGKILL this process once a run's evaluation callback sees environment step ``step``."""
    from sb3_meso.callbacks import PaperMetricsCallback

    on_step = PaperMetricsCallback._on_step

    def on_step_then_maybe_die(self: PaperMetricsCallback) -> bool:
        result = on_step(self)
        if self.num_timesteps >= step:
            os.kill(os.getpid(), signal.SIGKILL)
        return result

    PaperMetricsCallback._on_step = on_step_then_maybe_die


def _kill_in_checkpoint(nth: int) -> None:
    """SIGKILL this process once the ``nth`` checkpoint it writes is half written (its state file, not its manifest)."""
    from sb3_meso import checkpoint

    write, written = checkpoint.write_file, [0]

    def write_then_maybe_die(path, data: bytes) -> None:
        write(path, data)
        if path.name == checkpoint.STATE_FILE:
            written[0] += 1
            if written[0] == nth:
                os.kill(os.getpid(), signal.SIGKILL)

    checkpoint.write_file = write_then_maybe_die


def install() -> None:
    """Wrap the runner's ``_train`` so that each run meets the faults the env variables name for it."""
    from sb3_meso.experiments import runner

    train = runner._train

    def train_with_faults(spec, out_dir):
        if os.environ.get(FAIL_ENV_VAR) == spec.name:
            raise RuntimeError(f"failure injected by {FAIL_ENV_VAR}={spec.name}")
        for kill in filter(None, os.environ.get(KILL_ENV_VAR, "").split(",")):
            name, _, when = kill.partition("@")
            if name == spec.name and when.startswith("checkpoint"):
                _kill_in_checkpoint(int(when.removeprefix("checkpoint")))
            elif name == spec.name:
                _kill_at(int(when))
        return train(spec, out_dir)

    runner._train = train_with_faults
