"""
``sb3-meso compare`` against the faults of issue 22, the writing side: duplicate runs, a cell with two
configurations, symbolic links and unsafe names in the layout, a full disk, bad numbers, an unusable folder,
unusual ``run.json`` files, and a dask worker's death. Each test goes through the command (or the function that is
its real path) and checks what is refused before any compute, what is said, and that nothing finished is touched.

Names introduced by the fix are imported inside the tests, so that each test fails on its own on the code before it.
"""

import errno
import json
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ENV, FAIL_ENV_VAR, RUN_DIRS, tiny_grid

from sb3_meso.experiments import backends, compare
from sb3_meso.experiments.arguments import GridError, parse_per_env, parse_variants
from sb3_meso.experiments.backends import run_grid
from sb3_meso.experiments.grid import build_grid, validate_grid
from sb3_meso.experiments.spec import RunSpec
from sb3_meso.experiments.store import RUN_FILE, ResultsStore

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="POSIX signals, /proc, fork")

# MeSO that only steps the env (no gradient step before learning_starts), on a short budget: runs of seconds
FAST = [
    "--algos",
    "meso",
    "--envs",
    ENV,
    "--hyperparams",
    "meso:learning_starts=1000000",
    "--allow-untrained",
    "--n-eval-episodes",
    "1",
    "--n-timesteps",
    "200",
    "--eval-freq",
    "100",
    "--no-save-models",
]
# The tiny grid's settings (conftest.TINY_ARGS): ppo's override, and the meso cell's, for runs that join it
TINY_PPO = {"ppo": {"n_steps": 75}}
TINY_MESO = ["--algos", "meso", "--envs", ENV, "--n-timesteps", "300", "--eval-freq", "150", "--n-eval-episodes", "1"]


def run_compare(argv: list[str]) -> int:
    """``compare.main(argv)``: its exit status (0 when it returns)."""
    try:
        compare.main(argv)
    except SystemExit as exit_info:
        return 0 if exit_info.code is None else exit_info.code if isinstance(exit_info.code, int) else 1
    return 0


def mtimes(results: Path) -> dict[Path, int]:
    return {d: (results / d / RUN_FILE).stat().st_mtime_ns for d in RUN_DIRS}


@pytest.fixture
def grid_copy(tmp_path_factory: pytest.TempPathFactory, tmp_path: Path) -> Path:
    """A copy of the tiny grid's results (meso and ppo, seeds 0 and 1, finished)."""
    results = tmp_path / "results"
    shutil.copytree(tiny_grid(tmp_path_factory)["dir"], results)
    return results


# --- (2) duplicate runs --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "extra",
    [
        ["--seeds", "0", "0", "--n-workers", "2"],
        ["--seeds", "0", "--algo-seeds", "meso=1,1"],
        ["--seeds", "0", "--envs", ENV, ENV],
        ["--seeds", "0", "--algos", "meso", "meso"],
    ],
    ids=["seeds", "algo-seeds", "envs", "algos"],
)
def test_two_runs_in_one_folder_are_refused_before_any_run(tmp_path, capsys, extra):
    results = tmp_path / "results"
    assert run_compare([*FAST, *extra, "--results-dir", str(results)]) == 2
    out = capsys.readouterr().out
    assert "nothing was run" in out and ("more than once" in out or "one run folder holds one run" in out)
    assert not results.exists()


def test_run_grid_refuses_two_specs_of_one_folder(tmp_path):
    spec = RunSpec("meso", ENV, 0, n_timesteps=200, eval_freq=100, n_eval_episodes=1)
    with pytest.raises(GridError, match="asked for 2 times"):
        run_grid([spec, spec], tmp_path / "results", n_workers=2)
    assert not (tmp_path / "results").exists()


