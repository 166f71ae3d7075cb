"""
One run of a ``sb3-meso compare`` grid: the zoo's ``ExperimentManager`` plus :class:`~sb3_meso.callbacks.PaperMetricsCallback`.

The worker side of :mod:`sb3_meso.experiments.backends`: a local worker is one process per run
(:func:`run_in_process`), a dask worker runs :func:`run_remote`. Everything here is importable and picklable. Where a
run's files go is :mod:`sb3_meso.experiments.store`'s business.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import dataclasses
import datetime
import os
import platform
import signal
import socket
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path
from typing import Any

from sb3_meso.experiments.store import LOG_FILE, ResultsStore

# Set to "ALGO/ENV/SEED" to make that run raise (tests of the crash path without a broken env).
FAIL_ENV_VAR = "SB3_MESO_COMPARE_FAIL"


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """
    One cell of the grid.

    :param algo: zoo algorithm name (``meso``, ``sac``, ``td3``, ``ppo``, ...)
    :param env_id: Gymnasium environment id
    :param seed: random seed (model, training env and evaluation env, as the zoo seeds them)
    :param n_timesteps: training steps; 0 keeps the zoo's ``n_timesteps`` for this env
    :param eval_freq: evaluation interval in environment steps
    :param n_eval_episodes: deterministic episodes per evaluation
    :param n_threads: torch threads for this run
    :param hyperparams: overrides of the zoo hyperparameters (the zoo's ``--hyperparams``)
    :param save_model: save the trained model with the zoo's ``save_trained_model``
    :param tensorboard: also write TensorBoard logs under ``tb/`` (needs the ``tensorboard`` package)
    :param device: torch device
    :param variant: the name the run goes by in the results folder and the report (default: ``algo``): a variant of
        an algorithm with its own hyperparameters, e.g. ``meso-pathwise``
    """

    algo: str
    env_id: str
    seed: int
    n_timesteps: int = 0
    eval_freq: int = 10_000
    n_eval_episodes: int = 5
    n_threads: int = 1
    hyperparams: tuple[tuple[str, Any], ...] = ()
    save_model: bool = True
    tensorboard: bool = False
    device: str = "auto"
    variant: str = ""

    @property
    def label(self) -> str:
        """The name of the run's algorithm or variant in the results folder and the report."""
        return self.variant or self.algo

    @property
    def key(self) -> tuple[str, str, int]:
        """``(env_id, label, seed)``: where the run lives in a :class:`~sb3_meso.experiments.store.ResultsStore`."""
        return self.env_id, self.label, self.seed

    @property
    def name(self) -> str:
        """``label/env/seed``, as printed in progress and failure reports."""
        return f"{self.label}/{self.env_id}/{self.seed}"

    def relative_dir(self) -> Path:
        """Folder of this run relative to the results folder."""
        return Path(self.env_id) / self.label / f"seed_{self.seed}"


# The settings that make two runs of the same algo/env/seed different experiments.
SPEC_KEYS = ("algo", "env_id", "seed", "n_timesteps", "eval_freq", "n_eval_episodes", "hyperparams")


def _versions() -> dict[str, str]:
    import gymnasium
    import numpy
    import rl_zoo3
    import stable_baselines3
    import torch

    import sb3_meso

    return {
        "python": platform.python_version(),
        "sb3_meso": sb3_meso.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "rl_zoo3": rl_zoo3.__version__,
        "gymnasium": gymnasium.__version__,
        "torch": torch.__version__,
        "numpy": numpy.__version__,
    }


def _train(spec: RunSpec, out_dir: Path) -> dict[str, Any]:
    """Train one run into ``out_dir`` with the zoo's ExperimentManager; return the hyperparameters used."""
    import torch as th
    from rl_zoo3.exp_manager import ExperimentManager

    from sb3_meso.callbacks import PaperMetricsCallback
    from sb3_meso.zoo import default_conf_file, register_meso_in_zoo

    th.set_num_threads(spec.n_threads)
    register_meso_in_zoo()
    if os.environ.get(FAIL_ENV_VAR) == spec.name:
        raise RuntimeError(f"failure injected by {FAIL_ENV_VAR}={spec.name}")

    args = argparse.Namespace(**{f.name: getattr(spec, f.name) for f in dataclasses.fields(spec) if f.name != "variant"})
    exp_manager = ExperimentManager(
        args,
        spec.algo,
        spec.env_id,
        log_folder=str(out_dir / "zoo"),
        tensorboard_log=str(out_dir / "tb") if spec.tensorboard else "",
        n_timesteps=spec.n_timesteps,
        eval_freq=-1,  # the zoo's EvalCallback is replaced by PaperMetricsCallback
        hyperparams=dict(spec.hyperparams) or None,
        seed=spec.seed,
        log_interval=-1,
        verbose=1,
        device=spec.device,
        config=default_conf_file(spec.algo),
    )
    result = exp_manager.setup_experiment()
    assert result is not None
    model, saved_hyperparams = result
    callback = PaperMetricsCallback(
        exp_manager.create_envs(1, eval_env=True),
        eval_freq=spec.eval_freq,
        n_eval_episodes=spec.n_eval_episodes,
        results_dir=out_dir,
        verbose=1,
    )
    exp_manager.callbacks.append(callback)
    exp_manager.learn(model)
    # ExperimentManager.learn swallows KeyboardInterrupt: an interrupted run must not count as finished.
    if model.num_timesteps < exp_manager.n_timesteps:
        raise KeyboardInterrupt(f"training stopped at {model.num_timesteps} of {exp_manager.n_timesteps} steps")
    if spec.save_model:
        exp_manager.save_trained_model(model)
    callback.eval_env.close()
    return {"n_timesteps": int(exp_manager.n_timesteps), "hyperparams": dict(saved_hyperparams)}


def base_info(spec: RunSpec) -> dict[str, Any]:
    """The part of a run's ``run.json`` known before it starts (also what a run that died without one gets)."""
    info: dict[str, Any] = {
        **dataclasses.asdict(spec),
        "hyperparams_overrides": dict(spec.hyperparams),
        "spec": {key: getattr(spec, key) for key in SPEC_KEYS},
        "host": socket.gethostname(),
    }
    del info["hyperparams"]
    return info


def execute_run(spec: RunSpec, out_dir: str | os.PathLike) -> dict[str, Any]:
    """
    Run one grid cell into ``out_dir`` (an empty folder) and return what its ``run.json`` is to hold.

    Exceptions of the run are caught and recorded (``status: "error"``); ``KeyboardInterrupt`` propagates.

    :param spec: the run
    :param out_dir: the folder to write into
    :return: the content of ``run.json``, without the integrity record (the store adds it when it commits the run)
    """
    out_dir = Path(out_dir)
    info = base_info(spec)
    info["started_at"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    start = time.perf_counter()
    with open(out_dir / LOG_FILE, "w") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        try:
            info.update(_train(spec, out_dir))
            info["status"] = "ok"
        except Exception as e:
            info["status"] = "error"
            info["error"] = f"{type(e).__name__}: {e}"
            info["traceback"] = traceback.format_exc()
            traceback.print_exc()
    info["wall_time_s"] = time.perf_counter() - start
    info["finished_at"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    info["versions"] = _versions()
    return info


def _exit_with_parent(parent_pid: int) -> None:
    """
    End this worker process when the ``compare`` process that started it dies, however it dies: an orphan must not
    write into the results folder once its owner is gone.
    """
    if sys.platform.startswith("linux"):
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent_pid:  # it died before the line above took effect
        os._exit(1)

    def watch() -> None:  # where no parent-death signal exists (macOS)
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="sb3-meso-parent-watch").start()


def run_in_process(spec: RunSpec, results_dir: str, parent_pid: int) -> None:
    """
    Entry of a local worker process, one per run: run into the run's staging folder, then commit it.

    :param spec: the run
    :param results_dir: the grid's results folder (its ``compare`` process holds the lock)
    :param parent_pid: the ``compare`` process, whose death ends this one
    """
    _exit_with_parent(parent_pid)
    store = ResultsStore(results_dir)
    staging = store.begin(*spec.key)
    store.commit(*spec.key, execute_run(spec, staging))


def run_remote(spec: RunSpec) -> tuple[dict[str, Any], dict[str, bytes]]:
    """
    Worker entry of the dask backend: run in a local temporary folder and return its files, so that workers need no
    file system shared with the client.

    :param spec: the run
    :return: the content of ``run.json`` and ``{relative path: bytes}`` of every file the run wrote
    """
    with tempfile.TemporaryDirectory(prefix="sb3_meso_run_") as tmp:
        out_dir = Path(tmp) / "run"
        out_dir.mkdir()
        info = execute_run(spec, out_dir)
        files = {str(p.relative_to(out_dir)): p.read_bytes() for p in sorted(out_dir.rglob("*")) if p.is_file()}
    return info, files
