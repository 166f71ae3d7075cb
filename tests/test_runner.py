"""One run of a grid, by the runner's public functions: a RunSpec trained into a folder, its record, its failure."""

import dataclasses
import os
import socket

import pandas as pd
import pytest
from conftest import TINY_SPEC

from sb3_meso.evaluation_files import EVALUATIONS_FILE
from sb3_meso.experiments.runner import (
    RUN_TMP_PREFIX,
    base_info,
    cpu_model,
    execute_run,
    expected_info,
    remove_stale_run_folders,
)
from sb3_meso.experiments.store import LOG_FILE, StoredRun, differing_settings

TINY = dataclasses.replace(TINY_SPEC, seed=1)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out_dir = tmp_path_factory.mktemp("run")
    return execute_run(TINY, out_dir), out_dir


def test_a_run_trains_its_budget_and_records_it(tiny_run):
    info, out_dir = tiny_run
    assert info["status"] == "ok", info.get("traceback")
    assert (info["n_timesteps"], info["trained_steps"]) == (200, 200)
    # SAC trains once per step after learning_starts: steps 101 to 200
    assert info["gradient_steps"] == 100
    assert info["hyperparams"]["learning_starts"] == 100 and info["hyperparams_overrides"] == {"learning_starts": 100}
    evaluations = pd.read_csv(out_dir / EVALUATIONS_FILE)
    assert evaluations["timesteps"].tolist() == [0, 100, 200]
    (stage,) = info["stages"]
    assert (stage["from_step"], stage["reached"]) == (0, 200) and stage["cpu"] == cpu_model() != ""
    assert info["wall_time_s"] >= stage["wall_time_s"] > 0
    assert (out_dir / LOG_FILE).stat().st_size > 0


def test_the_settings_a_run_records_are_those_expected_before_it_ran(tiny_run):
    """What compare checks a grid against before it runs (expected_info) is what the run then records."""
    info, out_dir = tiny_run
    recorded = StoredRun(out_dir, info).settings
    assert differing_settings(recorded, StoredRun(out_dir, expected_info(TINY)).settings) == []
    other = dataclasses.replace(TINY, eval_freq=50)
    assert differing_settings(recorded, StoredRun(out_dir, expected_info(other)).settings) == ["eval_freq", "spec.eval_freq"]


def test_base_info_holds_the_spec_and_the_overrides_apart():
    info = base_info(TINY)
    assert "hyperparams" not in info and info["hyperparams_overrides"] == {"learning_starts": 100}
    assert info["spec"]["n_timesteps"] == 200 and info["seed"] == 1 and info["host"] == socket.gethostname()


def test_a_run_that_raises_is_recorded_as_failed(tmp_path):
    spec = dataclasses.replace(TINY, hyperparams=(("not_a_parameter", 1),))
    info = execute_run(spec, tmp_path)
    assert info["status"] == "error"
    assert "not_a_parameter" in info["error"] and "Traceback" in info["traceback"]
    assert "not_a_parameter" in (tmp_path / LOG_FILE).read_text()


def test_only_the_folders_of_dead_workers_of_this_host_are_removed(tmp_path):
    host = socket.gethostname()
    dead = tmp_path / f"{RUN_TMP_PREFIX}{2**22 + 12345}@{host}@abc"
    alive = tmp_path / f"{RUN_TMP_PREFIX}{os.getpid()}@{host}@abc"
    elsewhere = tmp_path / f"{RUN_TMP_PREFIX}{2**22 + 12345}@another-{host}@abc"
    for folder in (dead, alive, elsewhere):
        folder.mkdir()
    assert remove_stale_run_folders(tmp_path) == [dead]
    assert not dead.exists() and alive.exists() and elsewhere.exists()
