"""``sb3-meso compare`` on a tiny grid: files, resume, crash reporting, dask backend."""

import json
import shutil
from pathlib import Path

import pandas as pd
import pytest
import torch as th
from conftest import ALGOS, ENV, EVAL_FREQ, FAIL_ENV_VAR, N_TIMESTEPS, RUN_DIRS, SEEDS, TINY_ARGS, tiny_grid

from sb3_meso.callbacks import ACTION_DIFFS_FILE, EVALUATIONS_FILE
from sb3_meso.experiments import compare
from sb3_meso.experiments.arguments import GridError, parse_algo_seeds, parse_hyperparams, parse_per_env, parse_variants
from sb3_meso.experiments.backends import run_grid
from sb3_meso.experiments.grid import build_grid, unrunnable_here, validate_grid
from sb3_meso.experiments.store import RUN_FILE

# The tiny grid's PPO rollouts: n_envs 4 x this n_steps, which divides its budget (compare refuses a budget that is not
# a whole number of rollouts)
TINY_PPO_N_STEPS = int(next(item for item in TINY_ARGS if item.startswith("ppo:n_steps=")).partition("=")[2])


def _mtimes(results: Path) -> dict[Path, int]:
    return {d: (results / d / RUN_FILE).stat().st_mtime_ns for d in RUN_DIRS}


def test_crash_is_reported_and_the_rest_finish(tmp_path_factory, capsys):
    grid = tiny_grid(tmp_path_factory)
    assert grid["exit_code"] == 1
    first = grid["first_info"]
    failed = Path(ENV) / "meso" / "seed_1"
    assert first[failed]["status"] == "error"
    assert FAIL_ENV_VAR in first[failed]["error"] and "Traceback" in first[failed]["traceback"]
    assert all(first[d]["status"] == "ok" for d in RUN_DIRS if d != failed)
    # the second invocation retried the crashed run, and only it
    results = grid["dir"]
    infos = {d: json.loads((results / d / RUN_FILE).read_text()) for d in RUN_DIRS}
    assert all(info["status"] == "ok" for info in infos.values())
    assert [d for d in RUN_DIRS if infos[d]["started_at"] != first[d]["started_at"]] == [failed]


def test_tiny_grid_writes_every_file(tmp_path_factory):
    results = tiny_grid(tmp_path_factory)["dir"]
    assert sorted(p.relative_to(results) for p in results.glob("*/*/seed_*")) == sorted(RUN_DIRS)
    for d in RUN_DIRS:
        run = results / d
        info = json.loads((run / RUN_FILE).read_text())
        assert (info["algo"], info["env_id"], info["status"]) == (d.parts[1], ENV, "ok")
        assert info["wall_time_s"] > 0 and info["n_timesteps"] == N_TIMESTEPS
        evaluations = pd.read_csv(run / EVALUATIONS_FILE)
        assert evaluations["timesteps"].iloc[0] == 0 and evaluations["timesteps"].iloc[-1] >= N_TIMESTEPS
        assert evaluations["mean_ep_length"].eq(200).all()
        diffs = pd.read_csv(run / ACTION_DIFFS_FILE)
        assert len(diffs) == 199 and list(diffs.columns) == ["timesteps", "step", "d_0"]
        # the zoo's own files: hyperparameters used, and the saved model
        zoo_run = run / "zoo" / d.parts[1] / f"{ENV}_1"
        assert (zoo_run / ENV / "config.yml").is_file()
        assert (zoo_run / f"{ENV}.zip").is_file()
        assert (run / "log.txt").is_file()
    meso_info = json.loads((results / RUN_DIRS[0] / RUN_FILE).read_text())
    # meso got its hyperparameters from our meso.yml (beta), PPO the override on top of the zoo's file
    assert meso_info["hyperparams"]["beta"] == 0.7
    ppo_info = json.loads((results / RUN_DIRS[2] / RUN_FILE).read_text())
    assert ppo_info["hyperparams"]["n_steps"] == TINY_PPO_N_STEPS and ppo_info["hyperparams"]["n_envs"] == 4
    # PPO: whole rollouts of 4 envs x n_steps make its budget: it stops there, as the off-policy runs do
    assert N_TIMESTEPS % (4 * TINY_PPO_N_STEPS) == 0
    assert pd.read_csv(results / RUN_DIRS[2] / EVALUATIONS_FILE)["timesteps"].iloc[-1] == N_TIMESTEPS
    assert pd.read_csv(results / RUN_DIRS[0] / EVALUATIONS_FILE)["timesteps"].iloc[-1] == N_TIMESTEPS
    # off-policy runs record Q, PPO does not
    assert pd.read_csv(results / RUN_DIRS[0] / EVALUATIONS_FILE)["q_min_mean"].notna().any()
    assert pd.read_csv(results / RUN_DIRS[2] / EVALUATIONS_FILE)["q_min_mean"].isna().all()