def test_a_run_whose_process_dies_is_never_counted_as_finished(grid_copy):
    from sb3_meso.experiments.runner import COMMITTED

    store = ResultsStore(grid_copy)
    spec = RunSpec("meso", ENV, 0, n_timesteps=300, eval_freq=150, n_eval_episodes=1)
    assert spec.relative_dir() == RUN_DIRS[0]
    # It said it committed and exited with 0: its run.json
    assert backends._outcome(store, spec, 0, COMMITTED)["status"] == "ok"
    # The same folder, a process that said nothing and exited with 1 (the second of two processes in one folder,
    # whose twin had committed): a failure, recorded, not the other's "ok"
    info = backends._outcome(store, spec, 1, None)
    assert info["status"] == "error" and "exited with code 1 before committing" in info["error"]
    assert json.loads((grid_copy / RUN_DIRS[0] / RUN_FILE).read_text())["status"] == "error"
    # Killed after it said it committed: a failure too, and a SIGKILL is not blamed on the OOM killer alone
    info = backends._outcome(store, spec, -signal.SIGKILL, COMMITTED)
    assert info["status"] == "error" and "after committing" in info["error"] and "by hand" in info["error"]
    # Its commit failed (a full disk): what the worker said is the error
    info = backends._outcome(store, spec, 1, "could not write its results: OSError: [Errno 28] No space left on device")
    assert "No space left on device" in info["error"]


# --- (3) a cell holds one configuration ----------------------------------------------------------------------


def edited_meso_yml(tmp_path: Path) -> str:
    """A copy of meso.yml with Pendulum's learning rate changed, as a user editing the file would."""
    from sb3_meso.zoo import default_conf_file

    text = Path(default_conf_file("meso")).read_text()
    assert "  learning_rate: !!float 1e-3\n" in text
    edited = tmp_path / "meso.yml"
    edited.write_text(text.replace("  learning_rate: !!float 1e-3\n", "  learning_rate: !!float 2e-3\n", 1))
    return str(edited)


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        ("beta", "the finished runs have hyperparams.beta 0.7, this grid asks for 0.0"),
        ("budget", "the finished runs have n_timesteps 300, this grid asks for 400"),
        ("meso.yml", "the finished runs have hyperparams.learning_rate 0.001, this grid asks for 0.002"),
        ("version", "the finished runs have sb3_meso 0.1.0, this grid asks for 99.0"),
        # The runs were eager (the test suite's SB3_MESO_COMPILE_UPDATE=0); the compiled step computes other digits
        ("compiled", "the finished runs have numerics.compiled_update false, this grid asks for true"),
    ],
)
def test_runs_of_another_configuration_do_not_join_a_cell(grid_copy, tmp_path, monkeypatch, capsys, change, expected):
    from sb3_meso.experiments import runner
    from sb3_meso.zoo import default_conf_file

    argv = [*TINY_MESO, "--seeds", "2", "--n-workers", "1", "--results-dir", str(grid_copy)]
    if change == "beta":
        argv += ["--hyperparams", "meso:beta=0.0"]
    elif change == "budget":
        argv[argv.index("300")] = "400"
    elif change == "meso.yml":
        edited = edited_meso_yml(tmp_path)
        monkeypatch.setattr(
            "sb3_meso.zoo.default_conf_file", lambda algo: edited if algo == "meso" else default_conf_file(algo)
        )
    elif change == "compiled":
        monkeypatch.setenv("SB3_MESO_COMPILE_UPDATE", "1")
    else:
        versions = runner._versions()
        monkeypatch.setattr(runner, "_versions", lambda: {**versions, "sb3_meso": "99.0"})
    before = mtimes(grid_copy)
    assert run_compare(argv) == 2
    out = capsys.readouterr().out
    assert "nothing was run" in out and "other settings" in out and expected in out
    assert "meso/Pendulum-v1 (seed_0, seed_1)" in out and "--variant NAME=ALGO:KEY=VALUE" in out
    assert not (grid_copy / ENV / "meso" / "seed_2").exists() and not (grid_copy / ENV / "meso" / "seed_2.partial").exists()
    assert mtimes(grid_copy) == before


