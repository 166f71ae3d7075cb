"""The results folder's store, by its public functions: layout, commit, integrity, reading, settings and the lock."""

import json
import multiprocessing
import shutil
from pathlib import Path

import pytest

from sb3_meso.evaluation_files import EVALUATIONS_FILE
from sb3_meso.experiments.store import (
    PARTIAL_SUFFIX,
    RUN_FILE,
    ResultsFolderBusy,
    ResultsFolderUnusable,
    ResultsStore,
    StoredRun,
    differing_settings,
    env_folder,
)

EVALUATIONS = b"timesteps,mean_return\n0,1.0\n100,2.0\n200,3.0\n"


def info_of(seed: int = 0, **fields) -> dict:
    """A finished run's run.json as the runner writes it, less what the store adds."""
    return {
        "env_id": "Pendulum-v1",
        "algo": "sac",
        "seed": seed,
        "status": "ok",
        "n_timesteps": 200,
        "wall_time_s": 1.5,
        **fields,
    }


def commit_run(store: ResultsStore, seed: int = 0, evaluations: bytes = EVALUATIONS, **fields) -> dict:
    """A run written as compare writes one: into its staging folder, then committed."""
    staging = store.begin("Pendulum-v1", "sac", seed)
    (staging / EVALUATIONS_FILE).write_bytes(evaluations)
    return store.commit("Pendulum-v1", "sac", seed, info_of(seed, **fields))


def test_the_layout_names_each_run_one_folder(tmp_path):
    store = ResultsStore(tmp_path)
    assert store.run_dir("ns/Env-v0", "meso-pathwise", 3) == tmp_path / "ns+Env-v0" / "meso-pathwise" / "seed_3"
    assert store.staging_dir("ns/Env-v0", "meso", 3) == tmp_path / "ns+Env-v0" / "meso" / f"seed_3{PARTIAL_SUFFIX}"
    assert env_folder("ns/Env-v0") == "ns+Env-v0"
    for env_id, algo in [("..", "sac"), ("Env-v0", "a/b"), ("Env-v0", "..")]:
        with pytest.raises(ValueError, match="cannot be a folder of the results layout"):
            store.run_dir(env_id, algo, 0)


def test_a_committed_run_is_in_place_with_its_integrity_record_and_reads_back_finished(tmp_path):
    store = ResultsStore(tmp_path)
    info = commit_run(store)
    run_dir = store.run_dir("Pendulum-v1", "sac", 0)
    assert not store.staging_dir("Pendulum-v1", "sac", 0).exists()
    assert json.loads((run_dir / RUN_FILE).read_text()) == info
    record = info["integrity"]
    assert record["final_timestep"] == 200
    assert record["files"][EVALUATIONS_FILE]["rows"] == 3 and record["files"][EVALUATIONS_FILE]["bytes"] == len(EVALUATIONS)
    stored = store.read("Pendulum-v1", "sac", 0)
    assert stored.problems == [] and stored.ok and not stored.paused and stored.reached == 200
    assert [run.path for run in store.runs()] == [run_dir]


def test_a_file_changed_after_the_commit_is_damaged(tmp_path):
    store = ResultsStore(tmp_path)
    commit_run(store)
    with (store.run_dir("Pendulum-v1", "sac", 0) / EVALUATIONS_FILE).open("ab") as file:
        file.write(b"300,4.0\n")
    stored = store.read("Pendulum-v1", "sac", 0)
    assert not stored.ok and stored.reached is None
    assert stored.problems == [
        f"{EVALUATIONS_FILE}: differs from its integrity record (4 rows, {len(EVALUATIONS) + 8} bytes; recorded 3 rows, "
        f"{len(EVALUATIONS)} bytes)"
    ]


