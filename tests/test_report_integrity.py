"""
``sb3-meso report`` on a damaged or crafted results folder (issue 22, the reading side): a cell pools one
configuration only, the folder decides what a run is (not its ``run.json``), nothing is read or written outside the
folders given, and an unusual ``run.json`` is a damaged run, not a traceback.

Each test copies the tiny grid (``conftest.tiny_grid``, trained once per session) and damages the copy.
"""

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
from conftest import ENV, tiny_grid

from sb3_meso.callbacks import ACTION_DIFFS_FILE, EVALUATIONS_FILE
from sb3_meso.experiments import report
from sb3_meso.experiments.report.figures import FIGURE_FILES, FIGURES_DIR
from sb3_meso.experiments.store import RUN_FILE, ResultsStore

MESO = Path(ENV) / "meso"


@pytest.fixture
def results(tmp_path_factory: pytest.TempPathFactory, tmp_path: Path) -> Path:
    """A copy of the tiny grid's results folder: meso and ppo, seeds 0 and 1, all finished."""
    copy = tmp_path / "results"
    shutil.copytree(tiny_grid(tmp_path_factory)["dir"], copy, symlinks=True)
    return copy


def _edit(run: Path, change: Callable[[dict[str, Any]], None]) -> None:
    """Rewrite ``run``'s ``run.json`` through ``change`` (which edits the parsed object in place)."""
    info = json.loads((run / RUN_FILE).read_text())
    change(info)
    (run / RUN_FILE).write_text(json.dumps(info))


def _copy_as_seed(results: Path, source: str, seed: int, change: Callable[[dict[str, Any]], None] | None = None) -> Path:
    """Copy the meso run ``source`` to a new seed, its ``run.json`` saying so, then ``change`` it."""
    run = results / MESO / f"seed_{seed}"
    shutil.copytree(results / MESO / source, run)

    def reseed(info: dict[str, Any]) -> None:
        info["seed"] = info["spec"]["seed"] = seed
        if change is not None:
            change(info)

    _edit(run, reseed)
    return run


def _report(results: Path, output: Path) -> tuple[dict[str, str], dict[str, str]]:
    """Run ``sb3-meso report``: ``{algo: seeds}`` of summary.csv, and ``{left-out path: reasons}``."""
    _, left_out = report.write_report(results, output)
    summary = pd.read_csv(output / report.SUMMARY_FILE, dtype={"seeds": str})
    seeds = dict(zip(summary["algo"], summary["seeds"], strict=True))
    return seeds, {str(path.relative_to(results)): "; ".join(problems) for path, problems in left_out}


# --- (3) one configuration per cell -----------------------------------------------------------------------


def _set(*keys: str, value: Any) -> Callable[[dict[str, Any]], None]:
    """An edit that sets the nested key ``keys`` of ``run.json`` to ``value``."""

    def change(info: dict[str, Any]) -> None:
        target = info
        for key in keys[:-1]:
            target = target[key]
        target[keys[-1]] = value

    return change


def _budget(info: dict[str, Any]) -> None:
    # A run of 150 steps (its evaluations reach that budget): a complete run, of another configuration
    info["n_timesteps"] = info["spec"]["n_timesteps"] = 150


@pytest.mark.parametrize(
    ("change", "named"),
    [
        (_set("hyperparams", "beta", value=0.0), "hyperparams.beta: 0.7 (seeds 0 1), 0.0 (seed 2)"),
        (_budget, "n_timesteps: 300 (seeds 0 1), 150 (seed 2)"),
        (_set("versions", "sb3_meso", value="0.0.1"), 'versions.sb3_meso: "0.1.0" (seeds 0 1), "0.0.1" (seed 2)'),
        # A setting that only some runs record (a newer sb3-meso recording the hash of meso.yml, say)
        (_set("config_sha256", value="abc"), 'config_sha256: (not recorded) (seeds 0 1), "abc" (seed 2)'),
    ],
)
def test_runs_with_other_settings_are_not_pooled_into_one_row(results, tmp_path, capsys, change, named):
    _copy_as_seed(results, "seed_0", 2, change)
    seeds, left_out = _report(results, tmp_path / "out")
    assert seeds == {"ppo": "0 1"}, "meso's cell mixes configurations: it has no row"
    reason = left_out[str(MESO)]
    assert "3 runs with different settings, not pooled" in reason and named in reason
    assert named in (tmp_path / "out" / report.REPORT_FILE).read_text()
    with pytest.raises(SystemExit) as strict:
        report.main([str(results), "--output-dir", str(tmp_path / "out"), "--strict"])
    assert strict.value.code == 1
    assert named in capsys.readouterr().err