def test_a_new_seed_of_the_same_configuration_and_a_variant_join_no_other_cell(grid_copy):
    from sb3_meso.experiments.backends import _cell_conflicts

    store = ResultsStore(grid_copy)
    same = build_grid(["meso"], [ENV], {"meso": [2]}, {ENV: 300}, {ENV: 150}, n_eval_episodes=1)
    variant = build_grid(
        [], [ENV], {"meso-b0": [0]}, {ENV: 300}, {ENV: 150}, n_eval_episodes=1, variants={"meso-b0": ("meso", {"beta": 0.0})}
    )
    assert _cell_conflicts(store, same + variant) == []
    # ... but one grid asking for two configurations in a cell is refused
    other = RunSpec("meso", ENV, 3, n_timesteps=400, eval_freq=150, n_eval_episodes=1)
    (conflict,) = _cell_conflicts(store, [*same, other])
    assert "seed 3 of the grid" in conflict
    assert "its first run in the grid has n_timesteps 300, this one asks for 400" in conflict


# --- (7) symbolic links ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("link", ["env", "algo", "seed", "partial"])
def test_compare_never_deletes_or_writes_through_a_symlink(tmp_path, capsys, link):
    results, victim = tmp_path / "results", tmp_path / "victim"
    important = victim / "meso" / "seed_0" / "important.txt"
    important.parent.mkdir(parents=True)
    important.write_text("keep me")
    layout = {
        "env": (results / ENV, victim),
        "algo": (results / ENV / "meso", victim / "meso"),
        "seed": (results / ENV / "meso" / "seed_0", victim / "meso" / "seed_0"),
        "partial": (results / ENV / "meso" / "seed_0.partial", victim / "meso" / "seed_0"),
    }
    path, target = layout[link]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.symlink_to(target, target_is_directory=True)
    assert run_compare([*FAST, "--seeds", "0", "--results-dir", str(results)]) == 2
    out = capsys.readouterr().out
    assert "symbolic link" in out and "nothing was run" in out
    assert important.read_text() == "keep me" and sorted(p.name for p in victim.rglob("*")) == sorted(
        ["meso", "seed_0", "important.txt"]
    )


def test_a_symlinked_lock_file_is_refused(tmp_path, capsys):
    results, victim = tmp_path / "results", tmp_path / "victim.txt"
    victim.write_text("keep me")
    results.mkdir()
    (results / ".sb3-meso.lock").symlink_to(victim)
    assert run_compare([*FAST, "--seeds", "0", "--results-dir", str(results)]) == 2
    assert "cannot be used as a results folder" in capsys.readouterr().out
    assert victim.read_text() == "keep me"


# --- (8) variant names ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("..", "is not a folder name"),
        (".", "is not a folder name"),
        ("_x", "is not a folder name"),
        ("sac", "is an algorithm's name"),
        ("TD3", "is an algorithm's name"),
        ("meso", "is one of --algos"),
    ],
)
def test_variant_names_stay_in_the_layout_and_name_no_algorithm(tmp_path, capsys, name, message):
    results = tmp_path / "results"
    assert run_compare([*FAST, "--seeds", "0", "--variant", f"{name}=meso:beta=0.5", "--results-dir", str(results)]) == 2
    out = capsys.readouterr().out
    assert "nothing was run" in out and f"{name!r}" in out and message in out
    assert not results.exists() and not list(tmp_path.rglob("seed_*"))


def test_a_variant_name_longer_than_a_folder_name_is_refused_before_any_run(tmp_path, capsys):
    results = tmp_path / "results"
    name = "v" * 300
    assert run_compare([*FAST, "--seeds", "0", "--variant", f"{name}=meso:beta=0.5", "--results-dir", str(results)]) == 2
    out = capsys.readouterr().out
    assert "nothing was run" in out and "is 300 bytes long, longer than a folder name may be (255)" in out
    assert not results.exists()


