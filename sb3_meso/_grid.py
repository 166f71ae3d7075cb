"""
One run of a ``sb3-meso compare`` grid: the zoo's ``ExperimentManager`` plus :class:`~sb3_meso.callbacks.PaperMetricsCallback`.

Private helper of :mod:`sb3_meso.compare`. Everything here is importable and picklable, so the same function runs in
a local worker process and on a dask worker.

Layout of one finished run (``<results_dir>/<env>/<algo>/seed_<seed>/``):

- ``run.json``: written last, atomically (``status`` ``"ok"`` or ``"error"`` with the traceback, wall time,
  hyperparameters, versions); a run folder without ``run.json`` never exists (runs go to ``seed_<seed>.partial``
  and are renamed into place when they end)
- ``evaluations.csv``, ``action_diffs.csv``: see :mod:`sb3_meso.callbacks`
- ``log.txt``: stdout and stderr of the run
- ``zoo/``: the zoo's own output (``config.yml`` with the hyperparameters used, ``monitor.csv``, model if saved)
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import json
import os
import platform
import shutil
import socket
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

RUN_FILE = "run.json"
PARTIAL_SUFFIX = ".partial"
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

    @property
    def name(self) -> str:
        """``algo/env/seed``, as printed in progress and failure reports."""
        return f"{self.algo}/{self.env_id}/{self.seed}"

    def relative_dir(self) -> Path:
        """Folder of this run relative to the results folder."""
        return Path(self.env_id) / self.algo / f"seed_{self.seed}"


# The settings that make two runs of the same algo/env/seed different experiments.
SPEC_KEYS = ("algo", "env_id", "seed", "n_timesteps", "eval_freq", "n_eval_episodes", "hyperparams")


def run_dir(results_dir: str | os.PathLike, spec: RunSpec) -> Path:
    """
    :param results_dir: the grid's results folder
    :param spec: the run
    :return: the run's folder
    """
    return Path(results_dir) / spec.relative_dir()


def read_run_file(path: str | os.PathLike) -> dict[str, Any] | None:
    """
    :param path: a run folder
    :return: the content of its ``run.json``, None if missing or unreadable
    """
    try:
        return json.loads((Path(path) / RUN_FILE).read_text())
    except (OSError, ValueError):
        return None


def is_finished(results_dir: str | os.PathLike, spec: RunSpec) -> bool:
    """
    :param results_dir: the grid's results folder
    :param spec: the run
    :return: whether the run finished successfully (such a run is never redone)
    """
    info = read_run_file(run_dir(results_dir, spec))
    return info is not None and info.get("status") == "ok"


def settings_mismatch(results_dir: str | os.PathLike, spec: RunSpec) -> dict[str, tuple[Any, Any]]:
    """
    Settings of a finished run that differ from ``spec`` (the grid must not mix budgets or hyperparameters).

    :param results_dir: the grid's results folder
    :param spec: the run as the grid asks for it now
    :return: ``{setting: (recorded, asked)}``, empty when they agree or the run has not finished
    """
    info = read_run_file(run_dir(results_dir, spec)) or {}
    recorded = info.get("spec")
    if info.get("status") != "ok" or recorded is None:
        return {}
    asked = json.loads(json.dumps({key: getattr(spec, key) for key in SPEC_KEYS}))
    return {key: (recorded.get(key), asked[key]) for key in SPEC_KEYS if recorded.get(key) != asked[key]}


def _write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=str))
    os.replace(tmp, path)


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

    args = argparse.Namespace(**{f.name: getattr(spec, f.name) for f in dataclasses.fields(spec)})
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


def execute_run(spec: RunSpec, out_dir: str | os.PathLike) -> dict[str, Any]:
    """
    Run one grid cell into ``out_dir`` (created empty) and write its ``run.json`` last.

    Exceptions of the run are caught and recorded (``status: "error"``); ``KeyboardInterrupt`` propagates.

    :param spec: the run
    :param out_dir: the folder to write into
    :return: the content of ``run.json``
    """
    out_dir = Path(out_dir)
    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True)
    info: dict[str, Any] = {
        **dataclasses.asdict(spec),
        "hyperparams_overrides": dict(spec.hyperparams),
        "spec": {key: getattr(spec, key) for key in SPEC_KEYS},
        "started_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "host": socket.gethostname(),
    }
    del info["hyperparams"]
    start = time.perf_counter()
    with open(out_dir / "log.txt", "w") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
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
    _write_json_atomic(out_dir / RUN_FILE, info)
    return info


def commit_run_dir(staging: Path, final: Path) -> None:
    """
    Move a run's staging folder into place (replacing any earlier failed attempt).

    :param staging: the folder the run was written into
    :param final: the run's folder
    """
    if final.exists():
        shutil.rmtree(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    os.replace(staging, final)


def run_local(spec: RunSpec, results_dir: str) -> dict[str, Any]:
    """
    Worker entry of the local backend: run into ``<run>.partial`` next to the final folder, then rename it into place.

    :param spec: the run
    :param results_dir: the grid's results folder (on a file system this process can write)
    :return: the content of ``run.json``
    """
    final = run_dir(results_dir, spec)
    staging = final.with_name(final.name + PARTIAL_SUFFIX)
    info = execute_run(spec, staging)
    commit_run_dir(staging, final)
    return info


def run_remote(spec: RunSpec) -> tuple[dict[str, Any], dict[str, bytes]]:
    """
    Worker entry of the dask backend: run in a local temporary folder and return its files, so that workers need no
    file system shared with the client.

    :param spec: the run
    :return: the content of ``run.json`` and ``{relative path: bytes}`` of every file the run wrote
    """
    with tempfile.TemporaryDirectory(prefix="sb3_meso_run_") as tmp:
        out_dir = Path(tmp) / "run"
        info = execute_run(spec, out_dir)
        files = {str(p.relative_to(out_dir)): p.read_bytes() for p in sorted(out_dir.rglob("*")) if p.is_file()}
    return info, files


def write_files(files: dict[str, bytes], out_dir: Path) -> None:
    """
    Write the files returned by :func:`run_remote` into ``out_dir``.

    :param files: ``{relative path: bytes}``
    :param out_dir: destination folder (created)
    """
    for rel, data in files.items():
        path = out_dir / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
