"""
One run of a ``sb3-meso compare`` grid: the zoo's ``ExperimentManager`` plus :class:`~sb3_meso.callbacks.PaperMetricsCallback`.

The worker side of :mod:`sb3_meso.experiments.backends`: a local worker is one process per run
(:func:`run_in_process`), a dask worker runs :func:`run_remote`. Everything here is importable and picklable. Where a
run's files go is :mod:`sb3_meso.experiments.store`'s business.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import datetime
import json
import os
import platform
import shutil
import signal
import socket
import sys
import tempfile
import threading
import time
import traceback
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from sb3_meso.experiments.arguments import zoo_algorithm_classes
from sb3_meso.experiments.spec import SPEC_KEYS, RunSpec, experiment_manager, zoo_hyperparams
from sb3_meso.experiments.store import CHECKPOINTS_DIR, LOG_FILE, ResultsStore, StoredRun
from sb3_meso.files import write_file

# A dask worker runs in a temporary folder named <prefix><pid>@<host>@...: a folder left by a killed worker is
# recognised, and removed, from its name
RUN_TMP_PREFIX = "sb3_meso_run_"
# What a local worker sends its parent once its run is committed (anything else it sends is why it could not be)
COMMITTED = ""
# Beside a run's checkpoints: the settings of the run they belong to (a resume under other settings is refused)
CHECKPOINT_SETTINGS_FILE = "run_settings.json"
# Beside a run's checkpoints: the stages (attempts) of the run so far, each with the machine it ran on
STAGES_FILE = "stages.json"
# Beside a run's checkpoints while an attempt trains: when it started. An attempt that finds one left there knows
# that the attempt before it was stopped, and records it as a stage, to its last sign of life (the checkpoints'
# ``reached`` file, written every 100 steps)
ATTEMPT_FILE = "attempt.json"


class RunRetried(RuntimeError):
    """dask started a grid run again after the worker running it died: a run is not retried."""


def _versions() -> dict[str, str]:
    import gymnasium
    import numpy
    import rl_zoo3
    import stable_baselines3
    import torch

    import sb3_meso
    from sb3_meso.version import training_code_digest

    return {
        "python": platform.python_version(),
        "sb3_meso": sb3_meso.__version__,
        "sb3_meso_training_code": training_code_digest(),
        "stable_baselines3": stable_baselines3.__version__,
        "rl_zoo3": rl_zoo3.__version__,
        "gymnasium": gymnasium.__version__,
        "torch": torch.__version__,
        "numpy": numpy.__version__,
    }


def cpu_model() -> str:
    """The CPU's model name as the operating system reports it (``platform.processor()`` where it does not)."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def _stage_record(started_at: str, start: float, from_step: int, reached: int) -> dict[str, Any]:
    """One attempt of a run: the steps it covered, when, how long, and on which machine."""
    return {
        "from_step": from_step,
        "reached": reached,
        "started_at": started_at,
        "finished_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "wall_time_s": time.perf_counter() - start,
        "host": socket.gethostname(),
        "cpu": cpu_model(),
    }


def _stopped_attempt(checkpoint_path: Path, stages: list[dict[str, Any]]) -> dict[str, Any] | None:
    """
    The stage record of the attempt a stop cut off, from the attempt record it left beside the checkpoints: its
    steps to the last one it recorded reaching, and its time to then (``stopped: true``); None if the last attempt
    ended as a stage (or there was none).
    """
    from sb3_meso.checkpoint import REACHED_FILE

    try:
        attempt = json.loads((checkpoint_path / ATTEMPT_FILE).read_text())
        started, from_step = float(attempt["started"]), int(attempt["from_step"])
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError) as error:
        return {"unreadable": f"{ATTEMPT_FILE}: {type(error).__name__}: {error}"}
    if any(stage.get("started_at") == attempt.get("started_at") for stage in stages):
        return None  # stopped after its stage was recorded: nothing of it is missing
    reached_path = checkpoint_path / REACHED_FILE
    try:
        reached, last_alive = int(reached_path.read_text()), reached_path.stat().st_mtime
    except (OSError, ValueError):  # stopped before step 100 of the attempt, or in the middle of the write
        reached = -1
    if reached < from_step:  # none, or a reached file of an earlier attempt: nothing of this one is known
        reached, last_alive = from_step, started
    return {
        "from_step": from_step,
        "reached": reached,
        "started_at": attempt.get("started_at"),
        "finished_at": datetime.datetime.fromtimestamp(last_alive, datetime.timezone.utc).isoformat(timespec="seconds"),
        "wall_time_s": max(0.0, last_alive - started),
        "host": attempt.get("host"),
        "cpu": attempt.get("cpu"),
        "stopped": True,
    }