def test_a_variant_without_its_key_says_so():
    errors: list[str] = []
    parse_variants(["x=meso:", "y=meso:=1"], ["meso"], errors)
    assert errors == [
        "`variants`: 'x=meso:' is not NAME=ALGO:KEY=VALUE (no KEY=VALUE)",
        "`variants`: 'y=meso:=1' is not NAME=ALGO:KEY=VALUE (no KEY)",
    ]
    assert validate_grid(["meso"], [ENV], {"meso": {}}, parse_variants(["meso-b=meso:beta=0.5"], ["meso"])) == []


# --- (10) a full disk ------------------------------------------------------------------------------------------


def full_disk_at(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """
    ENOSPC when the content of a file ``name`` is flushed to disk (the fsync of its temporary file), as a full disk
    gives it: the temporary file is created and partly written first. Other files are written as usual.
    """
    real_fsync = os.fsync

    def fsync(descriptor: int) -> None:
        if os.path.basename(os.readlink(f"/proc/self/fd/{descriptor}")).startswith(f".{name}."):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(descriptor)

    monkeypatch.setattr(os, "fsync", fsync)


def test_a_full_disk_fails_the_run_and_stops_the_grid_cleanly(grid_copy, monkeypatch, capsys):
    """
    ENOSPC when a ``run.json`` is written, in the worker (its commit) and in compare (the failure record): that run
    fails with the message, the other run in flight is stopped, nothing finished is touched, no temporary file is
    left. Workers are forked here, so that they inherit the full disk.
    """
    full_disk_at(RUN_FILE, monkeypatch)
    monkeypatch.setattr(backends, "get_context", lambda method: multiprocessing.get_context("fork"))
    # seed 5 fails at once (no training): its failure record meets the full disk while seed 6 is in flight
    monkeypatch.setenv(FAIL_ENV_VAR, f"meso/{ENV}/5")
    before = mtimes(grid_copy)
    argv = [*TINY_MESO, "--seeds", "5", "6", "--n-workers", "2", "--no-save-models", "--results-dir", str(grid_copy)]
    assert run_compare(argv) == 1
    out = capsys.readouterr().out
    assert "No space left on device" in out and "stopped: the results folder cannot be written" in out
    # The log is where the run left it: its run.json could not be written, so its folder is still the .partial one
    assert f"FAILED meso/{ENV}/5" in out and f"(log: {grid_copy / ENV / 'meso' / 'seed_5.partial' / 'log.txt'})" in out
    assert mtimes(grid_copy) == before
    assert not list(grid_copy.rglob("*.tmp"))
    assert not (grid_copy / ENV / "meso" / "seed_5").exists() and not (grid_copy / ENV / "meso" / "seed_6").exists()


def test_a_full_disk_leaves_a_committed_run_and_no_temporary_file(grid_copy, monkeypatch):
    store = ResultsStore(grid_copy)
    before = (grid_copy / RUN_DIRS[0] / RUN_FILE).read_bytes()
    full_disk_at(RUN_FILE, monkeypatch)
    with pytest.raises(OSError, match="No space left"):
        store.record_failure(ENV, "meso", 0, {"error": "x"})
    assert (grid_copy / RUN_DIRS[0] / RUN_FILE).read_bytes() == before
    assert not list(grid_copy.rglob("*.tmp"))


# --- (11, 12) bad numbers and usage errors: exit 2, before the lock ---------------------------------------------


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--n-workers", "-1"], "--n-workers must be at least 1"),
        (["--n-workers", "0"], "--n-workers must be at least 1"),
        (["--n-threads", "0"], "--n-threads must be at least 1"),
        (["--n-eval-episodes", "0"], "--n-eval-episodes must be at least 1"),
        (["--n-timesteps", "-5"], "--n-timesteps: '-5' must be at least 1"),
        (["--n-timesteps", "0"], "--n-timesteps: '0' must be at least 1"),
        (["--n-timesteps", "abc"], "--n-timesteps: 'abc' is not N or ENV=N"),
        (["--n-timesteps", "inf"], "--n-timesteps: 'inf' is not N or ENV=N"),
        (["--n-timesteps", "1.5"], "--n-timesteps: '1.5' is not N or ENV=N"),
        (["--eval-freq", "0"], "--eval-freq: '0' must be at least 1"),
        (["--eval-freq", "abc"], "--eval-freq: 'abc' is not N or ENV=N"),
        (["--algo-seeds", "meso=x"], "--algo-seeds: 'meso=x' has a seed that is not an integer"),
        (["--seeds", "-1"], "negative seed"),
        (["--seeds", "4294967296"], "is given the seed 4294967296, above 4294967295"),
        (
            ["--hyperparams", "meso:learning_starts=1e2"],
            "the value '1e2' of 'meso:learning_starts=1e2' reads as the text '1e2', not a number (YAML 1.1 needs a dot "
            "and a signed exponent): write 100",
        ),
        (["--hyperparams", "meso:learning_rate=3e-4"], "write 0.0003"),
        (["--hyperparams", "meso:batch_size=0"], "batch_size 0 is below 1"),
    ],
)
def test_bad_numbers_are_usage_errors_before_the_lock(tmp_path, capsys, extra, message):
    results = tmp_path / "results"
    assert run_compare([*FAST, "--seeds", "0", *extra, "--results-dir", str(results)]) == 2
    out = capsys.readouterr().out
    assert "nothing was run" in out and message in out
    assert not results.exists()


