"""Running a grid, by the backends' public functions: what is skipped, refused and recorded (GridSummary)."""

import dataclasses
import io
import re

import pytest
from conftest import TINY_SPEC
from rich.console import Console

from sb3_meso.evaluation_files import EVALUATIONS_FILE
from sb3_meso.experiments.arguments import GridError
from sb3_meso.experiments.backends import GridSummary, run_grid
from sb3_meso.experiments.runner import expected_info
from sb3_meso.experiments.spec import RunSpec
from sb3_meso.experiments.store import ResultsStore

SPEC = TINY_SPEC


def committed_run(store: ResultsStore, spec: RunSpec, **fields) -> None:
    """A run of ``spec`` in the folder, as it would have committed (its settings those ``spec`` expects)."""
    staging = store.begin(*spec.key)
    steps = range(0, fields.get("paused_at", spec.n_timesteps) + 1, spec.eval_freq)
    (staging / EVALUATIONS_FILE).write_text("timesteps,mean_return\n" + "".join(f"{step},0.0\n" for step in steps))
    store.commit(*spec.key, {**expected_info(spec), "wall_time_s": 1.0, **fields})


def quiet() -> Console:
    return Console(file=io.StringIO(), width=200)


def test_finished_and_paused_runs_are_not_run_again(tmp_path):
    store = ResultsStore(tmp_path)
    paused = dataclasses.replace(SPEC, seed=1, until=100)
    committed_run(store, SPEC)
    committed_run(store, paused, status="paused", paused_at=100)
    summary = run_grid([SPEC, paused], tmp_path, n_workers=1, console=quiet())
    assert dataclasses.replace(summary, wall_time_s=0.0) == GridSummary(skipped=[SPEC], at_stage=[paused])
    assert not store.staging_dir(*SPEC.key).exists() and not store.staging_dir(*paused.key).exists()


def test_a_grid_joining_finished_runs_of_other_settings_is_refused_before_anything_runs(tmp_path):
    store = ResultsStore(tmp_path)
    committed_run(store, dataclasses.replace(SPEC, n_timesteps=300))
    asked = dataclasses.replace(SPEC, seed=1)
    with pytest.raises(
        GridError, match=re.escape("sac/Pendulum-v1 (seed_0): the finished runs have n_timesteps 300, this grid asks for 200")
    ):
        run_grid([asked], tmp_path, n_workers=1, console=quiet())
    assert store.read(*asked.key) is None and not store.staging_dir(*asked.key).exists()
    # Another cell (another variant name) is another configuration's: no conflict there
    other = dataclasses.replace(SPEC, n_timesteps=300, variant="sac-long")
    committed_run(store, other)
    assert run_grid([other], tmp_path, n_workers=1, console=quiet()).skipped == [other]


def test_a_grid_asking_two_configurations_of_one_cell_is_refused(tmp_path):
    other_beta = dataclasses.replace(SPEC, seed=1, hyperparams=(("learning_starts", 150),))
    with pytest.raises(
        GridError, match=re.escape("its first run in the grid has hyperparams.learning_starts 100, this one asks for 150")
    ):
        run_grid([SPEC, other_beta], tmp_path, n_workers=1, console=quiet())
    with pytest.raises(GridError, match="is asked for 2 times"):
        run_grid([SPEC, SPEC], tmp_path, console=quiet())
    with pytest.raises(GridError, match="at least 1"):
        run_grid([SPEC], tmp_path, n_workers=0, console=quiet())
    with pytest.raises(ValueError, match="backend must be 'local' or 'dask'"):
        run_grid([SPEC], tmp_path, backend="slurm", console=quiet())
    assert list(ResultsStore(tmp_path).runs()) == []


def test_a_run_that_fails_is_recorded_and_counted(tmp_path):
    failing = dataclasses.replace(SPEC, hyperparams=(("not_a_parameter", 1),))
    summary = run_grid([failing], tmp_path, n_workers=1, console=quiet())
    ((spec, error),) = summary.failed
    assert spec == failing and "not_a_parameter" in error
    assert summary.completed == summary.skipped == summary.paused == [] and summary.stopped is None
    stored = ResultsStore(tmp_path).read(*failing.key)
    assert stored.info["status"] == "error" and stored.info["error"] == error