def test_the_issues_four_runs_are_refused_with_every_differing_setting(results, tmp_path):
    # seeds 0-1 as they are, seed 2 with beta 0, seed 3 with another budget: one cell, three configurations
    _copy_as_seed(results, "seed_0", 2, _set("hyperparams", "beta", value=0.0))
    _copy_as_seed(results, "seed_1", 3, _budget)
    seeds, left_out = _report(results, tmp_path / "out")
    assert "meso" not in seeds
    reason = left_out[str(MESO)]
    assert "4 runs with different settings" in reason
    assert "hyperparams.beta: 0.7 (seeds 0 1 3), 0.0 (seed 2)" in reason
    assert "n_timesteps: 300 (seeds 0 1 2), 150 (seed 3)" in reason


def test_runs_that_differ_only_in_their_circumstances_are_pooled(results, tmp_path):
    def elsewhere(info: dict[str, Any]) -> None:
        info.update(host="another-host", n_threads=4, device="cpu", wall_time_s=1.0, started_at="x", finished_at="y")
        info["versions"].update(torch="2.99.0+cu999", numpy="9.9.9", python="3.99.0")

    _copy_as_seed(results, "seed_0", 2, elsewhere)
    seeds, left_out = _report(results, tmp_path / "out")
    assert seeds == {"meso": "0 1 2", "ppo": "0 1"} and left_out == {}


# --- (5) the folder decides what a run is ------------------------------------------------------------------


def _link(path: Path, target: str) -> None:
    path.symlink_to(target, target_is_directory=True)


@pytest.mark.parametrize(
    ("damage", "left_out_path", "reason"),
    [
        (lambda r: shutil.copytree(r / MESO / "seed_0", r / MESO / "seed_0.bak"), MESO / "seed_0.bak", "a copy"),
        (lambda r: shutil.copytree(r / MESO / "seed_0", r / MESO / "seed_7"), MESO / "seed_7", "a copy"),
        (lambda r: _link(r / MESO / "seed_2", "seed_0"), MESO / "seed_2", "symbolic link"),
        (lambda r: _link(r / ENV / "meso2", "meso"), Path(ENV) / "meso2", "symbolic link"),
        (lambda r: _link(r / "Other-v0", ENV), Path("Other-v0"), "symbolic link"),
        # a meso run in sac's folder: its run.json says meso, the folder sac
        (lambda r: shutil.copytree(r / MESO / "seed_0", r / ENV / "sac" / "seed_0"), Path(ENV) / "sac" / "seed_0", "moved"),
    ],
    ids=["seed_0.bak", "cp -r seed_0 seed_7", "seed_2 -> seed_0", "meso2 -> meso", "Other-v0 -> Pendulum-v1", "meso in sac"],
)
def test_copies_links_and_misplaced_runs_are_not_counted(results, tmp_path, damage, left_out_path, reason):
    damage(results)
    seeds, left_out = _report(results, tmp_path / "out")
    assert seeds == {"meso": "0 1", "ppo": "0 1"}
    assert list(left_out) == [str(left_out_path)] and reason in left_out[str(left_out_path)]


def test_read_does_not_follow_a_link_on_the_way_to_a_run(results):
    (results / "Other-v0").symlink_to(ENV, target_is_directory=True)
    stored = ResultsStore(results).read("Other-v0", "meso", 0)
    assert stored is not None and not stored.ok and stored.info is None
    assert "symbolic link" in stored.problems[0]


# --- (6) nothing read or written outside the folders given --------------------------------------------------