def test_per_env_numbers_are_whole_and_positive():
    assert parse_per_env(["1e4", "B=20"], ["A", "B"], 0, "n_timesteps") == {"A": 10_000, "B": 20}
    for bad in ("-5", "0", "nan", "-inf", "2.5", "B=0"):
        with pytest.raises(GridError):
            parse_per_env([bad], ["A", "B"], 0, "n_timesteps")


@pytest.mark.parametrize("kind", ["file", "below a file", "read-only"])
def test_an_unusable_results_folder_is_a_one_line_refusal(tmp_path, capsys, kind):
    if kind == "read-only" and os.geteuid() == 0:
        pytest.skip("root writes into read-only folders")
    (tmp_path / "a_file").write_text("not a folder")
    results = {"file": tmp_path / "a_file", "below a file": tmp_path / "a_file" / "results"}.get(kind, tmp_path / "ro")
    if kind == "read-only":
        results.mkdir()
        results.chmod(0o500)
    try:
        assert run_compare([*FAST, "--seeds", "0", "--results-dir", str(results)]) == 2
    finally:
        if kind == "read-only":
            results.chmod(0o700)
    out = capsys.readouterr().out
    assert f"{results} cannot be used as a results folder" in out and "Traceback" not in out
    assert (tmp_path / "a_file").read_text() == "not a folder"


# --- (12) valid but unusual run.json files ---------------------------------------------------------------------


def test_unusual_run_json_files_are_damaged_runs_and_are_redone(grid_copy, monkeypatch, capsys):
    damages = {
        RUN_DIRS[0]: lambda info: {**info, "integrity": [1, 2]},
        RUN_DIRS[1]: lambda info: {**info, "n_timesteps": "abc"},
        RUN_DIRS[3]: lambda info: {key: value for key, value in info.items() if key != "wall_time_s"},
    }
    for folder, damage in damages.items():
        run_file = grid_copy / folder / RUN_FILE
        run_file.write_text(json.dumps(damage(json.loads(run_file.read_text()))))
    # what the grid hands its backend to run (a redone run's training is test_grid_faults' business)
    redone = []
    monkeypatch.setattr(backends, "_run_processes", lambda todo, *args: redone.extend(todo))
    specs = build_grid(
        ("meso", "ppo"), [ENV], {"meso": [0, 1], "ppo": [0, 1]}, {ENV: 300}, {ENV: 150}, 1, hyperparams=TINY_PPO
    )
    summary = run_grid(specs, grid_copy, n_workers=2)
    assert sorted(spec.relative_dir() for spec in redone) == sorted(damages)
    assert [spec.relative_dir() for spec in summary.skipped] == [RUN_DIRS[2]]
    assert capsys.readouterr().out.count("redoing") == 3


