"""
What one run of a ``sb3-meso compare`` grid is (:class:`RunSpec`), and how the RL Zoo reads it: the zoo's
``ExperimentManager`` of a run, and the hyperparameters it resolves for it. The grid's planning reads these without
starting anything; :mod:`sb3_meso.experiments.runner` trains with them.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import os
from pathlib import Path
from typing import Any

from sb3_meso.experiments.store import env_folder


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
    :param checkpoint_freq: environment steps between the run's exact checkpoints (``checkpoints/`` in its staging
        folder; 0: none); a run that was stopped resumes from its latest one (``sb3_meso.checkpoint``)
    :param checkpoint_dir: where the checkpoints go instead (``""``: the staging folder): on dask, a folder every
        worker reads and writes, so that the run of a worker that died resumes on the next
    :param until: pause the run at this step (``0``: run to the budget), with an exact checkpoint there: the run
        keeps the schedule of its whole budget ``n_timesteps`` (``alpha'``, learning-rate schedules, SB3's progress),
        and a later invocation continues it from the checkpoint, to a later stage or to its end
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
    checkpoint_freq: int = 0
    checkpoint_dir: str = ""
    until: int = 0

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
        return Path(env_folder(self.env_id)) / self.label / f"seed_{self.seed}"


# The settings that make two runs of the same algo/env/seed different experiments (run.json's "spec").
SPEC_KEYS = ("algo", "env_id", "seed", "n_timesteps", "eval_freq", "n_eval_episodes", "hyperparams")


def experiment_manager(spec: RunSpec, out_dir: Path) -> Any:
    """The zoo's ``ExperimentManager`` of a run that writes into ``out_dir`` (creating it writes nothing)."""
    from rl_zoo3.exp_manager import ExperimentManager

    from sb3_meso.zoo import default_conf_file, register_meso_in_zoo

    register_meso_in_zoo()
    args = argparse.Namespace(
        **{f.name: getattr(spec, f.name) for f in dataclasses.fields(spec) if f.name not in ("variant", "until")}
    )
    return ExperimentManager(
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


def zoo_hyperparams(spec: RunSpec) -> dict[str, Any] | None:
    """
    The hyperparameters a run will use, as its ``run.json`` records them once it has finished (``hyperparams``):
    its hyperparameter file's entry for its env with its overrides on top, read as the zoo reads them.

    :param spec: the run
    :return: the hyperparameters, or ``None`` if the zoo finds none (the run will fail, saying so)
    """
    try:
        # os.devnull: a log folder nothing can be written to (reading the hyperparameters writes nothing anyway)
        with contextlib.redirect_stdout(io.StringIO()):  # the zoo prints what it reads
            _, saved_hyperparams = experiment_manager(spec, Path(os.devnull)).read_hyperparameters()
    except Exception:  # no entry for the env, no file for the algorithm, an unparsable file: the run itself says which
        return None
    return dict(saved_hyperparams)
