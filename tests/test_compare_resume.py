"""``sb3-meso compare`` with exact checkpoints: a run killed in the middle resumes and ends as if never stopped."""

import json

import pandas as pd
import pytest

from sb3_meso.callbacks import ACTION_DIFFS_FILE, EVALUATIONS_FILE
from sb3_meso.checkpoint import STATE_FILE, checkpoint_dirs
from sb3_meso.experiments import compare
from sb3_meso.experiments.runner import KILL_ENV_VAR
from sb3_meso.experiments.store import CHECKPOINTS_DIR, LOG_FILE, RUN_FILE, ResultsStore

RUN = "Pendulum-v1/meso/seed_0"


def grid_args(results) -> list[str]:
    args = ["--algos", "meso", "--envs", "Pendulum-v1", "--seeds", "0", "--n-timesteps", "400", "--eval-freq", "100"]
    args += ["--n-eval-episodes", "1", "--n-workers", "1", "--checkpoint-freq", "100", "--results-dir", str(results)]
    return [*args, "--hyperparams", "meso:learning_starts=100", "meso:policy_kwargs=dict(net_arch=[32, 32])"]


def evaluations(run_dir) -> pd.DataFrame:
    return pd.read_csv(run_dir / EVALUATIONS_FILE).drop(columns="wall_time_s")


def test_a_killed_run_resumes_from_its_checkpoint_to_the_same_results(tmp_path, monkeypatch):
    compare.main(grid_args(tmp_path / "uninterrupted"))
    full = tmp_path / "uninterrupted" / RUN

    results = tmp_path / "killed"
    monkeypatch.setenv(KILL_ENV_VAR, "meso/Pendulum-v1/0@250")
    with pytest.raises(SystemExit) as exit_info:
        compare.main(grid_args(results))
    assert exit_info.value.code == 1
    failed = json.loads((results / RUN / RUN_FILE).read_text())
    assert failed["status"] == "error" and "SIGKILL" in failed["error"]
    # The failure record keeps the run's checkpoints (the latest at step 200)
    assert [path.name for path in checkpoint_dirs(results / RUN / CHECKPOINTS_DIR)] == ["checkpoint_200"]

    monkeypatch.delenv(KILL_ENV_VAR)
    compare.main(grid_args(results))
    info = json.loads((results / RUN / RUN_FILE).read_text())
    assert info["status"] == "ok" and [entry["from_step"] for entry in info["resumed"]] == [200]
    assert info["resumed"][0]["steps_run_again"] == 0 and info["resumed"][0]["exact"]
    pd.testing.assert_frame_equal(evaluations(results / RUN), evaluations(full))
    assert (results / RUN / ACTION_DIFFS_FILE).read_bytes() == (full / ACTION_DIFFS_FILE).read_bytes()
    # A finished run holds no checkpoints, and counts as the same configuration as the uninterrupted one
    assert not (results / RUN / CHECKPOINTS_DIR).exists()
    resumed_run = ResultsStore(results).read("Pendulum-v1", "meso", 0)
    assert (
        resumed_run.ok
        and resumed_run.settings == ResultsStore(tmp_path / "uninterrupted").read("Pendulum-v1", "meso", 0).settings
    )


def test_checkpoints_left_by_a_killed_compare_move_into_the_next_attempt(tmp_path):
    store = ResultsStore(tmp_path)
    staging = store.staging_dir("Pendulum-v1", "meso", 0)
    (staging / CHECKPOINTS_DIR / "checkpoint_100").mkdir(parents=True)
    (staging / "evaluations.csv").write_text("left by the killed attempt\n")
    staging = store.begin("Pendulum-v1", "meso", 0)
    assert [path.name for path in staging.iterdir()] == [CHECKPOINTS_DIR]
    assert [path.name for path in checkpoint_dirs(staging / CHECKPOINTS_DIR)] == ["checkpoint_100"]


def test_a_damaged_checkpoint_is_refused_and_the_run_starts_over(tmp_path, monkeypatch):
    compare.main(grid_args(tmp_path / "uninterrupted"))
    results = tmp_path / "killed"
    monkeypatch.setenv(KILL_ENV_VAR, "meso/Pendulum-v1/0@250")
    with pytest.raises(SystemExit):
        compare.main(grid_args(results))
    (checkpoint,) = checkpoint_dirs(results / RUN / CHECKPOINTS_DIR)
    state = checkpoint / STATE_FILE
    state.write_bytes(state.read_bytes()[:-10])
    monkeypatch.delenv(KILL_ENV_VAR)
    compare.main(grid_args(results))
    info = json.loads((results / RUN / RUN_FILE).read_text())
    assert info["status"] == "ok" and "resumed" not in info
    assert "checkpoint_200 is damaged: state.pkl" in info["checkpoint_refused"]
    assert "not resuming" in (results / RUN / LOG_FILE).read_text()
    full = tmp_path / "uninterrupted" / RUN
    pd.testing.assert_frame_equal(evaluations(results / RUN), evaluations(full))
