"""
Faults a grid must survive: a second compare on the same folder, a killed compare, a killed worker, damaged files,
bad input. Each test reproduces the fault and checks that nothing finished is lost or altered, and what is said.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import RUN_DIRS, TINY_ARGS, tiny_grid

from sb3_meso.callbacks import EVALUATIONS_FILE
from sb3_meso.experiments import compare, report
from sb3_meso.experiments.backends import run_grid
from sb3_meso.experiments.evaluation import evaluation_warnings, plan_evaluations
from sb3_meso.experiments.grid import build_grid
from sb3_meso.experiments.store import RUN_FILE, ResultsStore

ENV = "Pendulum-v1"
# The tiny grid's PPO override (conftest.TINY_ARGS), for runs that join its cells
TINY_OVERRIDES = {"ppo": {"n_steps": int(next(a for a in TINY_ARGS if a.startswith("ppo:n_steps=")).partition("=")[2])}}
# MeSO that only steps the env (no gradient step before learning_starts, which compare runs with --allow-untrained
# only): runs of a few seconds
FAST_MESO = ["--algos", "meso", "--envs", ENV, "--hyperparams", "meso:learning_starts=1000000", "--allow-untrained"]
FAST_MESO += ["--n-eval-episodes", "1"]


def compare_command(results: Path, seeds: list[int], n_timesteps: int, n_workers: int) -> list[str]:
    return [
        sys.executable,
        "-m",
        "sb3_meso.experiments.compare",
        *FAST_MESO,
        "--seeds",
        *map(str, seeds),
        "--n-timesteps",
        str(n_timesteps),
        "--n-workers",
        str(n_workers),
        "--no-save-models",
        "--results-dir",
        str(results),
    ]


def start_compare(results: Path, seeds: list[int]) -> subprocess.Popen:
    """One worker, 30k-step runs: long enough to be caught in flight. Its output goes to a file beside the results."""
    output = open(results.parent / "compare.out", "w")  # noqa: SIM115 (closed by read_output)
    return subprocess.Popen(compare_command(results, seeds, 30_000, 1), stdout=output, stderr=subprocess.STDOUT)


def read_output(parent: subprocess.Popen, results: Path) -> str:
    parent.wait(timeout=300)
    return (results.parent / "compare.out").read_text()


def children_of(pid: int) -> list[int]:
    """The worker processes of ``pid``: its children that run multiprocessing's spawned entry (not its resource tracker)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes()
        except OSError:
            continue
        if int(fields[1]) == pid and b"spawn_main" in cmdline:
            found.append(int(stat.parent.name))
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def wait_for(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def partials(results: Path) -> list[Path]:
    return sorted(results.glob("*/*/seed_*.partial"))


def committed(results: Path) -> dict[str, dict]:
    return {
        str(path.relative_to(results)): json.loads((path / RUN_FILE).read_text()) for path in results.glob("*/*/seed_*[0-9]")
    }


pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc and sends POSIX signals")


def test_second_compare_on_the_same_folder_is_refused(tmp_path):
    results = tmp_path / "results"
    first = subprocess.Popen(compare_command(results, [0, 1], 20_000, 1), stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    try:
        wait_for(lambda: partials(results), 60, "the first compare to start a run")
        second = subprocess.run(compare_command(results, [0, 1], 20_000, 1), capture_output=True, text=True, timeout=120)
        assert second.returncode == 2
        assert "in use by another `sb3-meso compare`" in second.stdout
        assert first.wait(timeout=300) == 0
    finally:
        first.kill()
    runs = committed(results)
    assert sorted(runs) == [f"{ENV}/meso/seed_0", f"{ENV}/meso/seed_1"]
    assert all(info["status"] == "ok" for info in runs.values())
    # Nothing doubled: every run verifies, and the report reads them
    assert all(run.ok for run in ResultsStore(results).runs())
    report_path, incomplete = report.write_report(results)
    assert incomplete == [] and report_path.is_file()


def test_killing_compare_leaves_no_worker_and_a_rerun_redoes_the_runs_in_flight(tmp_path):
    results = tmp_path / "results"
    parent = subprocess.Popen(
        compare_command(results, [0, 1], 30_000, 2), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    wait_for(lambda: len(partials(results)) == 2, 60, "both runs to start")
    workers = children_of(parent.pid)
    assert workers, "compare has no worker process"
    parent.send_signal(signal.SIGKILL)
    parent.wait(timeout=10)
    wait_for(lambda: not any(alive(pid) for pid in workers), 10, "the workers to die with their parent")
    # No orphan committed anything after its parent died
    time.sleep(1.0)
    assert committed(results) == {}
    assert len(partials(results)) == 2
    rerun = subprocess.run(compare_command(results, [0, 1], 30_000, 2), capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stdout
    assert partials(results) == []
    assert all(info["status"] == "ok" for info in committed(results).values()) and len(committed(results)) == 2


def test_sigterm_stops_the_grid_cleanly(tmp_path):
    results = tmp_path / "results"
    parent = start_compare(results, [0])
    wait_for(lambda: partials(results), 60, "the run to start")
    workers = children_of(parent.pid)
    parent.send_signal(signal.SIGTERM)
    output = read_output(parent, results)
    assert parent.returncode == 130
    assert "interrupted" in output and ".partial" in output
    assert not any(alive(pid) for pid in workers)
    assert committed(results) == {} and len(partials(results)) == 1


def test_a_killed_worker_fails_only_its_run(tmp_path):
    results = tmp_path / "results"
    parent = start_compare(results, [0, 1])
    wait_for(lambda: partials(results), 60, "the first run to start")
    (victim_dir,) = partials(results)
    wait_for(lambda: children_of(parent.pid), 10, "the worker process")
    for pid in children_of(parent.pid):  # as the out-of-memory killer would
        os.kill(pid, signal.SIGKILL)
    output = read_output(parent, results)
    assert parent.returncode == 1
    runs = committed(results)
    victim = str(victim_dir.relative_to(results)).removesuffix(".partial")
    survivor = next(name for name in runs if name != victim)
    assert runs[survivor]["status"] == "ok"
    assert runs[victim]["status"] == "error" and "killed by SIGKILL" in runs[victim]["error"]
    assert (results / victim / "log.txt").is_file(), "the killed run keeps its log"
    assert f"FAILED meso/{ENV}/{victim[-1]}" in output and "log.txt" in output
    # A rerun redoes only the failed run
    survivor_mtime = (results / survivor / RUN_FILE).stat().st_mtime_ns
    rerun = subprocess.run(compare_command(results, [0, 1], 30_000, 1), capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stdout
    assert (results / survivor / RUN_FILE).stat().st_mtime_ns == survivor_mtime
    assert committed(results)[victim]["status"] == "ok"


# --- damaged files ------------------------------------------------------------------------------------------


@pytest.fixture
def grid_copy(tmp_path_factory, tmp_path) -> Path:
    results = tmp_path / "results"
    shutil.copytree(tiny_grid(tmp_path_factory)["dir"], results)
    return results


def test_truncated_csv_is_left_out_named_and_redone(grid_copy, tmp_path, capsys):
    damaged = grid_copy / RUN_DIRS[0]
    evaluations = damaged / EVALUATIONS_FILE
    lines = evaluations.read_text().splitlines(keepends=True)
    evaluations.write_text("".join(lines[:-1]))
    (stored,) = [run for run in ResultsStore(grid_copy).runs() if run.path == damaged]
    assert not stored.ok
    assert any("differs from its integrity record" in problem for problem in stored.problems)
    assert any("before the budget" in problem for problem in stored.problems)

    report.main([str(grid_copy), "--output-dir", str(tmp_path / "out")])
    text = (tmp_path / "out" / "report.md").read_text()
    assert "Incomplete or damaged runs" in text and str(RUN_DIRS[0]) in text and "evaluations.csv" in text
    assert "left out" in capsys.readouterr().err
    with pytest.raises(SystemExit) as strict:
        report.main([str(grid_copy), "--output-dir", str(tmp_path / "out"), "--strict"])
    assert strict.value.code == 1

    # compare does not count it as finished: it redoes it, and only it
    untouched = {d: (grid_copy / d / RUN_FILE).stat().st_mtime_ns for d in RUN_DIRS[1:]}
    specs = build_grid(
        ("meso", "ppo"), [ENV], {"meso": [0, 1], "ppo": [0, 1]}, {ENV: 300}, {ENV: 150}, 1, hyperparams=TINY_OVERRIDES
    )
    summary = run_grid(specs, grid_copy, n_workers=1)
    assert [spec.relative_dir() for spec in summary.completed] == [RUN_DIRS[0]]
    assert {d: (grid_copy / d / RUN_FILE).stat().st_mtime_ns for d in RUN_DIRS[1:]} == untouched
    assert all(run.ok for run in ResultsStore(grid_copy).runs())


def test_duplicate_rows_are_caught(grid_copy):
    evaluations = grid_copy / RUN_DIRS[1] / EVALUATIONS_FILE
    lines = evaluations.read_text().splitlines(keepends=True)
    evaluations.write_text("".join([*lines, lines[-1]]))
    (stored,) = [run for run in ResultsStore(grid_copy).runs() if run.path == grid_copy / RUN_DIRS[1]]
    assert any("duplicate rows" in problem for problem in stored.problems)


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda run: (run / RUN_FILE).write_text((run / RUN_FILE).read_text()[:40]), "run.json: not valid JSON"),
        (lambda run: (run / EVALUATIONS_FILE).write_text(""), "evaluations.csv"),
        (lambda run: (run / EVALUATIONS_FILE).unlink(), "evaluations.csv: missing"),
    ],
)
def test_damaged_files_give_a_message_not_a_traceback(grid_copy, tmp_path, damage, message):
    damage(grid_copy / RUN_DIRS[2])
    report_path, incomplete = report.write_report(grid_copy, tmp_path)
    assert [path for path, _ in incomplete] == [grid_copy / RUN_DIRS[2]]
    assert message in "; ".join(incomplete[0][1])
    assert message in report_path.read_text()


def test_report_on_a_missing_folder_creates_nothing(tmp_path):
    missing = tmp_path / "no_such_grid"
    with pytest.raises(SystemExit, match="is not a folder"):
        report.main([str(missing)])
    assert not missing.exists()


def test_remote_files_cannot_escape_the_run_folder(tmp_path):
    store = ResultsStore(tmp_path)
    with pytest.raises(ValueError, match="outside the run folder"):
        store.write_files(ENV, "meso", 0, {"../../../escaped.txt": b"x"})
    assert not (tmp_path / "escaped.txt").exists() and not (tmp_path.parent / "escaped.txt").exists()
    store.write_files(ENV, "meso", 0, {"zoo/ok.txt": b"x"})
    assert (store.staging_dir(ENV, "meso", 0) / "zoo" / "ok.txt").read_bytes() == b"x"


# --- bad input, refused before any compute -----------------------------------------------------------------


def test_bad_input_is_listed_before_any_run(tmp_path, capsys):
    results = tmp_path / "results"
    argv = [
        "--algos",
        "meso",
        "sac",
        "nosuchalgo",
        "--envs",
        "Pendulm-v1",
        "Pendulum-v1",
        "--hyperparams",
        "meso:foo=1",
        "meso:beta=-1",
        "sac:learning_starts=[",
        "--results-dir",
        str(results),
    ]
    with pytest.raises(SystemExit) as exit_info:
        compare.main(argv)
    assert exit_info.value.code == 2
    out = capsys.readouterr().out
    assert "nothing was run" in out
    assert "unknown algorithm 'nosuchalgo'" in out
    assert "Pendulm" in out and "Did you mean: `Pendulum`?" in out
    assert "meso does not take 'foo'" in out
    assert "`beta` must be a finite float >= 0, got -1" in out
    assert "not valid YAML" in out
    assert not results.exists()


def test_default_eval_freq_adapts_to_a_short_budget():
    # no step limit known (the share cannot be counted): about 20 evaluations on a budget below the default interval
    plans = plan_evaluations(None, None, ["A", "B"], {"A": 800, "B": 50_000}, {"A": None, "B": None})
    assert {env: plan.eval_freq for env, plan in plans.items()} == {"A": 40, "B": 10_000}
    assert "its cost is not known" in plans["A"].describe("A")
    plans = plan_evaluations(["5000"], None, ["A"], {"A": 800}, {"A": None})
    assert plans["A"].eval_freq == 5000
    assert any("only the evaluations at the start and the final one" in w for w in evaluation_warnings(plans))