def _train(spec: RunSpec, out_dir: Path) -> dict[str, Any]:
    """
    Train one run into ``out_dir`` with the zoo's ExperimentManager, from its latest exact checkpoint there if it
    has one, to its budget or, with ``spec.until``, to that stage (the run is then paused, its checkpoints kept);
    return the hyperparameters used, the resume when there was one, and the run's stages.
    """
    import torch as th

    from sb3_meso.callbacks import PaperMetricsCallback
    from sb3_meso.checkpoint import (
        CheckpointError,
        ExactCheckpointCallback,
        TrainingPaused,
        checkpoint_dirs,
        load_checkpoint,
        refuse_links,
    )
    from sb3_meso.common.numerics import numerics

    started_at = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    # The clock a stopped attempt's time is measured on, against its last write's modification time
    start, wall_start = time.perf_counter(), time.time()
    th.set_num_threads(spec.n_threads)

    exp_manager = experiment_manager(spec, out_dir)
    result = exp_manager.setup_experiment()
    assert result is not None
    model, saved_hyperparams = result
    metrics = PaperMetricsCallback(
        exp_manager.create_envs(1, eval_env=True),
        eval_freq=spec.eval_freq,
        n_eval_episodes=spec.n_eval_episodes,
        results_dir=out_dir,
        verbose=1,
    )
    exp_manager.callbacks.append(metrics)
    info: dict[str, Any] = {}
    checkpoint_path = Path(spec.checkpoint_dir) if spec.checkpoint_dir else out_dir / CHECKPOINTS_DIR
    checkpoints = None
    pause_at = spec.until or None
    # What the checkpoints record of their run, and what a resume must match (read only where there are checkpoints)
    settings = StoredRun(out_dir, expected_info(spec)).settings if spec.checkpoint_freq > 0 else {}
    if spec.checkpoint_freq > 0:
        # Before the refusals below, which remove the checkpoints: a link is named and left as it is
        refuse_links(checkpoint_path)
    if spec.checkpoint_freq > 0 and checkpoint_dirs(checkpoint_path):
        try:
            _check_checkpoint_settings(checkpoint_path, settings)
            # The env the zoo just built, and a fresh metrics callback: the checkpoint puts both in the run's state
            model, checkpoints = load_checkpoint(checkpoint_path, type(model), model.get_env(), callbacks_with_state=[metrics])
        except CheckpointError as error:
            # Damaged, or written by other code: the run starts over, and says why
            print(f"not resuming: {error}; the run starts from step 0")
            info["checkpoint_refused"] = str(error)
            shutil.rmtree(checkpoint_path)
    stages = _read_stages(checkpoint_path) if checkpoints is not None else []
    if checkpoints is not None and (stopped := _stopped_attempt(checkpoint_path, stages)) is not None:
        stages.append(stopped)
    from_step = int(model.num_timesteps) if checkpoints is not None else 0
    if spec.checkpoint_freq > 0:
        checkpoint_path.mkdir(parents=True, exist_ok=True)
        attempt = {"started_at": started_at, "started": wall_start, "from_step": from_step, "host": socket.gethostname()}
        write_file(checkpoint_path / ATTEMPT_FILE, json.dumps({**attempt, "cpu": cpu_model()}).encode())
    try:
        if checkpoints is not None:
            checkpoints.checkpoint_freq = spec.checkpoint_freq
            checkpoints.pause_at = pause_at
            print(f"resuming from the exact checkpoint at step {model.num_timesteps}")
            exp_manager.callbacks.append(checkpoints)
            info["resumed"] = checkpoints.resumes
            _learn_rest(exp_manager, model)
        else:
            if spec.checkpoint_freq > 0:
                write_file(checkpoint_path / CHECKPOINT_SETTINGS_FILE, json.dumps(settings, indent=1, sort_keys=True).encode())
                exp_manager.callbacks.append(
                    ExactCheckpointCallback(checkpoint_path, spec.checkpoint_freq, [metrics], pause_at=pause_at)
                )
            exp_manager.learn(model)
    except TrainingPaused as paused:
        print(f"paused: {paused}")
        info.update(status="paused", paused_at=paused.step)
    if "paused_at" not in info:
        # ExperimentManager.learn swallows KeyboardInterrupt: an interrupted run must not count as finished.
        if model.num_timesteps < exp_manager.n_timesteps:
            raise KeyboardInterrupt(f"training stopped at {model.num_timesteps} of {exp_manager.n_timesteps} steps")
        if spec.save_model:
            exp_manager.save_trained_model(model)
    metrics.eval_env.close()
    stages.append(_stage_record(started_at, start, from_step, int(model.num_timesteps)))
    if "paused_at" in info:
        # Beside the checkpoints, so that the next stage's run.json lists every stage; this attempt is one of them
        write_file(checkpoint_path / STAGES_FILE, json.dumps(stages, indent=1).encode())
        (checkpoint_path / ATTEMPT_FILE).unlink()
    else:
        # The checkpoints served their purpose; a finished run's folder holds its results only
        shutil.rmtree(checkpoint_path, ignore_errors=True)
    info["trained_steps"], info["gradient_steps"] = int(model.num_timesteps), _gradient_steps(model)
    info["numerics"] = numerics(model)
    return {"n_timesteps": int(exp_manager.n_timesteps), "hyperparams": dict(saved_hyperparams), "stages": stages, **info}


