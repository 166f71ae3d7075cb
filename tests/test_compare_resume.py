"""``sb3-meso compare`` with exact checkpoints: a run killed in the middle resumes and ends as if never stopped."""

import json
import shutil
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest
from checkpoint_forgery import entry, payload_node, plant_in_state
from compare_faults import KILL_ENV_VAR

from sb3_meso.callbacks import ACTION_DIFFS_FILE, EVALUATIONS_FILE
from sb3_meso.checkpoint import STATE_FILE, checkpoint_dirs
from sb3_meso.experiments import compare
from sb3_meso.experiments.report.runs import wall_time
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
    # Both attempts count in its wall time: the killed one to the last step it recorded reaching (every 100 steps)
    killed, resumed = info["stages"]
    assert (killed["from_step"], killed["reached"], killed["stopped"]) == (0, 200, True) and killed["wall_time_s"] > 0
    assert (resumed["from_step"], resumed["reached"]) == (200, 400) and "stopped" not in resumed
    assert wall_time(info) == killed["wall_time_s"] + resumed["wall_time_s"] > info["wall_time_s"]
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


def test_runs_of_a_stopped_compare_resume_from_their_checkpoints(tmp_path):
    args = grid_args(tmp_path / "uninterrupted")
    args[args.index("--n-timesteps") + 1] = "600"
    compare.main(args)
    full = tmp_path / "uninterrupted" / RUN

    results = tmp_path / "stopped"
    args[args.index("--results-dir") + 1] = str(results)
    checkpoints = results / f"{RUN}.partial" / CHECKPOINTS_DIR
    process = subprocess.Popen([sys.executable, "-m", "sb3_meso.experiments.compare", *args], stdout=subprocess.DEVNULL)
    deadline = time.monotonic() + 300

    def latest_checkpoint_step() -> int:
        found = checkpoint_dirs(checkpoints)
        return int(found[-1].name.rsplit("_", 1)[1]) if found else 0

    while latest_checkpoint_step() < 300 and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    assert process.wait(timeout=120) == 130, "compare was stopped in the middle of its run"
    assert checkpoint_dirs(checkpoints), "the stopped run's checkpoints are left in its .partial folder"
    other_settings = tmp_path / "other_settings"
    shutil.copytree(results, other_settings)

    # The same command again: the run goes on from its latest checkpoint, to the uninterrupted run's numbers
    compare.main(args)
    info = json.loads((results / RUN / RUN_FILE).read_text())
    assert info["status"] == "ok" and info["resumed"][0]["from_step"] >= 300 and info["resumed"][0]["exact"]
    pd.testing.assert_frame_equal(evaluations(results / RUN), evaluations(full))
    assert (results / RUN / ACTION_DIFFS_FILE).read_bytes() == (full / ACTION_DIFFS_FILE).read_bytes()

    # Another command (here another evaluation schedule) does not go on from the first one's checkpoints
    args[args.index("--results-dir") + 1] = str(other_settings)
    args[args.index("--eval-freq") + 1] = "200"
    compare.main(args)
    info = json.loads((other_settings / RUN / RUN_FILE).read_text())
    assert info["status"] == "ok" and "resumed" not in info
    assert "belongs to a run with other settings" in info["checkpoint_refused"]
    assert "eval_freq 100 there, 200 now" in info["checkpoint_refused"]
    assert pd.read_csv(other_settings / RUN / EVALUATIONS_FILE)["timesteps"].tolist() == list(range(0, 601, 200))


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
    assert "checkpoint_200 is damaged: state.json" in info["checkpoint_refused"]
    assert "not resuming" in (results / RUN / LOG_FILE).read_text()
    full = tmp_path / "uninterrupted" / RUN
    pd.testing.assert_frame_equal(evaluations(results / RUN), evaluations(full))