@pytest.mark.parametrize("folder", [ENV, "+..+..+..+outside+PWNED"], ids=["in Pendulum-v1", "in a folder named after it"])
def test_a_crafted_env_id_writes_nothing_outside(results, tmp_path, folder):
    outside = tmp_path / "outside"
    outside.mkdir()
    # The folder a heatmap named "fig5_action_diffs_/../../../outside/PWNED.png" needs to climb out
    (results / FIGURES_DIR / "fig5_action_diffs_").mkdir(parents=True)
    run = results / folder / "meso" / "seed_0"
    if not run.exists():
        shutil.copytree(results / MESO / "seed_0", run)
    _edit(run, _set("env_id", value="/../../../outside/PWNED"))
    report.main([str(results)])
    assert list(outside.iterdir()) == []
    written = [path for path in (results / FIGURES_DIR).rglob("*") if path.is_file()]
    assert written and all(path.parent == results / FIGURES_DIR for path in written)


def test_links_in_the_output_are_replaced_not_followed(results, tmp_path):
    victims = {name: tmp_path / f"victim_{name}" for name in (report.REPORT_FILE, report.SUMMARY_FILE)}
    for name, victim in victims.items():
        victim.write_text("precious")
        (results / name).symlink_to(victim)
    victim_figures = tmp_path / "victim_figures"
    victim_figures.mkdir()
    (victim_figures / "keep.txt").write_text("precious")
    (results / FIGURES_DIR).symlink_to(victim_figures, target_is_directory=True)

    report.main([str(results)])
    assert all(victim.read_text() == "precious" for victim in victims.values())
    assert [path.name for path in victim_figures.iterdir()] == ["keep.txt"]
    for path in [*(results / name for name in victims), results / FIGURES_DIR]:
        assert not path.is_symlink()
    assert "## Pendulum-v1" in (results / report.REPORT_FILE).read_text()
    assert (results / FIGURES_DIR / FIGURE_FILES["curves"]).is_file()
    assert not [path for path in results.iterdir() if path.name.endswith(".tmp")], "a temporary file was left"


def _file_record(path: Path) -> dict[str, Any]:
    # What the integrity record holds for a file (the same as ResultsStore.integrity_record computes)
    return ResultsStore.integrity_record(path.parent)["files"][path.name]


@pytest.mark.parametrize(
    "name",
    ["../../../../outside/evaluations.csv", "ABSOLUTE", "zoo/../evaluations.csv"],
    ids=["climbs out", "absolute", "with a separator"],
)
def test_integrity_names_outside_the_run_folder_are_not_read(results, tmp_path, name):
    run = results / MESO / "seed_0"
    outside = tmp_path / "outside" / EVALUATIONS_FILE
    outside.parent.mkdir()
    shutil.copy(run / EVALUATIONS_FILE, outside)
    name = str(outside) if name == "ABSOLUTE" else name
    # A record that matches the file it names: a report that read it would find nothing wrong
    _edit(run, _set("integrity", "files", name, value=_file_record(outside)))
    seeds, left_out = _report(results, tmp_path / "out")
    assert seeds == {"meso": "1", "ppo": "0 1"}
    assert "not a file of the run folder" in left_out[str(MESO / "seed_0")]


@pytest.mark.parametrize("name", [EVALUATIONS_FILE, ACTION_DIFFS_FILE, RUN_FILE])
def test_a_run_file_that_is_a_link_is_not_read(results, tmp_path, name):
    run = results / MESO / "seed_0"
    outside = tmp_path / name
    shutil.move(run / name, outside)
    (run / name).symlink_to(outside)  # the same content, read from outside the results folder
    seeds, left_out = _report(results, tmp_path / "out")
    assert seeds == {"meso": "1", "ppo": "0 1"}
    assert f"{name}: a symbolic link" in left_out[str(MESO / "seed_0")]


# --- (12) unusual run.json: a damaged run, not a traceback --------------------------------------------------