def _read_stages(checkpoint_path: Path) -> list[dict[str, Any]]:
    """The stages recorded beside a run's checkpoints (none before its first pause)."""
    try:
        stages = json.loads((checkpoint_path / STAGES_FILE).read_text())
    except FileNotFoundError:
        return []
    except (OSError, ValueError) as error:
        # The record of the earlier stages is lost, not their work: say so where the stages would be
        return [{"unreadable": f"{STAGES_FILE}: {type(error).__name__}: {error}"}]
    return stages if isinstance(stages, list) else [{"unreadable": f"{STAGES_FILE}: not a list"}]


def _check_checkpoint_settings(checkpoint_path: Path, settings: dict[str, str]) -> None:
    """
    Raise ``CheckpointError`` unless the checkpoints under ``checkpoint_path`` belong to a run with ``settings``:
    a run stopped under one command must not be resumed under another one (another budget, evaluation schedule or
    hyperparameters), which would train on with the first command's settings while recording the second's.
    """
    from sb3_meso.checkpoint import CheckpointError

    try:
        recorded = json.loads((checkpoint_path / CHECKPOINT_SETTINGS_FILE).read_text())
    except (OSError, ValueError) as error:
        raise CheckpointError(
            f"{checkpoint_path} does not record the settings of its run ({CHECKPOINT_SETTINGS_FILE}: {type(error).__name__})"
        ) from error
    differing = sorted(key for key in set(recorded) | set(settings) if recorded.get(key) != settings.get(key))
    if differing:
        changes = "; ".join(
            f"{key} {recorded.get(key, 'absent')} there, {settings.get(key, 'absent')} now" for key in differing
        )
        raise CheckpointError(f"{checkpoint_path} belongs to a run with other settings ({changes})")