@pytest.mark.timeout(600)
def test_a_killed_dask_worker_s_run_resumes_on_the_next_worker(tmp_path):
    pytest.importorskip("distributed")
    import os
    import signal
    import subprocess
    import sys
    import time

    from sb3_meso.experiments.backends import DASK_CHECKPOINTS_DIR
    from sb3_meso.experiments.runner import RUN_TMP_PREFIX

    # The eager step: no compilation in each of the three processes
    args = [*grid_args(tmp_path / "uninterrupted"), "meso:compile_update=False"]
    args[args.index("400")] = "800"
    compare.main(args)
    results, tmp = tmp_path / "dask", tmp_path / "tmp"
    tmp.mkdir()
    args[args.index(str(tmp_path / "uninterrupted"))] = str(results)
    with open(tmp_path / "compare.out", "w") as out:
        parent = subprocess.Popen(
            [sys.executable, "-m", "sb3_meso.experiments.compare", *args, "--backend", "dask"],
            stdout=out,
            stderr=subprocess.STDOUT,
            env={**os.environ, "TMPDIR": str(tmp)},
        )
    try:
        checkpoints = results / DASK_CHECKPOINTS_DIR / RUN
        deadline = time.monotonic() + 300
        while not any(int(path.name.split("_")[1]) >= 300 for path in checkpoint_dirs(checkpoints)):
            assert time.monotonic() < deadline and parent.poll() is None, "no checkpoint past step 0 in time"
            time.sleep(0.2)
        (worker_folder,) = tmp.glob(f"{RUN_TMP_PREFIX}*")
        os.kill(int(worker_folder.name.removeprefix(RUN_TMP_PREFIX).split("@")[0]), signal.SIGKILL)
        assert parent.wait(timeout=400) == 0, (tmp_path / "compare.out").read_text()
    finally:
        parent.kill()
    info = json.loads((results / RUN / RUN_FILE).read_text())
    assert info["status"] == "ok" and len(info["resumed"]) == 1 and info["resumed"][0]["from_step"] >= 300
    pd.testing.assert_frame_equal(evaluations(results / RUN), evaluations(tmp_path / "uninterrupted" / RUN))
    full = tmp_path / "uninterrupted" / RUN / ACTION_DIFFS_FILE
    assert (results / RUN / ACTION_DIFFS_FILE).read_bytes() == full.read_bytes()
    # The finished run's checkpoints are gone from the shared folder
    assert not checkpoints.exists()


FAMILY = ["meso", "meso_tqc", "meso_crossq", "sac", "td3", "ppo"]


def family_args(results) -> list[str]:
    """Every algorithm the bar names, MeSO's eager step as a variant, on both envs: budgets of whole PPO rollouts."""
    args = ["--algos", *FAMILY, "--variant", "meso-eager=meso:compile_update=False", "--envs", "Pendulum-v1"]
    args += ["Hopper-v5", "--seeds", "0", "--n-timesteps", "512", "--eval-freq", "128", "--n-eval-episodes", "1"]
    args += ["--checkpoint-freq", "128", "--n-workers", "2", "--no-save-models", "--results-dir", str(results)]
    overrides = [f"{algo}:policy_kwargs=dict(net_arch=[32, 32])" for algo in FAMILY]
    overrides += [f"{algo}:learning_starts=100" for algo in FAMILY if algo != "ppo"]
    return [*args, "--hyperparams", *overrides, "ppo:n_steps=64", "ppo:batch_size=64", "ppo:n_epochs=2"]


@pytest.mark.slow
def test_every_algorithm_killed_three_times_through_compare_equals_uninterrupted(tmp_path, monkeypatch):
    compare.main(family_args(tmp_path / "uninterrupted"))
    store = ResultsStore(tmp_path / "uninterrupted")
    assert len(list(store.runs())) == 14
    results = tmp_path / "killed"
    # Three kills per run, the second in the middle of a checkpoint write (the one after step 256)
    for kill in ("@200", "@checkpoint2", "@450"):
        runs = [f"{run.info['variant'] or run.info['algo']}/{run.info['env_id']}/0" for run in store.runs()]
        monkeypatch.setenv(KILL_ENV_VAR, ",".join(run + kill for run in runs))
        with pytest.raises(SystemExit):
            compare.main(family_args(results))
    monkeypatch.delenv(KILL_ENV_VAR)
    compare.main(family_args(results))
    for run in store.runs():
        killed = results / run.path.relative_to(tmp_path / "uninterrupted")
        info = json.loads((killed / RUN_FILE).read_text())
        assert info["status"] == "ok" and len(info["resumed"]) == 3, killed
        assert all(entry["exact"] for entry in info["resumed"])
        pd.testing.assert_frame_equal(evaluations(killed), evaluations(run.path), obj=str(killed))
        assert (killed / ACTION_DIFFS_FILE).read_bytes() == (run.path / ACTION_DIFFS_FILE).read_bytes(), killed


# --- issue 38: links in a run's checkpoints, an edited manifest ------------------------------------------------------