def test_rerun_does_nothing_and_deleted_run_is_redone(tmp_path_factory, tmp_path):
    results = tmp_path / "results"
    shutil.copytree(tiny_grid(tmp_path_factory)["dir"], results)
    specs = build_grid(
        ALGOS,
        [ENV],
        {a: list(SEEDS) for a in ALGOS},
        {ENV: N_TIMESTEPS},
        {ENV: EVAL_FREQ},
        n_eval_episodes=1,
        hyperparams={"ppo": {"n_steps": TINY_PPO_N_STEPS}},
    )
    before = _mtimes(results)
    summary = run_grid(specs, results, n_workers=2)
    assert (len(summary.skipped), summary.completed, summary.failed) == (4, [], [])
    assert _mtimes(results) == before

    # one run deleted, another one interrupted (only a stale .partial folder with junk is left)
    redo_deleted, redo_interrupted = RUN_DIRS[1], RUN_DIRS[2]
    shutil.rmtree(results / redo_deleted)
    shutil.rmtree(results / redo_interrupted)
    partial = results / redo_interrupted.with_name(redo_interrupted.name + ".partial")
    (partial / "zoo").mkdir(parents=True)
    (partial / "junk.txt").write_text("left by a killed run")
    summary = run_grid(specs, results, n_workers=2)
    assert sorted(s.relative_dir() for s in summary.completed) == sorted([redo_deleted, redo_interrupted])
    assert len(summary.skipped) == 2 and summary.failed == []
    after = _mtimes(results)
    assert all(after[d] == before[d] for d in RUN_DIRS if d not in (redo_deleted, redo_interrupted))
    assert not partial.exists() and not (results / redo_interrupted / "junk.txt").exists()
    # the redone runs are the same runs (same seed: same numbers)
    original = tiny_grid(tmp_path_factory)["dir"]
    for d in (redo_deleted, redo_interrupted):
        new = pd.read_csv(results / d / EVALUATIONS_FILE).drop(columns="wall_time_s")
        old = pd.read_csv(original / d / EVALUATIONS_FILE).drop(columns="wall_time_s")
        pd.testing.assert_frame_equal(new, old)


def test_other_settings_are_refused(tmp_path_factory, capsys):
    results = tiny_grid(tmp_path_factory)["dir"]
    before = _mtimes(results)
    # twice the budget: a whole number of PPO's rollouts still
    args = [a if a != str(N_TIMESTEPS) else str(2 * N_TIMESTEPS) for a in TINY_ARGS]
    with pytest.raises(SystemExit) as exc_info:
        compare.main([*args, "--results-dir", str(results)])
    # a usage error, not a failed run
    assert exc_info.value.code == 2
    out = " ".join(capsys.readouterr().out.split())
    assert "nothing was run" in out and "other settings" in out
    assert f"the finished runs have n_timesteps {N_TIMESTEPS}, this grid asks for {2 * N_TIMESTEPS}" in out
    assert "a new results folder (--results-dir)" in out and "--variant NAME=ALGO:KEY=VALUE" in out
    assert _mtimes(results) == before


def test_cli_parsing():
    envs = ["Pendulum-v1", "Hopper-v5"]
    assert parse_per_env(["5000", "Hopper-v5=1e4"], envs, 0, "n_timesteps") == {
        "Pendulum-v1": 5000,
        "Hopper-v5": 10000,
    }
    assert parse_algo_seeds(["td3=0,1"], ["meso", "td3"], [0, 1, 2]) == {"meso": [0, 1, 2], "td3": [0, 1]}
    assert parse_hyperparams(["td3:learning_starts=1000", "td3:policy_kwargs=dict(net_arch=[64])"], ["td3"]) == {
        "td3": {"learning_starts": 1000, "policy_kwargs": "dict(net_arch=[64])"}
    }
    with pytest.raises(GridError, match=r"`n_timesteps`: 'Walker2d-v5' is not one of `envs`"):
        parse_per_env(["Walker2d-v5=10"], envs, 0, "n_timesteps")
    with pytest.raises(GridError, match=r"`hyperparams`: 'learning_starts=1000' is not ALGO:KEY=VALUE"):
        parse_hyperparams(["learning_starts=1000"], ["td3"])
    grid = build_grid(
        ["ppo", "meso"], envs, {"ppo": [0], "meso": [0, 1]}, {"Pendulum-v1": 100, "Hopper-v5": 200}, dict.fromkeys(envs, 50)
    )
    assert len(grid) == 6
    # most expensive first: off-policy on the longest budget
    assert (grid[0].algo, grid[0].env_id) == ("meso", "Hopper-v5") and grid[-1].algo == "ppo"