def test_a_run_short_of_its_budget_is_damaged_and_a_paused_run_reaches_its_stage(tmp_path):
    store = ResultsStore(tmp_path)
    commit_run(store, seed=0, n_timesteps=300)
    commit_run(store, seed=1, n_timesteps=300, status="paused", paused_at=200)
    short, paused = store.read("Pendulum-v1", "sac", 0), store.read("Pendulum-v1", "sac", 1)
    assert short.problems == [f"{EVALUATIONS_FILE}: last evaluation at step 200, before the budget 300"]
    assert paused.problems == [] and paused.paused and not paused.ok and paused.reached == 200


def test_a_failure_is_committed_and_not_checked_as_a_finished_run(tmp_path):
    store = ResultsStore(tmp_path)
    store.record_failure("Pendulum-v1", "sac", 0, {**info_of(), "error": "RuntimeError: boom"})
    stored = store.read("Pendulum-v1", "sac", 0)
    assert stored.problems == [] and not stored.ok and not stored.paused and stored.info["status"] == "error"
    assert store.read("Pendulum-v1", "sac", 1) is None


def test_runs_lists_a_copy_as_damaged_and_skips_staging_folders(tmp_path):
    store = ResultsStore(tmp_path)
    commit_run(store)
    run_dir = store.run_dir("Pendulum-v1", "sac", 0)
    shutil.copytree(run_dir, run_dir.with_name("seed_7"))
    store.begin("Pendulum-v1", "sac", 2)  # a run in flight
    runs = {run.path.name: run for run in store.runs()}
    assert sorted(runs) == ["seed_0", "seed_7"]
    assert runs["seed_0"].ok
    assert runs["seed_7"].problems == [
        f"{RUN_FILE} describes the run sac/Pendulum-v1/0, whose folder is Pendulum-v1/sac/seed_0, not this one (a copy, "
        "or a run moved)"
    ]


def test_writing_through_a_link_or_outside_a_run_folder_is_refused(tmp_path):
    store = ResultsStore(tmp_path / "results")
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "Pendulum-v1").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(ResultsFolderUnusable, match="is a symbolic link"):
        store.check_writable("Pendulum-v1", "sac", 0)
    with pytest.raises(ValueError, match="outside the run folder"):
        store.write_files("CartPole-v1", "sac", 0, {"../../escaped.txt": b"x"})
    assert not (tmp_path / "results" / "CartPole-v1" / "escaped.txt").exists()


def test_settings_leave_out_what_only_describes_one_run():
    base = StoredRun(Path("run"), info_of(hyperparams={"beta": 0.5}))
    other_seed = StoredRun(Path("run"), info_of(seed=3, wall_time_s=9.0, host="h", started_at="t", hyperparams={"beta": 0.5}))
    other_beta = StoredRun(Path("run"), info_of(hyperparams={"beta": 0.7}))
    assert base.settings["hyperparams.beta"] == "0.5" and "seed" not in base.settings
    assert differing_settings(base.settings, other_seed.settings) == []
    assert differing_settings(base.settings, other_beta.settings) == ["hyperparams.beta"]
    # A run recorded before variants existed is the plain algorithm's configuration
    plain = StoredRun(Path("run"), info_of(variant="", hyperparams={"beta": 0.5}))
    assert differing_settings(base.settings, plain.settings) == []
    assert differing_settings({"a": "1"}, {}) == ["a"]


def _try_lock(root: str, answer) -> None:
    try:
        with ResultsStore(root).lock():
            answer.send("got it")
    except ResultsFolderBusy as error:
        answer.send(str(error))


def test_the_lock_admits_one_writer(tmp_path):
    store = ResultsStore(tmp_path)
    receive, send = multiprocessing.Pipe(duplex=False)
    with store.lock():
        process = multiprocessing.get_context("spawn").Process(target=_try_lock, args=(str(tmp_path), send))
        process.start()
        process.join(60)
        assert "is in use by another `sb3-meso compare`" in receive.recv()
    # Released on leaving: the next writer gets it
    with store.lock():
        pass
    (tmp_path / "file").write_text("")
    not_a_folder = ResultsStore(tmp_path / "file")
    with pytest.raises(ResultsFolderUnusable, match="cannot be used as a results folder"), not_a_folder.lock():
        pass