@pytest.fixture(scope="module")
def killed_results(tmp_path_factory):
    """The results folder of a grid whose run was killed at step 250: its failure record keeps checkpoint_200."""
    results = tmp_path_factory.mktemp("killed") / "results"
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(KILL_ENV_VAR, "meso/Pendulum-v1/0@250")
        with pytest.raises(SystemExit):
            compare.main(grid_args(results))
    assert checkpoint_dirs(results / RUN / CHECKPOINTS_DIR)
    return results


def files_below(folder) -> dict:
    return {path.relative_to(folder): path.read_bytes() for path in sorted(folder.rglob("*")) if path.is_file()}


@pytest.mark.parametrize("link", ["reached", "replay_buffer", "parked checkpoints"])
def test_a_link_in_a_run_s_checkpoints_is_refused_and_its_target_untouched(killed_results, tmp_path, capsys, link):
    """
    The three links of the issue, each to a target outside the results folder: compare refuses the grid before
    any run, naming the link, and neither the target nor the link is written, deleted or moved.
    """
    results, outside = tmp_path / "results", tmp_path / "outside"
    shutil.copytree(killed_results, results)
    outside.mkdir()
    checkpoints = results / RUN / CHECKPOINTS_DIR
    if link == "reached":
        (outside / "victim.txt").write_text("keep me")
        (checkpoints / "reached").unlink()
        path, target = checkpoints / "reached", outside / "victim.txt"
    elif link == "replay_buffer":
        shutil.move(checkpoints / "replay_buffer", outside / "replay_buffer")
        (outside / "replay_buffer" / "unrelated.txt").write_text("keep me")
        path, target = checkpoints / "replay_buffer", outside / "replay_buffer"
    else:
        # Where compare parks a stopped attempt's checkpoints while it empties the staging folder
        shutil.move(checkpoints, outside / "checkpoints")
        path, target = results / "Pendulum-v1" / "meso" / ".seed_0.partial.checkpoints", outside / "checkpoints"
    path.symlink_to(target, target_is_directory=target.is_dir())
    before = files_below(outside)
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        compare.main(grid_args(results))
    assert exit_info.value.code == 2
    out = capsys.readouterr().out
    assert "nothing was run" in out and f"{path} is a symbolic link (to {target})" in out
    assert files_below(outside) == before and path.is_symlink()
    assert json.loads((results / RUN / RUN_FILE).read_text())["status"] == "error"


def test_an_edited_manifest_is_refused_and_the_run_starts_over(killed_results, tmp_path):
    """
    The manifest's buffer position edited (500 to 400 in the issue; here 200 to 100): refused and named, and the run
    starts over, as for any damaged checkpoint (whose results equal the uninterrupted run's: the test above).
    """
    results = tmp_path / "results"
    shutil.copytree(killed_results, results)
    (checkpoint,) = checkpoint_dirs(results / RUN / CHECKPOINTS_DIR)
    manifest_path = checkpoint / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    assert manifest["replay_buffer"]["pos"] == 200
    manifest["replay_buffer"]["pos"] = 100
    manifest_path.write_text(json.dumps(manifest, indent=1))
    compare.main(grid_args(results))
    info = json.loads((results / RUN / RUN_FILE).read_text())
    assert info["status"] == "ok" and "resumed" not in info
    assert "checkpoint_200 is damaged: its manifest.json is not the one recorded" in info["checkpoint_refused"]
    assert "not resuming" in (results / RUN / LOG_FILE).read_text()


def test_a_payload_planted_in_a_run_s_checkpoint_is_refused_not_run_and_the_run_starts_over(killed_results, tmp_path):
    """A node that would run a command in the state's JSON, every hash made to match: the rerun refuses it, unrun."""
    results, marker = tmp_path / "results", tmp_path / "ran"
    shutil.copytree(killed_results, results)
    checkpoints = results / RUN / CHECKPOINTS_DIR
    plant_in_state(checkpoints, lambda state: entry(state, "action_noise").__setitem__(1, payload_node(marker)))
    compare.main(grid_args(results))
    info = json.loads((results / RUN / RUN_FILE).read_text())
    assert info["status"] == "ok" and "resumed" not in info
    refused = "checkpoint_200/state.json is not a state this format writes (it names the named tuple 'posix:system'"
    assert refused in info["checkpoint_refused"]
    assert not marker.exists()