def _remove(key: str) -> Callable[[dict[str, Any]], None]:
    return lambda info: info.pop(key)


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        (_set("integrity", value=[1, 2]), "the integrity record is [1, 2]"),
        (_set("integrity", "files", EVALUATIONS_FILE, value=5), f"the integrity record of {EVALUATIONS_FILE} is 5"),
        (_set("integrity", "files", value={}), f"{EVALUATIONS_FILE}: not in the integrity record"),
        (_set("n_timesteps", value="abc"), "n_timesteps is 'abc'"),
        (_remove("wall_time_s"), "wall_time_s is missing"),
        (_set("seed", value="0"), "seed is missing or of the wrong type"),
        (_remove("env_id"), "env_id, algo, variant or seed is missing"),
    ],
    ids=["integrity list", "file record 5", "no files recorded", "n_timesteps abc", "no wall_time_s", "seed '0'", "no env_id"],
)
def test_an_unusual_run_json_is_a_damaged_run(results, tmp_path, change, reason):
    _edit(results / MESO / "seed_0", change)
    seeds, left_out = _report(results, tmp_path / "out")
    assert seeds == {"meso": "1", "ppo": "0 1"}
    assert list(left_out) == [str(MESO / "seed_0")] and reason in left_out[str(MESO / "seed_0")]


def _old_format(run: Path, budget: bool) -> None:
    """Make ``run`` look written before sb3-meso recorded integrity (and, without ``budget``, its budget)."""

    def strip(info: dict[str, Any]) -> None:
        del info["integrity"]
        if not budget:
            del info["n_timesteps"]

    _edit(run, strip)


def _cut(path: Path, keep: Callable[[str], str]) -> None:
    """Replace the last line of ``path`` by ``keep(line)``."""
    *lines, last = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines) + keep(last))


@pytest.mark.parametrize(
    ("budget", "keep", "reason"),
    [
        # the last evaluation deleted: without a budget nothing shows that the run stopped early
        (False, lambda line: "", "no n_timesteps (the budget)"),
        (True, lambda line: line[:-6], "the last row is cut (no line end)"),
        (True, lambda line: ",".join(line.split(",")[:5]) + "\r\n", "row 3 has 5 fields, the header 13"),
    ],
    ids=["no budget, last row gone", "last row cut mid-field", "last row missing fields"],
)
def test_an_old_format_run_cut_short_is_left_out(results, tmp_path, budget, keep, reason):
    run = results / MESO / "seed_0"
    _old_format(run, budget)
    _cut(run / EVALUATIONS_FILE, keep)
    seeds, left_out = _report(results, tmp_path / "out")
    assert seeds == {"meso": "1", "ppo": "0 1"}
    assert reason in left_out[str(MESO / "seed_0")]


def test_an_old_format_run_that_is_whole_is_read(results, tmp_path):
    # The committed grids' runs: no integrity record, a budget, every row whole
    _old_format(results / MESO / "seed_0", budget=True)
    seeds, left_out = _report(results, tmp_path / "out")
    assert seeds == {"meso": "0 1", "ppo": "0 1"} and left_out == {}


@pytest.mark.parametrize("where", ["missing", "a file", "below a file"])
def test_an_unusable_results_folder_gives_one_line(tmp_path, where):
    (tmp_path / "file").write_text("x")
    path = {"missing": tmp_path / "none", "a file": tmp_path / "file", "below a file": tmp_path / "file" / "results"}[where]
    with pytest.raises(SystemExit) as exit_info:
        report.main([str(path), "--output-dir", str(tmp_path / "out")])
    message = str(exit_info.value.code)
    assert message == f"sb3-meso report: {path} is not a folder (nothing was written)"
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("where", ["a file", "below a file"])
def test_an_unusable_output_folder_gives_one_line(results, tmp_path, where):
    (tmp_path / "file").write_text("x")
    output = tmp_path / "file" if where == "a file" else tmp_path / "file" / "out"
    with pytest.raises(SystemExit) as exit_info:
        report.main([str(results), "--output-dir", str(output)])
    message = str(exit_info.value.code)
    assert message.startswith(f"sb3-meso report: cannot write the report into {output} (") and "\n" not in message
    assert (tmp_path / "file").read_text() == "x"


def test_permissions_of_written_files_follow_the_umask(results, tmp_path):
    # The temporary file each output is written through must not leave it readable by its owner only
    report.write_report(results, tmp_path / "out")
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "out" / report.REPORT_FILE).stat().st_mode & 0o777 == 0o666 & ~umask
