"""``sb3-meso compare --until``: a run taken to a stage of its budget, paused there, and continued bit for bit."""

import json

import pandas as pd
import pytest
import torch as th

from sb3_meso import MeSO
from sb3_meso.callbacks import ACTION_DIFFS_FILE, EVALUATIONS_FILE
from sb3_meso.checkpoint import checkpoint_dirs
from sb3_meso.experiments import compare
from sb3_meso.experiments.runner import STAGES_FILE, expected_info
from sb3_meso.experiments.spec import RunSpec
from sb3_meso.experiments.store import CHECKPOINTS_DIR, RUN_FILE, ResultsStore

TASKS = {
    # env: budget, stages, evaluation interval
    "Pendulum-v1": (600, (200, 400), 100),
    "Hopper-v5": (600, (250, 400), 50),
}


def grid_args(results, env_id: str, until: int | None = None) -> list[str]:
    budget, _, eval_freq = TASKS[env_id]
    args = ["--algos", "meso", "--envs", env_id, "--seeds", "0", "--n-timesteps", str(budget)]
    args += ["--eval-freq", str(eval_freq), "--n-eval-episodes", "1", "--n-workers", "1", "--checkpoint-freq", "100"]
    args += ["--results-dir", str(results), "--hyperparams", "meso:learning_starts=100"]
    args += ["meso:policy_kwargs=dict(net_arch=[32, 32])"]
    return [*args, "--until", str(until)] if until else args


def run_info(results, env_id: str) -> dict:
    return json.loads((results / env_id / "meso" / "seed_0" / RUN_FILE).read_text())


def parameters(run_dir) -> dict[str, th.Tensor]:
    (model_file,) = (run_dir / "zoo").rglob("*.zip")
    return MeSO.load(model_file, device="cpu").policy.state_dict()


@pytest.mark.parametrize(
    "env_id, compiled",
    [
        ("Pendulum-v1", False),
        pytest.param("Pendulum-v1", True, marks=pytest.mark.slow),
        ("Hopper-v5", False),
        pytest.param("Hopper-v5", True, marks=pytest.mark.slow),
    ],
)
def test_a_run_paused_at_two_stages_equals_the_run_that_never_paused(tmp_path, monkeypatch, env_id, compiled):
    monkeypatch.setenv("SB3_MESO_COMPILE_UPDATE", "1" if compiled else "0")
    budget, stages, _ = TASKS[env_id]
    compare.main(grid_args(tmp_path / "whole", env_id))
    whole = tmp_path / "whole" / env_id / "meso" / "seed_0"

    results = tmp_path / "staged"
    run_dir = results / env_id / "meso" / "seed_0"
    for stage in stages:
        compare.main(grid_args(results, env_id, until=stage))
        info = run_info(results, env_id)
        assert (info["status"], info["paused_at"], info["n_timesteps"]) == ("paused", stage, budget)
        # Paused: its evaluations so far are the whole run's, to the stage; its checkpoint waits in its folder
        evaluations = pd.read_csv(run_dir / EVALUATIONS_FILE).drop(columns="wall_time_s")
        expected = pd.read_csv(whole / EVALUATIONS_FILE).drop(columns="wall_time_s")
        pd.testing.assert_frame_equal(evaluations, expected[expected["timesteps"] <= stage])
        assert [path.name for path in checkpoint_dirs(run_dir / CHECKPOINTS_DIR)] == [f"checkpoint_{stage}"]
        stored = ResultsStore(results).read(env_id, "meso", 0)
        assert stored.paused and not stored.ok and stored.reached == stage

    # The same stage again: nothing to do
    compare.main(grid_args(results, env_id, until=stages[-1]))
    assert run_info(results, env_id)["paused_at"] == stages[-1]

    compare.main(grid_args(results, env_id))
    info = run_info(results, env_id)
    assert info["status"] == "ok" and [entry["from_step"] for entry in info["resumed"]] == list(stages)
    assert all(entry["exact"] and entry["steps_run_again"] == 0 for entry in info["resumed"])
    assert [(stage["from_step"], stage["reached"]) for stage in info["stages"]] == [
        (0, stages[0]),
        (stages[0], stages[1]),
        (stages[1], budget),
    ]
    assert all(stage["cpu"] for stage in info["stages"])
    for name in (EVALUATIONS_FILE, ACTION_DIFFS_FILE):
        assert (
            pd.read_csv(run_dir / name)
            .drop(columns="wall_time_s", errors="ignore")
            .equals(pd.read_csv(whole / name).drop(columns="wall_time_s", errors="ignore"))
        ), name
    for (name, staged), (_, uninterrupted) in zip(parameters(run_dir).items(), parameters(whole).items(), strict=True):
        assert th.equal(staged, uninterrupted), name
    # The finished run is one configuration with the run that never paused, and keeps no checkpoints
    assert (
        ResultsStore(results).read(env_id, "meso", 0).settings
        == ResultsStore(tmp_path / "whole").read(env_id, "meso", 0).settings
    )
    assert not (run_dir / CHECKPOINTS_DIR).exists()


def test_a_paused_run_is_not_continued_under_other_settings(tmp_path, capsys):
    compare.main(grid_args(tmp_path, "Pendulum-v1", until=200))
    args = grid_args(tmp_path, "Pendulum-v1", until=400)
    args[args.index("--eval-freq") + 1] = "200"
    with pytest.raises(SystemExit) as exit_info:
        compare.main(args)
    assert exit_info.value.code == 2
    assert "eval_freq 100, this grid asks for 200" in capsys.readouterr().out
    # Refused before anything ran: the paused run and its checkpoint are as they were
    assert run_info(tmp_path, "Pendulum-v1")["status"] == "paused"
    assert checkpoint_dirs(tmp_path / "Pendulum-v1" / "meso" / "seed_0" / CHECKPOINTS_DIR)
    assert (tmp_path / "Pendulum-v1" / "meso" / "seed_0" / CHECKPOINTS_DIR / STAGES_FILE).is_file()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--until", "0"], "--until must be a step >= 1"),
        (["--until", "200", "--checkpoint-freq", "0"], "it needs --checkpoint-freq > 0"),
        (["--until", "200", "--backend", "dask", "--scheduler-address", "tcp://127.0.0.1:1"], "needs --checkpoint-dir"),
    ],
)
def test_until_is_refused_where_no_run_could_pause(tmp_path, capsys, extra, message):
    with pytest.raises(SystemExit) as exit_info:
        compare.main([*grid_args(tmp_path, "Pendulum-v1"), *extra])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().out
    assert not (tmp_path / "Pendulum-v1").exists()


def test_alpha_prime_horizon_from_the_command_line_is_a_recorded_setting():
    spec = RunSpec("meso", "Pendulum-v1", 0, n_timesteps=2000, hyperparams=(("alpha_prime_horizon", 1_000_000),))
    info = expected_info(spec)
    assert info["hyperparams"]["alpha_prime_horizon"] == 1_000_000
    assert info["hyperparams_overrides"] == {"alpha_prime_horizon": 1_000_000}