def _gradient_steps(model: Any) -> int:
    """The optimiser steps a model took (PPO counts epochs in ``_n_updates``: each is one step per minibatch)."""
    from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

    if isinstance(model, OnPolicyAlgorithm):
        rollout = model.n_steps * model.n_envs
        return int(model._n_updates) * -(-rollout // getattr(model, "batch_size", rollout))
    return int(model._n_updates)


def _learn_rest(exp_manager: Any, model: Any) -> None:
    """``ExperimentManager.learn`` for a resumed model: the steps left to its budget, without resetting its counters."""
    try:
        model.learn(model._total_timesteps - model.num_timesteps, callback=exp_manager.callbacks, reset_num_timesteps=False)
    except KeyboardInterrupt:
        pass  # as the zoo does: the budget check after this says the run stopped early
    finally:
        exp_manager.callbacks[0].on_training_end()
        model.env.close()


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


def expected_info(spec: RunSpec) -> dict[str, Any]:
    """
    The ``run.json`` a run will commit once finished, as far as it is known before it starts: all of its settings
    (:attr:`~sb3_meso.experiments.store.StoredRun.settings`: its spec, the hyperparameters the zoo will resolve from
    its hyperparameter file and overrides, its budget, the packages' versions, the numeric switches it will run
    under: :func:`~sb3_meso.common.numerics.requested_numerics`), none of what only the run itself
    records (times, host, integrity). A finished run of the same cell with other settings is another configuration.

    :param spec: the run
    :return: the expected ``run.json`` (``status: "ok"``)
    """
    info = {**base_info(spec), "status": "ok", "versions": _versions()}
    hyperparams = zoo_hyperparams(spec)
    if hyperparams is not None:
        info["hyperparams"] = hyperparams
        algorithm_class = zoo_algorithm_classes().get(spec.algo)
        if algorithm_class is not None:
            from sb3_meso.common.numerics import requested_numerics

            info["numerics"] = requested_numerics(algorithm_class, hyperparams, spec.device)
        # the budget _train records: the zoo's own where the spec leaves it (0), read as the zoo reads it
        with contextlib.suppress(KeyError, TypeError, ValueError):
            info["n_timesteps"] = spec.n_timesteps or int(hyperparams["n_timesteps"])
    return json.loads(json.dumps(info, default=str))


def execute_run(spec: RunSpec, out_dir: str | os.PathLike) -> dict[str, Any]:
    """
    Run one grid cell into ``out_dir`` (an empty folder) and return what its ``run.json`` is to hold.

    Exceptions of the run are caught and recorded (``status: "error"``); ``KeyboardInterrupt`` propagates.

    :param spec: the run
    :param out_dir: the folder to write into
    :return: the content of ``run.json``, without the integrity record (the store adds it when it commits the run):
        ``status`` ``"ok"`` (finished), ``"paused"`` (at ``spec.until``, its checkpoints kept) or ``"error"``
    """
    out_dir = Path(out_dir)
    info = base_info(spec)
    info["started_at"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    start = time.perf_counter()
    with open(out_dir / LOG_FILE, "w") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        try:
            info.update({"status": "ok", **_train(spec, out_dir)})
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


def run_in_process(spec: RunSpec, results_dir: str, parent_pid: int, outcome: Connection) -> None:
    """
    Entry of a local worker process, one per run: run into the run's staging folder, then commit it, and tell the
    parent which of the two happened: :data:`COMMITTED`, or why the run's files could not be written (a full disk,
    say). The parent takes a run whose process ends without saying :data:`COMMITTED`, or with an exit code other
    than 0, as failed.

    :param spec: the run
    :param results_dir: the grid's results folder (its ``compare`` process holds the lock)
    :param parent_pid: the ``compare`` process, whose death ends this one
    :param outcome: where to send what happened
    """
    _exit_with_parent(parent_pid)
    store = ResultsStore(results_dir)
    try:
        staging = store.begin(*spec.key)
        store.commit(*spec.key, execute_run(spec, staging))
    except Exception as error:
        outcome.send(f"could not write its results: {type(error).__name__}: {error}")
        sys.exit(1)
    outcome.send(COMMITTED)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale_run_folders(tmp_dir: str | os.PathLike | None = None) -> list[Path]:
    """
    Remove the temporary run folders that dask worker processes of this host left when they were killed (a SIGKILL
    leaves no time to clean up): those whose process, named in the folder's name, is gone.

    :param tmp_dir: where to look (default: the temporary folder)
    :return: the folders removed
    """
    removed = []
    for path in Path(tmp_dir or tempfile.gettempdir()).glob(f"{RUN_TMP_PREFIX}*@*@*"):
        pid, host, _ = path.name.removeprefix(RUN_TMP_PREFIX).split("@", 2)
        # the host: a temporary folder shared between machines must not lose a live run of another one
        if pid.isdigit() and host == socket.gethostname() and not _process_alive(int(pid)):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed


def _refuse_a_rerun() -> None:
    """
    Fail at once if dask is running this task again: a scheduler reruns a task whose worker died (up to its
    ``distributed.scheduler.allowed-failures``), and a grid run whose worker died must be reported as that run's
    failure, as the local backend does, not quietly redone. The first attempt leaves its worker's address in the
    scheduler's metadata.

    :raises RunRetried: this is not the task's first attempt
    """
    try:
        from distributed import get_client, get_worker

        worker = get_worker()
    except (ImportError, ValueError):  # not in a dask task
        return
    client = get_client()
    marker = ["sb3-meso-attempt", str(worker.get_current_task())]
    first = client.get_metadata(marker, default=None)
    if first is not None:
        raise RunRetried(
            f"the dask worker running it ({first}) died: killed (by the out-of-memory killer, say, or by hand) or "
            "crashed; a grid run is not retried, so dask's rerun was stopped; a rerun of the same command redoes it "
            "from scratch"
        )
    client.set_metadata(marker, worker.address)


def run_remote(spec: RunSpec) -> tuple[dict[str, Any], dict[str, bytes]]:
    """
    Worker entry of the dask backend: run in a local temporary folder and return its files, so that workers need no
    file system shared with the client. A task that dask starts again after its worker died resumes from the run's
    latest checkpoint where the run has a ``checkpoint_dir`` (a folder the workers share), and otherwise fails at once
    (:class:`RunRetried`). The temporary folders of killed workers are removed first.

    :param spec: the run
    :return: the content of ``run.json`` and ``{relative path: bytes}`` of every file the run wrote
    """
    remove_stale_run_folders()
    if not (spec.checkpoint_dir and spec.checkpoint_freq > 0):
        _refuse_a_rerun()
    prefix = f"{RUN_TMP_PREFIX}{os.getpid()}@{socket.gethostname()}@"
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        out_dir = Path(tmp) / "run"
        out_dir.mkdir()
        info = execute_run(spec, out_dir)
        files = {str(p.relative_to(out_dir)): p.read_bytes() for p in sorted(out_dir.rglob("*")) if p.is_file()}
    return info, files