# --- smaller ones ----------------------------------------------------------------------------------------------


def test_an_interrupt_names_its_signal(tmp_path, monkeypatch, capsys):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(compare, "run_grid", interrupted)
    assert run_compare([*FAST, "--seeds", "0", "--results-dir", str(tmp_path / "results")]) == 130
    assert "interrupted (SIGINT)" in capsys.readouterr().out


def test_a_namespaced_env_is_one_folder_of_the_layout(tmp_path):
    store = ResultsStore(tmp_path)
    spec = RunSpec("meso", "ns/Env-v0", 0)
    assert spec.relative_dir() == Path("ns+Env-v0") / "meso" / "seed_0"
    assert store.run_dir(*spec.key) == tmp_path / spec.relative_dir()
    store.begin(*spec.key)
    store.commit(*spec.key, {"env_id": "ns/Env-v0", "algo": "meso", "variant": "", "seed": 0, "status": "error"})
    # the report's iteration finds it where the layout puts every run
    assert [run.path for run in store.runs()] == [tmp_path / spec.relative_dir()]


# --- (13) the dask backend: a worker's death, SIGTERM, temporary folders ----------------------------------------


def _wait_for(condition, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while not (found := condition()):
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)
    return found


@pytest.mark.timeout(300)
def test_a_dask_worker_death_fails_its_run_without_a_rerun_and_sigterm_stops_compare(tmp_path):
    pytest.importorskip("distributed")
    from sb3_meso.experiments.runner import RUN_TMP_PREFIX

    results, tmp = tmp_path / "results", tmp_path / "tmp"
    tmp.mkdir()
    # Two workers, two runs: once one worker is killed, dask's rerun of its run is the only task left to start
    argv = [*FAST, "--seeds", "0", "1", "--n-workers", "2", "--backend", "dask", "--results-dir", str(results)]
    argv[argv.index("200")] = "100000"  # long enough to be caught in flight
    argv += ["--checkpoint-freq", "0"]  # with no checkpoint to resume from, a rerun is refused
    output = tmp_path / "compare.out"
    with open(output, "w") as out:
        parent = subprocess.Popen(
            [sys.executable, "-m", "sb3_meso.experiments.compare", *argv],
            stdout=out,
            stderr=subprocess.STDOUT,
            env={**os.environ, "TMPDIR": str(tmp)},
        )
    try:
        # One run's worker (its pid is in its temporary folder's name) is killed mid-run
        _wait_for(lambda: len(list(tmp.glob(f"{RUN_TMP_PREFIX}*"))) == 2, 180, "both runs to start")
        first, second = sorted(tmp.glob(f"{RUN_TMP_PREFIX}*"))
        os.kill(int(first.name.removeprefix(RUN_TMP_PREFIX).split("@")[0]), signal.SIGKILL)
        (failed,) = _wait_for(lambda: list(results.glob(f"{ENV}/meso/seed_*/{RUN_FILE}")), 120, "the failure record")
        info = json.loads(failed.read_text())
        assert info["status"] == "error" and "RunRetried" in info["error"] and "died" in info["error"]
        # dask's rerun was stopped, and removed the killed worker's folder; the other run is still in flight
        assert not first.exists() and second.exists()
        parent.send_signal(signal.SIGTERM)
        assert parent.wait(timeout=120) == 130
    finally:
        parent.kill()
    text = output.read_text()
    # (dask's own log shows the refused rerun's exception; compare itself raises nothing)
    assert "interrupted (SIGTERM)" in text and "Traceback (most recent call last)" not in text
    assert [p.name for p in results.glob(f"{ENV}/meso/seed_*")] == [failed.parent.name]
    assert not list(tmp.glob(f"{RUN_TMP_PREFIX}*"))
