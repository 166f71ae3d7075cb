"""
What a grid costs, said before any run (and a grid of more than an hour run only when asked for), and the time its
unfinished runs still take, from the rates its finished runs measured.
"""

import pytest
from conftest import compare_exit_code
from rl_zoo3.utils import ALGOS
from stable_baselines3 import PPO, SAC

from sb3_meso.experiments.cost import (
    ENV_STEP_S,
    GRADIENT_STEP_FIXED_S,
    GRADIENT_STEP_PER_SAMPLE_S,
    RUN_START_S,
    RunCost,
    gradient_steps,
    grid_cost,
    run_cost,
    schedule_length,
    time_left,
)
from sb3_meso.experiments.evaluation import EvaluationPlan
from sb3_meso.experiments.spec import RunSpec

ENV = "Pendulum-v1"

# Six runs of a million steps, one at a time: days by the docs' figures
LONG_GRID = ["--algos", "meso", "sac", "--envs", ENV, "--seeds", "0", "1", "2", "--n-timesteps", "1000000"]
LONG_GRID += ["--n-workers", "1", "--no-save-models"]


def test_gradient_steps_follow_sb3s_schedule():
    # off-policy: one gradient step per env step after learning_starts
    off = {"learning_starts": 100, "train_freq": 1, "gradient_steps": 1, "batch_size": 256}
    assert gradient_steps(SAC, off, 1100, 200) == (1000, 256)
    # train_freq 4 steps of 2 envs, gradient_steps -1: as many gradient steps as transitions collected
    assert gradient_steps(SAC, {**off, "train_freq": 4, "n_envs": 2, "gradient_steps": -1}, 1100, 200) == (1000, 256)
    # train_freq in episodes: an episode counted at the env's step limit
    assert gradient_steps(SAC, {**off, "train_freq": [1, "episode"]}, 1100, 200) == (5, 256)
    # on-policy: n_epochs passes of minibatches over each rollout of n_steps x n_envs
    on = {"n_steps": 1024, "n_envs": 4, "batch_size": 64, "n_epochs": 10}
    assert gradient_steps(PPO, on, 8192, 200) == (2 * 10 * 64, 64)
    assert gradient_steps(ALGOS["a2c"], {"n_steps": 5}, 100, 200) == (20, 5)  # A2C: one step per rollout


def test_a_runs_time_is_its_steps_at_the_docs_figures():
    spec = RunSpec("sac", ENV, 0, n_timesteps=1100)
    cost = RunCost(spec, env_steps=1100, eval_steps=400, gradient_steps=1000, batch_size=256)
    per_gradient_step = GRADIENT_STEP_FIXED_S + 256 * GRADIENT_STEP_PER_SAMPLE_S
    assert cost.seconds == pytest.approx(RUN_START_S + 1500 * ENV_STEP_S + 1000 * per_gradient_step)


def test_finished_and_paused_runs_count_only_what_is_left():
    hyperparams = {"learning_starts": 0, "train_freq": 1, "gradient_steps": 1, "batch_size": 256, "n_timesteps": 1000}
    evaluation = EvaluationPlan(eval_freq=500, n_eval_episodes=1, budget=1000, episode_steps=200)  # 3 x 200 steps
    spec = RunSpec("sac", ENV, 0, n_timesteps=1000)
    whole = run_cost(spec, SAC, hyperparams, evaluation)
    assert (whole.env_steps, whole.eval_steps, whole.gradient_steps) == (1000, 600, 1000)
    half = run_cost(spec, SAC, hyperparams, evaluation, reached=500)
    assert (half.env_steps, half.eval_steps, half.gradient_steps) == (500, 300, 500)
    # to a stage: up to it only
    staged = run_cost(RunSpec("sac", ENV, 0, n_timesteps=1000, until=250), SAC, hyperparams, evaluation)
    assert (staged.env_steps, staged.gradient_steps) == (250, 250)
    specs = [spec, RunSpec("sac", ENV, 1, n_timesteps=1000), RunSpec("sac", ENV, 2, n_timesteps=1000)]
    cost = grid_cost(specs, {("sac", ENV): hyperparams}, {ENV: evaluation}, 2, {spec.key: 1000, specs[1].key: 500})
    assert cost.n_done == 1 and [run.env_steps for run in cost.runs] == [500, 1000]
    assert "2 runs (1 more have nothing left), 1,500 env steps (and at most 900 evaluating), 1,500 gradient" in (
        cost.describe()
    )
    assert "docs/performance.md" in cost.describe()