def test_dask_backend_gives_the_same_files(tmp_path_factory, tmp_path):
    distributed = pytest.importorskip("distributed")
    local = tiny_grid(tmp_path_factory)["dir"]
    results = tmp_path / "dask_results"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        compare.main(
            [*TINY_ARGS, "--results-dir", str(results), "--backend", "dask", "--scheduler-address", cluster.scheduler_address]
        )
    local_files = sorted(
        p.relative_to(local)
        for p in local.rglob("*")
        if p.is_file() and p.name not in ("report.md", "summary.csv") and "figures" not in p.parts
    )
    dask_files = sorted(p.relative_to(results) for p in results.rglob("*") if p.is_file())
    # Both folders hold the lock file of the compare that wrote them; the run files must be the same
    assert dask_files == local_files
    for d in RUN_DIRS:
        assert json.loads((results / d / RUN_FILE).read_text())["status"] == "ok"
        for name in (EVALUATIONS_FILE, ACTION_DIFFS_FILE):
            new = pd.read_csv(results / d / name).drop(columns="wall_time_s", errors="ignore")
            old = pd.read_csv(local / d / name).drop(columns="wall_time_s", errors="ignore")
            pd.testing.assert_frame_equal(new, old)


def test_variants_run_beside_their_algorithm_under_their_own_name():
    errors: list[str] = []
    variants = parse_variants(
        ["meso-pathwise=meso:forward_kl_gradient=pathwise", "meso-pathwise=meso:beta=0.5"], ["meso", "sac"], errors
    )
    assert errors == [] and variants == {"meso-pathwise": ("meso", {"forward_kl_gradient": "pathwise", "beta": 0.5})}
    grid = build_grid(
        ["meso", "sac"],
        [ENV],
        {"meso": [0, 1], "sac": [0, 1], "meso-pathwise": [0]},
        {ENV: 100},
        {ENV: 50},
        hyperparams={"meso": {"learning_starts": 10}},
        variants=variants,
    )
    (variant,) = [spec for spec in grid if spec.variant]
    assert (variant.algo, variant.label, variant.seed) == ("meso", "meso-pathwise", 0)
    assert variant.relative_dir() == Path(ENV) / "meso-pathwise" / "seed_0"
    # the base algorithm's overrides, plus the variant's own
    assert dict(variant.hyperparams) == {"learning_starts": 10, "forward_kl_gradient": "pathwise", "beta": 0.5}
    assert len(grid) == 5


@pytest.mark.parametrize("has_bf16", [False, True])
def test_bf16_grid_on_a_cpu_without_bf16_is_refused_before_any_run(monkeypatch, tmp_path, capsys, has_bf16):
    monkeypatch.setattr(th.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: has_bf16)
    variants = parse_variants(["meso-bf16=meso:bf16_matmul=True"], ["meso"])
    errors = unrunnable_here({"meso": {}, "sac": {}}, variants)
    if has_bf16:
        assert errors == []
        return
    assert errors == [
        "`hyperparams`: meso-bf16: bf16_matmul=True, but this machine's CPU has no bf16 matrix instructions (AMX or "
        "AVX-512-BF16), so its runs would fail; run the grid on a CPU that has them (or on dask workers that do)"
    ]
    argv = ["--algos", "meso", "--variant", "meso-bf16=meso:bf16_matmul=True", "--envs", ENV, "--seeds", "0"]
    with pytest.raises(SystemExit) as exit_info:
        compare.main([*argv, "--n-timesteps", "300", "--results-dir", str(tmp_path / "results")])
    assert exit_info.value.code == 2
    assert "nothing was run" in capsys.readouterr().out and not (tmp_path / "results").exists()


def test_bad_variants_are_listed():
    errors: list[str] = []
    parse_variants(["meso=meso:beta=0.5", "nokey", "x=meso:beta=["], ["meso"], errors)
    assert len(errors) == 3
    variants = parse_variants(["bad=meso:forward_kl_gradient=bogus", "other=nosuch:x=1"], ["meso"])
    errors = validate_grid(["meso"], [ENV], {"meso": {}}, variants)
    assert any("bad: `forward_kl_gradient` must be one of" in e for e in errors)
    assert any("`variants`: unknown algorithm 'nosuch'" in e for e in errors)