def test_runs_are_placed_on_the_first_worker_free():
    assert schedule_length([3, 3, 3], 2) == 6
    assert schedule_length([3, 1, 1, 1], 2) == 3
    # runs in flight first: one worker busy for 5 more seconds
    assert schedule_length([2, 2], 2, busy=[5]) == 5
    assert schedule_length([], 2) == 0


def test_the_time_left_is_from_the_runs_left_and_their_measured_rates():
    # no rate measured before a run has finished
    assert time_left([("meso", 4.0)], [], [], 2) is None
    # meso took 10 s per unit of cost: two runs of cost 4 pending, one in flight for 15 s of its 40
    finished = [("meso", 4.0, 40.0)]
    assert time_left([("meso", 4.0), ("meso", 4.0)], [("meso", 4.0, 15.0)], finished, 2) == 65.0
    # an algorithm with no finished run of its own goes at the rate of all the finished runs (60 s for 8)
    finished = [("meso", 4.0, 40.0), ("sac", 4.0, 20.0)]
    assert time_left([("ppo", 2.0)], [], finished, 1) == 15.0
    assert time_left([("sac", 2.0)], [], finished, 1) == 10.0
    # a run in flight past its expected time still takes no negative time
    assert time_left([], [("sac", 2.0, 100.0)], finished, 1) == 0.0


@pytest.mark.timeout(300)
def test_a_grid_of_more_than_an_hour_needs_yes(tmp_path, capsys, monkeypatch, no_runs):
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.setattr("sys.stdin.isatty", lambda: False)
    results = tmp_path / "results"
    argv = [*LONG_GRID, "--results-dir", str(results)]
    assert compare_exit_code(argv) == 2
    out = capsys.readouterr().out
    assert "estimated compute: 6 runs, 6,000,000 env steps" in out and "docs/performance.md" in out
    (refusal,) = [line for line in out.splitlines() if "nothing was run" in line]
    assert "give --yes to run it" in refusal and no_runs == [] and not results.exists()
    # under CI, a terminal is not asked
    monkeypatch.setenv("CI", "true")
    monkeypatch.setattr("sys.stdin.isatty", lambda: True)
    monkeypatch.setattr("builtins.input", lambda prompt: pytest.fail("asked under CI"))
    assert compare_exit_code(argv) == 2 and "give --yes" in capsys.readouterr().out and no_runs == []
    # at a terminal, the user is asked
    monkeypatch.delenv("CI")
    monkeypatch.setattr("builtins.input", lambda prompt: "n")
    assert compare_exit_code(argv) == 2 and no_runs == []
    monkeypatch.setattr("builtins.input", lambda prompt: "y")
    assert compare_exit_code(argv) == 0 and len(no_runs) == 6
    # --yes runs it without asking, under CI too
    no_runs.clear()
    monkeypatch.setenv("CI", "true")
    monkeypatch.setattr("builtins.input", lambda prompt: pytest.fail("asked with --yes"))
    assert compare_exit_code([*argv, "--yes"]) == 0 and len(no_runs) == 6


@pytest.mark.timeout(300)
def test_a_short_grid_runs_without_yes(tmp_path, capsys, no_runs):
    argv = ["--algos", "meso", "--envs", ENV, "--seeds", "0", "1", "--n-timesteps", "2000", "--no-save-models"]
    assert compare_exit_code([*argv, "--results-dir", str(tmp_path / "results")]) == 0
    assert "estimated compute: 2 runs, 4,000 env steps" in capsys.readouterr().out and len(no_runs) == 2
